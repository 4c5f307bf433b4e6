//! The worker's calls to its server, each retried as a worker must: asking for work
//! (held at the server when nothing is left to render), uploading results in batches,
//! heartbeats, failures and the sign-off. `Link` is what the comms thread needs of a
//! server; `HttpLink` speaks the protocol (`tessera_proto::wire`) over HTTP, and the
//! comms thread's tests give it a scripted one.

use anyhow::anyhow;
use std::collections::HashSet;
use std::sync::mpsc::RecvTimeoutError;

use tessera_client::Backoff;
use tessera_proto::wire::*;

use crate::client::{answer, json, CallError, Client};
use crate::{exit_if_orphaned, stopping, STOP_POLL};

/// What the comms thread needs of a server.
pub(crate) trait Link {
    /// One request for work of `work` pixel-samples (0: one tile); with `wait`, the
    /// server may hold it until tiles are queued.
    fn ask(&self, work: u64, wait: bool) -> Result<WorkResponse, CallError>;
    /// Hands results in (tile, pixels, render ms); with `want`, the last upload asks for
    /// that much work (held at the server with `hold`). `rendering`: the tile being
    /// rendered now, for the server's tile map.
    fn upload(
        &self,
        results: Vec<(TileAssignment, Vec<u8>, f64)>,
        want: Option<u64>,
        hold: bool,
        rendering: Option<&TileKey>,
    ) -> Result<Uploaded, CallError>;
    /// Extends the leases of the tiles held, saying which one is rendering now; the ones
    /// the server took back.
    fn heartbeat(&self, held: &[TileKey], rendering: Option<&TileKey>) -> Result<Vec<TileKey>, CallError>;
    /// A tile failed here (the tracer's error), so it goes to another worker.
    fn report_failure(&self, a: &TileAssignment, e: &anyhow::Error) -> Result<(), CallError>;
    /// The worker leaves: what it holds goes back to the queue at once.
    fn sign_off(&self);
}

/// What an upload came back with.
#[derive(Debug, Default)]
pub(crate) struct Uploaded {
    /// The answer to the work asked for beside the results.
    pub next: Option<WorkResponse>,
    /// Tiles the server took back.
    pub drop: Vec<TileKey>,
    /// Jobs whose results the server refused because they ended or went.
    pub ended_jobs: HashSet<String>,
}

/// A server over HTTP.
pub(crate) struct HttpLink {
    pub client: Client,
    pub worker: String,
    pub parent: Option<u32>,
}

impl HttpLink {
    /// Makes a call, retrying with backoff while the server cannot be reached (or
    /// answers 5xx), so that a server away for a while finds its workers, their ids and
    /// their finished tiles still there when it is back. Refusals and "unregistered"
    /// come back at once.
    fn retrying<T>(&self, what: &str, mut call: impl FnMut() -> Result<T, CallError>) -> Result<T, CallError> {
        let mut backoff = Backoff::new();
        let mut failures = 0u32;
        loop {
            match call() {
                // Told to stop, with the server away: what it could not take is lost
                // either way (its leases run out), and waiting would outlast the grace
                // period the signal came with.
                Err(CallError::Other(e)) if stopping() => {
                    tracing::warn!(worker = %self.worker, "{what}: {e:#}; stopping without it");
                    return Err(CallError::Other(e));
                }
                Err(CallError::Other(e)) => {
                    exit_if_orphaned(self.parent);
                    self.client.fail_over();
                    failures += 1;
                    if failures == 1 || failures.is_power_of_two() {
                        tracing::warn!(worker = %self.worker, "{what}: {e:#}; retrying ({failures} tries so far)");
                    }
                    std::thread::sleep(backoff.next_wait());
                }
                other => return other,
            }
        }
    }

    /// Runs a call the server may hold (a long poll) on a thread of its own, so that a
    /// signal meanwhile is seen at once: `None` then (the call is left to end on its own
    /// or with the process).
    fn held_call<T: Send + 'static>(
        &self,
        call: impl FnOnce() -> Result<T, CallError> + Send + 'static,
    ) -> Option<Result<T, CallError>> {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(call());
        });
        loop {
            match rx.recv_timeout(STOP_POLL) {
                Ok(r) => return Some(r),
                Err(RecvTimeoutError::Timeout) if stopping() => return None,
                Err(RecvTimeoutError::Timeout) => exit_if_orphaned(self.parent),
                Err(RecvTimeoutError::Disconnected) => {
                    return Some(Err(CallError::Other(anyhow!("the call's thread ended"))))
                }
            }
        }
    }
}

impl Link for HttpLink {
    /// One request for work of `work` pixel-samples (0: one tile). With `wait`, the
    /// server holds it until tiles are queued (up to `MAX_WORK_WAIT`): a worker that holds
    /// nothing asks that way. The held call runs on a thread of its own, so that a
    /// signal meanwhile stops the worker at once (signing off then, the server leases
    /// nothing more to it).
    fn ask(&self, work: u64, wait: bool) -> Result<WorkResponse, CallError> {
        exit_if_orphaned(self.parent);
        let path = format!("/workers/{}/work", self.worker);
        let wait_ms = if wait { MAX_WORK_WAIT.as_millis() as u64 } else { 0 };
        let req = WorkRequest { work, wait_ms };
        if !wait {
            return self.retrying("asking for work", || json::<WorkResponse>(self.client.post(&path).send_json(&req)));
        }
        self.retrying("asking for work", || {
            let (client, path, req) = (self.client.clone(), path.clone(), req.clone());
            // Stopped meanwhile: nothing was asked for, as far as this worker knows (its
            // sign-off hands back anything the server leased it after all).
            self.held_call(move || json::<WorkResponse>(client.post(&path).send_json(&req)))
                .unwrap_or(Ok(WorkResponse::Idle { retry_ms: 0 }))
        })
    }

    /// Tells the server this worker is leaving: the tiles it still holds go back to the
    /// queue at once instead of when their lease runs out. Best effort: a server that
    /// does not answer lets the leases run out.
    fn sign_off(&self) {
        if let Err(e) = answer(self.client.delete(&format!("/workers/{}", self.worker)).call()) {
            let msg = match e {
                CallError::Other(e) => format!("{e:#}"),
                CallError::Refused { message, .. } => message,
                CallError::Unregistered | CallError::Stopped => return,
            };
            tracing::warn!(worker = %self.worker, "cannot sign off: {msg}");
        }
    }

    /// Extends the leases of the tiles held; returns those the server took back.
    fn heartbeat(&self, held: &[TileKey], rendering: Option<&TileKey>) -> Result<Vec<TileKey>, CallError> {
        if held.is_empty() {
            return Ok(Vec::new());
        }
        let path = format!("/workers/{}/heartbeat", self.worker);
        let req = HeartbeatRequest { tiles: held.to_vec(), rendering: rendering.cloned() };
        let h: HeartbeatResponse = self.retrying("heartbeat", || json(self.client.post(&path).send_json(&req)))?;
        Ok(h.drop)
    }

    /// Tells the server a tile failed here (the tracer's error), so it goes to another worker.
    fn report_failure(&self, a: &TileAssignment, e: &anyhow::Error) -> Result<(), CallError> {
        tracing::error!(job = %a.job_id, tile = a.tile, "tile failed: {e:#}");
        let path = format!("/workers/{}/jobs/{}/tiles/{}/failure", self.worker, a.job_id, a.tile);
        let f = TileFailure { error: format!("{e:#}") };
        match self.retrying("reporting a failure", || answer(self.client.post(&path).send_json(&f))) {
            Ok(_) | Err(CallError::Refused { .. }) => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// Uploads rendered results in as few batches as fit (`MAX_RESULTS_PER_UPLOAD`,
    /// `MAX_RESULTS_PIXEL_BYTES`). Results the server refuses for good are logged and
    /// forgotten; those it failed to store (5xx) go again, with the backoff of a server
    /// that cannot be reached.
    /// With `want`, the last upload asks for that much work, and its answer comes back.
    /// Tiles of jobs that ended or went (404, 409 `job_ended`) are dropped: the rest of
    /// such a job's batch is not rendered.
    fn upload(
        &self,
        results: Vec<(TileAssignment, Vec<u8>, f64)>,
        want: Option<u64>,
        hold: bool,
        rendering: Option<&TileKey>,
    ) -> Result<Uploaded, CallError> {
        let mut next = None;
        let mut drop = Vec::new();
        let mut ended = HashSet::new();
        let mut rest = results.as_slice();
        while !rest.is_empty() {
            let (mut n, mut bytes) = (0, 0);
            while n < rest.len()
                && n < MAX_RESULTS_PER_UPLOAD
                && (n == 0 || bytes + rest[n].1.len() <= MAX_RESULTS_PIXEL_BYTES)
            {
                bytes += rest[n].1.len();
                n += 1;
            }
            let (batch, after) = rest.split_at(n);
            rest = after;
            let mut path = format!("/workers/{}/results", self.worker);
            let held = hold && rest.is_empty() && want.is_some();
            if let (true, Some(w)) = (rest.is_empty(), want) {
                path.push_str(&format!("?work={w}"));
                if held {
                    path.push_str(&format!("&wait_ms={}", MAX_WORK_WAIT.as_millis()));
                }
            }
            let mut left: Vec<&(TileAssignment, Vec<u8>, f64)> = batch.iter().collect();
            self.retrying("uploading results", || {
                let records: Vec<ResultRecord> = left
                    .iter()
                    .map(|(a, px, ms)| ResultRecord {
                        job_id: &a.job_id,
                        tile: a.tile,
                        render_us: (ms * 1e3).clamp(0.0, u32::MAX as f64) as u32,
                        pixels: px,
                    })
                    .collect();
                let body = encode_results(&records);
                let send = {
                    let (client, path) = (self.client.clone(), path.clone());
                    let rendering = rendering.cloned();
                    move || -> Result<ResultsResponse, CallError> {
                        let mut call = client.post(&path).header("Content-Type", "application/octet-stream");
                        if let Some(k) = &rendering {
                            call = call.query("rendering_job", &k.job_id).query("rendering_tile", k.tile.to_string());
                        }
                        json(call.send(&body[..]))
                    }
                };
                let answer = if held {
                    // Stopped while the answer waits for work: the results are in (the
                    // server stores them before it waits), or, if the sign-off comes
                    // first, their tiles are handed back with it and rendered again.
                    match self.held_call(send) {
                        Some(a) => a?,
                        None => {
                            self.sign_off();
                            return Err(CallError::Stopped);
                        }
                    }
                } else {
                    send()?
                };
                if answer.results.len() != left.len() {
                    return Err(CallError::Other(anyhow!(
                        "the server answered {} outcomes for {} results",
                        answer.results.len(),
                        left.len()
                    )));
                }
                let mut again = Vec::new();
                // Refusals by job: a line each, not one a tile (a cancelled job's whole batch).
                let mut refused: Vec<(&str, u16, &str, usize)> = Vec::new();
                for (r, o) in left.iter().zip(&answer.results) {
                    match o.status {
                        200..=299 => {}
                        500.. => again.push(*r),
                        // The server finished the image without it (a time limit): expected.
                        409 if o.code.as_deref() == Some("tile_not_wanted") => {
                            tracing::debug!(job = %o.job_id, tile = o.tile, "result not wanted");
                        }
                        status => {
                            tracing::debug!(job = %o.job_id, tile = o.tile, status, "result refused");
                            let message = o.message.as_deref().unwrap_or("");
                            match refused.iter_mut().find(|(j, s, ..)| *j == o.job_id && *s == status) {
                                Some(entry) => entry.3 += 1,
                                None => refused.push((&o.job_id, status, message, 1)),
                            }
                            if status == 404 || o.code.as_deref() == Some("job_ended") {
                                ended.insert(o.job_id.clone());
                            }
                        }
                    }
                }
                for (job, status, message, n) in refused {
                    tracing::warn!(job = %job, status, results = n, "results refused: {message}");
                }
                drop.extend(answer.drop);
                if again.is_empty() {
                    next = answer.next;
                    return Ok(());
                }
                let n = again.len();
                left = again;
                Err(CallError::Other(anyhow!("the server could not store {n} results")))
            })?;
        }
        Ok(Uploaded { next, drop, ended_jobs: ended })
    }
}
