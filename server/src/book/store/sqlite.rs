//! The embedded store: SQLite in one file of the data folder. WAL with
//! `synchronous=FULL`: a commit is on disk when it returns, which is what lets the book
//! acknowledge after committing. The one exception is a finished tile's row
//! (`mark_tile_done`), whose tile log record is the durable copy.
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
//! - 7: `workers` (registered workers, their secrets as SHA-256) and `tiles.holder`
//!   (the worker an unfinished tile was last handed to), so that a restarted server, or
//!   another one taking the store over, still knows the workers and who holds what.

use anyhow::{bail, Context, Result};
use rusqlite::{params, Connection, Transaction};
use std::collections::HashSet;
use std::path::Path;

use super::{
    image_settings, loaded_event, loaded_job, loaded_mode, EventCounts, ImageRow, JobRow, LoadedJob, NewJob, Store,
    StoredImage, StoredResult, StoredWorker, TileRow, SCHEMA_VERSION,
};
use crate::job::{JobEvent, JobRecord, JobState, Stored, TileRecord};

/// The schema of `SCHEMA_VERSION`, for a new database.
const SCHEMA: &str = "
    CREATE TABLE jobs (
        id TEXT PRIMARY KEY, seq INTEGER NOT NULL UNIQUE, created INTEGER NOT NULL, finished INTEGER,
        priority INTEGER NOT NULL, state TEXT NOT NULL, error TEXT,
        bundle TEXT NOT NULL, scene_path TEXT NOT NULL, owner TEXT NOT NULL DEFAULT '',
        warnings TEXT NOT NULL DEFAULT '[]', name TEXT NOT NULL DEFAULT '', paused INTEGER NOT NULL DEFAULT 0,
        started INTEGER);
    CREATE TABLE job_events (
        job_id TEXT NOT NULL, n INTEGER NOT NULL, at INTEGER NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL,
        PRIMARY KEY (job_id, n));
    CREATE TABLE images (
        job_id TEXT NOT NULL, idx INTEGER NOT NULL, settings TEXT NOT NULL, assembled INTEGER NOT NULL,
        stopped INTEGER NOT NULL DEFAULT 0, result TEXT, PRIMARY KEY (job_id, idx));
    CREATE TABLE job_files (
        job_id TEXT NOT NULL, path TEXT NOT NULL, blob TEXT NOT NULL, PRIMARY KEY (job_id, path));
    CREATE TABLE tiles (
        job_id TEXT NOT NULL, idx INTEGER NOT NULL, image INTEGER NOT NULL,
        x INTEGER NOT NULL, y INTEGER NOT NULL, w INTEGER NOT NULL, h INTEGER NOT NULL,
        s0 INTEGER NOT NULL, s1 INTEGER NOT NULL, done INTEGER NOT NULL, stored_at INTEGER, holder TEXT,
        PRIMARY KEY (job_id, idx));
    CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
    INSERT INTO counters VALUES ('job_seq', 0);
    CREATE TABLE workers (
        id TEXT PRIMARY KEY, hostname TEXT NOT NULL, threads INTEGER NOT NULL, secret TEXT NOT NULL,
        registered INTEGER NOT NULL, local INTEGER NOT NULL DEFAULT 0, mode TEXT NOT NULL DEFAULT 'active',
        reason TEXT NOT NULL DEFAULT '');";

/// Version 8: jobs' names, starts and pauses, and their event logs. An older job's name
/// stays empty, and is read as its scene file's stem (`job::default_name`).
const MIGRATE_V7_TO_V8: &str = "
    ALTER TABLE jobs ADD COLUMN name TEXT NOT NULL DEFAULT '';
    ALTER TABLE jobs ADD COLUMN paused INTEGER NOT NULL DEFAULT 0;
    ALTER TABLE jobs ADD COLUMN started INTEGER;
    ALTER TABLE workers ADD COLUMN mode TEXT NOT NULL DEFAULT 'active';
    ALTER TABLE workers ADD COLUMN reason TEXT NOT NULL DEFAULT '';
    CREATE TABLE job_events (
        job_id TEXT NOT NULL, n INTEGER NOT NULL, at INTEGER NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL,
        PRIMARY KEY (job_id, n));";

pub struct SqliteStore {
    conn: Connection,
}

impl SqliteStore {
    /// Opens (or creates) the database and brings it to `SCHEMA_VERSION`.
    pub fn open(path: &Path) -> Result<SqliteStore> {
        let mut conn =
            Connection::open(path).with_context(|| format!("cannot open the job database {}", path.display()))?;
        conn.execute_batch("PRAGMA journal_mode=WAL; PRAGMA synchronous=FULL; PRAGMA foreign_keys=ON;")
            .context("cannot configure the job database")?;
        migrate(&mut conn)
            .with_context(|| format!("cannot bring {} to schema version {SCHEMA_VERSION}", path.display()))?;
        Ok(SqliteStore { conn })
    }

    /// One transaction whose commit does not wait for the disk (`synchronous=NORMAL` for
    /// its commit alone); rolled back when `f` fails.
    fn unflushed(&mut self, f: impl FnOnce(&Transaction) -> Result<()>) -> Result<()> {
        self.conn.pragma_update(None, "synchronous", "NORMAL")?;
        let done = self.conn.transaction().map_err(anyhow::Error::from).and_then(|tx| {
            f(&tx)?;
            Ok(tx.commit()?)
        });
        self.conn.pragma_update(None, "synchronous", "FULL")?;
        done
    }
}

impl Store for SqliteStore {
    fn insert_job(&mut self, new: &NewJob, make_id: fn(i64) -> String) -> Result<JobRecord> {
        let tx = self.conn.transaction()?;
        let seq: i64 =
            tx.query_row("UPDATE counters SET value = value + 1 WHERE name = 'job_seq' RETURNING value", [], |r| {
                r.get(0)
            })?;
        let rec = new.record(seq, make_id);
        tx.execute(
            "INSERT INTO jobs (id, seq, created, finished, priority, state, error, bundle, scene_path, owner, warnings,
                               name)
             VALUES (?1, ?2, ?3, NULL, ?4, ?5, NULL, ?6, ?7, ?8, ?9, ?10)",
            params![
                rec.id,
                seq,
                rec.created_unix,
                rec.priority,
                rec.state.as_str(),
                rec.bundle,
                rec.scene_path,
                rec.owner,
                new.warnings_json()?,
                rec.name
            ],
        )?;
        let settings = new.images.iter().map(image_settings).collect::<Result<Vec<_>>>()?;
        insert_images(&tx, &rec.id, settings.iter().map(|s| (s.as_str(), false)))?;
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

    fn add_tiles(&mut self, job: &str, tiles: &[TileRecord]) -> Result<()> {
        let tx = self.conn.transaction()?;
        insert_tiles(&tx, job, tiles)?;
        Ok(tx.commit()?)
    }

    fn stop_image(&mut self, job: &str, image: u32) -> Result<()> {
        let n =
            self.conn.execute("UPDATE images SET stopped = 1 WHERE job_id = ?1 AND idx = ?2", params![job, image])?;
        ensure_one(n, job)
    }

    fn set_state(&mut self, id: &str, state: JobState, error: Option<&str>, finished: Option<i64>) -> Result<()> {
        let n = self.conn.execute(
            "UPDATE jobs SET state = ?2, error = ?3, finished = ?4 WHERE id = ?1",
            params![id, state.as_str(), error, finished],
        )?;
        ensure_one(n, id)
    }

    fn set_priority(&mut self, id: &str, priority: i64) -> Result<()> {
        let n = self.conn.execute("UPDATE jobs SET priority = ?2 WHERE id = ?1", params![id, priority])?;
        ensure_one(n, id)
    }

    fn start_job(&mut self, id: &str, at: i64) -> Result<()> {
        let n = self.conn.execute(
            "UPDATE jobs SET state = 'running', started = COALESCE(started, ?2) WHERE id = ?1",
            params![id, at],
        )?;
        ensure_one(n, id)
    }

    fn set_paused(&mut self, id: &str, paused: bool) -> Result<()> {
        let n = self.conn.execute("UPDATE jobs SET paused = ?2 WHERE id = ?1", params![id, paused])?;
        ensure_one(n, id)
    }

    fn add_event(&mut self, job: &str, n: u32, e: &JobEvent) -> Result<()> {
        self.unflushed(|tx| {
            tx.prepare_cached("INSERT INTO job_events (job_id, n, at, kind, detail) VALUES (?1, ?2, ?3, ?4, ?5)")?
                .execute(params![job, n, e.at_unix, e.kind.as_str(), e.detail])?;
            Ok(())
        })
    }

    fn load_events(&mut self, job: &str) -> Result<Vec<JobEvent>> {
        let mut st =
            self.conn.prepare_cached("SELECT at, kind, detail FROM job_events WHERE job_id = ?1 ORDER BY n")?;
        let rows: Vec<(i64, String, String)> =
            st.query_map([job], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?.collect::<Result<_, _>>()?;
        rows.into_iter().map(|(at, kind, detail)| loaded_event(job, at, &kind, detail)).collect()
    }

    fn job_files(&mut self, job: &str) -> Result<Vec<(String, String)>> {
        let mut st = self.conn.prepare_cached("SELECT path, blob FROM job_files WHERE job_id = ?1 ORDER BY path")?;
        let rows = st.query_map([job], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// `synchronous=NORMAL` for this one commit.
    fn mark_tiles_done(&mut self, tiles: &[(&str, u32, Stored)]) -> Result<()> {
        if tiles.is_empty() {
            return Ok(());
        }
        self.unflushed(|tx| {
            for &(job, tile, stored) in tiles {
                ensure_one(set_tile_done(tx, job, tile, stored)?, job)?;
            }
            Ok(())
        })
    }

    fn mark_tiles_recovered(&mut self, job: &str, tiles: &[(u32, Stored)]) -> Result<()> {
        let tx = self.conn.transaction()?;
        for &(tile, stored) in tiles {
            ensure_one(set_tile_done(&tx, job, tile, stored)?, job)?;
        }
        Ok(tx.commit()?)
    }

    fn assemble_image(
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

    fn delete_job(&mut self, id: &str) -> Result<()> {
        let tx = self.conn.transaction()?;
        for table in ["tiles", "job_files", "images", "job_events"] {
            tx.execute(&format!("DELETE FROM {table} WHERE job_id = ?1"), [id])?;
        }
        let n = tx.execute("DELETE FROM jobs WHERE id = ?1", [id])?;
        ensure_one(n, id)?;
        tx.commit()?;
        Ok(())
    }

    fn add_worker(&mut self, w: &StoredWorker) -> Result<()> {
        self.conn.execute(
            "INSERT INTO workers (id, hostname, threads, secret, registered, local) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![w.id, w.hostname, w.threads, w.secret, w.registered_unix, w.local],
        )?;
        Ok(())
    }

    fn remove_workers(&mut self, ids: &[String]) -> Result<()> {
        let tx = self.conn.transaction()?;
        for id in ids {
            tx.execute("DELETE FROM workers WHERE id = ?1", [id])?;
        }
        Ok(tx.commit()?)
    }

    /// `synchronous=NORMAL` for this one commit.
    fn lease_tiles(&mut self, worker: &str, tiles: &[(&str, u32)]) -> Result<()> {
        if tiles.is_empty() {
            return Ok(());
        }
        self.unflushed(|tx| {
            let mut st =
                tx.prepare_cached("UPDATE tiles SET holder = ?3 WHERE job_id = ?1 AND idx = ?2 AND done = 0")?;
            for &(job, tile) in tiles {
                ensure_one(st.execute(params![job, tile, worker])?, job)?;
            }
            Ok(())
        })
    }

    fn release_tiles(&mut self, job: &str, tile: Option<u32>) -> Result<()> {
        self.unflushed(|tx| {
            match tile {
                Some(t) => {
                    tx.execute("UPDATE tiles SET holder = NULL WHERE job_id = ?1 AND idx = ?2", params![job, t])?
                }
                None => tx.execute("UPDATE tiles SET holder = NULL WHERE job_id = ?1", params![job])?,
            };
            Ok(())
        })
    }

    fn load_workers(&mut self) -> Result<Vec<StoredWorker>> {
        let mut st = self.conn.prepare(
            "SELECT id, hostname, threads, secret, registered, local, mode, reason FROM workers ORDER BY id",
        )?;
        let rows: Vec<(StoredWorker, String)> = st
            .query_map([], |r| {
                let w = StoredWorker {
                    id: r.get(0)?,
                    hostname: r.get(1)?,
                    threads: r.get(2)?,
                    secret: r.get(3)?,
                    registered_unix: r.get(4)?,
                    local: r.get(5)?,
                    mode: Default::default(),
                    reason: r.get(7)?,
                };
                Ok((w, r.get(6)?))
            })?
            .collect::<Result<_, _>>()?;
        rows.into_iter().map(|(w, mode)| Ok(StoredWorker { mode: loaded_mode(&w.id, &mode)?, ..w })).collect()
    }

    fn set_worker_mode(&mut self, id: &str, mode: crate::job::WorkerMode, reason: &str) -> Result<()> {
        let n = self
            .conn
            .execute("UPDATE workers SET mode = ?2, reason = ?3 WHERE id = ?1", params![id, mode.as_str(), reason])?;
        ensure_one(n, id)
    }

    fn referenced_bundles(&mut self) -> Result<HashSet<String>> {
        let mut st = self.conn.prepare("SELECT DISTINCT bundle FROM jobs")?;
        let rows = st.query_map([], |r| r.get::<_, String>(0))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    fn load_all(&mut self) -> Result<Vec<LoadedJob>> {
        let mut st = self.conn.prepare(
            "SELECT id, seq, created, finished, priority, state, error, bundle, scene_path, owner, warnings,
                    name, paused, started
             FROM jobs ORDER BY seq",
        )?;
        let rows: Vec<JobRow> = st
            .query_map([], |r| {
                Ok(JobRow {
                    id: r.get(0)?,
                    seq: r.get(1)?,
                    created: r.get(2)?,
                    finished: r.get(3)?,
                    priority: r.get(4)?,
                    state: r.get(5)?,
                    error: r.get(6)?,
                    bundle: r.get(7)?,
                    scene_path: r.get(8)?,
                    owner: r.get(9)?,
                    warnings: r.get(10)?,
                    name: r.get(11)?,
                    paused: r.get(12)?,
                    started: r.get(13)?,
                })
            })?
            .collect::<Result<_, _>>()?;
        let mut images = self
            .conn
            .prepare("SELECT idx, settings, assembled, stopped, result FROM images WHERE job_id = ?1 ORDER BY idx")?;
        let mut tiles = self.conn.prepare(
            "SELECT idx, image, x, y, w, h, s0, s1, done, stored_at, holder FROM tiles WHERE job_id = ?1 ORDER BY idx",
        )?;
        let mut events = self.conn.prepare(
            "SELECT COUNT(*), COALESCE(SUM(kind = 'tile_failed'), 0),
                        COALESCE(SUM(kind IN ('priority', 'paused', 'resumed')), 0)
                 FROM job_events WHERE job_id = ?1",
        )?;
        let mut out = Vec::with_capacity(rows.len());
        for row in rows {
            let id = row.id.clone();
            let (lines, failures, changes): (i64, i64, i64) =
                events.query_row([&id], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
            let counts = EventCounts { lines: lines as u32, failures: failures as u32, changes: changes as u32 };
            let imgs = images
                .query_map([&id], |r| {
                    Ok(ImageRow {
                        idx: r.get(0)?,
                        settings: r.get(1)?,
                        assembled: r.get(2)?,
                        stopped: r.get(3)?,
                        result: r.get(4)?,
                    })
                })?
                .collect::<Result<Vec<_>, _>>()
                .with_context(|| format!("job `{id}`: an image row does not parse"))?;
            let t = tiles
                .query_map([&id], |r| {
                    Ok(TileRow {
                        idx: r.get(0)?,
                        image: r.get(1)?,
                        rect: [r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?],
                        s0: r.get(6)?,
                        s1: r.get(7)?,
                        done: r.get::<_, i64>(8)? != 0,
                        stored_at: r.get(9)?,
                        holder: r.get(10)?,
                    })
                })?
                .collect::<Result<Vec<_>, _>>()
                .with_context(|| format!("job `{id}`: a tile row does not parse"))?;
            out.push(loaded_job(row, imgs, t, counts)?);
        }
        Ok(out)
    }

    /// `PRAGMA integrity_check`'s answer.
    #[cfg(test)]
    fn integrity_check(&mut self) -> Result<String> {
        Ok(self.conn.query_row("PRAGMA integrity_check", [], |r| r.get(0))?)
    }
}

fn set_tile_done(conn: &Connection, job: &str, tile: u32, stored: Stored) -> Result<usize> {
    let at = super::stored_at(stored)?;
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

/// Image rows from their `settings` JSON and whether each is assembled.
fn insert_images<'a>(tx: &Transaction, job: &str, images: impl Iterator<Item = (&'a str, bool)>) -> Result<()> {
    let mut st = tx.prepare("INSERT INTO images (job_id, idx, settings, assembled) VALUES (?1, ?2, ?3, ?4)")?;
    for (k, (settings, assembled)) in images.enumerate() {
        st.execute(params![job, k as i64, settings, assembled])?;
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
        version = 6;
    }
    if version == 6 {
        let tx = conn.transaction()?;
        tx.execute_batch(
            "CREATE TABLE workers (
                id TEXT PRIMARY KEY, hostname TEXT NOT NULL, threads INTEGER NOT NULL, secret TEXT NOT NULL,
                registered INTEGER NOT NULL, local INTEGER NOT NULL DEFAULT 0);
             ALTER TABLE tiles ADD COLUMN holder TEXT;",
        )?;
        tx.pragma_update(None, "user_version", 7)?;
        tx.commit()?;
        version = 7;
    }
    if version == 7 {
        let tx = conn.transaction()?;
        tx.execute_batch(MIGRATE_V7_TO_V8)?;
        tx.pragma_update(None, "user_version", 8)?;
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
        let settings = imgs.iter().map(serde_json::to_string).collect::<Result<Vec<_>, _>>()?;
        let done = state == "done";
        insert_images(tx, &id, settings.iter().map(|s| (s.as_str(), done)))?;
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
    use super::super::tests::{sample_job, store_contract};
    use super::*;
    use crate::job::JobState;
    use tessera_tracer::scene::desc::Gamma;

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
        let mut db = SqliteStore::open(&path).unwrap();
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
        let mut db = SqliteStore::open(&path).unwrap();
        assert_eq!(db.load_all().unwrap().len(), 2);
        assert_eq!(sample_job(&mut db).seq, 3);
    }

    #[test]
    fn a_version_7_database_gets_names_pauses_and_event_logs() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("t.sqlite");
        {
            let mut db = SqliteStore::open(&path).unwrap();
            sample_job(&mut db);
            db.conn
                .execute_batch(
                    "ALTER TABLE jobs DROP COLUMN name; ALTER TABLE jobs DROP COLUMN paused;
                     ALTER TABLE jobs DROP COLUMN started; DROP TABLE job_events;
                     ALTER TABLE workers DROP COLUMN mode; ALTER TABLE workers DROP COLUMN reason;
                     PRAGMA user_version = 7;",
                )
                .unwrap();
        }
        let mut db = SqliteStore::open(&path).unwrap();
        let v: i64 = db.conn.query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(v, SCHEMA_VERSION);
        let jobs = db.load_all().unwrap();
        // Its scene is `s.xml`: an old job is called by its scene file's stem.
        assert_eq!((jobs[0].rec.name.as_str(), jobs[0].rec.paused, jobs[0].rec.started_unix), ("s", false, None));
        assert!(db.load_events(&jobs[0].rec.id).unwrap().is_empty());
    }

    #[test]
    fn a_row_that_does_not_parse_names_its_job() {
        let d = tempfile::tempdir().unwrap();
        let mut db = SqliteStore::open(&d.path().join("t.sqlite")).unwrap();
        let rec = sample_job(&mut db);
        db.conn.execute("UPDATE images SET settings = '{\"camera\":\"x\"}' WHERE job_id = ?1", [&rec.id]).unwrap();
        let e = format!("{:#}", db.load_all().err().unwrap());
        assert!(e.contains("job `j1`") && e.contains("settings"), "{e}");
        db.conn.execute("UPDATE jobs SET state = 'lost' WHERE id = ?1", [&rec.id]).unwrap();
        let e = format!("{:#}", db.load_all().err().unwrap());
        assert!(e.contains("job `j1`") && e.contains("lost"), "{e}");
    }

    #[test]
    fn a_newer_schema_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.sqlite");
        drop(SqliteStore::open(&p).unwrap());
        Connection::open(&p).unwrap().pragma_update(None, "user_version", 99).unwrap();
        let e = format!("{:#}", SqliteStore::open(&p).err().unwrap());
        assert!(e.contains("version 99"), "{e}");
    }

    #[test]
    fn the_store_contract_holds_and_deleting_leaves_no_row() {
        let d = tempfile::tempdir().unwrap();
        let mut db = SqliteStore::open(&d.path().join("t.sqlite")).unwrap();
        store_contract(&mut db);
        for table in ["tiles", "job_files", "images", "job_events"] {
            let n: i64 = db
                .conn
                .query_row(&format!("SELECT COUNT(*) FROM {table} WHERE job_id = 'j2'"), [], |r| r.get(0))
                .unwrap();
            assert_eq!(n, 0, "{table}");
        }
    }
}
