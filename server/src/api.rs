//! The HTTP API under /api/v1: jobs for users, work and results for workers, bundles for
//! both. Handlers are thin: extract, call the scheduler or the store, map the result.

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Multipart, Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use tessera_common::wire::*;

use crate::assemble;
use crate::error::ApiError;
use crate::scheduler::{Completion, Job};
use crate::store::{sha256_hex, JobRecord, JobState};
use crate::tiles::plan_tiles;
use crate::upload::{choose_scene, clean_path, unpack_archive, validate, FileMap};
use crate::AppState;

type ApiResult<T> = Result<T, ApiError>;

/// Every route of the API, in one place.
pub fn router(state: Arc<AppState>) -> Router {
    let limit = state.limits.max_upload_bytes;
    Router::new()
        .route("/", get(dashboard))
        .route("/api/v1/health", get(|| async { Json(json!({ "ok": true })) }))
        .route("/api/v1/jobs", post(submit_job).get(list_jobs))
        .route("/api/v1/jobs/{id}", get(get_job).delete(cancel_job))
        .route("/api/v1/jobs/{id}/images/{file}", get(get_image))
        .route("/api/v1/bundles/{hash}", get(get_bundle))
        .route("/api/v1/workers", post(register_worker))
        .route("/api/v1/workers/{wid}/work", post(request_work))
        .route("/api/v1/workers/{wid}/heartbeat", post(heartbeat))
        .route("/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}", put(upload_tile))
        .route("/api/v1/workers/{wid}/jobs/{job}/tiles/{tile}/failure", post(report_failure))
        .fallback(|| async { ApiError::not_found("no such route") })
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}

async fn dashboard() -> Html<&'static str> {
    Html(include_str!("dashboard.html"))
}

fn now_unix() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs() as i64).unwrap_or(0)
}

fn new_job_id(seq: i64) -> String {
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let h = sha256_hex(format!("{seq}-{nanos}-{}", std::process::id()).as_bytes());
    format!("j{seq}-{}", &h[..10])
}

fn multipart_err(e: axum::extract::multipart::MultipartError) -> ApiError {
    let status = e.status();
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("the upload exceeds the limit: {}", e.body_text()))
    } else {
        ApiError::bad_request(format!("malformed multipart upload: {}", e.body_text()))
    }
}

/// A canonical tar of the job's files: the same files always give the same bundle hash.
fn bundle_tar(files: &FileMap) -> anyhow::Result<Vec<u8>> {
    let mut b = tar::Builder::new(Vec::new());
    for (path, bytes) in files {
        let mut h = tar::Header::new_gnu();
        h.set_size(bytes.len() as u64);
        h.set_mode(0o644);
        h.set_mtime(0);
        h.set_cksum();
        b.append_data(&mut h, path, bytes.as_slice())?;
    }
    Ok(b.into_inner()?)
}

async fn submit_job(State(st): State<Arc<AppState>>, mut mp: Multipart) -> ApiResult<impl IntoResponse> {
    let mut files = FileMap::new();
    let mut scene_file: Option<String> = None;
    let mut scene_field: Option<String> = None;
    let mut bundle: Option<(String, Bytes)> = None;
    let mut priority = 0i64;
    let mut tile_size = st.config_tile_size;
    while let Some(field) = mp.next_field().await.map_err(multipart_err)? {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        match (name.as_str(), file_name) {
            ("scene", Some(f)) => {
                let p = clean_path(&f)?;
                let data = field.bytes().await.map_err(multipart_err)?;
                files.insert(p.clone(), data.to_vec());
                scene_file = Some(p);
            }
            ("scene", None) => scene_field = Some(field.text().await.map_err(multipart_err)?),
            ("assets", Some(f)) => {
                let p = clean_path(&f)?;
                let data = field.bytes().await.map_err(multipart_err)?;
                files.insert(p, data.to_vec());
            }
            ("bundle", Some(f)) => bundle = Some((f, field.bytes().await.map_err(multipart_err)?)),
            ("priority", None) => {
                let t = field.text().await.map_err(multipart_err)?;
                priority = t
                    .trim()
                    .parse()
                    .map_err(|_| ApiError::bad_request(format!("priority must be an integer, got `{t}`")))?;
            }
            ("tile_size", None) => {
                let t = field.text().await.map_err(multipart_err)?;
                tile_size = t
                    .trim()
                    .parse()
                    .map_err(|_| ApiError::bad_request(format!("tile_size must be a whole number, got `{t}`")))?;
            }
            (other, _) => {
                return Err(ApiError::bad_request(format!(
                    "unexpected form field `{other}` (expected scene, assets, bundle, priority, tile_size)"
                )))
            }
        }
    }
    let limits = st.limits;
    let scene_path = match bundle {
        Some((name, bytes)) => {
            if scene_file.is_some() || !files.is_empty() {
                return Err(ApiError::bad_request("send either a bundle or scene and assets parts, not both"));
            }
            files = tokio::task::spawn_blocking(move || unpack_archive(&name, &bytes, &limits))
                .await
                .map_err(ApiError::internal)??;
            choose_scene(&files, scene_field.as_deref())?
        }
        None => {
            scene_file.ok_or_else(|| ApiError::bad_request("the upload has no `scene` file part and no `bundle`"))?
        }
    };
    let total: u64 = files.values().map(|v| v.len() as u64).sum();
    if total > limits.max_job_bytes {
        return Err(ApiError::too_large(format!("the job's files exceed the limit of {} bytes", limits.max_job_bytes)));
    }

    let store = st.store.clone();
    let work = tempfile::Builder::new().prefix("upload-").tempdir_in(store.tmp_dir()).map_err(ApiError::internal)?;
    let work_path = work.path().to_path_buf();
    let validated = tokio::task::spawn_blocking(move || validate(files, scene_path, &work_path))
        .await
        .map_err(ApiError::internal)??;
    drop(work);

    let st2 = st.clone();
    let (rec, tiles) = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
        let store = &st2.store;
        let mut manifest = Vec::new();
        for (path, bytes) in &validated.files {
            manifest.push((path.clone(), store.put_blob(bytes)?));
        }
        let bundle = store.put_blob(&bundle_tar(&validated.files)?)?;
        let _guard = st2.submit_lock.lock().unwrap_or_else(|e| e.into_inner());
        let seq = store.next_seq()?;
        let rec = JobRecord {
            id: new_job_id(seq),
            seq,
            created_unix: now_unix(),
            priority,
            state: JobState::Queued,
            error: None,
            bundle,
            scene_path: validated.scene_path,
            images: validated.images,
        };
        let tiles = plan_tiles(&rec.images, tile_size);
        store.insert_job(&rec, &manifest, &tiles)?;
        Ok((rec, tiles))
    })
    .await
    .map_err(ApiError::internal)??;
    let body = json!({
        "id": rec.id,
        "images": rec.images.iter().map(|i| i.name.clone()).collect::<Vec<_>>(),
        "tiles": tiles.len(),
    });
    tracing::info!(job = %rec.id, tiles = tiles.len(), "job accepted");
    st.sched().add_job(rec, tiles);
    Ok((StatusCode::CREATED, Json(body)))
}

fn job_json(j: &Job, now: Instant) -> Value {
    let images: Vec<Value> = j
        .rec
        .images
        .iter()
        .zip(&j.images)
        .map(|(info, p)| {
            let elapsed = match (p.finished_after, p.first_tile_at) {
                (Some(d), _) => d.as_secs_f64(),
                (None, Some(t)) => now.duration_since(t).as_secs_f64(),
                _ => 0.0,
            };
            let frac = if p.work_total > 0 { p.work_done as f64 / p.work_total as f64 } else { 0.0 };
            let eta = if p.assembled {
                Some(0.0)
            } else if frac > 0.0 && !j.rec.state.is_final() {
                Some(elapsed * (1.0 - frac) / frac)
            } else {
                None
            };
            json!({
                "name": info.name,
                "image_name": info.image_name,
                "camera": info.camera_id,
                "width": info.width,
                "height": info.height,
                "samples": info.num_samples,
                "tiles_done": p.tiles_done,
                "tiles_total": p.tiles_total,
                "progress": frac,
                "done": p.assembled,
                "elapsed_s": elapsed,
                "eta_s": eta,
                "errors": p.errors,
            })
        })
        .collect();
    let done: u32 = j.images.iter().map(|i| i.tiles_done).sum();
    let total: u32 = j.images.iter().map(|i| i.tiles_total).sum();
    json!({
        "id": j.rec.id,
        "state": j.rec.state.as_str(),
        "priority": j.rec.priority,
        "created": j.rec.created_unix,
        "scene": j.rec.scene_path,
        "error": j.rec.error,
        "tiles_done": done,
        "tiles_total": total,
        "images": images,
    })
}

async fn list_jobs(State(st): State<Arc<AppState>>) -> Json<Value> {
    let s = st.sched();
    let now = Instant::now();
    let mut jobs: Vec<&Job> = s.jobs.values().collect();
    jobs.sort_by_key(|j| std::cmp::Reverse(j.rec.seq));
    Json(json!({ "jobs": jobs.iter().map(|j| job_json(j, now)).collect::<Vec<_>>() }))
}

async fn get_job(State(st): State<Arc<AppState>>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    let s = st.sched();
    let j = s.jobs.get(&id).ok_or_else(|| ApiError::not_found(format!("no job `{id}`")))?;
    Ok(Json(job_json(j, Instant::now())))
}

async fn cancel_job(State(st): State<Arc<AppState>>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    let changed = st.sched().cancel(&id).ok_or_else(|| ApiError::not_found(format!("no job `{id}`")))?;
    if changed {
        st.store.set_job_state(&id, JobState::Cancelled, None)?;
    }
    let s = st.sched();
    Ok(Json(job_json(&s.jobs[&id], Instant::now())))
}

#[derive(Deserialize)]
struct ImageQuery {
    preview: Option<String>,
}

async fn get_image(
    State(st): State<Arc<AppState>>,
    Path((id, file)): Path<(String, String)>,
    Query(q): Query<ImageQuery>,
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
    let (info, assembled, done_tiles) = {
        let s = st.sched();
        let j = s.jobs.get(&id).ok_or_else(|| ApiError::not_found(format!("no job `{id}`")))?;
        let (ii, info) = j
            .rec
            .images
            .iter()
            .enumerate()
            .find(|(_, i)| i.name == stem)
            .ok_or_else(|| ApiError::not_found(format!("job `{id}` has no image `{stem}`")))?;
        let done: Vec<_> = j
            .tiles
            .iter()
            .filter(|t| t.rec.image == ii as u32 && t.state == crate::scheduler::TileState::Done)
            .map(|t| t.rec)
            .collect();
        (info.clone(), j.images[ii].assembled, done)
    };
    let store = st.store.clone();
    let asked_hdr = info.image_name.to_ascii_lowercase().ends_with(".hdr");
    if ext == "hdr" && !asked_hdr {
        return Err(ApiError::not_found(format!(
            "image `{stem}` was not asked for as .hdr; its HDR result is {stem}.exr"
        )));
    }
    let bytes = if assembled {
        let p = store.output_path(&id, &format!("{stem}.{ext}"));
        tokio::fs::read(&p).await.map_err(|e| ApiError::internal(format!("{}: {e}", p.display())))?
    } else if preview && ext == "hdr" {
        return Err(ApiError::conflict(format!("previews are served as .png or .exr; `{stem}` is not finished")));
    } else if preview {
        let png = ext == "png";
        tokio::task::spawn_blocking(move || {
            if png {
                assemble::preview_png(&store, &id, &info, &done_tiles)
            } else {
                assemble::preview_exr(&store, &id, &info, &done_tiles)
            }
        })
        .await
        .map_err(ApiError::internal)??
    } else {
        return Err(ApiError::conflict(format!(
            "image `{stem}` is not finished; add ?preview=1 for the tiles done so far"
        )));
    };
    Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response())
}

async fn get_bundle(State(st): State<Arc<AppState>>, Path(hash): Path<String>) -> ApiResult<Response> {
    if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(ApiError::bad_request("a bundle is named by its SHA-256 in hex"));
    }
    let p = st.store.blob_path(&hash);
    let bytes = tokio::fs::read(&p).await.map_err(|_| ApiError::not_found(format!("no bundle `{hash}`")))?;
    Ok(([(header::CONTENT_TYPE, "application/x-tar")], bytes).into_response())
}

async fn register_worker(State(st): State<Arc<AppState>>, Json(req): Json<RegisterRequest>) -> Json<RegisterResponse> {
    let mut s = st.sched();
    let id = s.register(req.hostname, req.threads, Instant::now());
    Json(RegisterResponse { worker_id: id, lease_ms: s.lease.as_millis() as u64 })
}

fn unknown_worker(wid: &str) -> ApiError {
    ApiError::new(
        StatusCode::UNAUTHORIZED,
        "unknown_worker",
        format!("worker `{wid}` is not registered; register again"),
    )
}

async fn request_work(State(st): State<Arc<AppState>>, Path(wid): Path<String>) -> ApiResult<Json<WorkResponse>> {
    let (next, started) = {
        let mut s = st.sched();
        if !s.knows_worker(&wid) {
            return Err(unknown_worker(&wid));
        }
        match s.next_tile(&wid, Instant::now()) {
            Some((a, started)) => (Some(a), started),
            None => (None, false),
        }
    };
    match next {
        Some(a) => {
            if started {
                st.store.set_job_state(&a.job_id, JobState::Running, None)?;
            }
            Ok(Json(WorkResponse::Tile(a)))
        }
        None => Ok(Json(WorkResponse::Idle { retry_ms: 200 })),
    }
}

async fn heartbeat(
    State(st): State<Arc<AppState>>,
    Path(wid): Path<String>,
    Json(req): Json<HeartbeatRequest>,
) -> ApiResult<Json<HeartbeatResponse>> {
    let mut s = st.sched();
    if !s.knows_worker(&wid) {
        return Err(unknown_worker(&wid));
    }
    let drop = s.heartbeat(&wid, &req.tiles, Instant::now());
    Ok(Json(HeartbeatResponse { drop }))
}

async fn upload_tile(
    State(st): State<Arc<AppState>>,
    Path((wid, job, tile)): Path<(String, String, u32)>,
    body: Bytes,
) -> ApiResult<Json<Value>> {
    let check = st.sched().check_result(&job, tile, body.len());
    let rec = match check.map_err(|m| ApiError::new(StatusCode::CONFLICT, "tile_refused", m))? {
        Completion::AlreadyDone => return Ok(Json(json!({ "accepted": true, "duplicate": true }))),
        Completion::Accept(rec) => rec,
    };
    let store = st.store.clone();
    let (job2, body2) = (job.clone(), body.clone());
    tokio::task::spawn_blocking(move || store.save_tile(&job2, rec.index, &body2))
        .await
        .map_err(ApiError::internal)??;
    let complete = st.sched().mark_done(&job, tile, &wid);
    if let Some(image) = complete {
        st.spawn_assembly(job.clone(), image);
    }
    Ok(Json(json!({ "accepted": true, "duplicate": false })))
}

async fn report_failure(
    State(st): State<Arc<AppState>>,
    Path((wid, job, tile)): Path<(String, String, u32)>,
    Json(f): Json<TileFailure>,
) -> ApiResult<Json<Value>> {
    tracing::warn!(worker = %wid, job = %job, tile, "tile failed: {}", f.error);
    let failed = st.sched().fail_tile(&wid, &job, tile, &f.error);
    if let Some(msg) = &failed {
        st.store.set_job_state(&job, JobState::Failed, Some(msg))?;
    }
    Ok(Json(json!({ "job_failed": failed.is_some() })))
}
