//! The farm's domain types: a job, its images and tiles, as the job book and the
//! planner see them. The database keeps its own row types (`book::db`) and the REST
//! answers theirs (`tessera_proto::rest`); these are what the code between them shares.

use tessera_tracer::render::Rect;
use tessera_tracer::scene::desc::TonemapDesc;
use tessera_tracer::scene::SceneWarning;

pub use tessera_proto::rest::JobState;

/// What the server needs to know of one camera's image without reading the scene again.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageInfo {
    /// The camera's index in the scene (what workers render).
    pub camera: u32,
    /// The camera's id in the XML (what users see).
    pub camera_id: String,
    pub image_name: String,
    /// ImageName without its extension: the name under which results are served.
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Samples per pixel; for an image rendered to a target error, the cap.
    pub num_samples: u32,
    pub tonemap: Option<TonemapDesc>,
    /// Rendered to a target error or for a time (`tessera_tracer::adaptive`) rather than
    /// at `num_samples` everywhere.
    pub adaptive: Option<AdaptiveSpec>,
    /// The resolution scale its job asked for (`width` and `height` are the scaled ones).
    pub scale: Option<f32>,
    /// The render passes its job asked for (`passes`), written as layers of its EXR.
    pub passes: Vec<tessera_tracer::passes::Pass>,
    /// Denoised after assembly (the submit field `denoise`): `STEM_denoised.exr` beside
    /// the raw EXR, the 8-bit files from the denoised image.
    pub denoise: bool,
}

/// What an image rendered to a target error aims at (the submit fields `target_error`
/// and `time_limit`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveSpec {
    /// The estimated relative MSE to reach (0: until the time limit or the cap).
    pub target_error: f64,
    /// Seconds from the image's first tile; past them no tile is handed out.
    pub time_limit_s: Option<f64>,
    /// Whether its tiles report their rays, which the allocation weighs samples by
    /// (`ray_counts` of the assignment); false for an image submitted before they did,
    /// which goes on allocating as it began.
    pub ray_counts: bool,
}

impl ImageInfo {
    /// Whether a tile from sample `samples_start` on carries the render passes: the
    /// first tile of each rectangle, when the image has passes (they are traced over
    /// the image's first samples, as `tessera render --passes` traces them); a denoised
    /// image's too, for the albedo and normal the denoiser takes.
    pub fn carries_aux(&self, samples_start: u32) -> bool {
        (!self.passes.is_empty() || self.denoise) && samples_start == 0
    }

    /// The length of the image's passes when tiles carry several (0: one pass a tile).
    pub fn pass_samples(&self) -> u32 {
        if self.adaptive.is_some() {
            tessera_tracer::adaptive::pass_len(self.num_samples)
        } else {
            0
        }
    }

    /// Whether the image's tiles report their rays (see `AdaptiveSpec::ray_counts`).
    pub fn ray_counts(&self) -> bool {
        self.adaptive.is_some_and(|a| a.ray_counts)
    }

    /// The files the image becomes and is served as: what its ImageName asks for, and
    /// EXR and PNG for every image (`output::output_files`).
    pub fn outputs(&self) -> Vec<tessera_tracer::output::OutputFile> {
        use tessera_tracer::output::{output_files, Format};
        output_files(&self.image_name, &[Format::Exr, Format::Png])
    }

    /// The denoised EXR's name (`{stem}_denoised.exr`), for an image submitted with
    /// `denoise`: served and fetched beside `outputs`.
    pub fn denoised_output(&self) -> Option<String> {
        self.denoise.then(|| format!("{}_denoised.exr", tessera_tracer::output::image_stem(&self.image_name)))
    }

    /// Pixel-samples of the whole image.
    pub fn work(&self) -> u64 {
        self.width as u64 * self.height as u64 * self.num_samples.max(1) as u64
    }
}

/// An accepted job, as it is stored.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: String,
    /// What users call it: the submit field `name`, else the scene file's stem.
    pub name: String,
    /// Submission order; FIFO among equal priorities, newest first in lists.
    pub seq: i64,
    pub created_unix: i64,
    /// When the job reached a final state (retention counts from here).
    pub finished_unix: Option<i64>,
    pub priority: i64,
    /// Who submitted it: the SHA-256 (hex) of the client token used, "" when the server
    /// had no client tokens (`credentials::Caller`).
    pub owner: String,
    pub state: JobState,
    /// No tile of a paused job is handed out (`Book::set_paused`).
    pub paused: bool,
    /// When its first tile was handed out.
    pub started_unix: Option<i64>,
    pub error: Option<String>,
    /// The SHA-256 of the job's bundle: a tar of its files, what workers fetch.
    pub bundle: String,
    /// The scene XML's path within the bundle.
    pub scene_path: String,
    pub images: Vec<ImageInfo>,
    /// What the scene reader ignored or changed, as the submit answer gave it.
    pub warnings: Vec<SceneWarning>,
}

/// A job's name when its submission gave none: its scene file's name without the
/// extension (`hw1/cornellbox.xml` → `cornellbox`).
pub fn default_name(scene_path: &str) -> String {
    let file = scene_path.rsplit('/').next().unwrap_or(scene_path);
    file.rsplit_once('.').map_or(file, |(stem, _)| stem).to_string()
}

/// One line of a job's event log, as the book keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct JobEvent {
    pub at_unix: i64,
    pub kind: JobEventKind,
    pub detail: String,
}

pub use tessera_proto::rest::{JobEventKind, WorkerMode};

/// One unit of work: a rectangle of one image over one pass of samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileRecord {
    pub index: u32,
    /// Index into the job's images.
    pub image: u32,
    pub rect: Rect,
    pub samples_start: u32,
    pub samples_end: u32,
    /// Passes of this many samples (the last may be shorter) when the tile carries
    /// several, each pass's sums in turn (an adaptive image's tiles); 0: one pass.
    pub pass_samples: u32,
    /// Whether the result ends with its grid tiles' rays (`ImageInfo::ray_counts`).
    pub ray_counts: bool,
    /// Whether the result ends with the render passes' sums (`ImageInfo::carries_aux`).
    pub aux: bool,
    /// Where the finished result is kept; `None` while the tile is not finished.
    pub stored: Option<Stored>,
}

/// Where a finished tile's result is kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stored {
    /// At this byte offset of its image's tile log (`tile_log`).
    Log(u64),
    /// In a file of its own, as servers of schema version 2 kept tiles.
    File,
}

impl TileRecord {
    pub fn done(&self) -> bool {
        self.stored.is_some()
    }

    /// Pixel-samples of the tile.
    pub fn work(&self) -> u64 {
        self.rect.area() as u64 * (self.samples_end - self.samples_start) as u64
    }

    /// The passes the tile carries.
    pub fn pass_count(&self) -> u32 {
        match self.pass_samples {
            0 => 1,
            n => (self.samples_end - self.samples_start).div_ceil(n),
        }
    }

    /// Bytes of a result: f32 RGB per pixel and pass, and its grid tiles' rays when it
    /// carries them.
    pub fn result_bytes(&self) -> usize {
        4 * (tessera_tracer::adaptive::run_result_len(self.rect, self.pass_count() as usize, self.ray_counts)
            + self.aux_len())
    }

    /// f32 values of the render passes' sums at the result's end (0 without them).
    pub fn aux_len(&self) -> usize {
        if self.aux {
            self.rect.area() * tessera_tracer::passes::AUX_FLOATS
        } else {
            0
        }
    }
}

/// A job as the book knew it at one moment: what the API's views are made of
/// (`api::views`), so that the book hands out its state, not REST answers.
#[derive(Debug, Clone)]
pub struct JobSnapshot {
    pub rec: JobRecord,
    /// One a camera, in the record's order.
    pub images: Vec<ImageSnapshot>,
    /// Why its queued tiles go to nobody (no worker active), in words.
    pub waiting: Option<String>,
}

#[cfg(test)]
impl JobSnapshot {
    pub fn tiles_done(&self) -> u32 {
        self.images.iter().map(|i| i.tiles_done).sum()
    }

    pub fn tiles_total(&self) -> u32 {
        self.images.iter().map(|i| i.tiles_total).sum()
    }
}

/// Where one image of a job stood.
#[derive(Debug, Clone)]
pub struct ImageSnapshot {
    pub tiles_done: u32,
    pub tiles_total: u32,
    /// Pixel-samples done and in all.
    pub work_done: u64,
    pub work_total: u64,
    /// Of `work_done`, what was done before `elapsed_s` began (before a restart or a
    /// requeue): the rate so far counts only what this run did.
    pub work_before: u64,
    pub assembled: bool,
    /// Seconds since its first tile was handed out (to its end, once it ended).
    pub elapsed_s: f64,
    /// The latest tile failures.
    pub errors: Vec<String>,
    pub adaptive: Option<AdaptiveSnapshot>,
}

/// An image rendered to a target error, or for a time.
#[derive(Debug, Clone)]
pub struct AdaptiveSnapshot {
    pub spec: AdaptiveSpec,
    pub estimate: Option<f64>,
    /// The first round's estimate: where progress in error is measured from.
    pub first_estimate: Option<f64>,
    /// The lowest estimate of any round so far: how far progress has come (a round's
    /// estimate may rise as it refines the error's own estimate; progress does not).
    pub best_estimate: Option<f64>,
    pub spp: tessera_proto::rest::SamplesPerPixel,
    /// Seconds from the image's first tile at which the estimate would reach the target,
    /// along the last two rounds' log–log line.
    pub time_to_target: Option<f64>,
}

/// A tile's state as a snapshot tells it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TileStatus {
    Queued,
    /// Leased to this worker, which said at its last call it is rendering it.
    Rendering(String),
    /// Leased to this worker and not begun as far as the server knows (fetched ahead).
    Held(String),
    Done,
    /// Never to be rendered: its job ended, or its image's time ran out.
    Skipped,
}

/// Every tile of a job with its state.
#[derive(Debug, Clone)]
pub struct TilesSnapshot {
    pub rec: JobRecord,
    pub tiles: Vec<(TileRecord, TileStatus)>,
}

/// A registered worker.
#[derive(Debug, Clone)]
pub struct WorkerSnapshot {
    pub id: String,
    pub hostname: String,
    pub threads: usize,
    /// The tiles it holds, by job and tile.
    pub held: Vec<tessera_proto::wire::TileKey>,
    pub tiles_done: u64,
    /// The held tile it said at its last call it is rendering.
    pub rendering: Option<tessera_proto::wire::TileKey>,
    pub since_seen: std::time::Duration,
    pub since_registered: std::time::Duration,
    pub mode: WorkerMode,
    pub reason: String,
}
