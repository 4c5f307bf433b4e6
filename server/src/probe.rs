//! `tessera-server --probe`: a container's health check, through the client crate.

use anyhow::Result;
use std::net::SocketAddr;
use std::time::Duration;

/// `--probe`: whether the server listening at `listen` answers its health check.
pub fn probe(listen: SocketAddr) -> Result<()> {
    let mut addr = listen;
    if addr.ip().is_unspecified() {
        addr.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
    }
    // Plain HTTP on the server's own address: no TLS, so no roots to trust.
    let url = format!("http://{addr}/api/v1/health");
    let agent = tessera_client::agent(Duration::from_secs(5), Duration::from_secs(5), Vec::new());
    tessera_client::answer(agent.get(&url).call()).map_err(|e| anyhow::anyhow!("{url} does not answer: {e}"))?;
    Ok(())
}
