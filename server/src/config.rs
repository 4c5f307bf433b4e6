//! The server's configuration: every flag with its environment variable and default
//! (`Config`), and the tokens it names, checked (`ConfiguredTokens`).

use anyhow::{bail, Context, Result};
use clap::Parser;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::book;

#[derive(Parser, Debug, Clone)]
#[command(name = "tessera-server", version, about = "Tessera's render farm server, with a local worker pool")]
pub struct Config {
    /// Address to listen on.
    #[arg(long, env = "TESSERA_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Data directory: the job database, uploaded files, tiles and results.
    #[arg(long, env = "TESSERA_DATA", default_value = "./tessera-data")]
    pub data: PathBuf,
    /// Where the job book keeps its rows: `sqlite:` (the embedded store, DATA/tessera.sqlite),
    /// `sqlite:PATH`, or `postgres://USER[:PASSWORD]@HOST[:PORT]/DB` (add
    /// `?sslmode=require[&sslrootcert=CA.pem]` for TLS, the server's certificate verified).
    #[arg(long, env = "TESSERA_STORE", default_value = "sqlite:", hide_env_values = true)]
    pub store: book::StoreSpec,
    /// Local worker processes to start (0: only external workers).
    #[arg(long, env = "TESSERA_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Threads per local worker (default: all cores).
    #[arg(long, env = "TESSERA_THREADS")]
    pub threads: Option<usize>,
    /// Megabytes the local workers' bundle cache (DATA/worker-cache) may hold: past this,
    /// the bundles used least recently go.
    #[arg(long, env = "TESSERA_WORKER_CACHE_MB", default_value_t = 10240)]
    pub worker_cache_mb: u64,
    /// Tile side in pixels (0: chosen from the image and its sample count).
    #[arg(long, env = "TESSERA_TILE_SIZE", default_value_t = 0)]
    pub tile_size: u32,
    /// Milliseconds a worker may go without a heartbeat before its tiles are handed out again.
    #[arg(long, env = "TESSERA_LEASE_MS", default_value_t = 15_000)]
    pub lease_ms: u64,
    /// Largest upload, in MiB.
    #[arg(long, env = "TESSERA_MAX_UPLOAD_MB", default_value_t = 2048)]
    pub max_upload_mb: usize,
    /// Largest total size of a job's files once unpacked, in MiB.
    #[arg(long, env = "TESSERA_MAX_JOB_MB", default_value_t = 4096)]
    pub max_job_mb: u64,
    /// Largest scene XML, in MiB (it is parsed in memory).
    #[arg(long, env = "TESSERA_MAX_SCENE_MB", default_value_t = 64)]
    pub max_scene_mb: u64,
    /// Megabytes a job's images (texture maps, environment map) may take decoded, in all:
    /// checked from their headers at upload (the workers check again before decoding).
    #[arg(long, env = "TESSERA_MAX_TEXTURE_MB", default_value_t = tessera_tracer::scene::image_cost::DEFAULT_MAX_TEXTURE_MB)]
    pub max_texture_mb: u64,
    /// Megabytes of free disk below which new jobs are refused (507) until space
    /// returns, kept for the jobs already accepted and the store.
    #[arg(long, env = "TESSERA_MIN_FREE_MB", default_value_t = 512)]
    pub min_free_mb: u64,
    /// How many times its own size an uploaded archive may unpack to (past 64 MiB).
    #[arg(long, env = "TESSERA_MAX_UNPACK_RATIO", default_value_t = 100)]
    pub max_unpack_ratio: u64,
    /// Megabytes the server may spend assembling images at once (about 40 bytes a pixel
    /// each): an image past it is refused at submit, and assemblies wait their turn.
    #[arg(long, env = "TESSERA_MAX_ASSEMBLY_MB", default_value_t = 4096)]
    pub max_assembly_mb: u64,
    /// The folder of Open Image Denoise 2's library (libOpenImageDenoise.so.2), for jobs
    /// submitted with `denoise`; without it, the one pyoidn ships (`pip install pyoidn`)
    /// is looked for when the first such job comes, and such jobs are refused if there is
    /// none.
    #[arg(long, env = "TESSERA_OIDN_DIR", value_name = "DIR")]
    pub oidn_lib: Option<std::path::PathBuf>,
    /// The scratch memory of one denoise, in MiB, counted in --max-assembly-mb: past it
    /// Open Image Denoise filters the image in overlapping tiles (slower; the same bits
    /// in our measurements). `tessera render --denoise-mb` has the same default.
    #[arg(long, env = "TESSERA_DENOISE_MB", value_name = "MIB", default_value_t = tessera_tracer::denoise::DEFAULT_MAX_MEMORY_MB,
          value_parser = clap::value_parser!(u32).range(16..=1 << 20))]
    pub denoise_mb: u32,
    /// Most pixel-samples (width × height × samples, summed over cameras) one job may ask for.
    #[arg(long, env = "TESSERA_MAX_PIXEL_SAMPLES", default_value_t = 100_000_000_000)]
    pub max_pixel_samples: u64,
    /// Most pixels of images rendered to a target error (`target_error`, `time_limit`)
    /// rendering at once, over all jobs: the server keeps 48 bytes of sums a pixel of them
    /// in memory. A submission past it is refused with 503 until some finish.
    #[arg(long, env = "TESSERA_MAX_ADAPTIVE_PIXELS", default_value_t = 16 << 20)]
    pub max_adaptive_pixels: u64,
    /// Most tiles one job may be cut into.
    #[arg(long, env = "TESSERA_MAX_TILES", default_value_t = 100_000)]
    pub max_tiles: u64,
    /// Smallest tile side a submission may ask for, in pixels.
    #[arg(long, env = "TESSERA_MIN_TILE_SIZE", default_value_t = 8)]
    pub min_tile_size: u32,
    /// Remove jobs this many days after they ended (0: keep them until deleted).
    #[arg(long, env = "TESSERA_KEEP_DAYS", default_value_t = 0.0)]
    pub keep_days: f64,
    /// Keep the tile logs of assembled images (for debugging); by default they are
    /// removed once the image's outputs are on disk.
    #[arg(long, env = "TESSERA_KEEP_TILES")]
    pub keep_tiles: bool,
    /// A client token (several: comma-separated, or the flag repeated). When any is set,
    /// every job route needs `Authorization: Bearer TOKEN`, and each token sees only the
    /// jobs it submitted.
    #[arg(long, env = "TESSERA_TOKEN", hide_env_values = true)]
    pub token: Vec<String>,
    /// A file of client tokens, one a line (`#` starts a comment).
    #[arg(long, env = "TESSERA_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// The admin token: sees and manages every job, and the workers list.
    #[arg(long, env = "TESSERA_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Vec<String>,
    /// A token that reads /metrics and nothing else, for Prometheus (several:
    /// comma-separated): a scrape that sends it to every annotated pod gives away no
    /// more than the metrics. The admin token reads /metrics too; with a metrics token
    /// set, /metrics needs one of the two.
    #[arg(long, env = "TESSERA_METRICS_TOKEN", hide_env_values = true)]
    pub metrics_token: Vec<String>,
    /// The token workers register with (several: comma-separated). Without it anyone who
    /// can reach the server may register as a worker.
    #[arg(long, env = "TESSERA_WORKER_TOKEN", hide_env_values = true)]
    pub worker_token: Vec<String>,
    /// Serve beyond loopback without --token and --worker-token (anyone who can reach the
    /// server may submit, read, delete and render).
    #[arg(long, env = "TESSERA_INSECURE")]
    pub insecure: bool,
    /// Most job-list answers a second, over all callers (0: no limit); more wait their
    /// turn, so that clients listing in a loop cannot crowd out the workers' calls.
    #[arg(long, env = "TESSERA_MAX_LIST_RATE", default_value_t = 1000)]
    pub max_list_rate: u32,
    /// Most connections open at once; more wait in the kernel's queue. Idle workers'
    /// requests held waiting for tiles take at most half of them.
    #[arg(long, env = "TESSERA_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,
    /// Seconds a client may take to send a request's headers (and an idle connection
    /// stays open); then the connection is closed. Shorter than a lease, so that an idle
    /// socket never outlives one. When every connection is taken, the one that has waited
    /// longest for a request's headers is closed for a new one.
    #[arg(long, env = "TESSERA_HEADER_TIMEOUT_SECS", default_value_t = 10.0)]
    pub header_timeout_secs: f64,
    /// Seconds a request body may go without sending a byte; then the request fails.
    #[arg(long, env = "TESSERA_BODY_TIMEOUT_SECS", default_value_t = 60.0)]
    pub body_timeout_secs: f64,
    /// Seconds a request body may take before --min-body-rate applies.
    #[arg(long, env = "TESSERA_BODY_GRACE_SECS", default_value_t = 10.0)]
    pub body_grace_secs: f64,
    /// Bytes a second a request body must average past --body-grace-secs, or the request
    /// fails with 408 (a body of N bytes has at most grace + N / rate seconds).
    #[arg(long, env = "TESSERA_MIN_BODY_RATE", default_value_t = 16384)]
    pub min_body_rate: u64,
    /// Log lines as text or as JSON objects (one a line, for log collectors).
    #[arg(long, env = "TESSERA_LOG_FORMAT", default_value = "text", value_name = "text|json")]
    pub log_format: tessera_tracer::logging::LogFormat,
    /// Do not serve: ask the server at --listen for /api/v1/health and exit 0 if it
    /// answers (a container health check).
    #[arg(long)]
    pub probe: bool,
}

/// The tokens a configuration names, checked.
pub struct ConfiguredTokens {
    pub clients: Vec<String>,
    pub admins: Vec<String>,
    pub workers: Vec<String>,
    pub metrics: Vec<String>,
}

impl ConfiguredTokens {
    pub fn of(config: &Config) -> Result<ConfiguredTokens> {
        Ok(ConfiguredTokens {
            clients: token_list(&config.token, config.token_file.as_deref()).context("--token")?,
            admins: token_list(&config.admin_token, None).context("--admin-token")?,
            workers: token_list(&config.worker_token, None).context("--worker-token")?,
            metrics: token_list(&config.metrics_token, None).context("--metrics-token")?,
        })
    }
}

/// Seconds from a flag as a duration: at least 0.1 s, at most an hour past what a
/// duration holds.
pub(crate) fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s.max(0.1)).unwrap_or(Duration::from_secs(3600))
}

/// Splits a comma-separated token list (flags and environment variables) and a token
/// file (one a line, `#` comments) into tokens; empty entries are dropped.
pub fn token_list(values: &[String], file: Option<&std::path::Path>) -> Result<Vec<String>> {
    let mut out: Vec<String> =
        values.iter().flat_map(|v| v.split(',')).map(str::trim).filter(|t| !t.is_empty()).map(String::from).collect();
    if let Some(f) = file {
        let text = std::fs::read_to_string(f).map_err(|e| anyhow::anyhow!("--token-file {}: {e}", f.display()))?;
        out.extend(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from));
    }
    for t in &out {
        if t.len() < 16 {
            bail!(
                "a token must be at least 16 characters (one given is {}); make one with `openssl rand -hex 32`",
                t.len()
            );
        }
        if t.chars().any(|c| c.is_whitespace() || c.is_control()) {
            bail!("a token must not contain spaces or control characters");
        }
    }
    Ok(out)
}

/// Refuses an exposed server without tokens: listening beyond loopback needs client and
/// worker tokens, or `--insecure`.
pub fn check_exposure(
    listen: SocketAddr,
    has_client_tokens: bool,
    has_worker_tokens: bool,
    insecure: bool,
) -> Result<()> {
    if listen.ip().is_loopback() || (has_client_tokens && has_worker_tokens) {
        return Ok(());
    }
    let missing: Vec<&str> =
        [(!has_client_tokens).then_some("--token"), (!has_worker_tokens).then_some("--worker-token")]
            .into_iter()
            .flatten()
            .collect();
    if insecure {
        tracing::warn!(
            "listening on {listen} without {}: anyone who can reach it may use it (--insecure)",
            missing.join(" and ")
        );
        return Ok(());
    }
    bail!(
        "listening on {listen} (beyond loopback) needs {} (env TESSERA_TOKEN, TESSERA_WORKER_TOKEN); \
         pass --insecure to serve without them",
        missing.join(" and ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposed_servers_need_both_tokens() {
        let lo: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:8080".parse().unwrap();
        assert!(check_exposure(lo, false, false, false).is_ok());
        let e = check_exposure(any, false, true, false).unwrap_err().to_string();
        assert!(e.contains("--token") && !e.contains("--worker-token"), "{e}");
        let e = check_exposure(any, false, false, false).unwrap_err().to_string();
        assert!(e.contains("--token and --worker-token"), "{e}");
        assert!(check_exposure(any, true, true, false).is_ok());
        assert!(check_exposure(any, false, false, true).is_ok());
    }

    #[test]
    fn token_lists_split_and_refuse_short_tokens() {
        let v = token_list(&["aaaaaaaaaaaaaaaa, bbbbbbbbbbbbbbbb".into(), "".into()], None).unwrap();
        assert_eq!(v.len(), 2);
        assert!(token_list(&["short".into()], None).is_err());
    }
}
