//! The server's background tasks, each a named loop over the shared state: lease expiry
//! (`lease_expiry`), time limits and re-planning (`time_limits`), retention
//! (`retention`), and the stop signal they all end at (`shutdown_signal`). Each store
//! call runs on a blocking thread.

use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;

use crate::state::AppState;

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
                st.book.extend_leases(away);
            }
            let book = st.clone();
            let n = tokio::task::spawn_blocking(move || book.book.expire()).await.unwrap_or(0);
            if n > 0 {
                tracing::warn!("{n} tiles lost their lease and were queued again");
            }
        }
    })
}

/// Ends images whose time limit is up, on a tick of its own far shorter than a lease,
/// and plans again a round whose planning failed to commit when its last tile came;
/// the images this completes are assembled.
pub fn time_limits(st: Arc<AppState>) -> JoinHandle<()> {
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
}

/// Removes jobs that ended more than `age` ago (`--keep-days`): often enough that a job
/// goes soon after its time, never busier than once a second.
pub fn retention(st: Arc<AppState>, age: Duration) -> JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            let book = st.clone();
            match tokio::task::spawn_blocking(move || book.book.remove_ended_before(age)).await {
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
