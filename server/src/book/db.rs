//! The job book's SQLite database: its schema and versions, its own row types, and one
//! function per write the book makes. WAL with `synchronous=FULL`: a commit is on disk
//! when it returns, which is what lets the book acknowledge after committing. The one
//! exception is a finished tile's row (`mark_tile_done`), whose tile log record is the
//! durable copy.
//!
//! Schema versions (`PRAGMA user_version`):
//! - 1 (the first, `user_version` 0): `jobs` with the images as a JSON column in the
//!   tracer's serde shape, `job_files` naming one blob per file, `tiles`.
//! - 2: `images` rows (`settings` JSON in this module's own `StoredImage` shape, and
//!   whether the image is assembled), `jobs.finished`, a `counters` table (job numbers
//!   are never reused); files are hashed but stored only inside the bundle.
//! - 3: `tiles.stored_at`, a finished tile's offset in its image's tile log (NULL for
//!   the tiles of version 2, kept in a file each).
//! - 4: `jobs.owner`, the SHA-256 of the client token that submitted the job ("" for
//!   jobs of earlier versions and of servers without tokens: only the admin sees them
//!   once tokens are configured).
//! - 5: `jobs.warnings`, the scene's warnings as JSON (this module's `StoredWarning`).
//! - 6: for images rendered to a target error: `StoredImage.adaptive` (the target and
//!   the time limit; absent for the images of earlier versions, a sample count each),
//!   `images.stopped` (the time ran out: its queued tiles are not handed out again) and
//!   `images.result` (the final estimate and samples per pixel, JSON `StoredResult`).
//!   The tiles of their later rounds are rows like the first round's.

use anyhow::{anyhow, bail, Context, Result};
use rusqlite::{params, Connection, Transaction};
use serde::{Deserialize, Serialize};
use std::path::Path;

use tessera_common::render::Rect;
use tessera_common::scene::desc::{Gamma, TonemapDesc};
use tessera_common::scene::SceneWarning;

use crate::job::{AdaptiveSpec, ImageInfo, JobRecord, JobState, Stored, TileRecord};

pub const SCHEMA_VERSION: i64 = 6;

/// The schema of `SCHEMA_VERSION`, for a new database.
const SCHEMA: &str = "
    CREATE TABLE jobs (
        id TEXT PRIMARY KEY, seq INTEGER NOT NULL UNIQUE, created INTEGER NOT NULL, finished INTEGER,
        priority INTEGER NOT NULL, state TEXT NOT NULL, error TEXT,
        bundle TEXT NOT NULL, scene_path TEXT NOT NULL, owner TEXT NOT NULL DEFAULT '',
        warnings TEXT NOT NULL DEFAULT '[]');
    CREATE TABLE images (
        job_id TEXT NOT NULL, idx INTEGER NOT NULL, settings TEXT NOT NULL, assembled INTEGER NOT NULL,
        stopped INTEGER NOT NULL DEFAULT 0, result TEXT, PRIMARY KEY (job_id, idx));
    CREATE TABLE job_files (
        job_id TEXT NOT NULL, path TEXT NOT NULL, blob TEXT NOT NULL, PRIMARY KEY (job_id, path));
    CREATE TABLE tiles (
        job_id TEXT NOT NULL, idx INTEGER NOT NULL, image INTEGER NOT NULL,
        x INTEGER NOT NULL, y INTEGER NOT NULL, w INTEGER NOT NULL, h INTEGER NOT NULL,
        s0 INTEGER NOT NULL, s1 INTEGER NOT NULL, done INTEGER NOT NULL, stored_at INTEGER,
        PRIMARY KEY (job_id, idx));
    CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
    INSERT INTO counters VALUES ('job_seq', 0);";

/// An image's settings as the database keeps them: this module's own shape, so that a
/// change to the tracer's types cannot change what old rows mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredImage {
    camera: u32,
    camera_id: String,
    image_name: String,
    name: String,
    width: u32,
    height: u32,
    num_samples: u32,
    tonemap: Option<StoredTonemap>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    adaptive: Option<StoredAdaptive>,
}

/// What an image rendered to a target error ended with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StoredResult {
    pub estimate: Option<f64>,
    pub spp_mean: f64,
    pub spp_min: u32,
    pub spp_max: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StoredAdaptive {
    target_error: f64,
    time_limit_s: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StoredTonemap {
    key: f32,
    burn_percent: f32,
    saturation: f32,
    gamma: StoredGamma,
}

/// Externally tagged, as version 1 stored the tracer's `Gamma`: `{"Power": 2.2}` or `"Srgb"`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
enum StoredGamma {
    Power(f32),
    Srgb,
}

impl From<&ImageInfo> for StoredImage {
    fn from(i: &ImageInfo) -> Self {
        StoredImage {
            camera: i.camera,
            camera_id: i.camera_id.clone(),
            image_name: i.image_name.clone(),
            name: i.name.clone(),
            width: i.width,
            height: i.height,
            num_samples: i.num_samples,
            tonemap: i.tonemap.map(|t| StoredTonemap {
                key: t.key,
                burn_percent: t.burn_percent,
                saturation: t.saturation,
                gamma: match t.gamma {
                    Gamma::Power(g) => StoredGamma::Power(g),
                    Gamma::Srgb => StoredGamma::Srgb,
                },
            }),
            adaptive: i.adaptive.map(|a| StoredAdaptive { target_error: a.target_error, time_limit_s: a.time_limit_s }),
        }
    }
}

impl From<StoredImage> for ImageInfo {
    fn from(s: StoredImage) -> Self {
        ImageInfo {
            camera: s.camera,
            camera_id: s.camera_id,
            image_name: s.image_name,
            name: s.name,
            width: s.width,
            height: s.height,
            num_samples: s.num_samples,
            tonemap: s.tonemap.map(|t| TonemapDesc {
                key: t.key,
                burn_percent: t.burn_percent,
                saturation: t.saturation,
                gamma: match t.gamma {
                    StoredGamma::Power(g) => Gamma::Power(g),
                    StoredGamma::Srgb => Gamma::Srgb,
                },
            }),
            adaptive: s.adaptive.map(|a| AdaptiveSpec { target_error: a.target_error, time_limit_s: a.time_limit_s }),
        }
    }
}

/// A scene warning as the database keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredWarning {
    file: String,
    line: usize,
    element: String,
    message: String,
    suggestion: Option<String>,
}

impl From<&SceneWarning> for StoredWarning {
    fn from(w: &SceneWarning) -> Self {
        StoredWarning {
            file: w.file.clone(),
            line: w.line,
            element: w.element.clone(),
            message: w.message.clone(),
            suggestion: w.suggestion.clone(),
        }
    }
}

impl From<StoredWarning> for SceneWarning {
    fn from(w: StoredWarning) -> Self {
        SceneWarning { file: w.file, line: w.line, element: w.element, message: w.message, suggestion: w.suggestion }
    }
}

/// A job as loaded at start: its record, which images are assembled, its tiles.
pub struct LoadedJob {
    pub rec: JobRecord,
    pub assembled: Vec<bool>,
    /// Images whose time limit stopped them.
    pub stopped: Vec<bool>,
    /// What each assembled image rendered to a target error ended with.
    pub results: Vec<Option<StoredResult>>,
    pub tiles: Vec<TileRecord>,
}

/// What a submission stores; the database gives it its sequence number and id.
pub struct NewJob<'a> {
    pub created_unix: i64,
    pub priority: i64,
    pub owner: &'a str,
    pub bundle: &'a str,
    pub scene_path: &'a str,
    pub images: &'a [ImageInfo],
    pub warnings: &'a [SceneWarning],
    /// Each file's path and SHA-256 (the bytes are in the bundle).
    pub files: &'a [(String, String)],
    pub tiles: &'a [TileRecord],
}

pub struct Db {
    conn: Connection,
}

impl Db {
    /// Opens (or creates) the database and brings it to `SCHEMA_VERSION`.
    pub fn open(path: &Path) -> Result<Db> {
        let mut conn =
            Connection::open(path).with_context(|| format!("cannot open the job database {}", path.display()))?;
        conn.execute_batch("PRAGMA journal_mode=WAL; PRAGMA synchronous=FULL; PRAGMA foreign_keys=ON;")
            .context("cannot configure the job database")?;
        migrate(&mut conn)
            .with_context(|| format!("cannot bring {} to schema version {SCHEMA_VERSION}", path.display()))?;
        Ok(Db { conn })
    }

    /// Stores an accepted job with its images, files and tiles in one transaction;
    /// returns its record (state `queued`).
    pub fn insert_job(&mut self, new: &NewJob, make_id: impl FnOnce(i64) -> String) -> Result<JobRecord> {
        let tx = self.conn.transaction()?;
        // A counter, not MAX(seq): a deleted job's number is never handed out again.
        let seq: i64 =
            tx.query_row("UPDATE counters SET value = value + 1 WHERE name = 'job_seq' RETURNING value", [], |r| {
                r.get(0)
            })?;
        let rec = JobRecord {
            id: make_id(seq),
            seq,
            created_unix: new.created_unix,
            finished_unix: None,
            priority: new.priority,
            owner: new.owner.to_string(),
            state: JobState::Queued,
            error: None,
            bundle: new.bundle.to_string(),
            scene_path: new.scene_path.to_string(),
            images: new.images.to_vec(),
            warnings: new.warnings.to_vec(),
        };
        let warnings = serde_json::to_string(&new.warnings.iter().map(StoredWarning::from).collect::<Vec<_>>())?;
        tx.execute(
            "INSERT INTO jobs (id, seq, created, finished, priority, state, error, bundle, scene_path, owner, warnings)
             VALUES (?1, ?2, ?3, NULL, ?4, ?5, NULL, ?6, ?7, ?8, ?9)",
            params![
                rec.id,
                seq,
                rec.created_unix,
                rec.priority,
                rec.state.as_str(),
                rec.bundle,
                rec.scene_path,
                rec.owner,
                warnings
            ],
        )?;
        insert_images(&tx, &rec.id, new.images.iter().map(|i| (StoredImage::from(i), false)))?;
        {
            let mut st = tx.prepare("INSERT INTO job_files (job_id, path, blob) VALUES (?1, ?2, ?3)")?;
            for (path, hash) in new.files {
                st.execute(params![rec.id, path, hash])?;
            }
        }
        insert_tiles(&tx, &rec.id, new.tiles)?;
        tx.commit()?;
        Ok(rec)
    }

    /// Adds tiles to a job (the next round of an image rendered to a target error), in
    /// one transaction.
    pub fn add_tiles(&mut self, job: &str, tiles: &[TileRecord]) -> Result<()> {
        let tx = self.conn.transaction()?;
        insert_tiles(&tx, job, tiles)?;
        Ok(tx.commit()?)
    }

    /// Records that an image's time limit stopped it.
    pub fn stop_image(&mut self, job: &str, image: u32) -> Result<()> {
        let n =
            self.conn.execute("UPDATE images SET stopped = 1 WHERE job_id = ?1 AND idx = ?2", params![job, image])?;
        ensure_one(n, job)
    }

    pub fn set_state(&mut self, id: &str, state: JobState, error: Option<&str>, finished: Option<i64>) -> Result<()> {
        let n = self.conn.execute(
            "UPDATE jobs SET state = ?2, error = ?3, finished = ?4 WHERE id = ?1",
            params![id, state.as_str(), error, finished],
        )?;
        ensure_one(n, id)
    }

    /// Marks a tile finished without waiting for the disk (`synchronous=NORMAL` for this
    /// one commit): its record in the tile log is durable already, and `JobBook::open`
    /// finds again a commit that a power loss took. Halves the flushes per tile.
    pub fn mark_tile_done(&mut self, job: &str, tile: u32, stored: Stored) -> Result<()> {
        self.conn.pragma_update(None, "synchronous", "NORMAL")?;
        let n = set_tile_done(&self.conn, job, tile, stored);
        self.conn.pragma_update(None, "synchronous", "FULL")?;
        ensure_one(n?, job)
    }

    /// Marks tiles that `JobBook::open` recovered from a log finished, in one commit.
    pub fn mark_tiles_recovered(&mut self, job: &str, tiles: &[(u32, Stored)]) -> Result<()> {
        let tx = self.conn.transaction()?;
        for &(tile, stored) in tiles {
            ensure_one(set_tile_done(&tx, job, tile, stored)?, job)?;
        }
        Ok(tx.commit()?)
    }

    /// Records an assembled image, and the job done when `finished` is given, in one
    /// transaction.
    pub fn assemble_image(
        &mut self,
        job: &str,
        image: u32,
        finished: Option<i64>,
        result: Option<&StoredResult>,
    ) -> Result<()> {
        let tx = self.conn.transaction()?;
        let result = result.map(serde_json::to_string).transpose()?;
        let n = tx.execute(
            "UPDATE images SET assembled = 1, result = ?3 WHERE job_id = ?1 AND idx = ?2",
            params![job, image, result],
        )?;
        ensure_one(n, job)?;
        if let Some(t) = finished {
            tx.execute("UPDATE jobs SET state = 'done', finished = ?2 WHERE id = ?1", params![job, t])?;
        }
        tx.commit()?;
        Ok(())
    }

    /// Removes every row of a job, in one transaction.
    pub fn delete_job(&mut self, id: &str) -> Result<()> {
        let tx = self.conn.transaction()?;
        for table in ["tiles", "job_files", "images"] {
            tx.execute(&format!("DELETE FROM {table} WHERE job_id = ?1"), [id])?;
        }
        let n = tx.execute("DELETE FROM jobs WHERE id = ?1", [id])?;
        ensure_one(n, id)?;
        tx.commit()?;
        Ok(())
    }

    /// Every bundle some job still references.
    pub fn referenced_bundles(&self) -> Result<std::collections::HashSet<String>> {
        let mut st = self.conn.prepare("SELECT DISTINCT bundle FROM jobs")?;
        let rows = st.query_map([], |r| r.get::<_, String>(0))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Every job, oldest first. A row that does not parse is an error naming its job.
    pub fn load_all(&self) -> Result<Vec<LoadedJob>> {
        let mut st = self.conn.prepare(
            "SELECT id, seq, created, finished, priority, state, error, bundle, scene_path, owner, warnings FROM jobs ORDER BY seq",
        )?;
        let rows: Vec<(JobRecord, String, String)> = st
            .query_map([], |r| {
                let state: String = r.get(5)?;
                Ok((
                    JobRecord {
                        id: r.get(0)?,
                        seq: r.get(1)?,
                        created_unix: r.get(2)?,
                        finished_unix: r.get(3)?,
                        priority: r.get(4)?,
                        owner: r.get(9)?,
                        state: JobState::Queued,
                        error: r.get(6)?,
                        bundle: r.get(7)?,
                        scene_path: r.get(8)?,
                        images: Vec::new(),
                        warnings: Vec::new(),
                    },
                    state,
                    r.get(10)?,
                ))
            })?
            .collect::<Result<_, _>>()?;
        let mut images = self
            .conn
            .prepare("SELECT idx, settings, assembled, stopped, result FROM images WHERE job_id = ?1 ORDER BY idx")?;
        let mut tiles = self.conn.prepare(
            "SELECT idx, image, x, y, w, h, s0, s1, done, stored_at FROM tiles WHERE job_id = ?1 ORDER BY idx",
        )?;
        let mut out = Vec::with_capacity(rows.len());
        for (mut rec, state, warnings) in rows {
            let id = rec.id.clone();
            let warnings: Vec<StoredWarning> = serde_json::from_str(&warnings)
                .with_context(|| format!("job `{id}`: its stored warnings do not parse"))?;
            rec.warnings = warnings.into_iter().map(SceneWarning::from).collect();
            rec.state = JobState::parse(&state).ok_or_else(|| anyhow!("job `{id}` has an unknown state `{state}`"))?;
            let (mut assembled, mut stopped, mut results) = (Vec::new(), Vec::new(), Vec::new());
            let rows = images
                .query_map([&id], |r| {
                    Ok((
                        r.get::<_, u32>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, bool>(2)?,
                        r.get::<_, bool>(3)?,
                        r.get::<_, Option<String>>(4)?,
                    ))
                })?
                .collect::<Result<Vec<_>, _>>()?;
            for (k, (idx, settings, done, stop, result)) in rows.into_iter().enumerate() {
                if idx as usize != k {
                    bail!("job `{id}`: image rows skip from {k} to {idx}");
                }
                let s: StoredImage = serde_json::from_str(&settings)
                    .with_context(|| format!("job `{id}`: image {idx}'s stored settings do not parse"))?;
                rec.images.push(s.into());
                assembled.push(done);
                stopped.push(stop);
                let result = result
                    .map(|r| serde_json::from_str::<StoredResult>(&r))
                    .transpose()
                    .with_context(|| format!("job `{id}`: image {idx}'s stored result does not parse"))?;
                results.push(result);
            }
            if rec.images.is_empty() {
                bail!("job `{id}` has no images stored");
            }
            let t: Vec<TileRecord> = tiles
                .query_map([&id], |r| {
                    Ok(TileRecord {
                        index: r.get(0)?,
                        image: r.get(1)?,
                        rect: Rect { x: r.get(2)?, y: r.get(3)?, width: r.get(4)?, height: r.get(5)? },
                        samples_start: r.get(6)?,
                        samples_end: r.get(7)?,
                        pass_samples: 0,
                        stored: match (r.get::<_, i64>(8)? != 0, r.get::<_, Option<i64>>(9)?) {
                            (false, _) => None,
                            (true, None) => Some(Stored::File),
                            (true, Some(at)) => Some(Stored::Log(at.max(0) as u64)),
                        },
                    })
                })?
                .collect::<Result<_, _>>()
                .with_context(|| format!("job `{id}`: a tile row does not parse"))?;
            let mut t = t;
            for (k, tile) in t.iter_mut().enumerate() {
                if let Some(info) = rec.images.get(tile.image as usize) {
                    tile.pass_samples = info.pass_samples();
                }
                if tile.index as usize != k
                    || tile.image as usize >= rec.images.len()
                    || tile.samples_end <= tile.samples_start
                {
                    bail!("job `{id}`: tile row {k} is inconsistent ({tile:?})");
                }
            }
            out.push(LoadedJob { rec, assembled, stopped, results, tiles: t });
        }
        Ok(out)
    }

    /// `PRAGMA integrity_check`'s answer ("ok" when sound).
    pub fn integrity_check(&self) -> Result<String> {
        Ok(self.conn.query_row("PRAGMA integrity_check", [], |r| r.get(0))?)
    }
}

fn set_tile_done(conn: &Connection, job: &str, tile: u32, stored: Stored) -> Result<usize> {
    let at = match stored {
        Stored::Log(at) => Some(i64::try_from(at).context("a tile log offset past 2^63")?),
        Stored::File => None,
    };
    let mut st = conn.prepare_cached("UPDATE tiles SET done = 1, stored_at = ?3 WHERE job_id = ?1 AND idx = ?2")?;
    Ok(st.execute(params![job, tile, at])?)
}

fn ensure_one(n: usize, id: &str) -> Result<()> {
    if n == 0 {
        bail!("the job database has no row for `{id}`");
    }
    Ok(())
}

fn insert_tiles(tx: &Transaction, job: &str, tiles: &[TileRecord]) -> Result<()> {
    let mut st = tx.prepare(
        "INSERT INTO tiles (job_id, idx, image, x, y, w, h, s0, s1, done) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9,0)",
    )?;
    for t in tiles {
        st.execute(params![
            job,
            t.index,
            t.image,
            t.rect.x,
            t.rect.y,
            t.rect.width,
            t.rect.height,
            t.samples_start,
            t.samples_end
        ])?;
    }
    Ok(())
}

fn insert_images(tx: &Transaction, job: &str, images: impl Iterator<Item = (StoredImage, bool)>) -> Result<()> {
    let mut st = tx.prepare("INSERT INTO images (job_id, idx, settings, assembled) VALUES (?1, ?2, ?3, ?4)")?;
    for (k, (img, assembled)) in images.enumerate() {
        st.execute(params![job, k as i64, serde_json::to_string(&img)?, assembled])?;
    }
    Ok(())
}

/// Brings the schema to `SCHEMA_VERSION`, one version a step, each step one transaction.
fn migrate(conn: &mut Connection) -> Result<()> {
    let mut version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version == 0 {
        let has_jobs: bool =
            conn.query_row("SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = 'jobs'", [], |r| {
                r.get::<_, i64>(0).map(|n| n > 0)
            })?;
        if !has_jobs {
            let tx = conn.transaction()?;
            tx.execute_batch(SCHEMA)?;
            tx.pragma_update(None, "user_version", SCHEMA_VERSION)?;
            tx.commit()?;
            return Ok(());
        }
        // Version 1 never set user_version.
        version = 1;
    }
    if version > SCHEMA_VERSION {
        bail!("the database is of schema version {version}, newer than this server's {SCHEMA_VERSION}: run a newer tessera-server");
    }
    if version == 1 {
        let tx = conn.transaction()?;
        migrate_v1_to_v2(&tx)?;
        tx.pragma_update(None, "user_version", 2)?;
        tx.commit()?;
        version = 2;
    }
    if version == 2 {
        let tx = conn.transaction()?;
        tx.execute_batch("ALTER TABLE tiles ADD COLUMN stored_at INTEGER;")?;
        tx.pragma_update(None, "user_version", 3)?;
        tx.commit()?;
        version = 3;
    }
    if version == 3 {
        let tx = conn.transaction()?;
        tx.execute_batch("ALTER TABLE jobs ADD COLUMN owner TEXT NOT NULL DEFAULT '';")?;
        tx.pragma_update(None, "user_version", 4)?;
        tx.commit()?;
        version = 4;
    }
    if version == 4 {
        let tx = conn.transaction()?;
        tx.execute_batch("ALTER TABLE jobs ADD COLUMN warnings TEXT NOT NULL DEFAULT '[]';")?;
        tx.pragma_update(None, "user_version", 5)?;
        tx.commit()?;
        version = 5;
    }
    if version == 5 {
        let tx = conn.transaction()?;
        tx.execute_batch(
            "ALTER TABLE images ADD COLUMN stopped INTEGER NOT NULL DEFAULT 0;
             ALTER TABLE images ADD COLUMN result TEXT;",
        )?;
        tx.pragma_update(None, "user_version", 6)?;
        tx.commit()?;
    }
    Ok(())
}

fn migrate_v1_to_v2(tx: &Transaction) -> Result<()> {
    tx.execute_batch(
        "CREATE TABLE images (
            job_id TEXT NOT NULL, idx INTEGER NOT NULL, settings TEXT NOT NULL, assembled INTEGER NOT NULL,
            PRIMARY KEY (job_id, idx));
         ALTER TABLE jobs ADD COLUMN finished INTEGER;",
    )?;
    let jobs: Vec<(String, String, String)> = {
        let mut st = tx.prepare("SELECT id, state, images FROM jobs")?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        rows.collect::<Result<_, _>>()?
    };
    for (id, state, images) in jobs {
        // Version 1 stored the images in the tracer's serde shape, which `StoredImage`
        // repeats field for field.
        let imgs: Vec<StoredImage> = serde_json::from_str(&images)
            .with_context(|| format!("job `{id}`: its version-1 image list does not parse"))?;
        let done = state == "done";
        insert_images(tx, &id, imgs.into_iter().map(|i| (i, done)))?;
    }
    tx.execute_batch(
        "ALTER TABLE jobs DROP COLUMN images;
         UPDATE jobs SET finished = created WHERE state IN ('done', 'failed', 'cancelled');
         CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
         INSERT INTO counters SELECT 'job_seq', COALESCE(MAX(seq), 0) FROM jobs;",
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The schema of version 1, exactly as the first server created it.
    const SCHEMA_V1: &str = "
        PRAGMA journal_mode=WAL;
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
            PRIMARY KEY (job_id, idx));";

    /// A version-1 row's images, as version 1 wrote them (the tracer's TonemapDesc).
    const V1_IMAGES: &str = r#"[{"camera":0,"camera_id":"1","image_name":"a.exr","name":"a","width":4,"height":2,"num_samples":1,"tonemap":{"key":0.18,"burn_percent":1.0,"saturation":1.0,"gamma":{"Power":2.2}}},{"camera":1,"camera_id":"2","image_name":"b.png","name":"b","width":4,"height":2,"num_samples":1,"tonemap":null}]"#;

    #[test]
    fn a_version_1_database_is_migrated_with_its_jobs() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("tessera.sqlite");
        {
            let c = Connection::open(&path).unwrap();
            c.execute_batch(SCHEMA_V1).unwrap();
            for (id, seq, state) in [("j1-a", 1, "done"), ("j2-b", 2, "running")] {
                c.execute(
                    "INSERT INTO jobs VALUES (?1, ?2, 100, 0, ?3, NULL, 'bundle', 's.xml', ?4)",
                    params![id, seq, state, V1_IMAGES],
                )
                .unwrap();
                c.execute("INSERT INTO tiles VALUES (?1, 0, 0, 0, 0, 4, 2, 0, 1, 1)", [id]).unwrap();
                c.execute("INSERT INTO tiles VALUES (?1, 1, 1, 0, 0, 4, 2, 0, 1, 0)", [id]).unwrap();
            }
        }
        let db = Db::open(&path).unwrap();
        let v: i64 = db.conn.query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(v, SCHEMA_VERSION);
        let jobs = db.load_all().unwrap();
        assert_eq!(jobs.len(), 2);
        let done = &jobs[0];
        assert_eq!((done.rec.state, done.rec.finished_unix), (JobState::Done, Some(100)));
        assert_eq!(done.assembled, vec![true, true]);
        assert_eq!(done.rec.images[0].tonemap.unwrap().gamma, Gamma::Power(2.2));
        assert_eq!(done.rec.images[1].tonemap, None);
        assert_eq!(jobs[1].assembled, vec![false, false]);
        assert_eq!(jobs[1].tiles.iter().map(|t| t.stored).collect::<Vec<_>>(), vec![Some(Stored::File), None]);
        drop(db);
        // Opening again changes nothing; numbering goes on after the old jobs.
        let mut db = Db::open(&path).unwrap();
        assert_eq!(db.load_all().unwrap().len(), 2);
        assert_eq!(sample_job(&mut db).seq, 3);
    }

    fn sample_job(db: &mut Db) -> JobRecord {
        let images = vec![ImageInfo {
            camera: 0,
            camera_id: "1".into(),
            image_name: "a.png".into(),
            name: "a".into(),
            width: 2,
            height: 2,
            num_samples: 1,
            tonemap: None,
            adaptive: None,
        }];
        let tiles = vec![TileRecord {
            index: 0,
            image: 0,
            rect: Rect { x: 0, y: 0, width: 2, height: 2 },
            samples_start: 0,
            samples_end: 1,
            pass_samples: 0,
            stored: None,
        }];
        let new = NewJob {
            created_unix: 5,
            priority: 0,
            owner: "o",
            warnings: &[],
            bundle: "b",
            scene_path: "s.xml",
            images: &images,
            files: &[("s.xml".into(), "h".into())],
            tiles: &tiles,
        };
        db.insert_job(&new, |seq| format!("j{seq}")).unwrap()
    }

    #[test]
    fn a_row_that_does_not_parse_names_its_job() {
        let d = tempfile::tempdir().unwrap();
        let mut db = Db::open(&d.path().join("t.sqlite")).unwrap();
        let rec = sample_job(&mut db);
        db.conn.execute("UPDATE images SET settings = '{\"camera\":\"x\"}' WHERE job_id = ?1", [&rec.id]).unwrap();
        let e = format!("{:#}", db.load_all().err().unwrap());
        assert!(e.contains("job `j1`") && e.contains("settings"), "{e}");
        db.conn.execute("UPDATE jobs SET state = 'lost' WHERE id = ?1", [&rec.id]).unwrap();
        let e = format!("{:#}", db.load_all().err().unwrap());
        assert!(e.contains("job `j1`") && e.contains("lost"), "{e}");
    }

    #[test]
    fn a_finished_tile_keeps_its_place_in_the_log() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.sqlite");
        let mut db = Db::open(&p).unwrap();
        let rec = sample_job(&mut db);
        db.mark_tile_done(&rec.id, 0, Stored::Log(1 << 40)).unwrap();
        drop(db);
        let tiles = &Db::open(&p).unwrap().load_all().unwrap()[0].tiles;
        assert_eq!(tiles[0].stored, Some(Stored::Log(1 << 40)));
    }

    #[test]
    fn a_newer_schema_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.sqlite");
        drop(Db::open(&p).unwrap());
        Connection::open(&p).unwrap().pragma_update(None, "user_version", 99).unwrap();
        let e = format!("{:#}", Db::open(&p).err().unwrap());
        assert!(e.contains("version 99"), "{e}");
    }

    #[test]
    fn deleting_a_job_removes_every_row() {
        let d = tempfile::tempdir().unwrap();
        let mut db = Db::open(&d.path().join("t.sqlite")).unwrap();
        let a = sample_job(&mut db);
        let b = sample_job(&mut db);
        assert_eq!((a.seq, b.seq), (1, 2));
        db.delete_job(&b.id).unwrap();
        assert_eq!(sample_job(&mut db).seq, 3, "the deleted newest job's number is not reused");
        db.delete_job(&a.id).unwrap();
        assert!(db.delete_job(&a.id).is_err(), "a second delete finds nothing");
        let left = db.load_all().unwrap();
        assert_eq!(left.len(), 1);
        for table in ["tiles", "job_files", "images"] {
            let n: i64 = db
                .conn
                .query_row(&format!("SELECT COUNT(*) FROM {table} WHERE job_id = ?1"), [&a.id], |r| r.get(0))
                .unwrap();
            assert_eq!(n, 0, "{table}");
        }
        assert_eq!(db.integrity_check().unwrap(), "ok");
    }
}
