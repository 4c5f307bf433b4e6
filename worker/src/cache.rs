//! The worker's disk cache of scene bundles, one folder per content hash. A bundle is
//! downloaded once, to `.download-{hash}` (kept when a download is cut, so the next try
//! resumes it with a byte range), checked and unpacked by `bundle::unpack`; the cache is
//! kept within its size by removing the least recently used bundles; and what a killed
//! worker left (half-unpacked folders, old partial downloads) is removed at start.
//!
//! Several workers may share one cache (the server's local pool): a download holds a lock
//! on its partial file, so the others wait for it rather than fetch the same bundle, and
//! a bundle used in the last `IN_USE` is never removed, since another worker may be about
//! to read it.

use anyhow::{bail, Context, Result};
use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use tessera_proto::bundle;

/// How long after its last use a bundle is safe from removal (another worker of a shared
/// cache may be building its scene from it).
pub const IN_USE: Duration = Duration::from_secs(600);
/// Half-unpacked folders older than this are litter (an unpack takes seconds).
const UNPACK_LITTER: Duration = Duration::from_secs(600);
/// A partial download untouched this long is not resumed but removed.
const PARTIAL_KEPT: Duration = Duration::from_secs(24 * 3600);
/// Tries of one download (each resuming where the last was cut).
const DOWNLOAD_TRIES: usize = 3;

/// Where a download comes from: asked for the bytes from `offset` on, it answers with
/// the offset its reader starts at (`offset` when the server honoured the range, 0 when
/// it sent the whole) and the reader.
pub type Fetch<'a> = dyn FnMut(u64) -> Result<(u64, Box<dyn Read>)> + 'a;

pub struct BundleCache {
    dir: PathBuf,
    /// Bytes the cache may hold (bundles and partial downloads).
    budget: u64,
}

impl BundleCache {
    /// Opens (creating) the cache at `dir`, removing what killed workers left there.
    pub fn open(dir: PathBuf, budget: u64) -> Result<BundleCache> {
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let cache = BundleCache { dir, budget };
        cache.remove_litter()?;
        Ok(cache)
    }

    /// The folder of bundle `hash`, downloaded with `fetch` unless it is cached.
    pub fn get(&self, hash: &str, fetch: &mut Fetch) -> Result<PathBuf> {
        let dest = self.dir.join(hash);
        if dest.is_dir() {
            touch(&dest);
            return Ok(dest);
        }
        let partial_path = self.dir.join(format!(".download-{hash}"));
        let mut partial = loop {
            let f = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&partial_path)
                .with_context(|| format!("cannot create {}", partial_path.display()))?;
            // Another worker sharing the cache may be downloading it: wait for it.
            f.lock().with_context(|| format!("cannot lock {}", partial_path.display()))?;
            if dest.is_dir() {
                touch(&dest);
                return Ok(dest);
            }
            // The one that held it may have removed it (a refused download): lock the
            // file now at that path instead.
            if same_file(&f, &partial_path) {
                break f;
            }
        };
        let mut last_error = None;
        for _ in 0..DOWNLOAD_TRIES {
            match self.download(&mut partial, fetch) {
                Ok(()) => {
                    last_error = None;
                    break;
                }
                Err(e) => {
                    tracing::warn!(bundle = hash, "download cut: {e:#}; resuming");
                    last_error = Some(e);
                }
            }
        }
        if let Some(e) = last_error {
            return Err(e.context(format!("cannot download bundle {hash}")));
        }
        let unpacked = bundle::unpack(&partial_path, hash, &self.dir);
        // Done with (or refused): a bad download is not resumed.
        let _ = std::fs::remove_file(&partial_path);
        let dest = unpacked?;
        touch(&dest);
        drop(partial);
        self.prune(hash);
        Ok(dest)
    }

    /// Appends to `partial` what the server sends from its length on (from 0 when it
    /// sends the whole bundle again), at most the cache's budget in all.
    fn download(&self, partial: &mut File, fetch: &mut Fetch) -> Result<()> {
        let have = partial.metadata()?.len();
        let (start, reader) = fetch(have)?;
        if start == 0 {
            partial.set_len(0)?;
        } else if start != have {
            bail!("the server answered a download from byte {have} from byte {start}");
        }
        partial.seek(SeekFrom::Start(start))?;
        // A bundle larger than the whole cache could not be kept: refuse it rather than
        // fill the disk with what a server sends.
        let room = self.budget.saturating_sub(start);
        let copied = io::copy(&mut reader.take(room + 1), partial)?;
        if copied > room {
            bail!("the bundle is larger than the cache ({} MB, --cache-mb)", self.budget >> 20);
        }
        Ok(())
    }

    /// Removes half-unpacked folders, folders being removed, and partial downloads that
    /// nobody holds and that are too old to resume or were named by an older release.
    fn remove_litter(&self) -> Result<()> {
        let now = SystemTime::now();
        for entry in std::fs::read_dir(&self.dir).with_context(|| format!("cannot list {}", self.dir.display()))? {
            let Ok(entry) = entry else { continue };
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            let age = entry.metadata().and_then(|m| m.modified()).ok().and_then(|t| now.duration_since(t).ok());
            let removed = if name.starts_with(".evict-")
                || (name.starts_with(".unpack-") && age.is_some_and(|a| a >= UNPACK_LITTER))
            {
                std::fs::remove_dir_all(&path).is_ok()
            } else if let Some(rest) = name.strip_prefix(".download-") {
                let resumable = is_hash(rest) && age.is_some_and(|a| a < PARTIAL_KEPT);
                // Held by a worker downloading it now: not litter.
                let free = File::open(&path).is_ok_and(|f| f.try_lock().is_ok());
                free && !resumable && std::fs::remove_file(&path).is_ok()
            } else {
                false
            };
            if removed {
                tracing::info!("removed {name} from the bundle cache (left by a stopped worker)");
            }
        }
        Ok(())
    }

    /// Removes the least recently used bundles until the cache is within its budget,
    /// sparing `keep` and any bundle used in the last `IN_USE`.
    fn prune(&self, keep: &str) {
        let now = SystemTime::now();
        let mut bundles = Vec::new();
        let mut total = 0u64;
        let Ok(entries) = std::fs::read_dir(&self.dir) else { return };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            let size = size_of(&path);
            total += size;
            if is_hash(&name) && name != keep {
                let used = entry.metadata().and_then(|m| m.modified()).unwrap_or(now);
                bundles.push((used, name, size));
            }
        }
        bundles.sort();
        for (used, name, size) in bundles {
            if total <= self.budget {
                return;
            }
            if now.duration_since(used).unwrap_or_default() < IN_USE {
                break;
            }
            // Renamed first: a worker that looks finds the bundle whole or not at all.
            let doomed = self.dir.join(format!(".evict-{name}"));
            if std::fs::rename(self.dir.join(&name), &doomed).is_ok() {
                let _ = std::fs::remove_dir_all(&doomed);
                total = total.saturating_sub(size);
                tracing::info!(bundle = name, mb = size >> 20, "removed from the bundle cache (least recently used)");
            }
        }
        if total > self.budget {
            tracing::warn!(
                mb = total >> 20,
                budget_mb = self.budget >> 20,
                "the bundle cache is over its size: the rest was used in the last {} minutes",
                IN_USE.as_secs() / 60
            );
        }
    }
}

/// Whether `path` still names the open file `f`.
fn same_file(f: &File, path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (f.metadata(), std::fs::metadata(path)) {
            (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = (f, path);
        true
    }
}

fn is_hash(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

/// Marks a bundle used now (its folder's time orders removal).
fn touch(dir: &Path) {
    if let Ok(f) = File::open(dir) {
        let _ = f.set_modified(SystemTime::now());
    }
}

/// Bytes under `path` (a file, or a bundle's folder of files and folders).
fn size_of(path: &Path) -> u64 {
    let Ok(meta) = std::fs::symlink_metadata(path) else { return 0 };
    if !meta.is_dir() {
        return meta.len();
    }
    let mut total = 0;
    let mut stack = vec![path.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            match e.metadata() {
                Ok(m) if m.is_dir() => stack.push(e.path()),
                Ok(m) => total += m.len(),
                Err(_) => {}
            }
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn packed(dir: &Path, name: &str, bytes: usize) -> (String, Vec<u8>) {
        let src = dir.join(format!("src-{name}"));
        std::fs::create_dir_all(&src).unwrap();
        std::fs::write(src.join("s.xml"), vec![name.as_bytes()[0]; bytes]).unwrap();
        let files: BTreeMap<String, PathBuf> = [("s.xml".to_string(), src.join("s.xml"))].into();
        let (p, tar) = bundle::pack(&files, Vec::new()).unwrap();
        (p.hash, tar)
    }

    fn age(path: &Path, by: Duration) {
        let f = File::open(path).unwrap();
        f.set_modified(SystemTime::now() - by).unwrap();
    }

    #[test]
    fn a_cut_download_resumes_from_where_it_stopped() {
        let d = tempfile::tempdir().unwrap();
        let (hash, tar) = packed(d.path(), "a", 50_000);
        let cache = BundleCache::open(d.path().join("cache"), 1 << 30).unwrap();
        // The first answer is cut after 10,000 bytes; the next is asked for the rest.
        let mut asked = Vec::new();
        let mut fetch = |from: u64| -> Result<(u64, Box<dyn Read>)> {
            asked.push(from);
            let rest = tar[from as usize..].to_vec();
            if from == 0 {
                let cut = io::Cursor::new(rest[..10_000].to_vec()).chain(Failing);
                Ok((0, Box::new(cut)))
            } else {
                Ok((from, Box::new(io::Cursor::new(rest))))
            }
        };
        let dir = cache.get(&hash, &mut fetch).unwrap();
        assert_eq!(asked, [0, 10_000]);
        assert_eq!(std::fs::read(dir.join("s.xml")).unwrap().len(), 50_000);
        assert!(!d.path().join("cache").join(format!(".download-{hash}")).exists());
        // Cached: not fetched again.
        let mut never = |_: u64| -> Result<(u64, Box<dyn Read>)> { bail!("fetched a cached bundle") };
        assert_eq!(cache.get(&hash, &mut never).unwrap(), dir);
        // A server that sends the whole bundle again is followed from the start, and a
        // corrupt download is refused and not kept for resuming.
        let (other, tar2) = packed(d.path(), "b", 3000);
        let mut whole = |_: u64| -> Result<(u64, Box<dyn Read>)> { Ok((0, Box::new(io::Cursor::new(tar2.clone())))) };
        std::fs::write(d.path().join("cache").join(format!(".download-{other}")), b"stale bytes").unwrap();
        assert!(cache.get(&other, &mut whole).is_ok());
        let (third, mut tar3) = packed(d.path(), "c", 3000);
        tar3[700] ^= 1;
        let mut bad = |_: u64| -> Result<(u64, Box<dyn Read>)> { Ok((0, Box::new(io::Cursor::new(tar3.clone())))) };
        assert!(cache.get(&third, &mut bad).is_err());
        assert!(!d.path().join("cache").join(format!(".download-{third}")).exists());
        assert!(!d.path().join("cache").join(&third).exists());
    }

    struct Failing;
    impl Read for Failing {
        fn read(&mut self, _: &mut [u8]) -> io::Result<usize> {
            Err(io::Error::new(io::ErrorKind::ConnectionReset, "cut"))
        }
    }

    #[test]
    fn the_least_recently_used_bundles_go_when_the_cache_is_full() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("cache");
        // Room for about two of the 100 kB bundles.
        let cache = BundleCache::open(root.clone(), 250_000).unwrap();
        let mut hashes = Vec::new();
        for (k, name) in ["a", "b", "c"].iter().enumerate() {
            let (hash, tar) = packed(d.path(), name, 100_000);
            let mut fetch =
                |_: u64| -> Result<(u64, Box<dyn Read>)> { Ok((0, Box::new(io::Cursor::new(tar.clone())))) };
            cache.get(&hash, &mut fetch).unwrap();
            // Used long ago, a before b.
            if k < 2 {
                age(&root.join(&hash), IN_USE * (3 - k as u32));
            }
            hashes.push(hash);
        }
        // c's download pushed the cache past its size: a, the least recently used, went.
        assert!(!root.join(&hashes[0]).exists());
        assert!(root.join(&hashes[1]).is_dir() && root.join(&hashes[2]).is_dir());
        // Bundles used lately are spared even over the budget.
        let (hash, tar) = packed(d.path(), "d", 100_000);
        let mut fetch = |_: u64| -> Result<(u64, Box<dyn Read>)> { Ok((0, Box::new(io::Cursor::new(tar.clone())))) };
        let mut hold = |_: u64| -> Result<(u64, Box<dyn Read>)> { bail!("cached") };
        cache.get(&hashes[1], &mut hold).unwrap();
        cache.get(&hash, &mut fetch).unwrap();
        assert!(root.join(&hashes[1]).is_dir() && root.join(&hashes[2]).is_dir() && root.join(&hash).is_dir());
        // A bundle larger than the whole cache is refused.
        let small = BundleCache::open(d.path().join("small"), 10_000).unwrap();
        let (big, tar) = packed(d.path(), "e", 20_000);
        let mut fetch = |_: u64| -> Result<(u64, Box<dyn Read>)> { Ok((0, Box::new(io::Cursor::new(tar.clone())))) };
        let e = small.get(&big, &mut fetch).unwrap_err();
        assert!(format!("{e:#}").contains("larger than the cache"), "{e:#}");
    }

    #[test]
    fn what_a_killed_worker_left_is_removed_at_start_and_what_is_in_use_is_not() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("cache");
        std::fs::create_dir_all(root.join(".unpack-old/ply")).unwrap();
        std::fs::create_dir_all(root.join(".unpack-new")).unwrap();
        std::fs::create_dir_all(root.join(format!(".evict-{}", "a".repeat(64)))).unwrap();
        std::fs::write(root.join(".download-x7Yz1q"), b"an older release's partial").unwrap();
        let resumable = format!(".download-{}", "b".repeat(64));
        let stale = format!(".download-{}", "c".repeat(64));
        let held = format!(".download-{}", "d".repeat(64));
        for f in [&resumable, &stale, &held] {
            std::fs::write(root.join(f), b"partial").unwrap();
        }
        age(&root.join(".unpack-old"), UNPACK_LITTER * 2);
        age(&root.join(&stale), PARTIAL_KEPT * 2);
        age(&root.join(&held), PARTIAL_KEPT * 2);
        let lock = File::open(root.join(&held)).unwrap();
        lock.lock().unwrap();
        BundleCache::open(root.clone(), 1 << 30).unwrap();
        let mut left: Vec<String> =
            std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        left.sort();
        let mut want = vec![".unpack-new".to_string(), resumable, held];
        want.sort();
        assert_eq!(left, want);
    }
}
