//! Turning an upload into checked files on disk: multipart parts or an archive (tar,
//! tar.gz, zip) are streamed into a temporary folder under the data folder's `tmp/`,
//! every path checked (no absolute paths, no `..`, no links, no duplicates), every size
//! counted against the limits as it arrives (and an archive's unpacked size against its
//! own size), so memory never follows what a client sends. Then the scene's XML is
//! parsed (without its meshes' contents), its referenced files checked present and its
//! cameras read: what a job needs, not the whole world.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Component, Path, PathBuf};

use serde_json::json;
use tessera_tracer::output::image_stem;
use tessera_tracer::scene::image_cost::{check_costs, image_costs};
use tessera_tracer::scene::ply::check_ply_header;
use tessera_tracer::scene::{parse_scene_outline, SceneWarning};

use crate::error::{quoted, ApiError};
use crate::job::ImageInfo;

#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest request body.
    pub max_upload_bytes: usize,
    /// Largest total size of a job's files once unpacked.
    pub max_job_bytes: u64,
    pub max_files: usize,
    /// Largest scene XML (it is parsed in memory).
    pub max_scene_bytes: u64,
    /// How many times its own size an archive may unpack to (past `RATIO_FLOOR`).
    pub max_unpack_ratio: u64,
    /// Bytes the scene's images may take decoded, in all (`image_cost`).
    pub max_texture_bytes: u64,
}

/// Unpacked bytes an archive may reach whatever its ratio: small archives of text
/// compress far better than the ratio allows, and cost nothing.
const RATIO_FLOOR: u64 = 64 << 20;

/// Normalises a relative path from an upload, rejecting anything that could escape the job.
/// Longest file or folder name in a job, in bytes (the common file systems' limit).
pub const MAX_NAME_BYTES: usize = 255;
/// Longest path in a job, in bytes.
pub const MAX_PATH_BYTES: usize = 1024;

pub fn clean_path(raw: &str) -> Result<String, ApiError> {
    let bad = |why: &str| {
        ApiError::bad_request(format!("path `{}` {why}", quoted(raw))).with_details(json!({ "path": quoted(raw) }))
    };
    if raw.len() > MAX_PATH_BYTES {
        return Err(bad(&format!("is {} bytes long; the limit is {MAX_PATH_BYTES}", raw.len())));
    }
    let raw_norm = raw.replace('\\', "/");
    if raw_norm.starts_with('/') || raw_norm.contains(':') {
        return Err(bad("is absolute; paths must be relative to the scene"));
    }
    if raw_norm.chars().any(char::is_control) {
        return Err(bad("holds a control character"));
    }
    // Names are taken literally; one that looks percent-encoded (`%2e%2e%2f`) is a client
    // that meant something else.
    if raw_norm.as_bytes().windows(3).any(|w| w[0] == b'%' && w[1].is_ascii_hexdigit() && w[2].is_ascii_hexdigit()) {
        return Err(bad("looks percent-encoded; send the file's plain name"));
    }
    let mut parts = Vec::new();
    for c in Path::new(&raw_norm).components() {
        match c {
            Component::Normal(p) => {
                let p = p.to_str().ok_or_else(|| bad("is not UTF-8"))?;
                // Longer names fail to be created (ENAMETOOLONG): refuse them as the
                // client's error, not the server's.
                if p.len() > MAX_NAME_BYTES {
                    return Err(bad(&format!("has a name of {} bytes; the limit is {MAX_NAME_BYTES}", p.len())));
                }
                parts.push(p.to_string())
            }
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

/// An upload being received: its files under a temporary folder, removed when dropped.
pub struct Upload {
    dir: tempfile::TempDir,
    /// Relative path → size.
    files: BTreeMap<String, u64>,
    /// Each path in NFC and lower case → the path: two that differ only in case or Unicode
    /// form are refused, and so are a file and a folder that do (ordered, for the folder's
    /// look-up).
    folded: BTreeMap<String, String>,
    total: u64,
    limits: Limits,
    /// While an archive unpacks: its own size, for the ratio limit.
    archive_size: Option<u64>,
}

impl Upload {
    pub fn new(tmp: &Path, limits: Limits) -> Result<Upload, ApiError> {
        let dir = tempfile::Builder::new().prefix("upload-").tempdir_in(tmp).map_err(ApiError::internal)?;
        std::fs::create_dir(dir.path().join("files")).map_err(ApiError::internal)?;
        Ok(Upload { dir, files: BTreeMap::new(), folded: BTreeMap::new(), total: 0, limits, archive_size: None })
    }

    pub fn path_of(&self, rel: &str) -> PathBuf {
        self.dir.path().join("files").join(rel)
    }

    /// A scratch file beside the job's files (an archive being received).
    pub fn scratch(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    pub fn contains(&self, rel: &str) -> bool {
        self.files.contains_key(rel)
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    /// Every file: relative path → where it is.
    pub fn file_map(&self) -> BTreeMap<String, PathBuf> {
        self.files.keys().map(|k| (k.clone(), self.path_of(k))).collect()
    }

    pub fn total_bytes(&self) -> u64 {
        self.total
    }

    /// Starts a new file at `rel` (already cleaned); returns where to write it.
    pub fn begin_file(&mut self, rel: &str) -> Result<PathBuf, ApiError> {
        if self.files.contains_key(rel) {
            return Err(
                ApiError::bad_request(format!("the upload holds `{rel}` twice")).with_details(json!({ "path": rel }))
            );
        }
        if self.files.len() >= self.limits.max_files {
            return Err(ApiError::too_large(format!("the job has more than {} files", self.limits.max_files)));
        }
        let p = self.path_of(rel);
        // A file and a folder of the same name (`a` and `a/b`) cannot both be. Looked up
        // in the ordered map, not by a scan of every name: a scan made an archive of
        // 20,000 files take 49 s.
        let folder = format!("{rel}/");
        let files_below = self
            .files
            .range::<str, _>((std::ops::Bound::Included(folder.as_str()), std::ops::Bound::Unbounded))
            .next()
            .is_some_and(|(k, _)| k.starts_with(&folder));
        let file_above = rel.match_indices('/').any(|(i, _)| self.files.contains_key(&rel[..i]));
        if files_below || file_above {
            return Err(ApiError::bad_request(format!("`{rel}` is both a file and a folder in the upload")));
        }
        // A worker on a file system that ignores case (macOS, Windows) would keep one of
        // the two, and render another scene than the one uploaded.
        // macOS's file systems also take `é` as one character or two as one name.
        let lower = icu_normalizer::ComposingNormalizerBorrowed::new_nfc().normalize(rel).to_lowercase();
        let lower_folder = format!("{lower}/");
        let below = self
            .folded
            .range::<str, _>((std::ops::Bound::Included(lower_folder.as_str()), std::ops::Bound::Unbounded))
            .next()
            .filter(|(k, _)| k.starts_with(&lower_folder));
        let above = lower.match_indices('/').find_map(|(i, _)| self.folded.get(&lower[..i]));
        if let Some(other) = self.folded.get(&lower).or(below.map(|(_, v)| v)).or(above) {
            return Err(ApiError::bad_request(format!(
                "the upload holds `{other}` and `{rel}`, whose names differ only in case or Unicode form: a \
                 worker on a file system that ignores them (macOS, Windows) would keep one of them; rename one"
            ))
            .with_details(json!({ "path": rel, "other": other })));
        }
        // Windows drops a name's trailing dots and spaces: `a.ply.` would be `a.ply` there.
        if let Some(part) = rel.split('/').find(|p| p.ends_with('.') || p.ends_with(' ')) {
            return Err(ApiError::bad_request(format!(
                "`{rel}`: the name `{part}` ends with a dot or a space, which Windows drops; rename it"
            )));
        }
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(ApiError::internal)?;
        }
        self.files.insert(rel.to_string(), 0);
        self.folded.insert(rel.to_lowercase(), rel.to_string());
        Ok(p)
    }

    /// Counts `n` more bytes of the file `rel` against the limits.
    pub fn add_bytes(&mut self, rel: &str, n: u64) -> Result<(), ApiError> {
        self.total += n;
        *self.files.get_mut(rel).expect("begun") += n;
        if self.total > self.limits.max_job_bytes {
            return Err(ApiError::too_large(format!(
                "the job's files exceed the limit of {} MiB once unpacked (--max-job-mb)",
                self.limits.max_job_bytes >> 20
            )));
        }
        if let Some(size) = self.archive_size {
            if self.total > RATIO_FLOOR && self.total > size.saturating_mul(self.limits.max_unpack_ratio) {
                return Err(ApiError::too_large(format!(
                    "the archive unpacks to more than {} times its size (--max-unpack-ratio)",
                    self.limits.max_unpack_ratio
                )));
            }
        }
        Ok(())
    }

    /// Writes a file from a reader, counting as it goes.
    fn copy_in(&mut self, rel: &str, r: &mut dyn Read, archive: &str) -> Result<(), ApiError> {
        let p = self.begin_file(rel)?;
        let mut f = File::create(&p).map_err(ApiError::internal)?;
        let mut buf = vec![0u8; 1 << 16];
        loop {
            let n =
                r.read(&mut buf).map_err(|e| ApiError::bad_request(format!("archive `{archive}` is corrupt: {e}")))?;
            if n == 0 {
                break;
            }
            self.add_bytes(rel, n as u64)?;
            f.write_all(&buf[..n]).map_err(ApiError::internal)?;
        }
        Ok(())
    }

    /// Unpacks an archive (by its name's ending) into the upload, streaming each entry to
    /// disk with the limits checked as it goes, so a bomb stops at the first limit.
    pub fn unpack_archive(&mut self, archive: &Path, name: &str) -> Result<(), ApiError> {
        let lower = name.to_ascii_lowercase();
        let file = File::open(archive).map_err(ApiError::internal)?;
        self.archive_size = Some(file.metadata().map_err(ApiError::internal)?.len());
        let r = self.unpack(file, name, &lower);
        self.archive_size = None;
        r
    }

    fn unpack(&mut self, file: File, name: &str, lower: &str) -> Result<(), ApiError> {
        // The name decides the reader; bytes of another kind are said as such, not as
        // the wrong reader's noise.
        let wanted = if lower.ends_with(".zip") {
            Some(ArchiveKind::Zip)
        } else if lower.ends_with(".tar.gz") || lower.ends_with(".tgz") {
            Some(ArchiveKind::Gzip)
        } else if lower.ends_with(".tar") {
            Some(ArchiveKind::Tar)
        } else {
            None
        };
        if let Some(wanted) = wanted {
            let found = ArchiveKind::of(&file);
            // A tar of the oldest form has no magic: its own reader judges it.
            let unsure = found.is_none() && wanted == ArchiveKind::Tar;
            if found != Some(wanted) && !unsure {
                let what = found.map_or("none of zip, gzip or tar", ArchiveKind::words);
                return Err(ApiError::bad_request(format!(
                    "archive `{name}` is named {} but its bytes are {what}",
                    wanted.words()
                )));
            }
        }
        if lower.ends_with(".zip") {
            let entries = zip_entry_count(&file);
            let mut zip = zip::ZipArchive::new(file)
                .map_err(|e| ApiError::bad_request(format!("archive `{name}` is not a readable zip: {e}")))?;
            // The reader keeps one entry a name (the last): a count short of the
            // directory's own means a path twice, which a tar or the form refuses too.
            if entries.is_some_and(|n| n != zip.len()) {
                return Err(ApiError::bad_request(format!(
                    "archive `{name}` holds the same path twice ({} entries, {} names)",
                    entries.unwrap_or(0),
                    zip.len()
                )));
            }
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
                self.copy_in(&path, &mut f, name)?;
            }
        } else if lower.ends_with(".tar") || lower.ends_with(".tar.gz") || lower.ends_with(".tgz") {
            let reader: Box<dyn Read> = if lower.ends_with(".tar") {
                Box::new(std::io::BufReader::new(file))
            } else {
                Box::new(flate2::read::GzDecoder::new(std::io::BufReader::new(file)))
            };
            let mut ar = tar::Archive::new(reader);
            let entries = ar
                .entries()
                .map_err(|e| ApiError::bad_request(format!("archive `{name}` is not a readable tar: {e}")))?;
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
                self.copy_in(&path, &mut e, name)?;
            }
        } else {
            return Err(ApiError::bad_request(format!("bundle `{name}` is not a .tar, .tar.gz, .tgz or .zip archive")));
        }
        Ok(())
    }
}

/// The most scene warnings a job keeps.
pub const MAX_WARNINGS_KEPT: usize = 50;

/// What an upload becomes once validated.
pub struct ValidatedJob {
    pub scene_path: String,
    pub images: Vec<ImageInfo>,
    /// The scene reader's warnings, naming the scene as uploaded.
    pub warnings: Vec<SceneWarning>,
}

/// Picks the scene XML of a bundle: the named one, or the only XML at the archive's root.
pub fn choose_scene(up: &Upload, named: Option<&str>) -> Result<String, ApiError> {
    if let Some(n) = named {
        let p = clean_path(n)?;
        if up.contains(&p) {
            return Ok(p);
        }
        return Err(ApiError::unprocessable("missing_scene", format!("the bundle has no file `{p}`")));
    }
    let xmls: Vec<&String> = up.files.keys().filter(|k| k.to_ascii_lowercase().ends_with(".xml")).collect();
    let root: Vec<&&String> = xmls.iter().filter(|k| !k.contains('/')).collect();
    match (root.as_slice(), xmls.as_slice()) {
        ([one], _) => Ok((**one).clone()),
        ([], [one]) => Ok((*one).clone()),
        ([], []) => Err(ApiError::unprocessable("missing_scene", "the bundle holds no .xml scene")),
        _ => Err(ApiError::unprocessable(
            "ambiguous_scene",
            format!(
                "the bundle holds several .xml files; name the scene with a `scene` field (`tessera submit \
                 --scene-in-archive PATH`): {}{}",
                xmls.iter().take(10).map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
                if xmls.len() > 10 { format!(" and {} more", xmls.len() - 10) } else { String::new() }
            ),
        )
        .with_details(json!({ "candidates": xmls }))),
    }
}

/// What an archive's first bytes say it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ArchiveKind {
    Zip,
    Gzip,
    Tar,
}

impl ArchiveKind {
    fn of(mut file: &File) -> Option<ArchiveKind> {
        use std::io::{Seek, SeekFrom};
        let mut head = [0u8; 512];
        let n = file.read(&mut head).ok()?;
        file.seek(SeekFrom::Start(0)).ok()?;
        let head = &head[..n];
        if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
            Some(ArchiveKind::Zip)
        } else if head.starts_with(&[0x1f, 0x8b]) {
            Some(ArchiveKind::Gzip)
        } else if head.get(257..262) == Some(b"ustar") {
            Some(ArchiveKind::Tar)
        } else {
            None
        }
    }

    fn words(self) -> &'static str {
        match self {
            ArchiveKind::Zip => "a zip",
            ArchiveKind::Gzip => "a gzip (a .tar.gz or .tgz)",
            ArchiveKind::Tar => "a tar",
        }
    }
}

/// The entries a zip's end-of-central-directory record counts, when it says (not a
/// zip64 archive's 0xFFFF, nor a record with a comment past what is read).
fn zip_entry_count(mut file: &File) -> Option<usize> {
    use std::io::{Seek, SeekFrom};
    const RECORD: u64 = 22;
    let len = file.metadata().ok()?.len();
    // The record ends the file, after a comment of at most 64 KiB.
    let tail = len.min(RECORD + 0xFFFF);
    file.seek(SeekFrom::Start(len - tail)).ok()?;
    let mut buf = vec![0u8; tail as usize];
    file.read_exact(&mut buf).ok()?;
    file.seek(SeekFrom::Start(0)).ok()?;
    let at = buf.windows(4).rposition(|w| w == b"PK\x05\x06")?;
    let total = u16::from_le_bytes(buf.get(at + 10..at + 12)?.try_into().ok()?);
    (total != 0xFFFF).then_some(total as usize)
}

/// Checks a received upload: the scene's XML parses (meshes are not read), every file
/// it references is there, no feature it uses is one the tracer does not render, and its
/// cameras name distinct, plain images. Runs on a blocking thread.
pub fn validate(up: &Upload, scene_path: String) -> Result<ValidatedJob, ApiError> {
    let scene_size = *up
        .files
        .get(&scene_path)
        .ok_or_else(|| ApiError::unprocessable("missing_scene", format!("no scene file `{scene_path}`")))?;
    if scene_size > up.limits.max_scene_bytes {
        return Err(ApiError::too_large(format!(
            "the scene XML `{scene_path}` is {} MiB, above the limit of {} MiB (--max-scene-mb)",
            scene_size >> 20,
            up.limits.max_scene_bytes >> 20
        )));
    }
    let xml = std::fs::read(up.path_of(&scene_path)).map_err(ApiError::internal)?;
    let text = std::str::from_utf8(&xml)
        .map_err(|_| ApiError::unprocessable("invalid_scene", format!("`{scene_path}` is not UTF-8 text")))?;
    // One reading of the XML (its meshes not read): the scene's outline, its errors and
    // warnings, and the files it names. Parsed where the files are, so that errors
    // naming assets resolve; the folder is stripped from messages again.
    let root = up.dir.path().join("files");
    let desc = parse_scene_outline(&root.join(&scene_path), text)
        .map_err(|e| ApiError::unprocessable("invalid_scene", strip_dir(&e.to_string(), &root)))?;
    let scene_dir = Path::new(&scene_path).parent().map(Path::to_path_buf).unwrap_or_default();
    let mut missing = Vec::new();
    for r in &desc.assets {
        let joined = scene_dir.join(&r.path);
        let key = clean_path(&joined.to_string_lossy()).map_err(|e| {
            ApiError::unprocessable(
                "invalid_scene",
                format!("{scene_path}:{}: <{}> names `{}`: {}", r.line, r.element, r.path, e.message),
            )
        })?;
        if !up.contains(&key) {
            missing.push(json!({ "path": key, "line": r.line, "element": r.element }));
        }
    }
    // Meshes are not read here, but a PLY header that claims more than its file holds is
    // refused now rather than on every worker.
    for (rel, _) in up.files.iter().filter(|(k, _)| k.to_ascii_lowercase().ends_with(".ply")) {
        check_ply_header(&up.path_of(rel))
            .map_err(|e| ApiError::unprocessable("invalid_mesh", strip_dir(&e.to_string(), &root)))?;
    }
    if !missing.is_empty() {
        let names: Vec<String> = missing.iter().filter_map(|m| m["path"].as_str().map(String::from)).collect();
        return Err(ApiError::unprocessable(
            "missing_files",
            format!("the scene references files that were not uploaded: {}", names.join(", ")),
        )
        .with_details(json!({ "missing": missing })));
    }
    // Read from the images' headers: what workers would decode.
    let costs =
        image_costs(&desc).map_err(|e| ApiError::unprocessable("invalid_scene", strip_dir(&e.to_string(), &root)))?;
    check_costs(&desc, &costs, up.limits.max_texture_bytes).map_err(|e| {
        ApiError::unprocessable("images_too_large", strip_dir(&e.to_string(), &root))
            .with_details(json!({ "flag": "--max-texture-mb", "limit_mb": up.limits.max_texture_bytes >> 20 }))
    })?;
    if !desc.unsupported.is_empty() {
        return Err(ApiError::unprocessable(
            "unsupported_feature",
            format!("{scene_path}: not rendered yet: {}", desc.unsupported.join("; ")),
        ));
    }
    if desc.cameras.is_empty() {
        return Err(ApiError::unprocessable("invalid_scene", format!("{scene_path}: the scene has no camera")));
    }
    let mut seen = std::collections::HashSet::new();
    let mut images = Vec::new();
    for (i, cam) in desc.cameras.iter().enumerate() {
        let name = image_stem(&cam.image_name).to_string();
        // ImageName itself, not only its stem: `../up.png` has the stem `up`.
        check_image_name(&cam.image_name).and_then(|()| check_image_name(&name)).map_err(|why| {
            ApiError::unprocessable(
                "invalid_scene",
                format!(
                    "camera `{}`: ImageName `{}` {why}; it must be a plain file name",
                    quoted(&cam.id),
                    quoted(&cam.image_name)
                ),
            )
            .with_details(json!({ "camera": quoted(&cam.id), "image_name": quoted(&cam.image_name) }))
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
            adaptive: None,
            scale: None,
            passes: Vec::new(),
            denoise: false,
        });
    }
    // Kept on the job and answered in every view of it: a scene of many unknown names
    // keeps the first MAX_WARNINGS_KEPT, and a last one says how many more there were.
    let total = desc.warnings.len();
    let mut warnings: Vec<SceneWarning> = desc
        .warnings
        .into_iter()
        .take(MAX_WARNINGS_KEPT)
        .map(|w| SceneWarning { file: scene_path.clone(), ..w })
        .collect();
    if total > MAX_WARNINGS_KEPT {
        warnings.push(SceneWarning {
            file: scene_path.clone(),
            line: 0,
            element: "Scene".into(),
            message: format!("{} more warnings not kept", total - MAX_WARNINGS_KEPT),
            suggestion: None,
        });
    }
    Ok(ValidatedJob { scene_path, images, warnings })
}

/// Why an image's served name (ImageName without its extension) is not a plain file
/// name, which every output path is built from.
pub fn check_image_name(name: &str) -> Result<(), &'static str> {
    if name.is_empty() || name == "." || name == ".." {
        return Err("has no file name");
    }
    // `b..hdr` is a plain name: only a separator (or `.`/`..` alone) names a folder.
    if name.contains(['/', '\\']) {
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
        for ok in ["a", "front view", "a#1", "100%", "x.y", "b..hdr", "b."] {
            assert!(check_image_name(ok).is_ok(), "{ok}");
        }
        for bad in ["", "..", "/srv/x/escape", "a/b", "a\\b", "..x", ".hidden", "a\nb"] {
            assert!(check_image_name(bad).is_err(), "{bad:?}");
        }
    }

    /// A job of at most 1 MiB unpacked, 10 files.
    fn small_limits() -> Limits {
        Limits {
            max_upload_bytes: 1 << 30,
            max_job_bytes: 1 << 20,
            max_files: 10,
            max_scene_bytes: 1 << 20,
            max_unpack_ratio: 100,
            max_texture_bytes: 1 << 30,
        }
    }

    #[test]
    fn zip_bomb_stops_at_the_limit() {
        let d = tempfile::tempdir().unwrap();
        let archive = d.path().join("b.zip");
        {
            let mut z = zip::ZipWriter::new(File::create(&archive).unwrap());
            let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
            z.start_file("big.bin", opts).unwrap();
            std::io::Write::write_all(&mut z, &vec![0u8; 4 << 20]).unwrap();
            z.finish().unwrap();
        }
        let limits = small_limits();
        let mut up = Upload::new(d.path(), limits).unwrap();
        let e = up.unpack_archive(&archive, "b.zip").err().unwrap();
        assert_eq!(e.status, axum::http::StatusCode::PAYLOAD_TOO_LARGE);
        assert!(up.total_bytes() <= (1 << 20) + (1 << 16), "stopped at the limit, not after it");
    }

    /// A zip whose directory names one path twice: the reader keeps the last, so the
    /// count is what tells (a tar or the form says so by the path).
    #[test]
    fn a_zip_holding_a_path_twice_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let archive = d.path().join("twice.zip");
        let mut bytes = Vec::new();
        {
            let mut z = zip::ZipWriter::new(std::io::Cursor::new(&mut bytes));
            for (name, body) in [("scene.xml", "first"), ("scene.xmm", "second")] {
                z.start_file(name, zip::write::SimpleFileOptions::default()).unwrap();
                std::io::Write::write_all(&mut z, body.as_bytes()).unwrap();
            }
            z.finish().unwrap();
        }
        // The second name made the first, in its local header and in the directory.
        let mut i = 0;
        while let Some(at) = bytes[i..].windows(9).position(|w| w == b"scene.xmm") {
            bytes[i + at + 8] = b'l';
            i += at + 9;
        }
        std::fs::write(&archive, &bytes).unwrap();
        let limits = small_limits();
        let mut up = Upload::new(d.path(), limits).unwrap();
        let e = up.unpack_archive(&archive, "twice.zip").expect_err("a path twice is refused");
        assert_eq!(e.status, axum::http::StatusCode::BAD_REQUEST);
        assert!(e.message.contains("the same path twice (2 entries, 1 names)"), "{}", e.message);
    }

    /// An archive whose bytes are of another kind than its name says is told so.
    #[test]
    fn an_archive_named_for_another_kind_says_what_it_is() {
        let d = tempfile::tempdir().unwrap();
        let zipped = d.path().join("a.zip");
        {
            let mut z = zip::ZipWriter::new(File::create(&zipped).unwrap());
            z.start_file("s.xml", zip::write::SimpleFileOptions::default()).unwrap();
            std::io::Write::write_all(&mut z, b"<Scene/>").unwrap();
            z.finish().unwrap();
        }
        let gz = d.path().join("s.xml.gz");
        let mut enc = flate2::write::GzEncoder::new(File::create(&gz).unwrap(), flate2::Compression::default());
        std::io::Write::write_all(&mut enc, b"<Scene/>").unwrap();
        enc.finish().unwrap();
        let limits = small_limits();
        for (file, named, says) in [
            (&zipped, "b.tar", "is named a tar but its bytes are a zip"),
            (&zipped, "b.tgz", "is named a gzip (a .tar.gz or .tgz) but its bytes are a zip"),
            (&gz, "b.zip", "is named a zip but its bytes are a gzip"),
            (&gz, "b.tar", "is named a tar but its bytes are a gzip"),
        ] {
            let mut up = Upload::new(d.path(), limits).unwrap();
            let e = up.unpack_archive(file, named).expect_err(named);
            assert!(e.message.contains(says), "{named}: {}", e.message);
        }
    }

    #[test]
    fn duplicate_and_clashing_names_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let limits = Limits {
            max_upload_bytes: 1 << 30,
            max_job_bytes: 1 << 30,
            max_files: 10,
            max_scene_bytes: 1 << 20,
            max_unpack_ratio: 100,
            max_texture_bytes: 1 << 30,
        };
        let mut up = Upload::new(d.path(), limits).unwrap();
        up.begin_file("a/b.ply").unwrap();
        assert!(up.begin_file("a/b.ply").is_err());
        assert!(up.begin_file("a").is_err());
        assert!(up.begin_file("a/b.ply/c").is_err());
        // Neighbours in the map's order are not clashes.
        up.begin_file("a0").unwrap();
        up.begin_file("a.ply").unwrap();
        up.begin_file("a/b.plz").unwrap();
        assert!(up.begin_file("a0/x").is_err());
        up.begin_file("x/y/z").unwrap();
        assert!(up.begin_file("x/y").is_err() && up.begin_file("x").is_err() && up.begin_file("x/y/z/w").is_err());
        // Names that differ only in case clash on the file systems of some workers.
        up.begin_file("Box.ply").unwrap();
        let e = up.begin_file("box.ply").expect_err("Box.ply and box.ply");
        assert!(e.message.contains("`Box.ply` and `box.ply`, whose names differ only in case"), "{}", e.message);
        assert!(up.begin_file("A/B.PLY").is_err(), "a/b.ply in other case");
        // A file and a folder of one name but for case, either way round.
        assert!(up.begin_file("PLY").is_ok());
        assert!(up.begin_file("ply/x").unwrap_err().message.contains("`PLY` and `ply/x`"));
        assert!(up.begin_file("x/Y").unwrap_err().message.contains("differ only in case"), "x/y/z is a file below");
        // `é` as one character (NFC) and as `e` with a combining accent (NFD).
        up.begin_file("caf\u{e9}.png").unwrap();
        assert!(up.begin_file("cafe\u{301}.png").unwrap_err().message.contains("Unicode form"));
        for name in ["box.ply.", "box.ply ", "dir./a"] {
            assert!(up.begin_file(name).unwrap_err().message.contains("ends with a dot or a space"), "{name}");
        }
    }
}
