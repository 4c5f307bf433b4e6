//! Request bodies held to a minimum rate: after a grace period, a body must have arrived
//! at `min_rate` bytes a second on average, or the request fails (408) and its connection
//! closes. A silence timeout alone (tower_http's, also applied) lets a client that sends
//! one byte every few seconds hold a connection for as long as its Content-Length lasts;
//! this bounds a body of N bytes to `grace + N / min_rate` whatever its pace.

use axum::body::{Body, Bytes};
use axum::extract::Request;
use axum::middleware::Next;
use axum::response::Response;
use http_body::{Frame, SizeHint};
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::time::{Instant, Sleep};

/// The pace every request body is held to.
#[derive(Debug, Clone, Copy)]
pub struct BodyPace {
    /// Time a body may take before the rate applies.
    pub grace: Duration,
    /// Bytes a second, on average since the request began, past the grace period.
    pub min_rate: u64,
}

impl BodyPace {
    /// The latest time by which the body must have sent more than `received` bytes.
    fn deadline(&self, start: Instant, received: u64) -> Instant {
        let rate = self.min_rate.max(1) as f64;
        start + self.grace + Duration::from_secs_f64((received as f64 / rate).min(1e9))
    }
}

/// The error a body that fell behind its pace ends with.
#[derive(Debug, thiserror::Error)]
#[error(
    "the request body arrived slower than {min_rate} bytes/s ({received} bytes in {elapsed:.1} s; \
     --min-body-rate, after --body-grace-secs)"
)]
pub struct TooSlow {
    pub min_rate: u64,
    pub received: u64,
    pub elapsed: f64,
}

/// A request body that fails once it falls behind its pace.
pub struct PacedBody {
    inner: Body,
    pace: BodyPace,
    start: Instant,
    received: u64,
    timer: Pin<Box<Sleep>>,
}

impl PacedBody {
    pub fn new(inner: Body, pace: BodyPace) -> PacedBody {
        let start = Instant::now();
        let timer = Box::pin(tokio::time::sleep_until(pace.deadline(start, 0)));
        PacedBody { inner, pace, start, received: 0, timer }
    }
}

impl http_body::Body for PacedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.received += data.len() as u64;
                    let next = this.pace.deadline(this.start, this.received);
                    this.timer.as_mut().reset(next);
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Pending => match this.timer.as_mut().poll(cx) {
                Poll::Ready(()) => Poll::Ready(Some(Err(axum::Error::new(TooSlow {
                    min_rate: this.pace.min_rate,
                    received: this.received,
                    elapsed: this.start.elapsed().as_secs_f64(),
                })))),
                Poll::Pending => Poll::Pending,
            },
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Middleware: every request's body is paced.
pub async fn pace_bodies(pace: BodyPace, req: Request, next: Next) -> Response {
    let req = req.map(|b| Body::new(PacedBody::new(b, pace)));
    next.run(req).await
}

/// Whether an error (a body's, as an extractor reports it) is a body that fell behind.
pub fn is_too_slow(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur = Some(e);
    while let Some(e) = cur {
        if e.is::<TooSlow>() {
            return true;
        }
        cur = e.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;
    use tokio::sync::mpsc;

    /// A body whose chunks a test sends when it likes.
    struct Chunks(mpsc::Receiver<Bytes>);

    impl http_body::Body for Chunks {
        type Data = Bytes;
        type Error = std::io::Error;
        fn poll_frame(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
        ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
            self.0.poll_recv(cx).map(|c| c.map(|b| Ok(Frame::data(b))))
        }
    }

    fn chunked() -> (mpsc::Sender<Bytes>, PacedBody) {
        let (tx, rx) = mpsc::channel(4);
        (tx, PacedBody::new(Body::new(Chunks(rx)), pace()))
    }

    fn pace() -> BodyPace {
        BodyPace { grace: Duration::from_secs(2), min_rate: 100 }
    }

    #[tokio::test(start_paused = true)]
    async fn a_body_that_keeps_the_pace_arrives_whole() {
        let (tx, body) = chunked();
        tokio::spawn(async move {
            // 100 bytes a second after the grace: each 100 arrives just inside its time.
            for _ in 0..5 {
                tokio::time::sleep(Duration::from_millis(900)).await;
                tx.send(Bytes::from(vec![0u8; 100])).await.unwrap();
            }
        });
        assert_eq!(body.collect().await.unwrap().to_bytes().len(), 500);
    }

    #[tokio::test(start_paused = true)]
    async fn a_trickle_fails_once_it_falls_behind() {
        let (tx, body) = chunked();
        let start = Instant::now();
        tokio::spawn(async move {
            // One byte a second: behind from the grace on.
            for _ in 0..100 {
                tokio::time::sleep(Duration::from_secs(1)).await;
                if tx.send(Bytes::from_static(b"x")).await.is_err() {
                    return;
                }
            }
        });
        let err = body.collect().await.unwrap_err();
        assert!(is_too_slow(&err), "{err}");
        // The grace and the few bytes' allowance: a little over 2 s, not 100.
        let took = start.elapsed();
        assert!(took >= Duration::from_secs(2) && took < Duration::from_secs(3), "{took:?}");
        assert!(err.to_string().contains("--min-body-rate"), "{err}");
    }

    #[tokio::test(start_paused = true)]
    async fn silence_from_the_start_fails_after_the_grace() {
        let (_tx, body) = chunked();
        let start = Instant::now();
        assert!(is_too_slow(&body.collect().await.unwrap_err()));
        assert_eq!(start.elapsed(), Duration::from_secs(2));
    }
}
