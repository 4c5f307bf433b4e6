//! The data folder's free space, looked at when it matters (each submission, health
//! probe and scrape: one `statvfs`, microseconds): below `--min-free-mb`, new jobs are
//! refused with 507 until space returns, so that the space left goes to the jobs already
//! accepted (their tiles, their images) and to the store's own writes. Health and
//! `/metrics` report it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::http::StatusCode;

use crate::error::ApiError;

pub struct DiskWatch {
    path: PathBuf,
    min_free: u64,
    /// Whether the last look found it low (for logging the change once).
    was_low: AtomicBool,
}

impl DiskWatch {
    pub fn new(path: PathBuf, min_free: u64) -> DiskWatch {
        DiskWatch { path, min_free, was_low: AtomicBool::new(false) }
    }

    /// Bytes free for the server on the data folder's file system, and whether that is
    /// under the floor. A file system that cannot be asked counts as not low.
    pub fn look(&self) -> (u64, bool) {
        let free = match rustix::fs::statvfs(&self.path) {
            Ok(s) => s.f_bavail.saturating_mul(s.f_frsize),
            Err(e) => {
                tracing::warn!(path = %self.path.display(), "cannot ask for the free space: {e}");
                return (u64::MAX, false);
            }
        };
        let low = free < self.min_free;
        if self.was_low.swap(low, Ordering::Relaxed) != low {
            if low {
                tracing::error!(
                    free_mb = free >> 20,
                    min_mb = self.min_free >> 20,
                    "the disk is low: new jobs are refused"
                );
            } else {
                tracing::warn!(free_mb = free >> 20, "the disk has room again: new jobs are accepted");
            }
        }
        (free, low)
    }

    /// 507 when the disk is low.
    pub fn refuse_if_low(&self) -> Result<(), ApiError> {
        let (free, low) = self.look();
        if !low {
            return Ok(());
        }
        Err(ApiError::new(
            StatusCode::INSUFFICIENT_STORAGE,
            "insufficient_storage",
            format!(
                "the server's disk has {} MiB free, under its floor of {} MiB (--min-free-mb): new jobs are refused \
                 until space returns; the jobs it has go on",
                free >> 20,
                self.min_free >> 20
            ),
        )
        .with_details(serde_json::json!({ "free_mb": free >> 20, "flag": "--min-free-mb" })))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_floor_above_the_free_space_refuses_and_one_below_does_not() {
        let d = tempfile::tempdir().unwrap();
        let (free, low) = DiskWatch::new(d.path().into(), 0).look();
        assert!(!low && free > 0);
        let w = DiskWatch::new(d.path().into(), u64::MAX);
        let e = w.refuse_if_low().unwrap_err();
        assert_eq!(e.status, StatusCode::INSUFFICIENT_STORAGE);
        assert!(w.look().1);
    }
}
