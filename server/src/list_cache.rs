//! The job list's cache and pace: recent pages by query, at most two answers being
//! sent at once, and at most `--max-list-rate` answers a second over all callers. A page
//! is the largest answer the API gives; a hundred clients listing in a loop must not
//! starve the workers' calls (RELIABILITY.md).

use axum::body::Bytes;
use std::sync::Arc;

/// How stale a list page may be. A page is built under the book's lock and is the
/// largest answer the API gives; a hundred clients listing in a loop must not starve
/// the workers (RELIABILITY.md), so pages are kept this long (and dropped at once when a
/// job is submitted, cancelled or deleted).
const LIST_FRESH: std::time::Duration = std::time::Duration::from_millis(250);

/// Recent list pages by query, serialised, and the budget of list answers: how many at
/// once and how many a second.
pub struct ListCache {
    pages: std::sync::Mutex<std::collections::HashMap<String, CachedPage>>,
    /// List answers being built or sent at once: the rest wait (costing nothing, and
    /// out of the runtime's queue) so that clients listing in a loop leave the cores
    /// and the runtime's threads to the workers' calls.
    in_flight: Arc<tokio::sync::Semaphore>,
    /// The next free slot of the list's pace (`--max-list-rate`), and the interval
    /// between slots; `None`: no pace. Answers are cheap one by one, but the runtime
    /// serves connections in turn, so a hundred clients listing in a loop put a worker's
    /// every call behind a hundred pages (its tile rate fell to 0.4 of the quiet one);
    /// paced, they wait asleep and the worker's calls go first.
    pace: Option<(std::sync::Mutex<tokio::time::Instant>, std::time::Duration)>,
}

/// A serialised page: when it was built, at which of the book's `jobs_version`s, and
/// its entity tag.
type CachedPage = (std::time::Instant, u64, Bytes, String);

impl ListCache {
    /// A cache whose answers go out at most `rate` a second (0: no limit).
    pub fn new(rate: u32) -> Self {
        let pace = (rate > 0)
            .then(|| (std::sync::Mutex::new(tokio::time::Instant::now()), std::time::Duration::from_secs(1) / rate));
        ListCache { pages: Default::default(), in_flight: Arc::new(tokio::sync::Semaphore::new(2)), pace }
    }

    /// Waits for this answer's slot of the pace, then for a place among the answers
    /// being sent; the turn lasts until its body has been handed to the socket.
    pub async fn turn(&self) -> ListTurn {
        self.paced().await;
        // The semaphore is never closed.
        let permit = self.in_flight.clone().acquire_owned().await.expect("the list semaphore is never closed");
        ListTurn(permit)
    }

    async fn paced(&self) {
        let Some((next, interval)) = &self.pace else { return };
        let slot = {
            let mut next = next.lock().unwrap_or_else(|e| e.into_inner());
            let slot = (*next).max(tokio::time::Instant::now());
            *next = slot + *interval;
            slot
        };
        tokio::time::sleep_until(slot).await;
    }
}

/// A place among the list answers being sent.
pub struct ListTurn(tokio::sync::OwnedSemaphorePermit);

impl ListTurn {
    /// `page` as a body that keeps this turn until it is written.
    pub fn body(self, page: Bytes) -> axum::body::Body {
        axum::body::Body::new(PermitBody { len: page.len() as u64, bytes: Some(page), _permit: self.0 })
    }
}

/// A response body that keeps a list permit until it has been handed to the socket (a
/// handler returns long before its answer is written, and the writing is the cost).
struct PermitBody {
    bytes: Option<Bytes>,
    len: u64,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl http_body::Body for PermitBody {
    type Data = Bytes;
    type Error = std::convert::Infallible;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, Self::Error>>> {
        std::task::Poll::Ready(self.bytes.take().map(|b| Ok(http_body::Frame::data(b))))
    }

    fn is_end_stream(&self) -> bool {
        self.bytes.is_none()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        http_body::SizeHint::with_exact(self.len)
    }
}

impl ListCache {
    /// The page cached for `key`, if it is fresh and was built at the book's `version`
    /// (a job submitted, cancelled, ended or removed since makes it stale at once).
    pub fn get(&self, key: &str, version: u64) -> Option<(Bytes, String)> {
        let map = self.pages.lock().unwrap_or_else(|e| e.into_inner());
        map.get(key)
            .filter(|(at, v, ..)| *v == version && at.elapsed() < LIST_FRESH)
            .map(|(_, _, b, t)| (b.clone(), t.clone()))
    }

    pub fn put(&self, key: String, version: u64, page: Bytes, etag: String) {
        let mut map = self.pages.lock().unwrap_or_else(|e| e.into_inner());
        // Queries are the client's to choose: keep a few, never many.
        if map.len() >= 64 {
            map.clear();
        }
        map.insert(key, (std::time::Instant::now(), version, page, etag));
    }
}
