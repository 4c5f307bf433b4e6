//! The built-in local worker pool: `tessera-worker` processes started beside the server,
//! each restarted when it dies, all stopped with the server.

use std::path::PathBuf;
use std::time::Duration;
use tokio::process::Command;

/// Where the worker binary is: `TESSERA_WORKER_BIN`, else beside the running executable.
pub fn worker_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("TESSERA_WORKER_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("tessera-server"));
    let dir = exe.parent().map(PathBuf::from).unwrap_or_default();
    // Test binaries live one folder below the executables, in deps/.
    let beside = dir.join("tessera-worker");
    if beside.exists() {
        beside
    } else {
        dir.parent().map(|d| d.join("tessera-worker")).unwrap_or(beside)
    }
}

/// Keeps `count` workers alive against `server_url` until the task is dropped. They
/// register with `token` (passed in the environment, not on the command line that `ps`
/// shows).
/// The bundle cache the pool's workers share, and the megabytes it may hold.
#[derive(Debug, Clone)]
pub struct Cache {
    pub dir: PathBuf,
    pub mb: u64,
}

pub async fn run_pool(count: usize, threads: Option<usize>, server_url: String, cache: Cache, token: String) {
    let bin = worker_binary();
    let mut handles = Vec::new();
    for k in 0..count {
        let (bin, url, cache, token) = (bin.clone(), server_url.clone(), cache.clone(), token.clone());
        handles.push(tokio::spawn(async move {
            loop {
                let mut cmd = Command::new(&bin);
                cmd.arg("--server")
                    .arg(&url)
                    .arg("--cache")
                    .arg(&cache.dir)
                    .arg("--exit-with-parent")
                    .kill_on_drop(true);
                cmd.arg("--cache-mb").arg(cache.mb.to_string());
                cmd.env("TESSERA_WORKER_TOKEN", &token);
                if let Some(t) = threads {
                    cmd.arg("--threads").arg(t.to_string());
                }
                match cmd.spawn() {
                    Ok(mut child) => {
                        tracing::info!(worker = k, pid = child.id(), "local worker started");
                        let status = child.wait().await;
                        tracing::warn!(worker = k, ?status, "local worker exited; restarting");
                    }
                    Err(e) => tracing::error!("cannot start local worker {}: {e}", bin.display()),
                }
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }));
    }
    // Dropping this future (server shutdown) aborts the loops, which kills the children.
    struct AbortOnDrop(Vec<tokio::task::JoinHandle<()>>);
    impl Drop for AbortOnDrop {
        fn drop(&mut self) {
            for h in &self.0 {
                h.abort();
            }
        }
    }
    let _guard = AbortOnDrop(handles);
    std::future::pending::<()>().await;
}
