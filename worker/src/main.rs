//! `tessera-worker`: joins a farm and renders its tiles.

use clap::Parser;

fn main() -> std::process::ExitCode {
    tessera_client::unset_empty_tessera_vars();
    let config = tessera_worker::Config::parse();
    tessera_tracer::logging::init(config.log_format, "info");
    match tessera_worker::run(config) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
