//! Tessera's job server: accepts scene uploads over REST, cuts every camera's image into
//! tiles, leases them to workers, reassembles the HDR results and serves EXR and PNG.
//! `run` wires the parts together: the state (`state`), the background tasks (`tasks`),
//! the local pool (`pool`), the router (`api`) and the listener (`listen`).
//! ARCHITECTURE.md has the map of the modules.

mod api;
mod assemble;
mod assembler;
mod auth;
mod body_pace;
mod book;
mod config;
mod credentials;
mod denoiser;
mod disk;
mod durable;
mod error;
mod files;
mod intake;
mod job;
mod job_archive;
mod list_cache;
mod listen;
mod metrics;
mod openapi;
mod pool;
mod preview;
mod probe;
mod standby;
mod state;
mod tasks;
mod tile_log;
mod tiles;
/// Public for the archive fuzz target (`server/fuzz`), which unpacks archives as an
/// upload does.
pub mod upload;
mod viewer;
mod work_wait;

use anyhow::{Context, Result};
use std::time::Duration;

// The facade: what the binary, the tests and the examples use. Everything else is the
// crate's own.
#[cfg(feature = "sim")]
pub use book::sim;
pub use config::Config;
pub use probe::probe;

use state::open_state;

use config::secs;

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
    let pool_token = credentials::new_secret()?;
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
    let (st, events) = {
        let (config, token) = (config.clone(), pool_token.clone());
        tokio::task::spawn_blocking(move || open_state(&config, Some(&token), owned)).await??
    };
    // The embedded store's banner comes once its folder is locked: whoever reads the
    // banner (a script, a test) may start another server on the same folder at once, and
    // that one must be refused, not take the folder from a server still opening it.
    if matches!(config.store, book::StoreSpec::Sqlite(_)) {
        banner();
    }
    // What the book tells (from images whose tiles all arrived before a restart on).
    let book_events = tasks::book_events(st.clone(), events);
    let expiry = tasks::lease_expiry(st.clone());
    let time_limits = tasks::time_limits(st.clone());
    let retention = (config.keep_days > 0.0)
        .then(|| tasks::retention(st.clone(), Duration::from_secs_f64(config.keep_days * 86_400.0)));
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
            tasks::shutdown_signal().await;
            st.book.waits().stop();
        }
    };
    listen::serve(&listener, app, limits, stop).await;
    drop(listener);
    st.assembler.finish().await;
    tracing::info!("stopped");
    expiry.abort();
    book_events.abort();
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
