//! Finished tiles, one append-only log per image. A result is appended and fdatasynced
//! before it is acknowledged; the job book then commits where it lies, without an fsync
//! of its own, because the log is the record of what is finished: at start, `recover`
//! finds records whose commit a power loss took, and cuts a record torn by a crash off
//! the tail (so that appends never follow garbage).
//!
//! One file per image rather than one per tile: on ext4 every new file costs an inode
//! allocation and a folder fsync, which took a third of a 2-core farm's speed with
//! 32-pixel tiles (BENCHMARKS.md); and an assembled image's tiles go with one unlink.
//!
//! A record: the magic `TLG1`, the tile index, the payload's length and its CRC-32 (each
//! a little-endian u32), then the payload.

use anyhow::{bail, ensure, Context, Result};
use std::collections::HashMap;
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

const MAGIC: [u8; 4] = *b"TLG1";
const HEADER: usize = 16;
/// Logs kept open for appending; more are opened again when needed.
const OPEN_LOGS: usize = 64;

/// A record's header, as written before its payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Header {
    tile: u32,
    len: u32,
    crc: u32,
}

impl Header {
    fn encode(&self) -> [u8; HEADER] {
        let mut b = [0u8; HEADER];
        b[..4].copy_from_slice(&MAGIC);
        b[4..8].copy_from_slice(&self.tile.to_le_bytes());
        b[8..12].copy_from_slice(&self.len.to_le_bytes());
        b[12..].copy_from_slice(&self.crc.to_le_bytes());
        b
    }

    /// `None` when the bytes do not start with the magic (not a record).
    fn decode(b: &[u8; HEADER]) -> Option<Header> {
        let word = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"));
        (b[..4] == MAGIC).then(|| Header { tile: word(4), len: word(8), crc: word(12) })
    }

    /// Reads the header at `at`.
    fn read(file: &File, at: u64) -> std::io::Result<Option<Header>> {
        let mut b = [0u8; HEADER];
        file.read_exact_at(&mut b, at)?;
        Ok(Header::decode(&b))
    }
}

/// The open logs, one lock each, so that tiles of different images append in parallel.
#[derive(Default)]
pub struct TileLogs {
    open: Mutex<HashMap<PathBuf, Arc<Mutex<File>>>>,
}

impl TileLogs {
    /// Appends `payload` as tile `tile`'s record to the log at `path` (created, and its
    /// folder synced, if new) and syncs it. Returns the record's offset.
    #[cfg(test)]
    pub fn append(&self, path: &Path, tile: u32, payload: &[u8]) -> Result<u64> {
        let at = self.append_unsynced(path, tile, payload)?;
        self.sync(path)?;
        Ok(at)
    }

    /// Appends a record without waiting for the disk; `sync` makes it durable (a batch of
    /// results syncs each of its logs once).
    pub fn append_unsynced(&self, path: &Path, tile: u32, payload: &[u8]) -> Result<u64> {
        let len = u32::try_from(payload.len()).context("a tile result over 4 GiB")?;
        let log = self.handle(path)?;
        let mut f = log.lock().unwrap_or_else(|e| e.into_inner());
        let at = f.seek(SeekFrom::End(0)).with_context(|| format!("cannot seek in {}", path.display()))?;
        let header = Header { tile, len, crc: crc32fast::hash(payload) }.encode();
        f.write_all(&header)
            .and_then(|()| f.write_all(payload))
            .with_context(|| format!("cannot append to {}", path.display()))?;
        Ok(at)
    }

    /// Makes every record appended to the log at `path` durable. (fdatasync flushes the
    /// file, not a handle: records appended through a handle closed since are covered.)
    pub fn sync(&self, path: &Path) -> Result<()> {
        let log = self.handle(path)?;
        let f = log.lock().unwrap_or_else(|e| e.into_inner());
        f.sync_data().with_context(|| format!("cannot sync {}", path.display()))
    }

    /// Closes the log at `path` (before it is removed).
    pub fn forget(&self, path: &Path) {
        self.open.lock().unwrap_or_else(|e| e.into_inner()).remove(path);
    }

    /// Closes every log in the folder `dir` (before it is removed).
    pub fn forget_under(&self, dir: &Path) {
        self.open.lock().unwrap_or_else(|e| e.into_inner()).retain(|p, _| !p.starts_with(dir));
    }

    fn handle(&self, path: &Path) -> Result<Arc<Mutex<File>>> {
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(h) = open.get(path) {
            return Ok(h.clone());
        }
        let file = match File::options().append(true).create_new(true).open(path) {
            Ok(f) => {
                // The new name must be as durable as the records in it.
                crate::durable::sync_dir(path.parent().context("a log without a folder")?)?;
                f
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                File::options().append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?
            }
            Err(e) => return Err(e).with_context(|| format!("cannot create {}", path.display())),
        };
        if open.len() >= OPEN_LOGS {
            // Only a log no append holds: two handles appending to one file at once would
            // each take the other's offset. A closed log is opened again when needed.
            let idle = open.iter().find(|(_, h)| Arc::strong_count(h) == 1).map(|(k, _)| k.clone());
            idle.map(|k| open.remove(&k));
        }
        let h = Arc::new(Mutex::new(file));
        open.insert(path.to_path_buf(), h.clone());
        Ok(h)
    }
}

/// A record found by `recover`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Found {
    pub tile: u32,
    pub at: u64,
    pub len: usize,
}

/// Walks the log at `path` (which may be absent) and returns its sound records. A
/// record is sound when its header is, it ends within the file, and either
/// `committed(tile, at)` says the book already holds it or its checksum matches (so
/// that opening a folder reads only headers, not every finished tile); one that fails
/// its checksum is passed over. The file is cut at the first header that is not sound
/// or record that runs past the end: what a crash mid-append leaves, at the tail.
pub fn recover(path: &Path, committed: impl Fn(u32, u64) -> bool) -> Result<Vec<Found>> {
    let file = match File::options().read(true).write(true).open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("cannot open {}", path.display())),
    };
    let size = file.metadata().with_context(|| format!("cannot read {}", path.display()))?.len();
    let mut found = Vec::new();
    let mut at = 0u64;
    while at + HEADER as u64 <= size {
        let Some(h) = Header::read(&file, at).with_context(|| format!("cannot read {}", path.display()))? else {
            break;
        };
        let (tile, len) = (h.tile, h.len as usize);
        let end = at + (HEADER + len) as u64;
        if end > size {
            break;
        }
        if !committed(tile, at) {
            let mut payload = vec![0u8; len];
            file.read_exact_at(&mut payload, at + HEADER as u64)
                .with_context(|| format!("cannot read {}", path.display()))?;
            if crc32fast::hash(&payload) != h.crc {
                // Damaged in place (its length is still known): passed over.
                tracing::warn!(log = %path.display(), tile, at, "a tile record fails its checksum; rendering it again");
                at = end;
                continue;
            }
        }
        found.push(Found { tile, at, len });
        at = end;
    }
    if at < size {
        tracing::warn!(log = %path.display(), bytes = size - at, "cutting a torn tile record off the log's end");
        file.set_len(at).and_then(|()| file.sync_all()).with_context(|| format!("cannot cut {}", path.display()))?;
    }
    Ok(found)
}

/// Reads committed records from one log.
pub struct TileLogReader {
    file: File,
    path: PathBuf,
}

impl TileLogReader {
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).with_context(|| format!("cannot open the tile log {}", path.display()))?;
        Ok(TileLogReader { file, path: path.to_path_buf() })
    }

    /// The payload of tile `tile`'s record at `at`, which must be `len` bytes; a record
    /// that is not that (a wrong offset, a damaged disk) is an error naming the tile.
    pub fn read(&self, at: u64, tile: u32, len: usize) -> Result<Vec<u8>> {
        let what = || format!("tile {tile} in {} (at byte {at})", self.path.display());
        let h = Header::read(&self.file, at).with_context(|| format!("cannot read {}", what()))?;
        let Some(h) = h.filter(|h| h.tile == tile && h.len as usize == len) else {
            bail!("{} is not that tile's record of {len} bytes", what())
        };
        let mut payload = vec![0u8; len];
        self.file.read_exact_at(&mut payload, at + HEADER as u64).with_context(|| format!("cannot read {}", what()))?;
        ensure!(crc32fast::hash(&payload) == h.crc, "{} fails its checksum", what());
        Ok(payload)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_read_back_and_a_torn_tail_is_harmless() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("tiles-0.log");
        let logs = TileLogs::default();
        let a = logs.append(&p, 7, b"seven").unwrap();
        let b = logs.append(&p, 3, b"three!").unwrap();
        // A crash mid-append leaves half a record; the next append goes after it.
        logs.forget(&p);
        std::fs::OpenOptions::new().append(true).open(&p).unwrap().write_all(b"TLG1\x09\0\0").unwrap();
        let c = logs.append(&p, 9, b"nine").unwrap();
        let r = TileLogReader::open(&p).unwrap();
        assert_eq!(r.read(a, 7, 5).unwrap(), b"seven");
        assert_eq!(r.read(b, 3, 6).unwrap(), b"three!");
        assert_eq!(r.read(c, 9, 4).unwrap(), b"nine");
    }

    #[test]
    fn recovery_finds_sound_records_and_cuts_a_torn_tail() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("tiles-0.log");
        assert_eq!(recover(&p, |_, _| false).unwrap(), vec![], "no log, nothing found");
        let logs = TileLogs::default();
        let a = logs.append(&p, 4, b"four").unwrap();
        let b = logs.append(&p, 5, b"fives").unwrap();
        logs.forget(&p);
        let sound = std::fs::metadata(&p).unwrap().len();
        std::fs::OpenOptions::new().append(true).open(&p).unwrap().write_all(b"TLG1\x06\0\0\0\x40\0\0\0half").unwrap();
        let found = recover(&p, |_, _| false).unwrap();
        assert_eq!(found, vec![Found { tile: 4, at: a, len: 4 }, Found { tile: 5, at: b, len: 5 }]);
        assert_eq!(std::fs::metadata(&p).unwrap().len(), sound, "the torn record is cut off");
        // A damaged payload is passed over (its checksum is read only when the book
        // does not hold the record already).
        let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
        f.write_all_at(b"X", b + HEADER as u64).unwrap();
        assert_eq!(recover(&p, |t, _| t == 5).unwrap().len(), 2);
        assert_eq!(recover(&p, |_, _| false).unwrap(), vec![Found { tile: 4, at: a, len: 4 }]);
        assert_eq!(std::fs::metadata(&p).unwrap().len(), sound);
    }

    #[test]
    fn a_wrong_offset_or_damaged_payload_names_the_tile() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("tiles-0.log");
        let logs = TileLogs::default();
        let a = logs.append(&p, 1, b"payload").unwrap();
        let r = TileLogReader::open(&p).unwrap();
        let e = r.read(a, 2, 7).unwrap_err().to_string();
        assert!(e.contains("tile 2") && e.contains("not that tile's record"), "{e}");
        assert!(r.read(a + 1, 1, 7).is_err());
        assert!(r.read(a, 1, 8).is_err(), "a length that does not match");
        let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
        f.write_all_at(b"X", a + HEADER as u64 + 2).unwrap();
        let e = r.read(a, 1, 7).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
    }
}
