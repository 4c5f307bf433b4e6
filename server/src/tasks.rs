//! The server's background tasks, each a named loop over the shared state: the book's
//! events (`book_events`: assembly, previews, metrics, the job and worker log lines), lease expiry
//! (`lease_expiry`), time limits and re-planning (`time_limits`), retention
//! (`retention`), and the stop signal they all end at (`shutdown_signal`). Each sends
//! its work to the book's thread and awaits it.

use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;

use crate::book::{BookEvent, BookEvents, WorkerLeft};
use crate::state::AppState;

/// Acts on what the book tells, in the order it happened: an image complete is
/// assembled, a removed job's previews are dropped, what passes through the farm is
/// counted. The only place these happen.
pub fn book_events(st: Arc<AppState>, mut events: BookEvents) -> JoinHandle<()> {
    tokio::spawn(async move {
        while let Some(e) = events.recv().await {
            match e {
                BookEvent::ImageComplete { job, image } => st.assembler.spawn(job, image),
                BookEvent::JobRemoved(job) => {
                    tracing::info!(job = %job, "job deleted");
                    st.previews.forget(&job)
                }
                // Logged by its handler, with its tiles and warnings.
                BookEvent::JobSubmitted { upload_bytes, .. } => st.metrics.job_uploaded(upload_bytes),
                BookEvent::JobStarted(job) => tracing::info!(job = %job, "job started"),
                BookEvent::JobPriority { job, priority } => {
                    tracing::info!(job = %job, priority, "job priority changed")
                }
                BookEvent::TileStored { bytes, render, round_trip, work } => {
                    st.metrics.tile_done(bytes, render, round_trip, work)
                }
                BookEvent::JobEnded { job, state } => {
                    tracing::info!(job = %job, "job {}", state.as_str());
                    st.metrics.job_ended(state)
                }
                BookEvent::TileFailed => st.metrics.tile_failed(),
                BookEvent::LeasesExpired(n) => {
                    tracing::warn!("{n} tiles lost their lease and were queued again");
                    st.metrics.leases_expired(n);
                }
                BookEvent::WorkerGone { worker, why, handed_back } => {
                    match why {
                        WorkerLeft::SignedOff => tracing::info!(worker = %worker, handed_back, "worker signed off"),
                        WorkerLeft::Forgotten => tracing::info!(worker = %worker, "worker forgotten after its silence"),
                    }
                    st.metrics.worker_gone(why);
                }
            }
        }
    })
}

/// Takes back the tiles whose lease ran out, four times a lease. A tick far later than
/// asked means the process was stopped meanwhile: leases do not run out for time the
/// server itself was away, so they are extended by that.
pub fn lease_expiry(st: Arc<AppState>) -> JoinHandle<()> {
    let period = (st.book.lease_duration() / 4).max(Duration::from_millis(25));
    tokio::spawn(async move {
        let mut last = Instant::now();
        loop {
            tokio::time::sleep(period).await;
            let gap = last.elapsed();
            last = Instant::now();
            if gap > period * 4 {
                let away = gap - period;
                tracing::warn!("the server was not running for {away:?}; leases are extended by that");
                let _ = st.book.call(move |b| b.extend_leases(away)).await;
            }
            // What it takes back is the book's events.
            let _ = st.book.call(|b| b.expire()).await;
        }
    })
}

/// Ends images whose time limit is up, on a tick of its own far shorter than a lease,
/// and plans again a round whose planning failed to commit when its last tile came.
pub fn time_limits(st: Arc<AppState>) -> JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            // The images this completes are the book's events.
            if let Err(e) = st.book.call(|b| b.advance_adaptive()).await.and_then(|r| r) {
                tracing::error!("cannot stop the images whose time is up: {e:#}");
            }
        }
    })
}

/// Removes jobs that ended more than `age` ago (`--keep-days`): often enough that a job
/// goes soon after its time, never busier than once a second.
pub fn retention(st: Arc<AppState>, age: Duration) -> JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            match st.book.call(move |b| b.remove_ended_before(age)).await {
                Ok(Err(e)) => tracing::error!("retention: {e:#}"),
                Err(e) => tracing::error!("retention: {e}"),
                Ok(Ok(_)) => {}
            }
            tokio::time::sleep((age / 4).clamp(Duration::from_secs(1), Duration::from_secs(60))).await;
        }
    })
}

/// Ctrl-C or SIGTERM (what `docker stop` and process managers send).
pub async fn shutdown_signal() {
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
