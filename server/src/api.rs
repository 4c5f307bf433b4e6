//! The HTTP API under /api/v1: jobs for users, work and results for workers, bundles for
//! both. Handlers extract, call the job book (or read a file), and map the result; the
//! book's refusals map to statuses in one place (`impl From<BookError> for ApiError`).
//! Who may call which route is decided before the handler, by `auth`'s layers: job
//! routes take the caller they make, worker routes need that worker's secret.

use axum::body::Bytes;
use axum::extract::{ConnectInfo, DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::from_fn_with_state;
use axum::response::{Html, IntoResponse, Response};
use axum::{Extension, Json, Router};
use serde::Deserialize;
use serde_json::json;
use std::net::SocketAddr;
use std::sync::Arc;
use utoipa_axum::router::{OpenApiRouter, UtoipaMethodRouter};
use utoipa_axum::routes;

use tessera_proto::rest::{
    AssetView, ErrorBody, Health, JobPage, JobState, JobView, SceneAssets, SubmitAnswer, WorkerView,
};
use tessera_proto::wire::*;
use tessera_tracer::scene::assets::referenced_files;

use crate::auth;
use crate::book::{BookError, Refusal, Removal, Submission, TileOutcome, TileResult};
use crate::credentials::Caller;
use crate::error::{method_not_allowed, ApiError, JsonBody, MultipartBody, PathParams, QueryParams, RawBody};
use crate::files::{is_sha256_hex, sha256_hex};
use crate::job::AdaptiveSpec;
use crate::openapi::{add_shared_errors, ApiDoc};
use crate::state::AppState;
use crate::tiles::{check_caps, plan_tiles, MAX_TILE_BYTES};
use crate::upload::{choose_scene, clean_path, validate, Upload};

type ApiResult<T> = Result<T, ApiError>;

/// The largest JSON body a worker sends (a registration, a heartbeat listing the tiles
/// it holds, a failure report); the upload limit is for uploads only.
const MAX_JSON_BYTES: usize = 1 << 20;
// The worker splits its batches at the wire's bound; the server's body limit follows it.
const _: () = assert!(MAX_TILE_BYTES == MAX_RESULTS_PIXEL_BYTES);
/// A batch upload's body: the largest tile's pixels, and the most records' heads.
pub const MAX_RESULTS_BYTES: usize = MAX_TILE_BYTES + MAX_RESULTS_PER_UPLOAD * (RESULT_HEADER_BYTES + MAX_JOB_ID_BYTES);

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

/// Every route of the API, in one place, each registered with its OpenAPI annotation
/// (`routes!`): the document served at /api/v1/openapi.json is what this serves.
pub fn router(state: Arc<AppState>) -> Router {
    let (app, doc) = documented(state.clone());
    // The viewer reads the document from its own documented route.
    let swagger = utoipa_swagger_ui::SwaggerUi::new("/api/docs").config(
        utoipa_swagger_ui::Config::new(["/api/v1/openapi.json"]).persist_authorization(true).validator_url("none"),
    );
    app.merge(swagger)
        .layer(Extension(Arc::new(doc)))
        .fallback(|| async { ApiError::not_found("no such route") })
        .method_not_allowed_fallback(method_not_allowed)
        .layer(from_fn_with_state(state.clone(), auth::same_origin))
        .layer(DefaultBodyLimit::max(state.limits.max_upload_bytes))
        .with_state(state)
}

/// The routes and their document. The Swagger UI page (/api/docs) is the only route
/// served outside it: it is the document's viewer, not part of the API.
pub fn documented(state: Arc<AppState>) -> (Router<Arc<AppState>>, utoipa::openapi::OpenApi) {
    /// A per-route body limit on a documented route.
    fn limited(r: UtoipaMethodRouter<Arc<AppState>>, bytes: usize) -> UtoipaMethodRouter<Arc<AppState>> {
        (r.0, r.1, r.2.layer(DefaultBodyLimit::max(bytes)))
    }
    // Job routes: the caller (by client or admin token) is known before the handler.
    let jobs = OpenApiRouter::new()
        .routes(routes!(submit_job, list_jobs))
        .routes(routes!(get_job, delete_job))
        .routes(routes!(cancel_job))
        .routes(routes!(job_tiles))
        .routes(routes!(get_image))
        // The XML alone, read in memory: the scene limit (--max-scene-mb) bounds it.
        .routes(limited(routes!(scene_assets), state.limits.max_scene_bytes as usize))
        .route_layer(from_fn_with_state(state.clone(), auth::refuse_jobs_when_disk_low))
        .route_layer(from_fn_with_state(state.clone(), auth::require_client));
    let admin = OpenApiRouter::new()
        .routes(routes!(list_workers))
        .routes(routes!(metrics))
        .route_layer(from_fn_with_state(state.clone(), auth::require_admin));
    // Registration: the worker token, before the body.
    let registration = OpenApiRouter::new()
        .routes(limited(routes!(register_worker), MAX_JSON_BYTES))
        .route_layer(from_fn_with_state(state.clone(), auth::require_registration));
    // Worker routes after registration: the bearer is that worker's own secret.
    let worker = OpenApiRouter::new()
        .routes(routes!(sign_off))
        .routes(limited(routes!(request_work), MAX_JSON_BYTES))
        .routes(limited(routes!(heartbeat), MAX_JSON_BYTES))
        // A tile body is refused past the largest tile before it is read whole.
        .routes(limited(routes!(upload_tile), MAX_TILE_BYTES))
        // A batch carries at most the largest tile's bytes of pixels, and its records' heads.
        .routes(limited(routes!(upload_results), MAX_RESULTS_BYTES))
        .routes(limited(routes!(report_failure), MAX_JSON_BYTES))
        .route_layer(from_fn_with_state(state.clone(), auth::require_worker));
    let (app, mut doc) = OpenApiRouter::with_openapi(<ApiDoc as utoipa::OpenApi>::openapi())
        .routes(routes!(dashboard))
        .routes(routes!(health))
        .routes(routes!(openapi_json))
        // Bundles go to workers and owners: the handler tells which.
        .routes(routes!(get_bundle))
        .merge(jobs)
        .merge(registration)
        .merge(admin)
        .merge(worker)
        .split_for_parts();
    add_shared_errors(&mut doc);
    (app, doc)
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
                    Refusal::AdaptiveBudget { asked, limit } => {
                        ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "adaptive_budget", msg)
                            .with_details(json!({ "limit": limit, "value": asked, "flag": "--max-adaptive-pixels" }))
                    }
                }
            }
            BookError::Store(e) => ApiError::internal(format!("{e:#}")),
        }
    }
}

/// What a client needs to know before it calls anything else: whether job routes need a
/// token, and whether the server is exposed without tokens (`--insecure`).
#[utoipa::path(get, path = "/api/v1/health", tag = "operations",
    responses((status = 200, description = "The server is up; whether job routes need a token", body = Health),
        (status = 503, description = "A standby: another server owns the store (200 with `?live`)", body = Health)))]
async fn health(State(st): State<Arc<AppState>>) -> Json<Health> {
    let (free, low) = st.disk.look();
    Json(Health {
        ok: true,
        auth: st.tokens.clients_need_token(),
        insecure: st.insecure,
        standby: false,
        disk_free_mb: free >> 20,
        disk_low: low,
    })
}

#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "operations",
    responses((status = 200, description = "This document", content_type = "application/json", body = Object)))]
async fn openapi_json(Extension(doc): Extension<Arc<utoipa::openapi::OpenApi>>) -> Json<Arc<utoipa::openapi::OpenApi>> {
    Json(doc)
}

#[utoipa::path(get, path = "/", tag = "operations",
    responses((status = 200, description = "The dashboard (one page, no build step)", content_type = "text/html", body = String)))]
async fn dashboard() -> Html<&'static str> {
    Html(include_str!("dashboard.html"))
}

fn multipart_err(e: axum::extract::multipart::MultipartError) -> ApiError {
    if crate::body_pace::is_too_slow(&e) {
        return crate::error::too_slow(e.body_text());
    }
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

/// A numeric form field, parsed and held to `valid` (`rule` says what it must be).
async fn number_field<T: std::str::FromStr>(
    field: axum::extract::multipart::Field<'_>,
    name: &str,
    rule: &str,
    valid: impl Fn(&T) -> bool,
) -> ApiResult<T> {
    let t = small_text(field, name).await?;
    match t.trim().parse::<T>() {
        Ok(v) if valid(&v) => Ok(v),
        _ => Err(ApiError::bad_request(format!("{name} must be {rule}, got `{t}`"))),
    }
}

/// The submit form, for the document only (the handler reads the parts as they stream).
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
struct SubmitForm {
    /// The scene XML as a file part, or with `bundle` the XML's path inside the archive
    /// as a text field (needed only when it holds several).
    #[schema(value_type = Option<String>, format = Binary)]
    scene: Option<Vec<u8>>,
    /// The scene's files, each as a file part named by its path relative to the XML.
    #[schema(value_type = Option<Vec<String>>)]
    assets: Option<Vec<Vec<u8>>>,
    /// A .tar, .tar.gz or .zip holding the scene and its files.
    #[schema(value_type = Option<String>, format = Binary)]
    bundle: Option<Vec<u8>>,
    /// Higher first; 0 when not given.
    priority: Option<i64>,
    /// The tile side in pixels (the server's `--tile-size` when not given).
    tile_size: Option<u32>,
    /// Render each image until its estimated relative MSE (the bench's capped metric,
    /// estimated from the samples) is at most this, samples going where the estimate says
    /// the error is; the result is the same as `tessera render --target-error`.
    target_error: Option<f64>,
    /// Render each image for about this many seconds from its first tile, samples going
    /// where the error is (with `target_error`: whichever comes first).
    time_limit: Option<f64>,
    /// With `target_error` or `time_limit`: the most samples a pixel gets (4096 when not
    /// given).
    max_samples: Option<u32>,
    /// `1` to refuse a scene with warnings (422).
    #[schema(value_type = Option<String>, pattern = "^(1|0|true|false)?$")]
    strict: Option<String>,
}

/// POST /api/v1/jobs: the upload is streamed to disk, checked, packed into its bundle
/// (the one copy kept) and handed to the book; 201 with the job's id and images.
#[utoipa::path(post, path = "/api/v1/jobs", tag = "jobs", security(("client" = [])),
    request_body(content = inline(SubmitForm), content_type = "multipart/form-data",
        description = "Either `bundle` (an archive) or `scene` (the XML as a file part) with `assets` parts, each named by its path beside the XML"),
    responses(
        (status = 201, description = "Accepted: the job's id, images, tiles and the scene's warnings", body = SubmitAnswer),
        (status = 413, description = "The upload or a file in it is past a limit (the message names its flag)", body = ErrorBody),
        (status = 422, description = "The scene cannot be rendered as sent: invalid XML, a missing file, a feature not implemented, warnings under `strict`, a job past the caps", body = ErrorBody),
        (status = 503, description = "Images rendered to a target error would hold more pixels in memory than `--max-adaptive-pixels` allows with those already rendering: submit again later", body = ErrorBody),
    ))]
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
    let (mut target_error, mut time_limit, mut max_samples) = (None, None, None);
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
            ("target_error", None) => {
                let valid = |v: &f64| v.is_finite() && *v >= 0.0;
                target_error = Some(number_field(field, "target_error", "a finite number >= 0", valid).await?);
            }
            ("time_limit", None) => {
                let valid = |v: &f64| v.is_finite() && *v > 0.0;
                time_limit = Some(number_field(field, "time_limit", "a positive number of seconds", valid).await?);
            }
            ("max_samples", None) => {
                let cap = tessera_tracer::adaptive::MAX_CAP;
                // The error is estimated from two halves of the samples.
                let rule = format!("a whole number from 2 to {cap}");
                max_samples = Some(number_field(field, "max_samples", &rule, |v: &u32| (2..=cap).contains(v)).await?);
            }
            (other, _) => {
                return Err(ApiError::bad_request(format!(
                    "unexpected form field `{other}` (expected scene, assets, bundle, priority, tile_size, \
                     target_error, time_limit, max_samples, strict)"
                )))
            }
        }
    }
    let adaptive = (target_error.is_some() || time_limit.is_some()).then(|| AdaptiveSpec {
        target_error: target_error.unwrap_or(0.0),
        time_limit_s: time_limit,
        ray_counts: true,
    });
    if adaptive.is_none() && max_samples.is_some() {
        return Err(ApiError::bad_request("max_samples caps a render to target_error or time_limit; give one of them"));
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
        let mut validated = validate(&up, scene_path)?;
        if let Some(spec) = adaptive {
            for i in &mut validated.images {
                i.adaptive = Some(spec);
                i.num_samples = max_samples.unwrap_or(tessera_tracer::adaptive::DEFAULT_CAP);
            }
        }
        if strict && !validated.warnings.is_empty() {
            let list: Vec<String> = validated.warnings.iter().map(ToString::to_string).collect();
            return Err(ApiError::unprocessable(
                "scene_warnings",
                format!("the scene has {} warnings (strict): {}", list.len(), list.join("; ")),
            )
            .with_details(json!({ "warnings": validated.warnings })));
        }
        let bound = check_caps(&validated.images, tile_size, &st2.caps)?;
        let files = up.file_map();
        let packed = st2.files().store_bundle(&files)?;
        let tiles = plan_tiles(&validated.images, tile_size);
        // An image rendered to a target error is planned a round at a time: `bound` is
        // the most its rounds can add up to.
        debug_assert!(tiles.len() as u64 <= bound);
        let tiles_total = tiles.len() as u64;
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

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// Jobs per page (100 when not given).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<usize>,
    /// The last job of the previous page (its `next`).
    after: Option<String>,
    /// Only jobs in this state.
    #[param(value_type = Option<JobState>)]
    state: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/jobs", tag = "jobs", security(("client" = [])), params(ListQuery),
    responses(
        (status = 200, description = "A page of the caller's jobs, newest first", body = JobPage,
            headers(("etag" = String, description = "Send back as If-None-Match"))),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 404, description = "`after` names no job of the caller's", body = ErrorBody),
    ))]
async fn list_jobs(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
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
    let permit = st.lists.turn().await;
    let (page, etag) = match st.lists.get(&key) {
        Some(cached) => cached,
        None => {
            let page: JobPage = st.book.list(state, q.after.as_deref(), limit, &caller)?;
            let bytes = Bytes::from(serde_json::to_vec(&page).map_err(ApiError::internal)?);
            let etag = etag_of(&bytes);
            st.lists.put(key, bytes.clone(), etag.clone());
            (bytes, etag)
        }
    };
    Ok(tagged(&headers, etag, "application/json", permit.body(page)))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "The job", body = JobView, headers(("etag" = String, description = "Send back as If-None-Match"))),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
    ))]
async fn get_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    json_tagged(&headers, &st.book.view(&id, &caller)?)
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/tiles", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "Every tile of the job with its state, by image", body = tessera_proto::rest::TileMap,
            headers(("etag" = String, description = "Send back as If-None-Match"))),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
    ))]
async fn job_tiles(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    json_tagged(&headers, &st.book.tile_map(&id, &caller)?)
}

/// The files a scene XML references, read from the XML alone (nothing is stored): a
/// client lists what is missing before it uploads.
#[utoipa::path(post, path = "/api/v1/scenes/assets", tag = "jobs", security(("client" = [])),
    request_body(content = String, content_type = "application/xml", description = "A scene XML"),
    responses(
        (status = 200, description = "The files the scene needs beside it", body = SceneAssets),
        (status = 422, description = "The XML does not parse (the message names the line)", body = ErrorBody),
    ))]
async fn scene_assets(RawBody(body): RawBody) -> ApiResult<Json<SceneAssets>> {
    // Parsing a large XML takes seconds: on a blocking thread, not a runtime one.
    let refs = blocking(move || {
        let text = std::str::from_utf8(&body)
            .map_err(|_| ApiError::unprocessable("invalid_scene", "the scene is not UTF-8 text"))?;
        referenced_files(std::path::Path::new("scene.xml"), text)
            .map_err(|e| ApiError::unprocessable("invalid_scene", e.to_string()))
    })
    .await??;
    let files = refs.into_iter().map(|r| AssetView { path: r.path, line: r.line, element: r.element }).collect();
    Ok(Json(SceneAssets { files }))
}

/// An entity tag for a body: a prefix of its SHA-256.
fn etag_of(bytes: &[u8]) -> String {
    format!("\"{}\"", &sha256_hex(bytes)[..24])
}

/// Whether the client's `If-None-Match` already names `etag` (or `*`).
fn client_has(headers: &HeaderMap, etag: &str) -> bool {
    let Some(v) = headers.get(header::IF_NONE_MATCH).and_then(|v| v.to_str().ok()) else { return false };
    v.split(',').map(str::trim).any(|t| t == "*" || t == etag || t.strip_prefix("W/") == Some(etag))
}

/// A file from disk, streamed in blocks rather than read whole, with its length, an
/// ETag (of its size and time), conditional requests and byte ranges (a worker resumes an
/// interrupted bundle download): tower-http's `ServeFile`, given the client's
/// conditional and range headers.
///
/// What `ServeFile` does not: a `Range` that is not one plain byte range (malformed, or
/// several) is ignored and the whole file sent, as RFC 9110 asks; and a range is served
/// only while `If-Range` names the file's current ETag or date.
async fn serve_file(path: &std::path::Path, headers: &HeaderMap, content_type: &'static str) -> ApiResult<Response> {
    use tower::ServiceExt;
    let serve = |method: axum::http::Method, range: bool| {
        let mut req = axum::http::Request::new(axum::body::Body::empty());
        *req.method_mut() = method;
        for name in [header::IF_NONE_MATCH, header::IF_MATCH, header::IF_MODIFIED_SINCE, header::IF_UNMODIFIED_SINCE] {
            if let Some(v) = headers.get(&name) {
                req.headers_mut().insert(name, v.clone());
            }
        }
        if let (true, Some(v)) = (range, headers.get(header::RANGE)) {
            req.headers_mut().insert(header::RANGE, v.clone());
        }
        tower_http::services::ServeFile::new(path).oneshot(req)
    };
    let mut range = headers.get(header::RANGE).and_then(|v| v.to_str().ok()).is_some_and(one_byte_range);
    if let (true, Some(wanted)) = (range, headers.get(header::IF_RANGE)) {
        let Ok(head) = serve(axum::http::Method::HEAD, false).await;
        let current = [header::ETAG, header::LAST_MODIFIED].map(|n| head.headers().get(n).cloned());
        range = current.iter().flatten().any(|c| c == wanted);
    }
    let Ok(res) = serve(axum::http::Method::GET, range).await;
    if res.status() == StatusCode::NOT_FOUND {
        return Err(ApiError::not_found(format!(
            "`{}` is gone",
            path.file_name().unwrap_or_default().to_string_lossy()
        )));
    }
    let mut res = res.map(axum::body::Body::new);
    let h = res.headers_mut();
    h.insert(header::CONTENT_TYPE, header::HeaderValue::from_static(content_type));
    h.insert(header::CACHE_CONTROL, header::HeaderValue::from_static("private, no-cache"));
    Ok(res)
}

/// Whether a `Range` header asks for one plain byte range (`bytes=A-B`, `A-`, `-N`).
fn one_byte_range(v: &str) -> bool {
    let Some(spec) = v.strip_prefix("bytes=") else { return false };
    let Some((a, b)) = spec.split_once('-') else { return false };
    let digits = |s: &str| s.bytes().all(|c| c.is_ascii_digit());
    digits(a) && digits(b) && !(a.is_empty() && b.is_empty())
}

/// 304 when the client has this version, else the body with its tag. `no-cache` makes a
/// browser ask again every time, sending the tag it has, so a poller that sees nothing
/// new costs a status line.
fn tagged(headers: &HeaderMap, etag: String, content_type: &'static str, body: axum::body::Body) -> Response {
    let cache = (header::CACHE_CONTROL, "private, no-cache");
    if client_has(headers, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)], [cache]).into_response();
    }
    ([(header::CONTENT_TYPE, content_type)], [(header::ETAG, etag)], [cache], body).into_response()
}

fn json_tagged(headers: &HeaderMap, value: &impl serde::Serialize) -> ApiResult<Response> {
    let bytes = serde_json::to_vec(value).map_err(ApiError::internal)?;
    Ok(tagged(headers, etag_of(&bytes), "application/json", bytes.into()))
}

/// DELETE: an active job is cancelled (200 with its view); an ended one is removed (204).
#[utoipa::path(delete, path = "/api/v1/jobs/{id}", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "The job was active and is now cancelled", body = JobView),
        (status = 204, description = "The job had ended and is now removed with its results"),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
    ))]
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
#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "Cancelled", body = JobView),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
        (status = 409, description = "The job has ended; its results are kept", body = ErrorBody),
    ))]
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

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct ImageQuery {
    /// `1` for the tiles done so far of an unfinished image (PNG or EXR).
    preview: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/images/{file}", tag = "jobs", security(("client" = [])),
    params(("id" = String, Path, description = "The job's id"), ("file" = String, Path, description = "NAME.exr, NAME.png, or NAME.hdr when the scene asked for .hdr"), ImageQuery),
    responses(
        (status = 200, description = "The image (or, with `preview=1`, the tiles done so far, tone-mapped over them)",
            content(("image/png"), ("image/x-exr"), ("image/vnd.radiance")),
            headers(("etag" = String, description = "Send back as If-None-Match (or If-Range)"))),
        (status = 206, description = "The byte range asked for (`Range`) of a finished image"),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 404, description = "No such job, image or format", body = ErrorBody),
        (status = 416, description = "A range outside the image"),
        (status = 409, description = "The image is not finished (ask with `preview=1`)", body = ErrorBody),
    ))]
async fn get_image(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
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
    // A finished image never changes; a preview changes only when a tile is done.
    // Hashed: an image name may hold characters an entity tag may not.
    let output = st.files().output_path(&id, &format!("{}.{ext}", info.name))?;
    if assembled {
        return serve_file(&output, &headers, content_type).await;
    }
    let etag = etag_of(format!("{id}\n{stem}\n{ext}\n{}", done_tiles.len()).as_bytes());
    if preview && client_has(&headers, &etag) {
        return Ok(tagged(&headers, etag, content_type, axum::body::Body::empty()));
    }
    let bytes = if preview && ext == "hdr" {
        return Err(ApiError::conflict(format!("previews are served as .png or .exr; `{stem}` is not finished")));
    } else if preview {
        let png = ext == "png";
        let (st2, job) = (st.clone(), id.clone());
        match blocking(move || st2.previews.render(st2.files(), &job, index, &info, &done_tiles, png)).await? {
            Ok(bytes) => bytes,
            // The image may have been assembled meanwhile (its tile log goes then).
            Err(e) => match st.book.image(&id, stem, &caller)? {
                Some(now) if now.assembled => return serve_file(&output, &headers, content_type).await,
                _ => return Err(e.into()),
            },
        }
    } else {
        return Err(ApiError::conflict(format!(
            "image `{stem}` is not finished; add ?preview=1 for the tiles done so far"
        )));
    };
    Ok(tagged(&headers, etag, content_type, bytes.into()))
}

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
async fn get_bundle(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    PathParams(hash): PathParams<String>,
) -> ApiResult<Response> {
    if !is_sha256_hex(&hash) {
        return Err(ApiError::bad_request("a bundle is named by its SHA-256 in lower-case hex"));
    }
    let caller = st.tokens.caller(&headers).ok();
    if !st.book.may_fetch_bundle(&hash, crate::credentials::bearer(&headers), caller.as_ref()) {
        return Err(match crate::credentials::bearer(&headers) {
            None => ApiError::unauthorized("bundles are served to registered workers and to their jobs' owners"),
            Some(_) => ApiError::not_found(format!("no bundle `{hash}`")),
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
async fn register_worker(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    peer: Option<Extension<ConnectInfo<SocketAddr>>>,
    JsonBody(req): JsonBody<RegisterRequest>,
) -> ApiResult<Json<RegisterResponse>> {
    if req.protocol != PROTOCOL {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "protocol",
            format!(
                "this worker speaks protocol {}, this server {PROTOCOL}: run the tessera-worker of the server's release",
                req.protocol
            ),
        )
        .with_details(json!({ "worker": req.protocol, "server": PROTOCOL })));
    }
    let hostname: String = req.hostname.chars().filter(|c| !c.is_control()).take(255).collect();
    let (st2, local) = (st.clone(), st.tokens.is_pool(&headers));
    let peer = peer.map(|Extension(ConnectInfo(a))| a.ip().to_canonical());
    let (id, secret, lease) = blocking(move || st2.book.register(hostname, req.threads, local, peer)).await??;
    Ok(Json(RegisterResponse { worker_id: id, secret, lease_ms: lease.as_millis() as u64 }))
}

/// Prometheus' scrape (the admin token when the server has tokens).
#[utoipa::path(get, path = "/metrics", tag = "operations", security(("admin" = [])),
    responses((status = 200, description = "Prometheus' text format (`tessera_*`)", content_type = "application/openmetrics-text", body = String)))]
async fn metrics(State(st): State<Arc<AppState>>) -> Response {
    let text = st.metrics.render(&st.book.counts(), st.disk.look());
    ([(header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], text).into_response()
}

#[utoipa::path(get, path = "/api/v1/workers", tag = "operations", security(("admin" = [])),
    responses((status = 200, description = "The workers registered now", body = Vec<WorkerView>)))]
async fn list_workers(State(st): State<Arc<AppState>>) -> Json<Vec<WorkerView>> {
    Json(st.book.workers())
}

/// A worker leaving (SIGTERM): its tiles go back to the queue at once. 204.
#[utoipa::path(delete, path = "/api/v1/workers/{wid}", tag = "workers", security(("worker_secret" = [])), params(("wid" = String, Path, description = "The worker's id from registration")),
    responses((status = 204, description = "Signed off: its tiles are queued again")))]
async fn sign_off(State(st): State<Arc<AppState>>, PathParams(wid): PathParams<String>) -> ApiResult<StatusCode> {
    let (st2, wid2) = (st.clone(), wid.clone());
    let n = blocking(move || st2.book.sign_off(&wid2)).await??;
    tracing::info!(worker = %wid, handed_back = n, "worker signed off");
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/work", tag = "workers", security(("worker_secret" = [])), params(("wid" = String, Path, description = "The worker's id from registration")),
    request_body(content = Option<WorkRequest>, description = "How much work the worker wants; an empty body asks for one tile"),
    responses((status = 200, description = "A tile (`tile`, to an empty request) or a batch of tiles (`tiles`) to render, or how long to wait before asking again", body = WorkResponse)))]
async fn request_work(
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
async fn lease_or_wait(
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
        let (st2, wid2) = (st.clone(), wid.to_string());
        let tiles = blocking(move || st2.book.lease_batch(&wid2, work.unwrap_or(0))).await??;
        let idle = tiles.is_empty();
        if !idle && woken {
            // There may be more for the next waiter.
            waits.pass_on();
        }
        // A held request also waits out an adaptive round's end: its next round's tiles
        // are queued (and wake it) as soon as the round's last tile is in.
        if !idle || place.is_none() || waits.stopping() {
            let round_ending = idle && st.book.round_ending();
            return Ok(work_answer(st, tiles, work.is_some(), round_ending, woken));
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

/// Leased tiles as the answer to a request for work: one tile (to an empty request), a
/// batch, or when to ask again.
fn work_answer(
    st: &AppState,
    mut tiles: Vec<TileAssignment>,
    batched: bool,
    round_ending: bool,
    waited: bool,
) -> WorkResponse {
    match tiles.len() {
        // A round of an adaptive image ends when its tiles in flight are in, and the
        // next is planned at once: ask again soon, so the barrier costs little.
        0 if round_ending => WorkResponse::Idle { retry_ms: 20 },
        0 => WorkResponse::Idle { retry_ms: st.book.idle_retry().as_millis() as u64 },
        _ if batched => WorkResponse::Tiles { tiles, waited },
        _ => WorkResponse::Tile(tiles.pop().expect("one tile")),
    }
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/heartbeat", tag = "workers", security(("worker_secret" = [])), params(("wid" = String, Path, description = "The worker's id from registration")),
    request_body = HeartbeatRequest,
    responses((status = 200, description = "The tiles to stop rendering (their jobs ended or were cancelled)", body = HeartbeatResponse)))]
async fn heartbeat(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    JsonBody(req): JsonBody<HeartbeatRequest>,
) -> ApiResult<Json<HeartbeatResponse>> {
    Ok(Json(HeartbeatResponse { drop: st.book.heartbeat(&wid, &req.tiles)? }))
}

/// The answer to a tile handed in.
#[derive(serde::Serialize, utoipa::ToSchema)]
struct TileAccepted {
    accepted: bool,
    /// The tile was already done (an earlier holder's result was kept).
    duplicate: bool,
}

/// The answer to a tile failure.
#[derive(serde::Serialize, utoipa::ToSchema)]
struct FailureAnswer {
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
async fn upload_tile(
    State(st): State<Arc<AppState>>,
    PathParams((wid, job, tile)): PathParams<(String, String, u32)>,
    headers: HeaderMap,
    RawBody(body): RawBody,
) -> ApiResult<Json<TileAccepted>> {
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
        TileOutcome::Duplicate => Ok(Json(TileAccepted { accepted: true, duplicate: true })),
        TileOutcome::Stored { image_complete, round_trip, work } => {
            st.metrics.tile_done(bytes, render, round_trip, work);
            if let Some(image) = image_complete {
                st.spawn_assembly(job, image);
            }
            Ok(Json(TileAccepted { accepted: true, duplicate: false }))
        }
    }
}

/// What a batch upload may ask for beside its results.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct ResultsQuery {
    /// Pixel-samples of work wanted next (as `WorkRequest::work`): the answer's `next`.
    work: Option<u64>,
    /// With `work`: when there is none, hold the answer up to this many milliseconds
    /// until tiles are queued (as `WorkRequest::wait_ms`; the results are in before).
    wait_ms: Option<u64>,
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/results", tag = "workers", security(("worker_secret" = [])),
    params(("wid" = String, Path, description = "The worker's id from registration"), ResultsQuery),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "Tile results one after another (`wire::encode_results`): for each, four little-endian u32 — the job id's length, the tile, the pixels' length, the render time in µs — then the job id and the tile's RGB pixels as little-endian f32, row by row"),
    responses(
        (status = 200, description = "One outcome per result, in order: each as a single tile's upload would have been answered; with `work`, the next batch. The upload extends every lease the worker holds, as a heartbeat would", body = ResultsResponse),
        (status = 400, description = "The body is not a sequence of result records", body = ErrorBody),
    ))]
async fn upload_results(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    QueryParams(q): QueryParams<ResultsQuery>,
    RawBody(body): RawBody,
) -> ApiResult<Json<ResultsResponse>> {
    let (st2, wid2) = (st.clone(), wid.clone());
    let (records, outcomes, next, drop) = blocking(move || {
        let records = decode_results(&body).map_err(|e| ApiError::bad_request(format!("a batch of results: {e}")))?;
        let results: Vec<TileResult> =
            records.iter().map(|r| TileResult { job: r.job_id, tile: r.tile, bytes: r.pixels }).collect();
        let outcomes = st2.book.complete_tiles(&wid2, &results);
        let drop = st2.book.heartbeat_all(&wid2)?;
        // The results are in whatever the lease does: a failure here only costs the
        // worker a request of its own for work.
        let next = match q.work.map(|w| st2.book.lease_batch(&wid2, w)) {
            None => None,
            Some(Ok(tiles)) => {
                let round_ending = tiles.is_empty() && st2.book.round_ending();
                Some(work_answer(&st2, tiles, true, round_ending, false))
            }
            Some(Err(e)) => {
                tracing::warn!(worker = %wid2, "no batch beside the results: {e}");
                None
            }
        };
        let keys: Vec<(String, u32, usize, u32)> =
            records.iter().map(|r| (r.job_id.to_string(), r.tile, r.pixels.len(), r.render_us)).collect();
        Ok::<_, ApiError>((keys, outcomes, next, drop))
    })
    .await??;
    let mut results = Vec::with_capacity(records.len());
    for ((job, tile, bytes, render_us), outcome) in records.into_iter().zip(outcomes) {
        let mut answer =
            ResultOutcome { job_id: job.clone(), tile, status: 200, duplicate: false, code: None, message: None };
        match outcome {
            Ok(TileOutcome::Duplicate) => answer.duplicate = true,
            Ok(TileOutcome::Stored { image_complete, round_trip, work }) => {
                let render = Some(std::time::Duration::from_micros(render_us.into()));
                st.metrics.tile_done(bytes, render, round_trip, work);
                if let Some(image) = image_complete {
                    st.spawn_assembly(job, image);
                }
            }
            Err(e) => {
                let e = ApiError::from(e);
                (answer.status, answer.code, answer.message) =
                    (e.status.as_u16(), Some(e.code.into()), Some(e.message));
            }
        }
        results.push(answer);
    }
    // The results are stored and their images assembling: now the answer may wait.
    let next = match (next, q.wait_ms) {
        // As above, a failure costs the worker a request, not its results' outcomes.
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
    Ok(Json(ResultsResponse { results, next, drop }))
}

#[utoipa::path(post, path = "/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}/failure", tag = "workers", security(("worker_secret" = [])),
    params(("wid" = String, Path, description = "The worker's id from registration"), ("job" = String, Path, description = "The job's id"), ("tile" = u32, Path, description = "The tile's index in its job")), request_body = TileFailure,
    responses(
        (status = 200, description = "Recorded; whether the job failed with it", body = FailureAnswer),
        (status = 404, description = "No such job or tile", body = ErrorBody),
        (status = 409, description = "Not this worker's tile, or the job has ended", body = ErrorBody),
    ))]
async fn report_failure(
    State(st): State<Arc<AppState>>,
    PathParams((wid, job, tile)): PathParams<(String, String, u32)>,
    JsonBody(f): JsonBody<TileFailure>,
) -> ApiResult<Json<FailureAnswer>> {
    tracing::warn!(worker = %wid, job = %job, tile, "tile failed: {:.1000}", f.error);
    let st2 = st.clone();
    // The worker's words are kept on the image (20 at most): a line's worth of each.
    let error: String = f.error.chars().take(1000).collect();
    let failed = blocking(move || st2.book.fail_tile(&wid, &job, tile, &error)).await??;
    Ok(Json(FailureAnswer { job_failed: failed }))
}
