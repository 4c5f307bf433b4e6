//! The job book: the one owner of job, tile and worker state. It holds the in-memory
//! scheduler and the store (SQLite or PostgreSQL) behind one lock, and every change goes through one
//! of its methods, which checks the transition, commits it to the database and only then
//! applies it in memory, all under that lock. Handlers extract, call and map; nothing
//! else can change a state (the scheduler and the database are private to this module).
//!
//! Files are written before the lock is taken (a tile's pixels, a bundle, the outputs)
//! and durably, so the commit that acknowledges them comes after they are on disk.
//! Workers and the holder of each leased tile are stored (a restarted server, or one
//! taking the store over, knows them and takes what they finished); a lease's expiry
//! and heartbeats are not (a loaded lease starts afresh).

mod actor;
mod scheduler;
/// The farm in virtual time (SCALING.md): only for `examples/farm_sim`, behind the
/// `sim` feature, so it does not ship in the server.
#[cfg(feature = "sim")]
pub mod sim;
mod store;

use anyhow::{Context, Result};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tessera_proto::wire::{decode_pixels, TileAssignment, TileKey};
use tessera_tracer::adaptive::{decode_rays, run_result_len, AdaptiveImage, SamplesPerPixel, RAY_WORDS};

use crate::credentials::{new_secret, Caller, WorkerSecret};
use crate::error::quoted;
use crate::files::{sha256_hex, DataDir, TileWrite};
use crate::job::{
    AdaptiveSnapshot, ImageInfo, ImageSnapshot, JobEvent, JobEventKind, JobRecord, JobSnapshot, JobState, Stored,
    TileRecord, TileStatus, TilesSnapshot, WorkerSnapshot,
};
use crate::tile_log;
use crate::tiles::{plan_round, plan_tiles, replan};
use crate::work_wait::WorkWaits;
use scheduler::{Completion, FailureOutcome, Job, NextRound, Scheduler, TileState};
use store::{LoadedJob, NewJob, StoredResult, StoredWorker};

pub use actor::JobBook;
pub use scheduler::Counts;
pub use store::{open as open_store, Store, StoreHeld, StoreSpec};

/// Why the book refused a call: the caller's mistake or a transition the state machine
/// does not allow. Each maps to one HTTP status.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    // Ids a caller sent are quoted cut (`quoted`): a 5000-character id is not echoed.
    #[error("no job `{}`", quoted(.0))]
    UnknownJob(String),
    #[error("worker `{}` is not registered; register again", quoted(.0))]
    UnknownWorker(String),
    #[error("the secret sent is not worker `{}`'s", quoted(.0))]
    WrongSecret(String),
    #[error("job `{}` has no tile or image {tile}", quoted(job))]
    UnknownTile { job: String, tile: u32 },
    #[error("worker `{worker}` does not hold the lease of tile {tile} of job `{job}`")]
    NotLeaseHolder { job: String, tile: u32, worker: String },
    #[error("job `{job}` is {state}")]
    JobEnded { job: String, state: JobState },
    #[error("tile {tile} of job `{job}` is no longer wanted: its image was finished without it (a time limit or a target met)")]
    NotWanted { job: String, tile: u32 },
    #[error("tile {tile} of job `{job}` is already done")]
    TileDone { job: String, tile: u32 },
    #[error("tile {tile} needs {expected} bytes of f32 RGB, got {got}")]
    WrongSize { tile: u32, expected: usize, got: usize },
    #[error("tile {tile}: {bad} of its {total} values are NaN, infinite or negative; the tile goes back to the queue")]
    BadValues { tile: u32, bad: usize, total: usize },
    #[error("image {image} of job `{job}` is not complete")]
    ImageIncomplete { job: String, image: u32 },
    #[error("an image of job `{0}` is being written; delete it again in a moment")]
    Assembling(String),
    #[error("worker `{0}` is disabled: its results are not taken (an admin can make it active)")]
    WorkerDisabled(String),
    #[error("job `{job}` is {state}: only a failed or cancelled job is requeued (re-run a finished one)")]
    NotRequeueable { job: String, state: JobState },
    #[error(
        "the images rendered to a target error would hold {asked} pixels in memory with those already rendering, \
         more than the server's {limit} (--max-adaptive-pixels); submit again when some have finished"
    )]
    AdaptiveBudget { asked: u64, limit: u64 },
}

#[derive(Debug, thiserror::Error)]
pub enum BookError {
    #[error(transparent)]
    Refused(#[from] Refusal),
    /// The database or the disk failed; nothing changed in memory.
    #[error("the job store failed: {0:#}")]
    Store(#[from] anyhow::Error),
}

impl From<rusqlite::Error> for BookError {
    fn from(e: rusqlite::Error) -> Self {
        BookError::Store(e.into())
    }
}

pub type BookResult<T> = Result<T, BookError>;

/// What a submission hands the book, its files already checked.
pub struct Submission {
    /// What users call the job (`JobRecord::name`).
    pub name: String,
    pub priority: i64,
    /// The submitting caller's owner id (`Caller::owner`).
    pub owner: String,
    pub warnings: Vec<tessera_tracer::scene::SceneWarning>,
    /// The bundle (a tar of the job's files), already stored as a blob under this hash.
    pub bundle: String,
    pub scene_path: String,
    pub images: Vec<ImageInfo>,
    /// Each file's path and SHA-256.
    pub files: Vec<(String, String)>,
    /// The side of its tiles (`tiles::plan_tiles`; the book plans every round).
    pub tile_size: u32,
    /// Bytes the upload took (for the metrics).
    pub upload_bytes: u64,
}

/// A tile result as a worker hands it in: the job, the tile's index, its pixels.
pub struct TileResult<'a> {
    pub job: &'a str,
    pub tile: u32,
    pub bytes: &'a [u8],
    /// How long the worker says it took (for the metrics only: a worker could lie).
    pub render: Option<Duration>,
}

/// A result checked, written and committed, for `Book::apply_done`.
struct Accepted<'a> {
    job: &'a str,
    tile: u32,
    image: u32,
    stored: Stored,
    pixels: &'a [f32],
    bytes: usize,
    render: Option<Duration>,
}

/// What a tile result did.
#[derive(Debug, PartialEq)]
pub enum TileOutcome {
    /// Stored; the image is complete (and wants assembling) when `Some`. `round_trip`
    /// is the time since the tile was handed out; `work` its pixel-samples.
    Stored { image_complete: Option<u32>, round_trip: Option<Duration>, work: u64 },
    /// The tile was done already; the copy was dropped.
    Duplicate,
}

/// What DELETE did.
#[derive(Debug)]
pub enum Removal {
    /// The job was active and is cancelled now (a second DELETE removes it).
    Cancelled(Box<JobSnapshot>),
    /// The job had ended; its rows and files are gone.
    Deleted,
}

/// An image found by name: its settings, whether its outputs are written, and (when
/// not) its finished tiles, for a preview.
#[derive(Debug, Clone)]
pub struct ImageLookup {
    pub index: u32,
    pub info: ImageInfo,
    pub assembled: bool,
    pub done_tiles: Vec<TileRecord>,
}

/// Which jobs a list shows: of one state, and whose id, name or scene file holds a text
/// (case-insensitive), when given.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub state: Option<JobState>,
    /// Lower-case.
    pub search: Option<String>,
}

impl JobFilter {
    fn lets_through(&self, job: &JobRecord) -> bool {
        self.state.is_none_or(|s| job.state == s)
            && self
                .search
                .as_deref()
                .is_none_or(|q| [&job.id, &job.name, &job.scene_path].iter().any(|t| t.to_lowercase().contains(q)))
    }
}

struct Inner {
    sched: Scheduler,
    db: Box<dyn Store>,
    /// Images being assembled (`assembly_input` to `image_assembled` or
    /// `assembly_failed`): their job cannot be removed meanwhile, or the assembly would
    /// write its outputs into a folder of no job.
    assembling: std::collections::HashSet<(String, u32)>,
}

/// The book itself: run only on its own thread, by the commands `JobBook` sends it
/// (the lock is taken by that thread alone; it stays so that the book's methods can
/// keep `&self`).
pub struct Book {
    inner: Mutex<Inner>,
    files: Arc<DataDir>,
    keep_tiles: bool,
    /// Pixels of images rendered to a target error that may render at once (their sums
    /// are kept in memory, 48 bytes a pixel).
    max_adaptive_pixels: u64,
    /// Requests for work waiting for tiles, woken when some are queued.
    waits: Arc<WorkWaits>,
    events: tokio::sync::mpsc::UnboundedSender<BookEvent>,
    /// Counts the changes to what job lists show (a job submitted, cancelled, ended or
    /// removed): a cached list page is good only for the version it was built at.
    jobs_version: Arc<std::sync::atomic::AtomicU64>,
}

/// What the book tells the rest of the server, as it happens (`tasks::book_events` acts
/// on each): no handler assembles an image, forgets a preview or counts a metric by
/// hand. Two changes are not sent here, since a hop through this channel would come too
/// late for them: tiles queued wake the held requests for work at once (`WorkWaits`),
/// and job lists follow `jobs_version`, which changes before the call that changed a
/// job answers, so that a client reads its own writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BookEvent {
    /// Every tile of an image is in (or its time is up): assemble it.
    ImageComplete { job: String, image: u32 },
    /// A job was removed with its files: its previews go too.
    JobRemoved(String),
    /// A job was accepted; its upload took `upload_bytes`.
    JobSubmitted { job: String, upload_bytes: u64 },
    /// A job's first tile was handed out.
    JobStarted(String),
    /// A user changed a waiting or running job's priority.
    JobPriority { job: String, priority: i64 },
    /// A tile's result was stored (not a duplicate): `bytes` of it, `render` as its
    /// worker reports it, `round_trip` since it was handed out, `work` pixel-samples.
    TileStored { bytes: usize, render: Option<Duration>, round_trip: Option<Duration>, work: u64 },
    /// A job reached a final state: done, failed or cancelled.
    JobEnded { job: String, state: JobState },
    /// A worker could not render a tile (or sent values that are not finite and ≥ 0).
    TileFailed,
    /// Tiles whose lease ran out went back to the queue.
    LeasesExpired(usize),
    /// A worker left the book; `handed_back` of its tiles were queued again.
    WorkerGone { worker: String, why: WorkerLeft, handed_back: usize },
}

/// Why a worker left the book.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorkerLeft {
    /// It said goodbye (`DELETE /workers/{id}`, a stopping worker).
    SignedOff,
    /// It was silent for ten leases.
    Forgotten,
}

impl WorkerLeft {
    pub fn as_str(self) -> &'static str {
        match self {
            WorkerLeft::SignedOff => "signed_off",
            WorkerLeft::Forgotten => "forgotten",
        }
    }
}

pub type BookEvents = tokio::sync::mpsc::UnboundedReceiver<BookEvent>;

/// What assembling an image takes.
pub enum AssemblyInput {
    /// Tiles of sample passes, summed in pass order from the tile log.
    Tiles(ImageInfo, Vec<TileRecord>),
    /// An image rendered to a target error: the sums of its passes, and the tiles of
    /// its first round when they carry the render passes (`TileRecord::aux`).
    Adaptive(ImageInfo, Box<AdaptiveImage>, Vec<TileRecord>),
}

/// (job, image) pairs whose tiles were all in at start but that were not assembled.
pub type PendingAssembly = Vec<(String, u32)>;

pub fn now_unix() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs() as i64).unwrap_or(0)
}

/// The longest detail a line of a job's event log keeps, in bytes.
const MAX_EVENT_DETAIL: usize = 1000;

/// Whether a job's event log has room for an event of `kind`: the last lines are kept for
/// its end, and tile failures have a bound of their own.
fn log_has_room(counts: store::EventCounts, kind: JobEventKind) -> bool {
    use tessera_proto::rest::{MAX_JOB_EVENTS, MAX_LOGGED_CHANGES, MAX_LOGGED_FAILURES};
    // A job can end, be requeued and end again: its ends have room of their own too.
    let room = if kind.is_final() { MAX_JOB_EVENTS } else { MAX_JOB_EVENTS - 10 };
    (counts.lines as usize) < room
        && (kind != JobEventKind::TileFailed || (counts.failures as usize) < MAX_LOGGED_FAILURES)
        && (!kind.is_change() || (counts.changes as usize) < MAX_LOGGED_CHANGES)
}

fn new_job_id(seq: i64) -> String {
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let h = sha256_hex(format!("{seq}-{nanos}-{}", std::process::id()).as_bytes());
    format!("j{seq}-{}", &h[..10])
}

impl Book {
    /// Opens the book on a data folder: loads every job (tiles in flight go back to the
    /// queue, finished tiles stay finished), removes what no job owns any more (tile
    /// files of assembled images unless `keep_tiles`, folders and bundles of no job), and
    /// returns the images that still need assembling.
    pub fn open(
        files: Arc<DataDir>,
        mut db: Box<dyn Store>,
        lease: Duration,
        keep_tiles: bool,
        max_adaptive_pixels: u64,
        events: tokio::sync::mpsc::UnboundedSender<BookEvent>,
    ) -> Result<(Book, PendingAssembly)> {
        let mut sched = Scheduler::new(lease);
        let mut pending = Vec::new();
        let loaded = db.load_all().context("cannot load the jobs")?;
        let mut ids = std::collections::HashSet::new();
        let mut adaptive = Vec::new();
        let mut held = Vec::new();
        for mut job in loaded {
            let id = job.rec.id.clone();
            let active = !job.rec.state.is_final();
            if active {
                recover_tiles(&files, db.as_mut(), &mut job)?;
            }
            for (i, assembled) in job.assembled.iter().enumerate() {
                let tiles: Vec<TileRecord> = job.tiles.iter().filter(|t| t.image == i as u32).copied().collect();
                if *assembled {
                    if !keep_tiles {
                        files.remove_image_tiles(&id, i as u32, &tiles)?;
                    }
                } else if job.rec.images[i].adaptive.is_some() {
                    if active {
                        adaptive.push((id.clone(), i as u32, tiles, job.stopped[i]));
                    }
                } else if active && tiles.iter().all(|t| t.done()) {
                    pending.push((id.clone(), i as u32));
                }
            }
            let results = std::mem::take(&mut job.results);
            if active {
                held.extend(std::mem::take(&mut job.holders).into_iter().map(|(t, w)| (id.clone(), t, w)));
            }
            ids.insert(id.clone());
            sched.add_job(job.rec, &job.assembled, job.tiles);
            *sched.log_mut(&id).expect("added above") = job.events;
            for (i, r) in results.iter().enumerate() {
                if let Some(r) = r {
                    let spp = SamplesPerPixel { mean: r.spp_mean, min: r.spp_min, max: r.spp_max };
                    sched.set_adaptive_summary(&id, i as u32, r.estimate, spp);
                }
            }
        }
        // Workers stay registered across a restart or a takeover, and get back the tiles
        // they held, each with a fresh lease: what they finished meanwhile is taken.
        let now = Instant::now();
        let (local, remote): (Vec<_>, Vec<_>) =
            db.load_workers().context("cannot load the workers")?.into_iter().partition(|w| w.local);
        // The local pool's workers died with the server that started them.
        db.remove_workers(&local.into_iter().map(|w| w.id).collect::<Vec<_>>())?;
        for w in remote {
            let secret = WorkerSecret::from_hex(&w.secret)
                .ok_or_else(|| anyhow::anyhow!("worker `{}`: its stored secret hash does not parse", w.id))?;
            let age = Duration::from_secs(now_unix().saturating_sub(w.registered_unix).max(0) as u64);
            let registered = now.checked_sub(age).unwrap_or(now);
            // Its address is not kept: after a restart it is a witness of its own.
            let witness = format!("{}, registered before a restart", w.id);
            let threads = w.threads.clamp(1, 1 << 16) as usize;
            let mut worker = scheduler::Worker::new(w.hostname, threads, secret, witness, registered, now);
            (worker.mode, worker.reason) = (w.mode, w.reason);
            sched.add_worker(w.id, worker);
        }
        for (job, tile, worker) in held {
            sched.restore_lease(&job, tile, &worker, now);
        }
        for folder in files.job_folders()? {
            if !ids.contains(&folder) {
                tracing::info!(folder, "removing the files of a job that is no longer in the book");
                files.remove_job(&folder)?;
            }
        }
        let book = Book {
            inner: Mutex::new(Inner { sched, db, assembling: Default::default() }),
            files,
            keep_tiles,
            max_adaptive_pixels,
            waits: Arc::default(),
            events,
            jobs_version: Arc::default(),
        };
        {
            let mut inner = book.lock();
            for (job, image, tiles, stopped) in adaptive {
                if let Some(k) = book.resume_adaptive(&mut inner, &job, image, &tiles, stopped)? {
                    pending.push((job, k));
                }
            }
        }
        book.collect_blobs(&mut book.lock())?;
        Ok((book, pending))
    }

    /// What an adaptive image does once a tile of it finished or its time ran out: the
    /// next round planned, stored and queued; or the image complete (returned, for
    /// assembly); or nothing yet.
    fn advance(&self, inner: &mut Inner, job: &str, image: u32) -> BookResult<Option<u32>> {
        let Some(info) = inner.sched.job(job).and_then(|j| j.rec.images.get(image as usize)).cloned() else {
            return Ok(None);
        };
        let now = Instant::now();
        match inner.sched.next_round(job, image, now, |sums, round, first| plan_round(image, &info, sums, round, first))
        {
            NextRound::Wait => Ok(None),
            NextRound::Complete => {
                inner.sched.apply_complete(job, image);
                Ok(Some(image))
            }
            NextRound::Round(tiles) => {
                inner.db.add_tiles(job, &tiles)?;
                inner.sched.apply_round(job, image, tiles, now);
                self.waits.tiles_queued();
                Ok(None)
            }
        }
    }

    /// Stops the adaptive images whose time is up (recorded, then no tile of theirs is
    /// handed out), plans the rounds whose planning failed to commit, and returns the
    /// images that are complete now, for assembly.
    pub fn advance_adaptive(&self) -> BookResult<Vec<(String, u32)>> {
        let mut inner = self.lock();
        let mut complete = Vec::new();
        for (job, image, needs_stop) in inner.sched.images_to_advance(Instant::now()) {
            if needs_stop {
                inner.db.stop_image(&job, image)?;
                inner.sched.apply_stop(&job, image);
                tracing::info!(job = %job, image, "the image's time limit is up: no more of its tiles are handed out");
            }
            if let Some(k) = self.advance(&mut inner, &job, image)? {
                self.emit(BookEvent::ImageComplete { job: job.clone(), image: k });
                complete.push((job, k));
            }
        }
        Ok(complete)
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // Every method commits before it applies, and applying cannot fail, so state
        // behind a poisoned lock is still consistent.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    #[cfg(test)]
    pub fn files(&self) -> &DataDir {
        &self.files
    }

    /// Tells the server (a closed receiver, in tests, hears nothing).
    fn emit(&self, e: BookEvent) {
        let _ = self.events.send(e);
    }

    /// What job lists show has changed.
    fn jobs_changed(&self) {
        self.jobs_version.fetch_add(1, std::sync::atomic::Ordering::Release);
    }

    /// A job reached a final state (committed).
    fn job_ended(&self, job: &str, state: JobState) {
        self.jobs_changed();
        self.emit(BookEvent::JobEnded { job: job.to_string(), state });
    }

    /// Appends a line to a job's event log, within its bounds (`MAX_JOB_EVENTS`, of
    /// them `MAX_LOGGED_FAILURES` tile failures, and room kept for its end). A line the
    /// store cannot write is a warning: the log is not what the job needs to finish.
    fn log(&self, inner: &mut Inner, job: &str, kind: JobEventKind, detail: String) {
        let Some(counts) = inner.sched.log_mut(job) else { return };
        if !log_has_room(*counts, kind) {
            return;
        }
        let mut detail = detail;
        if detail.len() > MAX_EVENT_DETAIL {
            let cut = (0..=MAX_EVENT_DETAIL).rev().find(|&i| detail.is_char_boundary(i)).unwrap_or(0);
            detail.truncate(cut);
            detail.push('…');
        }
        let n = counts.lines;
        let event = JobEvent { at_unix: now_unix(), kind, detail };
        match inner.db.add_event(job, n, &event) {
            Ok(()) => {
                let counts = inner.sched.log_mut(job).expect("found above");
                counts.lines += 1;
                counts.failures += u32::from(kind == JobEventKind::TileFailed);
                counts.changes += u32::from(kind.is_change());
            }
            Err(e) => tracing::warn!(job, "cannot write a line of the job's event log: {e:#}"),
        }
    }

    /// A job's event log, oldest first, and whether it reached its bounds.
    pub fn events(&self, job: &str, caller: &Caller) -> BookResult<(Vec<JobEvent>, bool)> {
        let mut inner = self.lock();
        let counts = visible(&inner, job, caller)?.log;
        let full = [JobEventKind::Started, JobEventKind::Priority, JobEventKind::TileFailed]
            .into_iter()
            .any(|k| !log_has_room(counts, k));
        Ok((inner.db.load_events(job)?, full))
    }

    pub fn lease_duration(&self) -> Duration {
        self.lock().sched.lease()
    }

    /// Removes every bundle that no job references. Runs under the lock, so a
    /// submission (which checks its bundle under the lock) never loses its own.
    fn collect_blobs(&self, inner: &mut Inner) -> Result<usize> {
        let used = inner.db.referenced_bundles()?;
        let mut n = 0;
        for b in self.files.blobs()? {
            if !used.contains(&b) {
                self.files.remove_blob(&b)?;
                n += 1;
            }
        }
        Ok(n)
    }

    /// Accepts a job: its tiles planned (an image rendered to a target error, its first
    /// round), its rows in one transaction, then it is queued. `store_bundle` stores the
    /// job's bundle again should blob collection have removed it since it was first
    /// stored (collection runs on this thread, so it cannot strike after the check).
    /// Returns the record and how many tiles were planned.
    pub fn submit(&self, sub: Submission, store_bundle: impl FnOnce() -> Result<()>) -> BookResult<(JobRecord, u64)> {
        let mut inner = self.lock();
        self.check_adaptive_budget(&inner, &sub.images)?;
        if !self.files.blob_path(&sub.bundle).exists() {
            store_bundle()?;
        }
        let tiles = plan_tiles(&sub.images, sub.tile_size);
        let detail = format!("{} tiles, priority {}", tiles.len(), sub.priority);
        self.add_job(&mut inner, sub, tiles, detail)
    }

    /// Submits a job again, as a new job: the same files, settings, priority and owner,
    /// and the same tiles, so its images are the first job's to the bit (but for images
    /// rendered for a time, which depend on time). The first job stays as it is.
    pub fn rerun(&self, job: &str, caller: &Caller) -> BookResult<(JobRecord, u64)> {
        let mut inner = self.lock();
        let j = visible(&inner, job, caller)?;
        let (rec, old_tiles) = (j.rec.clone(), j.tile_records());
        self.check_adaptive_budget(&inner, &rec.images)?;
        let files = inner.db.job_files(job)?;
        let tiles = replan(&rec.images, &old_tiles);
        let sub = Submission {
            name: rec.name,
            priority: rec.priority,
            owner: rec.owner,
            warnings: rec.warnings,
            bundle: rec.bundle,
            scene_path: rec.scene_path,
            images: rec.images,
            files,
            tile_size: 0,
            upload_bytes: 0,
        };
        let detail = format!("a re-run of {job}: {} tiles, priority {}", tiles.len(), sub.priority);
        self.add_job(&mut inner, sub, tiles, detail)
    }

    /// Refuses images rendered to a target error past `--max-adaptive-pixels`, with those
    /// already rendering.
    fn check_adaptive_budget(&self, inner: &Inner, images: &[ImageInfo]) -> BookResult<()> {
        let asked: u64 = images.iter().filter(|i| i.adaptive.is_some()).map(|i| i.width as u64 * i.height as u64).sum();
        if asked > 0 {
            let total = inner.sched.adaptive_pixels().saturating_add(asked);
            if total > self.max_adaptive_pixels {
                return Err(Refusal::AdaptiveBudget { asked: total, limit: self.max_adaptive_pixels }.into());
            }
        }
        Ok(())
    }

    /// Stores and queues a new job of `tiles` (its bundle is stored already).
    fn add_job(
        &self,
        inner: &mut Inner,
        sub: Submission,
        tiles: Vec<TileRecord>,
        detail: String,
    ) -> BookResult<(JobRecord, u64)> {
        let new = NewJob {
            name: &sub.name,
            created_unix: now_unix(),
            priority: sub.priority,
            owner: &sub.owner,
            warnings: &sub.warnings,
            bundle: &sub.bundle,
            scene_path: &sub.scene_path,
            images: &sub.images,
            files: &sub.files,
            tiles: &tiles,
        };
        let rec = inner.db.insert_job(&new, new_job_id)?;
        let planned = tiles.len() as u64;
        inner.sched.add_job(rec.clone(), &vec![false; rec.images.len()], tiles);
        self.waits.tiles_queued();
        self.jobs_changed();
        self.log(inner, &rec.id, JobEventKind::Submitted, detail);
        self.emit(BookEvent::JobSubmitted { job: rec.id.clone(), upload_bytes: sub.upload_bytes });
        Ok((rec, planned))
    }

    /// Registers a worker: its id, the secret it must present on every later call (kept
    /// here only as a hash), and the lease.
    /// `local`: one of this server's own pool, which dies with it (not kept across a restart).
    /// `peer`: the address it called from, which tells its failures' witness apart from
    /// others' (`scheduler::MAX_DISTINCT_FAILURES`).
    pub fn register(
        &self,
        hostname: String,
        threads: usize,
        local: bool,
        peer: Option<std::net::IpAddr>,
    ) -> BookResult<(String, String, Duration)> {
        let secret = new_secret()?;
        let hash = WorkerSecret::of(&secret);
        let mut inner = self.lock();
        let id = inner.sched.new_worker_id();
        inner.db.add_worker(&StoredWorker {
            id: id.clone(),
            hostname: hostname.clone(),
            threads: threads.min(1 << 16) as i64,
            secret: hash.to_hex(),
            registered_unix: now_unix(),
            local,
            mode: crate::job::WorkerMode::Active,
            reason: String::new(),
        })?;
        let now = Instant::now();
        // The server's own pool are processes it started, each a witness of its own.
        // Every loopback address is this machine: 127.0.0.2 is no second witness.
        let witness = match peer {
            Some(ip) if !local && ip.is_loopback() => "this machine (loopback)".to_string(),
            Some(ip) if !local => ip.to_string(),
            _ => format!("{id}, of the local pool"),
        };
        inner.sched.add_worker(id.clone(), scheduler::Worker::new(hostname, threads, hash, witness, now, now));
        Ok((id, secret, inner.sched.lease()))
    }

    /// Whether `presented` is worker `id`'s secret (the handle answers it from the
    /// secrets table; this is the same check, for the book's tests).
    #[cfg(test)]
    pub fn authenticate_worker(&self, id: &str, presented: &str) -> BookResult<()> {
        Ok(self.lock().sched.authenticate(id, presented)?)
    }

    /// Whether a bundle may be served: to a registered worker (by its secret), or to a
    /// caller who may see a job that uses it.
    pub fn may_fetch_bundle(&self, hash: &str, worker_secret: Option<&str>, caller: Option<&Caller>) -> bool {
        let inner = self.lock();
        if worker_secret.is_some_and(|s| inner.sched.is_worker_secret(s)) {
            return true;
        }
        caller.is_some_and(|c| {
            inner.sched.jobs_newest_first(None).any(|j| j.rec.bundle == hash && c.may_see(&j.rec.owner))
        })
    }

    /// Leases the next tile to a worker; the job's start is committed first.
    #[cfg(test)]
    pub fn lease_next(&self, worker: &str) -> BookResult<Option<TileAssignment>> {
        Ok(self.lease_batch(worker, 0)?.pop())
    }

    /// Leases tiles to a worker until their work reaches `max_work` pixel-samples (at
    /// least one tile; `Scheduler::pick_batch` bounds the rest). The jobs' starts and the
    /// batch's holder rows are committed before the worker hears of its tiles.
    pub fn lease_batch(&self, worker: &str, max_work: u64) -> BookResult<Vec<TileAssignment>> {
        let mut inner = self.lock();
        let now = Instant::now();
        let picks = inner.sched.pick_batch(worker, now, max_work)?;
        let mut started: Vec<&str> = picks.iter().filter(|p| p.starts_job).map(|p| p.job.as_str()).collect();
        started.dedup();
        let at = now_unix();
        for job in &started {
            inner.db.start_job(job, at)?;
        }
        let rows: Vec<(&str, u32)> = picks.iter().map(|p| (p.job.as_str(), p.tile)).collect();
        inner.db.lease_tiles(worker, &rows)?;
        let leased = picks.iter().map(|p| inner.sched.apply_lease(p, worker, now)).collect();
        if !started.is_empty() {
            self.jobs_changed();
        }
        for job in started {
            inner.sched.set_started(job, at);
            self.log(&mut inner, job, JobEventKind::Started, format!("its first tile went to worker {worker}"));
            self.emit(BookEvent::JobStarted(job.to_string()));
        }
        Ok(leased)
    }

    /// How long an idle worker waits before asking again (longer on a big farm).
    pub fn idle_retry(&self) -> Duration {
        self.lock().sched.idle_retry()
    }

    /// Whether an adaptive image's round is in flight: its next round (new tiles) comes
    /// as soon as those tiles are in.
    pub fn round_ending(&self) -> bool {
        self.lock().sched.round_ending()
    }

    /// A worker leaves; its tiles are handed out again at once. Returns how many.
    pub fn sign_off(&self, worker: &str) -> BookResult<usize> {
        let mut inner = self.lock();
        if !inner.sched.knows_worker(worker) {
            return Err(Refusal::UnknownWorker(worker.to_string()).into());
        }
        inner.db.remove_workers(&[worker.to_string()])?;
        let n = inner.sched.sign_off(worker)?;
        if n > 0 {
            self.waits.tiles_queued();
        }
        self.emit(BookEvent::WorkerGone { worker: worker.to_string(), why: WorkerLeft::SignedOff, handed_back: n });
        Ok(n)
    }

    /// An admin's choice for a worker (`WorkerMode`), with the reason kept and shown.
    /// Disabled, its tiles go back to the queue at once. Returns its view.
    pub fn set_worker_mode(
        &self,
        worker: &str,
        mode: crate::job::WorkerMode,
        reason: &str,
    ) -> BookResult<WorkerSnapshot> {
        let mut inner = self.lock();
        if !inner.sched.knows_worker(worker) {
            return Err(Refusal::UnknownWorker(worker.to_string()).into());
        }
        inner.db.set_worker_mode(worker, mode, reason)?;
        let n = inner.sched.set_worker_mode(worker, mode, reason)?;
        // Tiles handed back, or a worker that may work again (its held ask wakes).
        if n > 0 || mode == crate::job::WorkerMode::Active {
            self.waits.tiles_queued();
        }
        tracing::info!(worker, mode = mode.as_str(), reason, handed_back = n, "worker set {}", mode.as_str());
        drop(inner);
        Ok(self.workers().into_iter().find(|w| w.id == worker).expect("known above"))
    }

    /// Whether a worker may be given tiles (it is registered and neither draining nor
    /// disabled).
    pub fn worker_is_active(&self, worker: &str) -> bool {
        self.lock().sched.worker_mode(worker) == Some(crate::job::WorkerMode::Active)
    }

    /// An admin removes a worker: as if it signed off (its tiles go back to the queue).
    /// A worker still running registers again, as a new worker: to keep one from
    /// working, disable it instead.
    pub fn remove_worker(&self, worker: &str, reason: &str) -> BookResult<usize> {
        let n = self.sign_off(worker)?;
        tracing::info!(worker, reason, handed_back = n, "worker removed by an admin");
        Ok(n)
    }

    /// Extends every lease the worker holds (a batch upload counts as its heartbeat);
    /// returns the tiles it should drop, taken back since it last heard.
    /// `rendering`: the tile it is rendering now, as it says (for the tile map).
    pub fn heartbeat_all(&self, worker: &str, rendering: Option<&TileKey>) -> BookResult<Vec<TileKey>> {
        let mut inner = self.lock();
        let drop = inner.sched.heartbeat_all(worker, Instant::now())?;
        inner.sched.note_rendering(worker, rendering);
        Ok(drop)
    }

    pub fn heartbeat(&self, worker: &str, tiles: &[TileKey], rendering: Option<&TileKey>) -> BookResult<Vec<TileKey>> {
        let mut inner = self.lock();
        let drop = inner.sched.heartbeat(worker, tiles, Instant::now())?;
        inner.sched.note_rendering(worker, rendering);
        Ok(drop)
    }

    /// A worker's result for a tile: checked (the lease holder, the size, every value
    /// finite and ≥ 0), written durably, then committed.
    #[cfg(test)]
    pub fn complete_tile(&self, worker: &str, job: &str, tile: u32, bytes: &[u8]) -> BookResult<TileOutcome> {
        self.complete_tiles(worker, &[TileResult { job, tile, bytes, render: None }])
            .pop()
            .expect("one outcome for one result")
    }

    /// A worker's batch of results, each checked as `complete_tile` checks one; one
    /// outcome per result, in order. The batch costs one sync per tile log and one
    /// commit: the records are appended, each log synced once, then every accepted
    /// tile's row committed in one transaction and applied.
    pub fn complete_tiles(&self, worker: &str, results: &[TileResult]) -> Vec<BookResult<TileOutcome>> {
        let mut out: Vec<Option<BookResult<TileOutcome>>> = results.iter().map(|_| None).collect();
        let mut images = vec![0u32; results.len()];
        // Where each accepted result's ray counts begin, when it carries them.
        let mut rays_at: Vec<Option<usize>> = vec![None; results.len()];
        // Where its render passes' sums begin, when it carries them.
        let mut aux_at: Vec<Option<usize>> = vec![None; results.len()];
        {
            let inner = self.lock();
            let mut seen = std::collections::HashSet::new();
            for (i, r) in results.iter().enumerate() {
                out[i] = if !seen.insert((r.job, r.tile)) {
                    Some(Ok(TileOutcome::Duplicate))
                } else {
                    match inner.sched.check_result(worker, r.job, r.tile, r.bytes.len()) {
                        Ok(Completion::AlreadyDone) => Some(Ok(TileOutcome::Duplicate)),
                        Ok(Completion::Accept(t)) => {
                            images[i] = t.image;
                            rays_at[i] = t.ray_counts.then(|| run_result_len(t.rect, t.pass_count() as usize, false));
                            aux_at[i] = t.aux.then(|| run_result_len(t.rect, t.pass_count() as usize, t.ray_counts));
                            None
                        }
                        Err(e) => Some(Err(e.into())),
                    }
                };
            }
        }
        // The values, outside the lock.
        let mut pixels: Vec<Vec<f32>> = results.iter().map(|_| Vec::new()).collect();
        for i in (0..results.len()).filter(|&i| out[i].is_none()).collect::<Vec<_>>() {
            let r = &results[i];
            let px = decode_pixels(r.bytes).unwrap_or_default();
            let aux = aux_at[i].unwrap_or(px.len()).min(px.len());
            let mut bad = px[..aux].iter().filter(|v| !(v.is_finite() && **v >= 0.0)).count();
            // The passes: finite, and all but the normal's three at least 0.
            bad += px[aux..]
                .chunks_exact(tessera_tracer::passes::AUX_FLOATS)
                .flat_map(|p| p.iter().enumerate())
                .filter(|(k, v)| !(v.is_finite() && (matches!(k, 3..=5) || **v >= 0.0)))
                .count();
            if let Some(at) = rays_at[i] {
                bad += px[at.min(aux)..aux]
                    .chunks_exact(RAY_WORDS)
                    .filter(|w| decode_rays([w[0], w[1]]).is_none())
                    .count();
            }
            if bad > 0 {
                let refusal = Refusal::BadValues { tile: r.tile, bad, total: px.len() };
                out[i] = Some(match self.fail_tile(worker, r.job, r.tile, &refusal.to_string()) {
                    Ok(_) => Err(refusal.into()),
                    Err(e) => Err(e),
                });
            } else {
                pixels[i] = px;
            }
        }
        let todo: Vec<usize> = (0..results.len()).filter(|&i| out[i].is_none()).collect();
        let writes: Vec<TileWrite> = todo
            .iter()
            .map(|&i| TileWrite {
                job: results[i].job,
                image: images[i],
                tile: results[i].tile,
                bytes: results[i].bytes,
            })
            .collect();
        let mut stored = Vec::new();
        for (&i, w) in todo.iter().zip(self.files.write_tiles(&writes)) {
            match w {
                Ok(at) => stored.push((i, at)),
                Err(e) => out[i] = Some(Err(e.into())),
            }
        }
        let mut inner = self.lock();
        // Things may have moved while the files were written (a cancel, a delete, a lease
        // that ran out and was taken by another worker).
        let mut deleted = Vec::new();
        stored.retain(|&(i, _)| {
            let r = &results[i];
            match inner.sched.check_result(worker, r.job, r.tile, r.bytes.len()) {
                Ok(Completion::Accept(_)) => return true,
                Ok(Completion::AlreadyDone) => out[i] = Some(Ok(TileOutcome::Duplicate)),
                Err(refusal) => {
                    if let Refusal::UnknownJob(_) = refusal {
                        // Deleted meanwhile: the record just written recreated its folder.
                        deleted.push(r.job);
                    }
                    out[i] = Some(Err(refusal.into()));
                }
            }
            false
        });
        let rows: Vec<(&str, u32, Stored)> =
            stored.iter().map(|&(i, at)| (results[i].job, results[i].tile, at)).collect();
        let mut failed_jobs: Vec<(String, String)> = Vec::new();
        match inner.db.mark_tiles_done(&rows) {
            Err(e) => {
                let msg = format!("{e:#}");
                for &(i, _) in &stored {
                    out[i] = Some(Err(BookError::Store(anyhow::anyhow!("{msg}"))));
                }
            }
            Ok(()) => {
                for &(i, stored) in &stored {
                    let (r, image, pixels) = (&results[i], images[i], &pixels[i]);
                    let (bytes, render) = (r.bytes.len(), r.render);
                    let a = Accepted { job: r.job, tile: r.tile, image, stored, pixels, bytes, render };
                    out[i] = Some(self.apply_done(&mut inner, worker, a, &mut failed_jobs));
                }
            }
        }
        drop(inner);
        for (job, msg) in failed_jobs {
            if let Err(e) = self.fail_job(&job, &msg) {
                tracing::error!(job, "cannot fail the job: {e}");
            }
        }
        deleted.dedup();
        for job in deleted {
            if let Err(e) = self.files.remove_job(job) {
                tracing::warn!(job, "cannot remove a deleted job's files: {e:#}");
            }
        }
        out.into_iter().map(|o| o.expect("every result has an outcome")).collect()
    }

    /// Applies a committed tile in memory (and an adaptive image's next round). A tile
    /// that does not fit its image's sums fails its job (in `failed_jobs`, once the lock
    /// is released).
    fn apply_done(
        &self,
        inner: &mut Inner,
        worker: &str,
        a: Accepted,
        failed_jobs: &mut Vec<(String, String)>,
    ) -> BookResult<TileOutcome> {
        let Accepted { job, tile, image, stored, pixels: px, bytes, render } = a;
        let now = Instant::now();
        let round_trip = inner.sched.lease_age(job, tile, now);
        let work = inner.sched.job(job).and_then(|j| j.tile_record(tile)).map_or(0, |t| t.work());
        self.emit(BookEvent::TileStored { bytes, render, round_trip, work });
        let mut image_complete = inner.sched.apply_done(job, tile, worker, stored, now);
        let adaptive = inner.sched.job(job).is_some_and(|j| j.rec.images[image as usize].adaptive.is_some());
        if adaptive && !failed_jobs.iter().any(|(j, _)| j == job) {
            // Checked against its record's size already; a run that does not fit the
            // sums would be a planning bug, and the image cannot go on without it.
            if let Err(e) = inner.sched.add_adaptive_result(job, tile, px) {
                let msg = format!("tile {tile} does not fit its image's sums: {e}");
                tracing::error!(job, "{msg}");
                failed_jobs.push((job.to_string(), msg));
                return Ok(TileOutcome::Stored { image_complete: None, round_trip, work });
            }
            image_complete = self.advance(inner, job, image)?;
        }
        if let Some(image) = image_complete {
            self.emit(BookEvent::ImageComplete { job: job.to_string(), image });
        }
        Ok(TileOutcome::Stored { image_complete, round_trip, work })
    }

    /// A worker could not render a tile it holds (or sent bad values for it). Returns
    /// whether the job failed.
    pub fn fail_tile(&self, worker: &str, job: &str, tile: u32, error: &str) -> BookResult<bool> {
        let mut inner = self.lock();
        let outcome = inner.sched.check_failure(worker, job, tile)?;
        let mut failed = None;
        if let FailureOutcome::FailJob(msg) = &outcome {
            let msg = format!("{msg}; last error: {error}");
            inner.db.set_state(job, JobState::Failed, Some(&msg), Some(now_unix()))?;
            self.job_ended(job, JobState::Failed);
            failed = Some(msg);
        }
        inner.sched.apply_failure(worker, job, tile, error, &outcome, now_unix());
        if outcome == FailureOutcome::Requeue {
            // Its failing worker is not its holder after a restart.
            if let Err(e) = inner.db.release_tiles(job, Some(tile)) {
                tracing::warn!(job, tile, "cannot forget a failed tile's holder: {e:#}");
            }
        }
        self.log(&mut inner, job, JobEventKind::TileFailed, format!("tile {tile} on worker {worker}: {error}"));
        if let Some(msg) = failed {
            self.log(&mut inner, job, JobEventKind::Failed, msg);
        }
        if outcome == FailureOutcome::Requeue {
            self.waits.tiles_queued();
        }
        self.emit(BookEvent::TileFailed);
        Ok(matches!(outcome, FailureOutcome::FailJob(_)))
    }

    /// Cancels an active job; an ended one is refused (its results stay).
    pub fn cancel(&self, job: &str, caller: &Caller) -> BookResult<JobSnapshot> {
        let mut inner = self.lock();
        visible(&inner, job, caller)?;
        still_active(&inner, job)?;
        let now = now_unix();
        inner.db.set_state(job, JobState::Cancelled, None, Some(now))?;
        inner.sched.apply_end(job, JobState::Cancelled, None, now);
        self.job_ended(job, JobState::Cancelled);
        self.log(&mut inner, job, JobEventKind::Cancelled, String::new());
        Ok(snapshot(inner.sched.job(job).expect("checked above"), Instant::now()))
    }

    /// A waiting or running job's new priority: from its next tile on, it is handed out
    /// before jobs of a lower one. An ended job's is not changed (there is nothing left
    /// to order).
    pub fn set_priority(&self, job: &str, priority: i64, caller: &Caller) -> BookResult<JobSnapshot> {
        let mut inner = self.lock();
        visible(&inner, job, caller)?;
        still_active(&inner, job)?;
        let was = inner.sched.job(job).map_or(0, |j| j.rec.priority);
        if was == priority {
            return Ok(snapshot(inner.sched.job(job).expect("checked above"), Instant::now()));
        }
        inner.db.set_priority(job, priority)?;
        inner.sched.set_priority(job, priority);
        self.jobs_changed();
        self.log(&mut inner, job, JobEventKind::Priority, format!("{was} → {priority}"));
        self.emit(BookEvent::JobPriority { job: job.to_string(), priority });
        Ok(snapshot(inner.sched.job(job).expect("checked above"), Instant::now()))
    }

    /// Pauses a waiting or running job (no tile of it is handed out; those held are
    /// rendered and taken), or resumes it. Pausing a paused job changes nothing.
    pub fn set_paused(&self, job: &str, paused: bool, caller: &Caller) -> BookResult<JobSnapshot> {
        let mut inner = self.lock();
        visible(&inner, job, caller)?;
        still_active(&inner, job)?;
        if inner.sched.job(job).is_some_and(|j| j.rec.paused != paused) {
            inner.db.set_paused(job, paused)?;
            inner.sched.set_paused(job, paused, Instant::now());
            self.jobs_changed();
            let kind = if paused { JobEventKind::Paused } else { JobEventKind::Resumed };
            self.log(&mut inner, job, kind, String::new());
            if !paused {
                self.waits.tiles_queued();
            }
            tracing::info!(job, "{}", if paused { "paused" } else { "resumed" });
        }
        Ok(snapshot(inner.sched.job(job).expect("checked above"), Instant::now()))
    }

    /// Makes a failed or cancelled job active again: every unfinished tile is queued
    /// anew and the failures counted against its tiles and workers are forgotten; what
    /// was finished stays finished. An image whose tiles were all in is assembled again
    /// (it is what failed, or what a cancel came before), and an image rendered to a
    /// target error gets its sums back from its tile log. Its time limits start again.
    pub fn requeue(&self, job: &str, caller: &Caller) -> BookResult<JobSnapshot> {
        let mut inner = self.lock();
        let j = visible(&inner, job, caller)?;
        if !matches!(j.rec.state, JobState::Failed | JobState::Cancelled) {
            return Err(Refusal::NotRequeueable { job: job.to_string(), state: j.rec.state }.into());
        }
        let unassembled: Vec<ImageInfo> =
            j.rec.images.iter().zip(&j.images).filter(|(_, p)| !p.assembled).map(|(i, _)| i.clone()).collect();
        self.check_adaptive_budget(&inner, &unassembled)?;
        let started = j.rec.started_unix.is_some();
        let state = if started { JobState::Running } else { JobState::Queued };
        inner.db.release_tiles(job, None)?;
        inner.db.set_state(job, state, None, None)?;
        let scheduler::TakenJob { mut rec, assembled, stopped, tiles, log } =
            inner.sched.take_job(job).expect("found above");
        if rec.paused {
            // A pause ends with its job: requeued, it renders.
            inner.db.set_paused(job, false)?;
        }
        (rec.state, rec.error, rec.finished_unix, rec.paused) = (state, None, None, false);
        let queued = tiles.iter().filter(|t| !t.done()).count();
        inner.sched.add_job(rec, &assembled, tiles.clone());
        *inner.sched.log_mut(job).expect("added above") = log;
        let mut complete = Vec::new();
        for (k, info) in inner.sched.job(job).expect("added above").rec.images.clone().iter().enumerate() {
            let image_tiles: Vec<TileRecord> = tiles.iter().filter(|t| t.image == k as u32).copied().collect();
            if assembled[k] {
                continue;
            }
            if info.adaptive.is_some() {
                if let Some(img) = self.resume_adaptive(&mut inner, job, k as u32, &image_tiles, stopped[k])? {
                    complete.push(img);
                }
            } else if image_tiles.iter().all(|t| t.done()) {
                complete.push(k as u32);
            }
        }
        self.waits.tiles_queued();
        self.jobs_changed();
        self.log(&mut inner, job, JobEventKind::Requeued, format!("{queued} unfinished tiles queued again"));
        tracing::info!(job, queued, "requeued");
        for image in complete {
            self.emit(BookEvent::ImageComplete { job: job.to_string(), image });
        }
        Ok(snapshot(inner.sched.job(job).expect("added above"), Instant::now()))
    }

    /// An adaptive image of an active job, loaded or requeued: its finished passes added
    /// again in tile order (a grid tile's rounds are in increasing tile numbers), then the
    /// same decision as when its last tile came. Returns the image when it is complete.
    fn resume_adaptive(
        &self,
        inner: &mut Inner,
        job: &str,
        image: u32,
        tiles: &[TileRecord],
        stopped: bool,
    ) -> BookResult<Option<u32>> {
        let mut source = self.files.tile_source(job, image);
        for t in tiles.iter().filter(|t| t.done()) {
            let px = decode_pixels(&source.read(t)?).context("a tile's result is not f32 data")?;
            inner.sched.add_adaptive_result(job, t.index, &px).with_context(|| format!("job `{job}`"))?;
        }
        if stopped {
            inner.sched.apply_stop(job, image);
        }
        self.advance(inner, job, image)
    }

    /// DELETE: cancels an active job; removes an ended one (rows, files, its bundle if
    /// no other job uses it).
    pub fn cancel_or_delete(&self, job: &str, caller: &Caller) -> BookResult<Removal> {
        let mut inner = self.lock();
        visible(&inner, job, caller)?;
        if inner.sched.check_cancel(job)? {
            let now = now_unix();
            inner.db.set_state(job, JobState::Cancelled, None, Some(now))?;
            inner.sched.apply_end(job, JobState::Cancelled, None, now);
            self.job_ended(job, JobState::Cancelled);
            self.log(&mut inner, job, JobEventKind::Cancelled, String::new());
            let j = inner.sched.job(job).expect("checked above");
            return Ok(Removal::Cancelled(Box::new(snapshot(j, Instant::now()))));
        }
        if inner.assembling.iter().any(|(j, _)| j == job) {
            return Err(Refusal::Assembling(job.to_string()).into());
        }
        self.delete_locked(&mut inner, job)?;
        Ok(Removal::Deleted)
    }

    fn delete_locked(&self, inner: &mut Inner, job: &str) -> Result<()> {
        inner.db.delete_job(job)?;
        inner.sched.remove_job(job);
        // The rows are gone: a crash from here on leaves files that the next start removes.
        self.files.remove_job(job)?;
        self.collect_blobs(inner)?;
        self.jobs_changed();
        self.emit(BookEvent::JobRemoved(job.to_string()));
        Ok(())
    }

    /// Removes every job that ended more than `age` ago. Returns how many.
    pub fn remove_ended_before(&self, age: Duration) -> Result<usize> {
        let cutoff = now_unix() - age.as_secs() as i64;
        let mut inner = self.lock();
        let mut ids = inner.sched.ended_before(cutoff);
        // A job whose image is still being written goes at the next look.
        ids.retain(|id| !inner.assembling.iter().any(|(j, _)| j == id));
        for id in &ids {
            self.delete_locked(&mut inner, id)?;
            tracing::info!(job = %id, "removed by the retention setting");
        }
        Ok(ids.len())
    }

    /// What assembling an image needs: its settings and its tiles, or an adaptive
    /// image's sums.
    /// Claims the image until `image_assembled`, `assembly_failed` or `release_assembly`:
    /// its job is not removed meanwhile. `None` when there is nothing to assemble (the
    /// job is gone, or another assembly of the image holds the claim).
    pub fn assembly_input(&self, job: &str, image: u32) -> Option<AssemblyInput> {
        let mut inner = self.lock();
        let j = inner.sched.job(job)?;
        let info = j.rec.images.get(image as usize)?.clone();
        let input = if info.adaptive.is_some() {
            let sums = inner.sched.adaptive_sums(job, image)?.clone();
            let aux = j.image_tiles(image, true).into_iter().filter(|t| t.aux).collect();
            AssemblyInput::Adaptive(info, Box::new(sums), aux)
        } else {
            AssemblyInput::Tiles(info, j.image_tiles(image, false))
        };
        inner.assembling.insert((job.to_string(), image)).then_some(input)
    }

    /// Gives up an image's claim (an assembly that ended without a verdict).
    pub fn release_assembly(&self, job: &str, image: u32) {
        self.lock().assembling.remove(&(job.to_string(), image));
    }

    /// Records an image whose outputs are on disk; then removes its tile files (unless
    /// kept). Returns whether the job is done.
    /// `denoised_s`: how long its denoise took, for the event log.
    pub fn image_assembled(&self, job: &str, image: u32, denoised_s: Option<f64>) -> BookResult<bool> {
        let (finishes, tiles) = {
            let mut inner = self.lock();
            inner.assembling.remove(&(job.to_string(), image));
            let finishes = inner.sched.check_assembled(job, image)?;
            let now = now_unix();
            let result = inner.sched.job(job).and_then(|j| j.images[image as usize].adaptive.as_ref()).map(|a| {
                StoredResult { estimate: a.estimate, spp_mean: a.spp.mean, spp_min: a.spp.min, spp_max: a.spp.max }
            });
            inner.db.assemble_image(job, image, finishes.then_some(now), result.as_ref())?;
            inner.sched.apply_assembled(job, image, finishes, Instant::now(), now);
            let name = inner.sched.job(job).map(|j| j.rec.images[image as usize].name.clone()).unwrap_or_default();
            let detail = match denoised_s {
                Some(s) => format!("{name}, denoised in {s:.2} s"),
                None => name,
            };
            self.log(&mut inner, job, JobEventKind::ImageAssembled, detail);
            if finishes {
                self.job_ended(job, JobState::Done);
                self.log(&mut inner, job, JobEventKind::Done, String::new());
            }
            (finishes, inner.sched.job(job).map(|j| j.image_tiles(image, false)).unwrap_or_default())
        };
        if !self.keep_tiles {
            self.files.remove_image_tiles(job, image, &tiles)?;
        }
        Ok(finishes)
    }

    /// Assembly failed: the job fails with `msg`.
    pub fn assembly_failed(&self, job: &str, image: u32, msg: &str) -> BookResult<()> {
        self.lock().assembling.remove(&(job.to_string(), image));
        self.fail_job(job, msg)
    }

    /// Fails an active job with `msg` (an ended one keeps its state).
    fn fail_job(&self, job: &str, msg: &str) -> BookResult<()> {
        let mut inner = self.lock();
        if inner.sched.check_cancel(job)? {
            let now = now_unix();
            inner.db.set_state(job, JobState::Failed, Some(msg), Some(now))?;
            inner.sched.apply_end(job, JobState::Failed, Some(msg), now);
            self.job_ended(job, JobState::Failed);
            self.log(&mut inner, job, JobEventKind::Failed, msg.to_string());
        }
        Ok(())
    }

    /// The server was not running for `by` (see `Scheduler::extend_leases`).
    pub fn extend_leases(&self, by: Duration) {
        self.lock().sched.extend_leases(by)
    }

    /// Hands tiles whose lease ran out to the queue again. Returns how many.
    /// Workers silent for ten leases are forgotten, and their rows removed after: a row
    /// the store failed to remove only comes back as a worker that is forgotten again.
    pub fn expire(&self) -> usize {
        let mut inner = self.lock();
        let (n, gone) = inner.sched.expire(Instant::now());
        if n > 0 {
            self.waits.tiles_queued();
            self.emit(BookEvent::LeasesExpired(n));
        }
        if !gone.is_empty() {
            if let Err(e) = inner.db.remove_workers(&gone) {
                tracing::warn!("cannot remove the rows of {} forgotten workers: {e:#}", gone.len());
            }
        }
        for worker in gone {
            // Silent for ten leases, it holds none: they ran out long before.
            self.emit(BookEvent::WorkerGone { worker, why: WorkerLeft::Forgotten, handed_back: 0 });
        }
        n
    }

    /// An image of a job by its served name, with what serving it needs.
    pub fn image(&self, job: &str, name: &str, caller: &Caller) -> BookResult<Option<ImageLookup>> {
        let inner = self.lock();
        let j = visible(&inner, job, caller)?;
        let Some(k) = j.rec.images.iter().position(|i| i.name == name) else { return Ok(None) };
        let assembled = j.images[k].assembled;
        let done_tiles = if assembled { Vec::new() } else { j.image_tiles(k as u32, true) };
        Ok(Some(ImageLookup { index: k as u32, info: j.rec.images[k].clone(), assembled, done_tiles }))
    }

    /// Every tile of a job with its state.
    pub fn tile_map(&self, job: &str, caller: &Caller) -> BookResult<TilesSnapshot> {
        let inner = self.lock();
        let j = visible(&inner, job, caller)?;
        // An ended job's tiles are nobody's: one leased when it ended is not rendering,
        // and none left is rendered; nor those of an image whose time ran out.
        let ended = j.rec.state.is_final();
        let closed = |image: u32| j.images.get(image as usize).is_some_and(|i| i.stopped);
        let tiles = j
            .tile_states()
            .map(|(rec, state)| {
                let status = match state {
                    TileState::Queued | TileState::Leased { .. } if ended => TileStatus::Skipped,
                    TileState::Queued if closed(rec.image) => TileStatus::Skipped,
                    TileState::Queued => TileStatus::Queued,
                    TileState::Leased { worker, .. }
                        if inner.sched.is_rendering(worker, &TileKey { job_id: job.to_string(), tile: rec.index }) =>
                    {
                        TileStatus::Rendering(worker.clone())
                    }
                    TileState::Leased { worker, .. } => TileStatus::Held(worker.clone()),
                    TileState::Done => TileStatus::Done,
                };
                (*rec, status)
            })
            .collect();
        Ok(TilesSnapshot { rec: j.rec.clone(), tiles })
    }

    /// One job, with why it waits when the farm has no active worker for it (only here,
    /// not in lists: a list page is cached by the jobs' changes, not the workers').
    pub fn view(&self, job: &str, caller: &Caller) -> BookResult<JobSnapshot> {
        let inner = self.lock();
        let j = visible(&inner, job, caller)?;
        let mut s = snapshot(j, Instant::now());
        if !j.rec.state.is_final() && !j.rec.paused && j.has_queued_tile() {
            s.waiting = inner.sched.no_active_worker(Instant::now());
        }
        Ok(s)
    }

    /// A page of the caller's jobs, newest first, after the job `after`, of those
    /// `filter` lets through; whether more follow.
    pub fn list(
        &self,
        filter: &JobFilter,
        after: Option<&str>,
        limit: usize,
        caller: &Caller,
    ) -> BookResult<(Vec<JobSnapshot>, bool)> {
        let inner = self.lock();
        let after_seq = match after {
            Some(id) => Some(visible(&inner, id, caller)?.rec.seq),
            None => None,
        };
        let now = Instant::now();
        let mut jobs = Vec::with_capacity(limit.min(256));
        let mut more = false;
        let mine = inner.sched.jobs_newest_first(after_seq).filter(|j| caller.may_see(&j.rec.owner));
        for j in mine.filter(|j| filter.lets_through(&j.rec)) {
            if jobs.len() == limit {
                more = true;
                break;
            }
            jobs.push(snapshot(j, now));
        }
        Ok((jobs, more))
    }

    pub fn counts(&self) -> Counts {
        let mut c = self.lock().sched.counts();
        c.workers_waiting = self.waits.parked();
        c
    }

    pub fn workers(&self) -> Vec<WorkerSnapshot> {
        let inner = self.lock();
        let now = Instant::now();
        let mut v: Vec<WorkerSnapshot> = inner
            .sched
            .workers()
            .map(|(id, w)| WorkerSnapshot {
                id: id.clone(),
                hostname: w.hostname.clone(),
                threads: w.threads,
                held: {
                    let mut held: Vec<TileKey> = w.tiles.iter().cloned().collect();
                    held.sort_by(|a, b| (&a.job_id, a.tile).cmp(&(&b.job_id, b.tile)));
                    held
                },
                tiles_done: w.tiles_done,
                rendering: w.rendering.clone().filter(|k| w.tiles.contains(k)),
                since_seen: now.duration_since(w.last_seen),
                since_registered: now.duration_since(w.registered),
                mode: w.mode,
                reason: w.reason.clone(),
            })
            .collect();
        v.sort_by(|a, b| a.id.cmp(&b.id));
        v
    }
}

/// Refuses a job that has ended (`Refusal::JobEnded`): there is nothing left to cancel
/// or to order.
fn still_active(inner: &Inner, job: &str) -> BookResult<()> {
    if !inner.sched.check_cancel(job)? {
        let state = inner.sched.job(job).map(|j| j.rec.state).unwrap_or(JobState::Done);
        return Err(Refusal::JobEnded { job: job.to_string(), state }.into());
    }
    Ok(())
}

/// A job the caller may see; to anyone else it does not exist (404, not 403: ids are not
/// confirmed to strangers).
fn visible<'a>(inner: &'a Inner, job: &str, caller: &Caller) -> Result<&'a Job, Refusal> {
    inner.sched.job(job).filter(|j| caller.may_see(&j.rec.owner)).ok_or_else(|| Refusal::UnknownJob(job.to_string()))
}

/// Finds the finished tiles of an active job's unassembled images in their logs
/// (`tile_log::recover`) and commits those whose commit was lost (a power loss after
/// the acknowledgement); cuts torn records off the logs' ends.
fn recover_tiles(files: &DataDir, db: &mut dyn Store, job: &mut LoadedJob) -> Result<()> {
    let id = job.rec.id.clone();
    let mut recovered = Vec::new();
    for (image, _) in job.assembled.iter().enumerate().filter(|(_, a)| !**a) {
        let tiles = &job.tiles;
        let committed = |tile: u32, at: u64| {
            tiles.get(tile as usize).is_some_and(|t| t.stored == Some(Stored::Log(at)) && t.image == image as u32)
        };
        for f in tile_log::recover(&files.tile_log_path(&id, image as u32), committed)? {
            let Some(t) = job.tiles.get_mut(f.tile as usize) else { continue };
            // A second copy of a finished tile (two holders), or a record that is not
            // this image's tile: the committed state stands.
            if t.done() || t.image != image as u32 || f.len != t.result_bytes() {
                continue;
            }
            t.stored = Some(Stored::Log(f.at));
            recovered.push((f.tile, Stored::Log(f.at)));
        }
    }
    if !recovered.is_empty() {
        tracing::info!(job = %id, tiles = recovered.len(), "recovered finished tiles from the tile logs");
        db.mark_tiles_recovered(&id, &recovered)?;
    }
    Ok(())
}

/// A job's snapshot at `now`.
fn snapshot(j: &Job, now: Instant) -> JobSnapshot {
    // A paused job's clocks stand still.
    let now = j.paused_since().unwrap_or(now);
    let images = j
        .images
        .iter()
        .map(|p| ImageSnapshot {
            tiles_done: p.tiles_done,
            tiles_total: p.tiles_total,
            work_done: p.work_done,
            work_total: p.work_total,
            work_before: p.work_before,
            assembled: p.assembled,
            elapsed_s: match (p.finished_after, p.first_tile_at) {
                (Some(d), _) => d.as_secs_f64(),
                (None, Some(t)) => now.duration_since(t).as_secs_f64(),
                _ => 0.0,
            },
            errors: p.errors.iter().cloned().collect(),
            adaptive: p.adaptive.as_ref().map(|a| AdaptiveSnapshot {
                spec: a.spec,
                estimate: a.estimate,
                first_estimate: a.history.first().map(|h| h.1),
                best_estimate: a.history.iter().map(|h| h.1).reduce(f64::min),
                spp: a.spp,
                time_to_target: a.time_to_target(),
            }),
        })
        .collect();
    JobSnapshot { rec: j.rec.clone(), images, waiting: None }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sqlite(files: &DataDir) -> Box<dyn Store> {
        open_store(&StoreSpec::Sqlite(None), &files.database_path()).unwrap()
    }

    /// Events nobody listens to (the book's tests look at its answers).
    fn no_events() -> tokio::sync::mpsc::UnboundedSender<BookEvent> {
        tokio::sync::mpsc::unbounded_channel().0
    }

    fn book(dir: &std::path::Path) -> Book {
        let files = Arc::new(DataDir::open(dir).unwrap());
        Book::open(files.clone(), sqlite(&files), Duration::from_secs(30), false, 1 << 20, no_events()).unwrap().0
    }

    fn submission() -> Submission {
        let images = vec![ImageInfo {
            camera: 0,
            camera_id: "c".into(),
            image_name: "a.png".into(),
            name: "a".into(),
            width: 8,
            height: 8,
            num_samples: 1,
            tonemap: None,
            adaptive: None,
            scale: None,
            passes: Vec::new(),
            denoise: false,
        }];
        Submission {
            name: "s".into(),
            priority: 0,
            owner: String::new(),
            warnings: vec![],
            bundle: "b".into(),
            scene_path: "s.xml".into(),
            images,
            files: vec![],
            tile_size: 4,
            upload_bytes: 100,
        }
    }

    #[test]
    fn a_complete_image_is_told_and_its_job_is_not_removed_while_it_is_written() {
        let d = tempfile::tempdir().unwrap();
        let files = Arc::new(DataDir::open(d.path()).unwrap());
        let (tell, mut heard) = tokio::sync::mpsc::unbounded_channel();
        let book = Book::open(files.clone(), sqlite(&files), Duration::from_secs(30), false, 1 << 20, tell).unwrap().0;
        let version = book.jobs_version.load(std::sync::atomic::Ordering::Acquire);
        let job = book.submit(submission(), || Ok(())).unwrap().0.id;
        assert!(book.jobs_version.load(std::sync::atomic::Ordering::Acquire) > version, "a submission changes lists");
        assert_eq!(heard.try_recv(), Ok(BookEvent::JobSubmitted { job: job.clone(), upload_bytes: 100 }));
        let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
        let px = vec![0u8; 4 * 4 * 12];
        for k in 0..4 {
            let a = book.lease_next(&w).unwrap().unwrap();
            if k == 0 {
                assert_eq!(heard.try_recv(), Ok(BookEvent::JobStarted(job.clone())), "the first lease starts it");
            }
            book.complete_tile(&w, &job, a.tile, &px).unwrap();
            // Each stored tile is told, for the metrics: 16 pixel-samples of 192 bytes.
            match heard.try_recv() {
                Ok(BookEvent::TileStored { bytes: 192, render: None, round_trip: Some(_), work: 16 }) => {}
                other => panic!("tile {k}: {other:?}"),
            }
        }
        // A duplicate is not counted.
        assert_eq!(book.complete_tile(&w, &job, 0, &px).unwrap(), TileOutcome::Duplicate);
        assert_eq!(heard.try_recv(), Ok(BookEvent::ImageComplete { job: job.clone(), image: 0 }));
        assert!(heard.try_recv().is_err(), "told once");
        // Claimed by its assembly: a second claim gets nothing; the job, cancelled, is
        // not removed until the claim goes.
        assert!(book.assembly_input(&job, 0).is_some());
        assert!(book.assembly_input(&job, 0).is_none(), "two assemblies of one image");
        assert!(matches!(book.cancel_or_delete(&job, &Caller::anyone()), Ok(Removal::Cancelled(_))));
        let ended = BookEvent::JobEnded { job: job.clone(), state: JobState::Cancelled };
        assert_eq!(heard.try_recv(), Ok(ended), "the cancel is told");
        let e = book.cancel_or_delete(&job, &Caller::anyone()).expect_err("removed while being written");
        assert!(matches!(e, BookError::Refused(Refusal::Assembling(_))), "{e}");
        assert_eq!(book.remove_ended_before(Duration::ZERO).unwrap(), 0, "retention waits for the claim too");
        book.release_assembly(&job, 0);
        assert!(matches!(book.cancel_or_delete(&job, &Caller::anyone()), Ok(Removal::Deleted)));
        assert_eq!(heard.try_recv(), Ok(BookEvent::JobRemoved(job.clone())));
        assert!(!files.job_dir(&job).exists());
        book.sign_off(&w).unwrap();
        let gone = BookEvent::WorkerGone { worker: w, why: WorkerLeft::SignedOff, handed_back: 0 };
        assert_eq!(heard.try_recv(), Ok(gone));
    }

    /// An id a caller sent is quoted cut in the refusal, not echoed whole.
    #[test]
    fn refusals_quote_long_ids_cut() {
        let long = "j".repeat(5000);
        for r in [
            Refusal::UnknownJob(long.clone()),
            Refusal::UnknownWorker(long.clone()),
            Refusal::UnknownTile { job: long.clone(), tile: 3 },
        ] {
            let m = r.to_string();
            assert!(m.len() < 400 && m.contains("(5000 bytes)"), "{m}");
        }
        assert_eq!(Refusal::UnknownJob("j1-ab".into()).to_string(), "no job `j1-ab`");
    }

    /// The tile map outlines only the tile a worker says it renders; those fetched ahead
    /// are held. A worker cannot mark a tile it does not hold.
    #[test]
    fn the_map_shows_rendering_only_what_the_worker_says_it_renders() {
        let d = tempfile::tempdir().unwrap();
        let anyone = Caller::anyone();
        let book = book(d.path());
        let job = book.submit(submission(), || Ok(())).unwrap().0.id;
        let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
        let (other, _, _) = book.register("o".into(), 1, false, None).unwrap();
        let held: Vec<u32> = (0..3).map(|_| book.lease_next(&w).unwrap().unwrap().tile).collect();
        let theirs = book.lease_next(&other).unwrap().unwrap().tile;
        let states = |book: &Book| -> Vec<TileStatus> {
            book.tile_map(&job, &anyone).unwrap().tiles.into_iter().map(|(_, s)| s).collect()
        };
        let key = |tile| TileKey { job_id: job.clone(), tile };
        assert!(states(&book).iter().all(|s| !matches!(s, TileStatus::Rendering(_))), "nobody said so yet");
        book.heartbeat(&w, &[key(held[0])], Some(&key(held[1]))).unwrap();
        let now = states(&book);
        assert_eq!(now[held[1] as usize], TileStatus::Rendering(w.clone()));
        assert_eq!(now[held[0] as usize], TileStatus::Held(w.clone()), "fetched ahead");
        assert_eq!(now[theirs as usize], TileStatus::Held(other.clone()));
        let views = book.workers();
        assert_eq!(views.iter().find(|v| v.id == w).unwrap().rendering, Some(key(held[1])));
        // Another worker's tile, or one never leased, is not taken.
        book.heartbeat_all(&w, Some(&key(theirs))).unwrap();
        assert!(states(&book).iter().all(|s| !matches!(s, TileStatus::Rendering(_))));
        book.heartbeat_all(&w, Some(&key(held[2]))).unwrap();
        // Handed in, it is done, not rendering.
        book.complete_tile(&w, &job, held[2], &[0u8; 4 * 4 * 12]).unwrap();
        assert_eq!(states(&book)[held[2] as usize], TileStatus::Done);
        assert!(book.workers().iter().find(|v| v.id == w).unwrap().rendering.is_none());
    }

    #[test]
    fn a_paused_job_waits_a_requeued_one_goes_on_and_a_rerun_gets_the_same_tiles() {
        let d = tempfile::tempdir().unwrap();
        let anyone = Caller::anyone();
        let px = vec![0u8; 4 * 4 * 12];
        let job = {
            let book = book(d.path());
            let job = book.submit(submission(), || Ok(())).unwrap().0.id;
            let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
            assert!(book.set_paused(&job, true, &anyone).unwrap().rec.paused);
            assert!(book.lease_next(&w).unwrap().is_none(), "a paused job hands out nothing");
            assert!(!book.set_paused(&job, false, &anyone).unwrap().rec.paused);
            let a = book.lease_next(&w).unwrap().expect("resumed, it hands out tiles");
            book.complete_tile(&w, &job, a.tile, &px).unwrap();
            // Cancelled while paused: a requeue is not paused.
            book.set_paused(&job, true, &anyone).unwrap();
            book.cancel(&job, &anyone).unwrap();
            let e = book.set_paused(&job, true, &anyone).expect_err("an ended job does not pause");
            assert!(matches!(e, BookError::Refused(Refusal::JobEnded { .. })), "{e}");
            job
        };
        // After a restart: requeued, it keeps its finished tile and renders the rest.
        let book = book(d.path());
        let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
        let v = book.requeue(&job, &anyone).unwrap();
        assert_eq!(
            (v.rec.state, v.tiles_done(), v.rec.error.as_deref(), v.rec.paused),
            (JobState::Running, 1, None, false)
        );
        let e = book.requeue(&job, &anyone).expect_err("an active job is not requeued");
        assert!(matches!(e, BookError::Refused(Refusal::NotRequeueable { .. })), "{e}");
        while let Some(a) = book.lease_next(&w).unwrap() {
            book.complete_tile(&w, &job, a.tile, &px).unwrap();
        }
        assert!(book.assembly_input(&job, 0).is_some());
        assert!(book.image_assembled(&job, 0, None).unwrap(), "the job is done");
        // A re-run is a new job of the first one's tiles, owned as it was.
        let (again, planned) = book.rerun(&job, &anyone).unwrap();
        assert_ne!(again.id, job);
        let tiles = |id: &str| -> Vec<(tessera_tracer::render::Rect, u32, u32)> {
            let inner = book.lock();
            let j = inner.sched.job(id).unwrap();
            j.tile_records().iter().map(|t| (t.rect, t.samples_start, t.samples_end)).collect()
        };
        assert_eq!((planned, tiles(&again.id)), (4, tiles(&job)));
        assert_eq!((again.name.as_str(), again.state), ("s", JobState::Queued));
        let (log, full) = book.events(&job, &anyone).unwrap();
        use JobEventKind::*;
        let kinds: Vec<JobEventKind> = log.iter().map(|e| e.kind).collect();
        assert_eq!(kinds, [Submitted, Paused, Resumed, Started, Paused, Cancelled, Requeued, ImageAssembled, Done]);
        assert!(!full);
        assert!(book.events(&again.id, &anyone).unwrap().0[0].detail.contains(&format!("a re-run of {job}")));
    }

    #[test]
    fn an_event_log_is_bounded_and_keeps_room_for_the_end() {
        use tessera_proto::rest::{MAX_JOB_EVENTS, MAX_LOGGED_FAILURES};
        let at = |lines: usize, failures: usize| store::EventCounts {
            lines: lines as u32,
            failures: failures as u32,
            changes: 0,
        };
        assert!(log_has_room(at(0, 0), JobEventKind::TileFailed));
        assert!(!log_has_room(at(MAX_LOGGED_FAILURES, MAX_LOGGED_FAILURES), JobEventKind::TileFailed));
        assert!(log_has_room(at(MAX_LOGGED_FAILURES, MAX_LOGGED_FAILURES), JobEventKind::Priority));
        assert!(!log_has_room(at(MAX_JOB_EVENTS - 10, 0), JobEventKind::Priority));
        assert!(log_has_room(at(MAX_JOB_EVENTS - 10, 0), JobEventKind::Failed), "an end has room of its own");
        assert!(!log_has_room(at(MAX_JOB_EVENTS, 0), JobEventKind::Done));
        // A flood of pauses and resumes leaves the rest its room.
        let flood = store::EventCounts { changes: tessera_proto::rest::MAX_LOGGED_CHANGES as u32, ..at(60, 0) };
        assert!(!log_has_room(flood, JobEventKind::Paused) && log_has_room(flood, JobEventKind::Requeued));
    }

    #[test]
    fn a_tile_in_the_log_whose_commit_was_lost_is_finished_after_a_restart() {
        let d = tempfile::tempdir().unwrap();
        let job = {
            let book = book(d.path());
            let job = book.submit(submission(), || Ok(())).unwrap().0.id;
            let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
            let a = book.lease_next(&w).unwrap().unwrap();
            let px = vec![0u8; 4 * 4 * 12];
            assert!(matches!(book.complete_tile(&w, &job, a.tile, &px), Ok(TileOutcome::Stored { .. })));
            // The next result reaches its log, and the power goes before its row commits.
            let b = book.lease_next(&w).unwrap().unwrap();
            book.files().write_tile(&job, 0, b.tile, &px).unwrap();
            // And the one after is torn mid-append.
            let log = book.files().tile_log_path(&job, 0);
            let mut f = std::fs::OpenOptions::new().append(true).open(&log).unwrap();
            std::io::Write::write_all(&mut f, b"TLG1\x02\0\0\0").unwrap();
            job
        };
        let book = book(d.path());
        let v = book.view(&job, &Caller::anyone()).unwrap();
        assert_eq!((v.tiles_done(), v.tiles_total()), (2, 4), "{v:?}");
        assert_eq!(std::fs::metadata(book.files().tile_log_path(&job, 0)).unwrap().len(), 2 * (16 + 4 * 4 * 12));
        drop(book);
        assert_eq!(
            self::book(d.path()).view(&job, &Caller::anyone()).unwrap().tiles_done(),
            2,
            "recovered once, committed"
        );
    }

    #[test]
    fn a_restarted_book_knows_its_workers_and_gives_them_back_their_tiles() {
        let d = tempfile::tempdir().unwrap();
        let (job, w, secret, held, gone) = {
            let book = book(d.path());
            let job = book.submit(submission(), || Ok(())).unwrap().0.id;
            let (w, secret, _) = book.register("h".into(), 1, false, None).unwrap();
            let (gone, _, _) = book.register("g".into(), 1, false, None).unwrap();
            let held = book.lease_next(&w).unwrap().unwrap();
            let other = book.lease_next(&gone).unwrap().unwrap();
            book.sign_off(&gone).unwrap();
            assert_ne!(held.tile, other.tile);
            // A worker of the local pool dies with its server: not kept, its tile queued.
            let (local, _, _) = book.register("l".into(), 1, true, None).unwrap();
            book.lease_next(&local).unwrap().unwrap();
            (job, w, secret, held, (gone, local))
        };
        let (gone, local) = gone;
        let book = book(d.path());
        book.authenticate_worker(&w, &secret).unwrap();
        for id in [&gone, &local] {
            assert!(matches!(book.authenticate_worker(id, "x"), Err(BookError::Refused(Refusal::UnknownWorker(_)))));
        }
        // The tile w held is still w's: a new worker gets the others, never it.
        let (w2, _, _) = book.register("h2".into(), 1, false, None).unwrap();
        let mut handed = Vec::new();
        while let Some(a) = book.lease_next(&w2).unwrap() {
            handed.push(a.tile);
            if handed.len() == 4 {
                break;
            }
        }
        assert_eq!(handed.len(), 3, "{handed:?}");
        assert!(!handed.contains(&held.tile), "{handed:?}");
        let px = vec![0u8; 4 * 4 * 12];
        assert!(matches!(book.complete_tile(&w, &job, held.tile, &px), Ok(TileOutcome::Stored { .. })));
        let ids: Vec<String> = book.workers().into_iter().map(|v| v.id).collect();
        assert!(ids.contains(&w) && ids.contains(&w2) && !ids.contains(&gone), "{ids:?}");
        assert_ne!(w2, w, "numbering goes on after the loaded workers");
    }

    #[test]
    fn every_loopback_address_is_one_witness_and_the_pool_one_each() {
        let d = tempfile::tempdir().unwrap();
        let book = book(d.path());
        let ip = |s: &str| Some(s.parse::<std::net::IpAddr>().unwrap());
        let (a, _, _) = book.register("a".into(), 1, false, ip("127.0.0.1")).unwrap();
        let (b, _, _) = book.register("b".into(), 1, false, ip("127.0.0.2")).unwrap();
        let (c, _, _) = book.register("c".into(), 1, false, ip("::1")).unwrap();
        let (r, _, _) = book.register("r".into(), 1, false, ip("10.1.2.3")).unwrap();
        let (p, _, _) = book.register("p".into(), 1, true, ip("127.0.0.1")).unwrap();
        let inner = book.lock();
        let witness = |id: &str| inner.sched.workers().find(|(w, _)| *w == id).unwrap().1.witness.clone();
        assert_eq!(witness(&a), witness(&b));
        assert_eq!(witness(&a), witness(&c));
        assert_eq!(witness(&r), "10.1.2.3");
        assert!(witness(&p).contains(&p) && witness(&p) != witness(&a));
    }

    #[test]
    fn a_batch_of_results_is_checked_result_by_result_and_committed_together() {
        let d = tempfile::tempdir().unwrap();
        let job = {
            let book = book(d.path());
            let job = book.submit(submission(), || Ok(())).unwrap().0.id;
            let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
            let (other, _, _) = book.register("o".into(), 1, false, None).unwrap();
            // Four tiles of 16 pixel-samples; asked for three tiles' work, w gets its
            // share of the queue: half of it.
            book.lock().sched.grant_credit(&w, 1e9, Instant::now());
            let batch = book.lease_batch(&w, 3 * 16).unwrap();
            assert_eq!(batch.len(), 2);
            let theirs = book.lease_next(&other).unwrap().unwrap();
            let px = vec![0u8; 4 * 4 * 12];
            let nan = tessera_proto::wire::encode_pixels(&[f32::NAN; 48]);
            let results = [
                TileResult { job: &job, tile: batch[0].tile, bytes: &px, render: None },
                TileResult { job: &job, tile: batch[0].tile, bytes: &px, render: None },
                TileResult { job: &job, tile: theirs.tile, bytes: &px, render: None },
                TileResult { job: &job, tile: batch[1].tile, bytes: &px[..12], render: None },
                TileResult { job: "j-nope", tile: 0, bytes: &px, render: None },
            ];
            let out = book.complete_tiles(&w, &results);
            assert!(matches!(out[0], Ok(TileOutcome::Stored { image_complete: None, .. })), "{out:?}");
            assert!(matches!(out[1], Ok(TileOutcome::Duplicate)), "the same tile twice: {out:?}");
            assert!(matches!(out[2], Err(BookError::Refused(Refusal::NotLeaseHolder { .. }))), "{out:?}");
            assert!(matches!(out[3], Err(BookError::Refused(Refusal::WrongSize { .. }))), "{out:?}");
            assert!(matches!(out[4], Err(BookError::Refused(Refusal::UnknownJob(_)))), "{out:?}");
            let out =
                book.complete_tiles(&w, &[TileResult { job: &job, tile: batch[1].tile, bytes: &nan, render: None }]);
            assert!(matches!(out[0], Err(BookError::Refused(Refusal::BadValues { .. }))), "{out:?}");
            job
        };
        let v = book(d.path()).view(&job, &Caller::anyone()).unwrap();
        assert_eq!(v.tiles_done(), 1, "the one good result is committed: {v:?}");
    }

    /// An image of 96×64 pixels (3 × 2 grid tiles) rendered to a target error under a
    /// cap of 64 samples.
    fn adaptive_submission() -> Submission {
        let spec = crate::job::AdaptiveSpec { target_error: 1e-6, time_limit_s: None, ray_counts: true };
        let mut sub = submission();
        sub.images[0].width = 96;
        sub.images[0].height = 64;
        sub.images[0].num_samples = 64;
        sub.images[0].adaptive = Some(spec);
        sub.tile_size = 0;
        sub
    }

    /// A worker's result for an adaptive tile: 1 a sample everywhere, and in the grid's
    /// left column 1 more on odd passes (noise that never averages away, so those tiles
    /// are refined to the cap and the others stop after the first round), then three
    /// rays a pixel-sample for each grid tile.
    fn result(a: &TileAssignment) -> Vec<u8> {
        let mut px = Vec::new();
        let len = a.pass_samples.max(1);
        for p in a.samples_start / len..a.samples_end.div_ceil(len) {
            let n = ((p + 1) * len).min(a.samples_end) - p * len;
            for _ in 0..a.rect.height {
                for col in 0..a.rect.width {
                    let noisy = a.rect.x + col < 32 && p % 2 == 1;
                    px.extend([n as f32 * if noisy { 2.0 } else { 1.0 }; 3]);
                }
            }
        }
        if a.ray_counts {
            let pixel_rays = vec![3 * (a.samples_end - a.samples_start) as u64; a.rect.area()];
            px.extend(
                tessera_tracer::adaptive::rays_by_tile(a.rect, &pixel_rays)
                    .into_iter()
                    .flat_map(tessera_tracer::adaptive::encode_rays),
            );
        }
        tessera_proto::wire::encode_pixels(&px)
    }

    #[test]
    fn ray_counts_that_are_not_integers_are_bad_values_and_the_job_goes_on() {
        let d = tempfile::tempdir().unwrap();
        let book = book(d.path());
        let job = book.submit(adaptive_submission(), || Ok(())).unwrap().0.id;
        let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
        let a = book.lease_next(&w).unwrap().unwrap();
        assert!(a.ray_counts);
        let good = result(&a);
        let mut bad = good.clone();
        let n = bad.len();
        bad[n - 4..].copy_from_slice(&0.5f32.to_le_bytes());
        let out = book.complete_tile(&w, &job, a.tile, &bad);
        assert!(matches!(out, Err(BookError::Refused(Refusal::BadValues { bad: 1, .. }))), "{out:?}");
        // Queued again, not failed: the next worker's good result is taken.
        let v = book.view(&job, &Caller::anyone()).unwrap();
        assert!(!v.rec.state.is_final(), "{v:?}");
        let again = book.lease_next(&w).unwrap().unwrap();
        assert_eq!(again.tile, a.tile);
        assert!(matches!(book.complete_tile(&w, &job, a.tile, &good), Ok(TileOutcome::Stored { .. })));
    }

    /// Hands in up to `n` tiles; returns the images that became complete.
    fn work(book: &Book, w: &str, job: &str, n: usize) -> Vec<u32> {
        let mut complete = Vec::new();
        for _ in 0..n {
            let Some(a) = book.lease_next(w).unwrap() else { break };
            match book.complete_tile(w, job, a.tile, &result(&a)).unwrap() {
                TileOutcome::Stored { image_complete: Some(k), .. } => complete.push(k),
                TileOutcome::Stored { .. } => {}
                TileOutcome::Duplicate => panic!("a duplicate"),
            }
        }
        complete
    }

    fn final_sums(book: &Book, job: &str) -> Vec<f32> {
        match book.assembly_input(job, 0) {
            Some(AssemblyInput::Adaptive(_, sums, _)) => sums.image().data,
            _ => panic!("no adaptive sums"),
        }
    }

    #[test]
    fn an_adaptive_image_gets_its_rounds_and_the_same_ones_after_a_restart() {
        let straight = tempfile::tempdir().unwrap();
        let (job, image) = {
            let book = book(straight.path());
            let job = book.submit(adaptive_submission(), || Ok(())).unwrap().0.id;
            let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
            assert_eq!(work(&book, &w, &job, 1000), vec![0]);
            let v = book.view(&job, &Caller::anyone()).unwrap();
            let spp = v.images[0].adaptive.as_ref().unwrap().spp;
            // The left column (a third of the image) at the cap, the rest at 16.
            assert_eq!((spp.min, spp.max), (16, 64), "{v:?}");
            assert!((spp.mean - (64.0 + 2.0 * 16.0) / 3.0).abs() < 1e-9, "{spp:?}");
            // The left column's 0.25 / (1.5² + 0.01) over a third of the image.
            let e = v.images[0].adaptive.as_ref().and_then(|a| a.estimate).unwrap();
            assert!((e - 0.25 / 2.26 / 3.0).abs() < 1e-9, "{e}");
            let image = final_sums(&book, &job);
            (job, image)
        };
        // The same job (four tiles: a row each in the first round, the left column's two
        // in the second), the server stopped in the middle of each round.
        let d = tempfile::tempdir().unwrap();
        let job2 = book(d.path()).submit(adaptive_submission(), || Ok(())).unwrap().0.id;
        for n in [1, 2] {
            let book = book(d.path());
            let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
            assert!(work(&book, &w, &job2, n).is_empty());
        }
        let files = Arc::new(DataDir::open(d.path()).unwrap());
        let (book, pending) =
            Book::open(files.clone(), sqlite(&files), Duration::from_secs(30), false, 1 << 20, no_events()).unwrap();
        assert!(pending.is_empty());
        let (w, _, _) = book.register("h".into(), 1, false, None).unwrap();
        assert_eq!(work(&book, &w, &job2, 1000), vec![0]);
        assert!(final_sums(&book, &job2) == image, "the restarted job's image differs");
        let tiles = |b: &Book, j: &str| b.view(j, &Caller::anyone()).unwrap().tiles_total();
        assert_eq!(tiles(&book, &job2), tiles(&self::book(straight.path()), &job));
    }

    #[test]
    fn adaptive_images_past_the_memory_budget_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let files = Arc::new(DataDir::open(d.path()).unwrap());
        let book =
            Book::open(files.clone(), sqlite(&files), Duration::from_secs(30), false, 96 * 64 * 3 / 2, no_events())
                .unwrap()
                .0;
        book.submit(adaptive_submission(), || Ok(())).unwrap();
        let second = book.submit(adaptive_submission(), || Ok(()));
        assert!(matches!(second, Err(BookError::Refused(Refusal::AdaptiveBudget { .. }))));
        // A job of sample counts is not held to it.
        book.submit(submission(), || Ok(())).unwrap();
    }
}
