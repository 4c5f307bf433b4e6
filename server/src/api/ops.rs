//! Operations routes: health, the OpenAPI document, the dashboard page, metrics, and
//! the workers: their list, and an admin's drain, disable and removal.

use super::*;
use crate::error::{checked_label, quoted};

/// What a client needs to know before it calls anything else: whether job routes need a
/// token, and whether the server is exposed without tokens (`--insecure`).
#[utoipa::path(get, path = "/api/v1/health", tag = "operations",
    responses((status = 200, description = "The server is up; whether job routes need a token", body = Health),
        (status = 503, description = "A standby: another server owns the store (200 with `?live`)", body = Health)))]
pub(super) async fn health(State(st): State<Arc<AppState>>) -> Json<Health> {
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
pub(super) async fn openapi_json(
    Extension(doc): Extension<Arc<utoipa::openapi::OpenApi>>,
) -> Json<Arc<utoipa::openapi::OpenApi>> {
    Json(doc)
}

#[utoipa::path(get, path = "/", tag = "operations",
    responses((status = 200, description = "The dashboard (one page, no build step)", content_type = "text/html", body = String)))]
pub(super) async fn dashboard() -> Html<&'static str> {
    Html(include_str!("../dashboard.html"))
}

/// Prometheus' scrape: the metrics token, or the admin token.
#[utoipa::path(get, path = "/metrics", tag = "operations", security(("metrics" = []), ("admin" = [])),
    responses((status = 200, description = "Prometheus' text format (`tessera_*`)", content_type = "application/openmetrics-text", body = String)))]
pub(super) async fn metrics(State(st): State<Arc<AppState>>) -> ApiResult<Response> {
    let counts = st.book.call(|b| b.counts()).await?;
    let text = st.metrics.render(&counts, st.disk.look());
    Ok(([(header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], text).into_response())
}

#[utoipa::path(get, path = "/api/v1/workers", tag = "operations", security(("admin" = [])),
    responses((status = 200, description = "The workers registered now", body = Vec<WorkerView>)))]
pub(super) async fn list_workers(State(st): State<Arc<AppState>>) -> ApiResult<Json<Vec<WorkerView>>> {
    Ok(Json(st.book.call(|b| b.workers()).await?.iter().map(views::worker_view).collect()))
}

/// A worker the admin names: unknown is 404 here (to a worker's own calls it is 401,
/// which tells the worker to register again).
fn admin_refusal(e: crate::book::BookError) -> ApiError {
    match e {
        BookError::Refused(Refusal::UnknownWorker(w)) => ApiError::not_found(format!("no worker `{}`", quoted(&w))),
        e => e.into(),
    }
}

/// Makes a worker active, draining (no new tiles; those it holds it finishes) or
/// disabled (no tiles; those it held are queued again at once), with the reason kept.
#[utoipa::path(put, path = "/api/v1/workers/{wid}/state", tag = "operations", security(("admin" = [])),
    params(("wid" = String, Path, description = "The worker's id")),
    request_body = WorkerChange,
    responses(
        (status = 200, description = "The worker as it is now", body = WorkerView),
        (status = 400, description = "The reason is not one line of at most 200 characters", body = ErrorBody),
        (status = 404, description = "No such worker", body = ErrorBody),
    ))]
pub(super) async fn set_worker_state(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    JsonBody(change): JsonBody<WorkerChange>,
) -> ApiResult<Json<WorkerView>> {
    let reason = checked_label("reason", &change.reason)?;
    let w = st.book.call(move |b| b.set_worker_mode(&wid, change.state, &reason)).await?.map_err(admin_refusal)?;
    Ok(Json(views::worker_view(&w)))
}

/// Removes a worker, as if it signed off: the tiles it held are queued again. One that
/// is still running registers again as a new worker (disable it to keep it idle).
#[utoipa::path(post, path = "/api/v1/workers/{wid}/remove", tag = "operations", security(("admin" = [])),
    params(("wid" = String, Path, description = "The worker's id")),
    request_body = WorkerRemoval,
    responses(
        (status = 204, description = "Removed"),
        (status = 400, description = "The reason is not one line of at most 200 characters", body = ErrorBody),
        (status = 404, description = "No such worker", body = ErrorBody),
    ))]
pub(super) async fn remove_worker(
    State(st): State<Arc<AppState>>,
    PathParams(wid): PathParams<String>,
    JsonBody(removal): JsonBody<WorkerRemoval>,
) -> ApiResult<StatusCode> {
    let reason = checked_label("reason", &removal.reason)?;
    st.book.call(move |b| b.remove_worker(&wid, &reason)).await?.map_err(admin_refusal)?;
    Ok(StatusCode::NO_CONTENT)
}
