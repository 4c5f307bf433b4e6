//! The job book's in-memory state: job and tile state machines, worker leases and fair
//! dispatch. Only the book calls it. Every transition the database must know of comes
//! in two halves: a check (`&self`, which says whether and what) and an apply (`&mut
//! self`, which cannot fail), so the book writes the database between them and memory
//! never runs ahead of disk.
//!
//! Transitions, all here:
//! - tile: queued → leased (handed out; the worker becomes its last holder) → done
//!   (result stored). leased → queued when the lease runs out or the holder reports a
//!   failure or sends bad values. A result is accepted from the worker holding the lease,
//!   or, once the lease ran out and before anyone else took the tile, from its last
//!   holder (the same pixels, so a late result is not rendered again). A result for a
//!   done tile is a duplicate and is ignored.
//! - job: queued → running (first tile handed out) → done (every image assembled);
//!   queued/running → cancelled (DELETE), or failed (a tile failed on
//!   `MAX_DISTINCT_FAILURES` witnesses, or `MAX_ATTEMPTS` times with failures from two,
//!   a failure left every registered worker kept off the job, or assembly failed). Final
//!   jobs change no more; deletion removes them. A witness is a worker's address (each
//!   of the server's own pool is one of its own): registrations from one host are one
//!   witness, so one bad actor cannot fail a job that others render.
//! - worker: registered (with its secret, which every later call presents) → forgotten
//!   after ten leases of silence. A worker holds at most `MAX_SINGLE_LEASES` tiles asked
//!   for one at a time, `MAX_LEASES_PER_WORKER` in batches, and a batch takes at most
//!   its share of a job's queue, so no one worker can sit on a job's tiles. Batches are
//!   bounded by what the worker showed it renders: it may hold at most twice the work it
//!   handed in over the last lease (`Worker::credit`), and until it has handed in any it
//!   asks tile by tile. A worker that let a lease run out holds one tile at a time until
//!   its next result. A worker whose results for a job failed `MAX_WORKER_FAILURES`
//!   times gets no more of that job's tiles.

use std::collections::{BTreeMap, BinaryHeap, HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use tessera_proto::rest::MAX_IMAGE_ERRORS;
use tessera_proto::wire::{TileAssignment, TileKey};
use tessera_tracer::adaptive::{AdaptiveError, AdaptiveImage, SamplesPerPixel, TileRun};

use super::store::EventCounts;
use super::Refusal;
use crate::credentials::{WorkerSecret, WorkerSecrets};
use crate::job::{AdaptiveSpec, JobRecord, JobState, Stored, TileRecord, WorkerMode};

/// A tile that fails on this many witnesses (workers told apart by address) fails its
/// job: one bad worker, or one host's many registrations, should not sink a job, but a
/// scene that cannot render should not retry forever.
pub const MAX_DISTINCT_FAILURES: usize = 3;
/// Attempts of one tile in all (the same worker may fail it repeatedly) that fail its
/// job once its failures came from two witnesses.
pub const MAX_ATTEMPTS: usize = 10;
/// Failed or refused results after which a worker is kept off a job.
pub const MAX_WORKER_FAILURES: u32 = 3;
/// Tiles one worker asking tile by tile may hold at once: the one it renders and two
/// fetched ahead (one more while an upload is in flight); asking past this gets no tile.
pub const MAX_SINGLE_LEASES: usize = 4;
/// Tiles one worker may hold at once in batched leases: about two seconds of a big
/// worker's work on small tiles (a 64-core worker renders a default tile in 4 ms), with
/// the next batch fetched before the last is rendered.
pub const MAX_LEASES_PER_WORKER: usize = 1024;
/// Idle workers' asks a second that a farm of any size stays near: an idle worker waits
/// 200 ms before asking again, longer on a big farm (`idle_retry`).
pub const IDLE_ASKS_PER_SEC: u64 = 500;

/// How long an idle worker waits before asking again, with `workers` registered: 200 ms
/// up to 100 workers, then as long as keeps their asks near `IDLE_ASKS_PER_SEC`, up to
/// 5 s (from 2,500 workers). A job submitted to an idle farm starts within that.
pub fn idle_retry(workers: usize) -> Duration {
    Duration::from_millis((workers as u64 * 1000 / IDLE_ASKS_PER_SEC).clamp(200, 5000))
}

/// A batched lease takes at most 1/min(workers, this) of a job's queued tiles (unless
/// that is less than half the batch asked for, `pick_batch`): with two
/// workers, half each rather than one holding the job while the other idles; on a big
/// farm, batches that stay within few jobs (a worker keeps two scenes built). In the
/// simulation of 1,000 workers (SCALING.md), 8 in place of 2 made leases of 0.8 s
/// instead of 1.4 s and 40% more requests, for no gain in utilisation or latency.
pub const BATCH_SPREAD: usize = 2;
/// A batch goes past its share of a job's queue only while it holds fewer tiles of it
/// than this (and less than half of what was asked): a job's last few tiles.
pub const MIN_SHARE: usize = 8;
/// How long a tile may be held, heartbeats or not, before it is taken back and its
/// holder throttled: four leases, and at least a minute (a batch is about two seconds of
/// its worker's work, a tile a fraction of one, whatever the lease), so a holder that
/// renders returns its tiles long before and one that only heartbeats does not.
pub const MAX_HOLD_LEASES: u32 = 4;
pub const MIN_HOLD: Duration = Duration::from_secs(60);

#[derive(Debug, Clone, PartialEq)]
pub enum TileState {
    Queued,
    Leased { worker: String, expires: Instant },
    Done,
}

#[derive(Debug)]
struct Tile {
    rec: TileRecord,
    state: TileState,
    /// Who was last handed the tile (kept when its lease runs out), and when.
    last_holder: Option<String>,
    leased_at: Option<Instant>,
    /// Its failures' witnesses, each with the worker that failed it there.
    failed_on: BTreeMap<String, String>,
    attempts: usize,
}

#[derive(Debug, Default, Clone)]
pub struct ImageProgress {
    pub tiles_total: u32,
    pub tiles_done: u32,
    /// Pixel-samples finished, for the fraction done when tiles differ in size.
    pub work_done: u64,
    pub work_total: u64,
    /// Work done before this run (loaded done at a restart, or kept by a requeue): the
    /// time since `first_tile_at` did not make it.
    pub work_before: u64,
    pub assembled: bool,
    pub first_tile_at: Option<Instant>,
    pub finished_after: Option<Duration>,
    /// The latest tile failures, at most `MAX_IMAGE_ERRORS`.
    pub errors: VecDeque<String>,
    /// An image rendered to a target error: its sums and estimates.
    pub adaptive: Option<AdaptiveProgress>,
    /// Its time limit stopped it: queued tiles are not handed out.
    pub stopped: bool,
    /// No more tiles will be added or handed out (set when an adaptive image's rounds
    /// end): it can be assembled with the tiles it has.
    pub complete: bool,
}

/// The state of an image rendered to a target error.
#[derive(Debug, Clone)]
pub struct AdaptiveProgress {
    pub spec: AdaptiveSpec,
    /// Every finished tile's passes, added as they arrive (a round's tiles cover
    /// distinct grid tiles, so their order does not matter); dropped once the image is
    /// assembled.
    pub sums: Option<AdaptiveImage>,
    /// The estimate and samples per pixel of the sums so far (kept after they go).
    pub estimate: Option<f64>,
    pub spp: SamplesPerPixel,
    /// (seconds since the first tile, estimate) at the end of each round.
    pub history: Vec<(f64, f64)>,
}

impl AdaptiveProgress {
    fn refresh(&mut self) {
        if let Some(s) = &self.sums {
            self.estimate = s.estimate();
            self.spp = s.samples_per_pixel();
        }
    }

    /// When the estimate reaches the target along the log–log line through the last two
    /// rounds, in seconds from the first tile; `None` without two falling points.
    pub fn time_to_target(&self) -> Option<f64> {
        let [.., (t0, e0), (t1, e1)] = self.history[..] else { return None };
        let target = self.spec.target_error;
        if !(t0 > 0.0 && t1 > t0 && e0 > e1 && e1 > 0.0 && target > 0.0) {
            return None;
        }
        if e1 <= target {
            return Some(t1);
        }
        let slope = (e1.ln() - e0.ln()) / (t1.ln() - t0.ln());
        Some((t1.ln() + (target.ln() - e1.ln()) / slope).exp())
    }
}

/// What an adaptive image needs once a tile of it finished or its time ran out.
#[derive(Debug, PartialEq)]
pub enum NextRound {
    /// Tiles of the round are still out (or queued).
    Wait,
    /// The round is in: these tiles are the next one.
    Round(Vec<TileRecord>),
    /// Nothing more: the target is met, every tile is at the cap, or the time is up.
    Complete,
}

/// An ended job's images stop their clocks: their time is what they had when it ended.
fn stop_clocks(j: &mut Job) {
    let now = j.paused_at.unwrap_or_else(Instant::now);
    for img in j.images.iter_mut().filter(|i| i.finished_after.is_none()) {
        img.finished_after = img.first_tile_at.map(|t| now.saturating_duration_since(t));
    }
}

/// A job as `Scheduler::take_job` hands it back: its record, which images are assembled
/// or stopped, its tiles and its log's length.
pub struct TakenJob {
    pub rec: JobRecord,
    pub assembled: Vec<bool>,
    pub stopped: Vec<bool>,
    pub tiles: Vec<TileRecord>,
    pub log: EventCounts,
}

#[derive(Debug)]
pub struct Job {
    pub rec: JobRecord,
    tiles: Vec<Tile>,
    /// Tiles to hand out, front first. May hold tiles that left the queued state since
    /// (a late result finished them); those are skipped.
    queue: VecDeque<u32>,
    pub images: Vec<ImageProgress>,
    failures_by_worker: HashMap<String, u32>,
    /// Since when it is paused (`rec.paused`): its time limits stand still meanwhile.
    paused_at: Option<Instant>,
    /// The length of its event log (the book keeps the log bounded by it).
    pub log: EventCounts,
}

impl ImageProgress {
    /// Whether no tile of the image may be handed out: stopped, or past its time limit.
    fn closed(&self, now: Instant) -> bool {
        self.stopped || self.overdue(now)
    }

    /// Whether the image has a time limit: its tiles go one a lease (a batch in hand
    /// when the limit is up would be rendered past it).
    fn time_limited(&self) -> bool {
        self.adaptive.as_ref().is_some_and(|a| a.spec.time_limit_s.is_some())
    }

    /// Whether the image's time limit has passed, once its first round is in: a limit
    /// never cuts the first round (every pixel its first passes, as Cycles renders at
    /// least one sample), so a limit shorter than that round ends with the round, not
    /// with a black or half-drawn image called done.
    pub fn overdue(&self, now: Instant) -> bool {
        let Some(a) = &self.adaptive else { return false };
        let first_round_in = a.estimate.is_some();
        match (a.spec.time_limit_s, self.first_tile_at) {
            (Some(l), Some(t)) => first_round_in && now.saturating_duration_since(t).as_secs_f64() >= l,
            _ => false,
        }
    }
}

impl Job {
    /// Tiles of one image, optionally only the finished ones.
    pub fn image_tiles(&self, image: u32, done_only: bool) -> Vec<TileRecord> {
        self.tiles
            .iter()
            .filter(|t| t.rec.image == image && (!done_only || t.state == TileState::Done))
            .map(|t| t.rec)
            .collect()
    }

    /// Since when the job is paused.
    pub fn paused_since(&self) -> Option<Instant> {
        self.paused_at
    }

    /// Every tile's record, in index order.
    pub fn tile_records(&self) -> Vec<TileRecord> {
        self.tiles.iter().map(|t| t.rec).collect()
    }

    /// Every tile with its state, in index order (for the job page's tile map).
    /// Whether a tile of it waits to be handed out.
    pub fn has_queued_tile(&self) -> bool {
        self.tiles.iter().any(|t| matches!(t.state, TileState::Queued))
    }

    pub fn tile_states(&self) -> impl Iterator<Item = (&TileRecord, &TileState)> {
        self.tiles.iter().map(|t| (&t.rec, &t.state))
    }

    pub fn tile_record(&self, tile: u32) -> Option<TileRecord> {
        self.tiles.get(tile as usize).map(|t| t.rec)
    }

    /// How far the job's error is from its target, for dispatch among equal priorities:
    /// the largest estimate / target of its unfinished images; infinite for an image
    /// without an estimate yet or of sample counts. (A job whose urgent image has no tile
    /// queued just yields to the next in `pick`.)
    fn urgency(&self) -> f64 {
        let mut u: f64 = 0.0;
        for img in self.images.iter().filter(|i| !(i.assembled || i.complete || i.stopped)) {
            let Some(a) = &img.adaptive else { return f64::INFINITY };
            u = u.max(a.estimate.map_or(f64::INFINITY, |e| e / a.spec.target_error.max(f64::MIN_POSITIVE)));
        }
        u
    }

    fn accepts_worker(&self, worker: &str) -> bool {
        self.failures_by_worker.get(worker).is_none_or(|&n| n < MAX_WORKER_FAILURES)
    }
}

#[derive(Debug)]
pub struct Worker {
    pub hostname: String,
    /// What the worker presents on every call after registering (kept as a hash).
    pub secret: WorkerSecret,
    pub threads: usize,
    pub last_seen: Instant,
    pub registered: Instant,
    pub tiles: HashSet<TileKey>,
    /// Tiles it handed in that were kept (for the workers page).
    pub tiles_done: u64,
    /// Tiles taken back from it (their image's time ran out before it began them), to
    /// tell it on its next upload or heartbeat.
    pub taken_back: Vec<TileKey>,
    /// Who vouches for its failures: its address, or its id for one of the server's own
    /// pool (see `MAX_DISTINCT_FAILURES`).
    pub witness: String,
    /// Work it handed in, decaying by e every lease (at `credit_at`): about its speed
    /// times a lease. What it may hold in batches is bounded by twice this.
    credit: f64,
    credit_at: Instant,
    /// A lease of it ran out: it holds one tile at a time until its next result.
    throttled: bool,
    /// Whether it is given tiles (an admin's choice), and why not.
    pub mode: WorkerMode,
    pub reason: String,
    /// The tile it said at its last call it was rendering (`note_rendering`); the
    /// others it holds are fetched ahead.
    pub rendering: Option<TileKey>,
}

impl Worker {
    /// A worker holding nothing, with no credit; `registered` is when it registered
    /// (earlier for one loaded from the store), `now` its first sign of life to this
    /// server.
    pub fn new(
        hostname: String,
        threads: usize,
        secret: WorkerSecret,
        witness: String,
        registered: Instant,
        now: Instant,
    ) -> Worker {
        Worker {
            hostname,
            threads,
            secret,
            last_seen: now,
            registered,
            tiles: HashSet::new(),
            tiles_done: 0,
            taken_back: Vec::new(),
            rendering: None,
            witness,
            credit: 0.0,
            credit_at: now,
            throttled: false,
            mode: WorkerMode::Active,
            reason: String::new(),
        }
    }

    /// It has shown nothing: no result kept since it registered or let a lease run out.
    fn unproven(&self) -> bool {
        self.throttled || self.credit == 0.0
    }

    /// Its credit at `now` (see `credit`).
    fn credit(&self, now: Instant, lease: Duration) -> f64 {
        let age = now.saturating_duration_since(self.credit_at).as_secs_f64();
        self.credit * (-age / lease.as_secs_f64().max(1e-3)).exp()
    }
}

/// What the farm holds, counted (for `/metrics`).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Counts {
    pub jobs: HashMap<JobState, u64>,
    pub tiles_queued: u64,
    pub tiles_leased: u64,
    pub tiles_done: u64,
    pub workers: usize,
    /// Requests for work held waiting (`work_wait`; the book fills it in).
    pub workers_waiting: usize,
}

/// What a result means, once checked.
#[derive(Debug, PartialEq)]
pub enum Completion {
    /// Store it and mark the tile done.
    Accept(TileRecord),
    /// The tile is already done: an equal copy, ignored.
    AlreadyDone,
}

/// What a reported failure (or a refused result) does, once checked.
#[derive(Debug, PartialEq)]
pub enum FailureOutcome {
    /// The tile goes back to the queue.
    Requeue,
    /// The job fails with this message.
    FailJob(String),
}

/// The next tile for a worker, before it is leased.
#[derive(Debug, PartialEq)]
pub struct Pick {
    pub job: String,
    pub tile: u32,
    /// The job is queued: leasing this tile starts it.
    pub starts_job: bool,
}

/// A job's place in dispatch: the highest priority first; among equals, the furthest
/// from its target error, then the oldest (the greatest `DispatchOrder` goes first).
struct DispatchOrder {
    priority: i64,
    urgency: f64,
    seq: i64,
    /// Where the job is in `pick_batch`'s list.
    at: usize,
}

impl DispatchOrder {
    fn cmp_key(&self, o: &Self) -> std::cmp::Ordering {
        self.priority.cmp(&o.priority).then(self.urgency.total_cmp(&o.urgency)).then(o.seq.cmp(&self.seq))
    }
}

impl PartialEq for DispatchOrder {
    fn eq(&self, o: &Self) -> bool {
        self.cmp_key(o).is_eq()
    }
}
impl Eq for DispatchOrder {}
impl PartialOrd for DispatchOrder {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for DispatchOrder {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.cmp_key(o)
    }
}

#[derive(Debug)]
pub struct Scheduler {
    jobs: HashMap<String, Job>,
    /// Job ids by submission order.
    order: BTreeMap<i64, String>,
    workers: HashMap<String, Worker>,
    lease: Duration,
    next_worker: u64,
    /// Tiles one worker may hold at once (`MAX_LEASES_PER_WORKER`; the simulation's
    /// batched leases raise it).
    max_leases: usize,
    /// The workers' secrets, kept beside `workers` for the routes' credential check.
    secrets: WorkerSecrets,
}

/// Whether `presented` is worker `id`'s secret, by the table every thread may read.
pub fn authenticate(secrets: &WorkerSecrets, id: &str, presented: &str) -> Result<(), Refusal> {
    match secrets.verify(id, presented) {
        None => Err(Refusal::UnknownWorker(id.to_string())),
        Some(false) => Err(Refusal::WrongSecret(id.to_string())),
        Some(true) => Ok(()),
    }
}

impl Scheduler {
    pub fn new(lease: Duration) -> Self {
        Scheduler {
            jobs: HashMap::new(),
            order: BTreeMap::new(),
            workers: HashMap::new(),
            lease,
            next_worker: 1,
            max_leases: MAX_LEASES_PER_WORKER,
            secrets: WorkerSecrets::default(),
        }
    }

    /// The workers' secrets, as every thread may read them.
    pub fn secrets(&self) -> WorkerSecrets {
        self.secrets.clone()
    }

    #[cfg(any(test, feature = "sim"))]
    pub fn set_max_leases(&mut self, n: usize) {
        self.max_leases = n.max(1);
    }

    pub fn lease(&self) -> Duration {
        self.lease
    }

    pub fn job(&self, id: &str) -> Option<&Job> {
        self.jobs.get(id)
    }

    /// Why no tile is handed out to anyone, when that is the farm's doing: no worker
    /// registered, or none active (drained or disabled by an admin, or silent for two
    /// leases: killed, or cut off, and not yet forgotten). `None` while one is active.
    pub fn no_active_worker(&self, now: Instant) -> Option<String> {
        if self.workers.is_empty() {
            return Some(
                "no worker is registered: start one (`tessera-worker --server URL`) or the server's own (--workers N)"
                    .into(),
            );
        }
        let silent = |w: &Worker| now.saturating_duration_since(w.last_seen) > self.lease * 2;
        let count = |m: WorkerMode| {
            self.workers.values().filter(|w| w.mode == m && (m != WorkerMode::Active || !silent(w))).count()
        };
        let quiet = self.workers.values().filter(|w| w.mode == WorkerMode::Active && silent(w)).count();
        (count(WorkerMode::Active) == 0).then(|| {
            let quiet = if quiet > 0 {
                format!(
                    "{quiet} silent for over {} s (killed or cut off; forgotten after 10 leases), ",
                    (self.lease * 2).as_secs()
                )
            } else {
                String::new()
            };
            format!(
                "no worker is active: {quiet}{} draining, {} disabled (an admin makes one active again on the \
                 workers page, or PUT /api/v1/workers/ID/state)",
                count(WorkerMode::Draining),
                count(WorkerMode::Disabled)
            )
        })
    }

    /// Jobs newest first, starting after the job `after` (exclusive) when given.
    pub fn jobs_newest_first(&self, after: Option<i64>) -> impl Iterator<Item = &Job> {
        let upper = after.unwrap_or(i64::MAX);
        self.order.range(..upper).rev().filter_map(|(_, id)| self.jobs.get(id))
    }

    pub fn workers(&self) -> impl Iterator<Item = (&String, &Worker)> {
        self.workers.iter()
    }

    /// Adds a stored job; tiles are dispatched in the order given (except those done).
    pub fn add_job(&mut self, rec: JobRecord, assembled: &[bool], tiles: Vec<TileRecord>) {
        let mut images = vec![ImageProgress::default(); rec.images.len()];
        for t in &tiles {
            let img = &mut images[t.image as usize];
            img.tiles_total += 1;
            img.work_total += t.work();
            if t.done() {
                img.tiles_done += 1;
                img.work_done += t.work();
            }
        }
        for (img, &a) in images.iter_mut().zip(assembled) {
            img.assembled = a;
            img.work_before = img.work_done;
        }
        for (img, info) in images.iter_mut().zip(&rec.images) {
            if let (Some(spec), false) = (info.adaptive, img.assembled || rec.state.is_final()) {
                let sums = AdaptiveImage::new(info.width, info.height, info.num_samples);
                let spp = sums.samples_per_pixel();
                img.adaptive =
                    Some(AdaptiveProgress { spec, sums: Some(sums), estimate: None, spp, history: Vec::new() });
            } else if let Some(spec) = info.adaptive {
                let spp = SamplesPerPixel { mean: 0.0, min: 0, max: 0 };
                img.adaptive = Some(AdaptiveProgress { spec, sums: None, estimate: None, spp, history: Vec::new() });
            }
        }
        let active = !rec.state.is_final();
        let queue = tiles.iter().filter(|t| active && !t.done()).map(|t| t.index).collect();
        let tiles = tiles
            .into_iter()
            .map(|rec| Tile {
                state: if rec.done() { TileState::Done } else { TileState::Queued },
                rec,
                last_holder: None,
                leased_at: None,
                failed_on: BTreeMap::new(),
                attempts: 0,
            })
            .collect();
        self.order.insert(rec.seq, rec.id.clone());
        let paused_at = rec.paused.then(Instant::now);
        let job = Job {
            rec,
            tiles,
            queue,
            images,
            failures_by_worker: HashMap::new(),
            paused_at,
            log: EventCounts::default(),
        };
        self.jobs.insert(job.rec.id.clone(), job);
    }

    #[cfg(test)]
    pub fn register(&mut self, hostname: String, threads: usize, secret: WorkerSecret, now: Instant) -> String {
        let id = self.new_worker_id();
        self.add_worker(id.clone(), Worker::new(hostname, threads, secret, id.clone(), now, now));
        id
    }

    /// Credits a worker with `work` handed in at `now`, as results would (tests of
    /// batches, which need a worker that has shown its speed).
    #[cfg(test)]
    pub fn grant_credit(&mut self, worker: &str, work: f64, now: Instant) {
        let w = self.workers.get_mut(worker).expect("a known worker");
        w.credit = work;
        w.credit_at = now;
    }

    /// A worker id not used before: a number after every known worker's, and a random
    /// part, so that the ids of a server that took over from another never collide.
    pub fn new_worker_id(&mut self) -> String {
        let mut r = [0u8; 4];
        let _ = getrandom::fill(&mut r);
        let id = format!("w{}-{:08x}", self.next_worker, u32::from_le_bytes(r));
        self.next_worker += 1;
        id
    }

    /// Adds a worker (`Worker::new`): just registered, or registered before and loaded
    /// from the store.
    pub fn add_worker(&mut self, id: String, worker: Worker) {
        let n = id.strip_prefix('w').and_then(|r| r.split('-').next()).and_then(|n| n.parse::<u64>().ok());
        if let Some(n) = n {
            self.next_worker = self.next_worker.max(n + 1);
        }
        self.secrets.insert(&id, worker.secret);
        self.workers.insert(id, worker);
    }

    /// Gives a loaded tile back to the worker that held it when the store was last
    /// written, with a fresh lease: its result, finished meanwhile, is taken instead of
    /// rendering the tile again. A tile that is not queued or a worker not known is left.
    pub fn restore_lease(&mut self, job: &str, tile: u32, worker: &str, now: Instant) {
        let lease = self.lease;
        let (Some(j), Some(w)) = (self.jobs.get_mut(job), self.workers.get_mut(worker)) else { return };
        let Some(t) = j.tiles.get_mut(tile as usize) else { return };
        if t.state != TileState::Queued || j.rec.state.is_final() || w.tiles.len() >= self.max_leases {
            return;
        }
        t.state = TileState::Leased { worker: worker.to_string(), expires: now + lease };
        t.last_holder = Some(worker.to_string());
        t.leased_at = Some(now);
        t.attempts += 1;
        if let Some(k) = j.queue.iter().position(|&i| i == tile) {
            j.queue.remove(k);
        }
        j.images[t.rec.image as usize].first_tile_at.get_or_insert(now);
        w.tiles.insert(TileKey { job_id: job.to_string(), tile });
    }

    /// Whether `presented` is the secret worker `id` registered with.
    #[cfg(test)]
    pub fn authenticate(&self, id: &str, presented: &str) -> Result<(), Refusal> {
        authenticate(&self.secrets, id, presented)
    }

    /// Whether `presented` is the secret of some registered worker.
    pub fn is_worker_secret(&self, presented: &str) -> bool {
        // Hashed once; every worker is compared, so the time says nothing of which one
        // matched.
        let h = crate::credentials::hash_token(presented);
        self.workers.values().fold(false, |found, w| w.secret.matches_hash(&h) | found)
    }

    pub fn knows_worker(&self, id: &str) -> bool {
        self.workers.contains_key(id)
    }

    fn worker_known(&self, id: &str) -> Result<(), Refusal> {
        if self.knows_worker(id) {
            Ok(())
        } else {
            Err(Refusal::UnknownWorker(id.to_string()))
        }
    }

    /// The tile a worker would get next: the highest priority first; among equals, the
    /// job whose error is furthest from its target (an image without an estimate yet,
    /// and a job of sample counts, count as furthest), then the oldest. Skips jobs that
    /// keep this worker off and images whose time is up, and drops stale queue entries
    /// on the way.
    #[cfg(test)]
    pub fn pick(&mut self, worker: &str, now: Instant) -> Result<Option<Pick>, Refusal> {
        Ok(self.pick_batch(worker, now, 0)?.pop())
    }

    /// Tiles in the order `pick` would hand them out one at a time, until their work
    /// reaches `max_work` pixel-samples (at least one tile, and no more than the worker
    /// may hold): a batched lease, decided with one pass over the jobs. A batch takes
    /// at most a share of each job's queue (the queue over the registered workers, up to
    /// `BATCH_SPREAD`), so that the others find tiles of it too: batches are there to
    /// spare the coordinator requests, not to leave workers idle at a job's end. Once the
    /// batch holds half of `max_work`, though, not below: a job's end is not cut into
    /// ever smaller batches, each a request.
    pub fn pick_batch(&mut self, worker: &str, now: Instant, max_work: u64) -> Result<Vec<Pick>, Refusal> {
        self.worker_known(worker)?;
        // An ask is a sign of life: an idle worker is not forgotten for asking in vain.
        if let Some(w) = self.workers.get_mut(worker) {
            w.last_seen = now;
        }
        // Tile by tile, a worker holds a few; in batches, up to the most one may hold, and
        // no more work than twice what it handed in over the last lease: an ask is a
        // wish, not a measure (asking for 1e18 pixel-samples must not take a job).
        let w = &self.workers[worker];
        // A draining or disabled worker is given nothing; it goes on asking, and hears
        // of work again once an admin makes it active.
        if w.mode != WorkerMode::Active {
            return Ok(Vec::new());
        }
        let held: u64 = w
            .tiles
            .iter()
            .filter_map(|k| self.jobs.get(&k.job_id)?.tiles.get(k.tile as usize))
            .map(|t| t.rec.work())
            .sum();
        let allowance = (2.0 * w.credit(now, self.lease)) as u64;
        let (cap, max_work) = if w.throttled {
            (1, 0)
        } else if max_work == 0 || allowance <= held {
            (MAX_SINGLE_LEASES, 0)
        } else {
            (self.max_leases, max_work.min(allowance - held))
        };
        let mut room = cap.min(self.max_leases).saturating_sub(w.tiles.len());
        // Workers that have shown nothing share what one such worker may hold, a host's
        // worth: twenty registrations from one address held 80 tiles of a 64-tile job.
        if w.unproven() {
            let witness = &w.witness;
            let theirs: usize =
                self.workers.values().filter(|o| o.unproven() && o.witness == *witness).map(|o| o.tiles.len()).sum();
            room = room.min(MAX_SINGLE_LEASES.saturating_sub(theirs));
        }
        if room == 0 {
            return Ok(Vec::new());
        }
        let workers = self.workers.len().clamp(1, BATCH_SPREAD);
        let mut jobs: Vec<Option<&mut Job>> = Vec::new();
        let mut order = BinaryHeap::new();
        for j in self.jobs.values_mut() {
            if !j.rec.state.is_final() && !j.rec.paused && !j.queue.is_empty() && j.accepts_worker(worker) {
                order.push(DispatchOrder {
                    priority: j.rec.priority,
                    urgency: j.urgency(),
                    seq: j.rec.seq,
                    at: jobs.len(),
                });
                jobs.push(Some(j));
            }
        }
        // A heap, not a sort: a batch mostly fills from the first job or two, and a big
        // farm has thousands of jobs in flight.
        let mut out = Vec::new();
        let mut work = 0u64;
        while let Some(DispatchOrder { at, .. }) = order.pop() {
            let job = jobs[at].take().expect("each job is in the heap once");
            while job.queue.front().is_some_and(|&i| job.tiles[i as usize].state != TileState::Queued) {
                job.queue.pop_front();
            }
            let mut starts_job = job.rec.state == JobState::Queued;
            let share = job.queue.len().div_ceil(workers);
            let mut taken = 0;
            for &idx in &job.queue {
                let t = &job.tiles[idx as usize];
                let image = &job.images[t.rec.image as usize];
                if t.state != TileState::Queued || image.closed(now) {
                    continue;
                }
                // A time-limited image's tile is a batch of its own, so that neither
                // its own next tiles nor other work keep it past the limit.
                if image.time_limited() && !out.is_empty() {
                    return Ok(out);
                }
                out.push(Pick { job: job.rec.id.clone(), tile: idx, starts_job });
                if image.time_limited() {
                    return Ok(out);
                }
                starts_job = false;
                work += t.rec.work();
                taken += 1;
                if work >= max_work || out.len() >= room {
                    return Ok(out);
                }
                // Half the queue, unless that is a few tiles (under `MIN_SHARE`) and
                // under half of what was asked: splitting a job's last tiles further
                // trades a request a split for under a second of latency (SCALING.md).
                // A big ask does not take more than half of a big queue.
                if taken >= share && (2 * work >= max_work || taken >= MIN_SHARE) {
                    break;
                }
            }
        }
        Ok(out)
    }

    /// Leases a picked tile (the job is running from here on).
    pub fn apply_lease(&mut self, pick: &Pick, worker: &str, now: Instant) -> TileAssignment {
        let lease = self.lease;
        let job = self.jobs.get_mut(&pick.job).expect("a pick names a job");
        if let Some(k) = job.queue.iter().position(|&i| i == pick.tile) {
            job.queue.remove(k);
        }
        let tile = &mut job.tiles[pick.tile as usize];
        tile.state = TileState::Leased { worker: worker.to_string(), expires: now + lease };
        tile.last_holder = Some(worker.to_string());
        tile.leased_at = Some(now);
        tile.attempts += 1;
        job.images[tile.rec.image as usize].first_tile_at.get_or_insert(now);
        job.rec.state = JobState::Running;
        let info = &job.rec.images[tile.rec.image as usize];
        if let Some(w) = self.workers.get_mut(worker) {
            w.last_seen = now;
            w.tiles.insert(TileKey { job_id: pick.job.clone(), tile: pick.tile });
        }
        TileAssignment {
            job_id: job.rec.id.clone(),
            tile: pick.tile,
            bundle: job.rec.bundle.clone(),
            scene_path: job.rec.scene_path.clone(),
            camera: info.camera,
            rect: tile.rec.rect,
            samples_start: tile.rec.samples_start,
            samples_end: tile.rec.samples_end,
            pass_samples: tile.rec.pass_samples,
            // Always the image's own: the camera's, a submit's `samples`, or the cap of
            // an image rendered to a target error.
            num_samples: info.num_samples,
            ray_counts: tile.rec.ray_counts,
            scale: info.scale.unwrap_or(0.0),
            aux: tile.rec.aux,
        }
    }

    /// Extends the leases a worker still holds; returns the tiles it should drop.
    pub fn heartbeat(&mut self, worker: &str, tiles: &[TileKey], now: Instant) -> Result<Vec<TileKey>, Refusal> {
        self.worker_known(worker)?;
        let lease = self.lease;
        if let Some(w) = self.workers.get_mut(worker) {
            w.last_seen = now;
        }
        let mut drop = Vec::new();
        for key in tiles {
            let held = self.jobs.get_mut(&key.job_id).and_then(|j| {
                if j.rec.state.is_final() {
                    return None;
                }
                let t = j.tiles.get_mut(key.tile as usize)?;
                let held_until = t.leased_at.map(|at| at + (lease * MAX_HOLD_LEASES).max(MIN_HOLD));
                match &mut t.state {
                    TileState::Leased { worker: w, expires } if w == worker => {
                        // Not past its hold: then it runs out and is taken back.
                        let next = now + lease;
                        *expires = held_until.map_or(next, |h| next.min(h)).max(*expires);
                        Some(())
                    }
                    _ => None,
                }
            });
            if held.is_none() {
                drop.push(key.clone());
            }
        }
        // Those taken back are among the tiles named (the worker still thinks it holds
        // them), so they are in `drop` already.
        self.take_back_notes(worker);
        Ok(drop)
    }

    /// How long an idle worker should wait before asking again (`idle_retry`).
    pub fn idle_retry(&self) -> Duration {
        idle_retry(self.workers.len())
    }

    /// Extends every lease a worker holds (its batch upload is its sign of life);
    /// returns the tiles taken back from it meanwhile.
    /// What `worker` said it is rendering now: kept only while it holds that tile (a
    /// worker names no other's tile, and one it no longer holds is not rendering here).
    pub fn note_rendering(&mut self, worker: &str, rendering: Option<&TileKey>) {
        if let Some(w) = self.workers.get_mut(worker) {
            w.rendering = rendering.filter(|k| w.tiles.contains(*k)).cloned();
        }
    }

    /// Whether `worker` said at its last call that it is rendering `key` and still holds it.
    pub fn is_rendering(&self, worker: &str, key: &TileKey) -> bool {
        self.workers.get(worker).is_some_and(|w| w.rendering.as_ref() == Some(key) && w.tiles.contains(key))
    }

    pub fn heartbeat_all(&mut self, worker: &str, now: Instant) -> Result<Vec<TileKey>, Refusal> {
        self.worker_known(worker)?;
        let held: Vec<TileKey> = self.workers[worker].tiles.iter().cloned().collect();
        self.heartbeat(worker, &held, now)?;
        Ok(self.take_back_notes(worker))
    }

    fn tile_of(&self, job: &str, tile: u32) -> Result<(&Job, &Tile), Refusal> {
        let j = self.jobs.get(job).ok_or_else(|| Refusal::UnknownJob(job.to_string()))?;
        let t = j.tiles.get(tile as usize).ok_or_else(|| Refusal::UnknownTile { job: job.to_string(), tile })?;
        Ok((j, t))
    }

    /// Whether `worker` may hand in `tile` (see the module's rules).
    fn check_holder(t: &Tile, worker: &str, job: &str) -> Result<(), Refusal> {
        let holds = match &t.state {
            TileState::Leased { worker: w, .. } => w == worker,
            TileState::Queued => t.last_holder.as_deref() == Some(worker),
            TileState::Done => true,
        };
        if holds {
            Ok(())
        } else {
            Err(Refusal::NotLeaseHolder { job: job.to_string(), tile: t.rec.index, worker: worker.to_string() })
        }
    }

    /// Checks a result of `len` bytes before it is stored.
    pub fn check_result(&self, worker: &str, job: &str, tile: u32, len: usize) -> Result<Completion, Refusal> {
        self.worker_known(worker)?;
        // Disabled, a worker is cut off: what it still renders is not taken.
        if self.workers[worker].mode == WorkerMode::Disabled {
            return Err(Refusal::WorkerDisabled(worker.to_string()));
        }
        let (j, t) = self.tile_of(job, tile)?;
        if matches!(j.rec.state, JobState::Cancelled | JobState::Failed) {
            return Err(Refusal::JobEnded { job: job.to_string(), state: j.rec.state });
        }
        if let Err(e) = Self::check_holder(t, worker, job) {
            // Taken back when its image's time ran out (or its job finished without it):
            // not the worker's fault, and said so, not as a lost lease.
            let image = j.images.get(t.rec.image as usize);
            if j.rec.state == JobState::Done || image.is_some_and(|i| i.stopped || i.complete || i.assembled) {
                return Err(Refusal::NotWanted { job: job.to_string(), tile });
            }
            return Err(e);
        }
        if t.state == TileState::Done {
            return Ok(Completion::AlreadyDone);
        }
        let expected = t.rec.result_bytes();
        if len != expected {
            return Err(Refusal::WrongSize { tile, expected, got: len });
        }
        Ok(Completion::Accept(t.rec))
    }

    /// How long ago a tile was last handed out (its round trip, when its result comes).
    pub fn lease_age(&self, job: &str, tile: u32, now: Instant) -> Option<Duration> {
        let t = self.jobs.get(job)?.tiles.get(tile as usize)?;
        t.leased_at.map(|at| now.saturating_duration_since(at))
    }

    /// Jobs by state; tiles queued and leased (of active jobs) and done; workers.
    pub fn counts(&self) -> Counts {
        let mut c = Counts { workers: self.workers.len(), ..Counts::default() };
        for j in self.jobs.values() {
            *c.jobs.entry(j.rec.state).or_default() += 1;
            c.tiles_done += j.images.iter().map(|i| i.tiles_done as u64).sum::<u64>();
            if !j.rec.state.is_final() {
                for t in &j.tiles {
                    match t.state {
                        TileState::Queued => c.tiles_queued += 1,
                        TileState::Leased { .. } => c.tiles_leased += 1,
                        TileState::Done => {}
                    }
                }
            }
        }
        c
    }

    /// Marks a stored tile done. Returns the image index if that image is now complete.
    pub fn apply_done(&mut self, job: &str, tile: u32, worker: &str, stored: Stored, now: Instant) -> Option<u32> {
        if let Some(w) = self.workers.get_mut(worker) {
            w.tiles.remove(&TileKey { job_id: job.to_string(), tile });
        }
        let j = self.jobs.get_mut(job)?;
        let t = j.tiles.get_mut(tile as usize)?;
        if t.state == TileState::Done {
            return None;
        }
        t.state = TileState::Done;
        t.rec.stored = Some(stored);
        let lease = self.lease;
        if let Some(w) = self.workers.get_mut(worker) {
            w.tiles_done += 1;
            w.credit = w.credit(now, lease) + t.rec.work() as f64;
            w.credit_at = now;
            w.throttled = false;
        }
        let img = &mut j.images[t.rec.image as usize];
        img.tiles_done += 1;
        img.work_done += t.rec.work();
        (img.tiles_done == img.tiles_total).then_some(t.rec.image)
    }

    /// Checks a worker's failure report for a tile it holds (or a result refused for
    /// its values): what it does to the tile and the job.
    pub fn check_failure(&self, worker: &str, job: &str, tile: u32) -> Result<FailureOutcome, Refusal> {
        self.worker_known(worker)?;
        let (j, t) = self.tile_of(job, tile)?;
        if j.rec.state.is_final() {
            return Err(Refusal::JobEnded { job: job.to_string(), state: j.rec.state });
        }
        if t.state == TileState::Done {
            return Err(Refusal::TileDone { job: job.to_string(), tile });
        }
        Self::check_holder(t, worker, job)?;
        let witness = &self.workers[worker].witness;
        let distinct = t.failed_on.len() + usize::from(!t.failed_on.contains_key(witness));
        if distinct >= MAX_DISTINCT_FAILURES || (t.attempts >= MAX_ATTEMPTS && distinct >= 2) {
            let mut who: Vec<String> = t.failed_on.iter().map(|(at, w)| format!("{w} ({at})")).collect();
            if !t.failed_on.contains_key(witness) {
                who.push(format!("{worker} ({witness})"));
            }
            return Ok(FailureOutcome::FailJob(format!(
                "tile {tile} failed on {distinct} workers of distinct hosts after {} attempts: {}",
                t.attempts,
                who.join(", ")
            )));
        }
        // Once this failure keeps its worker off the job, would any registered worker
        // still take the job's tiles? If not, nobody would render it: on a farm of
        // fewer workers than MAX_DISTINCT_FAILURES the job would stay running for ever.
        let kept_off = |w: &str| {
            let failures = j.failures_by_worker.get(w).copied().unwrap_or(0) + u32::from(w == worker);
            failures >= MAX_WORKER_FAILURES
        };
        if self.workers.keys().all(|w| kept_off(w)) {
            return Ok(FailureOutcome::FailJob(format!(
                "tile {tile} failed; every registered worker ({}) failed this job's tiles {MAX_WORKER_FAILURES} times \
                 and is kept off it",
                self.workers.len()
            )));
        }
        Ok(FailureOutcome::Requeue)
    }

    /// Applies a checked failure; `error` is what the worker said.
    pub fn apply_failure(
        &mut self,
        worker: &str,
        job: &str,
        tile: u32,
        error: &str,
        outcome: &FailureOutcome,
        finished_unix: i64,
    ) {
        let mut witness = worker.to_string();
        if let Some(w) = self.workers.get_mut(worker) {
            w.tiles.remove(&TileKey { job_id: job.to_string(), tile });
            witness.clone_from(&w.witness);
        }
        let Some(j) = self.jobs.get_mut(job) else { return };
        *j.failures_by_worker.entry(worker.to_string()).or_default() += 1;
        let t = &mut j.tiles[tile as usize];
        let errors = &mut j.images[t.rec.image as usize].errors;
        errors.push_back(format!("tile {tile} on worker {worker} ({witness}): {error}"));
        t.failed_on.insert(witness, worker.to_string());
        if errors.len() > MAX_IMAGE_ERRORS {
            errors.pop_front();
        }
        match outcome {
            FailureOutcome::Requeue => {
                t.state = TileState::Queued;
                j.queue.push_front(tile);
            }
            FailureOutcome::FailJob(msg) => {
                j.rec.state = JobState::Failed;
                j.rec.error = Some(format!("{msg}; last error: {error}"));
                j.rec.finished_unix = Some(finished_unix);
                j.queue.clear();
                stop_clocks(j);
            }
        }
    }

    /// Moves every lease's expiry and every worker's last sign of life `by` later: the
    /// server itself was not running for that long (stopped, suspended), so nobody's
    /// silence in that time says anything about them.
    pub fn extend_leases(&mut self, by: Duration) {
        for j in self.jobs.values_mut() {
            for t in &mut j.tiles {
                if let TileState::Leased { expires, .. } = &mut t.state {
                    *expires += by;
                }
            }
        }
        for w in self.workers.values_mut() {
            w.last_seen += by;
        }
    }

    /// A worker leaves: the tiles it holds go back to the front of their queues.
    /// Returns how many.
    pub fn sign_off(&mut self, worker: &str) -> Result<usize, Refusal> {
        let w = self.workers.remove(worker).ok_or_else(|| Refusal::UnknownWorker(worker.to_string()))?;
        self.secrets.remove(worker);
        Ok(self.queue_again(worker, w.tiles.into_iter().collect()))
    }

    /// Puts the tiles `worker` held back at the front of their jobs' queues (those of
    /// active jobs it still holds); returns how many.
    fn queue_again(&mut self, worker: &str, mut keys: Vec<TileKey>) -> usize {
        let mut n = 0;
        // Last first, each to the front: the queue gets them back in their own order.
        keys.sort_by(|a, b| (&b.job_id, b.tile).cmp(&(&a.job_id, a.tile)));
        for key in keys {
            let Some(j) = self.jobs.get_mut(&key.job_id) else { continue };
            if j.rec.state.is_final() {
                continue;
            }
            let t = &mut j.tiles[key.tile as usize];
            if matches!(&t.state, TileState::Leased { worker: w, .. } if w == worker) {
                t.state = TileState::Queued;
                j.queue.push_front(key.tile);
                n += 1;
            }
        }
        n
    }

    pub fn worker_mode(&self, worker: &str) -> Option<WorkerMode> {
        self.workers.get(worker).map(|w| w.mode)
    }

    /// An admin's choice for a worker. Disabled, the tiles it holds go back to the front
    /// of their queues at once (it hears of it on its next call, `take_back_notes`), so
    /// that others render them; draining, it keeps them. Returns how many went back.
    pub fn set_worker_mode(&mut self, worker: &str, mode: WorkerMode, reason: &str) -> Result<usize, Refusal> {
        let w = self.workers.get_mut(worker).ok_or_else(|| Refusal::UnknownWorker(worker.to_string()))?;
        (w.mode, w.reason) = (mode, reason.to_string());
        if mode != WorkerMode::Disabled {
            return Ok(0);
        }
        let keys: Vec<TileKey> = w.tiles.drain().collect();
        w.taken_back.extend(keys.iter().cloned());
        Ok(self.queue_again(worker, keys))
    }

    /// Puts tiles whose lease ran out back at the front of their job's queue, and forgets
    /// workers silent for ten leases. Returns how many tiles were requeued, and the
    /// workers forgotten.
    pub fn expire(&mut self, now: Instant) -> (usize, Vec<String>) {
        let mut n = 0;
        for j in self.jobs.values_mut() {
            if j.rec.state.is_final() {
                continue;
            }
            for t in j.tiles.iter_mut().rev() {
                if let TileState::Leased { expires, worker } = &t.state {
                    if *expires <= now {
                        // It holds the tile no more (a late result is still taken: the
                        // tile remembers its last holder).
                        if let Some(w) = self.workers.get_mut(worker) {
                            w.tiles.remove(&TileKey { job_id: j.rec.id.clone(), tile: t.rec.index });
                            w.throttled = true;
                            w.credit = 0.0;
                        }
                        t.state = TileState::Queued;
                        j.queue.push_front(t.rec.index);
                        n += 1;
                    }
                }
            }
        }
        let forget = self.lease * 10;
        let gone: Vec<String> = self
            .workers
            .iter()
            .filter(|(_, w)| now.duration_since(w.last_seen) >= forget)
            .map(|(id, _)| id.clone())
            .collect();
        for id in &gone {
            self.workers.remove(id);
            self.secrets.remove(id);
        }
        (n, gone)
    }

    /// Adds a finished tile's passes to its adaptive image's sums (a no-op for other
    /// images).
    pub fn add_adaptive_result(&mut self, job: &str, tile: u32, pixels: &[f32]) -> Result<(), AdaptiveError> {
        let Some(j) = self.jobs.get_mut(job) else { return Ok(()) };
        let Some(t) = j.tiles.get(tile as usize) else { return Ok(()) };
        let rec = t.rec;
        let Some(a) = j.images[rec.image as usize].adaptive.as_mut() else { return Ok(()) };
        let Some(sums) = a.sums.as_mut() else { return Ok(()) };
        let len = rec.pass_samples.max(1);
        let passes = rec.samples_start / len..rec.samples_end.div_ceil(len);
        // The render passes' sums at the end are the assembly's, not the estimate's.
        let run = pixels.len().saturating_sub(rec.aux_len());
        sums.add_run(&TileRun { rect: rec.rect, passes }, &pixels[..run])?;
        a.refresh();
        Ok(())
    }

    /// An assembled adaptive image's final estimate and samples, as stored.
    pub fn set_adaptive_summary(&mut self, job: &str, image: u32, estimate: Option<f64>, spp: SamplesPerPixel) {
        let img = self.jobs.get_mut(job).and_then(|j| j.images.get_mut(image as usize));
        if let Some(a) = img.and_then(|i| i.adaptive.as_mut()) {
            a.estimate = estimate;
            a.spp = spp;
        }
    }

    /// The sums of an adaptive image (for its assembly).
    pub fn adaptive_sums(&self, job: &str, image: u32) -> Option<&AdaptiveImage> {
        self.jobs.get(job)?.images.get(image as usize)?.adaptive.as_ref()?.sums.as_ref()
    }

    /// What an adaptive image needs next (see `NextRound`); `plan` makes a round's tiles
    /// from its grid tiles' work, numbered from the job's next tile index.
    pub fn next_round(
        &self,
        job: &str,
        image: u32,
        now: Instant,
        plan: impl FnOnce(&AdaptiveImage, &[tessera_tracer::adaptive::Work], u32) -> Vec<TileRecord>,
    ) -> NextRound {
        let Some(j) = self.jobs.get(job) else { return NextRound::Wait };
        let Some(img) = j.images.get(image as usize) else { return NextRound::Wait };
        let Some(a) = &img.adaptive else { return NextRound::Wait };
        let Some(sums) = &a.sums else { return NextRound::Wait };
        if j.rec.state.is_final() || img.assembled || img.complete {
            return NextRound::Wait;
        }
        let tiles = j.tiles.iter().filter(|t| t.rec.image == image);
        let leased = tiles.clone().any(|t| matches!(t.state, TileState::Leased { .. }));
        let queued = tiles.clone().any(|t| t.state == TileState::Queued);
        if leased {
            return NextRound::Wait;
        }
        if img.closed(now) {
            return NextRound::Complete;
        }
        if queued {
            return NextRound::Wait;
        }
        let round = sums.next_round(a.spec.target_error);
        if round.is_empty() {
            return NextRound::Complete;
        }
        NextRound::Round(plan(sums, &round, j.tiles.len() as u32))
    }

    /// Whether some active adaptive image has tiles leased and will plan a round when
    /// they are in.
    pub fn round_ending(&self) -> bool {
        self.jobs.values().filter(|j| !j.rec.state.is_final()).any(|j| {
            j.images.iter().enumerate().any(|(k, img)| {
                img.adaptive.as_ref().is_some_and(|a| a.sums.is_some())
                    && !img.complete
                    && j.tiles.iter().any(|t| t.rec.image == k as u32 && matches!(t.state, TileState::Leased { .. }))
            })
        })
    }

    /// Queues a round's tiles (stored already).
    pub fn apply_round(&mut self, job: &str, image: u32, tiles: Vec<TileRecord>, now: Instant) {
        let Some(j) = self.jobs.get_mut(job) else { return };
        let img = &mut j.images[image as usize];
        if let Some(a) = img.adaptive.as_mut() {
            if let (Some(e), Some(t0)) = (a.estimate, img.first_tile_at) {
                a.history.push((now.saturating_duration_since(t0).as_secs_f64(), e));
            }
        }
        for rec in tiles {
            debug_assert_eq!(rec.index as usize, j.tiles.len());
            img.tiles_total += 1;
            img.work_total += rec.work();
            j.queue.push_back(rec.index);
            j.tiles.push(Tile {
                rec,
                state: TileState::Queued,
                last_holder: None,
                leased_at: None,
                failed_on: BTreeMap::new(),
                attempts: 0,
            });
        }
    }

    /// Marks an adaptive image complete: assembled from the tiles it has.
    pub fn apply_complete(&mut self, job: &str, image: u32) {
        if let Some(img) = self.jobs.get_mut(job).and_then(|j| j.images.get_mut(image as usize)) {
            img.complete = true;
        }
    }

    /// Adaptive images of active jobs that are not complete and have something to
    /// decide: their time is up (each with whether it still needs stopping), or every
    /// tile is done and no round was planned (its planning failed to commit).
    pub fn images_to_advance(&self, now: Instant) -> Vec<(String, u32, bool)> {
        let mut out = Vec::new();
        for j in self.jobs.values().filter(|j| !j.rec.state.is_final()) {
            for (k, img) in j.images.iter().enumerate() {
                let live = img.adaptive.as_ref().is_some_and(|a| a.sums.is_some()) && !img.assembled && !img.complete;
                // A paused job's time stands still: it is not overdue until resumed.
                let overdue = !j.rec.paused && img.overdue(now);
                if live && (img.stopped || overdue || img.tiles_done == img.tiles_total) {
                    out.push((j.rec.id.clone(), k as u32, overdue && !img.stopped));
                }
            }
        }
        out
    }

    /// Stops an image whose time ran out (recorded already): its queued tiles stay
    /// queued but are not handed out. Its tiles that workers hold but have not begun go
    /// back to the queue too (each worker keeps its oldest lease, the one it renders
    /// first), so that the image waits for at most one tile a worker; each worker hears
    /// of them on its next upload or heartbeat (`take_back_notes`). In memory only: a
    /// restarted server gives them back to their holders until their lease runs out.
    pub fn apply_stop(&mut self, job: &str, image: u32) {
        let Some(j) = self.jobs.get_mut(job) else { return };
        let Some(img) = j.images.get_mut(image as usize) else { return };
        img.stopped = true;
        for (id, w) in self.workers.iter_mut() {
            let leased_at = |k: &TileKey| {
                let t = self.jobs.get(&k.job_id)?.tiles.get(k.tile as usize)?;
                matches!(&t.state, TileState::Leased { worker, .. } if worker == id).then_some(t.leased_at?)
            };
            // The tile it says it renders stays; without word from it, its oldest lease
            // (the one it renders first).
            let oldest = w.tiles.iter().filter_map(|k| Some((leased_at(k)?, k))).min_by_key(|(at, _)| *at);
            let said = w.rendering.clone().filter(|k| leased_at(k).is_some());
            let oldest = said.or(oldest.map(|(_, k)| k.clone()));
            let back: Vec<TileKey> = w
                .tiles
                .iter()
                .filter(|k| k.job_id == job && Some(*k) != oldest.as_ref() && leased_at(k).is_some())
                .filter(|k| self.jobs[job].tiles[k.tile as usize].rec.image == image)
                .cloned()
                .collect();
            let j = self.jobs.get_mut(job).expect("looked up above");
            for k in back {
                let t = &mut j.tiles[k.tile as usize];
                t.state = TileState::Queued;
                // Not begun: a result for it would come from a worker told to drop it.
                t.last_holder = None;
                j.queue.push_front(k.tile);
                w.tiles.remove(&k);
                w.taken_back.push(k);
            }
        }
    }

    /// The tiles taken back from a worker since it last heard (`apply_stop`).
    pub fn take_back_notes(&mut self, worker: &str) -> Vec<TileKey> {
        self.workers.get_mut(worker).map(|w| std::mem::take(&mut w.taken_back)).unwrap_or_default()
    }

    /// Pixels of the active adaptive images: their sums are what this many pixels × 48
    /// bytes of memory hold.
    pub fn adaptive_pixels(&self) -> u64 {
        let active = self.jobs.values().filter(|j| !j.rec.state.is_final());
        active
            .flat_map(|j| j.images.iter().filter_map(|i| i.adaptive.as_ref()?.sums.as_ref()))
            .map(|s| s.width as u64 * s.height as u64)
            .sum()
    }

    /// Whether a job can be cancelled: `Ok(true)` if active, `Ok(false)` if final.
    pub fn check_cancel(&self, job: &str) -> Result<bool, Refusal> {
        let j = self.jobs.get(job).ok_or_else(|| Refusal::UnknownJob(job.to_string()))?;
        Ok(!j.rec.state.is_final())
    }

    /// A job's new priority; dispatch reads it at every pick.
    pub fn set_priority(&mut self, job: &str, priority: i64) {
        if let Some(j) = self.jobs.get_mut(job) {
            j.rec.priority = priority;
        }
    }

    /// Pauses or resumes a job. Resumed, its images' clocks move on by the pause, so a
    /// time limit counts only the time it could render.
    pub fn set_paused(&mut self, job: &str, paused: bool, now: Instant) {
        let Some(j) = self.jobs.get_mut(job) else { return };
        if j.rec.paused == paused {
            return;
        }
        j.rec.paused = paused;
        if paused {
            j.paused_at = Some(now);
        } else if let Some(at) = j.paused_at.take() {
            let pause = now.saturating_duration_since(at);
            for t in j.images.iter_mut().filter_map(|i| i.first_tile_at.as_mut()) {
                *t += pause;
            }
        }
    }

    /// A job's first tile was handed out at `at_unix`.
    pub fn set_started(&mut self, job: &str, at_unix: i64) {
        if let Some(j) = self.jobs.get_mut(job) {
            j.rec.started_unix.get_or_insert(at_unix);
        }
    }

    /// The length of a job's event log, to be kept bounded.
    pub fn log_mut(&mut self, job: &str) -> Option<&mut EventCounts> {
        self.jobs.get_mut(job).map(|j| &mut j.log)
    }

    /// Forgets a job and returns what adding it again takes (`Book::requeue`).
    pub fn take_job(&mut self, job: &str) -> Option<TakenJob> {
        let j = self.jobs.get(job)?;
        let taken = TakenJob {
            rec: j.rec.clone(),
            assembled: j.images.iter().map(|i| i.assembled).collect(),
            stopped: j.images.iter().map(|i| i.stopped).collect(),
            tiles: j.tile_records(),
            log: j.log,
        };
        self.remove_job(job);
        Some(taken)
    }

    /// Ends an active job as cancelled or failed (assembly trouble).
    pub fn apply_end(&mut self, job: &str, state: JobState, error: Option<&str>, finished_unix: i64) {
        debug_assert!(matches!(state, JobState::Cancelled | JobState::Failed));
        if let Some(j) = self.jobs.get_mut(job) {
            if j.rec.state.is_final() {
                return;
            }
            j.rec.state = state;
            j.rec.error = error.map(str::to_string);
            j.rec.finished_unix = Some(finished_unix);
            j.queue.clear();
            stop_clocks(j);
            for a in j.images.iter_mut().filter_map(|i| i.adaptive.as_mut()) {
                a.sums = None;
            }
            // Its leased tiles are nobody's any more: left in their holders' sets, they
            // would count against what each holder may lease, and a worker that held a
            // batch of a cancelled job would get nothing else (its leases of an ended
            // job never run out).
            let held: Vec<(String, u32)> = j
                .tiles
                .iter()
                .filter_map(|t| match &t.state {
                    TileState::Leased { worker, .. } => Some((worker.clone(), t.rec.index)),
                    _ => None,
                })
                .collect();
            for (worker, tile) in held {
                if let Some(w) = self.workers.get_mut(&worker) {
                    w.tiles.remove(&TileKey { job_id: job.to_string(), tile });
                }
            }
        }
    }

    /// Whether assembling `image` finishes the job (every other image is assembled).
    pub fn check_assembled(&self, job: &str, image: u32) -> Result<bool, Refusal> {
        let j = self.jobs.get(job).ok_or_else(|| Refusal::UnknownJob(job.to_string()))?;
        if j.rec.state.is_final() {
            return Err(Refusal::JobEnded { job: job.to_string(), state: j.rec.state });
        }
        let img =
            j.images.get(image as usize).ok_or_else(|| Refusal::UnknownTile { job: job.to_string(), tile: image })?;
        if img.tiles_done != img.tiles_total && !img.complete {
            return Err(Refusal::ImageIncomplete { job: job.to_string(), image });
        }
        Ok(j.images.iter().enumerate().all(|(k, i)| i.assembled || k == image as usize))
    }

    /// Records an assembled image (and the job done, when `finishes`).
    pub fn apply_assembled(&mut self, job: &str, image: u32, finishes: bool, now: Instant, finished_unix: i64) {
        let Some(j) = self.jobs.get_mut(job) else { return };
        let img = &mut j.images[image as usize];
        img.assembled = true;
        img.finished_after = img.first_tile_at.map(|t| now.duration_since(t));
        if let Some(a) = img.adaptive.as_mut() {
            a.sums = None;
        }
        if finishes {
            j.rec.state = JobState::Done;
            j.rec.finished_unix = Some(finished_unix);
            // Entries of tiles that a late result finished may still be queued.
            j.queue.clear();
        }
    }

    /// Forgets a deleted job.
    pub fn remove_job(&mut self, job: &str) {
        if let Some(j) = self.jobs.remove(job) {
            self.order.remove(&j.rec.seq);
            // Only a worker once handed a tile of the job can name it (not every worker
            // of a big farm).
            let holders: HashSet<&String> = j.tiles.iter().filter_map(|t| t.last_holder.as_ref()).collect();
            for id in holders {
                if let Some(w) = self.workers.get_mut(id) {
                    w.tiles.retain(|k| k.job_id != job);
                }
            }
        }
    }

    /// Final jobs that ended before `cutoff_unix`.
    pub fn ended_before(&self, cutoff_unix: i64) -> Vec<String> {
        self.jobs
            .values()
            .filter(|j| j.rec.state.is_final() && j.rec.finished_unix.unwrap_or(j.rec.created_unix) < cutoff_unix)
            .map(|j| j.rec.id.clone())
            .collect()
    }

    /// Checks the invariants every transition keeps; panics naming the first broken one.
    /// (Tests call it after every step.)
    #[cfg(test)]
    pub fn assert_invariants(&self) {
        for (id, j) in &self.jobs {
            for (k, img) in j.images.iter().enumerate() {
                let tiles: Vec<&Tile> = j.tiles.iter().filter(|t| t.rec.image == k as u32).collect();
                let done = tiles.iter().filter(|t| t.state == TileState::Done).count() as u32;
                assert_eq!(img.tiles_done, done, "{id} image {k}: done count");
                assert_eq!(img.tiles_total, tiles.len() as u32, "{id} image {k}: total");
                assert!(
                    !img.assembled || done == img.tiles_total || img.complete,
                    "{id} image {k}: assembled before complete"
                );
            }
            if j.rec.state == JobState::Done {
                assert!(j.images.iter().all(|i| i.assembled), "{id}: done with an image unassembled");
            }
            if j.rec.state.is_final() {
                assert!(j.queue.is_empty(), "{id}: a final job has a queue");
            } else {
                for t in &j.tiles {
                    if t.state == TileState::Queued {
                        assert!(
                            j.queue.contains(&t.rec.index),
                            "{id}: queued tile {} is not in the queue",
                            t.rec.index
                        );
                    }
                }
            }
            assert_eq!(self.order.get(&j.rec.seq), Some(id), "{id}: missing from the order");
        }
        assert_eq!(self.order.len(), self.jobs.len(), "order and jobs differ");
        for (id, w) in &self.workers {
            assert!(w.tiles.len() <= self.max_leases, "worker {id} holds {} tiles", w.tiles.len());
            // What `remove_job` relies on to visit only a job's holders.
            for k in &w.tiles {
                if let Some(j) = self.jobs.get(&k.job_id) {
                    let t = &j.tiles[k.tile as usize];
                    assert_eq!(t.last_holder.as_ref(), Some(id), "{id} holds {k:?} last handed to another");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::ImageInfo;
    use tessera_tracer::render::Rect;

    pub(crate) fn job(id: &str, seq: i64, priority: i64, tiles: u32) -> (JobRecord, Vec<TileRecord>) {
        let rec = JobRecord {
            id: id.into(),
            name: "s".into(),
            paused: false,
            started_unix: None,
            seq,
            created_unix: 0,
            finished_unix: None,
            priority,
            owner: String::new(),
            state: JobState::Queued,
            error: None,
            bundle: "b".into(),
            scene_path: "s.xml".into(),
            warnings: vec![],
            images: vec![ImageInfo {
                camera: 0,
                camera_id: "1".into(),
                image_name: "a.png".into(),
                name: "a".into(),
                width: 4,
                height: 4,
                num_samples: 1,
                tonemap: None,
                adaptive: None,
                scale: None,
                passes: Vec::new(),
                denoise: false,
            }],
        };
        let tiles = (0..tiles)
            .map(|i| TileRecord {
                index: i,
                image: 0,
                rect: Rect { x: 0, y: i, width: 4, height: 1 },
                samples_start: 0,
                samples_end: 1,
                pass_samples: 0,
                ray_counts: false,
                aux: false,
                stored: None,
            })
            .collect();
        (rec, tiles)
    }

    fn secret() -> WorkerSecret {
        WorkerSecret::of("a-worker-secret")
    }

    /// A registration from `host` (its witness), registered at `t0`.
    fn add_at(s: &mut Scheduler, t0: Instant, host: &str) -> String {
        let id = s.new_worker_id();
        s.add_worker(id.clone(), Worker::new("x".into(), 1, secret(), host.into(), t0, t0));
        id
    }

    /// An outsider's stall: a worker held a batch of a job that was then cancelled, and
    /// got no tile of the next job for as long as the cancelled one stayed in the book.
    #[test]
    fn the_tiles_of_an_ended_job_are_no_longer_held_against_their_holder() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (rec, tiles) = job("a", 1, 0, MAX_LEASES_PER_WORKER as u32);
        s.add_job(rec, &[false], tiles);
        let w = s.register("h".into(), 1, secret(), t0);
        s.grant_credit(&w, 1e12, t0);
        for p in s.pick_batch(&w, t0, u64::MAX).unwrap() {
            drop(s.apply_lease(&p, &w, t0));
        }
        let (rec, tiles) = job("b", 2, 0, 4);
        s.add_job(rec, &[false], tiles);
        assert!(s.pick_batch(&w, t0, u64::MAX).unwrap().is_empty(), "it holds all it may");
        assert!(s.check_cancel("a").unwrap());
        s.apply_end("a", JobState::Cancelled, None, 0);
        assert!(s.workers[&w].tiles.is_empty(), "{:?}", s.workers[&w].tiles);
        let next = s.pick_batch(&w, t0, u64::MAX).unwrap();
        assert!(!next.is_empty() && next.iter().all(|p| p.job == "b"), "the next job's tiles go to it");
    }

    #[test]
    fn a_worker_holds_a_few_leases_and_calls_with_its_own_secret() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (rec, tiles) = job("a", 1, 0, MAX_LEASES_PER_WORKER as u32 + 8);
        s.add_job(rec, &[false], tiles);
        let w = s.register("h".into(), 1, WorkerSecret::of("mine"), t0);
        for _ in 0..MAX_SINGLE_LEASES {
            assert!(lease(&mut s, &w, t0).is_some());
        }
        assert_eq!(lease(&mut s, &w, t0), None, "a fifth tile asked for alone");
        s.check_result(&w, "a", 0, 48).unwrap();
        s.apply_done("a", 0, &w, Stored::Log(0), t0);
        assert!(lease(&mut s, &w, t0).is_some(), "a lease again once one is handed in");
        // In batches, up to the most one worker holds (the share of one registered worker
        // is the whole queue), once it has shown it renders that much.
        let work = s.jobs["a"].tiles[0].rec.work();
        s.grant_credit(&w, 1e12, t0);
        let batch = s.pick_batch(&w, t0, u64::MAX).unwrap();
        assert_eq!(batch.len(), MAX_LEASES_PER_WORKER - MAX_SINGLE_LEASES);
        batch.iter().for_each(|p| drop(s.apply_lease(p, &w, t0)));
        assert!(s.pick_batch(&w, t0, work).unwrap().is_empty(), "a batch past the most one worker holds");
        assert_eq!(s.authenticate(&w, "mine"), Ok(()));
        assert_eq!(s.authenticate(&w, "yours"), Err(Refusal::WrongSecret(w.clone())));
        assert!(matches!(s.authenticate("w9-forged", "mine"), Err(Refusal::UnknownWorker(_))));
        assert!(s.is_worker_secret("mine") && !s.is_worker_secret("yours"));
        // The table every thread reads follows the workers: a signed-off one is gone,
        // and so is one silent for ten leases.
        let table = s.secrets();
        assert_eq!(table.verify(&w, "mine"), Some(true));
        s.sign_off(&w).unwrap();
        assert_eq!(table.verify(&w, "mine"), None);
        let quiet = s.new_worker_id();
        s.add_worker(quiet.clone(), Worker::new("h".into(), 1, WorkerSecret::of("q"), "h".into(), t0, t0));
        assert_eq!(table.verify(&quiet, "q"), Some(true));
        s.expire(t0 + s.lease() * 11);
        assert_eq!(table.verify(&quiet, "q"), None, "a forgotten worker's secret stays in the table");
    }

    fn lease(s: &mut Scheduler, w: &str, now: Instant) -> Option<TileAssignment> {
        let p = s.pick(w, Instant::now()).unwrap()?;
        Some(s.apply_lease(&p, w, now))
    }

    /// A job whose one image renders to `target` under a cap of 64 samples.
    fn adaptive_job(id: &str, seq: i64, target: f64) -> (JobRecord, Vec<TileRecord>) {
        let (mut rec, tiles) = job(id, seq, 0, 2);
        rec.images[0].adaptive =
            Some(AdaptiveSpec { target_error: target, time_limit_s: Some(1.0), ray_counts: false });
        rec.images[0].num_samples = 64;
        (rec, tiles)
    }

    #[test]
    fn a_stopped_image_takes_back_the_tiles_its_workers_have_not_begun() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (rec, tiles) = adaptive_job("a", 1, 1e-3);
        s.add_job(rec, &[false], tiles);
        let w = s.register("h".into(), 1, secret(), t0);
        // A time-limited image's tiles go one a batch, however much work is asked for.
        assert_eq!(s.pick_batch(&w, t0, u64::MAX).unwrap().len(), 1);
        let first = lease(&mut s, &w, t0).unwrap().tile;
        let second = lease(&mut s, &w, t0 + Duration::from_millis(5)).unwrap().tile;
        s.apply_stop("a", 0);
        assert_eq!(s.take_back_notes(&w), [TileKey { job_id: "a".into(), tile: second }]);
        assert_eq!(s.take_back_notes(&w), [], "told once");
        // The oldest lease is the one being rendered: it stays, and its result counts.
        assert!(matches!(s.check_result(&w, "a", first, 48), Ok(Completion::Accept(_))));
        // The other's result is refused as not wanted (the worker logs it quietly), not
        // as a lease lost.
        assert!(matches!(s.check_result(&w, "a", second, 48), Err(Refusal::NotWanted { .. })));
        assert!(s.pick(&w, t0).unwrap().is_none(), "a stopped image's tiles are not handed out");
        s.assert_invariants();
    }

    /// A worker that said which tile it renders keeps that one, not its oldest lease.
    #[test]
    fn a_stopped_image_leaves_the_worker_the_tile_it_said_it_renders() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (rec, tiles) = adaptive_job("a", 1, 1e-3);
        s.add_job(rec, &[false], tiles);
        let w = s.register("h".into(), 1, secret(), t0);
        let first = lease(&mut s, &w, t0).unwrap().tile;
        let second = lease(&mut s, &w, t0 + Duration::from_millis(5)).unwrap().tile;
        s.note_rendering(&w, Some(&TileKey { job_id: "a".into(), tile: second }));
        s.apply_stop("a", 0);
        assert_eq!(s.take_back_notes(&w), [TileKey { job_id: "a".into(), tile: first }]);
        assert!(matches!(s.check_result(&w, "a", second, 48), Ok(Completion::Accept(_))));
        s.assert_invariants();
    }

    /// A time limit shorter than the first round does not cut it: the image is not
    /// overdue until every pixel has its first passes (an estimate exists).
    #[test]
    fn a_time_limit_never_cuts_the_first_round() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (rec, tiles) = adaptive_job("a", 1, 1e-3);
        s.add_job(rec, &[false], tiles);
        let w = s.register("h".into(), 1, secret(), t0);
        lease(&mut s, &w, t0).unwrap();
        let late = t0 + Duration::from_secs(5);
        assert!(!s.jobs["a"].images[0].overdue(late), "past its 1 s, but the first round is not in");
        assert!(s.images_to_advance(late).iter().all(|(_, _, stop)| !stop));
        assert!(lease(&mut s, &w, late).is_some(), "the first round's tiles are still handed out");
        let spp = SamplesPerPixel { mean: 2.0, min: 2, max: 2 };
        s.set_adaptive_summary("a", 0, Some(5e-3), spp);
        assert!(s.jobs["a"].images[0].overdue(late), "the first round in, the limit holds");
    }

    #[test]
    fn equal_priorities_go_to_the_image_furthest_from_its_target_and_time_limits_close_images() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let spp = SamplesPerPixel { mean: 16.0, min: 16, max: 16 };
        for (id, seq, target, estimate) in [("near", 1, 1e-3, 2e-3), ("far", 2, 1e-3, 8e-3), ("met", 3, 1e-2, 5e-3)] {
            let (rec, tiles) = adaptive_job(id, seq, target);
            s.add_job(rec, &[false], tiles);
            s.set_adaptive_summary(id, 0, Some(estimate), spp);
        }
        let w = s.register("h".into(), 1, secret(), t0);
        // 8 times its target before 2 times, before half of it; oldest first among equals.
        let order: Vec<String> = (0..4).map(|_| lease(&mut s, &w, t0).unwrap().job_id).collect();
        assert_eq!(order, ["far", "far", "near", "near"]);
        // A job of sample counts counts as furthest.
        let (rec, tiles) = job("uniform", 4, 0, 1);
        s.add_job(rec, &[false], tiles);
        let w2 = s.register("h2".into(), 1, secret(), t0);
        assert_eq!(lease(&mut s, &w2, t0).unwrap().job_id, "uniform");
        // Past its time limit (1 s from its first tile) no tile of an image is handed out.
        assert!(s.jobs["met"].images[0].first_tile_at.is_none());
        assert_eq!(lease(&mut s, &w2, t0).unwrap().job_id, "met");
        assert!(s.pick(&w2, t0 + Duration::from_secs(2)).unwrap().is_none());
        assert_eq!(s.images_to_advance(t0 + Duration::from_secs(2)).len(), 3);
        s.assert_invariants();
    }

    #[test]
    fn the_time_to_the_target_follows_the_last_two_rounds_in_log_log() {
        let spec = AdaptiveSpec { target_error: 6.25e-4, time_limit_s: None, ray_counts: false };
        let spp = SamplesPerPixel { mean: 0.0, min: 0, max: 0 };
        let mut a = AdaptiveProgress { spec, sums: None, estimate: None, spp, history: vec![(1.0, 1e-2)] };
        assert_eq!(a.time_to_target(), None, "one round says nothing of the slope");
        // A quarter of the error in four times the time: slope −1, a quarter again in 16 s.
        a.history.push((4.0, 2.5e-3));
        assert!((a.time_to_target().unwrap() - 16.0).abs() < 1e-9);
        a.history.push((5.0, 3e-3));
        assert_eq!(a.time_to_target(), None, "a rising estimate is not followed");
    }

    #[test]
    fn a_batch_is_what_picking_one_tile_at_a_time_would_give() {
        let t0 = Instant::now();
        let farm = || {
            let mut s = Scheduler::new(Duration::from_secs(10));
            s.set_max_leases(64);
            for (id, seq, prio) in [("a", 1, 0), ("b", 2, 5), ("c", 3, 0)] {
                let (rec, tiles) = job(id, seq, prio, 6);
                s.add_job(rec, &[false], tiles);
            }
            let w = s.register("h".into(), 1, secret(), t0);
            (s, w)
        };
        let (mut one, w1) = farm();
        let (mut batched, w2) = farm();
        let mut singles = Vec::new();
        for _ in 0..9 {
            // Each handed in at once: tile by tile, a worker holds a few at most.
            let p = one.pick(&w1, t0).unwrap().unwrap();
            one.apply_lease(&p, &w1, t0);
            one.apply_done(&p.job, p.tile, &w1, Stored::Log(0), t0);
            singles.push((p.job, p.tile));
        }
        let work = one.job("a").unwrap().tile_record(0).unwrap().work();
        batched.grant_credit(&w2, 1e12, t0);
        let picks = batched.pick_batch(&w2, t0, 9 * work).unwrap();
        let got: Vec<(String, u32)> = picks.iter().map(|p| (p.job.clone(), p.tile)).collect();
        assert_eq!(got, singles);
        assert_eq!(picks.iter().filter(|p| p.starts_job).count(), 2, "each job is started once");
        for p in &picks {
            batched.apply_lease(p, &w2, t0);
        }
        batched.assert_invariants();
    }

    #[test]
    fn idle_workers_wait_longer_on_a_big_farm() {
        assert_eq!(idle_retry(1), Duration::from_millis(200));
        assert_eq!(idle_retry(100), Duration::from_millis(200));
        assert_eq!(idle_retry(1000), Duration::from_secs(2));
        assert_eq!(idle_retry(2500), Duration::from_secs(5));
        assert_eq!(idle_retry(1_000_000), Duration::from_secs(5));
    }

    #[test]
    fn a_batch_leaves_the_other_workers_their_share_of_a_job() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        s.set_max_leases(64);
        let (rec, tiles) = job("a", 1, 0, 9);
        let work = tiles[0].work();
        s.add_job(rec, &[false], tiles);
        let (w1, w2) = (s.register("h".into(), 1, secret(), t0), s.register("h".into(), 1, secret(), t0));
        s.grant_credit(&w1, 1e12, t0);
        s.grant_credit(&w2, 1e12, t0);
        let big = s.pick_batch(&w1, t0, 10 * work).unwrap();
        assert_eq!(big.len(), 5, "half of nine tiles, rounded up");
        big.iter().for_each(|p| drop(s.apply_lease(p, &w1, t0)));
        let rest = s.pick_batch(&w2, t0, 4 * work).unwrap();
        assert_eq!(rest.len(), 2, "half of the four left");
        rest.iter().for_each(|p| drop(s.apply_lease(p, &w2, t0)));
        // Half of the two left is under half of what w1 asks for: it takes both, rather
        // than split the job's end into ever smaller batches.
        assert_eq!(s.pick_batch(&w1, t0, 10 * work).unwrap().len(), 2);
        s.assert_invariants();
    }

    #[test]
    fn priority_then_fifo_and_expired_leases_first() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (a, at) = job("a", 1, 0, 2);
        let (b, bt) = job("b", 2, 5, 1);
        s.add_job(a, &[false], at);
        s.add_job(b, &[false], bt);
        let w = s.register("h".into(), 1, secret(), t0);
        assert_eq!(lease(&mut s, &w, t0).unwrap().job_id, "b");
        let p = s.pick(&w, Instant::now()).unwrap().unwrap();
        assert_eq!(p, Pick { job: "a".into(), tile: 0, starts_job: true });
        s.apply_lease(&p, &w, t0);
        assert!(!s.pick(&w, Instant::now()).unwrap().unwrap().starts_job);
        assert_eq!(s.expire(t0 + Duration::from_secs(2)).0, 2);
        let w2 = s.register("h2".into(), 1, secret(), t0);
        assert_eq!(lease(&mut s, &w2, t0 + Duration::from_secs(2)).unwrap().job_id, "b");
        s.assert_invariants();
    }

    #[test]
    fn a_changed_priority_orders_the_next_pick() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (a, at) = job("a", 1, 0, 4);
        let (b, bt) = job("b", 2, 0, 4);
        s.add_job(a, &[false], at);
        s.add_job(b, &[false], bt);
        let w = s.register("h".into(), 1, secret(), t0);
        assert_eq!(lease(&mut s, &w, t0).unwrap().job_id, "a", "the older first among equals");
        s.set_priority("b", 3);
        assert_eq!(lease(&mut s, &w, t0).unwrap().job_id, "b");
        s.set_priority("b", -1);
        assert_eq!(lease(&mut s, &w, t0).unwrap().job_id, "a");
        s.assert_invariants();
    }

    #[test]
    fn only_the_lease_holder_hands_in_a_tile() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (a, at) = job("a", 1, 0, 2);
        s.add_job(a, &[false], at);
        let w1 = s.register("h1".into(), 1, secret(), t0);
        let w2 = s.register("h2".into(), 1, secret(), t0);
        let t = lease(&mut s, &w1, t0).unwrap();
        // Another worker, an unknown worker, a tile never leased.
        assert!(matches!(s.check_result(&w2, "a", t.tile, 48), Err(Refusal::NotLeaseHolder { .. })));
        assert!(matches!(s.check_result("w9-forged", "a", t.tile, 48), Err(Refusal::UnknownWorker(_))));
        assert!(matches!(s.check_result(&w1, "a", 1, 48), Err(Refusal::NotLeaseHolder { .. })));
        assert!(matches!(s.check_result(&w1, "a", t.tile, 47), Err(Refusal::WrongSize { .. })));
        // The lease runs out: its last holder may still hand it in, until someone else has it.
        s.expire(t0 + Duration::from_secs(2));
        assert!(matches!(s.check_result(&w1, "a", t.tile, 48), Ok(Completion::Accept(_))));
        let again = lease(&mut s, &w2, t0 + Duration::from_secs(2)).unwrap();
        assert_eq!(again.tile, t.tile);
        assert!(matches!(s.check_result(&w1, "a", t.tile, 48), Err(Refusal::NotLeaseHolder { .. })));
        assert!(matches!(s.check_result(&w2, "a", t.tile, 48), Ok(Completion::Accept(_))));
        assert_eq!(s.apply_done("a", t.tile, &w2, Stored::Log(0), t0), None);
        assert_eq!(s.check_result(&w2, "a", t.tile, 48), Ok(Completion::AlreadyDone));
        s.assert_invariants();
    }

    #[test]
    fn a_late_result_from_the_last_holder_is_not_rendered_again() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (a, at) = job("a", 1, 0, 1);
        s.add_job(a, &[false], at);
        let w = s.register("h".into(), 1, secret(), t0);
        lease(&mut s, &w, t0).unwrap();
        s.expire(t0 + Duration::from_secs(2));
        assert!(matches!(s.check_result(&w, "a", 0, 48), Ok(Completion::Accept(_))));
        assert_eq!(s.apply_done("a", 0, &w, Stored::Log(0), t0), Some(0));
        // The stale queue entry is skipped: nothing left to hand out.
        assert_eq!(s.pick(&w, Instant::now()).unwrap(), None);
        s.assert_invariants();
    }

    #[test]
    fn a_worker_that_signs_off_hands_its_tiles_back() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(60));
        let (a, at) = job("a", 1, 0, 3);
        s.add_job(a, &[false], at);
        let w = s.register("h".into(), 1, secret(), t0);
        let first = lease(&mut s, &w, t0).unwrap();
        lease(&mut s, &w, t0).unwrap();
        assert_eq!(s.sign_off(&w), Ok(2));
        assert!(!s.knows_worker(&w));
        let w2 = s.register("h2".into(), 1, secret(), t0);
        assert_eq!(lease(&mut s, &w2, t0).unwrap().tile, first.tile, "handed out again at once, in order");
        assert!(matches!(s.sign_off(&w), Err(Refusal::UnknownWorker(_))));
        s.assert_invariants();
    }

    #[test]
    fn a_draining_worker_finishes_what_it_holds_and_a_disabled_one_hands_it_back() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(60));
        let (a, at) = job("a", 1, 0, 4);
        s.add_job(a, &[false], at);
        let w = s.register("h".into(), 1, secret(), t0);
        let first = lease(&mut s, &w, t0).unwrap();
        assert_eq!(s.set_worker_mode(&w, WorkerMode::Draining, "new disk"), Ok(0));
        assert!(lease(&mut s, &w, t0).is_none(), "a draining worker got a tile");
        assert_eq!(s.workers[&w].tiles.len(), 1, "it keeps what it holds");
        assert_eq!(s.set_worker_mode(&w, WorkerMode::Disabled, "bad GPU"), Ok(1));
        assert!(s.workers[&w].tiles.is_empty() && s.workers[&w].reason == "bad GPU");
        assert_eq!(s.take_back_notes(&w), [TileKey { job_id: "a".into(), tile: first.tile }], "it is told");
        let w2 = s.register("h2".into(), 1, secret(), t0);
        assert_eq!(lease(&mut s, &w2, t0).unwrap().tile, first.tile, "another worker renders it at once");
        assert!(lease(&mut s, &w, t0).is_none(), "a disabled worker got a tile");
        let late = s.check_result(&w, "a", first.tile, first.rect.width as usize * first.rect.height as usize * 12);
        assert_eq!(late, Err(Refusal::WorkerDisabled(w.clone())), "a disabled worker's result was taken");
        assert_eq!(s.set_worker_mode(&w, WorkerMode::Active, ""), Ok(0));
        assert!(lease(&mut s, &w, t0).is_some(), "active again, it gets tiles");
        assert!(matches!(s.set_worker_mode("nobody", WorkerMode::Disabled, ""), Err(Refusal::UnknownWorker(_))));
        s.assert_invariants();
    }

    #[test]
    fn three_distinct_failures_fail_the_job() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 1);
        s.add_job(a, &[false], at);
        for k in 0..3 {
            let w = s.register(format!("h{k}"), 1, secret(), t0);
            let t = lease(&mut s, &w, t0).unwrap();
            let o = s.check_failure(&w, &t.job_id, t.tile).unwrap();
            assert_eq!(matches!(o, FailureOutcome::FailJob(_)), k == 2);
            s.apply_failure(&w, &t.job_id, t.tile, "boom", &o, 0);
            s.assert_invariants();
        }
        let j = s.job("a").unwrap();
        assert_eq!(j.rec.state, JobState::Failed);
        assert!(j.rec.error.as_ref().unwrap().contains("boom"));
    }

    #[test]
    fn registrations_from_one_host_are_one_witness_and_the_job_error_names_them() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 1);
        s.add_job(a, &[false], at);
        // Five registrations from one address fail tile 0 again and again: one witness,
        // and the honest worker keeps taking the job, so it is not failed.
        let honest = add_at(&mut s, t0, "10.0.0.9");
        for _ in 0..MAX_ATTEMPTS + 2 {
            let w = add_at(&mut s, t0, "10.0.0.1");
            let t = lease(&mut s, &w, t0).unwrap();
            let o = s.check_failure(&w, "a", t.tile).unwrap();
            assert_eq!(o, FailureOutcome::Requeue, "one host's registrations failed the job");
            s.apply_failure(&w, "a", t.tile, "forged", &o, 0);
            s.assert_invariants();
        }
        assert!(s.pick(&honest, t0).unwrap().is_some(), "the honest worker still gets the tile");
        s.apply_failure(&honest, "a", 0, "boom", &FailureOutcome::Requeue, 0);
        // A third host: three witnesses, and the error names each with its address.
        let w = add_at(&mut s, t0, "10.0.0.3");
        let t = lease(&mut s, &w, t0).unwrap();
        let o = s.check_failure(&w, "a", t.tile).unwrap();
        let FailureOutcome::FailJob(msg) = &o else { panic!("{o:?}") };
        for host in ["10.0.0.1", "10.0.0.9", "10.0.0.3"] {
            assert!(msg.contains(host), "{msg}");
        }
        assert!(msg.contains(&w) && msg.contains(&honest), "{msg}");
    }

    #[test]
    fn an_ask_is_bounded_by_the_work_the_worker_handed_in() {
        let t0 = Instant::now();
        let lease_for = Duration::from_secs(10);
        let mut s = Scheduler::new(lease_for);
        let (a, at) = job("a", 1, 0, 600);
        let work = at[0].work();
        s.add_job(a, &[false], at);
        let w = s.register("h".into(), 1, secret(), t0);
        let other = s.register("o".into(), 1, secret(), t0);
        // Before it handed anything in, an ask for 1e18 pixel-samples is one tile, and
        // it holds at most a few.
        let mut held = Vec::new();
        for _ in 0..MAX_SINGLE_LEASES + 2 {
            for p in s.pick_batch(&w, t0, 1_000_000_000_000_000_000).unwrap() {
                held.push(s.apply_lease(&p, &w, t0));
            }
        }
        assert_eq!(held.len(), MAX_SINGLE_LEASES);
        // Each tile handed in allows twice its work held: batches grow with results.
        let mut sizes = Vec::new();
        for _ in 0..5 {
            for t in held.drain(..) {
                s.check_result(&w, "a", t.tile, 48).unwrap();
                s.apply_done("a", t.tile, &w, Stored::Log(0), t0);
            }
            let batch = s.pick_batch(&w, t0, u64::MAX).unwrap();
            sizes.push(batch.len());
            held.extend(batch.iter().map(|p| s.apply_lease(p, &w, t0)));
        }
        // The last takes half of the 276 left: however much it may hold, the other
        // registered worker finds the rest.
        assert_eq!(sizes, [8, 24, 72, 216, 138], "twice the tiles handed in");
        let credit = s.workers[&w].credit(t0, lease_for);
        assert_eq!(credit, (4 + 8 + 24 + 72 + 216) as f64 * work as f64);
        // Its credit decays by e every lease.
        let later = s.workers[&w].credit(t0 + lease_for, lease_for);
        assert!((later / credit - (-1f64).exp()).abs() < 1e-9);
        // Its leases run out: the tiles go back, and it holds one at a time until a
        // result of it is kept; the others find the job's tiles.
        s.expire(t0 + lease_for * 2);
        assert!(s.workers[&w].tiles.is_empty());
        let t1 = t0 + lease_for * 2;
        let one = s.pick_batch(&w, t1, u64::MAX).unwrap();
        assert_eq!(one.len(), 1);
        let t = s.apply_lease(&one[0], &w, t1);
        assert!(s.pick_batch(&w, t1, u64::MAX).unwrap().is_empty(), "throttled: one tile held");
        assert!(!s.pick_batch(&other, t1, 0).unwrap().is_empty());
        s.check_result(&w, "a", t.tile, 48).unwrap();
        s.apply_done("a", t.tile, &w, Stored::Log(0), t1);
        assert_eq!(s.pick_batch(&w, t1, u64::MAX).unwrap().len(), 2, "a result lifts the throttle");
        s.assert_invariants();
    }

    #[test]
    fn one_hosts_new_registrations_share_a_few_tiles_and_heartbeats_do_not_hold_them_for_ever() {
        let t0 = Instant::now();
        let lease_for = Duration::from_secs(10);
        let mut s = Scheduler::new(lease_for);
        let (a, at) = job("a", 1, 0, 64);
        s.add_job(a, &[false], at);
        // Twenty registrations from one address, each asking for everything: four tiles
        // among them, a host's worth; another host gets its own four.
        let sybils: Vec<String> = (0..20).map(|_| add_at(&mut s, t0, "10.0.0.1")).collect();
        let mut held = Vec::new();
        for w in &sybils {
            for p in s.pick_batch(w, t0, u64::MAX).unwrap() {
                held.push((w.clone(), s.apply_lease(&p, w, t0)));
            }
        }
        assert_eq!(held.len(), MAX_SINGLE_LEASES);
        let other = add_at(&mut s, t0, "10.0.0.2");
        assert_eq!(s.pick_batch(&other, t0, u64::MAX).unwrap().len(), 1);
        // Heartbeats keep a tile at most MAX_HOLD_LEASES leases (and MIN_HOLD) from its
        // lease: then it runs out, goes back and its holder is throttled.
        let mut now = t0;
        for _ in 0..MAX_HOLD_LEASES * 2 + 4 {
            now += lease_for / 2;
            for (w, t) in &held {
                s.heartbeat(w, &[TileKey { job_id: "a".into(), tile: t.tile }], now).unwrap();
            }
            s.expire(now);
        }
        assert!(held.iter().all(|(w, _)| s.workers[w].tiles.is_empty() && s.workers[w].throttled));
        s.assert_invariants();
    }

    #[test]
    fn a_worker_that_keeps_failing_is_kept_off_the_job() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 8);
        s.add_job(a, &[false], at);
        let good = s.register("good".into(), 1, secret(), t0);
        let bad = s.register("bad".into(), 1, secret(), t0);
        for _ in 0..MAX_WORKER_FAILURES {
            let t = lease(&mut s, &bad, t0).unwrap();
            let o = s.check_failure(&bad, "a", t.tile).unwrap();
            assert_eq!(o, FailureOutcome::Requeue);
            s.apply_failure(&bad, "a", t.tile, "garbage", &o, 0);
        }
        assert_eq!(s.pick(&bad, Instant::now()).unwrap(), None, "kept off the job");
        assert!(s.pick(&good, Instant::now()).unwrap().is_some());
        // Someone else's failure report for a tile they do not hold is refused.
        assert!(matches!(s.check_failure(&good, "a", 0), Err(Refusal::NotLeaseHolder { .. })));
        s.assert_invariants();
    }

    #[test]
    fn a_job_no_registered_worker_will_take_fails_naming_the_tile() {
        // Two workers, each failing every tile: fewer than MAX_DISTINCT_FAILURES, so
        // no tile fails on enough workers; once both are kept off, the job fails.
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 8);
        s.add_job(a, &[false], at);
        let ws = [s.register("w1".into(), 1, secret(), t0), s.register("w2".into(), 1, secret(), t0)];
        let mut outcomes = Vec::new();
        for _ in 0..MAX_WORKER_FAILURES {
            for w in &ws {
                let t = lease(&mut s, w, t0).unwrap();
                let o = s.check_failure(w, "a", t.tile).unwrap();
                s.apply_failure(w, "a", t.tile, "cannot build the scene", &o, 0);
                outcomes.push(o);
                s.assert_invariants();
            }
        }
        let last = outcomes.pop().unwrap();
        assert!(outcomes.iter().all(|o| *o == FailureOutcome::Requeue), "{outcomes:?}");
        assert!(matches!(last, FailureOutcome::FailJob(_)), "{last:?}");
        let j = s.job("a").unwrap();
        assert_eq!(j.rec.state, JobState::Failed);
        let e = j.rec.error.as_ref().unwrap();
        assert!(e.contains("tile ") && e.contains("every registered worker (2)") && e.contains("cannot build"), "{e}");
    }

    #[test]
    fn cancelled_jobs_hand_out_nothing_and_refuse_results() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 3);
        s.add_job(a, &[false], at);
        let w = s.register("h".into(), 1, secret(), t0);
        let t = lease(&mut s, &w, t0).unwrap();
        assert_eq!(s.check_cancel("a"), Ok(true));
        s.apply_end("a", JobState::Cancelled, None, 1);
        assert_eq!(s.check_cancel("a"), Ok(false));
        assert!(s.pick(&w, Instant::now()).unwrap().is_none());
        assert_eq!(s.heartbeat(&w, &[TileKey { job_id: t.job_id, tile: t.tile }], t0).unwrap().len(), 1);
        assert!(matches!(s.check_result(&w, "a", t.tile, 48), Err(Refusal::JobEnded { .. })));
        s.assert_invariants();
        s.remove_job("a");
        assert!(s.job("a").is_none());
        s.assert_invariants();
    }

    #[test]
    fn assembly_finishes_the_job_only_with_every_image() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 1);
        s.add_job(a, &[false], at);
        let w = s.register("h".into(), 1, secret(), t0);
        assert!(matches!(s.check_assembled("a", 0), Err(Refusal::ImageIncomplete { .. })));
        let t = lease(&mut s, &w, t0).unwrap();
        s.check_result(&w, "a", t.tile, 48).unwrap();
        assert_eq!(s.apply_done("a", t.tile, &w, Stored::Log(0), t0), Some(0));
        assert_eq!(s.check_assembled("a", 0), Ok(true));
        s.apply_assembled("a", 0, true, t0, 2);
        assert_eq!(s.job("a").unwrap().rec.state, JobState::Done);
        assert!(matches!(s.check_assembled("a", 0), Err(Refusal::JobEnded { .. })));
        s.assert_invariants();
    }

    proptest::proptest! {
    // A fixed seed: the suite is deterministic (a failure reproduces as it is).
    #![proptest_config(proptest::test_runner::Config {
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_0001),
        failure_persistence: None,
        ..proptest::test_runner::Config::default()
    })]
    /// Random sequences of every event, from several workers over several jobs, never
    /// break an invariant, and every job that can still finish does once the events stop.
    /// The events are read off a tape of choices that proptest draws (and shrinks).
    #[test]
    fn random_event_sequences_keep_the_invariants(tape in proptest::collection::vec(proptest::prelude::any::<u64>(), 1..400)) {
        let mut at = 0;
        let mut next = |n: u64| {
            at += 1;
            tape[(at - 1) % tape.len()] % n
        };
        {
            let t0 = Instant::now();
            let mut s = Scheduler::new(Duration::from_millis(100));
            let mut now = t0;
            let jobs: Vec<String> = (0..3).map(|k| format!("j{k}")).collect();
            for (k, id) in jobs.iter().enumerate() {
                let (rec, tiles) = job(id, k as i64 + 1, (k % 2) as i64, 1 + next(6) as u32);
                s.add_job(rec, &[false], tiles);
            }
            let mut workers: Vec<String> = (0..3).map(|k| s.register(format!("h{k}"), 1, secret(), t0)).collect();
            let mut held: Vec<(String, String, u32)> = Vec::new();
            for _ in 0..60 {
                let k = next(3) as usize;
                // Ten leases of silence and a worker is forgotten; it registers again.
                if !s.knows_worker(&workers[k]) {
                    workers[k] = s.register(format!("h{k}"), 1, secret(), now);
                }
                let w = &workers[k];
                match next(7) {
                    0 | 1 => {
                        if let Some(p) = s.pick(w, Instant::now()).unwrap() {
                            let a = s.apply_lease(&p, w, now);
                            held.push((w.clone(), a.job_id, a.tile));
                        }
                    }
                    2 | 3 if !held.is_empty() => {
                        let (w, j, t) = held.swap_remove(next(held.len() as u64) as usize);
                        if let Ok(Completion::Accept(_)) = s.check_result(&w, &j, t, 48) {
                            if let Some(img) = s.apply_done(&j, t, &w, Stored::Log(0), now) {
                                if let Ok(f) = s.check_assembled(&j, img) {
                                    s.apply_assembled(&j, img, f, now, 0);
                                }
                            }
                        }
                    }
                    4 if !held.is_empty() => {
                        let (w, j, t) = held.swap_remove(next(held.len() as u64) as usize);
                        if let Ok(o) = s.check_failure(&w, &j, t) {
                            s.apply_failure(&w, &j, t, "x", &o, 0);
                        }
                    }
                    5 => {
                        now += Duration::from_millis(60);
                        s.expire(now);
                    }
                    6 if next(4) == 0 => {
                        let j = &jobs[next(3) as usize];
                        if s.check_cancel(j) == Ok(true) {
                            s.apply_end(j, JobState::Cancelled, None, 0);
                        }
                    }
                    _ => {}
                }
                s.assert_invariants();
            }
            // Drain: one fresh worker renders whatever is left, and every active job ends.
            let w = s.register("drain".into(), 1, secret(), now);
            while let Some(p) = s.pick(&w, Instant::now()).unwrap() {
                let a = s.apply_lease(&p, &w, now);
                assert_eq!(
                    s.check_result(&w, &a.job_id, a.tile, 48),
                    Ok(Completion::Accept(s.job(&a.job_id).unwrap().tiles[a.tile as usize].rec))
                );
                if let Some(img) = s.apply_done(&a.job_id, a.tile, &w, Stored::Log(0), now) {
                    let f = s.check_assembled(&a.job_id, img).unwrap();
                    s.apply_assembled(&a.job_id, img, f, now, 0);
                }
                s.assert_invariants();
            }
            // Tiles still leased to the others expire and are drained too.
            now += Duration::from_secs(1);
            s.expire(now);
            let w = s.register("drain2".into(), 1, secret(), now);
            while let Some(p) = s.pick(&w, Instant::now()).unwrap() {
                let a = s.apply_lease(&p, &w, now);
                s.check_result(&w, &a.job_id, a.tile, 48).unwrap();
                if let Some(img) = s.apply_done(&a.job_id, a.tile, &w, Stored::Log(0), now) {
                    let f = s.check_assembled(&a.job_id, img).unwrap();
                    s.apply_assembled(&a.job_id, img, f, now, 0);
                }
            }
            s.assert_invariants();
            for id in &jobs {
                let st = s.job(id).unwrap().rec.state;
                assert!(st.is_final(), "{id} is still {st}");
            }
        }
    }
    }
}
