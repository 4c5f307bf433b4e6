//! Requests for work held while nothing is queued (long polls): an idle worker's request
//! waits until tiles are queued, its wait is up, or the server stops. On a big idle farm
//! that is one request a worker every `wire::MAX_WORK_WAIT` instead of an ask every
//! fraction of a second, and a job submitted to it starts at once instead of after the
//! workers' next retry.
//!
//! One waiter is woken each time tiles are queued; a woken waiter that leased tiles wakes
//! the next (they may have left some), so a job of many tiles fans out over the waiting
//! workers in turn, and a one-tile job wakes one of 10,000 rather than all of them. A
//! woken waiter that gets nothing (a job that keeps that worker off) wakes no one: the
//! others find those tiles when their waits end.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use tokio::sync::Notify;

#[derive(Debug)]
pub struct WorkWaits {
    ready: Notify,
    stopping: AtomicBool,
    parked: AtomicUsize,
    /// Most requests held at once; more are answered at once (each holds a connection,
    /// and uploads must find one).
    max_parked: AtomicUsize,
}

impl Default for WorkWaits {
    fn default() -> Self {
        WorkWaits {
            ready: Notify::new(),
            stopping: AtomicBool::new(false),
            parked: AtomicUsize::new(0),
            max_parked: AtomicUsize::new(usize::MAX),
        }
    }
}

/// A held request's place: counted until dropped.
pub struct Parked<'a>(&'a WorkWaits);

impl Drop for Parked<'_> {
    fn drop(&mut self) {
        self.0.parked.fetch_sub(1, Ordering::Relaxed);
    }
}

impl WorkWaits {
    pub fn set_max_parked(&self, n: usize) {
        self.max_parked.store(n, Ordering::Relaxed);
    }

    /// Tiles were queued: wake a waiter.
    pub fn tiles_queued(&self) {
        self.ready.notify_one();
    }

    /// The waiter that leased tiles passes the turn on.
    pub fn pass_on(&self) {
        self.ready.notify_one();
    }

    /// The server is stopping: every held request answers now, and none is held again.
    pub fn stop(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        self.ready.notify_waiters();
    }

    pub fn stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// How many requests are held now (for `/metrics`).
    pub fn parked(&self) -> usize {
        self.parked.load(Ordering::Relaxed)
    }

    /// A place for one more held request, unless the server is stopping or as many are
    /// held as allowed.
    pub fn park(&self) -> Option<Parked<'_>> {
        if self.stopping() {
            return None;
        }
        let max = self.max_parked.load(Ordering::Relaxed);
        let taken = self.parked.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| (n < max).then_some(n + 1));
        taken.ok().map(|_| Parked(self))
    }

    /// The notification to wait on, registered before the caller looks at the queue, so
    /// that tiles queued in between are not missed.
    pub fn ready(&self) -> &Notify {
        &self.ready
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn places_are_bounded_and_given_back() {
        let w = WorkWaits::default();
        w.set_max_parked(2);
        let a = w.park().expect("first");
        let _b = w.park().expect("second");
        assert!(w.park().is_none(), "past the bound");
        assert_eq!(w.parked(), 2);
        drop(a);
        assert!(w.park().is_some());
        w.stop();
        assert!(w.park().is_none(), "none is held once stopping");
        assert_eq!(w.parked(), 1);
    }
}
