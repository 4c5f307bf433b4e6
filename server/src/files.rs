//! The server's data folder and the files in it: the lock that keeps a second server
//! off it, content-addressed bundles, each image's log of finished tiles, the finished
//! images, and the upload scratch space. Every file is written durably (a temporary
//! file, fsynced, renamed into place, the folder fsynced; a tile record appended and
//! fdatasynced) so that what the job book acknowledges survives a crash; temporaries a
//! crash left behind are removed at start.
//!
//! Layout: `lock`, `tessera.sqlite` (the job book's), `blobs/{sha256}`,
//! `jobs/{id}/tiles-{image}.log`, `jobs/{id}/out/{name}.{exr,png,hdr}`, `tmp/`.
//! (Servers of schema version 2 kept a file per tile, `jobs/{id}/tiles/{index}.f32`;
//! those are still read.)

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};
use std::fs::File;
use std::path::{Path, PathBuf};
use tessera_proto::bundle::{self, Packed};

use crate::durable::{sync_dir, write_durable, TEMP_PREFIX};
use crate::job::{Stored, TileRecord};
use crate::tile_log::{TileLogReader, TileLogs};

/// A finished tile to write: its job, image and index, and its pixels.
pub struct TileWrite<'a> {
    pub job: &'a str,
    pub image: u32,
    pub tile: u32,
    pub bytes: &'a [u8],
}

pub struct DataDir {
    root: PathBuf,
    /// Held (locked) for the server's lifetime; the OS releases it when the process dies.
    /// None when the store keeps servers apart.
    _lock: Option<File>,
    logs: TileLogs,
}

/// Takes `ROOT/lock`, or fails naming the folder when another server holds it.
fn lock_folder_of(root: &Path) -> Result<File> {
    let lock_path = root.join("lock");
    let lock = File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .with_context(|| format!("cannot open {}", lock_path.display()))?;
    match lock.try_lock() {
        Ok(()) => Ok(lock),
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "another tessera-server is using the data folder {} (it holds {}); stop it, or give this one \
             its own --data",
            root.display(),
            lock_path.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("cannot lock {}", lock_path.display())),
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    bundle::hex(&Sha256::digest(bytes))
}

/// Whether `s` is a SHA-256 in lower-case hex (the only names blobs have).
/// A job id as the book makes them (`j12-0123456789`): letters, digits and dashes.
fn is_plain_id(s: &str) -> bool {
    !s.is_empty() && s.len() <= 64 && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

pub fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

impl DataDir {
    /// Creates the layout, locks the folder (a second server on it fails here, naming the
    /// folder), and removes temporaries that a crash left behind.
    #[cfg(test)]
    pub fn open(root: &Path) -> Result<DataDir> {
        Self::open_with(root, true)
    }

    /// `open`, with the folder lock or without it: servers that share one folder through
    /// a PostgreSQL store are kept to one owner at a time by the store's lock instead
    /// (only the owner opens the folder, so its clean-up removes no one else's files).
    pub fn open_with(root: &Path, lock_folder: bool) -> Result<DataDir> {
        for sub in ["blobs", "jobs", "tmp"] {
            std::fs::create_dir_all(root.join(sub))
                .with_context(|| format!("cannot create {}", root.join(sub).display()))?;
        }
        let lock = if lock_folder { Some(lock_folder_of(root)?) } else { None };
        let dir = DataDir { root: root.to_path_buf(), _lock: lock, logs: TileLogs::default() };
        let removed = dir.remove_temporaries()?;
        if removed > 0 {
            tracing::info!("removed {removed} temporary files left by an earlier run");
        }
        Ok(dir)
    }

    pub fn database_path(&self) -> PathBuf {
        self.root.join("tessera.sqlite")
    }

    /// Scratch space for uploads being received and checked.
    pub fn tmp_dir(&self) -> PathBuf {
        self.root.join("tmp")
    }

    pub fn blob_path(&self, hash: &str) -> PathBuf {
        self.root.join("blobs").join(hash)
    }

    pub fn job_dir(&self, id: &str) -> PathBuf {
        self.root.join("jobs").join(id)
    }

    /// Where schema-2 servers kept a finished tile (`Stored::File`).
    fn tile_file_path(&self, job: &str, tile: u32) -> PathBuf {
        self.job_dir(job).join("tiles").join(format!("{tile}.f32"))
    }

    pub fn tile_log_path(&self, job: &str, image: u32) -> PathBuf {
        self.job_dir(job).join(format!("tiles-{image}.log"))
    }

    /// Where a job's output `file` is: the one function that names an output path. A
    /// name that is not a plain file name (uploads check ImageName, so this is a second
    /// line) is an error, never a path outside the job's folder.
    pub fn output_path(&self, job: &str, file: &str) -> Result<PathBuf> {
        let plain = Path::new(file).file_name().is_some_and(|n| n == file) && !file.starts_with('.');
        anyhow::ensure!(plain && is_plain_id(job), "`{job}/{file}` is not a job id and a plain file name");
        Ok(self.job_dir(job).join("out").join(file))
    }

    /// Packs a job's files (relative path → file) into a bundle blob, streamed to disk
    /// and hashed on the way; stored durably under its hash (once, however many jobs
    /// share it).
    pub fn store_bundle(&self, files: &std::collections::BTreeMap<String, PathBuf>) -> Result<Packed> {
        let blobs = self.root.join("blobs");
        let tmp = tempfile::Builder::new()
            .prefix(TEMP_PREFIX)
            .tempfile_in(&blobs)
            .with_context(|| format!("cannot create a temporary file in {}", blobs.display()))?;
        let (packed, writer) = bundle::pack(files, std::io::BufWriter::new(tmp))?;
        let tmp = writer.into_inner().map_err(|e| e.into_error()).context("cannot write the bundle")?;
        let path = self.blob_path(&packed.hash);
        if !path.exists() {
            tmp.as_file().sync_all().context("cannot sync the bundle")?;
            tmp.persist(&path).with_context(|| format!("cannot move the bundle into place at {}", path.display()))?;
            sync_dir(&blobs)?;
        }
        Ok(packed)
    }

    /// The hashes of every stored blob.
    pub fn blobs(&self) -> Result<Vec<String>> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(self.root.join("blobs"))? {
            let name = e?.file_name();
            if let Some(n) = name.to_str().filter(|n| is_sha256_hex(n)) {
                out.push(n.to_string());
            }
        }
        Ok(out)
    }

    pub fn remove_blob(&self, hash: &str) -> Result<()> {
        remove_file_if_present(&self.blob_path(hash))
    }

    /// Appends a finished tile's pixels to its image's log, durably; where they lie.
    #[cfg(test)]
    pub fn write_tile(&self, job: &str, image: u32, tile: u32, bytes: &[u8]) -> Result<Stored> {
        self.write_tiles(&[TileWrite { job, image, tile, bytes }]).pop().expect("one result for one tile")
    }

    /// Appends a batch of finished tiles to their images' logs, then syncs each log once:
    /// a tile's `Ok` means its record is durable. One result per tile, in order.
    pub fn write_tiles(&self, tiles: &[TileWrite]) -> Vec<Result<Stored>> {
        let mut out: Vec<Result<Stored>> = tiles.iter().map(|t| self.append_tile(t)).collect();
        let mut logs: Vec<(&str, u32)> = tiles.iter().map(|t| (t.job, t.image)).collect();
        logs.sort_unstable();
        logs.dedup();
        for (job, image) in logs {
            if let Err(e) = self.logs.sync(&self.tile_log_path(job, image)) {
                let msg = format!("{e:#}");
                for (t, r) in tiles.iter().zip(&mut out) {
                    if (t.job, t.image) == (job, image) && r.is_ok() {
                        *r = Err(anyhow::anyhow!("{msg}"));
                    }
                }
            }
        }
        out
    }

    fn append_tile(&self, t: &TileWrite) -> Result<Stored> {
        let dir = self.job_dir(t.job);
        if !dir.is_dir() {
            std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
            sync_dir(&self.root.join("jobs"))?;
        }
        Ok(Stored::Log(self.logs.append_unsynced(&self.tile_log_path(t.job, t.image), t.tile, t.bytes)?))
    }

    /// Reads finished tiles of one image.
    pub fn tile_source(&self, job: &str, image: u32) -> TileSource<'_> {
        TileSource { dir: self, job: job.to_string(), log: self.tile_log_path(job, image), reader: None }
    }

    /// Removes an image's finished tiles (its log, and files of schema-2 servers).
    pub fn remove_image_tiles(&self, job: &str, image: u32, tiles: &[TileRecord]) -> Result<()> {
        let log = self.tile_log_path(job, image);
        self.logs.forget(&log);
        remove_file_if_present(&log)?;
        for t in tiles.iter().filter(|t| t.stored == Some(Stored::File)) {
            remove_file_if_present(&self.tile_file_path(job, t.index))?;
        }
        Ok(())
    }

    /// Writes one of a job's finished images durably.
    pub fn write_output(&self, job: &str, file: &str, bytes: &[u8]) -> Result<()> {
        write_durable(&self.output_path(job, file)?, bytes)
    }

    /// Removes everything of a job on disk (its rows are the book's to remove).
    pub fn remove_job(&self, id: &str) -> Result<()> {
        let d = self.job_dir(id);
        self.logs.forget_under(&d);
        match std::fs::remove_dir_all(&d) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e).with_context(|| format!("cannot remove {}", d.display())),
        }
    }

    /// Every job folder's name, for finding folders whose job is gone.
    pub fn job_folders(&self) -> Result<Vec<String>> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(self.root.join("jobs"))? {
            let e = e?;
            if e.file_type()?.is_dir() {
                if let Some(n) = e.file_name().to_str() {
                    out.push(n.to_string());
                }
            }
        }
        Ok(out)
    }

    /// Removes `tmp/*` and every `.tmp-*` file under `blobs/` and the job folders.
    fn remove_temporaries(&self) -> Result<usize> {
        let mut n = 0;
        for e in std::fs::read_dir(self.tmp_dir())? {
            let p = e?.path();
            let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
            r.with_context(|| format!("cannot remove {}", p.display()))?;
            n += 1;
        }
        let mut dirs = vec![self.root.join("blobs")];
        for job in self.job_folders()? {
            dirs.push(self.job_dir(&job).join("tiles"));
            dirs.push(self.job_dir(&job).join("out"));
        }
        for d in dirs {
            let Ok(entries) = std::fs::read_dir(&d) else { continue };
            for e in entries {
                let e = e?;
                if e.file_name().to_str().is_some_and(|n| n.starts_with(TEMP_PREFIX)) {
                    std::fs::remove_file(e.path()).with_context(|| format!("cannot remove {}", e.path().display()))?;
                    n += 1;
                }
            }
        }
        Ok(n)
    }
}

/// The finished tiles of one image, read one after another (the log opened once).
pub struct TileSource<'a> {
    dir: &'a DataDir,
    job: String,
    log: PathBuf,
    reader: Option<TileLogReader>,
}

impl TileSource<'_> {
    /// A finished tile's pixels, exactly `t.result_bytes()` of them.
    pub fn read(&mut self, t: &TileRecord) -> Result<Vec<u8>> {
        match t.stored {
            Some(Stored::Log(at)) => {
                let reader = match &mut self.reader {
                    Some(r) => r,
                    None => self.reader.insert(TileLogReader::open(&self.log)?),
                };
                reader.read(at, t.index, t.result_bytes())
            }
            Some(Stored::File) => {
                let p = self.dir.tile_file_path(&self.job, t.index);
                let bytes = std::fs::read(&p).with_context(|| format!("cannot read tile {}", p.display()))?;
                anyhow::ensure!(
                    bytes.len() == t.result_bytes(),
                    "{} has {} bytes, not {}",
                    p.display(),
                    bytes.len(),
                    t.result_bytes()
                );
                Ok(bytes)
            }
            None => bail!("tile {} of job `{}` is not finished", t.index, self.job),
        }
    }
}

fn remove_file_if_present(p: &Path) -> Result<()> {
    match std::fs::remove_file(p) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("cannot remove {}", p.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_server_cannot_open_the_same_folder() {
        let d = tempfile::tempdir().unwrap();
        let first = DataDir::open(d.path()).unwrap();
        let e = DataDir::open(d.path()).err().expect("the second open must fail").to_string();
        assert!(e.contains("another tessera-server") && e.contains("--data"), "{e}");
        drop(first);
        DataDir::open(d.path()).expect("the lock goes with its holder");
    }

    #[test]
    fn temporaries_left_by_a_crash_are_removed_at_start() {
        let d = tempfile::tempdir().unwrap();
        let keep;
        {
            let dir = DataDir::open(d.path()).unwrap();
            keep = sha256_hex(b"kept");
            write_durable(&dir.blob_path(&keep), b"kept").unwrap();
            std::fs::create_dir_all(dir.tmp_dir().join("upload-x")).unwrap();
            std::fs::write(dir.tmp_dir().join("upload-x/big"), b"half an upload").unwrap();
            std::fs::write(dir.blob_path(".tmp-abc"), b"half a blob").unwrap();
            std::fs::create_dir_all(dir.job_dir("j1").join("tiles")).unwrap();
            std::fs::write(dir.job_dir("j1").join("tiles/.tmp-1"), b"half a tile").unwrap();
        }
        let dir = DataDir::open(d.path()).unwrap();
        assert_eq!(std::fs::read_dir(dir.tmp_dir()).unwrap().count(), 0);
        assert_eq!(dir.blobs().unwrap(), vec![keep]);
        assert!(!dir.blob_path(".tmp-abc").exists());
        assert!(!dir.job_dir("j1").join("tiles/.tmp-1").exists());
    }

    fn tile(index: u32, stored: Option<Stored>) -> TileRecord {
        let rect = tessera_tracer::render::Rect { x: 0, y: 0, width: 1, height: 1 };
        TileRecord {
            index,
            image: 0,
            rect,
            samples_start: 0,
            samples_end: 1,
            pass_samples: 0,
            ray_counts: false,
            aux: false,
            stored,
        }
    }

    #[test]
    fn tiles_are_read_from_the_log_and_from_files_of_schema_2() {
        let d = tempfile::tempdir().unwrap();
        let dir = DataDir::open(d.path()).unwrap();
        let a = dir.write_tile("j1", 0, 0, &[1; 12]).unwrap();
        let b = dir.write_tile("j1", 0, 1, &[2; 12]).unwrap();
        std::fs::create_dir_all(dir.job_dir("j1").join("tiles")).unwrap();
        std::fs::write(dir.tile_file_path("j1", 2), [3; 12]).unwrap();
        let tiles = [tile(0, Some(a)), tile(1, Some(b)), tile(2, Some(Stored::File))];
        let mut src = dir.tile_source("j1", 0);
        for (k, t) in tiles.iter().enumerate() {
            assert_eq!(src.read(t).unwrap(), [k as u8 + 1; 12]);
        }
        assert!(src.read(&tile(3, None)).is_err());
        dir.remove_image_tiles("j1", 0, &tiles).unwrap();
        assert!(!dir.tile_log_path("j1", 0).exists());
        assert!(!dir.tile_file_path("j1", 2).exists());
    }

    #[test]
    fn durable_writes_replace_whole_files() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("sub/a.bin");
        write_durable(&p, b"first").unwrap();
        write_durable(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(d.path().join("sub")).unwrap().count(), 1, "no temporary left");
    }
}
