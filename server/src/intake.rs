//! One intake for new jobs. `SubmittedForm::read` streams a submission's multipart form
//! into a typed value: the files received under the limits (or an archive unpacked
//! under them), the scene chosen, every option parsed and checked. `accept` then
//! validates the scene (one parse: its outline, cameras and references), holds the job
//! to the caps, stores its bundle and commits it to the book.

use axum::http::StatusCode;
use serde_json::json;
use std::path::Path;

use crate::book::Submission;
use crate::credentials::Caller;
use crate::error::{blocking, too_slow, ApiError};
use crate::job::{AdaptiveSpec, JobRecord};
use crate::state::AppState;
use crate::tiles::check_caps;
use crate::upload::{choose_scene, clean_path, validate, Limits, Upload};

type ApiResult<T> = Result<T, ApiError>;

/// A submission as its form gave it: the files on disk and what was asked of them.
pub struct SubmittedForm {
    pub upload: Upload,
    /// The scene's path within the upload.
    pub scene_path: String,
    /// The `name` field; `None`: the scene file's stem.
    pub name: Option<String>,
    pub priority: i64,
    pub tile_size: u32,
    /// Refuse a scene with warnings.
    pub strict: bool,
    /// Render to a target error or for a time, and the samples cap of that.
    pub adaptive: Option<AdaptiveSpec>,
    pub max_samples: Option<u32>,
    /// Every image at this many samples per pixel (`tessera render --samples`).
    pub samples: Option<u32>,
    /// Every camera at this many times its resolution (`tessera render --scale`).
    pub scale: Option<f32>,
    /// Render passes for every image (`tessera render --passes`).
    pub passes: Vec<tessera_tracer::passes::Pass>,
    /// Denoise each image after assembly (`denoise`).
    pub denoise: bool,
}

impl SubmittedForm {
    /// Reads the form as it streams: `scene` + `assets` file parts, or a `bundle`
    /// archive (with the scene's path as a `scene` text field when it holds several),
    /// and the option fields. Every size is checked as bytes arrive.
    pub async fn read(
        mut mp: axum::extract::Multipart,
        tmp_dir: &Path,
        limits: Limits,
        default_tile_size: u32,
    ) -> ApiResult<SubmittedForm> {
        let mut up = Upload::new(tmp_dir, limits)?;
        let mut scene_file: Option<String> = None;
        let mut scene_field: Option<String> = None;
        let mut bundle: Option<String> = None;
        let mut priority = 0i64;
        let mut job_name = None;
        let mut tile_size = default_tile_size;
        let mut tile_size_given = false;
        let mut strict = false;
        let (mut target_error, mut time_limit, mut max_samples) = (None, None, None);
        let (mut samples, mut scale) = (None, None);
        let mut passes = Vec::new();
        let mut denoise = false;
        // A setting given twice is refused, not taken last-wins: the two cannot both hold.
        let mut settings_seen: Vec<String> = Vec::new();
        while let Some(mut field) = mp.next_field().await.map_err(multipart_err)? {
            let name = field.name().unwrap_or("").to_string();
            let file_name = field.file_name().map(str::to_string);
            if file_name.is_none() {
                if settings_seen.contains(&name) {
                    return Err(ApiError::bad_request(format!("the form gives `{name}` twice")));
                }
                settings_seen.push(name.clone());
            }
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
                ("name", None) => job_name = checked_name(&small_text(field, "name").await?)?,
                ("priority", None) => {
                    let t = small_text(field, "priority").await?;
                    priority = t
                        .trim()
                        .parse()
                        .map_err(|_| ApiError::bad_request(format!("priority must be an integer, got `{t}`")))?;
                }
                ("strict", None) => strict = flag_field(field, "strict").await?,
                ("tile_size", None) => {
                    let t = small_text(field, "tile_size").await?;
                    tile_size_given = true;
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
                    max_samples =
                        Some(number_field(field, "max_samples", &rule, |v: &u32| (2..=cap).contains(v)).await?);
                }
                ("samples", None) => {
                    let top = tessera_tracer::scene::desc::MAX_SAMPLES;
                    let rule = format!("a whole number from 1 to {top}");
                    samples = Some(number_field(field, "samples", &rule, |v: &u32| (1..=top).contains(v)).await?);
                }
                ("scale", None) => {
                    let top = tessera_tracer::scene::desc::MAX_SCALE;
                    let rule = format!("a number in (0, {top}]");
                    scale = Some(number_field(field, "scale", &rule, |v: &f32| *v > 0.0 && *v <= top).await?);
                }
                ("passes", None) => {
                    let list = small_text(field, "passes").await?;
                    passes = tessera_tracer::passes::parse_passes(&list)
                        .map_err(|e| ApiError::bad_request(format!("passes: {e}")))?;
                }
                ("denoise", None) => denoise = flag_field(field, "denoise").await?,
                (other, _) => {
                    return Err(ApiError::bad_request(format!(
                        "unexpected form field `{other}` (expected scene, assets, bundle, name, priority, tile_size, \
                         target_error, time_limit, max_samples, samples, scale, passes, denoise, strict)"
                    )))
                }
            }
        }
        let adaptive = (target_error.is_some() || time_limit.is_some()).then(|| AdaptiveSpec {
            target_error: target_error.unwrap_or(0.0),
            time_limit_s: time_limit,
            ray_counts: true,
        });
        if adaptive.is_some() && samples.is_some() {
            return Err(ApiError::bad_request(
                "samples fixes every pixel's count; a render to target_error or time_limit takes max_samples",
            ));
        }
        if adaptive.is_some() && tile_size_given {
            // Such an image is cut by its error grid, round by round: a tile side given
            // would be dropped without a word.
            return Err(ApiError::bad_request(
                "tile_size does not apply to a render to target_error or time_limit: its tiles are runs of \
                 its error grid's 32-pixel blocks, sized by each round's work; leave tile_size out",
            ));
        }
        if adaptive.is_none() && max_samples.is_some() {
            return Err(ApiError::bad_request(
                "max_samples caps a render to target_error or time_limit; give one of them",
            ));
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
        Ok(SubmittedForm {
            upload: up,
            scene_path,
            name: job_name,
            priority,
            tile_size,
            strict,
            adaptive,
            max_samples,
            samples,
            scale,
            passes,
            denoise,
        })
    }

    /// Validates, caps, stores and commits the job (blocking: it parses, hashes and
    /// commits); the job's record and its tiles.
    pub fn accept(self, st: &AppState, caller: Caller) -> ApiResult<(JobRecord, u64)> {
        let SubmittedForm {
            upload: up,
            scene_path,
            name,
            priority,
            tile_size,
            strict,
            adaptive,
            max_samples,
            samples,
            scale,
            passes,
            denoise,
        } = self;
        let mut validated = validate(&up, scene_path)?;
        // As `tessera render --scale --samples` changes the scene's cameras, so that the
        // farm's image is that render's, to the bit.
        for i in &mut validated.images {
            if let Some(s) = scale {
                let (w, h) = tessera_tracer::scene::desc::scaled_resolution(i.width, i.height, s);
                (i.width, i.height, i.scale) = (w, h, Some(s));
            }
            if let Some(n) = samples {
                i.num_samples = n;
            }
            i.passes = passes.clone();
            i.denoise = denoise;
        }
        if denoise {
            // `STEM_denoised.exr` must not be another camera's output.
            let names = validated.images.iter().map(|i| i.image_name.as_str());
            if let Some(name) = tessera_tracer::output::denoised_name_clash(names) {
                return Err(ApiError::bad_request(format!(
                    "denoise would write `{name}`, which another camera's image is named; rename one"
                )));
            }
            // Refused now, not at the assembly after the render: the server cannot denoise.
            st.denoiser
                .get()
                .map_err(|e| ApiError::unprocessable("denoiser_missing", format!("the server's denoiser: {e}")))?;
        }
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
        let bound = check_caps(&validated.images, tile_size, &st.caps)?;
        let upload_bytes = up.total_bytes();
        let files = up.file_map();
        let packed = st.files().store_bundle(&files)?;
        let sub = Submission {
            name: name.unwrap_or_else(|| crate::job::default_name(&validated.scene_path)),
            priority,
            owner: caller.owner,
            bundle: packed.hash.clone(),
            scene_path: validated.scene_path,
            images: validated.images,
            warnings: validated.warnings,
            files: packed.files.into_iter().map(|(p, h, _)| (p, h)).collect(),
            tile_size,
            upload_bytes,
        };
        let dir = st.book.files_arc();
        let (rec, tiles_total) =
            st.book.call_blocking(move |b| b.submit(sub, || dir.store_bundle(&files).map(drop)))??;
        // An image rendered to a target error is planned a round at a time: `bound` is
        // the most its rounds can add up to.
        debug_assert!(tiles_total <= bound);
        // `up` (the received files) is removed here: the bundle is the one copy kept.
        drop(up);
        Ok((rec, tiles_total))
    }
}

/// A job's `name` field (`error::checked_label`); empty means the scene file's stem.
fn checked_name(text: &str) -> ApiResult<Option<String>> {
    let name = crate::error::checked_label("name", text)?;
    Ok((!name.is_empty()).then_some(name))
}

fn multipart_err(e: axum::extract::multipart::MultipartError) -> ApiError {
    if crate::body_pace::is_too_slow(&e) {
        return too_slow(e.body_text());
    }
    let status = e.status();
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("the upload exceeds the limit: {}", e.body_text()))
    } else {
        ApiError::bad_request(format!("malformed multipart upload: {}", e.body_text()))
    }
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
/// A yes-or-no field: `1` or `true`, `0`, `false` or empty.
async fn flag_field(field: axum::extract::multipart::Field<'_>, name: &str) -> ApiResult<bool> {
    match small_text(field, name).await?.trim() {
        "1" | "true" => Ok(true),
        "0" | "false" | "" => Ok(false),
        other => Err(ApiError::bad_request(format!("{name} must be 1 or 0, got `{other}`"))),
    }
}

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
