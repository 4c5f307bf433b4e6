//! The farm in virtual time: the real scheduler (the job book's state machine, its
//! store left out: the simulation asks how far one coordinator's decisions go, and the
//! store's cost per lease is measured on its own by `examples/lease_throughput`) driven
//! by simulated workers of mixed speeds that die and are replaced, and jobs arriving at
//! random. It counts what a real coordinator would serve: registrations, requests for
//! work, uploads and heartbeats, as the worker of `tessera-worker` sends them, and times
//! the scheduler's own CPU per request.
//!
//! With `policy`, each lease is a batch of tiles sized to about that long on the worker
//! that takes it (from its speed), its upload carries the request for the next batch, an
//! upload counts as a heartbeat, and an idle worker waits as the server says
//! (`scheduler::idle_retry`: 200 ms, longer on a big farm): the protocol of batched
//! leases (`WorkRequest`, `POST /workers/{id}/results?work=N`) as `tessera-worker`
//! speaks it. Without, the protocol before batches: a tile a request, a 200 ms wait.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::time::{Duration, Instant};

use super::scheduler::{Completion, Scheduler};
use crate::auth::WorkerSecret;
use crate::job::{ImageInfo, JobRecord, JobState, Stored, TileRecord};
use crate::tiles::plan_tiles;

/// One run's settings.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub workers: usize,
    /// Virtual seconds simulated.
    pub seconds: f64,
    /// Pixel-samples a second one core renders.
    pub core_speed: f64,
    /// The farm's load: the work arriving as a share of what the farm can render.
    pub load: f64,
    /// Deaths a worker-hour (each is replaced after `rejoin`).
    pub deaths_per_hour: f64,
    pub rejoin: Duration,
    pub lease: Duration,
    /// Batched leases of about this long on the worker that takes them (None: one tile
    /// a request, as the protocol is today).
    pub policy: Option<Duration>,
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            workers: 100,
            seconds: 120.0,
            core_speed: 1.0e6,
            load: 0.8,
            deaths_per_hour: 0.01,
            rejoin: Duration::from_secs(30),
            lease: Duration::from_secs(15),
            policy: None,
            seed: 1,
        }
    }
}

/// What a run measured.
#[derive(Debug, Clone, Default)]
pub struct SimReport {
    pub workers: usize,
    pub cores: u64,
    /// Requests the coordinator served a (virtual) second, and of them for work,
    /// uploads, heartbeats and registrations.
    pub requests_per_s: f64,
    pub by_kind: [u64; 4],
    /// Busy core-seconds over the core-seconds of workers alive.
    pub utilisation: f64,
    pub jobs_arrived: usize,
    pub jobs_done: usize,
    pub latency_p50_s: f64,
    pub latency_p95_s: f64,
    /// Mean lease length (first tile handed out → last result in) on its worker.
    pub mean_lease_s: f64,
    pub deaths: usize,
    /// The scheduler's own CPU (this process's time inside its calls) a virtual second,
    /// for leases, results, heartbeats, lease expiry, and arrivals and registrations:
    /// the share of one core the coordinator's decisions need.
    pub scheduler_share: [f64; 5],
    /// Real seconds the run took.
    pub wall_s: f64,
}

/// How long an idle worker waited before batches (the server's idle answer then).
const IDLE_RETRY: Duration = Duration::from_millis(200);

/// `SimReport::scheduler_share`'s parts.
pub const LEASES: usize = 0;
pub const RESULTS: usize = 1;
pub const BEATS: usize = 2;
pub const EXPIRE: usize = 3;
pub const ARRIVE: usize = 4;

const WORK: usize = 0;
const UPLOAD: usize = 1;
const BEAT: usize = 2;
const REGISTER: usize = 3;

#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    /// A worker's batch (or tile) is rendered: it uploads (and asks for more).
    Finished {
        worker: usize,
        gen: u64,
    },
    /// An idle worker asks again.
    Ask {
        worker: usize,
        gen: u64,
    },
    Beat {
        worker: usize,
        gen: u64,
    },
    Dies {
        worker: usize,
        gen: u64,
    },
    Joins {
        worker: usize,
    },
    Arrives,
    Expire,
}

struct SimWorker {
    id: String,
    cores: u32,
    /// Bumped at each death, so that its pending events lapse.
    gen: u64,
    alive: bool,
    /// The batches held, in order; the first is rendering.
    batches: Vec<Vec<(String, u32, u64)>>,
    /// When the current request-free stretch began (for heartbeats).
    last_request: Duration,
    busy_since: Option<Duration>,
}

/// xorshift64*: the run depends on its seed alone.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn exp(&mut self, mean: f64) -> f64 {
        -mean * (1.0 - self.unit()).ln()
    }
}

/// A job as users send them: one camera of 640×360 to 1920×1080 at 16 to 1024 samples.
fn random_job(rng: &mut Rng, seq: i64) -> (JobRecord, Vec<TileRecord>) {
    let (w, h) = [(640, 360), (1280, 720), (1920, 1080)][(rng.next() % 3) as usize];
    let spp = [16, 64, 256, 1024][(rng.next() % 4) as usize];
    let info = ImageInfo {
        camera: 0,
        camera_id: "c".into(),
        image_name: "i.exr".into(),
        name: "i".into(),
        width: w,
        height: h,
        num_samples: spp,
        tonemap: None,
        adaptive: None,
    };
    let tiles = plan_tiles(std::slice::from_ref(&info), 0);
    let rec = JobRecord {
        id: format!("j{seq}"),
        seq,
        created_unix: 0,
        finished_unix: None,
        priority: 0,
        owner: String::new(),
        state: JobState::Queued,
        error: None,
        bundle: String::new(),
        scene_path: String::new(),
        images: vec![info],
        warnings: vec![],
    };
    (rec, tiles)
}

/// Mean work of `random_job`'s jobs, in pixel-samples.
fn mean_job_work() -> f64 {
    let px: f64 = [640.0 * 360.0, 1280.0 * 720.0, 1920.0 * 1080.0].iter().sum::<f64>() / 3.0;
    px * (16.0 + 64.0 + 256.0 + 1024.0) / 4.0
}

pub fn simulate(cfg: &SimConfig) -> SimReport {
    let wall = Instant::now();
    let base = Instant::now();
    let at = |t: Duration| base + t;
    let mut rng = Rng(cfg.seed.max(1) * 0x9e37_79b9_7f4a_7c15);
    let mut sched = Scheduler::new(cfg.lease);
    if cfg.policy.is_some() {
        sched.set_max_leases(1 << 16);
    }
    let mut in_sched = [Duration::ZERO; 5];
    let mut events: BinaryHeap<Reverse<(Duration, u64, Event)>> = BinaryHeap::new();
    let mut order = 0u64;
    let mut push = |events: &mut BinaryHeap<_>, t: Duration, e: Event| {
        order += 1;
        events.push(Reverse((t, order, e)));
    };
    let mut report = SimReport { workers: cfg.workers, ..SimReport::default() };
    // Cores: 1 to 64, log-uniform, as a mixed farm of laptops to big servers.
    let mut workers: Vec<SimWorker> = (0..cfg.workers)
        .map(|_| SimWorker {
            id: String::new(),
            cores: 1 << (rng.next() % 7),
            gen: 0,
            alive: false,
            batches: Vec::new(),
            last_request: Duration::ZERO,
            busy_since: None,
        })
        .collect();
    report.cores = workers.iter().map(|w| w.cores as u64).sum();
    let capacity = report.cores as f64 * cfg.core_speed;
    let arrivals_per_s = cfg.load * capacity / mean_job_work();
    let end = Duration::from_secs_f64(cfg.seconds);
    // Workers join over the first second, like a farm that was already running.
    for k in 0..workers.len() {
        push(&mut events, Duration::from_secs_f64(rng.unit()), Event::Joins { worker: k });
    }
    push(&mut events, Duration::ZERO, Event::Arrives);
    push(&mut events, cfg.lease / 4, Event::Expire);
    let beat = cfg.lease / 3;
    let mut job_seq = 0i64;
    let mut arrived: HashMap<String, Duration> = HashMap::new();
    let mut latencies = Vec::new();
    let mut busy = 0.0f64;
    let mut alive_core_s = 0.0f64;
    let mut alive_cores = 0u64;
    let mut last_t = Duration::ZERO;
    let mut lease_lengths = (0.0f64, 0u64);
    let mut ended: Vec<String> = Vec::new();

    while let Some(Reverse((t, _, ev))) = events.pop() {
        if t > end {
            break;
        }
        alive_core_s += alive_cores as f64 * (t - last_t).as_secs_f64();
        last_t = t;
        match ev {
            Event::Arrives => {
                job_seq += 1;
                let (rec, tiles) = random_job(&mut rng, job_seq);
                arrived.insert(rec.id.clone(), t);
                let s = Instant::now();
                sched.add_job(rec, &[false], tiles);
                in_sched[ARRIVE] += s.elapsed();
                report.jobs_arrived += 1;
                push(&mut events, t + Duration::from_secs_f64(rng.exp(1.0 / arrivals_per_s)), Event::Arrives);
            }
            Event::Expire => {
                let s = Instant::now();
                sched.expire(at(t));
                in_sched[EXPIRE] += s.elapsed();
                push(&mut events, t + cfg.lease / 4, Event::Expire);
            }
            Event::Joins { worker } => {
                let w = &mut workers[worker];
                let s = Instant::now();
                w.id = sched.new_worker_id();
                sched.add_worker(
                    w.id.clone(),
                    format!("sim{worker}"),
                    w.cores as usize,
                    WorkerSecret::of("sim"),
                    at(t),
                    at(t),
                );
                in_sched[ARRIVE] += s.elapsed();
                report.by_kind[REGISTER] += 1;
                w.alive = true;
                w.last_request = t;
                alive_cores += w.cores as u64;
                let gen = w.gen;
                push(&mut events, t, Event::Ask { worker, gen });
                push(&mut events, t + beat, Event::Beat { worker, gen });
                if cfg.deaths_per_hour > 0.0 {
                    let life = Duration::from_secs_f64(rng.exp(3600.0 / cfg.deaths_per_hour));
                    push(&mut events, t + life, Event::Dies { worker, gen });
                }
            }
            Event::Dies { worker, gen } => {
                let w = &mut workers[worker];
                if w.gen != gen || !w.alive {
                    continue;
                }
                if let Some(since) = w.busy_since.take() {
                    busy += w.cores as f64 * (t - since).as_secs_f64();
                }
                // Its tiles go back when their lease runs out; it comes back as a new worker.
                w.alive = false;
                w.gen += 1;
                w.batches.clear();
                alive_cores -= w.cores as u64;
                report.deaths += 1;
                push(&mut events, t + cfg.rejoin, Event::Joins { worker });
            }
            Event::Beat { worker, gen } => {
                let w = &mut workers[worker];
                if w.gen != gen || !w.alive {
                    continue;
                }
                // tessera-worker beats on its own clock, every third of a lease; with the
                // policy an upload is the sign of life, and a beat goes only when a worker
                // holding tiles has sent nothing for that long.
                let due = match cfg.policy {
                    None => true,
                    Some(_) => !w.batches.is_empty() && t.saturating_sub(w.last_request) >= beat,
                };
                let held: Vec<_> = if due {
                    w.batches
                        .iter()
                        .flatten()
                        .map(|(j, k, _)| tessera_common::wire::TileKey { job_id: j.clone(), tile: *k })
                        .collect()
                } else {
                    Vec::new()
                };
                if due {
                    let s = Instant::now();
                    let _ = sched.heartbeat(&w.id, &held, at(t));
                    in_sched[BEATS] += s.elapsed();
                    report.by_kind[BEAT] += 1;
                    w.last_request = t;
                }
                push(&mut events, t + beat, Event::Beat { worker, gen });
            }
            Event::Finished { worker, gen } | Event::Ask { worker, gen } => {
                let finished = matches!(ev, Event::Finished { .. });
                let w = &mut workers[worker];
                if w.gen != gen || !w.alive {
                    continue;
                }
                if finished {
                    let batch = w.batches.remove(0);
                    let speed = w.cores as f64 * cfg.core_speed;
                    let work: u64 = batch.iter().map(|b| b.2).sum();
                    lease_lengths.0 += work as f64 / speed;
                    lease_lengths.1 += 1;
                    // One upload a tile, or one for the batch with the policy.
                    report.by_kind[UPLOAD] += if cfg.policy.is_some() { 1 } else { batch.len() as u64 };
                    let s = Instant::now();
                    for (job, tile, _) in &batch {
                        if let Ok(Completion::Accept(rec)) =
                            sched.check_result(&w.id, job, *tile, result_len(&sched, job, *tile))
                        {
                            if sched.apply_done(job, *tile, &w.id, Stored::Log(0)).is_some() {
                                let ends = sched.check_assembled(job, rec.image).unwrap_or(false);
                                sched.apply_assembled(job, rec.image, ends, at(t), 0);
                                if ends {
                                    ended.push(job.clone());
                                    if let Some(a) = arrived.remove(job) {
                                        latencies.push((t - a).as_secs_f64());
                                        report.jobs_done += 1;
                                    }
                                }
                            }
                        }
                    }
                    in_sched[RESULTS] += s.elapsed();
                    // Finished jobs leave the book (retention, untimed: a real server
                    // removes a job once, days later).
                    for job in ended.drain(..) {
                        sched.remove_job(&job);
                    }
                    w.last_request = t;
                    if let Some(since) = w.busy_since.take() {
                        busy += w.cores as f64 * (t - since).as_secs_f64();
                    }
                }
                // Keep the one rendering and the ones fetched ahead (tessera-worker keeps
                // two tiles ahead; with the policy, one batch ahead).
                let ahead = if cfg.policy.is_some() { 2 } else { 1 + 2 };
                let speed = w.cores as f64 * cfg.core_speed;
                let mut got_any = false;
                let mut asked = false;
                while w.batches.len() < ahead {
                    let target = cfg.policy.map_or(0.0, |d| d.as_secs_f64() * speed);
                    let mut batch = Vec::new();
                    let s = Instant::now();
                    let picks = sched.pick_batch(&w.id, at(t), target as u64).unwrap_or_default();
                    for pick in &picks {
                        let a = sched.apply_lease(pick, &w.id, at(t));
                        let tw = a.rect.area() as u64 * (a.samples_end - a.samples_start) as u64;
                        batch.push((a.job_id, a.tile, tw));
                    }
                    in_sched[LEASES] += s.elapsed();
                    // Without the policy each tile is its own request; with it, the
                    // first batch asked for rides on the upload.
                    if cfg.policy.is_none() {
                        report.by_kind[WORK] += batch.len().max(1) as u64;
                    } else if !finished || asked {
                        report.by_kind[WORK] += 1;
                    }
                    asked = true;
                    w.last_request = t;
                    if batch.is_empty() {
                        break;
                    }
                    got_any = true;
                    w.batches.push(batch);
                }
                if w.batches.is_empty() {
                    // Idle: the server says when to ask again.
                    let wait = match cfg.policy {
                        None => IDLE_RETRY,
                        Some(_) => sched.idle_retry(),
                    };
                    push(&mut events, t + wait, Event::Ask { worker, gen });
                } else if w.busy_since.is_none() && (finished || got_any) {
                    // The first held batch starts rendering now.
                    let work: u64 = w.batches[0].iter().map(|b| b.2).sum();
                    w.busy_since = Some(t);
                    push(
                        &mut events,
                        t + Duration::from_secs_f64(work as f64 / speed),
                        Event::Finished { worker, gen },
                    );
                }
            }
        }
    }
    for w in &workers {
        if let (true, Some(since)) = (w.alive, w.busy_since) {
            busy += w.cores as f64 * (end.min(last_t) - since.min(last_t)).as_secs_f64();
        }
    }
    let total: u64 = report.by_kind.iter().sum();
    let span = last_t.as_secs_f64().max(1e-9);
    report.requests_per_s = total as f64 / span;
    report.utilisation = if alive_core_s > 0.0 { busy / alive_core_s } else { 0.0 };
    latencies.sort_by(f64::total_cmp);
    let q =
        |p: f64| latencies.get(((latencies.len() as f64 * p) as usize).min(latencies.len().saturating_sub(1))).copied();
    report.latency_p50_s = q(0.5).unwrap_or(f64::NAN);
    report.latency_p95_s = q(0.95).unwrap_or(f64::NAN);
    report.mean_lease_s = if lease_lengths.1 > 0 { lease_lengths.0 / lease_lengths.1 as f64 } else { 0.0 };
    report.scheduler_share = in_sched.map(|d| d.as_secs_f64() / span);
    report.wall_s = wall.elapsed().as_secs_f64();
    report
}

fn result_len(sched: &Scheduler, job: &str, tile: u32) -> usize {
    sched.job(job).and_then(|j| j.tile_record(tile)).map_or(0, |t| t.result_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_farm_renders_what_arrives_and_the_policy_cuts_its_requests() {
        let base = SimConfig { workers: 10, seconds: 60.0, load: 0.5, ..SimConfig::default() };
        let plain = simulate(&base);
        let batched = simulate(&SimConfig { policy: Some(Duration::from_secs(2)), ..base.clone() });
        for r in [&plain, &batched] {
            assert!(r.jobs_done > 0 && r.jobs_done <= r.jobs_arrived, "{r:?}");
            assert!(r.utilisation > 0.2 && r.utilisation <= 1.0 + 1e-9, "{r:?}");
        }
        assert!(batched.requests_per_s < plain.requests_per_s / 2.0, "{plain:?}\n{batched:?}");
        assert!(batched.mean_lease_s > plain.mean_lease_s, "{plain:?}\n{batched:?}");
        // The same seed, the same run.
        assert_eq!(simulate(&base).by_kind, plain.by_kind);
    }
}
