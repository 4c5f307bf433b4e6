//! The PostgreSQL store (`--store postgres://…`): the same tables as the embedded
//! store's, in PostgreSQL's types, reached through the `postgres` crate's blocking
//! client (the book commits under its own lock on blocking threads, as with SQLite, so
//! an async driver would only be wrapped back into blocking calls).
//!
//! Commits are durable when they return, except a lease's and a finished tile's rows:
//! the session runs with `synchronous_commit` off, and every other write is a
//! transaction that turns it on for itself (`durable`). A finished tile's durable copy is
//! its tile log record, as with SQLite's `synchronous=NORMAL` for that commit; a lease a
//! crash of the database took is handed out again. Those two are one prepared statement
//! each (one round trip), the farm's hot path.
//!
//! One owner per store: the owning server holds a session advisory lock for as long as
//! its connection lives; other servers on the same database wait as standbys
//! (`StoreHeld`) and the first to get the lock once the owner's connection goes takes
//! over. A connection that drops is opened again on the next call, which takes the lock
//! again; if another server took it meanwhile, this one exits (it is fenced off: every
//! lease and result is committed on the lock-holding connection before it counts).
//!
//! Schema versions are a row of `schema_version`; the first is 7, SQLite's version 7.

use anyhow::{anyhow, bail, Context, Result};
use postgres::{Client, Config, NoTls, Statement, Transaction};

use super::pg_tls::{connector, is_local, split_url, StoreTls};
use std::collections::{HashMap, HashSet};
use std::str::FromStr;
use std::time::Duration;

use super::{
    image_settings, loaded_event, loaded_job, loaded_mode, stored_at, EventCounts, ImageRow, JobRow, LoadedJob, NewJob,
    Store, StoreHeld, StoredResult, StoredWorker, TileRow, SCHEMA_VERSION,
};
use crate::job::{JobEvent, JobRecord, JobState, Stored, TileRecord};

/// The advisory lock key one server holds on its store ("tessera" in ASCII).
const SERVER_LOCK: i64 = 0x0074_6573_7365_7261;

/// The schema of `SCHEMA_VERSION`, for a new database.
const SCHEMA: &str = "
    CREATE TABLE jobs (
        id TEXT PRIMARY KEY, seq BIGINT NOT NULL UNIQUE, created BIGINT NOT NULL, finished BIGINT,
        priority BIGINT NOT NULL, state TEXT NOT NULL, error TEXT,
        bundle TEXT NOT NULL, scene_path TEXT NOT NULL, owner TEXT NOT NULL DEFAULT '',
        warnings TEXT NOT NULL DEFAULT '[]', name TEXT NOT NULL DEFAULT '', paused BOOLEAN NOT NULL DEFAULT FALSE,
        started BIGINT);
    CREATE TABLE job_events (
        job_id TEXT NOT NULL, n BIGINT NOT NULL, at BIGINT NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL,
        PRIMARY KEY (job_id, n));
    CREATE TABLE images (
        job_id TEXT NOT NULL, idx BIGINT NOT NULL, settings TEXT NOT NULL, assembled BOOLEAN NOT NULL,
        stopped BOOLEAN NOT NULL DEFAULT FALSE, result TEXT, PRIMARY KEY (job_id, idx));
    CREATE TABLE job_files (
        job_id TEXT NOT NULL, path TEXT NOT NULL, blob TEXT NOT NULL, PRIMARY KEY (job_id, path));
    CREATE TABLE tiles (
        job_id TEXT NOT NULL, idx BIGINT NOT NULL, image BIGINT NOT NULL,
        x BIGINT NOT NULL, y BIGINT NOT NULL, w BIGINT NOT NULL, h BIGINT NOT NULL,
        s0 BIGINT NOT NULL, s1 BIGINT NOT NULL, done BOOLEAN NOT NULL, stored_at BIGINT, holder TEXT,
        PRIMARY KEY (job_id, idx));
    CREATE TABLE counters (name TEXT PRIMARY KEY, value BIGINT NOT NULL);
    INSERT INTO counters VALUES ('job_seq', 0);
    CREATE TABLE workers (
        id TEXT PRIMARY KEY, hostname TEXT NOT NULL, threads BIGINT NOT NULL, secret TEXT NOT NULL,
        registered BIGINT NOT NULL, local BOOLEAN NOT NULL DEFAULT FALSE, mode TEXT NOT NULL DEFAULT 'active',
        reason TEXT NOT NULL DEFAULT '');";

/// Version 8: as SQLite's (`sqlite::MIGRATE_V7_TO_V8`).
const MIGRATE_V7_TO_V8: &str = "
    ALTER TABLE jobs ADD COLUMN name TEXT NOT NULL DEFAULT '';
    ALTER TABLE jobs ADD COLUMN paused BOOLEAN NOT NULL DEFAULT FALSE;
    ALTER TABLE jobs ADD COLUMN started BIGINT;
    ALTER TABLE workers ADD COLUMN mode TEXT NOT NULL DEFAULT 'active';
    ALTER TABLE workers ADD COLUMN reason TEXT NOT NULL DEFAULT '';
    CREATE TABLE job_events (
        job_id TEXT NOT NULL, n BIGINT NOT NULL, at BIGINT NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL,
        PRIMARY KEY (job_id, n));";

pub struct PgStore {
    config: Config,
    tls: StoreTls,
    /// The URL without its password, for messages.
    name: String,
    /// Always `Some` but while being dropped.
    client: Option<Client>,
    /// The hot path's statements, prepared on the current connection.
    hot: Hot,
}

struct Hot {
    lease: Statement,
    done: Statement,
    /// The same for one tile: a primary-key update, planned in microseconds, where the
    /// batch's statement takes a tenth of a millisecond to plan each time.
    lease_one: Statement,
    done_one: Statement,
}

impl Hot {
    fn prepare(c: &mut Client) -> Result<Hot> {
        Ok(Hot {
            // A batch in one statement, its tiles as arrays: one round trip however many,
            // and all of them or none (`whole`: every tile of the batch has its row).
            lease: c.prepare(
                "WITH b AS (SELECT * FROM unnest($2::text[], $3::bigint[]) AS b(job_id, idx)), \
                 whole AS (SELECT count(*) = cardinality($2::text[]) AS ok \
                           FROM tiles JOIN b USING (job_id, idx) WHERE NOT tiles.done) \
                 UPDATE tiles SET holder = $1 FROM b, whole \
                 WHERE whole.ok AND tiles.job_id = b.job_id AND tiles.idx = b.idx",
            )?,
            done: c.prepare(
                "WITH b AS (SELECT * FROM unnest($1::text[], $2::bigint[], $3::bigint[]) AS b(job_id, idx, stored_at)), \
                 whole AS (SELECT count(*) = cardinality($1::text[]) AS ok FROM tiles JOIN b USING (job_id, idx)) \
                 UPDATE tiles SET done = TRUE, stored_at = b.stored_at FROM b, whole \
                 WHERE whole.ok AND tiles.job_id = b.job_id AND tiles.idx = b.idx",
            )?,
            lease_one: c.prepare("UPDATE tiles SET holder = $1 WHERE job_id = $2 AND idx = $3 AND NOT done")?,
            done_one: c.prepare("UPDATE tiles SET done = TRUE, stored_at = $3 WHERE job_id = $1 AND idx = $2")?,
        })
    }
}

impl PgStore {
    /// Connects, takes the store's server lock and brings the schema to `SCHEMA_VERSION`.
    pub fn open(url: &str) -> Result<PgStore> {
        let name = super::StoreSpec::Postgres(url.to_string()).to_string();
        let (url, tls) = split_url(url).with_context(|| format!("{name}: its TLS options"))?;
        let mut config = Config::from_str(&url).with_context(|| format!("{name}: not a PostgreSQL URL"))?;
        if tls == StoreTls::Plain && !is_local(&config) {
            tracing::warn!(
                store = %name,
                "the connection to the store is plain TCP: add sslmode=require (and sslrootcert=CA.pem) to its URL"
            );
        }
        config.application_name("tessera-server");
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(Duration::from_secs(10));
        }
        let mut client = connect(&config, &tls, &name)?;
        migrate(&mut client).with_context(|| format!("cannot bring {name} to schema version {SCHEMA_VERSION}"))?;
        let hot = Hot::prepare(&mut client)?;
        Ok(PgStore { config, tls, name, client: Some(client), hot })
    }

    /// The connection, opened again (and the lock taken again) if it dropped.
    fn client(&mut self) -> Result<&mut Client> {
        if self.client.as_ref().is_none_or(Client::is_closed) {
            tracing::warn!(store = %self.name, "the connection to the store dropped; connecting again");
            match connect(&self.config, &self.tls, &self.name) {
                Ok(mut c) => {
                    self.hot = Hot::prepare(&mut c)?;
                    self.client = Some(c);
                }
                // The lock went with the connection and another server has it now: this
                // one's picture of the book is no longer the truth, and any write it made
                // (a tile log record, a lease) could contradict the new owner's. Stop at
                // once; a supervisor starts it again, as a standby.
                Err(e) if e.is::<StoreHeld>() => {
                    tracing::error!(store = %self.name, "another server took the store over; exiting");
                    eprintln!("error: {e:#}; this server lost the store to another one and exits");
                    std::process::exit(75);
                }
                Err(e) => return Err(e),
            }
        }
        Ok(self.client.as_mut().expect("connected above"))
    }

    /// The connection and the hot path's statements, prepared on it.
    fn hot(&mut self) -> Result<(&mut Client, &Hot)> {
        self.client()?;
        Ok((self.client.as_mut().expect("connected above"), &self.hot))
    }

    /// A transaction whose commit is flushed before it returns.
    fn durable(&mut self) -> Result<Transaction<'_>> {
        let mut tx = self.client()?.transaction()?;
        tx.batch_execute("SET LOCAL synchronous_commit TO ON")?;
        Ok(tx)
    }
}

impl Drop for PgStore {
    /// Closing the connection blocks on the client's own runtime, which must not happen
    /// on an async thread (the server's state is dropped on one at shutdown): there it
    /// closes on a thread of its own.
    fn drop(&mut self) {
        let Some(client) = self.client.take() else { return };
        if tokio::runtime::Handle::try_current().is_ok() {
            let _ = std::thread::spawn(move || drop(client)).join();
        }
    }
}

fn connect(config: &Config, tls: &StoreTls, name: &str) -> Result<Client> {
    let client = match tls {
        StoreTls::Plain => config.connect(NoTls),
        StoreTls::Verified { roots } => config.connect(connector(roots.as_deref())?),
    };
    let mut client = client.with_context(|| format!("cannot connect to {name}"))?;
    let locked: bool = client.query_one("SELECT pg_try_advisory_lock($1)", &[&SERVER_LOCK])?.get(0);
    if !locked {
        return Err(StoreHeld(name.to_string()).into());
    }
    client.batch_execute("SET synchronous_commit TO OFF")?;
    Ok(client)
}

impl Store for PgStore {
    fn insert_job(&mut self, new: &NewJob, make_id: fn(i64) -> String) -> Result<JobRecord> {
        let mut tx = self.durable()?;
        let seq: i64 =
            tx.query_one("UPDATE counters SET value = value + 1 WHERE name = 'job_seq' RETURNING value", &[])?.get(0);
        let rec = new.record(seq, make_id);
        tx.execute(
            "INSERT INTO jobs (id, seq, created, finished, priority, state, error, bundle, scene_path, owner, warnings,
                               name)
             VALUES ($1, $2, $3, NULL, $4, $5, NULL, $6, $7, $8, $9, $10)",
            &[
                &rec.id,
                &seq,
                &rec.created_unix,
                &rec.priority,
                &rec.state.as_str(),
                &rec.bundle,
                &rec.scene_path,
                &rec.owner,
                &new.warnings_json()?,
                &rec.name,
            ],
        )?;
        let settings = new.images.iter().map(image_settings).collect::<Result<Vec<_>>>()?;
        let idx: Vec<i64> = (0..settings.len() as i64).collect();
        tx.execute(
            "INSERT INTO images (job_id, idx, settings, assembled)
             SELECT $1, i, s, FALSE FROM UNNEST($2::BIGINT[], $3::TEXT[]) AS u(i, s)",
            &[&rec.id, &idx, &settings],
        )?;
        let (paths, blobs): (Vec<&str>, Vec<&str>) = new.files.iter().map(|(p, h)| (p.as_str(), h.as_str())).unzip();
        tx.execute(
            "INSERT INTO job_files (job_id, path, blob) SELECT $1, p, b FROM UNNEST($2::TEXT[], $3::TEXT[]) AS u(p, b)",
            &[&rec.id, &paths, &blobs],
        )?;
        insert_tiles(&mut tx, &rec.id, new.tiles)?;
        tx.commit()?;
        Ok(rec)
    }

    fn add_tiles(&mut self, job: &str, tiles: &[TileRecord]) -> Result<()> {
        let mut tx = self.durable()?;
        insert_tiles(&mut tx, job, tiles)?;
        Ok(tx.commit()?)
    }

    fn stop_image(&mut self, job: &str, image: u32) -> Result<()> {
        let mut tx = self.durable()?;
        let n =
            tx.execute("UPDATE images SET stopped = TRUE WHERE job_id = $1 AND idx = $2", &[&job, &i64::from(image)])?;
        ensure_one(n, job)?;
        Ok(tx.commit()?)
    }

    fn set_state(&mut self, id: &str, state: JobState, error: Option<&str>, finished: Option<i64>) -> Result<()> {
        let mut tx = self.durable()?;
        let n = tx.execute(
            "UPDATE jobs SET state = $2, error = $3, finished = $4 WHERE id = $1",
            &[&id, &state.as_str(), &error, &finished],
        )?;
        ensure_one(n, id)?;
        Ok(tx.commit()?)
    }

    fn set_priority(&mut self, id: &str, priority: i64) -> Result<()> {
        let mut tx = self.durable()?;
        let n = tx.execute("UPDATE jobs SET priority = $2 WHERE id = $1", &[&id, &priority])?;
        ensure_one(n, id)?;
        Ok(tx.commit()?)
    }

    fn start_job(&mut self, id: &str, at: i64) -> Result<()> {
        let mut tx = self.durable()?;
        let n = tx
            .execute("UPDATE jobs SET state = 'running', started = COALESCE(started, $2) WHERE id = $1", &[&id, &at])?;
        ensure_one(n, id)?;
        Ok(tx.commit()?)
    }

    fn set_paused(&mut self, id: &str, paused: bool) -> Result<()> {
        let mut tx = self.durable()?;
        let n = tx.execute("UPDATE jobs SET paused = $2 WHERE id = $1", &[&id, &paused])?;
        ensure_one(n, id)?;
        Ok(tx.commit()?)
    }

    /// Not flushed (the session's `synchronous_commit` is off).
    fn add_event(&mut self, job: &str, n: u32, e: &JobEvent) -> Result<()> {
        self.client()?.execute(
            "INSERT INTO job_events (job_id, n, at, kind, detail) VALUES ($1, $2, $3, $4, $5)",
            &[&job, &i64::from(n), &e.at_unix, &e.kind.as_str(), &e.detail],
        )?;
        Ok(())
    }

    fn load_events(&mut self, job: &str) -> Result<Vec<JobEvent>> {
        let rows =
            self.client()?.query("SELECT at, kind, detail FROM job_events WHERE job_id = $1 ORDER BY n", &[&job])?;
        rows.iter().map(|r| loaded_event(job, r.try_get(0)?, r.try_get::<_, &str>(1)?, r.try_get(2)?)).collect()
    }

    fn job_files(&mut self, job: &str) -> Result<Vec<(String, String)>> {
        let rows = self.client()?.query("SELECT path, blob FROM job_files WHERE job_id = $1 ORDER BY path", &[&job])?;
        rows.iter().map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).collect()
    }

    /// One statement, not flushed (the session's `synchronous_commit` is off).
    fn mark_tiles_done(&mut self, tiles: &[(&str, u32, Stored)]) -> Result<()> {
        if tiles.is_empty() {
            return Ok(());
        }
        if let [(job, tile, stored)] = tiles {
            let (c, hot) = self.hot()?;
            return ensure_one(c.execute(&hot.done_one, &[job, &i64::from(*tile), &stored_at(*stored)?])?, job);
        }
        let jobs: Vec<&str> = tiles.iter().map(|t| t.0).collect();
        let idx: Vec<i64> = tiles.iter().map(|t| i64::from(t.1)).collect();
        let at: Vec<Option<i64>> = tiles.iter().map(|t| stored_at(t.2)).collect::<Result<_>>()?;
        let (c, hot) = self.hot()?;
        // No row changed: a tile is missing, and the batch is refused whole.
        ensure_all(c.execute(&hot.done, &[&jobs, &idx, &at])?, &jobs)
    }

    fn mark_tiles_recovered(&mut self, job: &str, tiles: &[(u32, Stored)]) -> Result<()> {
        let mut tx = self.durable()?;
        for &(tile, stored) in tiles {
            ensure_one(set_tile_done(&mut tx, job, tile, stored)?, job)?;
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
        let result = result.map(serde_json::to_string).transpose()?;
        let mut tx = self.durable()?;
        let n = tx.execute(
            "UPDATE images SET assembled = TRUE, result = $3 WHERE job_id = $1 AND idx = $2",
            &[&job, &i64::from(image), &result],
        )?;
        ensure_one(n, job)?;
        if let Some(t) = finished {
            tx.execute("UPDATE jobs SET state = 'done', finished = $2 WHERE id = $1", &[&job, &t])?;
        }
        Ok(tx.commit()?)
    }

    fn delete_job(&mut self, id: &str) -> Result<()> {
        let mut tx = self.durable()?;
        for table in ["tiles", "job_files", "images", "job_events"] {
            tx.execute(&format!("DELETE FROM {table} WHERE job_id = $1"), &[&id])?;
        }
        let n = tx.execute("DELETE FROM jobs WHERE id = $1", &[&id])?;
        ensure_one(n, id)?;
        Ok(tx.commit()?)
    }

    fn add_worker(&mut self, w: &StoredWorker) -> Result<()> {
        let mut tx = self.durable()?;
        tx.execute(
            "INSERT INTO workers (id, hostname, threads, secret, registered, local) VALUES ($1, $2, $3, $4, $5, $6)",
            &[&w.id, &w.hostname, &w.threads, &w.secret, &w.registered_unix, &w.local],
        )?;
        Ok(tx.commit()?)
    }

    fn remove_workers(&mut self, ids: &[String]) -> Result<()> {
        self.client()?.execute("DELETE FROM workers WHERE id = ANY($1)", &[&ids])?;
        Ok(())
    }

    /// One statement, not flushed (the session's `synchronous_commit` is off).
    fn lease_tiles(&mut self, worker: &str, tiles: &[(&str, u32)]) -> Result<()> {
        if tiles.is_empty() {
            return Ok(());
        }
        if let [(job, tile)] = tiles {
            let (c, hot) = self.hot()?;
            return ensure_one(c.execute(&hot.lease_one, &[&worker, job, &i64::from(*tile)])?, job);
        }
        let jobs: Vec<&str> = tiles.iter().map(|t| t.0).collect();
        let idx: Vec<i64> = tiles.iter().map(|t| i64::from(t.1)).collect();
        let (c, hot) = self.hot()?;
        // No row changed: a tile is finished or missing, and the batch is refused whole.
        ensure_all(c.execute(&hot.lease, &[&worker, &jobs, &idx])?, &jobs)
    }

    /// Not flushed (the session's `synchronous_commit` is off).
    fn release_tiles(&mut self, job: &str, tile: Option<u32>) -> Result<()> {
        let c = self.client()?;
        match tile {
            Some(t) => {
                c.execute("UPDATE tiles SET holder = NULL WHERE job_id = $1 AND idx = $2", &[&job, &i64::from(t)])?
            }
            None => c.execute("UPDATE tiles SET holder = NULL WHERE job_id = $1", &[&job])?,
        };
        Ok(())
    }

    fn load_workers(&mut self) -> Result<Vec<StoredWorker>> {
        let rows = self.client()?.query(
            "SELECT id, hostname, threads, secret, registered, local, mode, reason FROM workers ORDER BY id",
            &[],
        )?;
        rows.iter()
            .map(|r| {
                let id: String = r.try_get(0)?;
                Ok(StoredWorker {
                    mode: loaded_mode(&id, r.try_get(6)?)?,
                    id,
                    hostname: r.try_get(1)?,
                    threads: r.try_get(2)?,
                    secret: r.try_get(3)?,
                    registered_unix: r.try_get(4)?,
                    local: r.try_get(5)?,
                    reason: r.try_get(7)?,
                })
            })
            .collect()
    }

    fn set_worker_mode(&mut self, id: &str, mode: crate::job::WorkerMode, reason: &str) -> Result<()> {
        let mut tx = self.durable()?;
        let n =
            tx.execute("UPDATE workers SET mode = $2, reason = $3 WHERE id = $1", &[&id, &mode.as_str(), &reason])?;
        ensure_one(n, id)?;
        Ok(tx.commit()?)
    }

    fn referenced_bundles(&mut self) -> Result<HashSet<String>> {
        let rows = self.client()?.query("SELECT DISTINCT bundle FROM jobs", &[])?;
        rows.iter().map(|r| Ok(r.try_get(0)?)).collect()
    }

    /// Three queries in one snapshot, grouped by job here (not a query per job).
    fn load_all(&mut self) -> Result<Vec<LoadedJob>> {
        let mut tx = self
            .client()?
            .build_transaction()
            .isolation_level(postgres::IsolationLevel::RepeatableRead)
            .read_only(true)
            .start()?;
        let jobs = tx.query(
            "SELECT id, seq, created, finished, priority, state, error, bundle, scene_path, owner, warnings,
                    name, paused, started
             FROM jobs ORDER BY seq",
            &[],
        )?;
        let mut events: HashMap<String, EventCounts> = HashMap::new();
        for r in tx.query(
            "SELECT job_id, COUNT(*), COUNT(*) FILTER (WHERE kind = 'tile_failed'),
                    COUNT(*) FILTER (WHERE kind IN ('priority', 'paused', 'resumed'))
             FROM job_events GROUP BY job_id",
            &[],
        )? {
            let (lines, failures, changes): (i64, i64, i64) = (r.try_get(1)?, r.try_get(2)?, r.try_get(3)?);
            let counts = EventCounts { lines: lines as u32, failures: failures as u32, changes: changes as u32 };
            events.insert(r.try_get(0)?, counts);
        }
        let mut images: HashMap<String, Vec<ImageRow>> = HashMap::new();
        for r in
            tx.query("SELECT job_id, idx, settings, assembled, stopped, result FROM images ORDER BY job_id, idx", &[])?
        {
            let job: String = r.try_get(0)?;
            let row = ImageRow {
                idx: r.try_get(1)?,
                settings: r.try_get(2)?,
                assembled: r.try_get(3)?,
                stopped: r.try_get(4)?,
                result: r.try_get(5)?,
            };
            images.entry(job).or_default().push(row);
        }
        let mut tiles: HashMap<String, Vec<TileRow>> = HashMap::new();
        for r in tx.query(
            "SELECT job_id, idx, image, x, y, w, h, s0, s1, done, stored_at, holder FROM tiles ORDER BY job_id, idx",
            &[],
        )? {
            let job: String = r.try_get(0)?;
            let row = TileRow {
                idx: r.try_get(1)?,
                image: r.try_get(2)?,
                rect: [r.try_get(3)?, r.try_get(4)?, r.try_get(5)?, r.try_get(6)?],
                s0: r.try_get(7)?,
                s1: r.try_get(8)?,
                done: r.try_get(9)?,
                stored_at: r.try_get(10)?,
                holder: r.try_get(11)?,
            };
            tiles.entry(job).or_default().push(row);
        }
        tx.commit()?;
        let mut out = Vec::with_capacity(jobs.len());
        for r in jobs {
            let id: String = r.try_get(0)?;
            let row = (|| -> Result<JobRow> {
                Ok(JobRow {
                    id: id.clone(),
                    seq: r.try_get(1)?,
                    created: r.try_get(2)?,
                    finished: r.try_get(3)?,
                    priority: r.try_get(4)?,
                    state: r.try_get(5)?,
                    error: r.try_get(6)?,
                    bundle: r.try_get(7)?,
                    scene_path: r.try_get(8)?,
                    owner: r.try_get(9)?,
                    warnings: r.try_get(10)?,
                    name: r.try_get(11)?,
                    paused: r.try_get(12)?,
                    started: r.try_get(13)?,
                })
            })()
            .with_context(|| format!("job `{id}`: its row does not parse"))?;
            let imgs = images.remove(&id).unwrap_or_default();
            let t = tiles.remove(&id).unwrap_or_default();
            let counts = events.remove(&id).unwrap_or_default();
            out.push(loaded_job(row, imgs, t, counts)?);
        }
        Ok(out)
    }

    /// The rows that must hang together: no image, file or tile row of a job that is
    /// not there, and a job counter at or past every job's number. (The engine checks
    /// its own pages; `amcheck` is for its administrator.)
    #[cfg(test)]
    fn integrity_check(&mut self) -> Result<String> {
        let c = self.client()?;
        let mut problems = Vec::new();
        for table in ["images", "job_files", "tiles", "job_events"] {
            let n: i64 = c
                .query_one(
                    &format!(
                        "SELECT COUNT(*) FROM {table} t WHERE NOT EXISTS (SELECT 1 FROM jobs j WHERE j.id = t.job_id)"
                    ),
                    &[],
                )?
                .get(0);
            if n > 0 {
                problems.push(format!("{n} {table} rows of no job"));
            }
        }
        let behind: bool = c
            .query_one(
                "SELECT COALESCE(MAX(seq), 0) > (SELECT value FROM counters WHERE name = 'job_seq') FROM jobs",
                &[],
            )?
            .get(0);
        if behind {
            problems.push("the job counter is behind the jobs' numbers".into());
        }
        Ok(if problems.is_empty() { "ok".into() } else { problems.join("; ") })
    }
}

fn set_tile_done(tx: &mut Transaction, job: &str, tile: u32, stored: Stored) -> Result<u64> {
    Ok(tx.execute(
        "UPDATE tiles SET done = TRUE, stored_at = $3 WHERE job_id = $1 AND idx = $2",
        &[&job, &i64::from(tile), &stored_at(stored)?],
    )?)
}

/// A batch's statement changed a row for each of its tiles (given distinct).
fn ensure_all(n: u64, jobs: &[&str]) -> Result<()> {
    if n != jobs.len() as u64 {
        bail!("the job database has rows for {n} of {} tiles (of jobs from `{}`)", jobs.len(), jobs[0]);
    }
    Ok(())
}

fn ensure_one(n: u64, id: &str) -> Result<()> {
    if n == 0 {
        bail!("the job database has no row for `{id}`");
    }
    Ok(())
}

/// A job's tiles in one statement (up to the tile cap's rows), as columns.
fn insert_tiles(tx: &mut Transaction, job: &str, tiles: &[TileRecord]) -> Result<()> {
    let col = |f: fn(&TileRecord) -> u32| tiles.iter().map(|t| i64::from(f(t))).collect::<Vec<i64>>();
    tx.execute(
        "INSERT INTO tiles (job_id, idx, image, x, y, w, h, s0, s1, done)
         SELECT $1, i, im, x, y, w, h, s0, s1, FALSE
         FROM UNNEST($2::BIGINT[], $3::BIGINT[], $4::BIGINT[], $5::BIGINT[], $6::BIGINT[], $7::BIGINT[], $8::BIGINT[], $9::BIGINT[])
              AS u(i, im, x, y, w, h, s0, s1)",
        &[
            &job,
            &col(|t| t.index),
            &col(|t| t.image),
            &col(|t| t.rect.x),
            &col(|t| t.rect.y),
            &col(|t| t.rect.width),
            &col(|t| t.rect.height),
            &col(|t| t.samples_start),
            &col(|t| t.samples_end),
        ],
    )?;
    Ok(())
}

/// Creates the schema in an empty database, or checks the version of an existing one.
/// Each later version is one step here, in the one transaction.
fn migrate(client: &mut Client) -> Result<()> {
    let mut tx = client.transaction()?;
    let exists: bool = tx.query_one("SELECT to_regclass('schema_version') IS NOT NULL", &[])?.get(0);
    if !exists {
        let has_jobs: bool = tx.query_one("SELECT to_regclass('jobs') IS NOT NULL", &[])?.get(0);
        if has_jobs {
            bail!("the database has a `jobs` table but no `schema_version`: it is not a Tessera store");
        }
        tx.batch_execute(SCHEMA)?;
        tx.batch_execute("CREATE TABLE schema_version (version BIGINT NOT NULL)")?;
        tx.execute("INSERT INTO schema_version VALUES ($1)", &[&SCHEMA_VERSION])?;
        return Ok(tx.commit()?);
    }
    let version: i64 = tx
        .query_opt("SELECT version FROM schema_version", &[])?
        .ok_or_else(|| anyhow!("`schema_version` is empty"))?
        .get(0);
    if version > SCHEMA_VERSION {
        bail!("the database is of schema version {version}, newer than this server's {SCHEMA_VERSION}: run a newer tessera-server");
    }
    if version < 7 {
        bail!("the database is of schema version {version}, which no PostgreSQL store ever had (the first is 7)");
    }
    if version == 7 {
        tx.batch_execute(MIGRATE_V7_TO_V8)?;
        tx.execute("UPDATE schema_version SET version = 8", &[])?;
    }
    Ok(tx.commit()?)
}

#[cfg(test)]
mod tests {
    use super::super::tests::store_contract;
    use super::*;

    /// A new empty database `{prefix}_{pid}` on the server at `base`: the admin connection
    /// (to drop it after), its name and its URL.
    fn fresh_database(base: &str, prefix: &str) -> (Client, String, String) {
        let base = base.trim_end_matches('/');
        let db = format!("{prefix}_{}", std::process::id());
        let mut admin = Client::connect(&format!("{base}/postgres"), NoTls).unwrap();
        admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db} WITH (FORCE)")).unwrap();
        admin.batch_execute(&format!("CREATE DATABASE {db}")).unwrap();
        let url = format!("{base}/{db}");
        (admin, db, url)
    }

    /// The store contract against a real PostgreSQL, when `TESSERA_TEST_POSTGRES` names
    /// a server to make a database on (`postgres://USER@HOST:PORT`, whose `postgres` database
    /// the test connects to; `.ci/run` starts one); under `CI=true` it must.
    #[test]
    fn the_store_contract_holds_on_postgres() {
        let Some(base) = std::env::var("TESSERA_TEST_POSTGRES").ok().filter(|s| !s.is_empty()) else {
            assert!(std::env::var("CI").as_deref() != Ok("true"), "CI=true needs TESSERA_TEST_POSTGRES");
            eprintln!("TESSERA_TEST_POSTGRES is not set: the PostgreSQL store is not exercised");
            return;
        };
        let (mut admin, db, url) = fresh_database(&base, "contract");
        {
            let mut store = PgStore::open(&url).unwrap();
            let second = PgStore::open(&url).err().expect("a second server on the store is refused");
            assert!(format!("{second:#}").contains("another tessera-server"), "{second:#}");
            store_contract(&mut store);
            store
                .client()
                .unwrap()
                .batch_execute("INSERT INTO tiles VALUES ('ghost', 0, 0, 0, 0, 1, 1, 0, 1, FALSE, NULL)")
                .unwrap();
            assert_eq!(store.integrity_check().unwrap(), "1 tiles rows of no job");
            store.client().unwrap().batch_execute("DELETE FROM tiles WHERE job_id = 'ghost'").unwrap();
            // Back to version 7 as it was, then brought to 8 again with its jobs.
            store
                .client()
                .unwrap()
                .batch_execute(
                    "ALTER TABLE jobs DROP COLUMN name; ALTER TABLE jobs DROP COLUMN paused;
                     ALTER TABLE jobs DROP COLUMN started; DROP TABLE job_events;
                     ALTER TABLE workers DROP COLUMN mode; ALTER TABLE workers DROP COLUMN reason;
                     UPDATE schema_version SET version = 7",
                )
                .unwrap();
        }
        {
            let mut store = PgStore::open(&url).unwrap();
            let jobs = store.load_all().unwrap();
            assert!(!jobs.is_empty() && jobs.iter().all(|j| j.rec.name == "s" && !j.rec.paused));
            store.client().unwrap().batch_execute("UPDATE schema_version SET version = 99").unwrap();
        }
        // Dropped: the lock is free again, and the newer version is refused.
        let e = PgStore::open(&url).err().expect("a newer schema is refused");
        assert!(format!("{e:#}").contains("version 99"), "{e:#}");
        admin.batch_execute(&format!("DROP DATABASE {db} WITH (FORCE)")).unwrap();
    }

    /// TLS to the store: `sslmode=verify-full` with the server's CA (`sslrootcert`)
    /// verifies and encrypts; `require` without it (the system's roots do not hold a
    /// self-signed certificate) is refused, naming the certificate; no `sslmode` is plain
    /// TCP. `TESSERA_TEST_POSTGRES_CA` names the throw-away server's CA certificate
    /// (`scripts/throwaway-postgres.sh` writes it); under `CI=true` it must.
    #[test]
    fn the_store_speaks_verified_tls_when_its_url_asks() {
        let env = |k: &str| std::env::var(k).ok().filter(|s| !s.is_empty());
        let (Some(base), Some(ca)) = (env("TESSERA_TEST_POSTGRES"), env("TESSERA_TEST_POSTGRES_CA")) else {
            assert!(env("CI").as_deref() != Some("true"), "CI=true needs TESSERA_TEST_POSTGRES and _CA");
            eprintln!("TESSERA_TEST_POSTGRES(_CA) is not set: TLS to the store is not exercised");
            return;
        };
        let (mut admin, db, url) = fresh_database(&base, "tls");
        let ssl = |url: &str| -> bool {
            let mut store = PgStore::open(url).unwrap_or_else(|e| panic!("{url}: {e:#}"));
            let row =
                store.client().unwrap().query_one("SELECT ssl FROM pg_stat_ssl WHERE pid = pg_backend_pid()", &[]);
            row.unwrap().get(0)
        };
        assert!(ssl(&format!("{url}?sslmode=verify-full&sslrootcert={ca}")), "not encrypted");
        assert!(!ssl(&url), "plain TCP was asked for");
        let e = PgStore::open(&format!("{url}?sslmode=require")).err().expect("an unknown issuer is refused");
        assert!(format!("{e:#}").to_lowercase().contains("certificate"), "{e:#}");
        admin.batch_execute(&format!("DROP DATABASE {db} WITH (FORCE)")).unwrap();
    }
}
