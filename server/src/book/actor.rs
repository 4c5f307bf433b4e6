//! The job book as an actor: one thread (`tessera-book`) owns the book (its scheduler
//! and its store) and runs the commands sent to it one at a time, in the order they
//! came. Handlers send a command and await its answer, so no runtime thread ever waits
//! on a commit or an fsync; blocking threads (assemblies) wait for theirs. What needs no
//! state of the book (the data folder, the held requests, the lease) is on the handle.
//!
//! A command is a closure over `&Book`. It must not call the handle itself: the book's
//! thread would wait on its own queue.

use anyhow::Result;
use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use super::{Book, BookError, BookEvent, BookEvents, BookResult, Store};
use crate::credentials::WorkerSecrets;
use crate::files::DataDir;
use crate::work_wait::WorkWaits;

type Command = Box<dyn FnOnce(&Book) + Send>;

/// The handle every part of the server holds: cheap to share, safe from any thread.
pub struct JobBook {
    commands: mpsc::Sender<Command>,
    files: Arc<DataDir>,
    waits: Arc<WorkWaits>,
    lease: Duration,
    jobs_version: Arc<std::sync::atomic::AtomicU64>,
    secrets: WorkerSecrets,
}

impl JobBook {
    /// Opens the book (`Book::open`) and starts its thread. The events are what the
    /// book tells the server as it happens, starting with the images that were complete
    /// but not assembled when the last server stopped.
    pub fn open(
        files: Arc<DataDir>,
        db: Box<dyn Store>,
        lease: Duration,
        keep_tiles: bool,
        max_adaptive_pixels: u64,
    ) -> Result<(JobBook, BookEvents)> {
        let (tell, events) = tokio::sync::mpsc::unbounded_channel();
        let (book, pending) = Book::open(files.clone(), db, lease, keep_tiles, max_adaptive_pixels, tell.clone())?;
        for (job, image) in pending {
            let _ = tell.send(BookEvent::ImageComplete { job, image });
        }
        let (waits, lease, jobs_version) = (book.waits.clone(), book.lease_duration(), book.jobs_version.clone());
        let secrets = book.lock().sched.secrets();
        let (commands, queue) = mpsc::channel::<Command>();
        std::thread::Builder::new().name("tessera-book".into()).spawn(move || {
            for command in queue {
                // A command that panics answers nothing (its caller gets an error); the
                // book goes on, as it did behind a poisoned lock: every method commits
                // before it applies, and applying cannot fail.
                if std::panic::catch_unwind(AssertUnwindSafe(|| command(&book))).is_err() {
                    tracing::error!("a command of the job book panicked");
                }
            }
        })?;
        Ok((JobBook { commands, files, waits, lease, jobs_version, secrets }, events))
    }

    fn send<R: Send + 'static>(
        &self,
        f: impl FnOnce(&Book) -> R + Send + 'static,
    ) -> tokio::sync::oneshot::Receiver<R> {
        let (answer, rx) = tokio::sync::oneshot::channel();
        // The thread ends only with the process; a send that fails shows as no answer.
        let _ = self.commands.send(Box::new(move |book: &Book| {
            let _ = answer.send(f(book));
        }));
        rx
    }

    /// Runs `f` on the book's thread and awaits its answer.
    pub async fn call<R: Send + 'static>(&self, f: impl FnOnce(&Book) -> R + Send + 'static) -> BookResult<R> {
        self.send(f).await.map_err(|_| unanswered())
    }

    /// `call` from a thread that may block (an assembly, a test).
    pub fn call_blocking<R: Send + 'static>(&self, f: impl FnOnce(&Book) -> R + Send + 'static) -> BookResult<R> {
        self.send(f).blocking_recv().map_err(|_| unanswered())
    }

    pub fn files(&self) -> &DataDir {
        &self.files
    }

    /// The data folder, for work that outlives a borrow (a command that stores a bundle).
    pub fn files_arc(&self) -> Arc<DataDir> {
        self.files.clone()
    }

    /// Requests for work waiting for tiles.
    pub fn waits(&self) -> &WorkWaits {
        &self.waits
    }

    pub fn lease_duration(&self) -> Duration {
        self.lease
    }

    /// Whether `presented` is worker `id`'s secret, answered here, not on the book's
    /// thread: every worker request is checked so, before its body is read.
    pub fn authenticate_worker(&self, id: &str, presented: &str) -> BookResult<()> {
        Ok(super::scheduler::authenticate(&self.secrets, id, presented)?)
    }

    /// Changes whenever what job lists show changes (`Book::jobs_changed`), before the
    /// call that changed it answers.
    pub fn jobs_version(&self) -> u64 {
        self.jobs_version.load(std::sync::atomic::Ordering::Acquire)
    }
}

fn unanswered() -> BookError {
    BookError::Store(anyhow::anyhow!("the job book did not answer (a command of it failed; see the server's log)"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::book::{open_store, StoreSpec};

    #[test]
    fn a_command_that_panics_is_an_error_and_the_book_goes_on() {
        let d = tempfile::tempdir().unwrap();
        let files = Arc::new(DataDir::open(d.path()).unwrap());
        let db = open_store(&StoreSpec::Sqlite(None), &files.database_path()).unwrap();
        let (book, _events) = JobBook::open(files, db, Duration::from_secs(30), false, 1 << 20).unwrap();
        let e = book.call_blocking(|_| -> u32 { panic!("a bug in a command") }).unwrap_err();
        assert!(e.to_string().contains("did not answer"), "{e}");
        // Commands run one at a time, in order: a thousand increments from four threads.
        let book = Arc::new(book);
        let count = Arc::new(std::sync::atomic::AtomicU64::new(0));
        std::thread::scope(|s| {
            for _ in 0..4 {
                let (book, count) = (book.clone(), count.clone());
                s.spawn(move || {
                    for _ in 0..250 {
                        let c = count.clone();
                        book.call_blocking(move |b| {
                            // Another command never runs beside this one.
                            let before = c.load(std::sync::atomic::Ordering::Relaxed);
                            let _ = b.counts();
                            c.store(before + 1, std::sync::atomic::Ordering::Relaxed);
                        })
                        .unwrap();
                    }
                });
            }
        });
        assert_eq!(count.load(std::sync::atomic::Ordering::Relaxed), 1000);
    }
}
