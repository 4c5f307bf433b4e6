//! The server's durable state in its data directory: SQLite (through rusqlite) for jobs,
//! their files and tile states; content-addressed blobs for uploaded files and scene
//! bundles; one file per finished tile's pixels; and the finished images.
//!
//! Every write that acknowledges something to a client (an accepted job, a finished
//! tile) is on disk before the acknowledgement, so a restart loses nothing accepted.

use anyhow::{Context, Result};
use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use tessera_common::render::Rect;
use tessera_common::scene::desc::TonemapDesc;

/// What the server needs to know of one camera's image without re-reading the scene.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ImageInfo {
    pub camera: u32,
    pub camera_id: String,
    pub image_name: String,
    /// ImageName without its extension: the name under which results are served.
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub num_samples: u32,
    pub tonemap: Option<TonemapDesc>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Done => "done",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }
    fn parse(s: &str) -> JobState {
        match s {
            "running" => JobState::Running,
            "done" => JobState::Done,
            "failed" => JobState::Failed,
            "cancelled" => JobState::Cancelled,
            _ => JobState::Queued,
        }
    }
    pub fn is_final(self) -> bool {
        matches!(self, JobState::Done | JobState::Failed | JobState::Cancelled)
    }
}

#[derive(Debug, Clone)]
pub struct JobRecord {
    pub id: String,
    /// Submission order; FIFO among equal priorities.
    pub seq: i64,
    pub created_unix: i64,
    pub priority: i64,
    pub state: JobState,
    pub error: Option<String>,
    pub bundle: String,
    pub scene_path: String,
    pub images: Vec<ImageInfo>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileRecord {
    pub index: u32,
    /// Index into the job's images.
    pub image: u32,
    pub rect: Rect,
    pub samples_start: u32,
    pub samples_end: u32,
    pub done: bool,
}

pub struct Store {
    root: PathBuf,
    db: Mutex<Connection>,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

impl Store {
    pub fn open(root: &Path) -> Result<Store> {
        for sub in ["blobs", "jobs", "tmp"] {
            std::fs::create_dir_all(root.join(sub))
                .with_context(|| format!("cannot create {}", root.join(sub).display()))?;
        }
        let db = Connection::open(root.join("tessera.sqlite")).context("cannot open the job database")?;
        db.execute_batch(
            "PRAGMA journal_mode=WAL;
             PRAGMA synchronous=NORMAL;
             CREATE TABLE IF NOT EXISTS jobs (
                id TEXT PRIMARY KEY, seq INTEGER NOT NULL, created INTEGER NOT NULL,
                priority INTEGER NOT NULL, state TEXT NOT NULL, error TEXT,
                bundle TEXT NOT NULL, scene_path TEXT NOT NULL, images TEXT NOT NULL);
             CREATE TABLE IF NOT EXISTS job_files (
                job_id TEXT NOT NULL, path TEXT NOT NULL, blob TEXT NOT NULL, PRIMARY KEY (job_id, path));
             CREATE TABLE IF NOT EXISTS tiles (
                job_id TEXT NOT NULL, idx INTEGER NOT NULL, image INTEGER NOT NULL,
                x INTEGER NOT NULL, y INTEGER NOT NULL, w INTEGER NOT NULL, h INTEGER NOT NULL,
                s0 INTEGER NOT NULL, s1 INTEGER NOT NULL, done INTEGER NOT NULL,
                PRIMARY KEY (job_id, idx));",
        )
        .context("cannot initialise the job database")?;
        Ok(Store { root: root.to_path_buf(), db: Mutex::new(db) })
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock leaves SQLite consistent (each call is a statement
        // or a transaction), so a poisoned lock is still usable.
        self.db.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn tmp_dir(&self) -> PathBuf {
        self.root.join("tmp")
    }

    pub fn blob_path(&self, hash: &str) -> PathBuf {
        self.root.join("blobs").join(hash)
    }

    /// Stores bytes under their SHA-256; a blob already present is not written again.
    pub fn put_blob(&self, bytes: &[u8]) -> Result<String> {
        let hash = sha256_hex(bytes);
        let path = self.blob_path(&hash);
        if !path.exists() {
            write_atomic(&path, bytes)?;
        }
        Ok(hash)
    }

    pub fn job_dir(&self, id: &str) -> PathBuf {
        self.root.join("jobs").join(id)
    }

    pub fn tile_path(&self, job: &str, tile: u32) -> PathBuf {
        self.job_dir(job).join("tiles").join(format!("{tile}.f32"))
    }

    pub fn output_path(&self, job: &str, file: &str) -> PathBuf {
        self.job_dir(job).join("out").join(file)
    }

    pub fn next_seq(&self) -> Result<i64> {
        let db = self.db();
        let max: Option<i64> = db.query_row("SELECT MAX(seq) FROM jobs", [], |r| r.get(0)).optional()?.flatten();
        Ok(max.unwrap_or(0) + 1)
    }

    /// Records an accepted job with its files and tiles, in one transaction.
    pub fn insert_job(&self, job: &JobRecord, files: &[(String, String)], tiles: &[TileRecord]) -> Result<()> {
        std::fs::create_dir_all(self.job_dir(&job.id).join("tiles"))?;
        std::fs::create_dir_all(self.job_dir(&job.id).join("out"))?;
        let mut db = self.db();
        let tx = db.transaction()?;
        tx.execute(
            "INSERT INTO jobs (id, seq, created, priority, state, error, bundle, scene_path, images)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
            params![
                job.id,
                job.seq,
                job.created_unix,
                job.priority,
                job.state.as_str(),
                job.error,
                job.bundle,
                job.scene_path,
                serde_json::to_string(&job.images)?
            ],
        )?;
        for (path, blob) in files {
            tx.execute("INSERT INTO job_files (job_id, path, blob) VALUES (?1, ?2, ?3)", params![job.id, path, blob])?;
        }
        {
            let mut st = tx.prepare(
                "INSERT INTO tiles (job_id, idx, image, x, y, w, h, s0, s1, done) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9,?10)",
            )?;
            for t in tiles {
                st.execute(params![
                    job.id,
                    t.index,
                    t.image,
                    t.rect.x,
                    t.rect.y,
                    t.rect.width,
                    t.rect.height,
                    t.samples_start,
                    t.samples_end,
                    t.done
                ])?;
            }
        }
        tx.commit()?;
        Ok(())
    }

    pub fn set_job_state(&self, id: &str, state: JobState, error: Option<&str>) -> Result<()> {
        self.db()
            .execute("UPDATE jobs SET state = ?2, error = ?3 WHERE id = ?1", params![id, state.as_str(), error])?;
        Ok(())
    }

    /// Writes a finished tile's pixels, then marks it done.
    pub fn save_tile(&self, job: &str, tile: u32, bytes: &[u8]) -> Result<()> {
        write_atomic(&self.tile_path(job, tile), bytes)?;
        self.db().execute("UPDATE tiles SET done = 1 WHERE job_id = ?1 AND idx = ?2", params![job, tile])?;
        Ok(())
    }

    pub fn load_tile(&self, job: &str, tile: u32) -> Result<Vec<u8>> {
        let p = self.tile_path(job, tile);
        std::fs::read(&p).with_context(|| format!("cannot read tile {}", p.display()))
    }

    /// Every job with its tiles, oldest first.
    pub fn load_all(&self) -> Result<Vec<(JobRecord, Vec<TileRecord>)>> {
        let db = self.db();
        let mut st = db.prepare(
            "SELECT id, seq, created, priority, state, error, bundle, scene_path, images FROM jobs ORDER BY seq",
        )?;
        let jobs: Vec<JobRecord> = st
            .query_map([], |r| {
                let images: String = r.get(8)?;
                Ok(JobRecord {
                    id: r.get(0)?,
                    seq: r.get(1)?,
                    created_unix: r.get(2)?,
                    priority: r.get(3)?,
                    state: JobState::parse(&r.get::<_, String>(4)?),
                    error: r.get(5)?,
                    bundle: r.get(6)?,
                    scene_path: r.get(7)?,
                    images: serde_json::from_str(&images).unwrap_or_default(),
                })
            })?
            .collect::<Result<_, _>>()?;
        let mut out = Vec::new();
        let mut tq =
            db.prepare("SELECT idx, image, x, y, w, h, s0, s1, done FROM tiles WHERE job_id = ?1 ORDER BY idx")?;
        for job in jobs {
            let tiles = tq
                .query_map([&job.id], |r| {
                    Ok(TileRecord {
                        index: r.get(0)?,
                        image: r.get(1)?,
                        rect: Rect { x: r.get(2)?, y: r.get(3)?, width: r.get(4)?, height: r.get(5)? },
                        samples_start: r.get(6)?,
                        samples_end: r.get(7)?,
                        done: r.get::<_, i64>(8)? != 0,
                    })
                })?
                .collect::<Result<_, _>>()?;
            out.push((job, tiles));
        }
        Ok(out)
    }
}

/// Writes through a temporary file and a rename, so that a crash never leaves half a file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().context("path without a parent")?;
    std::fs::create_dir_all(dir)?;
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(
        ".{}.{}.{n}.tmp",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("f"),
        std::process::id()
    ));
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} into place", path.display()))?;
    Ok(())
}
