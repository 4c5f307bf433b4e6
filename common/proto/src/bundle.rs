//! A job's bundle: its files as one canonical tar (paths in order, regular files only,
//! no times or owners), named by its SHA-256. The server packs it from a checked upload;
//! a worker fetches it by that hash, verifies it and unpacks it. Both stream: neither
//! holds a bundle in memory.

use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Read, Write};
use std::path::{Component, Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("bundle {expected} arrived with hash {got}")]
    HashMismatch { expected: String, got: String },
    #[error("bundle entry `{0}` is not a plain relative file")]
    BadEntry(String),
    #[error("{what}: {source}")]
    Io { what: String, source: io::Error },
}

fn io_err(what: impl Into<String>) -> impl FnOnce(io::Error) -> BundleError {
    let what = what.into();
    move |source| BundleError::Io { what, source }
}

pub fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hashes what passes through it.
struct Hashing<T> {
    inner: T,
    hasher: Sha256,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl<R: Read> Read for Hashing<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
}

/// A packed bundle: its hash, and each file's path, SHA-256 and size.
#[derive(Debug, Clone, PartialEq)]
pub struct Packed {
    pub hash: String,
    pub files: Vec<(String, String, u64)>,
}

/// Writes the bundle of `files` (relative path → the file on disk) to `out`. The same
/// files always give the same bytes, so the same hash.
pub fn pack<W: Write>(files: &BTreeMap<String, PathBuf>, out: W) -> Result<(Packed, W), BundleError> {
    let mut builder = tar::Builder::new(Hashing { inner: out, hasher: Sha256::new() });
    let mut listed = Vec::with_capacity(files.len());
    for (rel, path) in files {
        let f = File::open(path).map_err(io_err(format!("cannot read {}", path.display())))?;
        let size = f.metadata().map_err(io_err(format!("cannot read {}", path.display())))?.len();
        let mut h = tar::Header::new_gnu();
        h.set_size(size);
        h.set_mode(0o644);
        h.set_mtime(0);
        h.set_entry_type(tar::EntryType::Regular);
        let mut reader = Hashing { inner: f.take(size), hasher: Sha256::new() };
        builder.append_data(&mut h, rel, &mut reader).map_err(io_err(format!("cannot pack {rel}")))?;
        listed.push((rel.clone(), hex(&reader.hasher.finalize()), size));
    }
    let hashing = builder.into_inner().map_err(io_err("cannot finish the bundle"))?;
    Ok((Packed { hash: hex(&hashing.hasher.finalize()), files: listed }, hashing.inner))
}

/// Whether a bundle path is plain: relative, no `..`, no root or prefix.
fn plain(path: &Path) -> bool {
    path.components().all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
        && path.components().any(|c| matches!(c, Component::Normal(_)))
}

/// Unpacks the bundle downloaded to `archive` into `cache/{expected}` once its hash is
/// checked (a download resumed across attempts is hashed whole here). Returns the folder.
pub fn unpack(archive: &Path, expected: &str, cache: &Path) -> Result<PathBuf, BundleError> {
    let what = || format!("cannot read {}", archive.display());
    let mut file = File::open(archive).map_err(io_err(what()))?;
    let mut hashing = Hashing { inner: io::sink(), hasher: Sha256::new() };
    io::copy(&mut file, &mut hashing).map_err(io_err(what()))?;
    check_hash(expected, hashing.hasher)?;
    unpack_checked(File::open(archive).map_err(io_err(what()))?, expected, cache)
}

fn check_hash(expected: &str, hasher: Sha256) -> Result<(), BundleError> {
    let got = hex(&hasher.finalize());
    if got != expected {
        return Err(BundleError::HashMismatch { expected: expected.to_string(), got });
    }
    Ok(())
}

/// Unpacks a bundle whose hash was checked into a temporary folder (regular files at
/// plain paths only) and renames it into `cache/{expected}`, so that a worker killed
/// midway never leaves a bundle that looks complete.
fn unpack_checked(file: File, expected: &str, cache: &Path) -> Result<PathBuf, BundleError> {
    let dest = cache.join(expected);
    std::fs::create_dir_all(cache).map_err(io_err(format!("cannot create {}", cache.display())))?;
    let unpack_dir = tempfile::Builder::new()
        .prefix(".unpack-")
        .tempdir_in(cache)
        .map_err(io_err(format!("cannot create a folder in {}", cache.display())))?;
    let mut ar = tar::Archive::new(file);
    for entry in ar.entries().map_err(io_err("cannot read the bundle"))? {
        let mut e = entry.map_err(io_err("cannot read the bundle"))?;
        let path = e.path().map_err(io_err("cannot read the bundle"))?.into_owned();
        if e.header().entry_type() != tar::EntryType::Regular || !plain(&path) {
            return Err(BundleError::BadEntry(path.display().to_string()));
        }
        let out = unpack_dir.path().join(&path);
        if let Some(d) = out.parent() {
            std::fs::create_dir_all(d).map_err(io_err(format!("cannot create {}", d.display())))?;
        }
        let mut f = File::create(&out).map_err(io_err(format!("cannot create {}", out.display())))?;
        io::copy(&mut e, &mut f).map_err(io_err(format!("cannot unpack {}", path.display())))?;
    }
    let unpacked = unpack_dir.keep();
    match std::fs::rename(&unpacked, &dest) {
        Ok(()) => Ok(dest),
        // Another worker sharing the cache got there first.
        Err(_) if dest.is_dir() => {
            let _ = std::fs::remove_dir_all(&unpacked);
            Ok(dest)
        }
        Err(e) => Err(BundleError::Io { what: format!("cannot move the bundle into {}", dest.display()), source: e }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `bytes` downloaded to a file beside `cache`, then unpacked as a worker does.
    fn receive(bytes: &[u8], expected: &str, cache: &Path) -> Result<PathBuf, BundleError> {
        let download = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(download.path(), bytes).unwrap();
        unpack(download.path(), expected, cache)
    }

    #[test]
    fn packs_canonically_and_receives_verified() {
        let d = tempfile::tempdir().unwrap();
        let src = d.path().join("src");
        std::fs::create_dir_all(src.join("ply")).unwrap();
        std::fs::write(src.join("s.xml"), b"<Scene/>").unwrap();
        std::fs::write(src.join("ply/m.ply"), vec![7u8; 70_000]).unwrap();
        let files: BTreeMap<String, PathBuf> = [("s.xml", "s.xml"), ("ply/m.ply", "ply/m.ply")]
            .iter()
            .map(|(k, v)| (k.to_string(), src.join(v)))
            .collect();
        let (a, bytes) = pack(&files, Vec::new()).unwrap();
        let (b, again) = pack(&files, Vec::new()).unwrap();
        assert_eq!((a.clone(), &bytes), (b, &again), "the same files give the same bundle");
        assert_eq!(a.hash, hex(&Sha256::digest(&bytes)));
        assert_eq!(a.files[0], ("ply/m.ply".to_string(), hex(&Sha256::digest(vec![7u8; 70_000])), 70_000));

        let cache = d.path().join("cache");
        let dir = receive(&bytes[..], &a.hash, &cache).unwrap();
        assert_eq!(std::fs::read(dir.join("ply/m.ply")).unwrap(), vec![7u8; 70_000]);
        // Received twice (a second worker on the same cache): the same folder.
        assert_eq!(receive(&bytes[..], &a.hash, &cache).unwrap(), dir);
        // A changed byte is refused and leaves nothing that looks complete.
        let mut bad = bytes.clone();
        bad[600] ^= 1;
        let other = "0".repeat(64);
        assert!(matches!(receive(&bad[..], &a.hash, &d.path().join("c2")), Err(BundleError::HashMismatch { .. })));
        assert!(matches!(receive(&bytes[..], &other, &d.path().join("c2")), Err(BundleError::HashMismatch { .. })));
        assert!(!d.path().join("c2").join(&other).exists());
        // From a downloaded file: the same checks.
        let file = d.path().join("download");
        std::fs::write(&file, &bad).unwrap();
        assert!(matches!(unpack(&file, &a.hash, &d.path().join("c3")), Err(BundleError::HashMismatch { .. })));
        std::fs::write(&file, &bytes).unwrap();
        let dir = unpack(&file, &a.hash, &d.path().join("c3")).unwrap();
        assert_eq!(std::fs::read(dir.join("s.xml")).unwrap(), b"<Scene/>");
    }

    #[test]
    fn entries_outside_the_bundle_are_refused() {
        let mut b = tar::Builder::new(Vec::new());
        let mut h = tar::Header::new_gnu();
        h.set_size(1);
        h.set_entry_type(tar::EntryType::Regular);
        // `append_data` refuses `..` itself; write the name into the header directly.
        h.as_gnu_mut().unwrap().name[..7].copy_from_slice(b"../evil");
        h.set_cksum();
        b.append(&h, &b"x"[..]).unwrap();
        let bytes = b.into_inner().unwrap();
        let hash = hex(&Sha256::digest(&bytes));
        let d = tempfile::tempdir().unwrap();
        assert!(matches!(receive(&bytes[..], &hash, d.path()), Err(BundleError::BadEntry(_))));
        assert!(!d.path().join("evil").exists());
    }
}
