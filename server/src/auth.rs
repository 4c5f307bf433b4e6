//! Who may call what: client tokens (each owns the jobs it submitted), the admin token
//! (every job, the workers list), worker tokens (registration) and each registered
//! worker's own secret (every later worker call). Tokens are kept only as SHA-256
//! hashes and compared in constant time; a job's owner is stored as its token's hash.
//!
//! With no client or admin token configured, every caller is the admin: the server then
//! listens on loopback only unless started `--insecure` (`check_exposure`). With no
//! worker token configured, anyone who can reach the server may register; each
//! registered worker still needs its own secret for every later call.

use anyhow::{bail, Result};
use axum::extract::{Request, State};
use axum::http::header::AUTHORIZATION;
use axum::http::HeaderMap;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use subtle::ConstantTimeEq;

use crate::error::{ApiError, PathParams};
use crate::AppState;

/// A token's SHA-256: what the server keeps of it.
pub type TokenHash = [u8; 32];

pub fn hash_token(token: &str) -> TokenHash {
    Sha256::digest(token.as_bytes()).into()
}

/// Whether `h` is one of `set`, in time that does not depend on where they differ
/// (every entry is compared; the set's size is not a secret).
fn contains(set: &[TokenHash], h: &TokenHash) -> bool {
    set.iter().fold(subtle::Choice::from(0), |acc, k| acc | k.ct_eq(h)).into()
}

/// A fresh secret: 32 random bytes in hex.
pub fn new_secret() -> Result<String> {
    let mut b = [0u8; 32];
    getrandom::fill(&mut b).map_err(|e| anyhow::anyhow!("no randomness for a secret: {e}"))?;
    Ok(tessera_proto::bundle::hex(&b))
}

/// The configured tokens, as hashes.
#[derive(Clone, Default)]
pub struct Tokens {
    clients: Vec<TokenHash>,
    admins: Vec<TokenHash>,
    /// Configured worker tokens and the local pool's own.
    workers: Vec<TokenHash>,
    /// No worker token was configured: registration is open.
    open_registration: bool,
    /// The local pool's token: its workers die with this server.
    pool: Option<TokenHash>,
}

/// Who is calling a job route.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// The owner recorded on jobs this caller submits: its token's hash in hex, or ""
    /// when no token is configured.
    pub owner: String,
    /// Sees and manages every job (the admin token, or anyone without configured tokens).
    pub admin: bool,
}

impl Caller {
    pub fn may_see(&self, owner: &str) -> bool {
        self.admin || self.owner == owner
    }

    /// The caller of a server with no client tokens: anyone, seeing everything.
    pub fn anyone() -> Caller {
        Caller { owner: String::new(), admin: true }
    }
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

impl Tokens {
    pub fn new(clients: &[String], admins: &[String], workers: &[String], pool_token: Option<&str>) -> Tokens {
        let hashes = |v: &[String]| v.iter().map(|t| hash_token(t)).collect::<Vec<_>>();
        let mut w = hashes(workers);
        let open_registration = w.is_empty();
        w.extend(pool_token.map(hash_token));
        let pool = pool_token.map(hash_token);
        Tokens { clients: hashes(clients), admins: hashes(admins), workers: w, open_registration, pool }
    }

    /// Whether a registration comes from this server's own local pool.
    pub fn is_pool(&self, headers: &HeaderMap) -> bool {
        match (bearer(headers), &self.pool) {
            (Some(t), Some(p)) => bool::from(hash_token(t).ct_eq(p)),
            _ => false,
        }
    }

    /// Whether anyone may register as a worker (no worker token is configured).
    pub fn registration_open(&self) -> bool {
        self.open_registration
    }

    /// Whether job routes need a token.
    pub fn clients_need_token(&self) -> bool {
        !self.clients.is_empty() || !self.admins.is_empty()
    }

    /// The caller a request's bearer token makes, or 401.
    pub fn caller(&self, headers: &HeaderMap) -> Result<Caller, ApiError> {
        if !self.clients_need_token() {
            return Ok(Caller::anyone());
        }
        let token = bearer(headers).ok_or_else(|| {
            ApiError::unauthorized("this server needs a client token: send `Authorization: Bearer TOKEN`")
        })?;
        let h = hash_token(token);
        if contains(&self.admins, &h) {
            return Ok(Caller { owner: tessera_proto::bundle::hex(&h), admin: true });
        }
        if contains(&self.clients, &h) {
            return Ok(Caller { owner: tessera_proto::bundle::hex(&h), admin: false });
        }
        Err(ApiError::unauthorized("the client token is not one this server accepts"))
    }

    /// Whether a registration may go ahead, or 401.
    pub fn check_registration(&self, headers: &HeaderMap) -> Result<(), ApiError> {
        if self.open_registration {
            return Ok(());
        }
        match bearer(headers) {
            Some(t) if contains(&self.workers, &hash_token(t)) => Ok(()),
            Some(_) => Err(ApiError::unauthorized("the worker token is not one this server accepts")),
            None => Err(ApiError::unauthorized(
                "registering needs the worker token: send `Authorization: Bearer TOKEN` (tessera-worker --worker-token)",
            )),
        }
    }
}

/// The token of an `Authorization: Bearer TOKEN` header.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim()).filter(|t| !t.is_empty())
}

/// A registered worker's secret, as the book keeps it.
#[derive(Clone, Copy)]
pub struct WorkerSecret(TokenHash);

impl WorkerSecret {
    pub fn of(secret: &str) -> WorkerSecret {
        WorkerSecret(hash_token(secret))
    }

    pub fn matches(&self, presented: &str) -> bool {
        self.matches_hash(&hash_token(presented))
    }

    /// `matches` for a secret already hashed (one hash for many comparisons).
    pub fn matches_hash(&self, presented: &TokenHash) -> bool {
        self.0.ct_eq(presented).into()
    }

    /// The hash as the store keeps it (hex; the secret itself is never stored).
    pub fn to_hex(&self) -> String {
        tessera_proto::bundle::hex(&self.0)
    }

    pub fn from_hex(hex: &str) -> Option<WorkerSecret> {
        if hex.len() != 64 || !hex.is_ascii() {
            return None;
        }
        let mut h = [0u8; 32];
        for (i, b) in h.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(WorkerSecret(h))
    }
}

impl std::fmt::Debug for WorkerSecret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("WorkerSecret(..)")
    }
}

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
    if req.method() == axum::http::Method::POST && req.uri().path() == "/api/v1/jobs" {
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

/// Admin routes (the workers list, metrics): the admin token, or 401/403.
pub async fn require_admin(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    match st.tokens.caller(req.headers()) {
        Ok(c) if c.admin => next.run(req).await,
        Ok(_) => refuse(req, ApiError::forbidden("this route needs the admin token")).await,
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

    fn headers(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(AUTHORIZATION, v.parse().unwrap());
        h
    }

    #[test]
    fn callers_are_told_apart_by_their_tokens() {
        let t = Tokens::new(&["client-token-aaaaaaaa".into()], &["admin-token-bbbbbbbbb".into()], &[], None);
        let c = t.caller(&headers("Bearer client-token-aaaaaaaa")).unwrap();
        assert!(!c.admin);
        assert_eq!(c.owner.len(), 64);
        assert!(t.caller(&headers("bearer admin-token-bbbbbbbbb")).unwrap().admin);
        assert_eq!(t.caller(&headers("Bearer nope")).unwrap_err().status.as_u16(), 401);
        assert_eq!(t.caller(&HeaderMap::new()).unwrap_err().status.as_u16(), 401);
        assert_eq!(t.caller(&headers("Basic client-token-aaaaaaaa")).unwrap_err().status.as_u16(), 401);
        assert_eq!(Tokens::default().caller(&HeaderMap::new()).unwrap(), Caller::anyone());
    }

    #[test]
    fn registration_is_open_only_without_worker_tokens() {
        let open = Tokens::new(&[], &[], &[], Some("pool-token-cccccccccc"));
        assert!(open.check_registration(&HeaderMap::new()).is_ok());
        let closed = Tokens::new(&[], &[], &["worker-token-ddddddddd".into()], Some("pool-token-cccccccccc"));
        assert!(closed.check_registration(&HeaderMap::new()).is_err());
        assert!(closed.check_registration(&headers("Bearer worker-token-ddddddddd")).is_ok());
        assert!(closed.check_registration(&headers("Bearer pool-token-cccccccccc")).is_ok());
        assert!(closed.check_registration(&headers("Bearer worker-token-dddddddde")).is_err());
    }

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
        for p in ["/api/v1/jobs", "/api/v1/workersx", "/", "/metrics", "/api/v1/bundles"] {
            assert_eq!(Guard::of(p), Guard::Client, "{p}");
        }
    }

    #[test]
    fn token_lists_split_and_refuse_short_tokens() {
        let v = token_list(&["aaaaaaaaaaaaaaaa, bbbbbbbbbbbbbbbb".into(), "".into()], None).unwrap();
        assert_eq!(v.len(), 2);
        assert!(token_list(&["short".into()], None).is_err());
        let s = WorkerSecret::of("s3cret-s3cret-s3cret");
        assert!(s.matches("s3cret-s3cret-s3cret") && !s.matches("s3cret-s3cret-s3creT"));
        assert_eq!(new_secret().unwrap().len(), 64);
    }
}
