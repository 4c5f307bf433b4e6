//! Tessera's render worker: registers with a server, asks for tiles, renders each with
//! the shared tracer and uploads its HDR sample sums, heartbeating while it renders.
//! Scene bundles are fetched once by content hash and cached on disk; the built world is
//! kept in memory for the next tile of the same job.
//!
//! Register → ask for work → fetch the bundle once by hash (`cache`: downloaded to
//! `.download-{hash}` under a file lock, resumed by byte range when cut, verified and
//! unpacked by `tessera_proto::bundle`, renamed into the cache; least recently used
//! bundles removed past `--cache-mb`, litter removed at start) → build the world once
//! per job → render tiles on its own thread pool. A comms thread holds the protocol and
//! measures the worker's speed (pixel-samples a second, a moving average over its
//! tiles). Until it knows it, it keeps two tiles fetched beyond the one rendering, one a
//! request; then it asks for `wire::LEASE_TARGET` (2 s) of its own work, and while
//! batches come (more than one tile an answer) asks again whenever less than half of
//! that is left to render; a single tile for an answer (a job's last tiles, or a time-
//! limited image's) puts it back to two ahead. Once told `idle`, it asks again only when
//! all it holds is rendered (until tiles come without a wait, `waited` false): on a farm
//! with idle workers every tile queued goes to a held request at once, so asks ahead are
//! in vain. With nothing left to render, its request (the last results' upload, or one
//! of its own) carries `wait_ms`: a long poll, on a thread of its own so that SIGTERM
//! meanwhile stops it at once. So a worker makes about one request a batch (SCALING.md).
//! Results go in batches: with the request for the next batch when one is due, else once
//! the first has waited 3 s (or a lease's third, if shorter) or nothing is left to
//! render. A big worker on small tiles thus makes about one request per 2 s of work, not
//! hundreds a second (SCALING.md). It heartbeats every tile held when it has sent
//! nothing for a third of the lease; tiles the server takes back (a heartbeat's or an
//! upload's `drop`) and the rest of a job whose results were refused because it ended
//! are skipped unrendered, and the one rendering is abandoned (the tracer looks at a
//! flag before each pixel). The render loop takes its next tile from the queue, so it
//! never waits for an upload or a request in progress (farm overhead in BENCHMARKS.md).
//! Calls retry with capped, jittered backoff while the server cannot be reached, keeping
//! the worker's id and its finished tiles (`--server` may list several servers of one
//! store: a failed call moves to the next); SIGTERM finishes the tile in hand, uploads
//! it, signs off (handing the queued ones back) and exits.

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::sync::Arc;
use std::time::Duration;

mod cache;
mod client;
mod comms;
mod link;
mod render;

use cache::BundleCache;
use client::{json, CallError, Client};
use comms::{tile_key, Comms, Dropped, Rendered};
use link::HttpLink;
use render::Renderer;
use tessera_client::{Api, Backoff};
use tessera_proto::wire::*;

#[derive(Parser, Debug, Clone)]
#[command(name = "tessera-worker", version, about = "Renders tiles for a Tessera server")]
pub struct Config {
    /// The server's base URL, e.g. http://127.0.0.1:8080 or https://lab.example/tessera
    /// (through a TLS proxy, under its path prefix); several, comma-separated, for
    /// servers that share one store: a call that cannot reach one (or finds a standby)
    /// goes to the next.
    #[arg(long, env = "TESSERA_SERVER")]
    pub server: String,
    /// The CA certificate (PEM) that vouches for an `https://` server, instead of the
    /// system's roots: for a TLS proxy whose certificate a private CA signed.
    #[arg(long, env = "TESSERA_CA_FILE", value_name = "PEM")]
    pub ca_file: Option<PathBuf>,
    /// The token the server's --worker-token names (needed to register when it has one).
    #[arg(long, env = "TESSERA_WORKER_TOKEN", hide_env_values = true)]
    pub worker_token: Option<String>,
    /// Render threads (default: all cores).
    #[arg(long, env = "TESSERA_THREADS")]
    pub threads: Option<usize>,
    /// Where scene bundles are cached (default: a folder in the system's temp dir).
    #[arg(long, env = "TESSERA_CACHE")]
    pub cache: Option<PathBuf>,
    /// Megabytes the bundle cache may hold: past this, the bundles used least recently go
    /// (a bundle larger than this is refused).
    #[arg(long, env = "TESSERA_CACHE_MB", default_value_t = 10240)]
    pub cache_mb: u64,
    /// Megabytes a scene's images may take decoded, in all (the server's
    /// --max-texture-mb): a scene past it fails its tiles before any image is decoded.
    #[arg(long, env = "TESSERA_MAX_TEXTURE_MB", default_value_t = tessera_tracer::scene::image_cost::DEFAULT_MAX_TEXTURE_MB)]
    pub max_texture_mb: u64,
    /// Exit when the process that started this one exits (the server's local pool uses
    /// this, so that a killed server leaves no workers behind).
    #[arg(long)]
    pub exit_with_parent: bool,
    /// Log lines as text or as JSON objects.
    #[arg(long, env = "TESSERA_LOG_FORMAT", default_value = "text", value_name = "text|json")]
    pub log_format: tessera_tracer::logging::LogFormat,
}

/// Exits the process if its parent has gone (we were re-parented).
pub(crate) fn exit_if_orphaned(parent: Option<u32>) {
    #[cfg(unix)]
    if let Some(p) = parent {
        if std::os::unix::process::parent_id() != p {
            tracing::info!("the parent process is gone; exiting");
            std::process::exit(0);
        }
    }
    #[cfg(not(unix))]
    let _ = parent;
}

/// Back-off while the server cannot be reached.
const RECONNECT_DELAY: Duration = Duration::from_millis(500);
/// Tiles fetched beyond the one rendering before the worker knows its speed: enough that
/// an upload and a request for work (a few milliseconds each, with durable writes) hide
/// behind small tiles' renders. Once it knows, it asks for batches of `LEASE_TARGET`.
pub(crate) const AHEAD: usize = 2;
/// The most tiles the worker holds (the server's `MAX_LEASES_PER_WORKER`).
pub(crate) const MAX_HELD: usize = 1024;
/// How often an idle render loop looks whether it should stop.
pub(crate) const STOP_POLL: Duration = Duration::from_millis(100);

/// Set by SIGTERM or SIGINT: finish the tile in hand, hand back the rest, sign off. A
/// second signal ends the process at once.
static STOP: std::sync::LazyLock<Arc<AtomicBool>> = std::sync::LazyLock::new(|| Arc::new(AtomicBool::new(false)));

pub(crate) fn stopping() -> bool {
    STOP.load(Ordering::Relaxed)
}

fn handle_signals() -> Result<()> {
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, STOP.clone())?;
        signal_hook::flag::register(sig, STOP.clone())?;
    }
    // A call to a server that has stopped answering (but still holds the connection)
    // waits for its timeout: past the grace period, stop anyway. The tiles in hand are
    // the server's again when their leases run out.
    std::thread::spawn(|| {
        while !stopping() {
            std::thread::sleep(STOP_POLL);
        }
        std::thread::sleep(STOP_GRACE);
        tracing::warn!("still not done {} s after the signal; exiting", STOP_GRACE.as_secs());
        std::process::exit(0);
    });
    Ok(())
}

/// How long after SIGTERM the worker may take to finish its tile, upload and sign off:
/// inside Kubernetes' default grace period of 30 s (deploy/k8s), which then kills.
const STOP_GRACE: Duration = Duration::from_secs(25);

struct Worker {
    parent: Option<u32>,
    client: Client,
    worker_token: Option<String>,
    threads: usize,
    renderer: Renderer,
}

pub fn run(config: Config) -> Result<()> {
    let roots = tessera_client::trust_roots(config.ca_file.as_deref()).map_err(|e| anyhow!(e))?;
    let agent = tessera_client::agent(Duration::from_secs(5), Duration::from_secs(600), roots);
    let servers = config.server.split(',').map(str::trim).filter(|s| !s.is_empty());
    let servers: Vec<Api> =
        servers.map(|url| Api::new(url, None, agent.clone()).map_err(|e| anyhow!(e))).collect::<Result<_>>()?;
    anyhow::ensure!(!servers.is_empty(), "--server names no server");
    let threads = config.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let cache_dir = config.cache.clone().unwrap_or_else(|| std::env::temp_dir().join("tessera-worker-cache"));
    let cache = BundleCache::open(cache_dir, config.cache_mb.saturating_mul(1 << 20))?;
    #[cfg(unix)]
    let parent = config.exit_with_parent.then(std::os::unix::process::parent_id);
    #[cfg(not(unix))]
    let parent: Option<u32> = None;
    let client = Client { servers: servers.into(), current: Arc::new(AtomicUsize::new(0)), bearer: None };
    let max_texture_bytes = config.max_texture_mb.saturating_mul(1 << 20);
    let mut w = Worker {
        parent,
        client: client.clone(),
        worker_token: config.worker_token.clone().filter(|t| !t.is_empty()),
        threads,
        renderer: Renderer::new(client, cache, pool, max_texture_bytes),
    };
    handle_signals().context("cannot handle SIGTERM")?;
    let mut backoff = Backoff::new();
    loop {
        exit_if_orphaned(w.parent);
        if stopping() {
            return Ok(());
        }
        let reg = match w.register() {
            Ok(r) => r,
            // A wrong or missing worker token will not right itself: say so and stop.
            Err(CallError::Unregistered) => bail!(
                "{} refused the registration (401): {}",
                w.client.base(),
                if w.worker_token.is_some() {
                    "the worker token is not one the server accepts"
                } else {
                    "the server needs a worker token (--worker-token or TESSERA_WORKER_TOKEN)"
                }
            ),
            // Another release's server: retrying will not make it this one's.
            Err(CallError::Refused { status: 409, message }) => {
                bail!("{} refused the registration (409): {message}", w.client.base())
            }
            // No Tessera API at this URL (a proxy's page for another path, or another
            // service): retrying will not make it one.
            Err(CallError::Refused { status: status @ (400 | 403 | 404 | 405), message }) => bail!(
                "{} answered {status} to the registration: {message}; is that URL a Tessera server's (its host, scheme and path prefix)?",
                w.client.base()
            ),
            Err(e) => {
                if let CallError::Other(e) = &e {
                    tracing::warn!("cannot register with {}: {e:#}", w.client.base());
                    w.client.fail_over();
                }
                std::thread::sleep(backoff.next_wait());
                continue;
            }
        };
        backoff = Backoff::new();
        tracing::info!(worker = %reg.worker_id, threads, "registered");
        match w.serve(&reg) {
            CallError::Stopped => {
                tracing::info!(worker = %reg.worker_id, "signed off");
                return Ok(());
            }
            CallError::Unregistered => {
                tracing::warn!("the server forgot this worker; registering again")
            }
            CallError::Refused { status, message } => {
                tracing::warn!("the server refused a call ({status}): {message}");
                std::thread::sleep(RECONNECT_DELAY);
            }
            CallError::Other(e) => {
                tracing::warn!("lost the server: {e:#}");
                std::thread::sleep(RECONNECT_DELAY);
            }
        }
    }
}

/// The machine's name for the workers page: `HOSTNAME` when exported (containers and
/// pods set it), else the kernel's.
fn host_name() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

impl Worker {
    fn register(&self) -> Result<RegisterResponse, CallError> {
        let client = Client { bearer: self.worker_token.clone(), ..self.client.clone() };
        json(client.post("/workers").send_json(RegisterRequest {
            hostname: host_name(),
            threads: self.threads,
            protocol: PROTOCOL,
        }))
    }

    /// Renders tiles until the connection is lost or the server forgets us. A comms
    /// thread talks to the server (keeps `AHEAD` tiles fetched beyond the one rendering,
    /// uploads results, heartbeats every tile held), so the CPU never waits for the
    /// network: the render loop takes the next tile from a queue, not from the comms
    /// thread, which may be in the middle of an upload.
    fn serve(&mut self, reg: &RegisterResponse) -> CallError {
        self.client.bearer = Some(reg.secret.clone());
        // Bundles are fetched with the secret too.
        self.renderer.client = self.client.clone();
        let (tile_tx, tile_rx) = std::sync::mpsc::channel::<TileAssignment>();
        let (done_tx, done_rx) = std::sync::mpsc::channel::<Rendered>();
        let failed = Arc::new(AtomicBool::new(false));
        let dropped = Arc::new(Dropped::default());
        let comms = Comms {
            link: HttpLink { client: self.client.clone(), worker: reg.worker_id.clone(), parent: self.parent },
            beat: Duration::from_millis((reg.lease_ms / 3).max(10)),
            dropped: dropped.clone(),
            stop: STOP.clone(),
            report_after: comms::REPORT_AFTER,
        };
        let comms_failed = failed.clone();
        let handle = std::thread::spawn(move || {
            let r = comms.run(tile_tx, done_rx);
            comms_failed.store(true, Ordering::Relaxed);
            r
        });
        // Tiles still queued when the comms thread fails are dropped unrendered: the
        // server hands them out again.
        while !stopping() && !failed.load(Ordering::Relaxed) {
            let a = match tile_rx.recv_timeout(STOP_POLL) {
                Ok(a) => a,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            };
            // A tile the server took back (its job ended) is not rendered; the comms
            // thread forgets it.
            if !dropped.begin(tile_key(&a)) {
                if done_tx.send(Rendered { tile: a, result: Ok(Vec::new()), render_ms: 0.0 }).is_err() {
                    break;
                }
                continue;
            }
            tracing::debug!(job = %a.job_id, tile = a.tile, "rendering");
            let t0 = std::time::Instant::now();
            // An abandoned tile comes back empty; the comms thread has it as dropped.
            let result = self.renderer.render(&a, &dropped.abandon).map(Option::unwrap_or_default);
            dropped.end();
            let render_ms = t0.elapsed().as_secs_f64() * 1e3;
            tracing::debug!(job = %a.job_id, tile = a.tile, render_ms, "rendered");
            if done_tx.send(Rendered { tile: a, result, render_ms }).is_err() {
                break;
            }
        }
        // The comms thread uploads what was rendered, then (when stopping) signs off,
        // which hands the tiles still queued back to the server.
        drop(done_tx);
        drop(tile_rx);
        match handle.join() {
            Ok(Err(e)) => e,
            Ok(Ok(())) if stopping() => CallError::Stopped,
            Ok(Ok(())) => CallError::Other(anyhow!("the comms thread stopped")),
            Err(_) => CallError::Other(anyhow!("the comms thread panicked")),
        }
    }
}
