//! Accepting connections with bounds a slow or hostile client cannot stretch: at most
//! `max_connections` open at once, and a connection closed when its request headers take
//! longer than `header_timeout` (which also closes idle keep-alive connections). When
//! every slot is taken, the connection that has waited longest for a request's headers
//! is closed for the new one: sockets that trickle headers (slowloris) or sit idle cannot
//! keep a client that sends a request at once from being served. Only connections with a
//! request in flight keep their slot; then the new one waits in the kernel's queue.
//! Request bodies have their pace (`body_pace`) and an idle timeout, layers on the router.
//!
//! This is `axum::serve` with those two settings, which it does not offer: HTTP/1.1 by
//! hyper with a timer, and hyper-util's graceful shutdown.

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::sync::{Notify, Semaphore};
use tower::ServiceExt;

#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub max_connections: usize,
    pub header_timeout: Duration,
}

/// One open connection: its requests in flight, and since when it has had none.
struct Conn {
    in_flight: AtomicUsize,
    /// Nanoseconds since `Open::epoch` at which it last had no request in flight.
    idle_since: AtomicU64,
    evict: Notify,
}

/// The open connections, by id.
struct Open {
    epoch: Instant,
    conns: Mutex<HashMap<u64, Arc<Conn>>>,
}

impl Open {
    fn now(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    fn add(&self, id: u64) -> Arc<Conn> {
        let conn = Arc::new(Conn {
            in_flight: AtomicUsize::new(0),
            idle_since: AtomicU64::new(self.now()),
            evict: Notify::new(),
        });
        self.conns.lock().unwrap_or_else(|e| e.into_inner()).insert(id, conn.clone());
        conn
    }

    fn remove(&self, id: u64) {
        self.conns.lock().unwrap_or_else(|e| e.into_inner()).remove(&id);
    }

    /// Closes the connection that has waited longest without a request in flight;
    /// whether there was one.
    fn evict_longest_idle(&self) -> bool {
        let mut conns = self.conns.lock().unwrap_or_else(|e| e.into_inner());
        let oldest = conns
            .iter()
            .filter(|(_, c)| c.in_flight.load(Ordering::Acquire) == 0)
            .min_by_key(|(id, c)| (c.idle_since.load(Ordering::Relaxed), **id))
            .map(|(id, _)| *id);
        match oldest.and_then(|id| conns.remove(&id)) {
            Some(c) => {
                // `notify_one` keeps the wake-up for a task not yet waiting.
                c.evict.notify_one();
                true
            }
            None => false,
        }
    }
}

/// Held while a request is in flight on its connection: from its headers to the end of
/// its answer's body.
struct InFlight {
    conn: Arc<Conn>,
    open: Arc<Open>,
}

impl InFlight {
    fn begin(conn: &Arc<Conn>, open: &Arc<Open>) -> InFlight {
        conn.in_flight.fetch_add(1, Ordering::AcqRel);
        InFlight { conn: conn.clone(), open: open.clone() }
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.conn.idle_since.store(self.open.now(), Ordering::Relaxed);
        self.conn.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// An answer's body that keeps its request counted in flight until it is sent.
struct Counted {
    inner: axum::body::Body,
    _in_flight: InFlight,
}

impl http_body::Body for Counted {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Serves `app` on `listener` until `shutdown` resolves; then stops accepting, lets the
/// requests in flight finish and returns (the listener stays open: a standby serves its
/// refusals on it, then the server its routes).
pub async fn serve(listener: &TcpListener, app: Router, limits: ConnLimits, shutdown: impl Future<Output = ()>) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let open = Arc::new(Open { epoch: Instant::now(), conns: Mutex::new(HashMap::new()) });
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut shutdown = std::pin::pin!(shutdown);
    let mut warned_full = false;
    let mut next_id = 0u64;
    loop {
        let (stream, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of file descriptors and the like: wait rather than spin.
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        // A slot for it: a free one, or one freed by closing the connection that has
        // waited longest for headers; with every connection busy, wait for one to end.
        let slot = match slots.clone().try_acquire_owned() {
            Ok(s) => s,
            Err(_) => {
                let evicted = open.evict_longest_idle();
                if !evicted && !warned_full {
                    tracing::warn!(
                        max = limits.max_connections,
                        "every connection has a request in flight; new ones wait (--max-connections)"
                    );
                }
                warned_full = !evicted;
                tokio::select! {
                    s = slots.clone().acquire_owned() => s.expect("the semaphore is never closed"),
                    _ = &mut shutdown => break,
                }
            }
        };
        let _ = stream.set_nodelay(true);
        next_id += 1;
        let id = next_id;
        let conn_state = open.add(id);
        let service = {
            let (app, conn_state, open) = (app.clone(), conn_state.clone(), open.clone());
            TowerToHyperService::new(tower::service_fn(move |req: axum::http::Request<hyper::body::Incoming>| {
                let in_flight = InFlight::begin(&conn_state, &open);
                let (app, mut req) = (app.clone(), req.map(axum::body::Body::new));
                // Handlers that tell callers apart by address (worker registration).
                req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
                async move {
                    let res = app.oneshot(req).await?;
                    Ok::<_, std::convert::Infallible>(
                        res.map(|b| axum::body::Body::new(Counted { inner: b, _in_flight: in_flight })),
                    )
                }
            }))
        };
        let conn = hyper::server::conn::http1::Builder::new()
            .timer(TokioTimer::new())
            .header_read_timeout(limits.header_timeout)
            .serve_connection(TokioIo::new(stream), service);
        let conn = graceful.watch(conn);
        let open = open.clone();
        tokio::spawn(async move {
            tokio::select! {
                r = conn => if let Err(e) = r {
                    tracing::debug!("connection ended: {e}");
                },
                // Dropping the connection closes its socket.
                _ = conn_state.evict.notified() => tracing::debug!("connection closed for a new one"),
            }
            open.remove(id);
            drop(slot);
        });
    }
    graceful.shutdown().await;
}
