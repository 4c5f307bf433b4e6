//! A server waiting for the store: while another server owns the PostgreSQL store (holds
//! its lock), this one listens and answers every route with 503 `standby` (workers and
//! clients with a list of servers try the next one; a load balancer's readiness check,
//! `/api/v1/health`, takes it out of rotation), and tries the lock twice a second. When
//! the owner's connection goes (it stopped, crashed or lost the database), the lock goes
//! with it, and the first standby to take it opens the book and serves.

use axum::extract::RawQuery;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use std::time::Duration;
use tokio::net::TcpListener;

use crate::book::{open_store, Store, StoreHeld, StoreSpec};
use crate::error::ApiError;
use crate::listen::{self, ConnLimits};
use tessera_proto::rest::Health;

/// How often a standby tries the store's lock.
const RETRY: Duration = Duration::from_millis(500);

/// Serves standby answers on `listener` until this server owns the store (returned) or
/// SIGTERM comes first (`None`). Errors other than "another server holds it" end it.
pub async fn wait_for_store(
    spec: &StoreSpec,
    listener: &TcpListener,
    limits: ConnLimits,
) -> anyhow::Result<Option<Box<dyn Store>>> {
    let first = try_open(spec.clone()).await?;
    if let Some(store) = first {
        return Ok(Some(store));
    }
    tracing::info!(store = %spec, "another server owns the store; waiting as its standby");
    let (tx, rx) = tokio::sync::oneshot::channel();
    let spec2 = spec.clone();
    let poll = tokio::spawn(async move {
        loop {
            tokio::time::sleep(RETRY).await;
            match try_open(spec2.clone()).await {
                Ok(None) => continue,
                other => {
                    let _ = tx.send(other);
                    return;
                }
            }
        }
    });
    let mut rx = rx;
    let mut got = None;
    let stop = async {
        tokio::select! {
            r = &mut rx => got = r.ok(),
            _ = crate::tasks::shutdown_signal() => {}
        }
    };
    listen::serve(listener, router(), limits, stop).await;
    poll.abort();
    match got {
        Some(Ok(Some(store))) => {
            tracing::info!(store = %spec, "this server owns the store now: taking over");
            Ok(Some(store))
        }
        Some(Err(e)) => Err(e),
        Some(Ok(None)) | None => Ok(None),
    }
}

/// The store, or `None` while another server holds it.
async fn try_open(spec: StoreSpec) -> anyhow::Result<Option<Box<dyn Store>>> {
    let unused = std::path::PathBuf::new();
    match tokio::task::spawn_blocking(move || open_store(&spec, &unused)).await? {
        Ok(store) => Ok(Some(store)),
        Err(e) if e.is::<StoreHeld>() => Ok(None),
        Err(e) => Err(e),
    }
}

/// Every route answers 503 `standby`; `/api/v1/health` answers 503 too (not ready),
/// and 200 with `?live` (alive: a liveness check must not restart a standby).
pub fn router() -> Router {
    Router::new().route("/api/v1/health", get(health)).fallback(refuse)
}

async fn health(RawQuery(q): RawQuery) -> Response {
    let live = q.is_some_and(|q| q.split('&').any(|p| p == "live" || p.starts_with("live=")));
    let body =
        Json(Health { ok: false, auth: false, insecure: false, standby: true, disk_free_mb: 0, disk_low: false });
    let status = if live { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, [(header::RETRY_AFTER, "1")], body).into_response()
}

async fn refuse() -> Response {
    let e = ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        "standby",
        "this server is a standby: another tessera-server owns the store; ask another server, or again shortly",
    );
    let mut r = e.into_response();
    r.headers_mut().insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
    r
}
