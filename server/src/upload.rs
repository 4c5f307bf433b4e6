//! Turning an upload into an accepted job: multipart parts or an archive (tar, tar.gz,
//! zip) into a map of relative paths to bytes, with every path checked (no absolute paths,
//! no `..`, no links), every size within limits, every referenced file present, and the
//! scene parsed and built before the job is accepted.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

use serde_json::json;
use tessera_common::scene::assets::referenced_files;
use tessera_common::{load_scene, World};

use crate::error::ApiError;
use crate::job::ImageInfo;

/// The files of one job, by normalised relative path.
pub type FileMap = BTreeMap<String, Vec<u8>>;

#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest request body.
    pub max_upload_bytes: usize,
    /// Largest total size of a job's files once unpacked.
    pub max_job_bytes: u64,
    pub max_files: usize,
}

/// Normalises a relative path from an upload, rejecting anything that could escape the job.
pub fn clean_path(raw: &str) -> Result<String, ApiError> {
    let bad = |why: &str| ApiError::bad_request(format!("path `{raw}` {why}")).with_details(json!({ "path": raw }));
    let raw_norm = raw.replace('\\', "/");
    if raw_norm.starts_with('/') || raw_norm.contains(':') {
        return Err(bad("is absolute; paths must be relative to the scene"));
    }
    let mut parts = Vec::new();
    for c in Path::new(&raw_norm).components() {
        match c {
            Component::Normal(p) => parts.push(p.to_str().ok_or_else(|| bad("is not UTF-8"))?.to_string()),
            Component::CurDir => {}
            Component::ParentDir => {
                if parts.pop().is_none() {
                    return Err(bad("leaves the job through `..`; paths must stay inside it"));
                }
            }
            _ => return Err(bad("is absolute; paths must be relative to the scene")),
        }
    }
    if parts.is_empty() {
        return Err(bad("is empty"));
    }
    Ok(parts.join("/"))
}

fn add_file(
    files: &mut FileMap,
    total: &mut u64,
    limits: &Limits,
    path: String,
    bytes: Vec<u8>,
) -> Result<(), ApiError> {
    *total += bytes.len() as u64;
    if *total > limits.max_job_bytes {
        return Err(ApiError::too_large(format!(
            "the job's files exceed the limit of {} bytes once unpacked",
            limits.max_job_bytes
        )));
    }
    if files.len() >= limits.max_files {
        return Err(ApiError::too_large(format!("the job has more than {} files", limits.max_files)));
    }
    files.insert(path, bytes);
    Ok(())
}

/// Unpacks an archive by its name's ending, enforcing the limits while reading so that a
/// compressed bomb stops at the limit rather than filling the disk.
pub fn unpack_archive(name: &str, bytes: &[u8], limits: &Limits) -> Result<FileMap, ApiError> {
    let lower = name.to_ascii_lowercase();
    let mut files = FileMap::new();
    let mut total = 0u64;
    let read_limited = |r: &mut dyn Read, total: u64| -> Result<Vec<u8>, ApiError> {
        let room = limits.max_job_bytes.saturating_sub(total) + 1;
        let mut buf = Vec::new();
        r.take(room)
            .read_to_end(&mut buf)
            .map_err(|e| ApiError::bad_request(format!("archive `{name}` is corrupt: {e}")))?;
        Ok(buf)
    };
    if lower.ends_with(".zip") {
        let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
            .map_err(|e| ApiError::bad_request(format!("archive `{name}` is not a readable zip: {e}")))?;
        for i in 0..zip.len() {
            let mut f = zip.by_index(i).map_err(|e| ApiError::bad_request(format!("archive `{name}`: {e}")))?;
            if f.is_dir() {
                continue;
            }
            if f.is_symlink() {
                return Err(ApiError::bad_request(format!(
                    "archive `{name}` holds a symbolic link `{}`; links are not allowed",
                    f.name()
                )));
            }
            let path = clean_path(f.name())?;
            let data = read_limited(&mut f, total)?;
            add_file(&mut files, &mut total, limits, path, data)?;
        }
    } else if lower.ends_with(".tar") || lower.ends_with(".tar.gz") || lower.ends_with(".tgz") {
        let reader: Box<dyn Read> =
            if lower.ends_with(".tar") { Box::new(bytes) } else { Box::new(flate2::read::GzDecoder::new(bytes)) };
        let mut ar = tar::Archive::new(reader);
        let entries =
            ar.entries().map_err(|e| ApiError::bad_request(format!("archive `{name}` is not a readable tar: {e}")))?;
        for entry in entries {
            let mut e = entry.map_err(|e| ApiError::bad_request(format!("archive `{name}` is corrupt: {e}")))?;
            let kind = e.header().entry_type();
            let raw = e
                .path()
                .map_err(|er| ApiError::bad_request(format!("archive `{name}`: {er}")))?
                .to_string_lossy()
                .into_owned();
            if kind.is_dir()
                || kind.is_pax_global_extensions()
                || kind.is_pax_local_extensions()
                || kind.is_gnu_longname()
            {
                continue;
            }
            if kind.is_symlink() || kind.is_hard_link() {
                return Err(ApiError::bad_request(format!(
                    "archive `{name}` holds a link `{raw}`; links are not allowed"
                )));
            }
            if !kind.is_file() {
                return Err(ApiError::bad_request(format!(
                    "archive `{name}` holds `{raw}`, which is not a regular file"
                )));
            }
            let path = clean_path(&raw)?;
            let data = read_limited(&mut e, total)?;
            add_file(&mut files, &mut total, limits, path, data)?;
        }
    } else {
        return Err(ApiError::bad_request(format!("bundle `{name}` is not a .tar, .tar.gz, .tgz or .zip archive")));
    }
    Ok(files)
}

/// What an upload becomes once validated.
pub struct ValidatedJob {
    pub files: FileMap,
    pub scene_path: String,
    pub images: Vec<ImageInfo>,
}

/// Picks the scene XML of a bundle: the named one, or the only XML at the archive's root.
pub fn choose_scene(files: &FileMap, named: Option<&str>) -> Result<String, ApiError> {
    if let Some(n) = named {
        let p = clean_path(n)?;
        if files.contains_key(&p) {
            return Ok(p);
        }
        return Err(ApiError::unprocessable("missing_scene", format!("the bundle has no file `{p}`")));
    }
    let xmls: Vec<&String> = files.keys().filter(|k| k.to_ascii_lowercase().ends_with(".xml")).collect();
    let root: Vec<&&String> = xmls.iter().filter(|k| !k.contains('/')).collect();
    match (root.as_slice(), xmls.as_slice()) {
        ([one], _) => Ok((**one).clone()),
        ([], [one]) => Ok((*one).clone()),
        ([], []) => Err(ApiError::unprocessable("missing_scene", "the bundle holds no .xml scene")),
        _ => Err(ApiError::unprocessable(
            "ambiguous_scene",
            "the bundle holds several .xml files; name the scene with a `scene` field",
        )
        .with_details(json!({ "candidates": xmls }))),
    }
}

/// Checks the files, writes them to `work_dir`, parses and builds the scene there.
/// Runs on a blocking thread: building a large scene takes a while.
pub fn validate(files: FileMap, scene_path: String, work_dir: &Path) -> Result<ValidatedJob, ApiError> {
    let xml = files
        .get(&scene_path)
        .ok_or_else(|| ApiError::unprocessable("missing_scene", format!("no scene file `{scene_path}`")))?;
    let text = std::str::from_utf8(xml)
        .map_err(|_| ApiError::unprocessable("invalid_scene", format!("`{scene_path}` is not UTF-8 text")))?;
    let scene_dir = Path::new(&scene_path).parent().map(Path::to_path_buf).unwrap_or_default();
    let refs = referenced_files(Path::new(&scene_path), text)
        .map_err(|e| ApiError::unprocessable("invalid_scene", e.to_string()))?;
    let mut missing = Vec::new();
    for r in &refs {
        let joined = scene_dir.join(&r.path);
        let key = clean_path(&joined.to_string_lossy()).map_err(|e| {
            ApiError::unprocessable(
                "invalid_scene",
                format!("{scene_path}:{}: <{}> names `{}`: {}", r.line, r.element, r.path, e.message),
            )
        })?;
        if !files.contains_key(&key) {
            missing.push(json!({ "path": key, "line": r.line, "element": r.element }));
        }
    }
    if !missing.is_empty() {
        let names: Vec<String> = missing.iter().filter_map(|m| m["path"].as_str().map(String::from)).collect();
        return Err(ApiError::unprocessable(
            "missing_files",
            format!("the scene references files that were not uploaded: {}", names.join(", ")),
        )
        .with_details(json!({ "missing": missing })));
    }
    for (path, bytes) in &files {
        let p: PathBuf = work_dir.join(path);
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(ApiError::internal)?;
        }
        std::fs::write(&p, bytes).map_err(ApiError::internal)?;
    }
    let desc = load_scene(&work_dir.join(&scene_path))
        .map_err(|e| ApiError::unprocessable("invalid_scene", strip_dir(&e.to_string(), work_dir)))?;
    let world = World::build(&desc)
        .map_err(|e| ApiError::unprocessable("invalid_scene", strip_dir(&e.to_string(), work_dir)))?;
    let mut seen = std::collections::HashSet::new();
    let mut images = Vec::new();
    for (i, cam) in world.cameras.iter().enumerate() {
        let name = cam.image_stem().to_string();
        check_image_name(&name).map_err(|why| {
            ApiError::unprocessable(
                "invalid_scene",
                format!("camera `{}`: ImageName `{}` {why}; it must be a plain file name", cam.id, cam.image_name),
            )
            .with_details(json!({ "camera": cam.id, "image_name": cam.image_name }))
        })?;
        if !seen.insert(name.clone()) {
            return Err(ApiError::unprocessable(
                "invalid_scene",
                format!("two cameras write the image `{name}`; each camera needs its own ImageName"),
            ));
        }
        images.push(ImageInfo {
            camera: i as u32,
            camera_id: cam.id.clone(),
            image_name: cam.image_name.clone(),
            name,
            width: cam.width,
            height: cam.height,
            num_samples: cam.num_samples,
            tonemap: cam.tonemap,
        });
    }
    Ok(ValidatedJob { files, scene_path, images })
}

/// Why an image's served name (ImageName without its extension) is not a plain file
/// name, which every output path is built from.
pub fn check_image_name(name: &str) -> Result<(), &'static str> {
    if name.is_empty() || name == "." || name == ".." {
        return Err("has no file name");
    }
    if name.contains(['/', '\\']) || name.contains("..") {
        return Err("names a folder");
    }
    if name.starts_with('.') {
        return Err("starts with a dot");
    }
    if name.chars().any(char::is_control) {
        return Err("holds a control character");
    }
    if name.len() > 200 {
        return Err("is longer than 200 bytes");
    }
    Ok(())
}

/// Error messages name files as the user uploaded them, not by the server's folders.
fn strip_dir(msg: &str, dir: &Path) -> String {
    let d = format!("{}/", dir.display());
    msg.replace(&d, "")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_cannot_escape() {
        assert_eq!(clean_path("ply/./a.ply").unwrap(), "ply/a.ply");
        assert_eq!(clean_path("in/../tex/a.png").unwrap(), "tex/a.png");
        for bad in ["/etc/passwd", "../x", "a/../../b", "C:/x", ""] {
            assert!(clean_path(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn image_names_are_plain_file_names() {
        for ok in ["a", "front view", "a#1", "100%", "x.y"] {
            assert!(check_image_name(ok).is_ok(), "{ok}");
        }
        for bad in ["", "..", "/srv/x/escape", "a/b", "a\\b", "..x", ".hidden", "a\nb"] {
            assert!(check_image_name(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn zip_bomb_stops_at_the_limit() {
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut z = zip::ZipWriter::new(&mut buf);
            let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
            z.start_file("big.bin", opts).unwrap();
            std::io::Write::write_all(&mut z, &vec![0u8; 4 << 20]).unwrap();
            z.finish().unwrap();
        }
        let limits = Limits { max_upload_bytes: 1 << 30, max_job_bytes: 1 << 20, max_files: 10 };
        let e = unpack_archive("b.zip", buf.get_ref(), &limits).err().unwrap();
        assert_eq!(e.status, axum::http::StatusCode::PAYLOAD_TOO_LARGE);
    }
}
