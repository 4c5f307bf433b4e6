//! Tessera's job server: accepts scene uploads over REST, cuts every camera's image into
//! tiles, leases them to workers, reassembles the HDR results and serves EXR and PNG.
//!
//! Modules: `api` (routes and handlers), `upload` (multipart and archives → validated
//! files), `tiles` (tile planning), `scheduler` (job/tile state machines and leases),
//! `store` (SQLite + content-addressed files), `assemble` (tiles → images), `pool`
//! (local worker processes), `error` (the JSON error type).

pub mod api;
pub mod assemble;
pub mod error;
pub mod pool;
pub mod scheduler;
pub mod store;
pub mod tiles;
pub mod upload;

use anyhow::{Context, Result};
use clap::Parser;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use scheduler::Scheduler;
use store::{JobState, Store};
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
    /// Local worker processes to start (0: only external workers).
    #[arg(long, env = "TESSERA_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Threads per local worker (default: all cores).
    #[arg(long, env = "TESSERA_THREADS")]
    pub threads: Option<usize>,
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
}

pub struct AppState {
    pub store: Arc<Store>,
    sched: Mutex<Scheduler>,
    pub limits: Limits,
    pub config_tile_size: u32,
    /// Serialises job-number allocation.
    pub submit_lock: Mutex<()>,
}

impl AppState {
    pub fn sched(&self) -> MutexGuard<'_, Scheduler> {
        self.sched.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Assembles a complete image off the request path; marks the job done or failed.
    pub fn spawn_assembly(self: &Arc<Self>, job: String, image: u32) {
        let st = self.clone();
        tokio::task::spawn_blocking(move || {
            let (info, tiles) = {
                let s = st.sched();
                let Some(j) = s.jobs.get(&job) else { return };
                let tiles: Vec<_> = j.tiles.iter().filter(|t| t.rec.image == image).map(|t| t.rec).collect();
                (j.rec.images[image as usize].clone(), tiles)
            };
            let result = assemble::assemble_image(&st.store, &job, &info, &tiles);
            match result {
                Ok(()) => {
                    let done = st.sched().image_assembled(&job, image, Instant::now());
                    if done {
                        if let Err(e) = st.store.set_job_state(&job, JobState::Done, None) {
                            tracing::error!(job = %job, "cannot record completion: {e:#}");
                        }
                        tracing::info!(job = %job, "job done");
                    }
                }
                Err(e) => {
                    let msg = format!("assembling image `{}` failed: {e:#}", info.name);
                    tracing::error!(job = %job, "{msg}");
                    st.sched().fail_job(&job, &msg);
                    let _ = st.store.set_job_state(&job, JobState::Failed, Some(&msg));
                }
            }
        });
    }
}

/// Opens the store, reloads every job (tiles in flight go back to the queue, finished
/// tiles stay finished), and finishes assembling images whose tiles were all in.
/// (job id, image index) of images whose tiles are all in but that were not assembled.
pub type PendingAssembly = Vec<(String, u32)>;

pub fn open_state(config: &Config) -> Result<(Arc<AppState>, PendingAssembly)> {
    let store = Arc::new(Store::open(&config.data)?);
    let mut sched = Scheduler::new(Duration::from_millis(config.lease_ms.max(100)));
    let mut pending = Vec::new();
    for (rec, tiles) in store.load_all()? {
        if rec.state == JobState::Running || rec.state == JobState::Queued {
            for (i, _) in rec.images.iter().enumerate() {
                let img_tiles: Vec<_> = tiles.iter().filter(|t| t.image == i as u32).collect();
                if !img_tiles.is_empty() && img_tiles.iter().all(|t| t.done) {
                    pending.push((rec.id.clone(), i as u32));
                }
            }
        }
        sched.add_job(rec, tiles);
    }
    let st = Arc::new(AppState {
        store,
        sched: Mutex::new(sched),
        limits: Limits {
            max_upload_bytes: config.max_upload_mb.saturating_mul(1 << 20),
            max_job_bytes: config.max_job_mb.saturating_mul(1 << 20),
            max_files: 100_000,
        },
        config_tile_size: config.tile_size,
        submit_lock: Mutex::new(()),
    });
    Ok((st, pending))
}

/// Runs the server until ctrl-c.
pub async fn run(config: Config) -> Result<()> {
    if config.workers > 0 {
        let bin = pool::worker_binary();
        anyhow::ensure!(
            bin.exists(),
            "the local worker pool needs {} (build it with `cargo build --release`, set TESSERA_WORKER_BIN, \
             or run with --workers 0 and start tessera-worker processes yourself)",
            bin.display()
        );
    }
    let (st, pending) = open_state(&config)?;
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("cannot listen on {}", config.listen))?;
    let addr = listener.local_addr()?;
    println!("tessera-server listening on http://{addr} (data in {})", config.data.display());
    // Images whose tiles all arrived before a restart.
    for (job, image) in pending {
        st.spawn_assembly(job, image);
    }
    let expiry = {
        let st = st.clone();
        let period = (st.sched().lease / 4).max(Duration::from_millis(25));
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(period).await;
                let n = st.sched().expire(Instant::now());
                if n > 0 {
                    tracing::warn!("{n} tiles lost their lease and were queued again");
                }
            }
        })
    };
    let pool = (config.workers > 0).then(|| {
        let url = format!("http://{addr}");
        let cache = config.data.join("worker-cache");
        tokio::spawn(pool::run_pool(config.workers, config.threads, url, cache))
    });
    let app = api::router(st.clone());
    axum::serve(listener, app).with_graceful_shutdown(shutdown_signal()).await?;
    expiry.abort();
    if let Some(p) = pool {
        p.abort();
        let _ = p.await;
    }
    Ok(())
}

/// Ctrl-C or SIGTERM (what `docker stop` and process managers send).
async fn shutdown_signal() {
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
