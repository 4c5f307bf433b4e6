//! Job routes, for users: submit (the multipart form), list, view, change (priority,
//! pause), tiles, images, events, cancel, requeue, re-run and delete, and the
//! scene-assets helper the dashboard uses.

use super::*;
use crate::book::JobFilter;
use crate::error::quoted;
use crate::viewer::Look;
use tessera_tracer::output::Format;

/// The submit form, for the document only (the handler reads the parts as they stream).
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
pub(super) struct SubmitForm {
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
    /// What lists show and search (the scene file's name without its extension when not
    /// given): one line of at most 200 characters.
    #[schema(value_type = Option<String>, max_length = 200, pattern = "^[^\\u0000-\\u001f\\u007f-\\u009f\\u202a-\\u202e\\u2066-\\u2069]*$")]
    name: Option<String>,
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
    /// Every image at this many samples per pixel, whatever the scene says (as `tessera
    /// render --samples`: the same image); not with `target_error` or `time_limit`.
    samples: Option<u32>,
    /// Every camera at this many times its resolution, the view unchanged (as `tessera
    /// render --scale`), in (0, 16]: for quick looks.
    scale: Option<f32>,
    /// Render passes written as layers of each image's EXR (as `tessera render
    /// --passes`), comma-separated, each at most once; with `target_error` or
    /// `time_limit`, `spp` is each pixel's own count.
    #[schema(value_type = Option<String>, pattern = "^(albedo|normal|depth|spp)(,(albedo|normal|depth|spp)){0,3}$")]
    passes: Option<String>,
    /// `1` to denoise each image once assembled (Open Image Denoise's RT filter with the
    /// albedo and normal, prefiltered, as `tessera render --denoise`): `NAME_denoised.exr` beside the
    /// raw EXR, the PNG from it. 422 `denoiser_missing` when the server has no library.
    #[schema(value_type = Option<String>, pattern = "^(1|0|true|false)?$")]
    denoise: Option<String>,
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
pub(super) async fn submit_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    MultipartBody(mp): MultipartBody,
) -> ApiResult<impl IntoResponse> {
    let form = SubmittedForm::read(mp, &st.files().tmp_dir(), st.limits, st.config_tile_size).await?;
    let st2 = st.clone();
    let (rec, tiles_total) = blocking(move || form.accept(&st2, caller)).await??;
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
pub(super) const MAX_PAGE: usize = 1000;

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub(super) struct ListQuery {
    /// Jobs per page (100 when not given).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<usize>,
    /// The last job of the previous page (its `next`).
    after: Option<String>,
    /// Only jobs in this state.
    #[param(value_type = Option<JobState>)]
    state: Option<String>,
    /// Only jobs whose id, name or scene file holds this text (case-insensitive).
    #[param(max_length = 200)]
    search: Option<String>,
}

/// The longest `search` text a list takes, in characters.
const MAX_SEARCH_CHARS: usize = 200;

impl ListQuery {
    /// The jobs asked for, and the page's length.
    fn checked(&self) -> ApiResult<(JobFilter, usize)> {
        let state = match self.state.as_deref() {
            None | Some("") => None,
            Some(s) => Some(JobState::parse(s).ok_or_else(|| {
                ApiError::bad_request(format!(
                    "state `{}` is none of queued, running, done, failed, cancelled",
                    quoted(s)
                ))
            })?),
        };
        let limit = self.limit.unwrap_or(100);
        if !(1..=MAX_PAGE).contains(&limit) {
            return Err(ApiError::bad_request(format!("limit must be 1 to {MAX_PAGE}, got {limit}")));
        }
        // The bound is on what was sent, spaces included.
        if self.search.as_deref().is_some_and(|q| q.chars().count() > MAX_SEARCH_CHARS) {
            return Err(ApiError::bad_request(format!("search is at most {MAX_SEARCH_CHARS} characters")));
        }
        let search = self.search.as_deref().map(str::trim).filter(|q| !q.is_empty());
        Ok((JobFilter { state, search: search.map(str::to_lowercase) }, limit))
    }
}

#[utoipa::path(get, path = "/api/v1/jobs", tag = "jobs", security(("client" = [])), params(ListQuery),
    responses(
        (status = 200, description = "A page of the caller's jobs, newest first", body = JobPage,
            headers(("etag" = String, description = "Send back as If-None-Match"))),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 404, description = "`after` names no job of the caller's", body = ErrorBody),
    ))]
pub(super) async fn list_jobs(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    QueryParams(q): QueryParams<ListQuery>,
) -> ApiResult<Response> {
    let (filter, limit) = q.checked()?;
    // Pages are cached per caller: a page holds only what its caller may see. The
    // client's texts are quoted (`{:?}`), so that no `|` in them can make two keys one.
    let key = format!(
        "{}|{}|{limit}|{:?}|{}|{:?}",
        caller.owner,
        caller.admin,
        q.after.as_deref().unwrap_or(""),
        filter.state.map_or("", JobState::as_str),
        filter.search.as_deref().unwrap_or("")
    );
    let permit = st.lists.turn().await;
    // The version is read before the page is built: a change meanwhile makes the page
    // stale rather than cached as new.
    let version = st.book.jobs_version();
    let (page, etag) = match st.lists.get(&key, version) {
        Some(cached) => cached,
        None => {
            // An empty cursor is none, as an empty state is no filter.
            let after = q.after.clone().filter(|a| !a.is_empty());
            let (jobs, more) = st.book.call(move |b| b.list(&filter, after.as_deref(), limit, &caller)).await??;
            let page: JobPage = views::job_page(&jobs, more);
            let bytes = Bytes::from(serde_json::to_vec(&page).map_err(ApiError::internal)?);
            let etag = etag_of(&bytes);
            st.lists.put(key, version, bytes.clone(), etag.clone());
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
pub(super) async fn get_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    json_tagged(&headers, &views::job_view(&st.book.call(move |b| b.view(&id, &caller)).await??))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/tiles", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "Every tile of the job with its state, by image", body = tessera_proto::rest::TileMap,
            headers(("etag" = String, description = "Send back as If-None-Match"))),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
    ))]
pub(super) async fn job_tiles(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    json_tagged(&headers, &views::tile_map(&st.book.call(move |b| b.tile_map(&id, &caller)).await??))
}

/// The files a scene XML references, read from the XML alone (nothing is stored): a
/// client lists what is missing before it uploads.
#[utoipa::path(post, path = "/api/v1/scenes/assets", tag = "jobs", security(("client" = [])),
    request_body(content = String, content_type = "application/xml", description = "A scene XML"),
    responses(
        (status = 200, description = "The files the scene needs beside it", body = SceneAssets),
        (status = 422, description = "The XML does not parse (the message names the line)", body = ErrorBody),
    ))]
pub(super) async fn scene_assets(RawBody(body): RawBody) -> ApiResult<Json<SceneAssets>> {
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

/// DELETE: an active job is cancelled (200 with its view); an ended one is removed (204).
#[utoipa::path(delete, path = "/api/v1/jobs/{id}", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "The job was active and is now cancelled", body = JobView),
        (status = 204, description = "The job had ended and is now removed with its results"),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
    ))]
pub(super) async fn delete_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    let id2 = id.clone();
    let removal = st.book.call(move |b| b.cancel_or_delete(&id2, &caller)).await??;
    match removal {
        Removal::Cancelled(job) => Ok(Json(views::job_view(&job)).into_response()),
        Removal::Deleted => Ok(StatusCode::NO_CONTENT.into_response()),
    }
}

/// Changes a waiting or running job: its priority, or paused (200 with its view); an
/// ended job is 409.
#[utoipa::path(patch, path = "/api/v1/jobs/{id}", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    request_body = JobChange,
    responses(
        (status = 200, description = "Changed", body = JobView),
        (status = 400, description = "Nothing to change was named", body = ErrorBody),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
        (status = 409, description = "The job has ended", body = ErrorBody),
    ))]
pub(super) async fn change_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
    JsonBody(change): JsonBody<JobChange>,
) -> ApiResult<Json<JobView>> {
    if change.is_empty() {
        return Err(ApiError::bad_request("name what to change: priority (a whole number) or paused (true or false)"));
    }
    let job = st
        .book
        .call(move |b| {
            let mut job = None;
            if let Some(p) = change.priority {
                job = Some(b.set_priority(&id, p, &caller)?);
            }
            if let Some(paused) = change.paused {
                job = Some(b.set_paused(&id, paused, &caller)?);
            }
            Ok::<_, crate::book::BookError>(job.expect("one change at least"))
        })
        .await??;
    Ok(Json(views::job_view(&job)))
}

/// Makes a failed or cancelled job active again: its unfinished tiles are queued anew,
/// what was finished is kept (200 with its view).
#[utoipa::path(post, path = "/api/v1/jobs/{id}/requeue", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "Active again", body = JobView),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
        (status = 409, description = "The job is not failed or cancelled", body = ErrorBody),
        (status = 503, description = "Its images rendered to a target error do not fit the server's budget now", body = ErrorBody),
    ))]
pub(super) async fn requeue_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Json<JobView>> {
    let job = st.book.call(move |b| b.requeue(&id, &caller)).await??;
    Ok(Json(views::job_view(&job)))
}

/// Submits a job again as a new job: the same files, settings, priority and tiles, so its
/// images come out byte-identical to the first job's, but for images rendered for a time
/// (201 with the new job).
#[utoipa::path(post, path = "/api/v1/jobs/{id}/rerun", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 201, description = "The new job", body = SubmitAnswer),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
        (status = 503, description = "Its images rendered to a target error do not fit the server's budget now", body = ErrorBody),
    ))]
pub(super) async fn rerun_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    let of = id.clone();
    let (rec, tiles) = st.book.call(move |b| b.rerun(&id, &caller)).await??;
    tracing::info!(job = %rec.id, of = %of, tiles, "job submitted as a re-run");
    let answer = SubmitAnswer {
        id: rec.id,
        images: rec.images.iter().map(|i| i.name.clone()).collect(),
        tiles,
        warnings: rec.warnings,
    };
    Ok((StatusCode::CREATED, Json(answer)).into_response())
}

/// What happened to a job, oldest first: submitted, started, paused, tiles failed and why,
/// images written, its end (`JobEvents`).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/events", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "The job's event log", body = JobEvents),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
    ))]
pub(super) async fn job_events(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Json<JobEvents>> {
    let (events, truncated) = st.book.call(move |b| b.events(&id, &caller)).await??;
    Ok(Json(views::job_events(events, truncated)))
}

/// Cancels an active job (200 with its view); an ended job is 409 and keeps its results.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "Cancelled", body = JobView),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
        (status = 409, description = "The job has ended; its results are kept", body = ErrorBody),
    ))]
pub(super) async fn cancel_job(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Json<JobView>> {
    let job = st.book.call(move |b| b.cancel(&id, &caller)).await??;
    Ok(Json(views::job_view(&job)))
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub(super) struct ImageQuery {
    /// `1` for the tiles done so far of an unfinished image (PNG or EXR).
    preview: Option<String>,
    /// A finished image's PNG made from its EXR at this exposure, in stops (-20 to 20),
    /// instead of the scene's tone mapping: an image viewer's look at the HDR.
    exposure: Option<String>,
    /// With it (or alone): `srgb` (the default) or a power from 0.1 to 10.
    gamma: Option<String>,
    /// With an exposure or gamma: what they are applied to. `raw` (NAME.exr), `denoised`
    /// (NAME_denoised.exr, the default for a denoised image, as its PNG is made), or one
    /// of the image's render passes (`passes`), brought into [0, 1] first: `albedo` as it
    /// is, `normal` as 0.5 + 0.5·n, `depth` white at the nearest hit to black at the
    /// farthest (black where nothing was hit), `spp` over the most any pixel took.
    source: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/images/{file}", tag = "jobs", security(("client" = [])),
    params(("id" = String, Path, description = "The job's id"), ("file" = String, Path, description = "NAME.exr or NAME.png, or NAME.hdr or NAME.ppm when the scene's ImageName asked for one, and NAME_denoised.exr for a denoised image (the image's `files`)"), ImageQuery),
    responses(
        (status = 200, description = "The image (or, with `preview=1`, the tiles done so far, tone-mapped over them)",
            content(("image/png"), ("image/x-exr"), ("image/vnd.radiance"), ("image/x-portable-pixmap")),
            headers(("etag" = String, description = "Send back as If-None-Match (or If-Range)"))),
        (status = 206, description = "The byte range asked for (`Range`) of a finished image"),
        (status = 304, description = "Unchanged since the ETag sent"),
        (status = 400, description = "An exposure, gamma or source out of its range, or a source without an exposure", body = ErrorBody),
        (status = 404, description = "No such job, image or format", body = ErrorBody),
        (status = 416, description = "A range outside the image"),
        (status = 409, description = "The image is not finished (ask with `preview=1`)", body = ErrorBody),
    ))]
pub(super) async fn get_image(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    PathParams((id, file)): PathParams<(String, String)>,
    QueryParams(q): QueryParams<ImageQuery>,
) -> ApiResult<Response> {
    let (stem, ext) = file
        .rsplit_once('.')
        .ok_or_else(|| ApiError::not_found(format!("`{}`: ask for NAME.exr or NAME.png", quoted(&file))))?;
    let format = Format::of_extension(ext).ok_or_else(|| {
        ApiError::not_found(format!(
            "`{}`: images are served as .exr and .png (and .hdr or .ppm when asked)",
            quoted(&file)
        ))
    })?;
    let found = match image_lookup(&st, &id, stem, &caller).await? {
        Some(found) => found,
        // `{stem}_denoised.exr`: a denoised image's other EXR.
        None => match stem.strip_suffix("_denoised") {
            Some(raw) if format == Format::Exr => match image_lookup(&st, &id, raw, &caller).await? {
                Some(f) if f.info.denoise => {
                    if !f.assembled {
                        return Err(ApiError::conflict(format!(
                            "image `{raw}` is not finished; it is denoised once it is"
                        )));
                    }
                    let name = f.info.denoised_output().unwrap_or_default();
                    let path = st.files().output_path(&id, &name)?;
                    return serve_file(&path, &headers, format.content_type()).await;
                }
                _ => None,
            },
            _ => None,
        }
        .ok_or_else(|| ApiError::not_found(format!("job `{id}` has no image `{}`", quoted(stem))))?,
    };
    let outputs = found.info.outputs();
    let Some(output) = outputs.iter().find(|f| f.format == format) else {
        let served: Vec<&str> = outputs.iter().map(|f| f.name.as_str()).collect();
        return Err(ApiError::not_found(format!("image `{stem}` is served as {}", served.join(", "))));
    };
    let path = st.files().output_path(&id, &output.name)?;
    if let Some(look) = Look::from_query(q.exposure.as_deref(), q.gamma.as_deref())? {
        if format != Format::Png {
            return Err(ApiError::bad_request(format!(
                "exposure and gamma make a PNG from the EXR: ask for `{stem}.png?exposure=…`"
            )));
        }
        if !found.assembled {
            return Err(ApiError::conflict(format!(
                "image `{stem}` is not finished: exposure and gamma are for a finished image's EXR"
            )));
        }
        let raw = format!("{stem}.exr");
        let passes = &found.info.passes;
        let pass = q.source.as_deref().and_then(|s| passes.iter().copied().find(|p| p.name() == s));
        let source = match (q.source.as_deref(), found.info.denoised_output()) {
            // A pass is a layer of the raw EXR.
            (Some(_), _) if pass.is_some() => raw,
            (None | Some("" | "denoised"), Some(denoised)) => denoised,
            (None | Some("" | "raw"), _) => raw,
            (Some("denoised"), None) => {
                return Err(ApiError::bad_request(format!("image `{stem}` was not denoised: it has no denoised EXR")))
            }
            (Some(other), _) => {
                let mut offered = vec!["raw"];
                offered.extend(found.info.denoise.then_some("denoised"));
                offered.extend(passes.iter().map(|p| p.name()));
                return Err(ApiError::bad_request(format!(
                    "source is one of {} for image `{stem}`, not `{}`",
                    offered.join(", "),
                    quoted(other)
                )));
            }
        };
        // A finished image never changes: its look's tag holds for good.
        let shown = pass.map_or(source.as_str(), |p| p.name());
        let etag = etag_of(format!("view\n{id}\n{shown}\n{}", look.key()).as_bytes());
        if client_has(&headers, &etag) {
            return Ok(tagged(&headers, etag, format.content_type(), axum::body::Body::empty()));
        }
        let exr = st.files().output_path(&id, &source)?;
        let png = st.viewer.png(exr, &found.info, look, pass).await?;
        return Ok(tagged(&headers, etag, format.content_type(), png.into()));
    }
    if q.source.as_deref().is_some_and(|s| !s.is_empty()) {
        return Err(ApiError::bad_request(
            "source picks what an exposure or gamma is applied to (raw, denoised, or a render pass): add exposure \
             (the PNG is the denoised image's; the EXRs are NAME.exr and NAME_denoised.exr)",
        ));
    }
    if found.assembled {
        return serve_file(&path, &headers, format.content_type()).await;
    }
    if !q.preview.as_deref().is_some_and(|v| v == "1" || v == "true") {
        let how = if matches!(format, Format::Png | Format::Exr) {
            "add ?preview=1 for the tiles done so far"
        } else {
            "it is written when the image is done; the tiles done so far are served as .png or .exr with ?preview=1"
        };
        return Err(ApiError::conflict(format!("image `{stem}` is not finished; {how}")));
    }
    preview(&st, &caller, &headers, (&id, stem), format, found, &path).await
}

/// Every finished image's files as one tar, under a folder named by the job's id
/// (`{name}.exr`, `{name}.png`, and a `.hdr` or `.ppm` where ImageName asked for one).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/outputs", tag = "jobs", security(("client" = [])), params(("id" = String, Path, description = "The job's id")),
    responses(
        (status = 200, description = "A tar of the finished images' files", content_type = "application/x-tar"),
        (status = 404, description = "No such job (or not the caller's)", body = ErrorBody),
        (status = 409, description = "No image of the job is finished yet", body = ErrorBody),
    ))]
pub(super) async fn job_outputs(
    State(st): State<Arc<AppState>>,
    Extension(caller): Extension<Caller>,
    PathParams(id): PathParams<String>,
) -> ApiResult<Response> {
    let id2 = id.clone();
    let job = st.book.call(move |b| b.view(&id2, &caller)).await??;
    let mut files = Vec::new();
    for (info, _) in job.rec.images.iter().zip(&job.images).filter(|(_, p)| p.assembled) {
        for name in info.outputs().into_iter().map(|f| f.name).chain(info.denoised_output()) {
            let path = st.files().output_path(&id, &name)?;
            files.push((name, path));
        }
    }
    if files.is_empty() {
        return Err(ApiError::conflict(format!("no image of job `{id}` is finished yet")));
    }
    let disposition = format!("attachment; filename=\"{id}.tar\"");
    Ok((
        [
            (axum::http::header::CONTENT_TYPE, "application/x-tar".to_string()),
            (axum::http::header::CONTENT_DISPOSITION, disposition),
        ],
        crate::job_archive::tar_body(id, files),
    )
        .into_response())
}

/// An unfinished image's preview: the tiles done so far, as PNG or EXR. Its tag changes
/// only when a tile is done (hashed: an image name may hold characters a tag may not).
async fn preview(
    st: &Arc<AppState>,
    caller: &Caller,
    headers: &HeaderMap,
    (id, stem): (&str, &str),
    format: Format,
    found: crate::book::ImageLookup,
    output: &std::path::Path,
) -> ApiResult<Response> {
    if !matches!(format, Format::Png | Format::Exr) {
        return Err(ApiError::conflict(format!("previews are served as .png or .exr; `{stem}` is not finished")));
    }
    let content_type = format.content_type();
    let crate::book::ImageLookup { index, info, done_tiles, .. } = found;
    let etag = etag_of(format!("{id}\n{stem}\n{}\n{}", format.extension(), done_tiles.len()).as_bytes());
    if client_has(headers, &etag) {
        return Ok(tagged(headers, etag, content_type, axum::body::Body::empty()));
    }
    let (st2, job, png) = (st.clone(), id.to_string(), format == Format::Png);
    match blocking(move || st2.previews.render(st2.files(), &job, index, &info, &done_tiles, png)).await? {
        Ok(bytes) => Ok(tagged(headers, etag, content_type, bytes.into())),
        // The image may have been assembled meanwhile (its tile log goes then).
        Err(e) => match image_lookup(st, id, stem, caller).await? {
            Some(now) if now.assembled => serve_file(output, headers, content_type).await,
            _ => Err(e.into()),
        },
    }
}

/// The book's record of a job's image, as `caller` may see it.
async fn image_lookup(
    st: &AppState,
    id: &str,
    stem: &str,
    caller: &Caller,
) -> ApiResult<Option<crate::book::ImageLookup>> {
    let (id, stem, caller) = (id.to_string(), stem.to_string(), caller.clone());
    Ok(st.book.call(move |b| b.image(&id, &stem, &caller)).await??)
}
