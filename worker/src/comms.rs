//! The comms thread: the worker's side of the protocol as a state machine over what it
//! holds (`Holding`: tiles leased, results waiting, its measured speed). It keeps the
//! render loop's queue full (a few tiles, then batches of `LEASE_TARGET`'s work), asks
//! with a wait at the server once nothing is left to render, hands results in by the
//! batch, heartbeats, skips the tiles the server takes back (`Dropped`) and signs off
//! when told to stop. It speaks to the server through a `Link`.

use anyhow::Result;
use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tessera_proto::wire::*;

use crate::client::CallError;
use crate::link::{Link, Uploaded};
use crate::{AHEAD, MAX_HELD};

/// The server hears which tile renders with every call, and by a heartbeat of its own
/// when the tile rendering is not the one it was last told of and nothing went for this
/// long: the dashboard's outline follows the worker within about this long, for at most
/// one request more a second (none while one tile renders on).
pub(crate) const REPORT_AFTER: Duration = Duration::from_secs(1);

/// A tile the render loop is done with, for the comms thread to hand in.
pub(crate) struct Rendered {
    pub tile: TileAssignment,
    pub result: Result<Vec<f32>>,
    pub render_ms: f64,
}

pub(crate) fn tile_key(a: &TileAssignment) -> TileKey {
    TileKey { job_id: a.job_id.clone(), tile: a.tile }
}

/// A tile's work in pixel-samples, as the server counts it.
pub(crate) fn tile_work(a: &TileAssignment) -> u64 {
    u64::from(a.rect.width) * u64::from(a.rect.height) * u64::from(a.samples_end.saturating_sub(a.samples_start))
}

/// Tiles the server took back, and the one the render loop is rendering, under one
/// lock: a tile taken back while it renders is abandoned (`abandon`, which the tracer
/// looks at before each pixel), and one taken back before it begins is not begun.
#[derive(Default)]
pub(crate) struct Dropped {
    state: Mutex<DroppedState>,
    pub abandon: AtomicBool,
}

#[derive(Default)]
struct DroppedState {
    keys: HashSet<TileKey>,
    /// The tile rendering, and since when.
    rendering: Option<(TileKey, Instant)>,
}

impl Dropped {
    fn lock(&self) -> std::sync::MutexGuard<'_, DroppedState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The server took `k` back.
    fn insert(&self, k: TileKey) {
        let mut s = self.lock();
        if s.rendering.as_ref().is_some_and(|(r, _)| *r == k) {
            self.abandon.store(true, Ordering::Relaxed);
        }
        s.keys.insert(k);
    }

    /// Forgets `k`; whether it had been taken back.
    fn remove(&self, k: &TileKey) -> bool {
        self.lock().keys.remove(k)
    }

    /// The render loop begins `k`, unless it was taken back (false).
    pub(crate) fn begin(&self, k: TileKey) -> bool {
        let mut s = self.lock();
        if s.keys.contains(&k) {
            return false;
        }
        s.rendering = Some((k, Instant::now()));
        self.abandon.store(false, Ordering::Relaxed);
        true
    }

    /// The tile the render loop is rendering, and since when.
    pub(crate) fn rendering(&self) -> Option<(TileKey, Instant)> {
        self.lock().rendering.clone()
    }

    pub(crate) fn end(&self) {
        self.lock().rendering = None;
    }
}

/// The worker's side of the protocol, on its own thread.
pub(crate) struct Comms<L: Link> {
    pub link: L,
    /// How often the leases held are extended when nothing else was sent.
    pub beat: Duration,
    /// Tiles the server took back (heartbeat answers, ended jobs), shared with the render
    /// loop so that it skips those still queued.
    pub dropped: Arc<Dropped>,
    /// Set when the worker is to stop (SIGTERM): the comms thread asks for nothing more,
    /// uploads what is rendered and signs off.
    pub stop: Arc<AtomicBool>,
    /// `REPORT_AFTER` (a field, for the tests).
    pub report_after: Duration,
}

/// What the comms thread holds: tiles handed to the render loop, results waiting for
/// their upload, and the worker's measured speed.
#[derive(Default)]
pub(crate) struct Holding {
    /// Every tile leased and not yet handed in (queued, rendering, or rendered and
    /// waiting): what heartbeats name.
    held: Vec<TileKey>,
    /// Pixel-samples of the held tiles not yet rendered.
    unrendered: u64,
    /// Rendered results waiting for the next upload, and when the first arrived.
    pending: Vec<Rendered>,
    pending_since: Option<Instant>,
    /// Pixel-samples a second, a moving average over rendered tiles; `None` until one is.
    speed: Option<f64>,
    /// Whether the last answer to a request for work was a batch of more than one tile:
    /// after a single tile (a job's last ones, or an image with a time limit, whose tiles
    /// the server hands out one at a time) the worker keeps only `AHEAD` queued, as
    /// before it knew its speed.
    batched: bool,
    /// The server had nothing when last asked (and has not since answered tiles without
    /// waiting): ask again only once all held is rendered, with its upload, which may
    /// then wait at the server; not ahead, nor every idle wait meanwhile. On a farm
    /// with idle workers, any tile queued goes to one of them at once, so asks ahead
    /// would be in vain: one request a batch, not three (SCALING.md).
    told_idle: bool,
    /// Jobs whose tiles the server has taken back, each said once in the log (a deleted
    /// job's tiles are dropped by the hundred).
    dropped_jobs: std::collections::HashSet<String>,
    /// The tile the server was last told is rendering.
    reported: Option<TileKey>,
}

impl Holding {
    /// A tile the server took back: one line at debug, and its job's first at info.
    fn note_drop(&mut self, k: &TileKey) {
        tracing::debug!(job = %k.job_id, tile = k.tile, "tile dropped by the server");
        if self.dropped_jobs.insert(k.job_id.clone()) {
            tracing::info!(job = %k.job_id, "the server took this job's tiles back (it ended, or their lease ran out)");
        }
    }

    /// Whether to ask for more: while `AHEAD` tiles or fewer wait beyond the one
    /// rendering; and, once the speed is known and batches come, while less than half a
    /// `LEASE_TARGET` of work is left to render.
    fn wants_work(&self) -> bool {
        if self.held.len() >= MAX_HELD || (self.told_idle && self.unrendered > 0) {
            return false;
        }
        let few = self.held.len().saturating_sub(self.pending.len()) <= AHEAD;
        match self.speed {
            Some(v) if self.batched => (self.unrendered as f64) < v * LEASE_TARGET.as_secs_f64() / 2.0,
            _ => few,
        }
    }

    /// How much to ask for: a `LEASE_TARGET` of work at the measured speed (0, one tile,
    /// until it is measured).
    fn ask_for(&self) -> u64 {
        self.speed.map_or(0, |v| (v * LEASE_TARGET.as_secs_f64()) as u64)
    }

    fn measure(&mut self, work: u64, render_ms: f64) {
        if work == 0 || render_ms <= 0.0 {
            return;
        }
        let v = work as f64 / (render_ms / 1e3);
        self.speed = Some(self.speed.map_or(v, |s| 0.8 * s + 0.2 * v));
    }

    /// Whether the waiting results go now: when nothing else is left to render (so a
    /// job's last tiles are never held back), when the first has waited `wait`, or when
    /// they fill an upload.
    fn upload_due(&self, wait: Duration) -> bool {
        !self.pending.is_empty()
            && (self.unrendered == 0
                || self.pending.len() >= MAX_RESULTS_PER_UPLOAD
                || self.pending_bytes() >= MAX_RESULTS_PIXEL_BYTES / 2
                || self.pending_since.is_some_and(|t| t.elapsed() >= wait))
    }

    fn pending_bytes(&self) -> usize {
        self.pending.iter().map(|r| r.result.as_ref().map_or(0, |px| px.len() * 4)).sum()
    }
}

impl<L: Link> Comms<L> {
    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Keeps the render loop's queue full (`AHEAD` tiles, then batches of about
    /// `LEASE_TARGET`'s work), uploads results in batches (`Holding::upload_due`), and
    /// heartbeats every tile it holds. Ends when the render loop does (after uploading
    /// what it rendered; signing off when stopping), or with the error that ended the
    /// conversation.
    pub(crate) fn run(self, tiles: Sender<TileAssignment>, done: Receiver<Rendered>) -> Result<(), CallError> {
        let mut h = Holding::default();
        let mut last_beat = Instant::now();
        // Results wait at most this long for company: longer than a batch, so that they
        // usually go with the next request for work (one request a batch), and within a
        // lease's third, whose end they would otherwise outlive.
        let gather = (LEASE_TARGET * 3 / 2).min(self.beat);
        loop {
            let mut wait = self.beat;
            while h.wants_work() && !self.stopping() {
                // Results in hand go with the request for more: one request, not two.
                let mut answer = None;
                // Nothing left to render: the request (an upload's, or one of its own)
                // may wait at the server for tiles.
                let mut held_ask = h.unrendered == 0;
                if !h.pending.is_empty() {
                    let want = h.ask_for();
                    answer = self.upload_pending(&mut h, Some(want), held_ask)?;
                    last_beat = Instant::now();
                }
                held_ask &= answer.is_some() || h.held.is_empty();
                let answer = match answer {
                    Some(a) => a,
                    None => self.link.ask(h.ask_for(), held_ask)?,
                };
                let batch = match answer {
                    WorkResponse::Tile(a) => vec![a],
                    WorkResponse::Tiles { tiles, waited } => {
                        // Tiles that were there when asked: asking ahead pays again.
                        h.told_idle &= waited;
                        tiles
                    }
                    // The upload of the last results found nothing: now ask and wait.
                    WorkResponse::Idle { .. } if !held_ask && h.held.is_empty() && !self.stopping() => continue,
                    WorkResponse::Idle { retry_ms } => {
                        h.told_idle = true;
                        wait = wait.min(Duration::from_millis(retry_ms.clamp(10, 5000)));
                        break;
                    }
                };
                h.batched = batch.len() > 1;
                for a in batch {
                    h.held.push(tile_key(&a));
                    h.unrendered += tile_work(&a);
                    // A closed queue is a render loop that has ended (stopping): signing
                    // off hands these tiles back.
                    let _ = tiles.send(a);
                }
            }
            if let Some(t) = h.pending_since {
                wait = wait.min(gather.saturating_sub(t.elapsed()));
            }
            // A tile the server has not been told of is told of (below) once nothing went
            // for `report_after`: wake for it, or, with tiles still to begin, look again
            // within that long.
            match self.dropped.rendering() {
                Some((k, _)) if h.reported.as_ref() != Some(&k) => {
                    wait = wait.min(self.report_after.saturating_sub(last_beat.elapsed()));
                }
                _ if h.unrendered > 0 => wait = wait.min(self.report_after),
                _ => {}
            }
            // Everything rendered by now; `ended` when the render loop has stopped.
            let mut next = done.recv_timeout(wait).map_err(|e| e == RecvTimeoutError::Disconnected);
            let ended = loop {
                match next {
                    Ok(r) => self.rendered(&mut h, r)?,
                    Err(disconnected) => break disconnected,
                }
                next = done.try_recv().map_err(|e| e == TryRecvError::Disconnected);
            };
            if ended || self.stopping() || h.upload_due(gather) {
                self.upload_pending(&mut h, None, false)?;
                // The upload extended every lease held.
                last_beat = Instant::now();
            }
            if ended {
                // The render loop has ended and every result it sent is uploaded.
                if self.stopping() {
                    self.link.sign_off();
                }
                return Ok(());
            }
            let rendering = self.dropped.rendering();
            let unreported = rendering
                .as_ref()
                .is_some_and(|(k, _)| h.reported.as_ref() != Some(k) && last_beat.elapsed() >= self.report_after);
            if last_beat.elapsed() >= self.beat || unreported {
                let now = rendering.map(|(k, _)| k);
                let drop = self.link.heartbeat(&h.held, now.as_ref())?;
                h.reported = now;
                self.taken_back(&mut h, drop);
                last_beat = Instant::now();
            }
        }
    }

    /// Tiles the server took back: a result waiting for its upload is forgotten here; a
    /// tile still queued or rendering, when the render loop hands it back (unrendered,
    /// if it has not begun).
    fn taken_back(&self, h: &mut Holding, keys: Vec<TileKey>) {
        for k in keys {
            if let Some(i) = h.pending.iter().position(|r| tile_key(&r.tile) == k) {
                h.note_drop(&k);
                h.pending.remove(i);
                h.held.retain(|x| *x != k);
            } else if h.held.contains(&k) {
                self.dropped.insert(k);
            }
        }
        if h.pending.is_empty() {
            h.pending_since = None;
        }
    }

    /// A tile the render loop is done with: measured, then kept for the next upload (a
    /// failure is reported at once).
    fn rendered(&self, h: &mut Holding, r: Rendered) -> Result<(), CallError> {
        let k = tile_key(&r.tile);
        h.unrendered = h.unrendered.saturating_sub(tile_work(&r.tile));
        if self.dropped.remove(&k) {
            h.note_drop(&k);
            h.held.retain(|x| *x != k);
            return Ok(());
        }
        match &r.result {
            Ok(_) => {
                h.measure(tile_work(&r.tile), r.render_ms);
                h.pending_since.get_or_insert_with(Instant::now);
                h.pending.push(r);
            }
            Err(e) => {
                h.held.retain(|x| *x != k);
                self.link.report_failure(&r.tile, e)?;
            }
        }
        Ok(())
    }

    /// Uploads the waiting results, asking for `want` more beside them (the answer to that
    /// ask is returned); with `hold`, the answer may wait at the server for tiles (the
    /// worker has nothing else left to render).
    fn upload_pending(
        &self,
        h: &mut Holding,
        want: Option<u64>,
        hold: bool,
    ) -> Result<Option<WorkResponse>, CallError> {
        if h.pending.is_empty() {
            return Ok(None);
        }
        let pending = std::mem::take(&mut h.pending);
        h.pending_since = None;
        let keys: HashSet<TileKey> = pending.iter().map(|r| tile_key(&r.tile)).collect();
        let results =
            pending.into_iter().filter_map(|r| Some((r.tile, encode_pixels(&r.result.ok()?), r.render_ms))).collect();
        let rendering = self.dropped.rendering().map(|(k, _)| k);
        let Uploaded { next, drop, ended_jobs: ended } = self.link.upload(results, want, hold, rendering.as_ref())?;
        h.reported = rendering;
        h.held.retain(|k| !keys.contains(k));
        self.taken_back(h, drop);
        // The rest of a job that ended is not rendered.
        if !ended.is_empty() {
            for k in h.held.iter().filter(|k| ended.contains(&k.job_id)) {
                self.dropped.insert(k.clone());
            }
        }
        Ok(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    fn tile(job: &str, n: u32, side: u32) -> TileAssignment {
        serde_json::from_value(serde_json::json!({
            "job_id": job, "tile": n, "bundle": "b", "scene_path": "s.xml", "camera": 0,
            "rect": { "x": 0, "y": 0, "width": side, "height": side },
            "samples_start": 0, "samples_end": 16,
        }))
        .unwrap()
    }

    /// A server played by the test: answers to asks from a script (idle once it runs
    /// out), every call recorded.
    /// An upload as recorded: its tiles, the work asked beside them, and whether it
    /// asked to wait.
    type Upload = (Vec<u32>, Option<u64>, bool);

    #[derive(Default)]
    struct Scripted {
        answers: Mutex<VecDeque<WorkResponse>>,
        asks: Mutex<Vec<(u64, bool)>>,
        uploads: Mutex<Vec<Upload>>,
        beats: Mutex<Vec<Vec<TileKey>>>,
        /// What each heartbeat said was rendering.
        told_rendering: Mutex<Vec<Option<TileKey>>>,
        take_back: Mutex<Vec<TileKey>>,
        failures: Mutex<Vec<u32>>,
        signed_off: AtomicBool,
    }

    impl Link for Arc<Scripted> {
        fn ask(&self, work: u64, wait: bool) -> Result<WorkResponse, CallError> {
            self.asks.lock().unwrap().push((work, wait));
            Ok(self.answers.lock().unwrap().pop_front().unwrap_or(WorkResponse::Idle { retry_ms: 10 }))
        }
        fn upload(
            &self,
            results: Vec<(TileAssignment, Vec<u8>, f64)>,
            want: Option<u64>,
            hold: bool,
            _rendering: Option<&TileKey>,
        ) -> Result<Uploaded, CallError> {
            self.uploads.lock().unwrap().push((results.iter().map(|r| r.0.tile).collect(), want, hold));
            let next =
                want.map(|_| self.answers.lock().unwrap().pop_front().unwrap_or(WorkResponse::Idle { retry_ms: 10 }));
            Ok(Uploaded { next, ..Default::default() })
        }
        fn heartbeat(&self, held: &[TileKey], rendering: Option<&TileKey>) -> Result<Vec<TileKey>, CallError> {
            self.beats.lock().unwrap().push(held.to_vec());
            self.told_rendering.lock().unwrap().push(rendering.cloned());
            Ok(std::mem::take(&mut *self.take_back.lock().unwrap()))
        }
        fn report_failure(&self, a: &TileAssignment, _: &anyhow::Error) -> Result<(), CallError> {
            self.failures.lock().unwrap().push(a.tile);
            Ok(())
        }
        fn sign_off(&self) {
            self.signed_off.store(true, Ordering::Relaxed);
        }
    }

    fn comms(server: &Arc<Scripted>, stop: &Arc<AtomicBool>) -> Comms<Arc<Scripted>> {
        Comms {
            link: server.clone(),
            beat: Duration::from_secs(60),
            dropped: Arc::default(),
            stop: stop.clone(),
            report_after: Duration::from_secs(600),
        }
    }

    #[test]
    fn one_tile_an_ask_until_the_speed_is_known_then_batches_of_the_lease_target() {
        let mut h = Holding::default();
        assert!(h.wants_work());
        assert_eq!(h.ask_for(), 0, "one tile while the speed is unknown");
        // 10^6 pixel-samples in 100 ms: 10^7 a second.
        h.measure(1_000_000, 100.0);
        assert_eq!(h.ask_for(), (1e7 * LEASE_TARGET.as_secs_f64()) as u64);
        // Batches come: more is asked for only once less than half a target is left.
        h.batched = true;
        h.held = (0..8).map(|t| TileKey { job_id: "j".into(), tile: t }).collect();
        h.unrendered = h.ask_for();
        assert!(!h.wants_work(), "a full batch in hand");
        h.unrendered = h.ask_for() / 2 - 1;
        assert!(h.wants_work(), "less than half a batch left");
        // A single tile for an answer (a job's last ones): back to a few ahead.
        h.batched = false;
        assert!(!h.wants_work(), "eight held is more than {AHEAD} ahead");
    }

    #[test]
    fn told_idle_it_asks_again_only_once_everything_is_rendered() {
        let mut h = Holding { told_idle: true, unrendered: 5, ..Default::default() };
        h.held.push(TileKey { job_id: "j".into(), tile: 0 });
        assert!(!h.wants_work(), "asks ahead would be in vain on an idle farm");
        h.unrendered = 0;
        assert!(h.wants_work());
    }

    #[test]
    fn results_wait_for_company_but_never_past_the_last_tile() {
        let mut h = Holding { unrendered: 100, ..Default::default() };
        assert!(!h.upload_due(Duration::from_secs(3)), "nothing to upload");
        h.pending.push(Rendered { tile: tile("j", 0, 4), result: Ok(vec![0.0; 48]), render_ms: 1.0 });
        h.pending_since = Some(Instant::now());
        assert!(!h.upload_due(Duration::from_secs(3)), "more is rendering: wait for company");
        assert!(h.upload_due(Duration::ZERO), "waited long enough");
        h.unrendered = 0;
        assert!(h.upload_due(Duration::from_secs(3)), "nothing else to render: the last results go at once");
    }

    #[test]
    fn tiles_taken_back_are_skipped_forgotten_or_abandoned() {
        let server = Arc::new(Scripted::default());
        let stop = Arc::new(AtomicBool::new(false));
        let c = comms(&server, &stop);
        let keys: Vec<TileKey> = (0..3).map(|t| TileKey { job_id: "j".into(), tile: t }).collect();
        let mut h = Holding { held: keys.clone(), unrendered: 3 * 16 * 16, ..Default::default() };
        // Tile 0 is rendered and waiting, 1 is rendering, 2 is queued.
        h.pending.push(Rendered { tile: tile("j", 0, 4), result: Ok(vec![0.0; 48]), render_ms: 1.0 });
        assert!(c.dropped.begin(keys[1].clone()));
        c.taken_back(&mut h, keys.clone());
        assert!(h.pending.is_empty() && !h.held.contains(&keys[0]), "a waiting result is forgotten");
        assert!(c.dropped.abandon.load(Ordering::Relaxed), "the tile rendering is abandoned");
        c.dropped.end();
        assert!(!c.dropped.begin(keys[2].clone()), "a queued tile is not begun");
        // The render loop hands both back; they are forgotten, not uploaded.
        for t in [1, 2] {
            c.rendered(&mut h, Rendered { tile: tile("j", t, 4), result: Ok(Vec::new()), render_ms: 0.0 }).unwrap();
        }
        assert!(h.held.is_empty() && h.pending.is_empty(), "{:?}", h.held);
        // A tile the tracer failed on is reported, not uploaded.
        h.held.push(TileKey { job_id: "j".into(), tile: 7 });
        c.rendered(&mut h, Rendered { tile: tile("j", 7, 4), result: Err(anyhow::anyhow!("boom")), render_ms: 1.0 })
            .unwrap();
        assert_eq!(*server.failures.lock().unwrap(), [7]);
        assert!(h.held.is_empty() && h.pending.is_empty());
    }

    /// The conversation end to end: a held ask with nothing in hand, the batch rendered
    /// and handed in with the next ask, and on stop the last results uploaded and the
    /// worker signed off.
    #[test]
    fn a_held_ask_a_batch_handed_in_and_a_sign_off_on_stop() {
        let server = Arc::new(Scripted::default());
        server
            .answers
            .lock()
            .unwrap()
            .push_back(WorkResponse::Tiles { tiles: (0..3).map(|t| tile("j", t, 8)).collect(), waited: true });
        let stop = Arc::new(AtomicBool::new(false));
        let c = comms(&server, &stop);
        let dropped = c.dropped.clone();
        let (tile_tx, tile_rx) = std::sync::mpsc::channel();
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || c.run(tile_tx, done_rx));
        // The render loop: each tile rendered at once; told to stop after the third.
        for n in 0..3 {
            let a: TileAssignment = tile_rx.recv_timeout(Duration::from_secs(10)).expect("a tile");
            assert_eq!(a.tile, n);
            assert!(dropped.begin(tile_key(&a)));
            if n == 2 {
                stop.store(true, Ordering::Relaxed);
            }
            dropped.end();
            done_tx.send(Rendered { tile: a, result: Ok(vec![0.5; 8 * 8 * 3]), render_ms: 10.0 }).unwrap();
        }
        drop(done_tx);
        thread.join().unwrap().unwrap();
        let asks = server.asks.lock().unwrap().clone();
        assert_eq!(asks[0], (0, true), "holding nothing, the first ask waits at the server");
        let uploads = server.uploads.lock().unwrap().clone();
        let handed: Vec<u32> = uploads.iter().flat_map(|u| u.0.clone()).collect();
        assert_eq!(handed, [0, 1, 2], "every result handed in once, in order: {uploads:?}");
        assert!(server.signed_off.load(Ordering::Relaxed), "stopping, it signs off");
        assert!(server.beats.lock().unwrap().is_empty(), "no heartbeat needed within a lease");
    }

    /// A tile the server was not told of is told of once nothing went for
    /// `report_after`, while it renders (the map outlines it), and once only; the next
    /// tile too. Within `report_after` of a call (above), none is sent.
    #[test]
    fn the_tile_rendering_is_told_of_once_nothing_went_for_a_while() {
        let server = Arc::new(Scripted::default());
        server
            .answers
            .lock()
            .unwrap()
            .push_back(WorkResponse::Tiles { tiles: (0..2).map(|t| tile("j", t, 8)).collect(), waited: true });
        let stop = Arc::new(AtomicBool::new(false));
        let c = Comms { report_after: Duration::from_millis(200), ..comms(&server, &stop) };
        let dropped = c.dropped.clone();
        let (tile_tx, tile_rx) = std::sync::mpsc::channel();
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || c.run(tile_tx, done_rx));
        let a: TileAssignment = tile_rx.recv_timeout(Duration::from_secs(10)).expect("a tile");
        assert!(dropped.begin(tile_key(&a)));
        // Still rendering: wait until the server hears of it (within REPORT_AFTER and a
        // margin for a loaded machine).
        let deadline = Instant::now() + Duration::from_secs(30);
        while server.told_rendering.lock().unwrap().is_empty() {
            assert!(Instant::now() < deadline, "the tile rendering was never told of");
            std::thread::sleep(Duration::from_millis(5));
        }
        let told = server.told_rendering.lock().unwrap().clone();
        assert_eq!(told, [Some(tile_key(&a))], "one heartbeat, naming the tile rendering");
        assert_eq!(server.beats.lock().unwrap()[0].len(), 2, "it names every tile held as well");
        // The next tile begins: it is told of in turn, the first's result still waiting.
        dropped.end();
        done_tx.send(Rendered { tile: a.clone(), result: Ok(vec![0.5; 8 * 8 * 3]), render_ms: 1500.0 }).unwrap();
        let b: TileAssignment = tile_rx.recv_timeout(Duration::from_secs(10)).expect("a second tile");
        assert!(dropped.begin(tile_key(&b)));
        while server.told_rendering.lock().unwrap().len() < 2 {
            assert!(Instant::now() < deadline, "the second tile was never told of");
            std::thread::sleep(Duration::from_millis(5));
        }
        stop.store(true, Ordering::Relaxed);
        dropped.end();
        done_tx.send(Rendered { tile: b.clone(), result: Ok(vec![0.5; 8 * 8 * 3]), render_ms: 10.0 }).unwrap();
        drop(done_tx);
        thread.join().unwrap().unwrap();
        let told = server.told_rendering.lock().unwrap().clone();
        assert_eq!(told[..2], [Some(tile_key(&a)), Some(tile_key(&b))], "each told once, in turn: {told:?}");
    }
}
