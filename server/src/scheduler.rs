//! The tile scheduler: job and tile state machines, worker leases and fair dispatch. It
//! is plain in-memory state behind one lock; the caller persists the transitions it
//! reports. Allowed transitions, all here:
//!
//! - tile: queued → leased (handed out) → done (result stored); leased → queued (lease
//!   expired, or the worker reported a failure); a result for a done tile is ignored.
//! - job: queued → running (first tile handed out) → done (every image assembled);
//!   queued/running → cancelled (DELETE) or failed (a tile failed on
//!   `MAX_DISTINCT_FAILURES` workers, or assembly failed).

use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use tessera_common::wire::{TileAssignment, TileKey};

use crate::store::{JobRecord, JobState, TileRecord};

/// A tile that fails on this many different workers fails its job: one bad worker should
/// not sink a job, but a scene that cannot render should not retry forever.
pub const MAX_DISTINCT_FAILURES: usize = 3;
/// Attempts of one tile in all (the same worker may fail it repeatedly).
pub const MAX_ATTEMPTS: usize = 10;

#[derive(Debug, Clone, PartialEq)]
pub enum TileState {
    Queued,
    Leased { worker: String, expires: Instant },
    Done,
}

#[derive(Debug)]
pub struct Tile {
    pub rec: TileRecord,
    pub state: TileState,
    pub failed_on: HashSet<String>,
    pub attempts: usize,
}

#[derive(Debug, Default, Clone)]
pub struct ImageProgress {
    pub tiles_total: u32,
    pub tiles_done: u32,
    /// Pixel-samples finished, for the fraction done when tiles differ in size.
    pub work_done: u64,
    pub work_total: u64,
    pub assembled: bool,
    pub first_tile_at: Option<Instant>,
    pub finished_after: Option<Duration>,
    pub errors: Vec<String>,
}

#[derive(Debug)]
pub struct Job {
    pub rec: JobRecord,
    pub tiles: Vec<Tile>,
    queue: VecDeque<u32>,
    pub images: Vec<ImageProgress>,
}

#[derive(Debug)]
pub struct Worker {
    pub hostname: String,
    pub threads: usize,
    pub last_seen: Instant,
    pub tiles: HashSet<TileKey>,
}

/// What a finished tile's result means for its job.
#[derive(Debug, PartialEq)]
pub enum Completion {
    /// Store the result; then call `mark_done`.
    Accept(TileRecord),
    /// The tile is already done: an equal copy, accepted and ignored.
    AlreadyDone,
}

#[derive(Debug)]
pub struct Scheduler {
    pub jobs: HashMap<String, Job>,
    pub workers: HashMap<String, Worker>,
    pub lease: Duration,
    next_worker: u64,
}

impl Scheduler {
    pub fn new(lease: Duration) -> Self {
        Scheduler { jobs: HashMap::new(), workers: HashMap::new(), lease, next_worker: 1 }
    }

    /// Adds a job; tiles are dispatched in the order given (except those already done).
    pub fn add_job(&mut self, rec: JobRecord, tiles: Vec<TileRecord>) {
        let mut images = vec![ImageProgress::default(); rec.images.len()];
        for t in &tiles {
            let img = &mut images[t.image as usize];
            let work = t.rect.area() as u64 * (t.samples_end - t.samples_start) as u64;
            img.tiles_total += 1;
            img.work_total += work;
            if t.done {
                img.tiles_done += 1;
                img.work_done += work;
            }
        }
        if rec.state == JobState::Done {
            for i in &mut images {
                i.assembled = true;
            }
        }
        let active = !rec.state.is_final();
        let queue = tiles.iter().filter(|t| active && !t.done).map(|t| t.index).collect();
        let tiles = tiles
            .into_iter()
            .map(|rec| Tile {
                state: if rec.done { TileState::Done } else { TileState::Queued },
                rec,
                failed_on: HashSet::new(),
                attempts: 0,
            })
            .collect();
        self.jobs.insert(rec.id.clone(), Job { rec, tiles, queue, images });
    }

    pub fn register(&mut self, hostname: String, threads: usize, now: Instant) -> String {
        let id = format!("w{}-{:x}", self.next_worker, now.elapsed().as_nanos() as u64 ^ std::process::id() as u64);
        self.next_worker += 1;
        self.workers.insert(id.clone(), Worker { hostname, threads, last_seen: now, tiles: HashSet::new() });
        id
    }

    pub fn knows_worker(&self, id: &str) -> bool {
        self.workers.contains_key(id)
    }

    /// The next tile for a worker: the highest priority first, then the oldest job.
    /// Returns the assignment and whether the job just started running.
    pub fn next_tile(&mut self, worker: &str, now: Instant) -> Option<(TileAssignment, bool)> {
        let lease = self.lease;
        let w = self.workers.get_mut(worker)?;
        w.last_seen = now;
        let mut candidates: Vec<&mut Job> = self
            .jobs
            .values_mut()
            .filter(|j| matches!(j.rec.state, JobState::Queued | JobState::Running) && !j.queue.is_empty())
            .collect();
        candidates.sort_by_key(|j| (std::cmp::Reverse(j.rec.priority), j.rec.seq));
        for job in candidates {
            while let Some(idx) = job.queue.pop_front() {
                let tile = &mut job.tiles[idx as usize];
                if tile.state != TileState::Queued {
                    continue;
                }
                tile.state = TileState::Leased { worker: worker.to_string(), expires: now + lease };
                tile.attempts += 1;
                let image = &mut job.images[tile.rec.image as usize];
                image.first_tile_at.get_or_insert(now);
                let started = job.rec.state == JobState::Queued;
                job.rec.state = JobState::Running;
                let info = &job.rec.images[tile.rec.image as usize];
                w.tiles.insert(TileKey { job_id: job.rec.id.clone(), tile: idx });
                return Some((
                    TileAssignment {
                        job_id: job.rec.id.clone(),
                        tile: idx,
                        bundle: job.rec.bundle.clone(),
                        scene_path: job.rec.scene_path.clone(),
                        camera: info.camera,
                        rect: tile.rec.rect,
                        samples_start: tile.rec.samples_start,
                        samples_end: tile.rec.samples_end,
                    },
                    started,
                ));
            }
        }
        None
    }

    /// Extends the leases a worker still holds; returns the tiles it should drop.
    pub fn heartbeat(&mut self, worker: &str, tiles: &[TileKey], now: Instant) -> Vec<TileKey> {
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
                match &mut t.state {
                    TileState::Leased { worker: w, expires } if w == worker => {
                        *expires = now + lease;
                        Some(())
                    }
                    _ => None,
                }
            });
            if held.is_none() {
                drop.push(key.clone());
            }
        }
        drop
    }

    /// Checks a result before it is stored. Errors say why it is refused.
    pub fn check_result(&self, job: &str, tile: u32, len: usize) -> Result<Completion, String> {
        let j = self.jobs.get(job).ok_or_else(|| format!("unknown job `{job}`"))?;
        if matches!(j.rec.state, JobState::Cancelled | JobState::Failed) {
            return Err(format!("job `{job}` is {}", j.rec.state.as_str()));
        }
        let t = j.tiles.get(tile as usize).ok_or_else(|| format!("job `{job}` has no tile {tile}"))?;
        if t.state == TileState::Done {
            return Ok(Completion::AlreadyDone);
        }
        let expect = t.rec.rect.area() * 3 * 4;
        if len != expect {
            return Err(format!("tile {tile} needs {expect} bytes of f32 RGB, got {len}"));
        }
        Ok(Completion::Accept(t.rec))
    }

    /// Marks a stored tile done. Returns the image index if that image is now complete.
    pub fn mark_done(&mut self, job: &str, tile: u32, worker: &str) -> Option<u32> {
        if let Some(w) = self.workers.get_mut(worker) {
            w.tiles.remove(&TileKey { job_id: job.to_string(), tile });
        }
        let j = self.jobs.get_mut(job)?;
        let t = j.tiles.get_mut(tile as usize)?;
        if t.state == TileState::Done {
            return None;
        }
        t.state = TileState::Done;
        let img = &mut j.images[t.rec.image as usize];
        img.tiles_done += 1;
        img.work_done += t.rec.rect.area() as u64 * (t.rec.samples_end - t.rec.samples_start) as u64;
        (img.tiles_done == img.tiles_total).then_some(t.rec.image)
    }

    /// Records an assembled image. Returns true when the whole job is done.
    pub fn image_assembled(&mut self, job: &str, image: u32, now: Instant) -> bool {
        let Some(j) = self.jobs.get_mut(job) else {
            return false;
        };
        let img = &mut j.images[image as usize];
        img.assembled = true;
        img.finished_after = img.first_tile_at.map(|t| now.duration_since(t));
        if j.images.iter().all(|i| i.assembled) && !j.rec.state.is_final() {
            j.rec.state = JobState::Done;
            return true;
        }
        false
    }

    /// A worker could not render a tile. Returns the job's failure message if the job
    /// fails because of it.
    pub fn fail_tile(&mut self, worker: &str, job: &str, tile: u32, error: &str) -> Option<String> {
        if let Some(w) = self.workers.get_mut(worker) {
            w.tiles.remove(&TileKey { job_id: job.to_string(), tile });
        }
        let j = self.jobs.get_mut(job)?;
        if j.rec.state.is_final() {
            return None;
        }
        let t = j.tiles.get_mut(tile as usize)?;
        if t.state == TileState::Done {
            return None;
        }
        t.failed_on.insert(worker.to_string());
        let image = t.rec.image as usize;
        j.images[image].errors.push(format!("tile {tile} on worker {worker}: {error}"));
        if t.failed_on.len() >= MAX_DISTINCT_FAILURES || t.attempts >= MAX_ATTEMPTS {
            let msg = format!("tile {tile} failed on {} workers; last error: {error}", t.failed_on.len());
            j.rec.state = JobState::Failed;
            j.rec.error = Some(msg.clone());
            j.queue.clear();
            return Some(msg);
        }
        t.state = TileState::Queued;
        j.queue.push_front(tile);
        None
    }

    /// Puts tiles whose lease ran out back at the front of their job's queue, and forgets
    /// workers silent for ten leases. Returns how many tiles were requeued.
    pub fn expire(&mut self, now: Instant) -> usize {
        let mut n = 0;
        for j in self.jobs.values_mut() {
            if j.rec.state.is_final() {
                continue;
            }
            for t in j.tiles.iter_mut().rev() {
                if let TileState::Leased { expires, .. } = &t.state {
                    if *expires <= now {
                        t.state = TileState::Queued;
                        j.queue.push_front(t.rec.index);
                        n += 1;
                    }
                }
            }
        }
        let forget = self.lease * 10;
        self.workers.retain(|_, w| now.duration_since(w.last_seen) < forget);
        n
    }

    /// Cancels a job. Returns false if it had already ended.
    pub fn cancel(&mut self, job: &str) -> Option<bool> {
        let j = self.jobs.get_mut(job)?;
        if j.rec.state.is_final() {
            return Some(false);
        }
        j.rec.state = JobState::Cancelled;
        j.queue.clear();
        Some(true)
    }

    /// Marks a job failed (assembly or storage trouble).
    pub fn fail_job(&mut self, job: &str, msg: &str) {
        if let Some(j) = self.jobs.get_mut(job) {
            j.rec.state = JobState::Failed;
            j.rec.error = Some(msg.to_string());
            j.queue.clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::ImageInfo;
    use tessera_common::render::Rect;

    fn job(id: &str, seq: i64, priority: i64, tiles: u32) -> (JobRecord, Vec<TileRecord>) {
        let rec = JobRecord {
            id: id.into(),
            seq,
            created_unix: 0,
            priority,
            state: JobState::Queued,
            error: None,
            bundle: "b".into(),
            scene_path: "s.xml".into(),
            images: vec![ImageInfo {
                camera: 0,
                camera_id: "1".into(),
                image_name: "a.png".into(),
                name: "a".into(),
                width: 4,
                height: 4,
                num_samples: 1,
                tonemap: None,
            }],
        };
        let tiles = (0..tiles)
            .map(|i| TileRecord {
                index: i,
                image: 0,
                rect: Rect { x: 0, y: i, width: 4, height: 1 },
                samples_start: 0,
                samples_end: 1,
                done: false,
            })
            .collect();
        (rec, tiles)
    }

    #[test]
    fn fifo_priority_leases_and_idempotent_results() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(1));
        let (a, at) = job("a", 1, 0, 2);
        let (b, bt) = job("b", 2, 5, 1);
        s.add_job(a, at);
        s.add_job(b, bt);
        let w = s.register("h".into(), 1, t0);
        // Priority first, then FIFO.
        assert_eq!(s.next_tile(&w, t0).unwrap().0.job_id, "b");
        let (first, started) = s.next_tile(&w, t0).unwrap();
        assert_eq!((first.job_id.as_str(), first.tile, started), ("a", 0, true));
        // An expired lease is handed out again, first.
        assert_eq!(s.expire(t0 + Duration::from_secs(2)), 2);
        let w2 = s.register("h2".into(), 1, t0);
        let again = s.next_tile(&w2, t0 + Duration::from_secs(2)).unwrap().0;
        assert_eq!(again.job_id, "b");
        assert_eq!(s.check_result("a", 0, 48), Ok(Completion::Accept(s.jobs["a"].tiles[0].rec)));
        assert_eq!(s.mark_done("a", 0, &w), None);
        assert_eq!(s.check_result("a", 0, 48), Ok(Completion::AlreadyDone));
        assert!(s.check_result("a", 1, 7).is_err());
        // The old holder is told to drop a tile that moved on.
        let drop = s.heartbeat(&w, &[TileKey { job_id: "b".into(), tile: 0 }], t0);
        assert_eq!(drop.len(), 1);
    }

    #[test]
    fn three_distinct_failures_fail_the_job() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 1);
        s.add_job(a, at);
        for k in 0..3 {
            let w = s.register(format!("h{k}"), 1, t0);
            let (t, _) = s.next_tile(&w, t0).unwrap();
            let r = s.fail_tile(&w, &t.job_id, t.tile, "boom");
            assert_eq!(r.is_some(), k == 2);
        }
        assert_eq!(s.jobs["a"].rec.state, JobState::Failed);
        assert!(s.jobs["a"].rec.error.as_ref().unwrap().contains("boom"));
    }

    #[test]
    fn cancelled_jobs_hand_out_nothing() {
        let t0 = Instant::now();
        let mut s = Scheduler::new(Duration::from_secs(10));
        let (a, at) = job("a", 1, 0, 3);
        s.add_job(a, at);
        let w = s.register("h".into(), 1, t0);
        let (t, _) = s.next_tile(&w, t0).unwrap();
        assert_eq!(s.cancel("a"), Some(true));
        assert!(s.next_tile(&w, t0).is_none());
        assert_eq!(s.heartbeat(&w, &[TileKey { job_id: t.job_id, tile: t.tile }], t0).len(), 1);
        assert!(s.check_result("a", 1, 48).is_err());
    }
}
