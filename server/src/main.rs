//! `tessera-server`: the job server with its embedded store and local worker pool.

use clap::Parser;

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let config = tessera_server::Config::parse();
    tessera_tracer::logging::init(config.log_format, "info");
    let result = if config.probe { tessera_server::probe(config.listen) } else { tessera_server::run(config).await };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
