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
use std::collections::{BinaryHeap, HashMap, VecDeque};
use std::time::{Duration, Instant};

use super::scheduler::{Completion, Scheduler, Worker};
use crate::credentials::WorkerSecret;
use crate::job::{ImageInfo, JobRecord, JobState, Stored, TileRecord};
use crate::tiles::plan_tiles;
use tessera_proto::wire::MAX_WORK_WAIT;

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
    /// Results taken in, in tiles and in bytes of pixels a (virtual) second: what the
    /// store and the network must carry whatever the requests.
    pub tiles_per_s: f64,
    pub result_bytes_per_s: f64,
    pub deaths: usize,
    /// The scheduler's own CPU (this process's time inside its calls) a virtual second,
    /// for leases, results, heartbeats, lease expiry, and arrivals and registrations:
    /// the share of one core the coordinator's decisions need.
    pub scheduler_share: [f64; 5],
    /// Real seconds the run took.
    pub wall_s: f64,
    tiles_in: u64,
    result_bytes: u64,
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
    /// Tiles were queued while its request was held: the server looks again.
    Woken {
        worker: usize,
        gen: u64,
        hold: u64,
    },
    /// Its held request's wait is up (`MAX_WORK_WAIT`): answered idle, it asks again.
    WaitUp {
        worker: usize,
        gen: u64,
        hold: u64,
    },
    /// Less than half a lease target of work is left: it asks for more.
    AskDue {
        worker: usize,
        gen: u64,
        token: u64,
    },
    /// Its first waiting result has waited 3 s: the results go alone.
    Gather {
        worker: usize,
        gen: u64,
        token: u64,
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
    /// Its request held at the server (with the policy: `work_wait`), by number.
    held: Option<u64>,
    /// With the policy: results rendered and not yet handed in, since when; when the
    /// batches held are rendered; the number of its current `AskDue`/`Gather`.
    pending: Vec<(String, u32)>,
    pending_since: Duration,
    busy_until: Duration,
    token: u64,
    /// Its last ask found nothing, and no tiles came since without a wait: it asks only
    /// when all is rendered (`told_idle` in tessera-worker).
    told_idle: bool,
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
        scale: None,
        passes: Vec::new(),
        denoise: false,
    };
    let tiles = plan_tiles(std::slice::from_ref(&info), 0);
    let rec = JobRecord {
        id: format!("j{seq}"),
        name: "s".into(),
        paused: false,
        started_unix: None,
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
            held: None,
            pending: Vec::new(),
            pending_since: Duration::ZERO,
            busy_until: Duration::ZERO,
            token: 0,
            told_idle: false,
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
    // Held requests in the order they were held (`work_wait`): tiles queued wake the
    // first, and a woken one that leased wakes the next. Entries of requests answered
    // since are skipped.
    let mut held: VecDeque<(usize, u64)> = VecDeque::new();
    let mut holds = 0u64;
    let wake_one = |held: &mut VecDeque<(usize, u64)>, workers: &[SimWorker]| {
        while let Some((k, hold)) = held.pop_front() {
            if workers[k].alive && workers[k].held == Some(hold) {
                return Some((k, workers[k].gen, hold));
            }
        }
        None
    };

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
                if let Some((worker, gen, hold)) = wake_one(&mut held, &workers) {
                    push(&mut events, t, Event::Woken { worker, gen, hold });
                }
                report.jobs_arrived += 1;
                push(&mut events, t + Duration::from_secs_f64(rng.exp(1.0 / arrivals_per_s)), Event::Arrives);
            }
            Event::Expire => {
                let s = Instant::now();
                let (requeued, _) = sched.expire(at(t));
                in_sched[EXPIRE] += s.elapsed();
                if requeued > 0 {
                    if let Some((worker, gen, hold)) = wake_one(&mut held, &workers) {
                        push(&mut events, t, Event::Woken { worker, gen, hold });
                    }
                }
                push(&mut events, t + cfg.lease / 4, Event::Expire);
            }
            Event::Joins { worker } => {
                let w = &mut workers[worker];
                let s = Instant::now();
                w.id = sched.new_worker_id();
                let joined = Worker::new(
                    format!("sim{worker}"),
                    w.cores as usize,
                    WorkerSecret::of("sim"),
                    w.id.clone(),
                    at(t),
                    at(t),
                );
                sched.add_worker(w.id.clone(), joined);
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
                w.held = None;
                w.pending.clear();
                w.busy_until = Duration::ZERO;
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
                let holding = !w.batches.is_empty() || !w.pending.is_empty();
                let due = match cfg.policy {
                    None => true,
                    Some(_) => holding && t.saturating_sub(w.last_request) >= beat,
                };
                let held: Vec<_> = if due {
                    w.batches
                        .iter()
                        .flatten()
                        .map(|(j, k, _)| (j, k))
                        .chain(w.pending.iter().map(|(j, k)| (j, k)))
                        .map(|(j, k)| tessera_proto::wire::TileKey { job_id: j.clone(), tile: *k })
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
            // One tile a request (the protocol before batches).
            Event::Finished { worker, gen } | Event::Ask { worker, gen } if cfg.policy.is_none() => {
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
                    report.by_kind[UPLOAD] += batch.len() as u64;
                    let s = Instant::now();
                    let tiles: Vec<(String, u32)> = batch.into_iter().map(|(j, k, _)| (j, k)).collect();
                    hand_in(&mut sched, &w.id, &tiles, at(t), t, &mut arrived, &mut latencies, &mut report);
                    in_sched[RESULTS] += s.elapsed();
                    w.last_request = t;
                    if let Some(since) = w.busy_since.take() {
                        busy += w.cores as f64 * (t - since).as_secs_f64();
                    }
                }
                // Keep the one rendering and two fetched ahead, as tessera-worker did.
                let mut got_any = false;
                while w.batches.len() < 3 {
                    let s = Instant::now();
                    let picks = sched.pick_batch(&w.id, at(t), 0).unwrap_or_default();
                    let batch: Vec<_> = picks.iter().map(|p| lease(&mut sched, p, &w.id, at(t))).collect();
                    in_sched[LEASES] += s.elapsed();
                    report.by_kind[WORK] += 1;
                    w.last_request = t;
                    if batch.is_empty() {
                        break;
                    }
                    got_any = true;
                    w.batches.push(batch);
                }
                if w.batches.is_empty() {
                    push(&mut events, t + IDLE_RETRY, Event::Ask { worker, gen });
                } else if w.busy_since.is_none() && (finished || got_any) {
                    let work: u64 = w.batches[0].iter().map(|b| b.2).sum();
                    w.busy_since = Some(t);
                    let speed = w.cores as f64 * cfg.core_speed;
                    push(
                        &mut events,
                        t + Duration::from_secs_f64(work as f64 / speed),
                        Event::Finished { worker, gen },
                    );
                }
            }
            // Batched leases, as tessera-worker asks for them: a worker renders its batches
            // in turn (`busy_until` is when it runs out), asks for the next 2 s when less
            // than 1 s is left (`AskDue`), and hands its results in with that request; or
            // alone when nothing is left to render, or when the first has waited 3 s.
            // Holding nothing, it asks with a wait: the request is held until tiles are
            // queued (`Woken`) or its wait is up (`WaitUp`).
            Event::Finished { worker, gen }
            | Event::Ask { worker, gen }
            | Event::Woken { worker, gen, .. }
            | Event::WaitUp { worker, gen, .. }
            | Event::AskDue { worker, gen, .. }
            | Event::Gather { worker, gen, .. } => {
                let target = cfg.policy.expect("batched").as_secs_f64();
                let w = &mut workers[worker];
                if w.gen != gen || !w.alive {
                    continue;
                }
                let speed = w.cores as f64 * cfg.core_speed;
                // What this event makes the worker send: results, and whether it asks.
                let mut upload = false;
                let mut ask = false;
                let mut counted = false;
                match ev {
                    Event::Woken { hold, .. } | Event::WaitUp { hold, .. } if w.held != Some(hold) => continue,
                    Event::AskDue { token, .. } | Event::Gather { token, .. } if w.token != token => continue,
                    // The held request looks again (counted when it was sent).
                    Event::Woken { .. } => {
                        ask = true;
                        counted = true;
                    }
                    // Answered idle when its wait is up: it asks anew.
                    Event::WaitUp { .. } | Event::Ask { .. } => {
                        w.held = None;
                        ask = true;
                    }
                    Event::AskDue { .. } => {
                        upload = !w.pending.is_empty();
                        ask = true;
                    }
                    Event::Gather { .. } => upload = !w.pending.is_empty(),
                    Event::Finished { .. } => {
                        let batch = w.batches.remove(0);
                        let work: u64 = batch.iter().map(|b| b.2).sum();
                        lease_lengths.0 += work as f64 / speed;
                        lease_lengths.1 += 1;
                        if w.pending.is_empty() {
                            w.pending_since = t;
                        }
                        w.pending.extend(batch.into_iter().map(|(j, k, _)| (j, k)));
                        if w.batches.is_empty() {
                            // Nothing left to render: the results go now, asking for more.
                            if let Some(since) = w.busy_since.take() {
                                busy += w.cores as f64 * (t - since).as_secs_f64();
                            }
                            upload = true;
                            ask = true;
                        } else {
                            // They wait for the next request, or 3 s.
                            let gather = w.pending_since + (cfg.lease / 3).min(Duration::from_secs(3));
                            push(&mut events, gather.max(t), Event::Gather { worker, gen, token: w.token });
                        }
                    }
                    Event::Beat { .. } | Event::Dies { .. } | Event::Joins { .. } | Event::Arrives | Event::Expire => {
                        unreachable!("handled above")
                    }
                }
                if upload && !w.pending.is_empty() {
                    report.by_kind[UPLOAD] += 1;
                    counted = true;
                    let s = Instant::now();
                    let tiles = std::mem::take(&mut w.pending);
                    hand_in(&mut sched, &w.id, &tiles, at(t), t, &mut arrived, &mut latencies, &mut report);
                    in_sched[RESULTS] += s.elapsed();
                }
                let mut got = false;
                let woken = matches!(ev, Event::Woken { .. });
                if ask {
                    if !counted {
                        report.by_kind[WORK] += 1;
                    }
                    let s = Instant::now();
                    let picks = sched.pick_batch(&w.id, at(t), (target * speed) as u64).unwrap_or_default();
                    let batch: Vec<_> = picks.iter().map(|p| lease(&mut sched, p, &w.id, at(t))).collect();
                    in_sched[LEASES] += s.elapsed();
                    if !batch.is_empty() {
                        got = true;
                        w.held = None;
                        let work: u64 = batch.iter().map(|b| b.2).sum();
                        let start = w.busy_until.max(t);
                        w.busy_until = start + Duration::from_secs_f64(work as f64 / speed);
                        if w.batches.is_empty() {
                            w.busy_since = Some(t);
                        }
                        w.batches.push(batch);
                        push(&mut events, w.busy_until, Event::Finished { worker, gen });
                    }
                    // Told nothing, it asks again only once all is rendered, until tiles
                    // come without a wait (`WorkResponse::Tiles::waited`).
                    if !got {
                        w.told_idle = true;
                    } else if !woken {
                        w.told_idle = false;
                    }
                }
                if upload || ask {
                    w.last_request = t;
                }
                if ask && !w.batches.is_empty() {
                    // The next ask: when 1 s of work is left; after an answer of nothing,
                    // only once all is rendered (the `Finished` above).
                    w.token += 1;
                    if got && !w.told_idle {
                        let due = w.busy_until.saturating_sub(Duration::from_secs_f64(target / 2.0)).max(t);
                        push(&mut events, due, Event::AskDue { worker, gen, token: w.token });
                    }
                    if !w.pending.is_empty() {
                        let gather = w.pending_since + (cfg.lease / 3).min(Duration::from_secs(3));
                        push(&mut events, gather.max(t), Event::Gather { worker, gen, token: w.token });
                    }
                } else if ask && w.batches.is_empty() {
                    // Holding nothing: the request (an upload's too) is held at the
                    // server; a woken one that found nothing is held again.
                    if !woken {
                        holds += 1;
                        w.held = Some(holds);
                        push(&mut events, t + MAX_WORK_WAIT, Event::WaitUp { worker, gen, hold: holds });
                    }
                    held.push_back((worker, w.held.expect("held")));
                }
                if got && woken {
                    // Its lease may have left tiles: the next held request looks.
                    if let Some((worker, gen, hold)) = wake_one(&mut held, &workers) {
                        push(&mut events, t, Event::Woken { worker, gen, hold });
                    }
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
    report.tiles_per_s = report.tiles_in as f64 / span;
    report.result_bytes_per_s = report.result_bytes as f64 / span;
    report.mean_lease_s = if lease_lengths.1 > 0 { lease_lengths.0 / lease_lengths.1 as f64 } else { 0.0 };
    report.scheduler_share = in_sched.map(|d| d.as_secs_f64() / span);
    report.wall_s = wall.elapsed().as_secs_f64();
    report
}

/// Leases a picked tile: (job, tile, its pixel-samples).
fn lease(sched: &mut Scheduler, pick: &super::scheduler::Pick, worker: &str, now: Instant) -> (String, u32, u64) {
    let a = sched.apply_lease(pick, worker, now);
    let work = a.rect.area() as u64 * (a.samples_end - a.samples_start) as u64;
    (a.job_id, a.tile, work)
}

/// A worker's results handed in: each checked and marked done; a job whose images are
/// all in is done (its latency recorded) and leaves the book (as retention would, days
/// later, in a real server).
#[allow(clippy::too_many_arguments)]
fn hand_in(
    sched: &mut Scheduler,
    worker: &str,
    tiles: &[(String, u32)],
    now: Instant,
    t: Duration,
    arrived: &mut HashMap<String, Duration>,
    latencies: &mut Vec<f64>,
    report: &mut SimReport,
) {
    let mut ended = Vec::new();
    for (job, tile) in tiles {
        let len = result_len(sched, job, *tile);
        if let Ok(Completion::Accept(rec)) = sched.check_result(worker, job, *tile, len) {
            report.tiles_in += 1;
            report.result_bytes += len as u64;
            if sched.apply_done(job, *tile, worker, Stored::Log(0), now).is_some() {
                let ends = sched.check_assembled(job, rec.image).unwrap_or(false);
                sched.apply_assembled(job, rec.image, ends, now, 0);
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
    for job in ended {
        sched.remove_job(&job);
    }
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
