//! The job book's store: one interface (`Store`), two engines. The embedded SQLite file
//! in the data folder is the default; PostgreSQL (`--store postgres://…`) is the engine a
//! team already runs. Both keep the same tables and the same schema versions, and every
//! write the book makes is one method here, committed before it returns.
//!
//! This module holds what the engines share: the row types the database keeps (its own
//! small shapes, never the tracer's serde types, so a change to those cannot change what
//! old rows mean), their JSON, and the checks that turn rows back into jobs, where a row
//! that does not parse is an error naming its job. The engines only move rows.

mod pg_tls;
mod postgres;
mod sqlite;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::fmt;
use std::path::Path;

use tessera_tracer::render::Rect;
use tessera_tracer::scene::desc::{Gamma, TonemapDesc};
use tessera_tracer::scene::SceneWarning;

use crate::job::{AdaptiveSpec, ImageInfo, JobEvent, JobEventKind, JobRecord, JobState, Stored, TileRecord};
use tessera_tracer::passes::Pass;

pub use self::postgres::PgStore;
pub use sqlite::SqliteStore;

/// The schema version both engines are brought to. SQLite's versions 1–6 came before
/// the PostgreSQL store, whose databases start at 7; every later version is a step in both.
pub const SCHEMA_VERSION: i64 = 8;

/// Where the book keeps its rows: `--store`.
#[derive(Debug, Clone, PartialEq)]
pub enum StoreSpec {
    /// The embedded store: a SQLite file (`DATA/tessera.sqlite` unless named).
    Sqlite(Option<std::path::PathBuf>),
    /// A PostgreSQL database, by its connection URL.
    Postgres(String),
}

impl std::str::FromStr for StoreSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            Ok(StoreSpec::Postgres(s.to_string()))
        } else if let Some(path) = s.strip_prefix("sqlite:") {
            Ok(StoreSpec::Sqlite((!path.is_empty()).then(|| path.into())))
        } else {
            Err(format!(
                "`{s}` is not a store: give sqlite:PATH, sqlite: (the data folder's) or postgres://USER@HOST/DB"
            ))
        }
    }
}

impl fmt::Display for StoreSpec {
    /// The store as a log line may name it: never a password.
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            StoreSpec::Sqlite(None) => write!(f, "SQLite in the data folder"),
            StoreSpec::Sqlite(Some(p)) => write!(f, "SQLite at {}", p.display()),
            StoreSpec::Postgres(url) => write!(f, "PostgreSQL at {}", redact_password(url)),
        }
    }
}

/// `postgres://user:secret@host/db` → `postgres://user:***@host/db`.
fn redact_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else { return url.to_string() };
    let (auth, host) = match rest.rsplit_once('@') {
        Some((a, h)) => (a, h),
        None => return url.to_string(),
    };
    match auth.split_once(':') {
        Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
        None => url.to_string(),
    }
}

/// Another server owns the store (holds its lock): this one may wait as a standby.
#[derive(Debug, thiserror::Error)]
#[error("another tessera-server is using {0} (it holds the store's lock)")]
pub struct StoreHeld(pub String);

/// Opens the store `spec` names (the SQLite file under `data_dir` by default) at
/// `SCHEMA_VERSION`.
pub fn open(spec: &StoreSpec, default_sqlite: &Path) -> Result<Box<dyn Store>> {
    Ok(match spec {
        StoreSpec::Sqlite(path) => Box::new(SqliteStore::open(path.as_deref().unwrap_or(default_sqlite))?),
        StoreSpec::Postgres(url) => Box::new(PgStore::open(url)?),
    })
}

/// Every write the job book makes, each committed (durably, except where a method says)
/// before it returns, and the one read it makes at start.
pub trait Store: Send {
    /// Stores an accepted job with its images, files and tiles in one transaction;
    /// returns its record (state `queued`). Job numbers come from a counter, so a
    /// deleted job's number is never handed out again.
    fn insert_job(&mut self, new: &NewJob, make_id: fn(i64) -> String) -> Result<JobRecord>;
    /// Adds tiles to a job (the next round of an image rendered to a target error).
    fn add_tiles(&mut self, job: &str, tiles: &[TileRecord]) -> Result<()>;
    /// Records that an image's time limit stopped it.
    fn stop_image(&mut self, job: &str, image: u32) -> Result<()>;
    fn set_state(&mut self, id: &str, state: JobState, error: Option<&str>, finished: Option<i64>) -> Result<()>;
    /// A job's new priority (a user's change while it waits or runs).
    fn set_priority(&mut self, id: &str, priority: i64) -> Result<()>;
    /// A job's first tile was handed out: it is running since `at`.
    fn start_job(&mut self, id: &str, at: i64) -> Result<()>;
    /// A job paused or resumed.
    fn set_paused(&mut self, id: &str, paused: bool) -> Result<()>;
    /// Appends line `n` (0-based) of a job's event log, in a commit that does not wait
    /// for the disk: a log line a power loss takes is not work lost.
    fn add_event(&mut self, job: &str, n: u32, event: &JobEvent) -> Result<()>;
    /// A job's event log, oldest first.
    fn load_events(&mut self, job: &str) -> Result<Vec<JobEvent>>;
    /// A job's files: each path and its SHA-256 (what a re-run of it stores again).
    fn job_files(&mut self, job: &str) -> Result<Vec<(String, String)>>;
    /// Marks tiles finished (a worker's batch of results), in one transaction that does
    /// not wait for the disk: their records in the tile logs are durable already, and
    /// `JobBook::open` finds again a commit that a power loss took. Halves the flushes
    /// per result. Each names a tile of the store, or nothing is marked.
    fn mark_tiles_done(&mut self, tiles: &[(&str, u32, Stored)]) -> Result<()>;
    /// Marks tiles that `JobBook::open` recovered from a log finished, in one commit.
    fn mark_tiles_recovered(&mut self, job: &str, tiles: &[(u32, Stored)]) -> Result<()>;
    /// Records an assembled image, and the job done when `finished` is given, in one
    /// transaction.
    fn assemble_image(
        &mut self,
        job: &str,
        image: u32,
        finished: Option<i64>,
        result: Option<&StoredResult>,
    ) -> Result<()>;
    /// Removes every row of a job, in one transaction.
    fn delete_job(&mut self, id: &str) -> Result<()>;
    /// A worker registered (its secret only as a hash), so that another server taking
    /// over the store, or this one restarted, still knows it and its leases.
    fn add_worker(&mut self, w: &StoredWorker) -> Result<()>;
    /// An admin's choice for a worker, and why.
    fn set_worker_mode(&mut self, id: &str, mode: crate::job::WorkerMode, reason: &str) -> Result<()>;
    /// Workers that signed off or went silent.
    fn remove_workers(&mut self, ids: &[String]) -> Result<()>;
    /// Records the worker tiles were handed to (a batched lease), in one transaction,
    /// before the worker hears of them. Not flushed: a tile whose lease a crash of the
    /// store took is handed out again. Each names an unfinished tile, or nothing is
    /// recorded.
    fn lease_tiles(&mut self, worker: &str, tiles: &[(&str, u32)]) -> Result<()>;
    /// Forgets who holds a tile (one that failed and went back to the queue), or every
    /// tile of a job (`None`: a requeued job), so that a restart does not hand it back to
    /// its last holder. Not flushed: a holder a crash keeps only gets the tile again.
    fn release_tiles(&mut self, job: &str, tile: Option<u32>) -> Result<()>;
    /// Every registered worker.
    fn load_workers(&mut self) -> Result<Vec<StoredWorker>>;
    /// Every bundle some job still references.
    fn referenced_bundles(&mut self) -> Result<HashSet<String>>;
    /// Every job, oldest first. A row that does not parse is an error naming its job.
    fn load_all(&mut self) -> Result<Vec<LoadedJob>>;
    /// The engine's own consistency check: "ok" when sound, else what it found.
    #[cfg(test)]
    fn integrity_check(&mut self) -> Result<String>;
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
    /// Unfinished tiles and the worker each was last handed to.
    pub holders: Vec<(u32, String)>,
    /// How long its event log is, and how many of its lines are tile failures and changes.
    pub events: EventCounts,
}

/// The length of a job's event log (what the book needs to keep it bounded).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EventCounts {
    pub lines: u32,
    pub failures: u32,
    /// A user's changes (`JobEventKind::is_change`).
    pub changes: u32,
}

/// A registered worker as the store keeps it (`workers`).
#[derive(Debug, Clone, PartialEq)]
pub struct StoredWorker {
    pub id: String,
    pub hostname: String,
    pub threads: i64,
    /// The SHA-256 of its secret, in hex.
    pub secret: String,
    pub registered_unix: i64,
    /// One of the server's local pool (it dies with the server; dropped at start).
    pub local: bool,
    /// An admin's choice (`active`, `draining`, `disabled`) and why.
    pub mode: crate::job::WorkerMode,
    pub reason: String,
}

/// What a submission stores; the store gives it its sequence number and id.
pub struct NewJob<'a> {
    pub name: &'a str,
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

impl NewJob<'_> {
    /// The record of the job this stores as number `seq`.
    fn record(&self, seq: i64, make_id: fn(i64) -> String) -> JobRecord {
        JobRecord {
            id: make_id(seq),
            name: self.name.to_string(),
            paused: false,
            started_unix: None,
            seq,
            created_unix: self.created_unix,
            finished_unix: None,
            priority: self.priority,
            owner: self.owner.to_string(),
            state: JobState::Queued,
            error: None,
            bundle: self.bundle.to_string(),
            scene_path: self.scene_path.to_string(),
            images: self.images.to_vec(),
            warnings: self.warnings.to_vec(),
        }
    }

    fn warnings_json(&self) -> Result<String> {
        Ok(serde_json::to_string(&self.warnings.iter().map(StoredWarning::from).collect::<Vec<_>>())?)
    }
}

/// An image's settings as the database keeps them (`images.settings`).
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
    /// Absent from images of servers before a submit could scale its job.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    scale: Option<f32>,
    /// The render passes asked for, by name; absent without them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    passes: Vec<String>,
    /// Absent unless denoised.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    denoise: bool,
}

/// What an image rendered to a target error ended with (`images.result`).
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
    /// Absent from the images of servers before tiles reported rays.
    #[serde(default)]
    ray_counts: bool,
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
            adaptive: i.adaptive.map(|a| StoredAdaptive {
                target_error: a.target_error,
                time_limit_s: a.time_limit_s,
                ray_counts: a.ray_counts,
            }),
            scale: i.scale,
            passes: i.passes.iter().map(|p| p.name().to_string()).collect(),
            denoise: i.denoise,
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
            adaptive: s.adaptive.map(|a| AdaptiveSpec {
                target_error: a.target_error,
                time_limit_s: a.time_limit_s,
                ray_counts: a.ray_counts,
            }),
            scale: s.scale,
            // Names are checked at the submit; a release that adds a pass bumps the
            // schema version, so that an older server never meets a name it lacks.
            passes: s.passes.iter().filter_map(|n| Pass::ALL.into_iter().find(|p| p.name() == n)).collect(),
            denoise: s.denoise,
        }
    }
}

/// An image's `settings` column.
fn image_settings(info: &ImageInfo) -> Result<String> {
    Ok(serde_json::to_string(&StoredImage::from(info))?)
}

/// A scene warning as the database keeps it (`jobs.warnings`, a JSON list).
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

/// A `jobs` row as either engine reads it.
struct JobRow {
    id: String,
    name: String,
    paused: bool,
    started: Option<i64>,
    seq: i64,
    created: i64,
    finished: Option<i64>,
    priority: i64,
    state: String,
    error: Option<String>,
    bundle: String,
    scene_path: String,
    owner: String,
    warnings: String,
}

/// An `images` row.
struct ImageRow {
    idx: i64,
    settings: String,
    assembled: bool,
    stopped: bool,
    result: Option<String>,
}

/// A `tiles` row.
struct TileRow {
    idx: i64,
    image: i64,
    rect: [i64; 4],
    s0: i64,
    s1: i64,
    done: bool,
    stored_at: Option<i64>,
    holder: Option<String>,
}

/// A tile log offset as a column holds it.
fn stored_at(stored: Stored) -> Result<Option<i64>> {
    match stored {
        Stored::Log(at) => Ok(Some(i64::try_from(at).context("a tile log offset past 2^63")?)),
        Stored::File => Ok(None),
    }
}

/// One job back from its rows, checked: every column parses and fits, images are
/// numbered 0.., tiles are numbered 0.. and name an image of the job.
fn loaded_job(row: JobRow, images: Vec<ImageRow>, tiles: Vec<TileRow>, events: EventCounts) -> Result<LoadedJob> {
    let id = row.id;
    let warnings: Vec<StoredWarning> =
        serde_json::from_str(&row.warnings).with_context(|| format!("job `{id}`: its stored warnings do not parse"))?;
    let state =
        JobState::parse(&row.state).ok_or_else(|| anyhow!("job `{id}` has an unknown state `{}`", row.state))?;
    let mut rec = JobRecord {
        id: id.clone(),
        name: if row.name.is_empty() { crate::job::default_name(&row.scene_path) } else { row.name },
        paused: row.paused,
        started_unix: row.started,
        seq: row.seq,
        created_unix: row.created,
        finished_unix: row.finished,
        priority: row.priority,
        owner: row.owner,
        state,
        error: row.error,
        bundle: row.bundle,
        scene_path: row.scene_path,
        images: Vec::with_capacity(images.len()),
        warnings: warnings.into_iter().map(SceneWarning::from).collect(),
    };
    let (mut assembled, mut stopped, mut results) = (Vec::new(), Vec::new(), Vec::new());
    for (k, img) in images.into_iter().enumerate() {
        if img.idx != k as i64 {
            bail!("job `{id}`: image rows skip from {k} to {}", img.idx);
        }
        let s: StoredImage = serde_json::from_str(&img.settings)
            .with_context(|| format!("job `{id}`: image {k}'s stored settings do not parse"))?;
        rec.images.push(s.into());
        assembled.push(img.assembled);
        stopped.push(img.stopped);
        let result = img
            .result
            .map(|r| serde_json::from_str::<StoredResult>(&r))
            .transpose()
            .with_context(|| format!("job `{id}`: image {k}'s stored result does not parse"))?;
        results.push(result);
    }
    if rec.images.is_empty() {
        bail!("job `{id}` has no images stored");
    }
    let mut out = Vec::with_capacity(tiles.len());
    let mut holders = Vec::new();
    for (k, t) in tiles.into_iter().enumerate() {
        let u = |v: i64| u32::try_from(v).ok();
        let [x, y, w, h] = t.rect;
        let (Some(index), Some(image), Some(x), Some(y), Some(w), Some(h), Some(s0), Some(s1)) =
            (u(t.idx), u(t.image), u(x), u(y), u(w), u(h), u(t.s0), u(t.s1))
        else {
            bail!("job `{id}`: tile row {k} holds a value out of range");
        };
        let Some(info) = rec.images.get(image as usize) else {
            bail!("job `{id}`: tile row {k} names image {image}, which the job does not have");
        };
        if index as usize != k || s1 <= s0 {
            bail!("job `{id}`: tile row {k} is inconsistent (index {index}, samples {s0}..{s1})");
        }
        if let (false, Some(h)) = (t.done, t.holder) {
            holders.push((index, h));
        }
        out.push(TileRecord {
            index,
            image,
            rect: Rect { x, y, width: w, height: h },
            samples_start: s0,
            samples_end: s1,
            pass_samples: info.pass_samples(),
            ray_counts: info.ray_counts(),
            aux: info.carries_aux(s0),
            stored: match (t.done, t.stored_at) {
                (false, _) => None,
                (true, None) => Some(Stored::File),
                (true, Some(at)) => Some(Stored::Log(at.max(0) as u64)),
            },
        });
    }
    Ok(LoadedJob { rec, assembled, stopped, results, tiles: out, holders, events })
}

/// A `workers.mode` value back as a mode; one this server does not know is an error
/// naming the worker.
fn loaded_mode(worker: &str, mode: &str) -> Result<crate::job::WorkerMode> {
    crate::job::WorkerMode::parse(mode).ok_or_else(|| anyhow!("worker `{worker}` has an unknown state `{mode}`"))
}

/// An `job_events` row back as an event; a kind this server does not know is an error
/// naming its job.
fn loaded_event(job: &str, at: i64, kind: &str, detail: String) -> Result<JobEvent> {
    let kind = JobEventKind::parse(kind).ok_or_else(|| anyhow!("job `{job}` has an event of unknown kind `{kind}`"))?;
    Ok(JobEvent { at_unix: at, kind, detail })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn sample_new_job<'a>(
        images: &'a [ImageInfo],
        tiles: &'a [TileRecord],
        files: &'a [(String, String)],
    ) -> NewJob<'a> {
        NewJob {
            name: "s",
            created_unix: 5,
            priority: 0,
            owner: "o",
            warnings: &[],
            bundle: "b",
            scene_path: "s.xml",
            images,
            files,
            tiles,
        }
    }

    pub fn sample_image() -> ImageInfo {
        ImageInfo {
            camera: 0,
            camera_id: "1".into(),
            image_name: "a.png".into(),
            name: "a".into(),
            width: 2,
            height: 2,
            num_samples: 1,
            tonemap: None,
            adaptive: None,
            scale: None,
            passes: Vec::new(),
            denoise: false,
        }
    }

    pub fn sample_tile() -> TileRecord {
        TileRecord {
            index: 0,
            image: 0,
            rect: Rect { x: 0, y: 0, width: 2, height: 2 },
            samples_start: 0,
            samples_end: 1,
            pass_samples: 0,
            ray_counts: false,
            aux: false,
            stored: None,
        }
    }

    pub fn make_id(seq: i64) -> String {
        format!("j{seq}")
    }

    pub fn sample_job(db: &mut dyn Store) -> JobRecord {
        let images = [sample_image()];
        let tiles = [sample_tile()];
        let files = [("s.xml".to_string(), "h".to_string())];
        db.insert_job(&sample_new_job(&images, &tiles, &files), make_id).unwrap()
    }

    /// What every engine must do the same: numbering, deletion, a tile's place in the
    /// log, the rows of an adaptive image. Run on SQLite here and on PostgreSQL by
    /// `postgres`'s test when one is at hand.
    pub fn store_contract(db: &mut dyn Store) {
        let a = sample_job(db);
        let b = sample_job(db);
        assert_eq!(b.seq, a.seq + 1);
        db.mark_tiles_done(&[(&a.id, 0, Stored::Log(1 << 40))]).unwrap();
        db.delete_job(&b.id).unwrap();
        let c = sample_job(db);
        assert_eq!(c.seq, b.seq + 1, "the deleted newest job's number is not reused");
        assert!(db.delete_job(&b.id).is_err(), "a second delete finds nothing");
        let mut more = sample_tile();
        more.index = 1;
        db.add_tiles(&c.id, &[more]).unwrap();
        db.mark_tiles_recovered(&c.id, &[(0, Stored::File), (1, Stored::Log(7))]).unwrap();
        db.stop_image(&c.id, 0).unwrap();
        let result = StoredResult { estimate: Some(1e-3), spp_mean: 12.5, spp_min: 4, spp_max: 64 };
        db.assemble_image(&c.id, 0, Some(99), Some(&result)).unwrap();
        db.set_state(&a.id, JobState::Failed, Some("why"), Some(42)).unwrap();
        assert!(db.set_state("nope", JobState::Failed, None, None).is_err());
        let jobs = db.load_all().unwrap();
        let ids: Vec<&str> = jobs.iter().map(|j| j.rec.id.as_str()).collect();
        assert_eq!(ids, [a.id.as_str(), c.id.as_str()]);
        assert_eq!(jobs[0].tiles[0].stored, Some(Stored::Log(1 << 40)));
        assert_eq!(
            (jobs[0].rec.state, jobs[0].rec.error.as_deref(), jobs[0].rec.finished_unix),
            (JobState::Failed, Some("why"), Some(42))
        );
        let c = &jobs[1];
        assert_eq!((c.rec.state, c.rec.finished_unix), (JobState::Done, Some(99)));
        assert_eq!(
            (c.assembled.clone(), c.stopped.clone(), c.results.clone()),
            (vec![true], vec![true], vec![Some(result)])
        );
        assert_eq!(c.tiles.iter().map(|t| t.stored).collect::<Vec<_>>(), [Some(Stored::File), Some(Stored::Log(7))]);
        assert_eq!(c.rec.images, [sample_image()]);
        assert_eq!(db.referenced_bundles().unwrap(), HashSet::from(["b".to_string()]));
        assert_eq!(db.integrity_check().unwrap(), "ok");
        // Workers and leases: the holder of a tile not yet done is loaded, a done one's not.
        let w = |id: &str| StoredWorker {
            id: id.into(),
            hostname: "h".into(),
            threads: 8,
            secret: "ab".repeat(32),
            registered_unix: 3,
            local: id == "w2",
            mode: crate::job::WorkerMode::Active,
            reason: String::new(),
        };
        db.add_worker(&w("w1")).unwrap();
        db.add_worker(&w("w2")).unwrap();
        let d = sample_job(db);
        let mut two = sample_tile();
        two.index = 1;
        db.add_tiles(&d.id, &[two]).unwrap();
        db.lease_tiles("w1", &[(&d.id, 0), (&d.id, 1)]).unwrap();
        db.lease_tiles("w2", &[(&d.id, 1)]).unwrap();
        db.mark_tiles_done(&[(&d.id, 0, Stored::Log(0))]).unwrap();
        assert!(db.lease_tiles("w1", &[(&d.id, 5)]).is_err(), "a lease of no tile");
        assert!(db.lease_tiles("w1", &[(&d.id, 1), (&d.id, 0)]).is_err(), "a lease of a finished tile");
        assert!(db.mark_tiles_done(&[(&d.id, 1, Stored::Log(9)), (&d.id, 7, Stored::Log(9))]).is_err());
        db.remove_workers(&["w1".into()]).unwrap();
        assert_eq!(db.load_workers().unwrap(), [w("w2")]);
        db.set_worker_mode("w2", crate::job::WorkerMode::Draining, "new disk").unwrap();
        assert!(db.set_worker_mode("w9", crate::job::WorkerMode::Draining, "").is_err());
        let loaded = db.load_workers().unwrap();
        assert_eq!((loaded[0].mode, loaded[0].reason.as_str()), (crate::job::WorkerMode::Draining, "new disk"));
        db.set_worker_mode("w2", crate::job::WorkerMode::Active, "").unwrap();
        db.release_tiles(&d.id, Some(1)).unwrap();
        let held = db.load_all().unwrap().into_iter().find(|j| j.rec.id == d.id).unwrap().holders;
        assert!(held.is_empty(), "{held:?}");
        db.lease_tiles("w2", &[(&d.id, 1)]).unwrap();
        db.release_tiles(&d.id, None).unwrap();
        let held = db.load_all().unwrap().into_iter().find(|j| j.rec.id == d.id).unwrap().holders;
        assert!(held.is_empty(), "{held:?}");
        db.lease_tiles("w2", &[(&d.id, 1)]).unwrap();
        let d = db.load_all().unwrap().into_iter().find(|j| j.rec.id == d.id).unwrap();
        assert_eq!(d.holders, [(1, "w2".to_string())]);
        // A job's name, start, pause and event log; its files for a re-run.
        assert_eq!((d.rec.name.as_str(), d.rec.paused, d.rec.started_unix), ("s", false, None));
        db.start_job(&d.rec.id, 77).unwrap();
        db.set_paused(&d.rec.id, true).unwrap();
        assert!(db.set_paused("nope", true).is_err() && db.start_job("nope", 1).is_err());
        let ev = |at, kind, detail: &str| JobEvent { at_unix: at, kind, detail: detail.into() };
        let log = [ev(1, JobEventKind::Submitted, ""), ev(2, JobEventKind::TileFailed, "tile 3: «x»\n")];
        for (n, e) in log.iter().enumerate() {
            db.add_event(&d.rec.id, n as u32, e).unwrap();
        }
        assert!(db.add_event(&d.rec.id, 1, &log[0]).is_err(), "a line number is used once");
        assert_eq!(db.load_events(&d.rec.id).unwrap(), log);
        assert_eq!(db.job_files(&d.rec.id).unwrap(), [("s.xml".to_string(), "h".to_string())]);
        let d = db.load_all().unwrap().into_iter().find(|j| j.rec.id == d.rec.id).unwrap();
        assert_eq!((d.rec.state, d.rec.paused, d.rec.started_unix), (JobState::Running, true, Some(77)));
        assert_eq!(d.events, EventCounts { lines: 2, failures: 1, changes: 0 });
        db.delete_job(&d.rec.id).unwrap();
        assert!(db.load_events(&d.rec.id).unwrap().is_empty(), "the log goes with its job");
    }

    #[test]
    fn store_specs_parse_and_never_print_a_password() {
        assert_eq!("sqlite:".parse::<StoreSpec>().unwrap(), StoreSpec::Sqlite(None));
        assert_eq!("sqlite:/x/y.db".parse::<StoreSpec>().unwrap(), StoreSpec::Sqlite(Some("/x/y.db".into())));
        let pg: StoreSpec = "postgres://tessera:hunter2@db.example:5432/farm".parse().unwrap();
        assert_eq!(pg.to_string(), "PostgreSQL at postgres://tessera:***@db.example:5432/farm");
        assert!("mysql://x".parse::<StoreSpec>().unwrap_err().contains("postgres://"));
    }
}
