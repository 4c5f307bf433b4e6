//! Tessera's job server: accepts scene uploads over REST, cuts every camera's image into
//! tiles, leases them to workers, reassembles the HDR results and serves EXR and PNG.
//!
//! Modules: `api` (routes and handlers), `auth` (tokens, callers, worker secrets),
//! `listen` (connections: limits and timeouts), `metrics` (Prometheus), `book` (the job book: the one owner of job,
//! tile and worker state, over SQLite or PostgreSQL), `job` (the domain types), `files` (the data
//! folder), `upload` (multipart and archives → checked files), `tiles` (tile planning
//! and the job caps), `assemble` (tiles → images), `preview` (bounded previews of
//! unfinished images), `pool` (local worker processes), `standby` (a server waiting for
//! the store another one owns), `work_wait` (idle workers' requests held until tiles are
//! queued), `error` (the JSON error type).

pub mod api;
pub mod assemble;
pub mod auth;
pub mod body_pace;
pub mod book;
pub mod disk;
pub mod error;
pub mod files;
pub mod job;
pub mod listen;
pub mod metrics;
pub mod openapi;
pub mod pool;
pub mod preview;
pub mod standby;
pub mod tile_log;
pub mod tiles;
pub mod upload;
pub mod work_wait;

use anyhow::{Context, Result};
use clap::Parser;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use book::{AssemblyInput, JobBook, PendingAssembly};
use files::DataDir;
use tiles::JobCaps;
use upload::Limits;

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

/// `--probe`: whether the server listening at `listen` answers its health check.
pub fn probe(listen: SocketAddr) -> Result<()> {
    let mut addr = listen;
    if addr.ip().is_unspecified() {
        addr.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
    }
    let url = format!("http://{addr}/api/v1/health");
    let agent = tessera_client::agent(Duration::from_secs(5), Duration::from_secs(5));
    tessera_client::answer(agent.get(&url).call()).map_err(|e| anyhow::anyhow!("{url}: {e}"))?;
    Ok(())
}

pub struct AppState {
    pub book: JobBook,
    pub tokens: auth::Tokens,
    /// Serving beyond loopback without tokens (`--insecure`): the dashboard says so.
    pub insecure: bool,
    /// Listening beyond loopback. On loopback, routes whose credential is not configured
    /// answer only to loopback host names (`auth::same_origin`).
    pub exposed: bool,
    pub limits: Limits,
    pub caps: JobCaps,
    pub config_tile_size: u32,
    pub previews: preview::Previews,
    pub lists: api::ListCache,
    pub metrics: metrics::Metrics,
    /// The data folder's free space (new jobs are refused when it is low).
    pub disk: disk::DiskWatch,
    /// What assemblies running at once may take: each waits for its share.
    pub assembly_memory: assemble::MemoryBudget,
    /// Assemblies running, awaited at shutdown (their outputs are being written).
    assemblies: std::sync::Mutex<tokio::task::JoinSet<()>>,
}

impl AppState {
    pub fn files(&self) -> &DataDir {
        self.book.files()
    }

    /// Assembles a complete image off the request path; the book marks it (and the job,
    /// when it was the last) done, or the job failed.
    pub fn spawn_assembly(self: &Arc<Self>, job: String, image: u32) {
        let st = self.clone();
        let mut running = self.assemblies.lock().unwrap_or_else(|e| e.into_inner());
        while running.try_join_next().is_some() {}
        running.spawn_blocking(move || {
            let Some(input) = st.book.assembly_input(&job, image) else { return };
            let info = match &input {
                AssemblyInput::Tiles(info, _) | AssemblyInput::Adaptive(info, _) => info,
            };
            let _memory = st.assembly_memory.take(assemble::memory_of(info));
            let (info, written) = match input {
                AssemblyInput::Tiles(info, tiles) => {
                    let r = assemble::assemble_image(st.files(), &job, image, &info, &tiles);
                    (info, r)
                }
                AssemblyInput::Adaptive(info, sums) => {
                    let r = assemble::write_outputs(st.files(), &job, &info, &sums.image());
                    (info, r)
                }
            };
            let result = written.and_then(|()| st.book.image_assembled(&job, image).map_err(anyhow::Error::from));
            if result.is_ok() {
                st.previews.forget(&job);
            }
            match result {
                Ok(true) => tracing::info!(job = %job, "job done"),
                Ok(false) => tracing::info!(job = %job, image = %info.name, "image assembled"),
                Err(e) => {
                    let msg = format!("assembling image `{}` failed: {e:#}", info.name);
                    tracing::error!(job = %job, "{msg}");
                    if let Err(e) = st.book.assembly_failed(&job, &msg) {
                        tracing::error!(job = %job, "cannot record the failure: {e:#}");
                    }
                }
            }
        });
    }
}

/// The tokens a configuration names, checked.
pub struct ConfiguredTokens {
    pub clients: Vec<String>,
    pub admins: Vec<String>,
    pub workers: Vec<String>,
}

impl ConfiguredTokens {
    pub fn of(config: &Config) -> Result<ConfiguredTokens> {
        Ok(ConfiguredTokens {
            clients: auth::token_list(&config.token, config.token_file.as_deref()).context("--token")?,
            admins: auth::token_list(&config.admin_token, None).context("--admin-token")?,
            workers: auth::token_list(&config.worker_token, None).context("--worker-token")?,
        })
    }
}

/// Opens the store (unless `owned` is one already opened, its lock held), the data
/// folder (locking it, with the embedded store) and the job book on them. `pool_token`
/// is the worker token the local pool's workers register with.
pub fn open_state(
    config: &Config,
    pool_token: Option<&str>,
    owned: Option<Box<dyn book::Store>>,
) -> Result<(Arc<AppState>, PendingAssembly)> {
    let t = ConfiguredTokens::of(config)?;
    let exposed = !config.listen.ip().is_loopback();
    auth::check_exposure(
        config.listen,
        !t.clients.is_empty() || !t.admins.is_empty(),
        !t.workers.is_empty(),
        config.insecure,
    )?;
    let tokens = auth::Tokens::new(&t.clients, &t.admins, &t.workers, pool_token);
    if !exposed && tokens.clients_need_token() && tokens.registration_open() {
        tracing::warn!(
            "client tokens but no --worker-token: anyone on this machine may register as a worker (and read \
             bundles); worker routes answer only to loopback names"
        );
    }
    let insecure = exposed && (!tokens.clients_need_token() || t.workers.is_empty());
    let embedded = matches!(config.store, book::StoreSpec::Sqlite(_));
    // PostgreSQL's lock first: only the store's owner opens (and cleans) the folder.
    let owned = match owned {
        Some(s) => Some(s),
        None if !embedded => Some(book::open_store(&config.store, &config.data.join("tessera.sqlite"))?),
        None => None,
    };
    let files = Arc::new(DataDir::open_with(&config.data, embedded)?);
    let store = match owned {
        Some(s) => s,
        None => book::open_store(&config.store, &files.database_path())?,
    };
    let (book, pending) = JobBook::open(
        files,
        store,
        Duration::from_millis(config.lease_ms.max(100)),
        config.keep_tiles,
        config.max_adaptive_pixels,
    )?;
    // Half the connections at most to idle workers' held requests: the other half for
    // uploads and clients.
    book.waits().set_max_parked(config.max_connections.max(1) / 2);
    let st = Arc::new(AppState {
        book,
        exposed,
        tokens,
        insecure,
        limits: Limits {
            max_upload_bytes: config.max_upload_mb.saturating_mul(1 << 20),
            max_job_bytes: config.max_job_mb.saturating_mul(1 << 20),
            max_files: 100_000,
            max_scene_bytes: config.max_scene_mb.saturating_mul(1 << 20),
            max_unpack_ratio: config.max_unpack_ratio.max(1),
            max_texture_bytes: config.max_texture_mb.saturating_mul(1 << 20),
        },
        caps: JobCaps {
            max_pixel_samples: config.max_pixel_samples,
            max_tiles: config.max_tiles,
            min_tile_side: config.min_tile_size.max(1),
            max_assembly_bytes: config.max_assembly_mb.saturating_mul(1 << 20),
        },
        assembly_memory: assemble::MemoryBudget::new(config.max_assembly_mb.saturating_mul(1 << 20)),
        config_tile_size: config.tile_size,
        previews: preview::Previews::default(),
        lists: api::ListCache::new(config.max_list_rate),
        metrics: Default::default(),
        disk: disk::DiskWatch::new(config.data.clone(), config.min_free_mb.saturating_mul(1 << 20)),
        assemblies: Default::default(),
    });
    Ok((st, pending))
}

/// Runs the server until ctrl-c or SIGTERM.
pub async fn run(config: Config) -> Result<()> {
    if config.workers > 0 {
        let bin = pool::worker_binary();
        anyhow::ensure!(
            bin.exists(),
            "the local worker pool needs {} (build it with `cargo build --release --workspace`, set TESSERA_WORKER_BIN, \
             or run with --workers 0 and start tessera-worker processes yourself)",
            bin.display()
        );
    }
    // The local pool's workers register with a token of their own, made here, so that
    // the operator's worker token need not be handed to child processes.
    let pool_token = auth::new_secret()?;
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("cannot listen on {}", config.listen))?;
    let addr = listener.local_addr()?;
    let banner =
        || println!("tessera-server listening on http://{addr} (data in {}, {})", config.data.display(), config.store);
    let limits = listen::ConnLimits {
        max_connections: config.max_connections.max(1),
        header_timeout: secs(config.header_timeout_secs),
    };
    // With PostgreSQL, another server may own the store: wait as its standby.
    // (A standby answers on the address its banner gives while it waits.)
    let owned = match &config.store {
        book::StoreSpec::Postgres(_) => {
            banner();
            match standby::wait_for_store(&config.store, &listener, limits).await? {
                Some(store) => Some(store),
                None => return Ok(()),
            }
        }
        book::StoreSpec::Sqlite(_) => None,
    };
    // Opening the store blocks (and PostgreSQL's blocking client must not run on an
    // async thread), as every store call does: each runs on a blocking thread.
    let (st, pending) = {
        let (config, token) = (config.clone(), pool_token.clone());
        tokio::task::spawn_blocking(move || open_state(&config, Some(&token), owned)).await??
    };
    // The embedded store's banner comes once its folder is locked: whoever reads the
    // banner (a script, a test) may start another server on the same folder at once, and
    // that one must be refused, not take the folder from a server still opening it.
    if matches!(config.store, book::StoreSpec::Sqlite(_)) {
        banner();
    }
    // Images whose tiles all arrived before a restart.
    for (job, image) in pending {
        st.spawn_assembly(job, image);
    }
    let expiry = {
        let st = st.clone();
        let period = (st.book.lease_duration() / 4).max(Duration::from_millis(25));
        tokio::spawn(async move {
            let mut last = std::time::Instant::now();
            loop {
                tokio::time::sleep(period).await;
                // A tick far later than asked means the process was stopped meanwhile:
                // leases do not run out for time the server itself was away.
                let gap = last.elapsed();
                last = std::time::Instant::now();
                if gap > period * 4 {
                    let away = gap - period;
                    tracing::warn!("the server was not running for {away:?}; leases are extended by that");
                    st.book.extend_leases(away);
                }
                let book = st.clone();
                let n = tokio::task::spawn_blocking(move || book.book.expire()).await.unwrap_or(0);
                if n > 0 {
                    tracing::warn!("{n} tiles lost their lease and were queued again");
                }
            }
        })
    };
    // Time limits end on time: a tick of its own, far shorter than the lease's. It also
    // plans again a round whose planning failed to commit when its last tile came.
    let time_limits = {
        let st = st.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(100)).await;
                let book = st.clone();
                match tokio::task::spawn_blocking(move || book.book.advance_adaptive()).await {
                    Ok(Ok(done)) => {
                        for (job, image) in done {
                            st.spawn_assembly(job, image);
                        }
                    }
                    Ok(Err(e)) => tracing::error!("cannot stop the images whose time is up: {e:#}"),
                    Err(e) => tracing::error!("the time-limit tick failed: {e}"),
                }
            }
        })
    };
    let retention = (config.keep_days > 0.0).then(|| {
        let st = st.clone();
        let age = Duration::from_secs_f64(config.keep_days * 86_400.0);
        tokio::spawn(async move {
            loop {
                let book = st.clone();
                match tokio::task::spawn_blocking(move || book.book.remove_ended_before(age)).await {
                    Ok(Err(e)) => tracing::error!("retention: {e:#}"),
                    Err(e) => tracing::error!("retention: {e}"),
                    Ok(Ok(_)) => {}
                }
                // Often enough that a job is removed soon after its time, never busier than 1/s.
                tokio::time::sleep((age / 4).clamp(Duration::from_secs(1), Duration::from_secs(60))).await;
            }
        })
    });
    let pool = (config.workers > 0).then(|| {
        let url = format!("http://{addr}");
        let cache = config.data.join("worker-cache");
        let cache = pool::Cache { dir: cache, mb: config.worker_cache_mb };
        tokio::spawn(pool::run_pool(config.workers, config.threads, url, cache, pool_token))
    });
    let pace = body_pace::BodyPace { grace: secs(config.body_grace_secs), min_rate: config.min_body_rate };
    let app = api::with_request_log(
        api::router(st.clone())
            .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(secs(config.body_timeout_secs)))
            .layer(axum::middleware::from_fn(move |req, next| body_pace::pace_bodies(pace, req, next))),
    );
    // SIGTERM: no new connections, requests in flight finish (their writes included),
    // then the assemblies still running finish writing their outputs.
    // Held requests for work answer at once then, so that they do not hold it up.
    let stop = {
        let st = st.clone();
        async move {
            shutdown_signal().await;
            st.book.waits().stop();
        }
    };
    listen::serve(&listener, app, limits, stop).await;
    drop(listener);
    let running = std::mem::take(&mut *st.assemblies.lock().unwrap_or_else(|e| e.into_inner()));
    running.join_all().await;
    tracing::info!("stopped");
    expiry.abort();
    time_limits.abort();
    if let Some(r) = retention {
        r.abort();
    }
    if let Some(p) = pool {
        p.abort();
        let _ = p.await;
    }
    Ok(())
}

fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s.max(0.1)).unwrap_or(Duration::from_secs(3600))
}

/// Ctrl-C or SIGTERM (what `docker stop` and process managers send).
pub(crate) async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
