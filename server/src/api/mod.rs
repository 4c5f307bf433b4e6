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
    AssetView, ErrorBody, Health, JobChange, JobEvents, JobPage, JobState, JobView, SceneAssets, SubmitAnswer,
    WorkerChange, WorkerRemoval, WorkerView,
};
use tessera_proto::wire::*;
use tessera_tracer::scene::referenced_files;

use crate::auth;
use crate::book::{BookError, Refusal, Removal, TileOutcome, TileResult};
use crate::credentials::Caller;
use crate::error::{blocking, method_not_allowed, ApiError, JsonBody, MultipartBody, PathParams, QueryParams, RawBody};
use crate::files::{is_sha256_hex, sha256_hex};
use crate::intake::SubmittedForm;
use crate::openapi::{add_shared_errors, ApiDoc};
use crate::state::AppState;
use crate::tiles::MAX_TILE_BYTES;

mod cache;
mod jobs;
mod ops;
mod views;
mod workers;

use cache::{client_has, etag_of, json_tagged, serve_file, tagged};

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

/// The request log: a line per answer with method, path, status, latency and request
/// id. Errors (5xx) at `error`; refusals (4xx) and the rest at `debug` (workers and
/// pollers make thousands a second, and a deleted job's workers are refused tile by
/// tile: `RUST_LOG=tower_http=debug` shows them), except that a status repeated
/// `REPEATED` times within a minute says so once at `warn` (`Repeats`).
pub fn with_request_log(app: Router) -> Router {
    use tower_http::request_id::{PropagateRequestIdLayer, SetRequestIdLayer};
    let header = axum::http::HeaderName::from_static("x-request-id");
    let repeats = Arc::new(Repeats::default());
    let trace = tower_http::trace::TraceLayer::new_for_http()
        .make_span_with(|req: &axum::http::Request<axum::body::Body>| {
            let id = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("-");
            tracing::info_span!("request", id = %id, method = %req.method(), path = %req.uri().path())
        })
        .on_response(
            move |res: &axum::http::Response<axum::body::Body>, latency: std::time::Duration, _: &tracing::Span| {
                let (status, ms) = (res.status().as_u16(), latency.as_secs_f64() * 1e3);
                if res.status().is_server_error() {
                    tracing::error!(status, latency_ms = ms, "answered");
                } else {
                    // Under tower_http's target, so that `RUST_LOG=tower_http=debug` shows
                    // every answer beside its layer's own lines.
                    tracing::debug!(target: "tower_http::trace::on_response", status, latency_ms = ms, "answered");
                    if res.status().is_client_error() && repeats.count(status) {
                        tracing::warn!(
                            status,
                            "{REPEATED} requests answered {status} within a minute (RUST_LOG=tower_http=debug shows each)"
                        );
                    }
                }
            },
        );
    // The last layer runs first: the id is set, the request traced, the id copied onto
    // the answer.
    app.layer(PropagateRequestIdLayer::new(header.clone()))
        .layer(trace)
        .layer(SetRequestIdLayer::new(header, RequestIds::default()))
}

/// How many answers of one status within a minute make a `warn` line.
const REPEATED: u32 = 10;

/// Refusals by status within the current minute.
#[derive(Default)]
struct Repeats(std::sync::Mutex<(Option<std::time::Instant>, std::collections::HashMap<u16, u32>)>);

impl Repeats {
    /// Counts an answer; true when it is its status's `REPEATED`th this minute.
    fn count(&self, status: u16) -> bool {
        let mut g = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let (since, counts) = &mut *g;
        if since.is_none_or(|t| t.elapsed() >= std::time::Duration::from_secs(60)) {
            *since = Some(std::time::Instant::now());
            counts.clear();
        }
        let n = counts.entry(status).or_default();
        *n += 1;
        *n == REPEATED
    }
}

/// Every route of the API, in one place, each registered with its OpenAPI annotation
/// (`routes!`): the document served at /api/v1/openapi.json is what this serves.
pub fn router(state: Arc<AppState>) -> Router {
    let (app, doc) = documented(state.clone());
    // The viewer reads the document from its own documented route, relative to the
    // viewer's page so that it loads under a proxy's path prefix too.
    let swagger = utoipa_swagger_ui::SwaggerUi::new("/api/docs").config(
        utoipa_swagger_ui::Config::new(["../v1/openapi.json"]).persist_authorization(true).validator_url("none"),
    );
    app.merge(swagger)
        .layer(Extension(Arc::new(doc)))
        .fallback(|| async { ApiError::not_found("no such route") })
        .method_not_allowed_fallback(method_not_allowed)
        .layer(from_fn_with_state(state.clone(), auth::same_origin))
        .layer(from_fn_with_state(state.clone(), count_request))
        .layer(DefaultBodyLimit::max(state.limits.max_upload_bytes))
        .with_state(state)
}

/// Counts every answer, refusals included, by route group and status.
async fn count_request(
    State(st): State<Arc<AppState>>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let route = crate::metrics::route_group(req.uri().path());
    let res = next.run(req).await;
    st.metrics.request(route, res.status().as_u16());
    res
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
        .routes(routes!(jobs::submit_job, jobs::list_jobs))
        .routes(limited(routes!(jobs::get_job, jobs::delete_job, jobs::change_job), MAX_JSON_BYTES))
        .routes(routes!(jobs::cancel_job))
        .routes(routes!(jobs::requeue_job))
        .routes(routes!(jobs::rerun_job))
        .routes(routes!(jobs::job_events))
        .routes(routes!(jobs::job_outputs))
        .routes(routes!(jobs::job_tiles))
        .routes(routes!(jobs::get_image))
        // The XML alone, read in memory: the scene limit (--max-scene-mb) bounds it.
        .routes(limited(routes!(jobs::scene_assets), state.limits.max_scene_bytes as usize))
        .route_layer(from_fn_with_state(state.clone(), auth::refuse_jobs_when_disk_low))
        .route_layer(from_fn_with_state(state.clone(), auth::require_client));
    let admin = OpenApiRouter::new()
        .routes(routes!(ops::list_workers))
        .routes(limited(routes!(ops::set_worker_state), MAX_JSON_BYTES))
        .routes(limited(routes!(ops::remove_worker), MAX_JSON_BYTES))
        .route_layer(from_fn_with_state(state.clone(), auth::require_admin));
    let scrape = OpenApiRouter::new()
        .routes(routes!(ops::metrics))
        .route_layer(from_fn_with_state(state.clone(), auth::require_scrape));
    // Registration: the worker token, before the body.
    let registration = OpenApiRouter::new()
        .routes(limited(routes!(workers::register_worker), MAX_JSON_BYTES))
        .route_layer(from_fn_with_state(state.clone(), auth::require_registration));
    // Worker routes after registration: the bearer is that worker's own secret.
    let worker = OpenApiRouter::new()
        .routes(routes!(workers::sign_off))
        .routes(limited(routes!(workers::request_work), MAX_JSON_BYTES))
        .routes(limited(routes!(workers::heartbeat), MAX_JSON_BYTES))
        // A tile body is refused past the largest tile before it is read whole.
        .routes(limited(routes!(workers::upload_tile), MAX_TILE_BYTES))
        // A batch carries at most the largest tile's bytes of pixels, and its records' heads.
        .routes(limited(routes!(workers::upload_results), MAX_RESULTS_BYTES))
        .routes(limited(routes!(workers::report_failure), MAX_JSON_BYTES))
        .route_layer(from_fn_with_state(state.clone(), auth::require_worker));
    let (app, mut doc) = OpenApiRouter::with_openapi(<ApiDoc as utoipa::OpenApi>::openapi())
        .routes(routes!(ops::dashboard))
        .routes(routes!(ops::health))
        .routes(routes!(ops::openapi_json))
        // Bundles go to workers and owners: the handler tells which.
        .routes(routes!(workers::get_bundle))
        .merge(jobs)
        .merge(registration)
        .merge(admin)
        .merge(scrape)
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
                    Refusal::NotWanted { .. } => ApiError::new(StatusCode::CONFLICT, "tile_not_wanted", msg),
                    Refusal::TileDone { .. } => ApiError::new(StatusCode::CONFLICT, "tile_done", msg),
                    Refusal::ImageIncomplete { .. } => ApiError::conflict(msg),
                    Refusal::Assembling(_) => ApiError::new(StatusCode::CONFLICT, "assembling", msg),
                    Refusal::WorkerDisabled(_) => ApiError::new(StatusCode::CONFLICT, "worker_disabled", msg),
                    Refusal::NotRequeueable { .. } => ApiError::new(StatusCode::CONFLICT, "not_requeueable", msg),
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
