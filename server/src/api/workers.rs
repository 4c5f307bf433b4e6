//! Worker routes: registration, requests for work (held while nothing is queued),
//! heartbeats, results (one tile or a batch), failures, sign-off, and bundles.

use super::*;
use crate::book::{Book, BookResult};
use crate::error::quoted;

/// A job's bundle, for registered workers (by their secret) and for callers who may see
/// a job that uses it.
#[utoipa::path(get, path = "/api/v1/bundles/{hash}", tag = "workers", security(("worker_secret" = []), ("client" = [])),
    params(("hash" = String, Path, description = "The bundle's SHA-256, lower-case hex", pattern = "^[0-9a-f]{64}$")),
    responses(
        (status = 200, description = "The job's files as a tar archive", content_type = "application/x-tar", body = Vec<u8>,
            headers(("etag" = String, description = "Send back as If-Range to resume"))),
        (status = 206, description = "The byte range asked for (`Range`): a download resumed"),
        (status = 404, description = "No such bundle (or none the caller may fetch)", body = ErrorBody),
        (status = 416, description = "A range outside the bundle"),
    ))]
pub(super) async fn get_bundle(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    PathParams(hash): PathParams<String>,
) -> ApiResult<Response> {
    if !is_sha256_hex(&hash) {
        return Err(ApiError::bad_request("a bundle is named by its SHA-256 in lower-case hex"));
    }
    let caller = st.tokens.caller(&headers).ok();
    let known = caller.is_some();
    let (wanted, secret) = (hash.clone(), crate::credentials::bearer(&headers).map(str::to_string));
    if !st.book.call(move |b| b.may_fetch_bundle(&wanted, secret.as_deref(), caller.as_ref())).await? {
        return Err(match crate::credentials::bearer(&headers) {
            None => ApiError::unauthorized("bundles are served to registered workers and to their jobs' owners"),
            // A client who may not see it is not told it exists.
            Some(_) if known => ApiError::not_found(format!("no bundle `{}`", quoted(&hash))),
            // Neither a worker's secret nor a client token (the metrics token, say).
            Some(_) => ApiError::unauthorized(
                "the token sent is neither a registered worker's secret nor a client token: bundles are served \
                 to registered workers and to their jobs' owners",
            ),
        });
    }
    serve_file(&st.files().blob_path(&hash), &headers, "application/x-tar").await
}

/// Registration: the worker token (unless none is configured); the answer carries the
/// worker's id and the secret its later calls present.
#[utoipa::path(post, path = "/api/v1/workers", tag = "workers", security(("worker_token" = [])),
    request_body = RegisterRequest,
    responses(
        (status = 200, description = "The worker's id, its secret and the lease length", body = RegisterResponse),
        (status = 409, description = "A worker of another release: its `protocol` is not the server's", body = ErrorBody),
    ))]
pub(super) async fn register_worker(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    peer: Option<Extension<ConnectInfo<SocketAddr>>>,
    JsonBody(req): JsonBody<RegisterRequest>,
) -> ApiResult<Json<RegisterResponse>> {
    if req.protocol != PROTOCOL {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "protocol",
            if req.protocol == 0 {
                // `protocol` left out (serde's default): a hand-written client, or a worker
                // from before the field.
                format!(
                    "the registration names no `protocol`: this server speaks protocol {PROTOCOL}; send \
                     `\"protocol\": {PROTOCOL}`, or run the tessera-worker of the server's release"
                )
            } else {
                format!(
                    "this worker speaks protocol {}, this server {PROTOCOL}: run the tessera-worker of the server's \
                     release",
                    req.protocol
                )
            },
        )
        .with_details(json!({ "worker": req.protocol, "server": PROTOCOL })));
    }
    let hostname: String = req.hostname.chars().filter(|c| !c.is_control()).take(255).collect();
    let local = st.tokens.is_pool(&headers);
    let peer = peer.map(|Extension(ConnectInfo(a))| a.ip().to_canonical());
    let (host, threads) = (hostname.clone(), req.threads);
    let (id, secret, lease) = st.book.call(move |b| b.register(hostname, req.threads, local, peer)).await??;
    tracing::info!(worker = %id, host = %host, threads, "worker registered");
    Ok(Json(RegisterResponse { worker_id: id, secret, lease_ms: lease.as_millis() as u64 }))
}

/// A worker leaving (SIGTERM): its tiles go back to the queue at once. 204.
#[utoipa::path(delete, path = "/api/v1/workers/{wid}", tag = "workers", security(("worker_secret" = [])), params(("wid" = String, Path, description = "The worker's id from registration")),
    responses((status = 204, description = "Signed off: its tiles are queued again")))]
pub(super) async fn sign_off(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
) -> ApiResult<StatusCode> {
    // The book tells its departure (`BookEvent::WorkerGone`: logged and counted).
    st.book.call(move |b| b.sign_off(&wid)).await??;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/work", tag = "workers", security(("worker_secret" = [])), params(("wid" = String, Path, description = "The worker's id from registration")),
    request_body(content = Option<WorkRequest>, description = "How much work the worker wants; an empty body asks for one tile"),
    responses((status = 200, description = "A tile (`tile`, to an empty request) or a batch of tiles (`tiles`) to render, or how long to wait before asking again", body = WorkResponse)))]
pub(super) async fn request_work(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    RawBody(body): RawBody,
) -> ApiResult<Json<WorkResponse>> {
    // No body (or JSON null) asks for one tile, as workers did before batches.
    let asked = if body.is_empty() {
        None
    } else {
        serde_json::from_slice::<Option<WorkRequest>>(&body)
            .map_err(|e| ApiError::bad_request(format!("the request for work is not a WorkRequest: {e}")))?
    };
    let work = asked.as_ref().map(|r| r.work);
    let wait = std::time::Duration::from_millis(asked.as_ref().map_or(0, |r| r.wait_ms));
    Ok(Json(lease_or_wait(&st, &wid, work, wait).await?))
}

/// Leases tiles for a worker; when there are none and it may wait (`wait`, at most
/// `MAX_WORK_WAIT`), holds the request until tiles are queued, its wait is up or the
/// server stops (`work_wait`). `work`: None asks for one tile, else a batch.
pub(super) async fn lease_or_wait(
    st: &Arc<AppState>,
    wid: &str,
    work: Option<u64>,
    wait: std::time::Duration,
) -> ApiResult<WorkResponse> {
    let wait = wait.min(MAX_WORK_WAIT);
    let deadline = tokio::time::Instant::now() + wait;
    let waits = st.book.waits();
    // Held only while a place is free; else answered at once, as without a wait.
    let place = if wait.is_zero() { None } else { waits.park() };
    let mut woken = false;
    loop {
        // Registered before looking, so that tiles queued meanwhile wake it.
        let ready = waits.ready().notified();
        tokio::pin!(ready);
        ready.as_mut().enable();
        let wid2 = wid.to_string();
        let leased = st.book.call(move |b| Leased::look(b, &wid2, work)).await??;
        let idle = leased.tiles.is_empty();
        if woken && (!idle || !leased.active) {
            // There may be more for the next waiter (or this one, drained or disabled
            // since it parked, may take none: the wake-up is another's).
            waits.pass_on();
        }
        // A drained or disabled worker is never held: a wake-up it took would be lost
        // to the workers that may render (a new job waited out their whole hold).
        if !idle || place.is_none() || waits.stopping() || !leased.active {
            return Ok(leased.answer(work.is_some(), woken));
        }
        tokio::select! {
            _ = &mut ready => woken = true,
            _ = tokio::time::sleep_until(deadline) => {
                // The wait is up: ask again at once (the wait is what spaces the asks).
                return Ok(WorkResponse::Idle { retry_ms: 0 });
            }
        }
    }
}

/// One look at the queue for a worker, on the book's thread.
pub(super) struct Leased {
    tiles: Vec<TileAssignment>,
    /// Nothing to hand out only because an adaptive round is ending.
    round_ending: bool,
    idle_retry: std::time::Duration,
    /// The worker may be given tiles (an admin has not drained or disabled it).
    active: bool,
}

impl Leased {
    fn look(b: &Book, wid: &str, work: Option<u64>) -> BookResult<Leased> {
        let tiles = b.lease_batch(wid, work.unwrap_or(0))?;
        // A held request also waits out an adaptive round's end: its next round's
        // tiles are queued (and wake it) as soon as its last tile is in.
        let round_ending = tiles.is_empty() && b.round_ending();
        Ok(Leased { tiles, round_ending, idle_retry: b.idle_retry(), active: b.worker_is_active(wid) })
    }

    fn answer(self, batched: bool, waited: bool) -> WorkResponse {
        work_answer(self.tiles, batched, self.round_ending, waited, self.idle_retry)
    }
}

/// Leased tiles as the answer to a request for work: one tile (to an empty request), a
/// batch, or when to ask again.
pub(super) fn work_answer(
    mut tiles: Vec<TileAssignment>,
    batched: bool,
    round_ending: bool,
    waited: bool,
    idle_retry: std::time::Duration,
) -> WorkResponse {
    match tiles.len() {
        // A round of an adaptive image ends when its tiles in flight are in, and the
        // next is planned at once: ask again soon, so the barrier costs little.
        0 if round_ending => WorkResponse::Idle { retry_ms: 20 },
        0 => WorkResponse::Idle { retry_ms: idle_retry.as_millis() as u64 },
        _ if batched => WorkResponse::Tiles { tiles, waited },
        _ => WorkResponse::Tile(tiles.pop().expect("one tile")),
    }
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/heartbeat", tag = "workers", security(("worker_secret" = [])), params(("wid" = String, Path, description = "The worker's id from registration")),
    request_body = HeartbeatRequest,
    responses((status = 200, description = "The tiles to stop rendering (their jobs ended or were cancelled)", body = HeartbeatResponse)))]
pub(super) async fn heartbeat(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    JsonBody(req): JsonBody<HeartbeatRequest>,
) -> ApiResult<Json<HeartbeatResponse>> {
    Ok(Json(HeartbeatResponse {
        drop: st.book.call(move |b| b.heartbeat(&wid, &req.tiles, req.rendering.as_ref())).await??,
    }))
}

/// The answer to a tile handed in.
#[derive(serde::Serialize, utoipa::ToSchema)]
pub(super) struct TileAccepted {
    accepted: bool,
    /// The tile was already done (an earlier holder's result was kept).
    duplicate: bool,
}

/// The answer to a tile failure.
#[derive(serde::Serialize, utoipa::ToSchema)]
pub(super) struct FailureAnswer {
    /// The job failed with this report (the tile failed on too many workers).
    job_failed: bool,
}

#[utoipa::path(put, path = "/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}", tag = "workers", security(("worker_secret" = [])),
    params(("wid" = String, Path, description = "The worker's id from registration"), ("job" = String, Path, description = "The job's id"), ("tile" = u32, Path, description = "The tile's index in its job"), ("x-tessera-render-ms" = Option<f64>, Header, description = "How long the worker took, for the histogram")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The tile's RGB pixels as little-endian f32, row by row"),
    responses(
        (status = 200, description = "Kept (or a duplicate of a tile already done)", body = TileAccepted),
        (status = 404, description = "No such job or tile", body = ErrorBody),
        (status = 409, description = "Not this worker's tile, or the job has ended", body = ErrorBody),
        (status = 422, description = "The wrong number of pixels, or values that are not finite and non-negative", body = ErrorBody),
    ))]
pub(super) async fn upload_tile(
    State(st): State<Arc<AppState>>,
    PathParams((wid, job, tile)): PathParams<(String, String, u32)>,
    headers: HeaderMap,
    RawBody(body): RawBody,
) -> ApiResult<Json<TileAccepted>> {
    let render = headers
        .get(RENDER_MS_HEADER)
        .and_then(|v| v.to_str().ok()?.parse::<f64>().ok())
        .and_then(|ms| std::time::Duration::try_from_secs_f64(ms / 1e3).ok());
    let outcome = st
        .book
        .call(move |b| {
            let result = TileResult { job: &job, tile, bytes: &body, render };
            b.complete_tiles(&wid, &[result]).pop().expect("one outcome for one result")
        })
        .await??;
    Ok(Json(TileAccepted { accepted: true, duplicate: outcome == TileOutcome::Duplicate }))
}

/// What a batch upload may ask for beside its results.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub(super) struct ResultsQuery {
    /// Pixel-samples of work wanted next (as `WorkRequest::work`): the answer's `next`.
    work: Option<u64>,
    /// With `work`: when there is none, hold the answer up to this many milliseconds
    /// until tiles are queued (as `WorkRequest::wait_ms`; the results are in before).
    wait_ms: Option<u64>,
    /// The job of the tile the worker is rendering now (with `rendering_tile`).
    rendering_job: Option<String>,
    /// The tile the worker is rendering now, of `rendering_job`.
    rendering_tile: Option<u32>,
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/results", tag = "workers", security(("worker_secret" = [])),
    params(("wid" = String, Path, description = "The worker's id from registration"), ResultsQuery),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "Tile results one after another (`wire::encode_results`): for each, four little-endian u32 — the job id's length, the tile, the pixels' length, the render time in µs — then the job id and the tile's RGB pixels as little-endian f32, row by row"),
    responses(
        (status = 200, description = "One outcome per result, in order: each as a single tile's upload would have been answered; with `work`, the next batch. The upload extends every lease the worker holds, as a heartbeat would", body = ResultsResponse),
        (status = 400, description = "The body is not a sequence of result records", body = ErrorBody),
    ))]
pub(super) async fn upload_results(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    QueryParams(q): QueryParams<ResultsQuery>,
    RawBody(body): RawBody,
) -> ApiResult<Json<ResultsResponse>> {
    let (wid2, work) = (wid.clone(), q.work);
    let rendering = q.rendering_job.zip(q.rendering_tile).map(|(job_id, tile)| TileKey { job_id, tile });
    let taken = st.book.call(move |b| TakenResults::take(b, &wid2, &body, work, rendering.as_ref())).await??;
    let results = taken.keys.into_iter().zip(taken.outcomes).map(|(key, o)| result_outcome(key, o)).collect();
    // The results are stored and their images assembling: now the answer may wait.
    let next = match (taken.next, q.wait_ms) {
        // A failure costs the worker a request, not its results' outcomes.
        (Some(WorkResponse::Idle { .. }), Some(ms)) if ms > 0 => {
            match lease_or_wait(&st, &wid, q.work, std::time::Duration::from_millis(ms)).await {
                Ok(next) => Some(next),
                Err(e) => {
                    tracing::warn!(worker = %wid, "no batch beside the results: {}", e.message);
                    None
                }
            }
        }
        (next, _) => next,
    };
    Ok(Json(ResultsResponse { results, next, drop: taken.drop }))
}

/// A batch of results handed in, on the book's thread: each result's job and tile with
/// its outcome, the next batch when asked for, and the tiles to drop.
struct TakenResults {
    keys: Vec<(String, u32)>,
    outcomes: Vec<BookResult<TileOutcome>>,
    next: Option<WorkResponse>,
    drop: Vec<TileKey>,
}

impl TakenResults {
    fn take(
        b: &Book,
        wid: &str,
        body: &[u8],
        work: Option<u64>,
        rendering: Option<&TileKey>,
    ) -> ApiResult<TakenResults> {
        let records = decode_results(body).map_err(|e| ApiError::bad_request(format!("a batch of results: {e}")))?;
        let results: Vec<TileResult> = records
            .iter()
            .map(|r| TileResult {
                job: r.job_id,
                tile: r.tile,
                bytes: r.pixels,
                render: Some(std::time::Duration::from_micros(r.render_us.into())),
            })
            .collect();
        let outcomes = b.complete_tiles(wid, &results);
        let drop = b.heartbeat_all(wid, rendering)?;
        // The results are in whatever the lease does: a failure here only costs the
        // worker a request of its own for work.
        let next = match work.map(|w| Leased::look(b, wid, Some(w))) {
            None => None,
            Some(Ok(leased)) => Some(leased.answer(true, false)),
            Some(Err(e)) => {
                tracing::warn!(worker = %wid, "no batch beside the results: {e}");
                None
            }
        };
        let keys = records.iter().map(|r| (r.job_id.to_string(), r.tile)).collect();
        Ok(TakenResults { keys, outcomes, next, drop })
    }
}

/// One result's outcome as a single tile's upload would have had it.
fn result_outcome((job, tile): (String, u32), outcome: BookResult<TileOutcome>) -> ResultOutcome {
    let mut answer = ResultOutcome { job_id: job, tile, status: 200, duplicate: false, code: None, message: None };
    match outcome {
        Ok(TileOutcome::Duplicate) => answer.duplicate = true,
        Ok(TileOutcome::Stored { .. }) => {}
        Err(e) => {
            let e = ApiError::from(e);
            (answer.status, answer.code, answer.message) = (e.status.as_u16(), Some(e.code.into()), Some(e.message));
        }
    }
    answer
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}/failure", tag = "workers", security(("worker_secret" = [])),
    params(("wid" = String, Path, description = "The worker's id from registration"), ("job" = String, Path, description = "The job's id"), ("tile" = u32, Path, description = "The tile's index in its job")), request_body = TileFailure,
    responses(
        (status = 200, description = "Recorded; whether the job failed with it", body = FailureAnswer),
        (status = 404, description = "No such job or tile", body = ErrorBody),
        (status = 409, description = "Not this worker's tile, or the job has ended", body = ErrorBody),
    ))]
pub(super) async fn report_failure(
    State(st): State<Arc<AppState>>,
    PathParams((wid, job, tile)): PathParams<(String, String, u32)>,
    JsonBody(f): JsonBody<TileFailure>,
) -> ApiResult<Json<FailureAnswer>> {
    tracing::warn!(worker = %wid, job = %job, tile, "tile failed: {:.1000}", f.error);
    // The worker's words are kept on the image (20 at most): a line's worth of each.
    let error: String = f.error.chars().take(1000).collect();
    let failed = st.book.call(move |b| b.fail_tile(&wid, &job, tile, &error)).await??;
    Ok(Json(FailureAnswer { job_failed: failed }))
}
