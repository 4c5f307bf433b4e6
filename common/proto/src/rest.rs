//! The farm's REST contract for users: what `GET /api/v1/jobs…` and `POST /api/v1/jobs`
//! answer, and the error body of every refusal. The server serialises these types and
//! the `tessera` client deserialises them, so the two cannot drift apart.

use serde::{Deserialize, Serialize};

pub use crate::warning::SceneWarning;

/// Where a job is in its life. `queued` and `running` are active; the rest are final.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] =
        [JobState::Queued, JobState::Running, JobState::Done, JobState::Failed, JobState::Cancelled];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Done => "done",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// The state named by `s` (as `as_str` spells it), or `None`.
    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|st| st.as_str() == s)
    }

    pub fn is_final(self) -> bool {
        matches!(self, JobState::Done | JobState::Failed | JobState::Cancelled)
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One camera's image within a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ImageView {
    /// ImageName without its extension: results are served as `{name}.exr` and `{name}.png`.
    pub name: String,
    pub image_name: String,
    /// The files the image is served as, once done (`{name}.exr`, `{name}.png`, and what
    /// ImageName asked for beside them: a `.hdr` or a `.ppm`).
    #[serde(default)]
    pub files: Vec<String>,
    /// The render passes the job asked for (`albedo`, `normal`, `depth`, `spp`): layers
    /// of `{name}.exr`, and what the viewer's `source` may show.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub passes: Vec<String>,
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub samples: u32,
    /// The resolution scale the job was submitted with (`width` and `height` are the
    /// scaled ones); absent: the scene's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<f32>,
    pub tiles_done: u32,
    pub tiles_total: u32,
    /// Share of the image's pixel-samples finished, 0 to 1; for an image rendered to a
    /// target error, how far its estimate has come from the first round's towards the
    /// target, on a log scale.
    pub progress: f64,
    /// The outputs are written and can be downloaded.
    pub done: bool,
    pub elapsed_s: f64,
    /// Seconds left at the rate so far; `None` before the first tile or after the job ended.
    pub eta_s: Option<f64>,
    /// The latest tile failures of this image (at most `MAX_IMAGE_ERRORS`).
    pub errors: Vec<String>,
    /// For an image rendered to a target error (or for a time): the target (0 with only
    /// a time limit) ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_error: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_limit_s: Option<f64>,
    /// ... the relative MSE its samples estimate so far (none before its first round is
    /// in) ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimated_error: Option<f64>,
    /// ... and the samples its pixels have (`samples` is then the cap).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spp: Option<SamplesPerPixel>,
}

/// How many tile errors an image keeps for its view.
pub const MAX_IMAGE_ERRORS: usize = 20;

/// A change to a waiting or running job (`PATCH /api/v1/jobs/{id}`): at least one field.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
#[cfg_attr(feature = "openapi", schema(min_properties = 1))]
pub struct JobChange {
    /// Its new priority: jobs of a higher one are rendered first, from their next tile.
    #[serde(default, deserialize_with = "some_whole_number", skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(value_type = i64))]
    pub priority: Option<i64>,
    /// `true` pauses the job: no tile of it is handed out (those being rendered finish),
    /// and its time limits stand still; `false` resumes it.
    #[serde(default, deserialize_with = "some_bool", skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(value_type = bool))]
    pub paused: Option<bool>,
}

impl JobChange {
    pub fn is_empty(&self) -> bool {
        self.priority.is_none() && self.paused.is_none()
    }
}

/// A field that may be left out but, when given, is not null (as the schema says).
fn some_whole_number<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    whole_number(d).map(Some)
}

fn some_bool<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    bool::deserialize(d).map(Some)
}

/// An integer as JSON Schema counts one: `7` and `7.0` alike (a JSON number whose
/// fraction is zero), within i64; `7.5` is refused.
fn whole_number<'de, D: serde::Deserializer<'de>>(d: D) -> Result<i64, D::Error> {
    let n = serde_json::Number::deserialize(d)?;
    let whole =
        n.as_i64().or_else(|| n.as_f64().filter(|f| f.fract() == 0.0 && f.abs() < 2f64.powi(53)).map(|f| f as i64));
    whole.ok_or_else(|| serde::de::Error::custom(format!("{n} is not a whole number within i64's range")))
}

/// A job as users see it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobView {
    pub id: String,
    /// What the job is called: the submit field `name`, else the scene file's name
    /// without its extension.
    #[serde(default)]
    pub name: String,
    pub state: JobState,
    /// A paused job hands out no tiles until it is resumed (`PATCH {"paused": false}`).
    #[serde(default)]
    pub paused: bool,
    /// Why its queued tiles go to nobody, when the farm has no active worker (no worker
    /// registered, or all drained or disabled). Given by `GET /jobs/{id}` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waiting: Option<String>,
    pub priority: i64,
    /// Unix seconds.
    pub created: i64,
    /// Unix seconds when its first tile was handed out.
    #[serde(default)]
    pub started: Option<i64>,
    /// Unix seconds when the job reached a final state.
    pub finished: Option<i64>,
    /// The scene XML's path within the job's files.
    pub scene: String,
    pub error: Option<String>,
    pub tiles_done: u32,
    pub tiles_total: u32,
    pub images: Vec<ImageView>,
    /// What the scene reader ignored or changed (file, line, element, message, and for
    /// an unknown element the name it is closest to).
    #[serde(default)]
    pub warnings: Vec<SceneWarning>,
}

/// What happened to a job (`GET /api/v1/jobs/{id}/events`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum JobEventKind {
    Submitted,
    /// Its first tile was handed out.
    Started,
    Paused,
    Resumed,
    Priority,
    /// A worker could not render a tile (the detail says which and why).
    TileFailed,
    /// An image's outputs were written.
    ImageAssembled,
    Done,
    Failed,
    Cancelled,
    /// A failed or cancelled job was made active again: its unfinished tiles queued anew.
    Requeued,
}

impl JobEventKind {
    pub const ALL: [JobEventKind; 11] = [
        JobEventKind::Submitted,
        JobEventKind::Started,
        JobEventKind::Paused,
        JobEventKind::Resumed,
        JobEventKind::Priority,
        JobEventKind::TileFailed,
        JobEventKind::ImageAssembled,
        JobEventKind::Done,
        JobEventKind::Failed,
        JobEventKind::Cancelled,
        JobEventKind::Requeued,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobEventKind::Submitted => "submitted",
            JobEventKind::Started => "started",
            JobEventKind::Paused => "paused",
            JobEventKind::Resumed => "resumed",
            JobEventKind::Priority => "priority",
            JobEventKind::TileFailed => "tile_failed",
            JobEventKind::ImageAssembled => "image_assembled",
            JobEventKind::Done => "done",
            JobEventKind::Failed => "failed",
            JobEventKind::Cancelled => "cancelled",
            JobEventKind::Requeued => "requeued",
        }
    }

    pub fn parse(s: &str) -> Option<JobEventKind> {
        JobEventKind::ALL.into_iter().find(|k| k.as_str() == s)
    }

    /// Whether the event ends the job (it is always kept, however long the log).
    pub fn is_final(self) -> bool {
        matches!(self, JobEventKind::Done | JobEventKind::Failed | JobEventKind::Cancelled)
    }

    /// Whether it is a user's change to a waiting or running job.
    pub fn is_change(self) -> bool {
        matches!(self, JobEventKind::Priority | JobEventKind::Paused | JobEventKind::Resumed)
    }
}

/// One line of a job's event log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobEventView {
    /// Unix seconds.
    pub at: i64,
    pub kind: JobEventKind,
    /// What it was: the failure's words, the image's name, the new priority, who re-ran it.
    pub detail: String,
}

/// A job's event log, oldest first (`GET /api/v1/jobs/{id}/events`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobEvents {
    pub events: Vec<JobEventView>,
    /// Events past the log's bounds (`MAX_JOB_EVENTS`; tile failures past
    /// `MAX_LOGGED_FAILURES`, a user's changes past `MAX_LOGGED_CHANGES`) were not kept;
    /// the job's end always is.
    pub truncated: bool,
}

/// The most events a job's log keeps.
pub const MAX_JOB_EVENTS: usize = 200;
/// The most tile failures a job's log keeps (the image views keep the latest).
pub const MAX_LOGGED_FAILURES: usize = 20;
/// The most changes a user makes (priority, pause, resume) that a job's log keeps: a
/// flood of them leaves the rest of the log its room.
pub const MAX_LOGGED_CHANGES: usize = 50;

/// One page of `GET /api/v1/jobs`, newest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobPage {
    pub jobs: Vec<JobView>,
    /// Pass as `?after=` for the next page; `None` on the last page.
    pub next: Option<String>,
}

/// The answer to an accepted `POST /api/v1/jobs` (201).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SubmitAnswer {
    pub id: String,
    /// The job's image names, in camera order.
    pub images: Vec<String>,
    pub tiles: u64,
    /// The scene's warnings (also kept on the job).
    #[serde(default)]
    pub warnings: Vec<SceneWarning>,
}

/// Whether a worker is given tiles (an admin's choice, `PUT /api/v1/workers/{wid}/state`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum WorkerMode {
    #[default]
    Active,
    /// Given no new tiles; those it holds it finishes.
    Draining,
    /// Given no tiles, and those it held are queued again at once.
    Disabled,
}

impl WorkerMode {
    pub const ALL: [WorkerMode; 3] = [WorkerMode::Active, WorkerMode::Draining, WorkerMode::Disabled];

    pub fn as_str(self) -> &'static str {
        match self {
            WorkerMode::Active => "active",
            WorkerMode::Draining => "draining",
            WorkerMode::Disabled => "disabled",
        }
    }

    pub fn parse(s: &str) -> Option<WorkerMode> {
        WorkerMode::ALL.into_iter().find(|m| m.as_str() == s)
    }
}

/// An admin's change to a worker (`PUT /api/v1/workers/{wid}/state`): its state, always
/// named (a body without one is refused, not read as `active`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct WorkerChange {
    pub state: WorkerMode,
    /// Why, kept with the worker and shown beside it: one line of at most 200 characters.
    #[serde(default)]
    #[cfg_attr(
        feature = "openapi",
        schema(max_length = 200, pattern = "^[^\\u0000-\\u001f\\u007f-\\u009f\\u202a-\\u202e\\u2066-\\u2069]*$")
    )]
    pub reason: String,
}

/// An admin's removal of a worker (`POST /api/v1/workers/{wid}/remove`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct WorkerRemoval {
    /// Why, for the server's log: one line of at most 200 characters.
    #[serde(default)]
    #[cfg_attr(
        feature = "openapi",
        schema(max_length = 200, pattern = "^[^\\u0000-\\u001f\\u007f-\\u009f\\u202a-\\u202e\\u2066-\\u2069]*$")
    )]
    pub reason: String,
}

/// A worker as operators see it (`GET /api/v1/workers`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WorkerView {
    pub id: String,
    pub hostname: String,
    pub threads: usize,
    /// Tiles it holds now.
    pub tiles: usize,
    /// The tiles it holds now, by job and tile index.
    #[serde(default)]
    pub current: Vec<crate::wire::TileKey>,
    /// The held tile it said at its last call it is rendering (the rest of `current`
    /// is fetched ahead).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rendering: Option<crate::wire::TileKey>,
    /// Tiles it has handed in and the farm kept, since it registered.
    #[serde(default)]
    pub tiles_done: u64,
    /// Milliseconds since its last call.
    pub last_seen_ms: u64,
    /// Milliseconds since it registered.
    #[serde(default)]
    pub registered_ms: u64,
    /// Whether it is given tiles, and why not, as an admin said.
    #[serde(default)]
    pub state: WorkerMode,
    #[serde(default)]
    pub reason: String,
}

/// Where one tile is (`GET /api/v1/jobs/{id}/tiles`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum TileStateView {
    Queued,
    /// A worker holds it, fetched ahead: not begun, as far as the server knows.
    Leased,
    /// A worker holds it and said at its last call that it is rendering it.
    Rendering,
    Done,
    /// Never to be rendered: its job ended (cancelled, failed, or done with a time
    /// limit or a target met before its last tiles), or its image's time ran out.
    Skipped,
}

/// One tile of an image: its pixels, its samples and its state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TileView {
    pub index: u32,
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    pub samples_start: u32,
    pub samples_end: u32,
    pub state: TileStateView,
    /// The worker holding a leased tile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
}

/// The tiles of one image, in the order they are handed out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ImageTiles {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub tiles: Vec<TileView>,
}

/// Every tile of a job, by image (the dashboard draws them over the preview).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TileMap {
    pub job: String,
    pub state: JobState,
    pub images: Vec<ImageTiles>,
}

/// A file a scene XML references (`POST /api/v1/scenes/assets`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AssetView {
    /// As written in the XML, relative to the XML's folder.
    pub path: String,
    pub line: usize,
    pub element: String,
}

/// The files a scene XML needs beside it, so that a client can list what is missing
/// before it uploads anything.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SceneAssets {
    pub files: Vec<AssetView>,
}

/// `GET /api/v1/health`: what a client needs to know before it calls anything else.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Health {
    pub ok: bool,
    /// Job routes need a client token.
    pub auth: bool,
    /// The server is reachable beyond loopback without tokens (`--insecure`).
    pub insecure: bool,
    /// The server is a standby (another owns the store): it serves nothing yet, and
    /// answers 503 (200 with `?live`).
    #[serde(default)]
    pub standby: bool,
    /// Megabytes free on the data folder's disk.
    #[serde(default)]
    pub disk_free_mb: u64,
    /// Under the server's --min-free-mb: new jobs are refused (507) until space returns.
    #[serde(default)]
    pub disk_low: bool,
}

/// Every error answer: `{"error": {"code", "message", "details"}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorDetail {
    /// A stable, machine-readable code such as `not_found` or `job_too_large`.
    pub code: String,
    pub message: String,
    #[serde(default)]
    pub details: serde_json::Value,
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_priority_is_a_whole_number_as_json_schema_counts_one() {
        let parse = |body: &str| serde_json::from_str::<JobChange>(body).map(|c| c.priority);
        assert_eq!(parse(r#"{"priority": 7}"#).unwrap(), Some(7));
        assert_eq!(parse(r#"{"priority": -7.0}"#).unwrap(), Some(-7));
        assert_eq!(parse(r#"{"paused": true}"#).unwrap(), None);
        assert!(serde_json::from_str::<JobChange>("{}").unwrap().is_empty());
        assert!(serde_json::from_str::<JobChange>(r#"{"paused": null}"#).is_err(), "null is not left out");
        for bad in
            [r#"{"priority": 7.5}"#, r#"{"priority": 1e300}"#, r#"{"priority": "7"}"#, r#"{"priority": 1, "x": 2}"#]
        {
            assert!(parse(bad).is_err(), "{bad}");
        }
    }
    use super::*;

    #[test]
    fn states_round_trip_by_name() {
        for s in JobState::ALL {
            assert_eq!(JobState::parse(s.as_str()), Some(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        assert_eq!(JobState::parse("Running"), None);
    }
}

/// Samples per pixel over an image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SamplesPerPixel {
    pub mean: f64,
    pub min: u32,
    pub max: u32,
}
