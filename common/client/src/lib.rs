//! One HTTP client for everything that calls a Tessera server: the command line, the
//! workers and the tests. It owns what they must agree on: which URLs are a server's
//! (`http://` or `https://HOST[:PORT][/PREFIX]`; a bare `HOST:PORT` gets `http://`),
//! which certificates vouch for an `https://` one (the system's, or `--ca-file`), how a
//! bearer token is sent, what an answer that is not 2xx means (the REST error body's
//! message, or the text), how a connection's failure reads in words, and how a caller
//! backs off while a server cannot be reached.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use tessera_proto::rest::ErrorBody;
use tessera_proto::wire::API_PREFIX;

pub use ureq;

/// A server's base URL from what a user typed: `HOST:PORT` gets `http://`, a trailing
/// slash goes. The server itself speaks plain HTTP; `https://` reaches it through a TLS
/// proxy, and a path after the host is the prefix that proxy serves it under
/// (`https://lab.example/tessera`).
pub fn base_url(url: &str) -> Result<String, String> {
    let url = url.trim();
    if url.is_empty() {
        return Err("no server given: the server's URL is http://HOST:PORT".into());
    }
    if url.contains(',') {
        return Err(format!("{url}: one server's URL is http://HOST:PORT, not a list"));
    }
    // The trailing slash goes after the scheme is known: `http://` alone is no host.
    let (scheme, rest) = url.split_once("://").unwrap_or(("http", url));
    let lower = url.to_ascii_lowercase();
    if !url.contains("://") && (lower.starts_with("http:") || lower.starts_with("https:")) {
        return Err(format!("{url}: write the scheme with two slashes (http://HOST:PORT or https://HOST/PREFIX)"));
    }
    let scheme = scheme.to_ascii_lowercase();
    if scheme != "http" && scheme != "https" {
        return Err(format!("{url}: the server's URL must be http:// or https://HOST[:PORT][/PREFIX]"));
    }
    let rest = rest.trim_end_matches('/');
    let (host, prefix) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    let with_scheme = format!("{scheme}://{rest}");
    if rest.contains(['?', '#']) {
        return Err(format!("{with_scheme}: the server's URL takes no query or fragment"));
    }
    // (Not echoed: what stands before the `@` may be a password.)
    if host.contains('@') {
        return Err("the server's URL takes no user or password (send a token instead)".into());
    }
    let name = match host.strip_prefix('[') {
        Some(v6) => v6.split_once(']').map(|(addr, _)| addr),
        None => Some(host.split(':').next().unwrap_or("")),
    };
    let Some(name) = name.filter(|n| !n.is_empty()) else {
        return Err(format!("{with_scheme}: the server's URL names no host (http://HOST:PORT)"));
    };
    // A host name, an IPv4 address or an IPv6 one between brackets: nothing else
    // reaches a server, and a worker would retry such a URL for ever.
    if !name.chars().all(|c| c.is_ascii_alphanumeric() || "-._:%".contains(c)) {
        return Err(format!("{with_scheme}: `{name}` is not a host name or address"));
    }
    if prefix.chars().any(|c| c.is_whitespace() || c.is_control() || "<>\"\\^`{|}".contains(c)) {
        return Err(format!("{with_scheme}: `{prefix}` is not a path prefix (spaces or characters a URL cannot hold)"));
    }
    if prefix.split('/').skip(1).any(|s| s.is_empty() || s == "." || s == "..") {
        return Err(format!("{with_scheme}: `{prefix}` is not a path prefix (empty, `.` or `..` segments)"));
    }
    // The API's own path is added to every call; a URL that already ends in it would
    // double it and reach nothing.
    if prefix.ends_with(API_PREFIX) {
        return Err(format!("{with_scheme}: give the server's URL without {API_PREFIX} (it is added to every call)"));
    }
    // A port, when given, is one a server can listen on.
    if let Some((_, port)) = host.rsplit_once(':').filter(|(h, _)| !h.ends_with(']') || host.starts_with('[')) {
        if !host.ends_with(']') && !matches!(port.parse::<u16>(), Ok(1..)) {
            return Err(format!("{with_scheme}: `{port}` is not a port (1 to 65535)"));
        }
    }
    Ok(with_scheme)
}

/// Removes the empty `TESSERA_*` variables of this process, before the command line is
/// parsed: `TESSERA_CA_FILE= tessera ...` means no CA file, as a shell user expects, not
/// an option given without its value.
pub fn unset_empty_tessera_vars() {
    let empty: Vec<_> = std::env::vars_os()
        .filter(|(k, v)| v.is_empty() && k.to_str().is_some_and(|k| k.starts_with("TESSERA_")))
        .map(|(k, _)| k)
        .collect();
    for k in empty {
        std::env::remove_var(k);
    }
}

/// The certificates that vouch for an `https://` server: those in `ca_file` (PEM) when
/// given — a farm's own CA, as curl's `--cacert` — otherwise the system's.
pub fn trust_roots(ca_file: Option<&Path>) -> Result<Vec<ureq::tls::Certificate<'static>>, String> {
    let Some(path) = ca_file else {
        // A system without its CA bundle can still reach plain http:// servers; an
        // https:// one then fails its handshake, and `transport_words` names --ca-file.
        let found = rustls_native_certs::load_native_certs();
        return Ok(found.certs.iter().map(|c| ureq::tls::Certificate::from_der(c.as_ref()).to_owned()).collect());
    };
    let pem = std::fs::read(path).map_err(|e| format!("--ca-file {}: {e}", path.display()))?;
    let mut certs = Vec::new();
    for item in ureq::tls::parse_pem(&pem) {
        match item.map_err(|e| format!("--ca-file {}: {e}", path.display()))? {
            ureq::tls::PemItem::Certificate(c) => {
                // A block that is not a certificate (mangled, or another kind of DER) is
                // refused now, not at the first handshake as an unknown issuer.
                let der = rustls::pki_types::CertificateDer::from(c.der());
                // rustls' own words ("invalid peer certificate: BadEncoding") speak of
                // a peer; this is the file's block.
                rustls::RootCertStore::empty().add(der).map_err(|_| {
                    format!(
                        "--ca-file {}: a CERTIFICATE block there does not parse as an X.509 certificate",
                        path.display()
                    )
                })?;
                certs.push(c)
            }
            _ => {
                return Err(format!(
                    "--ca-file {}: holds a private key; give the CA's certificate only",
                    path.display()
                ))
            }
        }
    }
    if certs.is_empty() {
        return Err(format!("--ca-file {}: no PEM certificate in it (-----BEGIN CERTIFICATE-----)", path.display()));
    }
    Ok(certs)
}

/// How long after a request is sent its answer may take to begin.
pub const ANSWER_WITHIN: Duration = Duration::from_secs(300);

/// A connection pool that hands every status back as an answer (the caller decides what
/// a 4xx means), connecting within `connect`, ending any call after `total`, and
/// trusting `roots` (`trust_roots`) for `https://`. TLS is rustls with the ring
/// provider, the one the server's PostgreSQL link already builds.
pub fn agent(connect: Duration, total: Duration, roots: Vec<ureq::tls::Certificate<'static>>) -> ureq::Agent {
    // ring rather than rustls' default aws-lc-rs (whose key exchange adds post-quantum
    // groups): ring builds with the C compiler alone, aws-lc-rs needs cmake and minutes.
    #[allow(deprecated)]
    let tls = ureq::tls::TlsConfig::builder()
        .provider(ureq::tls::TlsProvider::Rustls)
        .unversioned_rustls_crypto_provider(Arc::new(rustls::crypto::ring::default_provider()))
        .root_certs(ureq::tls::RootCerts::Specific(Arc::new(roots)))
        .build();
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_connect(Some(connect))
        // A server answers at once, or after a held ask (20 s) or a stored upload: one
        // that accepted the connection and says nothing is not waited for an hour.
        .timeout_recv_response(Some(ANSWER_WITHIN.min(total)))
        .timeout_global(Some(total))
        .tls_config(tls)
        .build()
        .into()
}

/// One server's API: its base URL, the bearer token calls carry, a connection pool.
/// Cheap to clone (the pool is shared).
#[derive(Clone)]
pub struct Api {
    base: String,
    bearer: Option<String>,
    agent: ureq::Agent,
}

impl Api {
    /// `base` as `base_url` checks it; an empty token is none.
    pub fn new(base: &str, bearer: Option<String>, agent: ureq::Agent) -> Result<Api, String> {
        Ok(Api { base: base_url(base)?, bearer: bearer.filter(|t| !t.is_empty()), agent })
    }

    /// The same server and pool with another token (a worker's own secret after it
    /// registered with the worker token).
    pub fn with_bearer(&self, bearer: Option<String>) -> Api {
        Api { bearer: bearer.filter(|t| !t.is_empty()), ..self.clone() }
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    pub fn bearer(&self) -> Option<&str> {
        self.bearer.as_deref()
    }

    /// The URL of an API path (`/jobs` → `http://host:port/api/v1/jobs`, or under the
    /// base's prefix: `https://host/tessera/api/v1/jobs`).
    pub fn url(&self, path: &str) -> String {
        format!("{}{API_PREFIX}{path}", self.base)
    }

    fn authed<B>(&self, r: ureq::RequestBuilder<B>) -> ureq::RequestBuilder<B> {
        match &self.bearer {
            Some(t) => r.header("Authorization", format!("Bearer {t}")),
            None => r,
        }
    }

    pub fn get(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.authed(self.agent.get(&self.url(path)))
    }

    pub fn delete(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.authed(self.agent.delete(&self.url(path)))
    }

    pub fn post(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithBody> {
        self.authed(self.agent.post(&self.url(path)))
    }

    pub fn put(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithBody> {
        self.authed(self.agent.put(&self.url(path)))
    }

    pub fn patch(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithBody> {
        self.authed(self.agent.patch(&self.url(path)))
    }
}

/// Why a call has no 2xx answer.
#[derive(Debug)]
pub enum CallError {
    /// The server answered `status`; `message` is its error body's message (or the body).
    Status { status: u16, message: String },
    /// No answer: refused, reset, timed out, or the body broke off.
    Transport(ureq::Error),
}

impl CallError {
    /// The status the server answered, if it answered.
    pub fn status(&self) -> Option<u16> {
        match self {
            CallError::Status { status, .. } => Some(*status),
            CallError::Transport(_) => None,
        }
    }
}

impl std::fmt::Display for CallError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CallError::Status { status, message } => write!(f, "answered {status}: {message}"),
            CallError::Transport(e) => f.write_str(&transport_words(e)),
        }
    }
}

impl std::error::Error for CallError {}

impl From<ureq::Error> for CallError {
    fn from(e: ureq::Error) -> Self {
        CallError::Transport(e)
    }
}

pub type Response = ureq::http::Response<ureq::Body>;

/// A 2xx answer as it came, or why there is none (a non-2xx answer's body is read for
/// its message).
pub fn answer(r: Result<Response, ureq::Error>) -> Result<Response, CallError> {
    let mut r = r?;
    let status = r.status().as_u16();
    if (200..300).contains(&status) {
        return Ok(r);
    }
    // An error body is small; a hostile one is cut off rather than read whole.
    let body = r.body_mut().with_config().limit(1 << 20).read_to_vec().unwrap_or_default();
    let message = serde_json::from_slice::<ErrorBody>(&body)
        .map(|e| e.error.message)
        .unwrap_or_else(|_| foreign_message(&String::from_utf8_lossy(&body)));
    Err(CallError::Status { status, message })
}

/// The gist of an error body that is not the API's, at most 200 characters: a proxy's
/// HTML page by its title, other text by its first line.
fn foreign_message(body: &str) -> String {
    let title = body.split_once("<title>").and_then(|(_, t)| t.split_once("</title>")).map(|(t, _)| t);
    let line = title.unwrap_or_else(|| body.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or(""));
    let gist: String = line.trim().chars().take(200).collect();
    if title.is_some() {
        format!("{gist} (an HTML page, not the Tessera API's answer)")
    } else {
        gist
    }
}

/// A 2xx answer's status and whole body.
pub fn answer_bytes(r: Result<Response, ureq::Error>) -> Result<(u16, Vec<u8>), CallError> {
    let mut r = answer(r)?;
    let status = r.status().as_u16();
    Ok((status, r.body_mut().with_config().limit(u64::MAX).read_to_vec()?))
}

/// A 2xx answer's JSON body.
pub fn answer_json<T: serde::de::DeserializeOwned>(r: Result<Response, ureq::Error>) -> Result<T, CallError> {
    Ok(answer(r)?.body_mut().with_config().limit(u64::MAX).read_json::<T>()?)
}

/// What happened to a connection, in words.
pub fn transport_words(e: &ureq::Error) -> String {
    let text = e.to_string();
    let io = match e {
        ureq::Error::Io(io) => Some(io.kind()),
        _ => None,
    };
    // rustls' refusals come wrapped in an I/O error.
    let rustls_error = match e {
        ureq::Error::Rustls(r) => Some(r),
        ureq::Error::Io(io) => io.get_ref().and_then(|inner| inner.downcast_ref::<rustls::Error>()),
        _ => None,
    };
    let tls = rustls_error.is_some() || matches!(e, ureq::Error::Tls(_));
    match io {
        Some(std::io::ErrorKind::ConnectionRefused) => {
            "nothing listens there (connection refused); is tessera-server running?".into()
        }
        Some(std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionReset) => format!(
            "the server closed the connection ({text}); an upload past its limit (--max-upload-mb) is cut off so"
        ),
        Some(std::io::ErrorKind::TimedOut) => format!("no answer in time ({text})"),
        _ if matches!(e, ureq::Error::HostNotFound) => "the host name does not resolve".into(),
        _ if tls => format!("TLS failed ({text}){}", tls_hint(rustls_error)),
        _ => text,
    }
}

/// What to do about a failed TLS handshake, for the errors a user can fix.
fn tls_hint(e: Option<&rustls::Error>) -> &'static str {
    use rustls::{CertificateError, Error};
    match e {
        Some(Error::InvalidCertificate(CertificateError::UnknownIssuer)) => {
            "; a server whose certificate a private CA signed needs that CA: --ca-file (TESSERA_CA_FILE)"
        }
        Some(Error::InvalidCertificate(
            CertificateError::NotValidForName | CertificateError::NotValidForNameContext { .. },
        )) => "; the certificate is for another name: reach the server by a name it names",
        Some(Error::InvalidMessage(_)) => {
            "; that port does not speak TLS (is it the server's own plain port? use http://)"
        }
        _ => "",
    }
}

/// Capped, jittered exponential backoff for calls to a server that cannot be reached:
/// 100 ms doubling to 5 s, each wait drawn from half to all of that, so that a farm's
/// workers do not all come back at the same instant.
pub struct Backoff {
    delay: Duration,
    rng: u64,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff::new()
    }
}

impl Backoff {
    pub const FIRST: Duration = Duration::from_millis(100);
    pub const CAP: Duration = Duration::from_secs(5);

    pub fn new() -> Self {
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64);
        Backoff { delay: Self::FIRST, rng: (now ^ ((std::process::id() as u64) << 32)) | 1 }
    }

    /// The next wait; the one after it doubles, up to the cap.
    pub fn next_wait(&mut self) -> Duration {
        // xorshift64: a few bits of spread, not a random-number service.
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        let wait = self.delay.mul_f64(0.5 + (self.rng % 1000) as f64 / 2000.0);
        self.delay = (self.delay * 2).min(Self::CAP);
        wait
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base_urls_are_http_or_https_with_an_optional_prefix() {
        assert_eq!(base_url("127.0.0.1:8080/").unwrap(), "http://127.0.0.1:8080");
        assert_eq!(base_url(" http://farm:80 ").unwrap(), "http://farm:80");
        assert_eq!(base_url("https://farm").unwrap(), "https://farm");
        assert_eq!(base_url("HTTPS://lab.example/tessera/").unwrap(), "https://lab.example/tessera");
        assert_eq!(base_url("http://farm:1/a/b").unwrap(), "http://farm:1/a/b");
        assert_eq!(base_url("HTTP://farm:80").unwrap(), "http://farm:80", "schemes are case-insensitive");
        for (url, says) in [
            ("http://", "no host"),
            ("ftp://farm", "must be http:// or https://"),
            ("http://farm:1?x=1", "query"),
            ("http://farm:1#top", "fragment"),
            ("http://user:pw@farm:1", "no user"),
            ("http://farm:99999", "not a port"),
            ("http://farm:0", "not a port"),
            ("", "no server given"),
            ("http://a:1,http://b:2", "not a list"),
            ("http:/farm:1", "two slashes"),
            ("http://farm//x", "not a path prefix"),
            ("http://farm/a/../b", "not a path prefix"),
            ("https://farm/tessera/api/v1", "without /api/v1"),
            ("https:/farm:1/t", "two slashes"),
            ("https://:8443/t", "no host"),
            ("https://[::1:8443/t", "no host"),
            ("https://lab host/t", "not a host name"),
            ("https://farm/tes sera", "not a path prefix"),
        ] {
            assert!(base_url(url).unwrap_err().contains(says), "{url}: {:?}", base_url(url));
        }
        assert_eq!(base_url("[::1]:8080").unwrap(), "http://[::1]:8080");
        assert_eq!(base_url("https://[::1]:8443/t").unwrap(), "https://[::1]:8443/t");
        let e = base_url("https://u:secretpw@farm/t").unwrap_err();
        assert!(!e.contains("secretpw"), "{e}");
    }

    #[test]
    fn a_proxys_error_page_reads_as_its_title() {
        let page = "<html>\r\n<head><title>404 Not Found</title></head>\r\n<body><center><h1>404 Not Found</h1></center></body></html>";
        assert_eq!(foreign_message(page), "404 Not Found (an HTML page, not the Tessera API's answer)");
        assert_eq!(foreign_message("\n  busy\nsecond line"), "busy");
        assert_eq!(foreign_message(&"x".repeat(5000)).len(), 200);
    }

    #[test]
    fn api_paths_go_under_the_prefix() {
        let agent = agent(Duration::from_secs(1), Duration::from_secs(1), Vec::new());
        let api = Api::new("https://lab.example/tessera/", None, agent).unwrap();
        assert_eq!(api.url("/jobs"), "https://lab.example/tessera/api/v1/jobs");
    }

    #[test]
    fn a_ca_file_must_hold_certificates_only() {
        let dir = std::env::temp_dir().join(format!("tessera-client-ca-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let empty = dir.join("empty.pem");
        std::fs::write(&empty, "not a certificate\n").unwrap();
        assert!(trust_roots(Some(&empty)).unwrap_err().contains("no PEM certificate"));
        let key = dir.join("key.pem");
        std::fs::write(&key, "-----BEGIN PRIVATE KEY-----\nMC4CAQAwBQYDK2VwBCIEIJ+DYvh6SEqVTm50DFtMDoQikTmiCqirVv9mWG9qfSnF\n-----END PRIVATE KEY-----\n").unwrap();
        assert!(trust_roots(Some(&key)).unwrap_err().contains("private key"));
        assert!(trust_roots(Some(&dir.join("missing.pem"))).unwrap_err().contains("missing.pem"));
        // A CERTIFICATE block of base64 that is no certificate: refused now, by name.
        let fake = dir.join("fake.pem");
        std::fs::write(&fake, "-----BEGIN CERTIFICATE-----\naGVsbG8gd29ybGQ=\n-----END CERTIFICATE-----\n").unwrap();
        assert!(trust_roots(Some(&fake)).unwrap_err().contains("does not parse as an X.509 certificate"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn backoff_doubles_to_its_cap_with_jitter() {
        let mut b = Backoff::new();
        let waits: Vec<Duration> = (0..10).map(|_| b.next_wait()).collect();
        assert!(waits[0] >= Backoff::FIRST / 2 && waits[0] <= Backoff::FIRST);
        assert!(waits.iter().all(|w| *w <= Backoff::CAP));
        assert!(waits[9] >= Backoff::CAP / 2, "{waits:?}");
    }

    #[test]
    fn an_error_answer_reads_as_its_message() {
        // A server of one answer on loopback: a 409 with the REST error body.
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            use std::io::{Read, Write};
            let (mut s, _) = listener.accept().unwrap();
            let mut buf = [0u8; 4096];
            let _ = s.read(&mut buf).unwrap();
            let body = r#"{"error":{"code":"conflict","message":"the job has ended","details":null}}"#;
            let head = format!("HTTP/1.1 409 Conflict\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n", body.len());
            s.write_all(head.as_bytes()).unwrap();
            s.write_all(body.as_bytes()).unwrap();
        });
        let api = Api::new(
            &addr.to_string(),
            Some("t".into()),
            agent(Duration::from_secs(5), Duration::from_secs(5), Vec::new()),
        )
        .unwrap();
        let e = answer(api.get("/jobs/x").call()).unwrap_err();
        server.join().unwrap();
        assert_eq!(e.status(), Some(409));
        assert_eq!(e.to_string(), "answered 409: the job has ended");
    }

    #[test]
    fn a_refused_connection_reads_in_words() {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let api = Api::new(
            &format!("127.0.0.1:{port}"),
            None,
            agent(Duration::from_secs(5), Duration::from_secs(5), Vec::new()),
        )
        .unwrap();
        let e = answer(api.get("/health").call()).unwrap_err();
        assert!(e.to_string().contains("connection refused"), "{e}");
    }
}
