//! The HTTP API under /api/v1: jobs for users, work and results for workers, bundles for
//! both. Handlers extract, call the job book (or read a file), and map the result; the
//! book's refusals map to statuses in one place (`impl From<BookError> for ApiError`).
//! Who may call which route is decided before the handler, by `auth`'s layers: job
//! routes take the caller they make, worker routes need that worker's secret.

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::from_fn_with_state;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Extension, Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};
use std::sync::Arc;

use tessera_common::rest::{JobPage, JobState, JobView, SubmitAnswer, WorkerView};
use tessera_common::wire::*;

use crate::auth::{self, Caller};
use crate::book::{BookError, Refusal, Removal, Submission, TileOutcome};
use crate::error::{method_not_allowed, ApiError, JsonBody, MultipartBody, PathParams, QueryParams, RawBody};
use crate::files::is_sha256_hex;
use crate::tiles::{check_caps, plan_tiles, MAX_TILE_BYTES};
use crate::upload::{choose_scene, clean_path, validate, Upload};
use crate::AppState;

type ApiResult<T> = Result<T, ApiError>;

/// The largest JSON body a worker sends (a registration, a heartbeat listing the tiles
/// it holds, a failure report); the upload limit is for uploads only.
const MAX_JSON_BYTES: usize = 1 << 20;

/// Request ids: a counter, unique within the server's run (`x-request-id`, also on the
/// answer and on every log line of the request).
#[derive(Clone, Default)]
struct RequestIds(Arc<std::sync::atomic::AtomicU64>);

impl tower_http::request_id::MakeRequestId for RequestIds {
    fn make_request_id<B>(&mut self, _: &axum::http::Request<B>) -> Option<tower_http::request_id::RequestId> {
        let n = self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        axum::http::HeaderValue::from_str(&format!("r{n}")).ok().map(tower_http::request_id::RequestId::new)
    }
}

/// The request log: one line per answer with method, path, status, latency and request
/// id. Errors (5xx) at `error`, refusals (4xx) at `warn`, the rest at `debug` (workers
/// and pollers make thousands a second: `RUST_LOG=tower_http=debug` shows them).
pub fn with_request_log(app: Router) -> Router {
    use tower_http::request_id::{PropagateRequestIdLayer, SetRequestIdLayer};
    let header = axum::http::HeaderName::from_static("x-request-id");
    let trace = tower_http::trace::TraceLayer::new_for_http()
        .make_span_with(|req: &axum::http::Request<axum::body::Body>| {
            let id = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("-");
            tracing::info_span!("request", id = %id, method = %req.method(), path = %req.uri().path())
        })
        .on_response(
            |res: &axum::http::Response<axum::body::Body>, latency: std::time::Duration, _: &tracing::Span| {
                let (status, ms) = (res.status().as_u16(), latency.as_secs_f64() * 1e3);
                if res.status().is_server_error() {
                    tracing::error!(status, latency_ms = ms, "answered");
                } else if res.status().is_client_error() {
                    tracing::warn!(status, latency_ms = ms, "answered");
                } else {
                    tracing::debug!(status, latency_ms = ms, "answered");
                }
            },
        );
    // The last layer runs first: the id is set, the request traced, the id copied onto
    // the answer.
    app.layer(PropagateRequestIdLayer::new(header.clone()))
        .layer(trace)
        .layer(SetRequestIdLayer::new(header, RequestIds::default()))
}

/// Every route of the API, in one place.
pub fn router(state: Arc<AppState>) -> Router {
    let limit = state.limits.max_upload_bytes;
    // Job routes: the caller (by client or admin token) is known before the handler.
    let jobs = Router::new()
        .route("/api/v1/jobs", post(submit_job).get(list_jobs))
        .route("/api/v1/jobs/{id}", get(get_job).delete(delete_job))
        .route("/api/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/api/v1/jobs/{id}/images/{file}", get(get_image))
        .route_layer(from_fn_with_state(state.clone(), auth::require_client));
    let admin = Router::new()
        .route("/api/v1/workers", get(list_workers))
        .route("/metrics", get(metrics))
        .route_layer(from_fn_with_state(state.clone(), auth::require_admin));
    // Worker routes after registration: the bearer is that worker's own secret.
    let worker = Router::new()
        .route("/api/v1/workers/{wid}", axum::routing::delete(sign_off))
        .route("/api/v1/workers/{wid}/work", post(request_work))
        .route("/api/v1/workers/{wid}/heartbeat", post(heartbeat).layer(DefaultBodyLimit::max(MAX_JSON_BYTES)))
        // A tile body is refused past the largest tile before it is read whole.
        .route(
            "/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}",
            put(upload_tile).layer(DefaultBodyLimit::max(MAX_TILE_BYTES)),
        )
        .route(
            "/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}/failure",
            post(report_failure).layer(DefaultBodyLimit::max(MAX_JSON_BYTES)),
        )
        .route_layer(from_fn_with_state(state.clone(), auth::require_worker));
    Router::new()
        .route("/", get(dashboard))
        .route("/api/v1/health", get(health))
        // Registration checks the worker token itself; bundles go to workers and owners.
        .route("/api/v1/workers", post(register_worker).layer(DefaultBodyLimit::max(MAX_JSON_BYTES)))
        .route("/api/v1/bundles/{hash}", get(get_bundle))
        .merge(jobs)
        .merge(admin)
        .merge(worker)
        .fallback(|| async { ApiError::not_found("no such route") })
        .method_not_allowed_fallback(method_not_allowed)
        .layer(from_fn_with_state(state.clone(), auth::same_origin))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}

impl From<BookError> for ApiError {
    fn from(e: BookError) -> Self {
        match e {
            BookError::Refused(r) => {
                let msg = r.to_string();
                match r {
                    Refusal::UnknownJob(_) | Refusal::UnknownTile { .. } => ApiError::not_found(msg),
                    Refusal::UnknownWorker(_) => ApiError::new(StatusCode::UNAUTHORIZED, "unknown_worker", msg),
                    Refusal::WrongSecret(_) => ApiError::unauthorized(msg),
                    Refusal::NotLeaseHolder { .. } => ApiError::new(StatusCode::CONFLICT, "not_lease_holder", msg),
                    Refusal::JobEnded { .. } => ApiError::new(StatusCode::CONFLICT, "job_ended", msg),
                    Refusal::TileDone { .. } => ApiError::new(StatusCode::CONFLICT, "tile_done", msg),
                    Refusal::ImageIncomplete { .. } => ApiError::conflict(msg),
                    Refusal::WrongSize { .. } => ApiError::unprocessable("wrong_size", msg),
                    Refusal::BadValues { .. } => ApiError::unprocessable("bad_values", msg),
                }
            }
            BookError::Store(e) => ApiError::internal(format!("{e:#}")),
        }
    }
}

/// What a client needs to know before it calls anything else: whether job routes need a
/// token, and whether the server is exposed without tokens (`--insecure`).
async fn health(State(st): State<Arc<AppState>>) -> Json<Value> {
    Json(json!({ "ok": true, "auth": st.tokens.clients_need_token(), "insecure": st.insecure }))
}

async fn dashboard() -> Html<&'static str> {
    Html(include_str!("dashboard.html"))
}

fn multipart_err(e: axum::extract::multipart::MultipartError) -> ApiError {
    let status = e.status();
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("the upload exceeds the limit: {}", e.body_text()))
    } else {
        ApiError::bad_request(format!("malformed multipart upload: {}", e.body_text()))
    }
}

async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> ApiResult<T> {
    tokio::task::spawn_blocking(f).await.map_err(ApiError::internal)
}

/// Streams one multipart file part to `path`, counting its bytes as they arrive.
async fn receive_part(
    field: &mut axum::extract::multipart::Field<'_>,
    path: &std::path::Path,
    mut count: impl FnMut(u64) -> ApiResult<()>,
) -> ApiResult<()> {
    use tokio::io::AsyncWriteExt;
    let mut f = tokio::fs::File::create(path).await.map_err(ApiError::internal)?;
    while let Some(chunk) = field.chunk().await.map_err(multipart_err)? {
        count(chunk.len() as u64)?;
        f.write_all(&chunk).await.map_err(ApiError::internal)?;
    }
    f.flush().await.map_err(ApiError::internal)
}

/// A short text field, refused past 4 KiB before more of it is read.
async fn small_text(mut field: axum::extract::multipart::Field<'_>, what: &str) -> ApiResult<String> {
    let mut buf = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(multipart_err)? {
        buf.extend_from_slice(&chunk);
        if buf.len() > 4096 {
            return Err(ApiError::bad_request(format!("the `{what}` field is longer than 4096 bytes")));
        }
    }
    String::from_utf8(buf).map_err(|_| ApiError::bad_request(format!("the `{what}` field is not UTF-8")))
}

/// POST /api/v1/jobs: the upload is streamed to disk, checked, packed into its bundle
/// (the one copy kept) and handed to the book; 201 with the job's id and images.
async fn submit_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    MultipartBody(mut mp): MultipartBody,
) -> ApiResult<impl IntoResponse> {
    let mut up = Upload::new(&st.files().tmp_dir(), st.limits)?;
    let mut scene_file: Option<String> = None;
    let mut scene_field: Option<String> = None;
    let mut bundle: Option<String> = None;
    let mut priority = 0i64;
    let mut tile_size = st.config_tile_size;
    let mut strict = false;
    while let Some(mut field) = mp.next_field().await.map_err(multipart_err)? {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        match (name.as_str(), file_name) {
            ("scene" | "assets", Some(f)) => {
                let rel = clean_path(&f)?;
                let path = up.begin_file(&rel)?;
                receive_part(&mut field, &path, |n| up.add_bytes(&rel, n)).await?;
                if name == "scene" {
                    scene_file = Some(rel);
                }
            }
            ("scene", None) => scene_field = Some(small_text(field, "scene").await?),
            ("bundle", Some(f)) => {
                if bundle.is_some() {
                    return Err(ApiError::bad_request("the upload holds two bundles"));
                }
                // The request's own size limit bounds the archive; what it unpacks to is
                // bounded as it unpacks.
                receive_part(&mut field, &up.scratch("bundle"), |_| Ok(())).await?;
                bundle = Some(f);
            }
            ("priority", None) => {
                let t = small_text(field, "priority").await?;
                priority = t
                    .trim()
                    .parse()
                    .map_err(|_| ApiError::bad_request(format!("priority must be an integer, got `{t}`")))?;
            }
            ("strict", None) => {
                let t = small_text(field, "strict").await?;
                strict = match t.trim() {
                    "1" | "true" => true,
                    "0" | "false" | "" => false,
                    other => return Err(ApiError::bad_request(format!("strict must be 1 or 0, got `{other}`"))),
                };
            }
            ("tile_size", None) => {
                let t = small_text(field, "tile_size").await?;
                tile_size = t
                    .trim()
                    .parse()
                    .map_err(|_| ApiError::bad_request(format!("tile_size must be a whole number, got `{t}`")))?;
            }
            (other, _) => {
                return Err(ApiError::bad_request(format!(
                    "unexpected form field `{other}` (expected scene, assets, bundle, priority, tile_size, strict)"
                )))
            }
        }
    }
    let (up, scene_path) = match bundle {
        Some(name) => {
            if scene_file.is_some() || !up.is_empty() {
                return Err(ApiError::bad_request("send either a bundle or scene and assets parts, not both"));
            }
            blocking(move || -> ApiResult<_> {
                let mut up = up;
                let archive = up.scratch("bundle");
                up.unpack_archive(&archive, &name)?;
                let _ = std::fs::remove_file(&archive);
                let scene = choose_scene(&up, scene_field.as_deref())?;
                Ok((up, scene))
            })
            .await??
        }
        None => {
            let scene = scene_file
                .ok_or_else(|| ApiError::bad_request("the upload has no `scene` file part and no `bundle`"))?;
            (up, scene)
        }
    };

    let st2 = st.clone();
    let uploaded = up.total_bytes();
    let (rec, tiles_total) = blocking(move || -> ApiResult<_> {
        let validated = validate(&up, scene_path)?;
        if strict && !validated.warnings.is_empty() {
            let list: Vec<String> = validated.warnings.iter().map(ToString::to_string).collect();
            return Err(ApiError::unprocessable(
                "scene_warnings",
                format!("the scene has {} warnings (strict): {}", list.len(), list.join("; ")),
            )
            .with_details(json!({ "warnings": validated.warnings })));
        }
        let tiles_total = check_caps(&validated.images, tile_size, &st2.caps)?;
        let files = up.file_map();
        let packed = st2.files().store_bundle(&files)?;
        let tiles = plan_tiles(&validated.images, tile_size);
        debug_assert_eq!(tiles.len() as u64, tiles_total);
        let sub = Submission {
            priority,
            owner: caller.owner,
            bundle: packed.hash.clone(),
            scene_path: validated.scene_path,
            images: validated.images,
            warnings: validated.warnings,
            files: packed.files.into_iter().map(|(p, h, _)| (p, h)).collect(),
            tiles,
        };
        let rec = st2.book.submit(sub, || st2.files().store_bundle(&files).map(drop))?;
        // `up` (the received files) is removed here: the bundle is the one copy kept.
        drop(up);
        Ok((rec, tiles_total))
    })
    .await??;
    st.lists.clear();
    st.metrics.job_uploaded(uploaded);
    tracing::info!(job = %rec.id, tiles = tiles_total, warnings = rec.warnings.len(), "job accepted");
    for w in &rec.warnings {
        tracing::warn!(job = %rec.id, "scene warning: {w}");
    }
    let answer = SubmitAnswer {
        id: rec.id,
        images: rec.images.iter().map(|i| i.name.clone()).collect(),
        tiles: tiles_total,
        warnings: rec.warnings,
    };
    Ok((StatusCode::CREATED, Json(answer)))
}

/// The most jobs one list page holds.
const MAX_PAGE: usize = 1000;

#[derive(Deserialize)]
struct ListQuery {
    limit: Option<usize>,
    after: Option<String>,
    state: Option<String>,
}

/// How stale a list page may be. A page is built under the book's lock and is the
/// largest answer the API gives; a hundred clients listing in a loop must not starve
/// the workers (RELIABILITY.md), so pages are kept this long (and dropped at once when a
/// job is submitted, cancelled or deleted).
const LIST_FRESH: std::time::Duration = std::time::Duration::from_millis(250);

/// Recent list pages by query, serialised, and the budget of list answers in flight.
pub struct ListCache {
    pages: std::sync::Mutex<std::collections::HashMap<String, (std::time::Instant, Bytes)>>,
    /// List answers being built or sent at once: the rest wait (costing nothing, and
    /// out of the runtime's queue) so that clients listing in a loop leave the cores
    /// and the runtime's threads to the workers' calls.
    in_flight: Arc<tokio::sync::Semaphore>,
}

impl Default for ListCache {
    fn default() -> Self {
        ListCache { pages: Default::default(), in_flight: Arc::new(tokio::sync::Semaphore::new(2)) }
    }
}

/// A response body that keeps a list permit until it has been handed to the socket (a
/// handler returns long before its answer is written, and the writing is the cost).
struct PermitBody {
    bytes: Option<Bytes>,
    len: u64,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl http_body::Body for PermitBody {
    type Data = Bytes;
    type Error = std::convert::Infallible;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, Self::Error>>> {
        std::task::Poll::Ready(self.bytes.take().map(|b| Ok(http_body::Frame::data(b))))
    }

    fn is_end_stream(&self) -> bool {
        self.bytes.is_none()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        http_body::SizeHint::with_exact(self.len)
    }
}

impl ListCache {
    fn get(&self, key: &str) -> Option<Bytes> {
        let map = self.pages.lock().unwrap_or_else(|e| e.into_inner());
        map.get(key).filter(|(at, _)| at.elapsed() < LIST_FRESH).map(|(_, b)| b.clone())
    }

    fn put(&self, key: String, page: Bytes) {
        let mut map = self.pages.lock().unwrap_or_else(|e| e.into_inner());
        // Queries are the client's to choose: keep a few, never many.
        if map.len() >= 64 {
            map.clear();
        }
        map.insert(key, (std::time::Instant::now(), page));
    }

    pub fn clear(&self) {
        self.pages.lock().unwrap_or_else(|e| e.into_inner()).clear();
    }
}

async fn list_jobs(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    QueryParams(q): QueryParams<ListQuery>,
) -> ApiResult<Response> {
    let state = match q.state.as_deref() {
        None | Some("") => None,
        Some(s) => Some(JobState::parse(s).ok_or_else(|| {
            ApiError::bad_request(format!("state `{s}` is none of queued, running, done, failed, cancelled"))
        })?),
    };
    let limit = q.limit.unwrap_or(100);
    if !(1..=MAX_PAGE).contains(&limit) {
        return Err(ApiError::bad_request(format!("limit must be 1 to {MAX_PAGE}, got {limit}")));
    }
    // Pages are cached per caller: a page holds only what its caller may see.
    let key = format!(
        "{}|{}|{limit}|{}|{}",
        caller.owner,
        caller.admin,
        q.after.as_deref().unwrap_or(""),
        state.map_or("", JobState::as_str)
    );
    let permit = st.lists.in_flight.clone().acquire_owned().await.map_err(ApiError::internal)?;
    let page = match st.lists.get(&key) {
        Some(page) => page,
        None => {
            let page: JobPage = st.book.list(state, q.after.as_deref(), limit, &caller)?;
            let bytes = Bytes::from(serde_json::to_vec(&page).map_err(ApiError::internal)?);
            st.lists.put(key, bytes.clone());
            bytes
        }
    };
    let body = PermitBody { len: page.len() as u64, bytes: Some(page), _permit: permit };
    Ok(([(header::CONTENT_TYPE, "application/json")], axum::body::Body::new(body)).into_response())
}

async fn get_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Json<JobView>> {
    Ok(Json(st.book.view(&id, &caller)?))
}

/// DELETE: an active job is cancelled (200 with its view); an ended one is removed (204).
async fn delete_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    let st2 = st.clone();
    let id2 = id.clone();
    let removal = blocking(move || st2.book.cancel_or_delete(&id2, &caller)).await??;
    st.previews.forget(&id);
    st.lists.clear();
    match removal {
        Removal::Cancelled(view) => Ok(Json(view).into_response()),
        Removal::Deleted => Ok(StatusCode::NO_CONTENT.into_response()),
    }
}

/// Cancels an active job (200 with its view); an ended job is 409 and keeps its results.
async fn cancel_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Json<JobView>> {
    let st2 = st.clone();
    let view = blocking(move || st2.book.cancel(&id, &caller)).await??;
    st.lists.clear();
    Ok(Json(view))
}

#[derive(Deserialize)]
struct ImageQuery {
    preview: Option<String>,
}

async fn get_image(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams((id, file)): PathParams<(String, String)>,
    QueryParams(q): QueryParams<ImageQuery>,
) -> ApiResult<Response> {
    let (stem, ext) =
        file.rsplit_once('.').ok_or_else(|| ApiError::not_found(format!("`{file}`: ask for NAME.exr or NAME.png")))?;
    let content_type = match ext {
        "exr" => "image/x-exr",
        "png" => "image/png",
        "hdr" => "image/vnd.radiance",
        _ => return Err(ApiError::not_found(format!("`{file}`: images are served as .exr or .png"))),
    };
    let preview = q.preview.as_deref().is_some_and(|v| v == "1" || v == "true");
    let found = st
        .book
        .image(&id, stem, &caller)?
        .ok_or_else(|| ApiError::not_found(format!("job `{id}` has no image `{stem}`")))?;
    let crate::book::ImageLookup { index, info, assembled, done_tiles } = found;
    if ext == "hdr" && !info.wants_hdr() {
        return Err(ApiError::not_found(format!(
            "image `{stem}` was not asked for as .hdr; its HDR result is {stem}.exr"
        )));
    }
    let output = st.files().output_path(&id, &format!("{}.{ext}", info.name))?;
    let read_output = || async {
        tokio::fs::read(&output).await.map_err(|e| ApiError::internal(format!("{}: {e}", output.display())))
    };
    let bytes = if assembled {
        read_output().await?
    } else if preview && ext == "hdr" {
        return Err(ApiError::conflict(format!("previews are served as .png or .exr; `{stem}` is not finished")));
    } else if preview {
        let png = ext == "png";
        let (st2, job) = (st.clone(), id.clone());
        match blocking(move || st2.previews.render(st2.files(), &job, index, &info, &done_tiles, png)).await? {
            Ok(bytes) => bytes,
            // The image may have been assembled meanwhile (its tile log goes then).
            Err(e) => match st.book.image(&id, stem, &caller)? {
                Some(now) if now.assembled => read_output().await?,
                _ => return Err(e.into()),
            },
        }
    } else {
        return Err(ApiError::conflict(format!(
            "image `{stem}` is not finished; add ?preview=1 for the tiles done so far"
        )));
    };
    Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response())
}

/// A job's bundle, for registered workers (by their secret) and for callers who may see
/// a job that uses it.
async fn get_bundle(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    PathParams(hash): PathParams<String>,
) -> ApiResult<Response> {
    if !is_sha256_hex(&hash) {
        return Err(ApiError::bad_request("a bundle is named by its SHA-256 in lower-case hex"));
    }
    let caller = st.tokens.caller(&headers).ok();
    if !st.book.may_fetch_bundle(&hash, auth::bearer(&headers), caller.as_ref()) {
        return Err(match auth::bearer(&headers) {
            None => ApiError::unauthorized("bundles are served to registered workers and to their jobs' owners"),
            Some(_) => ApiError::not_found(format!("no bundle `{hash}`")),
        });
    }
    let p = st.files().blob_path(&hash);
    let bytes = tokio::fs::read(&p).await.map_err(|_| ApiError::not_found(format!("no bundle `{hash}`")))?;
    Ok(([(header::CONTENT_TYPE, "application/x-tar")], bytes).into_response())
}

/// Registration: the worker token (unless none is configured); the answer carries the
/// worker's id and the secret its later calls present.
async fn register_worker(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    JsonBody(req): JsonBody<RegisterRequest>,
) -> ApiResult<Json<RegisterResponse>> {
    st.tokens.check_registration(&headers)?;
    let hostname: String = req.hostname.chars().filter(|c| !c.is_control()).take(255).collect();
    let (id, secret, lease) = st.book.register(hostname, req.threads)?;
    Ok(Json(RegisterResponse { worker_id: id, secret, lease_ms: lease.as_millis() as u64 }))
}

/// Prometheus' scrape (the admin token when the server has tokens).
async fn metrics(State(st): State<Arc<AppState>>) -> Response {
    let text = st.metrics.render(&st.book.counts());
    ([(header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], text).into_response()
}

async fn list_workers(State(st): State<Arc<AppState>>) -> Json<Vec<WorkerView>> {
    Json(st.book.workers())
}

/// A worker leaving (SIGTERM): its tiles go back to the queue at once. 204.
async fn sign_off(State(st): State<Arc<AppState>>, PathParams(wid): PathParams<String>) -> ApiResult<StatusCode> {
    let n = st.book.sign_off(&wid)?;
    tracing::info!(worker = %wid, handed_back = n, "worker signed off");
    Ok(StatusCode::NO_CONTENT)
}

async fn request_work(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
) -> ApiResult<Json<WorkResponse>> {
    let st2 = st.clone();
    Ok(Json(match blocking(move || st2.book.lease_next(&wid)).await?? {
        Some(a) => WorkResponse::Tile(a),
        None => WorkResponse::Idle { retry_ms: 200 },
    }))
}

async fn heartbeat(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    JsonBody(req): JsonBody<HeartbeatRequest>,
) -> ApiResult<Json<HeartbeatResponse>> {
    Ok(Json(HeartbeatResponse { drop: st.book.heartbeat(&wid, &req.tiles)? }))
}

async fn upload_tile(
    State(st): State<Arc<AppState>>,
    PathParams((wid, job, tile)): PathParams<(String, String, u32)>,
    headers: HeaderMap,
    RawBody(body): RawBody,
) -> ApiResult<Json<Value>> {
    // The worker's own measure, for the histogram only (a worker could lie about it).
    let render = headers
        .get(RENDER_MS_HEADER)
        .and_then(|v| v.to_str().ok()?.parse::<f64>().ok())
        .and_then(|ms| std::time::Duration::try_from_secs_f64(ms / 1e3).ok());
    let st2 = st.clone();
    let job2 = job.clone();
    let bytes = body.len();
    let outcome = blocking(move || st2.book.complete_tile(&wid, &job2, tile, &body)).await??;
    match outcome {
        TileOutcome::Duplicate => Ok(Json(json!({ "accepted": true, "duplicate": true }))),
        TileOutcome::Stored { image_complete, round_trip, work } => {
            st.metrics.tile_done(bytes, render, round_trip, work);
            if let Some(image) = image_complete {
                st.spawn_assembly(job, image);
            }
            Ok(Json(json!({ "accepted": true, "duplicate": false })))
        }
    }
}

async fn report_failure(
    State(st): State<Arc<AppState>>,
    PathParams((wid, job, tile)): PathParams<(String, String, u32)>,
    JsonBody(f): JsonBody<TileFailure>,
) -> ApiResult<Json<Value>> {
    tracing::warn!(worker = %wid, job = %job, tile, "tile failed: {:.1000}", f.error);
    let st2 = st.clone();
    // The worker's words are kept on the image (20 at most): a line's worth of each.
    let error: String = f.error.chars().take(1000).collect();
    let failed = blocking(move || st2.book.fail_tile(&wid, &job, tile, &error)).await??;
    Ok(Json(json!({ "job_failed": failed })))
}
