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
use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod cache;

use cache::BundleCache;
use tessera_client::{self as client, Api, Backoff};
use tessera_proto::wire::*;
use tessera_tracer::adaptive::{encode_rays, rays_by_tile};
use tessera_tracer::render::render_passes;
use tessera_tracer::{load_scene, World};

#[derive(Parser, Debug, Clone)]
#[command(name = "tessera-worker", version, about = "Renders tiles for a Tessera server")]
pub struct Config {
    /// The server's base URL, e.g. http://127.0.0.1:8080; several, comma-separated, for
    /// servers that share one store: a call that cannot reach one (or finds a standby)
    /// goes to the next.
    #[arg(long, env = "TESSERA_SERVER")]
    pub server: String,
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
fn exit_if_orphaned(parent: Option<u32>) {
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

/// How many built scenes stay in memory: the current job's and one more.
const WORLD_CACHE: usize = 2;
/// Back-off while the server cannot be reached.
const RECONNECT_DELAY: Duration = Duration::from_millis(500);
/// Tiles fetched beyond the one rendering before the worker knows its speed: enough that
/// an upload and a request for work (a few milliseconds each, with durable writes) hide
/// behind small tiles' renders. Once it knows, it asks for batches of `LEASE_TARGET`.
const AHEAD: usize = 2;
/// The most tiles the worker holds (the server's `MAX_LEASES_PER_WORKER`).
const MAX_HELD: usize = 1024;
/// How often an idle render loop looks whether it should stop.
const STOP_POLL: Duration = Duration::from_millis(100);

/// The servers this worker may call, and the token its calls carry.
#[derive(Clone)]
struct Client {
    /// The servers, in the order given; `current` is the one calls go to, shared by every
    /// clone (the comms thread and registration move on together).
    servers: Arc<[Api]>,
    current: Arc<AtomicUsize>,
    /// Sent as `Authorization: Bearer …`: the worker token to register, then the
    /// worker's own secret.
    bearer: Option<String>,
}

enum CallError {
    /// The server no longer knows this worker (it restarted): register again.
    Unregistered,
    /// The server refused this call for good (a 4xx other than 401: the lease moved on,
    /// the job ended or was deleted, the result was bad); retrying would not change its mind.
    Refused {
        status: u16,
        message: String,
    },
    /// SIGTERM or SIGINT: the worker finished its tile, signed off and stops.
    Stopped,
    Other(anyhow::Error),
}

/// Set by SIGTERM or SIGINT: finish the tile in hand, hand back the rest, sign off. A
/// second signal ends the process at once.
static STOP: std::sync::LazyLock<Arc<AtomicBool>> = std::sync::LazyLock::new(|| Arc::new(AtomicBool::new(false)));

fn stopping() -> bool {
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

impl From<ureq::Error> for CallError {
    fn from(e: ureq::Error) -> Self {
        CallError::Other(e.into())
    }
}

impl From<std::io::Error> for CallError {
    fn from(e: std::io::Error) -> Self {
        CallError::Other(e.into())
    }
}

type HttpResult = Result<tessera_client::Response, ureq::Error>;

/// A successful answer, or what its failure means to a worker: 401 that the server no
/// longer knows it, another 4xx the server's final word, the rest worth retrying.
fn answer(r: HttpResult) -> Result<tessera_client::Response, CallError> {
    tessera_client::answer(r).map_err(|e| match e {
        client::CallError::Status { status: 401, .. } => CallError::Unregistered,
        // 409: the lease moved on or the job ended; 422: a bad result; 404: the job was
        // deleted.
        client::CallError::Status { status: status @ 400..=499, message } => CallError::Refused { status, message },
        e @ client::CallError::Status { .. } => CallError::Other(anyhow!("the server {e}")),
        client::CallError::Transport(e) => CallError::Other(e.into()),
    })
}

fn json<T: serde::de::DeserializeOwned>(r: HttpResult) -> Result<T, CallError> {
    Ok(answer(r)?.body_mut().read_json::<T>()?)
}

impl Client {
    fn server(&self) -> &Api {
        &self.servers[self.current.load(Ordering::Relaxed) % self.servers.len()]
    }

    fn base(&self) -> &str {
        self.server().base()
    }

    /// The call failed to reach the server or found it unable to serve: the next calls
    /// go to the next server of the list (with one server, to the same).
    fn fail_over(&self) {
        if self.servers.len() > 1 {
            let next = (self.current.fetch_add(1, Ordering::Relaxed) + 1) % self.servers.len();
            tracing::info!(server = %self.servers[next].base(), "trying the next server");
        }
    }

    fn api(&self) -> Api {
        self.server().with_bearer(self.bearer.clone())
    }

    fn get(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.api().get(path)
    }

    fn post(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithBody> {
        self.api().post(path)
    }

    fn delete(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.api().delete(path)
    }
}

struct Worker {
    parent: Option<u32>,
    client: Client,
    worker_token: Option<String>,
    cache: BundleCache,
    worlds: Vec<((String, String), Arc<World>)>,
    threads: usize,
    pool: rayon::ThreadPool,
    max_texture_bytes: u64,
}

pub fn run(config: Config) -> Result<()> {
    let agent = tessera_client::agent(Duration::from_secs(5), Duration::from_secs(600));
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
    let mut w = Worker {
        parent,
        client: Client { servers: servers.into(), current: Arc::new(AtomicUsize::new(0)), bearer: None },
        worker_token: config.worker_token.clone().filter(|t| !t.is_empty()),
        cache,
        worlds: Vec::new(),
        threads,
        pool,
        max_texture_bytes: config.max_texture_mb.saturating_mul(1 << 20),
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
        let (tile_tx, tile_rx) = std::sync::mpsc::channel::<TileAssignment>();
        let (done_tx, done_rx) = std::sync::mpsc::channel::<Rendered>();
        let failed = Arc::new(AtomicBool::new(false));
        let dropped = Arc::new(Dropped::default());
        let comms = Comms {
            client: self.client.clone(),
            worker: reg.worker_id.clone(),
            beat: Duration::from_millis((reg.lease_ms / 3).max(10)),
            parent: self.parent,
            dropped: dropped.clone(),
            ended_jobs: Mutex::default(),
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
            let result = self.render(&a, &dropped.abandon).map(Option::unwrap_or_default);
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

    /// Renders a tile; `None` when `abandon` was set meanwhile.
    fn render(&mut self, a: &TileAssignment, abandon: &AtomicBool) -> Result<Option<Vec<f32>>> {
        let world = self.world(&a.bundle, &a.scene_path)?;
        if a.camera as usize >= world.cameras.len() {
            bail!("the scene has no camera {}", a.camera);
        }
        let range = a.samples_start..a.samples_end;
        let count = if a.num_samples > 0 { a.num_samples } else { world.cameras[a.camera as usize].num_samples };
        let out = self.pool.install(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                render_passes(&world, a.camera as usize, a.rect, range, a.pass_samples, count, abandon)
            }))
        });
        match out {
            Ok(None) => {
                tracing::info!(job = %a.job_id, tile = a.tile, "tile abandoned: the server took it back");
                Ok(None)
            }
            Ok(Some((mut px, rays))) => {
                if a.ray_counts {
                    px.extend(rays_by_tile(a.rect, &rays).into_iter().flat_map(encode_rays));
                }
                Ok(Some(px))
            }
            Err(p) => {
                let msg =
                    p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
                bail!("the tracer panicked: {}", msg.unwrap_or_else(|| "unknown panic".into()))
            }
        }
    }

    /// The built world of a job, from memory, the disk cache, or the server.
    fn world(&mut self, bundle: &str, scene_path: &str) -> Result<Arc<World>> {
        let key = (bundle.to_string(), scene_path.to_string());
        if let Some(pos) = self.worlds.iter().position(|(k, _)| *k == key) {
            let entry = self.worlds.remove(pos);
            let w = entry.1.clone();
            self.worlds.push(entry);
            return Ok(w);
        }
        let dir = self.fetch_bundle(bundle)?;
        let desc = load_scene(&dir.join(scene_path))
            .map_err(|e| anyhow!("{}", e.to_string().replace(&format!("{}/", dir.display()), "")))?;
        let budget = self.max_texture_bytes;
        let world = Arc::new(self.pool.install(|| World::build_within(&desc, budget))?);
        self.worlds.push((key, world.clone()));
        if self.worlds.len() > WORLD_CACHE {
            self.worlds.remove(0);
        }
        Ok(world)
    }

    fn fetch_bundle(&self, hash: &str) -> Result<PathBuf> {
        if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
            bail!("bad bundle hash `{hash}`");
        }
        let refused = |e: CallError| -> anyhow::Error {
            match e {
                CallError::Unregistered | CallError::Stopped => anyhow!("the server refused the bundle download"),
                CallError::Refused { status, message } => {
                    anyhow!("the server refused the bundle ({status}): {message}")
                }
                CallError::Other(e) => e,
            }
        };
        let mut fetch = |from: u64| -> Result<(u64, Box<dyn std::io::Read>)> {
            let path = format!("/bundles/{hash}");
            let r = if from > 0 {
                match answer(self.client.get(&path).header("Range", format!("bytes={from}-")).call()) {
                    // What was kept is not a prefix the server can extend: start again.
                    Err(CallError::Refused { status: 416, .. }) => answer(self.client.get(&path).call()),
                    r => r,
                }
            } else {
                answer(self.client.get(&path).call())
            };
            let r = r.map_err(refused)?;
            let start = if r.status().as_u16() == 206 { from } else { 0 };
            let body = r.into_body().into_with_config().limit(u64::MAX).reader();
            Ok((start, Box::new(body)))
        };
        self.cache.get(hash, &mut fetch)
    }
}

/// A tile the render loop is done with, for the comms thread to hand in.
struct Rendered {
    tile: TileAssignment,
    result: Result<Vec<f32>>,
    render_ms: f64,
}

fn tile_key(a: &TileAssignment) -> TileKey {
    TileKey { job_id: a.job_id.clone(), tile: a.tile }
}

/// A tile's work in pixel-samples, as the server counts it.
fn tile_work(a: &TileAssignment) -> u64 {
    u64::from(a.rect.width) * u64::from(a.rect.height) * u64::from(a.samples_end.saturating_sub(a.samples_start))
}

/// Tiles the server took back, and the one the render loop is rendering, under one
/// lock: a tile taken back while it renders is abandoned (`abandon`, which the tracer
/// looks at before each pixel), and one taken back before it begins is not begun.
#[derive(Default)]
struct Dropped {
    state: Mutex<DroppedState>,
    abandon: AtomicBool,
}

#[derive(Default)]
struct DroppedState {
    keys: HashSet<TileKey>,
    rendering: Option<TileKey>,
}

impl Dropped {
    fn lock(&self) -> std::sync::MutexGuard<'_, DroppedState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The server took `k` back.
    fn insert(&self, k: TileKey) {
        let mut s = self.lock();
        if s.rendering.as_ref() == Some(&k) {
            self.abandon.store(true, Ordering::Relaxed);
        }
        s.keys.insert(k);
    }

    /// Forgets `k`; whether it had been taken back.
    fn remove(&self, k: &TileKey) -> bool {
        self.lock().keys.remove(k)
    }

    /// The render loop begins `k`, unless it was taken back (false).
    fn begin(&self, k: TileKey) -> bool {
        let mut s = self.lock();
        if s.keys.contains(&k) {
            return false;
        }
        s.rendering = Some(k);
        self.abandon.store(false, Ordering::Relaxed);
        true
    }

    fn end(&self) {
        self.lock().rendering = None;
    }
}

/// The worker's side of the protocol, on its own thread.
struct Comms {
    client: Client,
    worker: String,
    beat: Duration,
    parent: Option<u32>,
    /// Tiles the server took back (heartbeat answers, ended jobs), shared with the render
    /// loop so that it skips those still queued.
    dropped: Arc<Dropped>,
    /// Jobs whose results the server refused because they ended or went.
    ended_jobs: Mutex<HashSet<String>>,
}

/// What the comms thread holds: tiles handed to the render loop, results waiting for
/// their upload, and the worker's measured speed.
#[derive(Default)]
struct Holding {
    /// Every tile leased and not yet handed in (queued, rendering, or rendered and
    /// waiting): what heartbeats name.
    held: Vec<TileKey>,
    /// Pixel-samples of the held tiles not yet rendered.
    unrendered: u64,
    /// Rendered results waiting for the next upload, and when the first arrived.
    pending: Vec<Rendered>,
    pending_since: Option<Instant>,
    /// Pixel-samples a second, a moving average over rendered tiles; `None` until one is.
    speed: Option<f64>,
    /// Whether the last answer to a request for work was a batch of more than one tile:
    /// after a single tile (a job's last ones, or an image with a time limit, whose tiles
    /// the server hands out one at a time) the worker keeps only `AHEAD` queued, as
    /// before it knew its speed.
    batched: bool,
    /// The server had nothing when last asked (and has not since answered tiles without
    /// waiting): ask again only once all held is rendered, with its upload, which may
    /// then wait at the server; not ahead, nor every idle wait meanwhile. On a farm
    /// with idle workers, any tile queued goes to one of them at once, so asks ahead
    /// would be in vain: one request a batch, not three (SCALING.md).
    told_idle: bool,
}

impl Holding {
    /// Whether to ask for more: while `AHEAD` tiles or fewer wait beyond the one
    /// rendering; and, once the speed is known and batches come, while less than half a
    /// `LEASE_TARGET` of work is left to render.
    fn wants_work(&self) -> bool {
        if self.held.len() >= MAX_HELD || (self.told_idle && self.unrendered > 0) {
            return false;
        }
        let few = self.held.len().saturating_sub(self.pending.len()) <= AHEAD;
        match self.speed {
            Some(v) if self.batched => (self.unrendered as f64) < v * LEASE_TARGET.as_secs_f64() / 2.0,
            _ => few,
        }
    }

    /// How much to ask for: a `LEASE_TARGET` of work at the measured speed (0, one tile,
    /// until it is measured).
    fn ask_for(&self) -> u64 {
        self.speed.map_or(0, |v| (v * LEASE_TARGET.as_secs_f64()) as u64)
    }

    fn measure(&mut self, work: u64, render_ms: f64) {
        if work == 0 || render_ms <= 0.0 {
            return;
        }
        let v = work as f64 / (render_ms / 1e3);
        self.speed = Some(self.speed.map_or(v, |s| 0.8 * s + 0.2 * v));
    }

    /// Whether the waiting results go now: when nothing else is left to render (so a
    /// job's last tiles are never held back), when the first has waited `wait`, or when
    /// they fill an upload.
    fn upload_due(&self, wait: Duration) -> bool {
        !self.pending.is_empty()
            && (self.unrendered == 0
                || self.pending.len() >= MAX_RESULTS_PER_UPLOAD
                || self.pending_bytes() >= MAX_RESULTS_PIXEL_BYTES / 2
                || self.pending_since.is_some_and(|t| t.elapsed() >= wait))
    }

    fn pending_bytes(&self) -> usize {
        self.pending.iter().map(|r| r.result.as_ref().map_or(0, |px| px.len() * 4)).sum()
    }
}

impl Comms {
    /// Makes a call, retrying with backoff while the server cannot be reached (or
    /// answers 5xx), so that a server away for a while finds its workers, their ids and
    /// their finished tiles still there when it is back. Refusals and "unregistered"
    /// come back at once.
    fn retrying<T>(&self, what: &str, mut call: impl FnMut() -> Result<T, CallError>) -> Result<T, CallError> {
        let mut backoff = Backoff::new();
        let mut failures = 0u32;
        loop {
            match call() {
                // Told to stop, with the server away: what it could not take is lost
                // either way (its leases run out), and waiting would outlast the grace
                // period the signal came with.
                Err(CallError::Other(e)) if stopping() => {
                    tracing::warn!(worker = %self.worker, "{what}: {e:#}; stopping without it");
                    return Err(CallError::Other(e));
                }
                Err(CallError::Other(e)) => {
                    exit_if_orphaned(self.parent);
                    self.client.fail_over();
                    failures += 1;
                    if failures == 1 || failures.is_power_of_two() {
                        tracing::warn!(worker = %self.worker, "{what}: {e:#}; retrying ({failures} tries so far)");
                    }
                    std::thread::sleep(backoff.next_wait());
                }
                other => return other,
            }
        }
    }

    /// One request for work of `work` pixel-samples (0: one tile). With `wait`, the
    /// server holds it until tiles are queued (up to `MAX_WORK_WAIT`): a worker that holds
    /// nothing asks that way. The held call runs on a thread of its own, so that a
    /// signal meanwhile stops the worker at once (signing off then, the server leases
    /// nothing more to it).
    fn ask(&self, work: u64, wait: bool) -> Result<WorkResponse, CallError> {
        exit_if_orphaned(self.parent);
        let path = format!("/workers/{}/work", self.worker);
        let wait_ms = if wait { MAX_WORK_WAIT.as_millis() as u64 } else { 0 };
        let req = WorkRequest { work, wait_ms };
        if !wait {
            return self.retrying("asking for work", || json::<WorkResponse>(self.client.post(&path).send_json(&req)));
        }
        self.retrying("asking for work", || {
            let (client, path, req) = (self.client.clone(), path.clone(), req.clone());
            // Stopped meanwhile: nothing was asked for, as far as this worker knows (its
            // sign-off hands back anything the server leased it after all).
            self.held_call(move || json::<WorkResponse>(client.post(&path).send_json(&req)))
                .unwrap_or(Ok(WorkResponse::Idle { retry_ms: 0 }))
        })
    }

    /// Runs a call the server may hold (a long poll) on a thread of its own, so that a
    /// signal meanwhile is seen at once: `None` then (the call is left to end on its own
    /// or with the process).
    fn held_call<T: Send + 'static>(
        &self,
        call: impl FnOnce() -> Result<T, CallError> + Send + 'static,
    ) -> Option<Result<T, CallError>> {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(call());
        });
        loop {
            match rx.recv_timeout(STOP_POLL) {
                Ok(r) => return Some(r),
                Err(RecvTimeoutError::Timeout) if stopping() => return None,
                Err(RecvTimeoutError::Timeout) => exit_if_orphaned(self.parent),
                Err(RecvTimeoutError::Disconnected) => {
                    return Some(Err(CallError::Other(anyhow!("the call's thread ended"))))
                }
            }
        }
    }

    /// Tells the server this worker is leaving: the tiles it still holds go back to the
    /// queue at once instead of when their lease runs out. Best effort: a server that
    /// does not answer lets the leases run out.
    fn sign_off(&self) {
        if let Err(e) = answer(self.client.delete(&format!("/workers/{}", self.worker)).call()) {
            let msg = match e {
                CallError::Other(e) => format!("{e:#}"),
                CallError::Refused { message, .. } => message,
                CallError::Unregistered | CallError::Stopped => return,
            };
            tracing::warn!(worker = %self.worker, "cannot sign off: {msg}");
        }
    }

    /// Extends the leases of the tiles held; returns those the server took back.
    fn heartbeat(&self, held: &[TileKey]) -> Result<Vec<TileKey>, CallError> {
        if held.is_empty() {
            return Ok(Vec::new());
        }
        let path = format!("/workers/{}/heartbeat", self.worker);
        let h: HeartbeatResponse = self.retrying("heartbeat", || {
            json(self.client.post(&path).send_json(HeartbeatRequest { tiles: held.to_vec() }))
        })?;
        Ok(h.drop)
    }

    /// Tells the server a tile failed here (the tracer's error), so it goes to another worker.
    fn report_failure(&self, a: &TileAssignment, e: &anyhow::Error) -> Result<(), CallError> {
        tracing::error!(job = %a.job_id, tile = a.tile, "tile failed: {e:#}");
        let path = format!("/workers/{}/jobs/{}/tiles/{}/failure", self.worker, a.job_id, a.tile);
        let f = TileFailure { error: format!("{e:#}") };
        match self.retrying("reporting a failure", || answer(self.client.post(&path).send_json(&f))) {
            Ok(_) | Err(CallError::Refused { .. }) => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// Uploads rendered results in as few batches as fit (`MAX_RESULTS_PER_UPLOAD`,
    /// `MAX_RESULTS_PIXEL_BYTES`). Results the server refuses for good are logged and
    /// forgotten; those it failed to store (5xx) go again, with the backoff of a server
    /// that cannot be reached.
    /// With `want`, the last upload asks for that much work, and its answer comes back.
    /// Tiles of jobs that ended or went (404, 409 `job_ended`) are dropped: the rest of
    /// such a job's batch is not rendered.
    fn upload(
        &self,
        results: Vec<(TileAssignment, Vec<u8>, f64)>,
        want: Option<u64>,
        hold: bool,
    ) -> Result<(Option<WorkResponse>, Vec<TileKey>), CallError> {
        let mut next = None;
        let mut drop = Vec::new();
        let mut rest = results.as_slice();
        while !rest.is_empty() {
            let (mut n, mut bytes) = (0, 0);
            while n < rest.len()
                && n < MAX_RESULTS_PER_UPLOAD
                && (n == 0 || bytes + rest[n].1.len() <= MAX_RESULTS_PIXEL_BYTES)
            {
                bytes += rest[n].1.len();
                n += 1;
            }
            let (batch, after) = rest.split_at(n);
            rest = after;
            let mut path = format!("/workers/{}/results", self.worker);
            let held = hold && rest.is_empty() && want.is_some();
            if let (true, Some(w)) = (rest.is_empty(), want) {
                path.push_str(&format!("?work={w}"));
                if held {
                    path.push_str(&format!("&wait_ms={}", MAX_WORK_WAIT.as_millis()));
                }
            }
            let mut left: Vec<&(TileAssignment, Vec<u8>, f64)> = batch.iter().collect();
            self.retrying("uploading results", || {
                let records: Vec<ResultRecord> = left
                    .iter()
                    .map(|(a, px, ms)| ResultRecord {
                        job_id: &a.job_id,
                        tile: a.tile,
                        render_us: (ms * 1e3).clamp(0.0, u32::MAX as f64) as u32,
                        pixels: px,
                    })
                    .collect();
                let body = encode_results(&records);
                let send = {
                    let (client, path) = (self.client.clone(), path.clone());
                    move || -> Result<ResultsResponse, CallError> {
                        json(client.post(&path).header("Content-Type", "application/octet-stream").send(&body[..]))
                    }
                };
                let answer = if held {
                    // Stopped while the answer waits for work: the results are in (the
                    // server stores them before it waits), or, if the sign-off comes
                    // first, their tiles are handed back with it and rendered again.
                    match self.held_call(send) {
                        Some(a) => a?,
                        None => {
                            self.sign_off();
                            return Err(CallError::Stopped);
                        }
                    }
                } else {
                    send()?
                };
                if answer.results.len() != left.len() {
                    return Err(CallError::Other(anyhow!(
                        "the server answered {} outcomes for {} results",
                        answer.results.len(),
                        left.len()
                    )));
                }
                let mut again = Vec::new();
                for (r, o) in left.iter().zip(&answer.results) {
                    match o.status {
                        200..=299 => {}
                        500.. => again.push(*r),
                        status => {
                            tracing::warn!(
                                job = %o.job_id, tile = o.tile, status,
                                "result refused: {}", o.message.as_deref().unwrap_or("")
                            );
                            if status == 404 || o.code.as_deref() == Some("job_ended") {
                                self.ended_jobs.lock().unwrap_or_else(|e| e.into_inner()).insert(o.job_id.clone());
                            }
                        }
                    }
                }
                drop.extend(answer.drop);
                if again.is_empty() {
                    next = answer.next;
                    return Ok(());
                }
                let n = again.len();
                left = again;
                Err(CallError::Other(anyhow!("the server could not store {n} results")))
            })?;
        }
        Ok((next, drop))
    }

    /// Keeps the render loop's queue full (`AHEAD` tiles, then batches of about
    /// `LEASE_TARGET`'s work), uploads results in batches (`Holding::upload_due`), and
    /// heartbeats every tile it holds. Ends when the render loop does (after uploading
    /// what it rendered; signing off when stopping), or with the error that ended the
    /// conversation.
    fn run(self, tiles: Sender<TileAssignment>, done: Receiver<Rendered>) -> Result<(), CallError> {
        let mut h = Holding::default();
        let mut last_beat = Instant::now();
        // Results wait at most this long for company: longer than a batch, so that they
        // usually go with the next request for work (one request a batch), and within a
        // lease's third, whose end they would otherwise outlive.
        let gather = (LEASE_TARGET * 3 / 2).min(self.beat);
        loop {
            let mut wait = self.beat;
            while h.wants_work() && !stopping() {
                // Results in hand go with the request for more: one request, not two.
                let mut answer = None;
                // Nothing left to render: the request (an upload's, or one of its own)
                // may wait at the server for tiles.
                let mut held_ask = h.unrendered == 0;
                if !h.pending.is_empty() {
                    let want = h.ask_for();
                    answer = self.upload_pending(&mut h, Some(want), held_ask)?;
                    last_beat = Instant::now();
                }
                held_ask &= answer.is_some() || h.held.is_empty();
                let answer = match answer {
                    Some(a) => a,
                    None => self.ask(h.ask_for(), held_ask)?,
                };
                let batch = match answer {
                    WorkResponse::Tile(a) => vec![a],
                    WorkResponse::Tiles { tiles, waited } => {
                        // Tiles that were there when asked: asking ahead pays again.
                        h.told_idle &= waited;
                        tiles
                    }
                    // The upload of the last results found nothing: now ask and wait.
                    WorkResponse::Idle { .. } if !held_ask && h.held.is_empty() && !stopping() => continue,
                    WorkResponse::Idle { retry_ms } => {
                        h.told_idle = true;
                        wait = wait.min(Duration::from_millis(retry_ms.clamp(10, 5000)));
                        break;
                    }
                };
                h.batched = batch.len() > 1;
                for a in batch {
                    h.held.push(tile_key(&a));
                    h.unrendered += tile_work(&a);
                    // A closed queue is a render loop that has ended (stopping): signing
                    // off hands these tiles back.
                    let _ = tiles.send(a);
                }
            }
            if let Some(t) = h.pending_since {
                wait = wait.min(gather.saturating_sub(t.elapsed()));
            }
            // Everything rendered by now; `ended` when the render loop has stopped.
            let mut next = done.recv_timeout(wait).map_err(|e| e == RecvTimeoutError::Disconnected);
            let ended = loop {
                match next {
                    Ok(r) => self.rendered(&mut h, r)?,
                    Err(disconnected) => break disconnected,
                }
                next = done.try_recv().map_err(|e| e == TryRecvError::Disconnected);
            };
            if ended || stopping() || h.upload_due(gather) {
                self.upload_pending(&mut h, None, false)?;
                // The upload extended every lease held.
                last_beat = Instant::now();
            }
            if ended {
                // The render loop has ended and every result it sent is uploaded.
                if stopping() {
                    self.sign_off();
                }
                return Ok(());
            }
            if last_beat.elapsed() >= self.beat {
                let drop = self.heartbeat(&h.held)?;
                self.taken_back(&mut h, drop);
                last_beat = Instant::now();
            }
        }
    }

    /// Tiles the server took back: a result waiting for its upload is forgotten here; a
    /// tile still queued or rendering, when the render loop hands it back (unrendered,
    /// if it has not begun).
    fn taken_back(&self, h: &mut Holding, keys: Vec<TileKey>) {
        for k in keys {
            if let Some(i) = h.pending.iter().position(|r| tile_key(&r.tile) == k) {
                tracing::info!(job = %k.job_id, tile = k.tile, "tile dropped by the server");
                h.pending.remove(i);
                h.held.retain(|x| *x != k);
            } else if h.held.contains(&k) {
                self.dropped.insert(k);
            }
        }
        if h.pending.is_empty() {
            h.pending_since = None;
        }
    }

    /// A tile the render loop is done with: measured, then kept for the next upload (a
    /// failure is reported at once).
    fn rendered(&self, h: &mut Holding, r: Rendered) -> Result<(), CallError> {
        let k = tile_key(&r.tile);
        h.unrendered = h.unrendered.saturating_sub(tile_work(&r.tile));
        if self.dropped.remove(&k) {
            tracing::info!(job = %k.job_id, tile = k.tile, "tile dropped by the server");
            h.held.retain(|x| *x != k);
            return Ok(());
        }
        match &r.result {
            Ok(_) => {
                h.measure(tile_work(&r.tile), r.render_ms);
                h.pending_since.get_or_insert_with(Instant::now);
                h.pending.push(r);
            }
            Err(e) => {
                h.held.retain(|x| *x != k);
                self.report_failure(&r.tile, e)?;
            }
        }
        Ok(())
    }

    /// Uploads the waiting results, asking for `want` more beside them (the answer to that
    /// ask is returned); with `hold`, the answer may wait at the server for tiles (the
    /// worker has nothing else left to render).
    fn upload_pending(
        &self,
        h: &mut Holding,
        want: Option<u64>,
        hold: bool,
    ) -> Result<Option<WorkResponse>, CallError> {
        if h.pending.is_empty() {
            return Ok(None);
        }
        let pending = std::mem::take(&mut h.pending);
        h.pending_since = None;
        let keys: HashSet<TileKey> = pending.iter().map(|r| tile_key(&r.tile)).collect();
        let results =
            pending.into_iter().filter_map(|r| Some((r.tile, encode_pixels(&r.result.ok()?), r.render_ms))).collect();
        let (next, drop) = self.upload(results, want, hold)?;
        h.held.retain(|k| !keys.contains(k));
        self.taken_back(h, drop);
        // The rest of a job that ended is not rendered.
        let ended = std::mem::take(&mut *self.ended_jobs.lock().unwrap_or_else(|e| e.into_inner()));
        if !ended.is_empty() {
            for k in h.held.iter().filter(|k| ended.contains(&k.job_id)) {
                self.dropped.insert(k.clone());
            }
        }
        Ok(next)
    }
}
