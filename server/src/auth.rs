//! Who may call what, as layers in front of the handlers (the credentials themselves are
//! `credentials`'s): client tokens (each owns the jobs it submitted), the admin token
//! (every job, the workers list), worker tokens (registration) and each registered
//! worker's own secret (every later worker call). Tokens are kept only as SHA-256
//! hashes and compared in constant time; a job's owner is stored as its token's hash.
//!
//! With no client or admin token configured, every caller is the admin: the server then
//! listens on loopback only unless started `--insecure` (`check_exposure`). With no
//! worker token configured, anyone who can reach the server may register; each
//! registered worker still needs its own secret for every later call.

use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::collections::HashMap;
use std::sync::Arc;

use crate::credentials::bearer;
use crate::error::{ApiError, PathParams};
use crate::state::AppState;

/// A refusal made before the handler read the body. What the client is still sending is
/// read and dropped first (up to 1 MiB, for at most 2 s, while bytes keep coming): a
/// socket closed with unread bytes is reset, and the client would see a broken pipe
/// instead of this answer. A body that pauses for 250 ms is not waited for, and at most
/// `MAX_DRAINS` refusals drain at once (the rest answer at once): a caller without
/// credentials cannot hold connections by sending slowly.
async fn refuse(req: Request, e: ApiError) -> Response {
    use http_body_util::BodyExt;
    static DRAINS: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(MAX_DRAINS);
    if let Ok(_permit) = DRAINS.try_acquire() {
        let mut body = req.into_body();
        let (total, pause) = (std::time::Duration::from_secs(2), std::time::Duration::from_millis(250));
        let until = tokio::time::Instant::now() + total;
        let mut left = 1usize << 20;
        while left > 0 {
            let next = tokio::time::timeout_at(until.min(tokio::time::Instant::now() + pause), body.frame());
            match next.await {
                Ok(Some(Ok(frame))) => left = left.saturating_sub(frame.data_ref().map_or(0, |d| d.len())),
                _ => break,
            }
        }
    }
    e.into_response()
}

/// A new job while the disk is low: 507 (`disk`), its body drained as a refusal's is, so
/// that a client still sending it reads the answer rather than a broken pipe.
pub async fn refuse_jobs_when_disk_low(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    // A submission, a re-run or a requeue: each makes a job that will write tiles and outputs.
    let path = req.uri().path();
    let new_job = path == "/api/v1/jobs"
        || (path.starts_with("/api/v1/jobs/") && (path.ends_with("/rerun") || path.ends_with("/requeue")));
    if req.method() == axum::http::Method::POST && new_job {
        if let Err(e) = st.disk.refuse_if_low() {
            return refuse(req, e).await;
        }
    }
    next.run(req).await
}

/// Refusals draining their bodies at once.
const MAX_DRAINS: usize = 32;

/// Job routes: the caller goes into the request's extensions, or 401 before the handler.
pub async fn require_client(State(st): State<Arc<AppState>>, mut req: Request, next: Next) -> Response {
    match st.tokens.caller(req.headers()) {
        Ok(c) => {
            req.extensions_mut().insert(c);
            next.run(req).await
        }
        Err(e) => refuse(req, e).await,
    }
}

/// Admin routes (the workers list): the admin token, or 401/403.
pub async fn require_admin(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    match st.tokens.caller(req.headers()) {
        Ok(c) if c.admin => next.run(req).await,
        Ok(_) => refuse(req, ApiError::forbidden("this route needs the admin token")).await,
        Err(e) => refuse(req, e).await,
    }
}

/// /metrics: a metrics token or the admin token (`Tokens::check_scrape`), or 401/403.
pub async fn require_scrape(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    match st.tokens.check_scrape(req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => refuse(req, e).await,
    }
}

/// Registration: the worker token (unless none is configured), checked before the body
/// is read, so that a caller without it cannot hold a connection by sending slowly.
pub async fn require_registration(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    match st.tokens.check_registration(req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => refuse(req, e).await,
    }
}

/// Worker routes (`/workers/{wid}/…`): the bearer must be that worker's own secret.
pub async fn require_worker(
    State(st): State<Arc<AppState>>,
    PathParams(params): PathParams<HashMap<String, String>>,
    req: Request,
    next: Next,
) -> Response {
    let Some(wid) = params.get("wid") else {
        return refuse(req, ApiError::internal("a worker route without {wid}")).await;
    };
    let Some(secret) = bearer(req.headers()) else {
        let e = ApiError::unauthorized("worker calls need the worker's secret: `Authorization: Bearer SECRET`");
        return refuse(req, e).await;
    };
    match st.book.authenticate_worker(wid, secret) {
        Ok(()) => next.run(req).await,
        Err(e) => refuse(req, ApiError::from(e)).await,
    }
}

/// Every route: a request from another site's page is refused (403) before anything
/// runs. Browsers send `Origin` with every cross-origin request that could change state
/// (and with `fetch` reads); one that does not name the host the request was sent to
/// comes from a page of another origin. On a loopback address, a route whose credential
/// is not configured (no client token for job routes, no worker token for registration,
/// worker calls and bundles) needs a loopback `Host` too: a page that made its own name
/// resolve to 127.0.0.1 (DNS rebinding) sends its own name. Where the credential is
/// configured, the bearer header is the guard: a page of another origin cannot make a
/// browser send it.
pub async fn same_origin(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let headers = req.headers();
    let host = headers.get(axum::http::header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("");
    let mut refusal = None;
    if let Some(origin) = headers.get(axum::http::header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("null");
        let authority = origin.split_once("://").map(|(_, a)| a).unwrap_or("");
        if authority.is_empty() || !authority.eq_ignore_ascii_case(host) {
            refusal = Some(ApiError::forbidden(format!(
                "requests from pages of another origin ({origin}) are refused; this server is {host}"
            )));
        }
    }
    // Two headers could each pass one check: `Host` is one value or none.
    if refusal.is_none() && headers.get_all(axum::http::header::HOST).iter().nth(1).is_some() {
        refusal = Some(ApiError::bad_request("a request carries one Host header; this one carries several"));
    }
    if refusal.is_none() && !st.exposed {
        let (open, flag) = match Guard::of(req.uri().path()) {
            Guard::Worker => (st.tokens.registration_open(), "--worker-token"),
            Guard::Scrape => (!st.tokens.scrape_needs_token(), "--metrics-token"),
            Guard::Client => (!st.tokens.clients_need_token(), "--token"),
        };
        if open && !is_loopback_host(host) {
            refusal = Some(ApiError::forbidden(format!(
                "this server answers this route only to loopback names, since it has no {flag} (Host `{host}`); \
                 start it with {flag} to serve other names"
            )));
        }
    }
    match refusal {
        Some(e) => refuse(req, e).await,
        None => next.run(req).await,
    }
}

/// Which credential guards a route: workers' (registration, the worker routes, bundles)
/// or clients' (everything else; routes open to all are harmless to read from any name).
#[derive(Debug, PartialEq, Eq)]
enum Guard {
    Worker,
    /// /metrics: its own token, or the admin's.
    Scrape,
    Client,
}

impl Guard {
    fn of(path: &str) -> Guard {
        // `GET /api/v1/workers` (the admin's list) shares registration's path: it falls
        // under both rules, which is only stricter.
        let worker =
            path.starts_with("/api/v1/workers/") || path == "/api/v1/workers" || path.starts_with("/api/v1/bundles/");
        if worker {
            Guard::Worker
        } else if path == "/metrics" {
            Guard::Scrape
        } else {
            Guard::Client
        }
    }
}

/// `localhost`, `127.x.y.z` or `[::1]`, with or without a port.
fn is_loopback_host(host: &str) -> bool {
    let name = match host.strip_prefix('[') {
        Some(rest) => rest.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(h, _)| h),
    };
    name.eq_ignore_ascii_case("localhost") || name.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_hosts_are_told_apart() {
        for h in ["localhost", "localhost:8080", "127.0.0.1:9", "127.1.2.3", "[::1]:8080", "LOCALHOST"] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in ["", "evil.example", "evil.example:8080", "10.0.0.1:8080", "localhost.evil.example", "[::2]:80"] {
            assert!(!is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn worker_calls_and_bundles_are_guarded_by_the_worker_credential() {
        for p in ["/api/v1/workers", "/api/v1/workers/w1/work", "/api/v1/bundles/ab", "/api/v1/workers/"] {
            assert_eq!(Guard::of(p), Guard::Worker, "{p}");
        }
        for p in ["/api/v1/jobs", "/api/v1/workersx", "/", "/api/v1/bundles", "/metricsx"] {
            assert_eq!(Guard::of(p), Guard::Client, "{p}");
        }
        // /metrics by its own credential (a metrics token, or the admin's).
        assert_eq!(Guard::of("/metrics"), Guard::Scrape);
    }
}
