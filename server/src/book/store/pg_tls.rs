//! TLS to PostgreSQL: what a libpq-style URL asks for (`sslmode`, `sslrootcert`) and the
//! rustls connector that does it. Every TLS mode verifies the server's certificate and
//! its name (libpq's `verify-full`: `require` and `verify-ca` are taken as that too, since
//! an unverified channel is no defence against whoever can redirect the traffic),
//! against the certificates of the file `sslrootcert` names, or else the system's
//! trusted roots. Without `sslmode` (or with `disable`, `allow`, `prefer`) the connection
//! is plain TCP, and the server's log says so when the database is not on loopback.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use postgres::config::Host;
use postgres::Config;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::CertificateDer;
use tokio_postgres_rustls::MakeRustlsConnect;

/// How the connection to the store is made.
#[derive(Debug, Clone, PartialEq)]
pub enum StoreTls {
    Plain,
    /// TLS, the server verified against these roots (`None`: the system's).
    Verified {
        roots: Option<PathBuf>,
    },
}

/// Takes the TLS options out of a `postgres://` URL: the URL left (for tokio-postgres,
/// which knows neither `sslrootcert` nor the `verify-*` modes) and what they ask for.
pub fn split_url(url: &str) -> Result<(String, StoreTls)> {
    let (base, query) = url.split_once('?').unwrap_or((url, ""));
    let (mut verified, mut roots, mut rest) = (false, None, Vec::new());
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        match key {
            "sslmode" => {
                verified = match value {
                    "disable" | "allow" | "prefer" => false,
                    "require" | "verify-ca" | "verify-full" => true,
                    other => bail!(
                        "sslmode={other} in the store's URL: give disable, prefer (plain TCP), or \
                         require, verify-ca, verify-full (TLS, the server's certificate and name verified)"
                    ),
                }
            }
            "sslrootcert" => roots = Some(PathBuf::from(percent_decode(value)?)),
            _ => rest.push(pair),
        }
    }
    if roots.is_some() && !verified {
        bail!("sslrootcert in the store's URL needs sslmode=require (or verify-full): without it the connection is plain TCP");
    }
    if verified {
        // tokio-postgres then refuses a server that does not speak TLS.
        rest.push("sslmode=require");
    }
    let url = if rest.is_empty() { base.to_string() } else { format!("{base}?{}", rest.join("&")) };
    Ok((url, if verified { StoreTls::Verified { roots } } else { StoreTls::Plain }))
}

/// `%2F` and the like in a URL's value.
fn percent_decode(s: &str) -> Result<String> {
    let mut out = Vec::with_capacity(s.len());
    let mut bytes = s.bytes();
    while let Some(b) = bytes.next() {
        if b == b'%' {
            let hex = [bytes.next(), bytes.next()];
            let [Some(h), Some(l)] = hex else { bail!("`{s}`: a % without two hex digits") };
            let v = u8::from_str_radix(std::str::from_utf8(&[h, l])?, 16).with_context(|| format!("`{s}`: %{h}{l}"))?;
            out.push(v);
        } else {
            out.push(b);
        }
    }
    Ok(String::from_utf8(out)?)
}

/// The connector for a verified connection.
pub fn connector(roots: Option<&std::path::Path>) -> Result<MakeRustlsConnect> {
    let mut store = rustls::RootCertStore::empty();
    match roots {
        Some(path) => {
            let certs: Vec<CertificateDer> = CertificateDer::pem_file_iter(path)
                .with_context(|| format!("cannot read the store's CA file {} (sslrootcert)", path.display()))?
                .collect::<Result<_, _>>()
                .with_context(|| format!("{} (sslrootcert) is not PEM certificates", path.display()))?;
            let (added, _) = store.add_parsable_certificates(certs);
            if added == 0 {
                bail!("{} (sslrootcert) holds no certificate", path.display());
            }
        }
        None => {
            let found = rustls_native_certs::load_native_certs();
            store.add_parsable_certificates(found.certs);
            if store.is_empty() {
                bail!(
                    "the system has no trusted root certificates to verify the store's with \
                     (install ca-certificates, or name a CA file: sslrootcert=PATH in the store's URL)"
                );
            }
        }
    }
    // ring rather than rustls' default aws-lc-rs (whose key exchange adds post-quantum
    // groups): ring builds with the C compiler alone, aws-lc-rs needs cmake and minutes.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .context("TLS for the store")?
        .with_root_certificates(store)
        .with_no_client_auth();
    Ok(MakeRustlsConnect::new(config))
}

/// Whether every host the config names is this machine (loopback or a Unix socket).
pub fn is_local(config: &Config) -> bool {
    config.get_hosts().iter().all(|h| match h {
        Host::Tcp(name) => {
            name == "localhost"
                || name.trim_matches(['[', ']']).parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
        }
        #[cfg(unix)]
        Host::Unix(_) => true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_give_their_tls_options_and_keep_the_rest() {
        let (url, tls) = split_url("postgres://u@h/db").unwrap();
        assert_eq!((url.as_str(), tls), ("postgres://u@h/db", StoreTls::Plain));
        let (url, tls) =
            split_url("postgres://u@h/db?connect_timeout=5&sslmode=verify-full&sslrootcert=/etc/a%20b.pem").unwrap();
        assert_eq!(url, "postgres://u@h/db?connect_timeout=5&sslmode=require");
        assert_eq!(tls, StoreTls::Verified { roots: Some("/etc/a b.pem".into()) });
        assert_eq!(
            split_url("postgres://u@h/db?sslmode=prefer").unwrap(),
            ("postgres://u@h/db".into(), StoreTls::Plain)
        );
        for bad in [
            "postgres://h/db?sslmode=maybe",
            "postgres://h/db?sslrootcert=/x.pem",
            "postgres://h/db?sslmode=require&sslrootcert=%zz",
        ] {
            assert!(split_url(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_ca_file_must_hold_certificates() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("ca.pem");
        std::fs::write(&f, "not a certificate").unwrap();
        let e = connector(Some(&f)).err().expect("refused");
        assert!(format!("{e:#}").contains("ca.pem"), "{e:#}");
        let e = connector(Some(&dir.path().join("missing.pem"))).err().expect("refused");
        assert!(format!("{e:#}").contains("missing.pem"), "{e:#}");
    }
}
