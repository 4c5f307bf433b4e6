//! Farm commands of the command line: submit a scene (with every file it references) to a
//! server, follow jobs with a progress bar per image, show jobs and workers as tables,
//! fetch results, change priority, pause and resume, cancel, requeue, re-run, read a
//! job's event log, and delete. Answers are read as the REST contract's types
//! (`tessera_proto::rest`), the same the server writes. Every error names the URL and
//! says what went wrong in words.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use ureq::unversioned::multipart::{Form, Part};

use tessera_client::{answer_bytes, transport_words, Api, CallError};
use tessera_proto::rest::{JobChange, JobEvents, JobPage, JobState, JobView, SubmitAnswer, WorkerView};
use tessera_tracer::scene::referenced_files;

/// Which server, and the client token it wants (if any): every farm command's flags.
#[derive(Args, Clone)]
pub struct ServerArg {
    /// The server's base URL (`http://` is assumed when no scheme is given); `https://`
    /// and a path prefix reach it through a TLS proxy (`https://lab.example/tessera`).
    #[arg(long, env = "TESSERA_SERVER", default_value = "http://127.0.0.1:8080")]
    server: String,
    /// The CA certificate (PEM) that vouches for an `https://` server, instead of the
    /// system's roots: for a proxy whose certificate a private CA signed.
    #[arg(long, env = "TESSERA_CA_FILE", value_name = "PEM")]
    ca_file: Option<PathBuf>,
    /// The token sent as `Authorization: Bearer`: a client token (the server's --token),
    /// or the admin token (its --admin-token) for `workers` and others' jobs.
    #[arg(long, env = "TESSERA_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

#[derive(Subcommand)]
pub enum FarmCommand {
    /// Upload a scene and its assets as a job; prints the job id.
    Submit {
        /// The scene's XML file; a folder holding one at its top; or an archive (.zip,
        /// .tar, .tar.gz, .tgz) of the scene and its files, unpacked by the server.
        scene: PathBuf,
        /// In an archive of several scenes: the one to render (its path inside).
        #[arg(long, value_name = "PATH")]
        scene_in_archive: Option<String>,
        #[command(flatten)]
        server: ServerArg,
        /// What to call the job (lists show it and search it); the scene file's name
        /// without its extension when not given.
        #[arg(long)]
        name: Option<String>,
        /// Jobs with a higher priority are rendered first.
        #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = whole_number)]
        priority: i64,
        /// Tile side in pixels (0: the server's choice).
        #[arg(long)]
        tile_size: Option<u32>,
        /// Follow the job (a progress bar per image) and download its images into this
        /// folder.
        #[arg(long)]
        wait: Option<PathBuf>,
        /// Have the server refuse the scene if it has warnings (an unknown element, a
        /// capped value).
        #[arg(long)]
        strict: bool,
        /// Render each image until its estimated relative MSE is at most this (as
        /// `tessera render --target-error`, with the same result).
        #[arg(long, value_name = "E")]
        target_error: Option<f64>,
        /// Render each image for about this many seconds from its first tile.
        #[arg(long, value_name = "SECONDS")]
        time_limit: Option<f64>,
        /// With --target-error or --time-limit: the most samples a pixel gets (the
        /// server's default, 4096, when not given).
        #[arg(long)]
        max_samples: Option<u32>,
        /// Every image at this many samples per pixel (as `tessera render --samples`).
        #[arg(long)]
        samples: Option<u32>,
        /// Every camera at this many times its resolution (as `tessera render --scale`):
        /// a quick look on the farm.
        #[arg(long, value_parser = resolution_scale)]
        scale: Option<f32>,
        /// Render passes as layers of each image's EXR (as `tessera render --passes`):
        /// albedo, normal, depth, spp, comma-separated.
        #[arg(long, value_name = "LIST", value_parser = pass_names)]
        passes: Option<String>,
        /// Denoise each image once it is assembled, on the server (as `tessera render
        /// --denoise`): STEM_denoised.exr beside the raw STEM.exr, the PNG from the
        /// denoised one. The server needs Open Image Denoise (`pip install pyoidn`).
        #[arg(long)]
        denoise: bool,
    },
    /// Show one job (its images, warnings and errors), or list the jobs, as a table.
    Status {
        job: Option<String>,
        /// The server's JSON answer instead of a table.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        server: ServerArg,
    },
    /// List the workers (needs the admin token when the server has tokens).
    Workers {
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Download a finished job's images (EXR and PNG).
    Fetch {
        job: String,
        #[arg(long, default_value = ".")]
        out: PathBuf,
        /// Follow the job until it ends instead of refusing an unfinished one.
        #[arg(long)]
        wait: bool,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Change a queued or running job's priority (higher is rendered first).
    Priority {
        job: String,
        #[arg(allow_negative_numbers = true, value_parser = whole_number)]
        priority: i64,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Pause a queued or running job: no more of its tiles are handed out (those being
    /// rendered finish), and its time limit stands still.
    Pause {
        job: String,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Resume a paused job.
    Resume {
        job: String,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Make a failed or cancelled job active again: its unfinished tiles are queued anew
    /// (what was finished is kept).
    Requeue {
        job: String,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Submit a job again as a new job (the same files, settings and priority); prints
    /// the new job's id.
    Rerun {
        job: String,
        #[command(flatten)]
        server: ServerArg,
    },
    /// A job's event log: submitted, started, paused, tiles failed and why, images
    /// written, its end.
    Events {
        job: String,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Cancel a queued or running job.
    Cancel {
        job: String,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Delete a job with its files (an active job is cancelled first).
    Delete {
        job: String,
        #[command(flatten)]
        server: ServerArg,
    },
}

/// A server to talk to: the client crate's API with this command line's wording of
/// failures.
struct Farm {
    api: Api,
}

impl Farm {
    fn new(arg: &ServerArg) -> Result<Farm> {
        let roots = tessera_client::trust_roots(arg.ca_file.as_deref()).map_err(|e| anyhow!(e))?;
        let agent = tessera_client::agent(Duration::from_secs(10), Duration::from_secs(3600), roots);
        Ok(Farm { api: Api::new(&arg.server, arg.token.clone(), agent).map_err(|e| anyhow!(e))? })
    }

    /// The URL of `path`, cut past 200 characters: a message names it, and a 5000-character
    /// job id would bury the words that follow.
    fn url(&self, path: &str) -> String {
        let url = self.api.url(path);
        match url.char_indices().nth(200) {
            Some((at, _)) => format!("{}… ({} bytes)", &url[..at], url.len()),
            None => url,
        }
    }

    /// A failed call as the user reads it: the URL, then the server's words (with the
    /// flag that decides them, where one does) or what happened to the connection.
    fn explain(&self, what: &str, path: &str, e: CallError) -> anyhow::Error {
        let url = self.url(path);
        let hint = match e.status() {
            Some(401) => " (pass --token or set TESSERA_TOKEN)",
            // The server's own words name the limit they hit, where they do.
            Some(413) if !e.to_string().contains("--max-") => " (the server's limits: --max-upload-mb, --max-job-mb)",
            _ => "",
        };
        match e {
            CallError::Status { .. } => anyhow!("{what}: {url} {e}{hint}"),
            CallError::Transport(_) => anyhow!("{what}: {url}: {e}"),
        }
    }

    fn get(&self, what: &str, path: &str) -> Result<Vec<u8>> {
        answer_bytes(self.api.get(path).call()).map(|(_, b)| b).map_err(|e| self.explain(what, path, e))
    }

    fn get_json<T: serde::de::DeserializeOwned>(&self, what: &str, path: &str) -> Result<T> {
        let body = self.get(what, path)?;
        serde_json::from_slice(&body)
            .with_context(|| format!("{what}: {}: the answer is not what this client expects", self.url(path)))
    }
}

/// What a submission asks of the server beside the scene.
#[derive(Default)]
struct SubmitOptions {
    name: Option<String>,
    priority: i64,
    tile_size: Option<u32>,
    strict: bool,
    target_error: Option<f64>,
    time_limit: Option<f64>,
    max_samples: Option<u32>,
    samples: Option<u32>,
    scale: Option<f32>,
    passes: Option<String>,
    denoise: bool,
}

/// The archives the server unpacks as a job's bundle.
const ARCHIVES: [&str; 4] = [".zip", ".tar", ".tar.gz", ".tgz"];

/// What `tessera submit PATH` sends: a scene XML with the files it names, or an archive.
enum Upload {
    Scene(PathBuf),
    Archive(PathBuf),
}

impl Upload {
    /// A file is an archive by its name, else a scene; a folder is the one XML at its top.
    fn of(path: &Path) -> Result<Upload> {
        if path.is_dir() {
            let mut xmls: Vec<PathBuf> = std::fs::read_dir(path)
                .with_context(|| format!("cannot list {}", path.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("xml")))
                .collect();
            xmls.sort();
            return match xmls.as_slice() {
                [one] => Ok(Upload::Scene(one.clone())),
                [] => bail!("{} holds no .xml scene at its top", path.display()),
                many => {
                    let names: Vec<String> = many.iter().map(|p| p.display().to_string()).collect();
                    bail!("{} holds several scenes; submit the path of one: {}", path.display(), names.join(", "))
                }
            };
        }
        let lower = path.to_string_lossy().to_ascii_lowercase();
        Ok(if ARCHIVES.iter().any(|a| lower.ends_with(a)) {
            Upload::Archive(path.to_path_buf())
        } else {
            Upload::Scene(path.to_path_buf())
        })
    }
}

/// Uploads a scene with every file it references, or an archive; returns the server's
/// answer.
fn submit(farm: &Farm, path: &Path, in_archive: Option<&str>, o: &SubmitOptions) -> Result<SubmitAnswer> {
    let upload = Upload::of(path)?;
    if let (Upload::Scene(_), Some(_)) = (&upload, in_archive) {
        bail!("--scene-in-archive names a scene inside an archive; {} is none", path.display());
    }
    let priority = o.priority.to_string();
    let fields: Vec<(&str, String)> = [
        ("tile_size", o.tile_size.map(|t| t.to_string())),
        ("target_error", o.target_error.map(|t| t.to_string())),
        ("time_limit", o.time_limit.map(|t| t.to_string())),
        ("max_samples", o.max_samples.map(|t| t.to_string())),
        ("samples", o.samples.map(|t| t.to_string())),
        ("scale", o.scale.map(|t| t.to_string())),
        ("passes", o.passes.clone()),
        ("denoise", o.denoise.then(|| "1".to_string())),
        ("strict", o.strict.then(|| "1".to_string())),
        ("name", o.name.clone()),
    ]
    .into_iter()
    .filter_map(|(k, v)| Some((k, v?)))
    .collect();
    let mut form = Form::new().text("priority", &priority);
    for (k, v) in &fields {
        form = form.text(k, v);
    }
    // Held here until the form is sent (the parts borrow them).
    let (text, files, scene_name);
    match &upload {
        Upload::Archive(archive) => {
            let name = archive.file_name().and_then(|n| n.to_str()).ok_or_else(|| anyhow!("bad archive file name"))?;
            let part = Part::file(archive).with_context(|| format!("cannot read {}", archive.display()))?;
            form = form.part("bundle", part.file_name(name));
            if let Some(scene) = in_archive {
                form = form.text("scene", scene);
            }
        }
        Upload::Scene(scene) => {
            (text, files) = scene_with_assets(scene)?;
            scene_name =
                scene.file_name().and_then(|n| n.to_str()).ok_or_else(|| anyhow!("bad scene file name"))?.to_string();
            form = form.part("scene", Part::bytes(text.as_bytes()).file_name(&scene_name));
            for (name, bytes) in &files {
                form = form.part("assets", Part::bytes(bytes).file_name(name));
            }
        }
    }
    let r = answer_bytes(farm.api.post("/jobs").send(form));
    let (_, body) = r.map_err(|e| farm.explain("submit", "/jobs", e))?;
    Ok(serde_json::from_slice(&body)?)
}

/// Files to upload: each one's path relative to the scene, and its bytes.
type Assets = Vec<(String, Vec<u8>)>;

/// A scene's XML and every file it names; every file that cannot be read is named in
/// one error, not the first alone.
fn scene_with_assets(scene: &Path) -> Result<(String, Assets)> {
    let text = std::fs::read_to_string(scene).with_context(|| format!("cannot read {}", scene.display()))?;
    let dir = scene.parent().unwrap_or(Path::new("."));
    let mut files = Vec::new();
    let mut missing = Vec::new();
    for r in referenced_files(scene, &text)? {
        let p = dir.join(&r.path);
        match std::fs::read(&p) {
            Ok(bytes) => files.push((r.path, bytes)),
            Err(e) => {
                missing.push(format!("{}:{}: <{}> names {}: {e}", scene.display(), r.line, r.element, p.display()))
            }
        }
    }
    if !missing.is_empty() {
        bail!("{} of the files the scene names cannot be read:\n  {}", missing.len(), missing.join("\n  "));
    }
    Ok((text, files))
}

/// Follows a job until it ends, a bar per image on a terminal (nothing otherwise). A
/// server that goes away is waited for (the job lives on in its store): the client
/// retries with backoff and says so. Returns the final view if the job is done.
fn follow(farm: &Farm, job: &str) -> Result<JobView> {
    use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
    let bars = MultiProgress::new();
    let style = ProgressStyle::with_template("{prefix:>24} [{bar:32}] {pos}/{len} tiles {percent:>3}% {msg}")
        .expect("static template")
        .progress_chars("=> ");
    let mut per_image: Vec<ProgressBar> = Vec::new();
    let path = format!("/jobs/{}", encode_segment(job));
    let mut wait = Duration::from_millis(250);
    let mut away_since: Option<Instant> = None;
    // Why the job waits (no worker registered, none active), said once each time it changes.
    let mut said_waiting: Option<String> = None;
    loop {
        let r = answer_bytes(farm.api.get(&path).call());
        let v: JobView = match r {
            Ok((_, body)) => {
                if let Some(t) = away_since.take() {
                    say(&bars, format!("the server is back after {:.0} s", t.elapsed().as_secs_f64()));
                }
                wait = Duration::from_millis(250);
                serde_json::from_slice(&body).with_context(|| format!("{}: not a job view", farm.url(&path)))?
            }
            Err(CallError::Transport(e)) => {
                if away_since.is_none() {
                    away_since = Some(Instant::now());
                    say(&bars, format!("{}: {}; retrying", farm.url(&path), transport_words(&e)));
                }
                std::thread::sleep(wait);
                wait = (wait * 2).min(Duration::from_secs(5));
                continue;
            }
            // 5xx: the server is in trouble, perhaps briefly; anything else is final.
            Err(CallError::Status { status: s, message: m }) if s >= 500 => {
                say(&bars, format!("{} answered {s}: {m}; retrying", farm.url(&path)));
                std::thread::sleep(Duration::from_secs(1));
                continue;
            }
            Err(e) => return Err(farm.explain("following the job", &path, e)),
        };
        if v.waiting != said_waiting {
            if let Some(w) = &v.waiting {
                say(&bars, format!("job {job} waits: {w}"));
            }
            said_waiting.clone_from(&v.waiting);
        }
        if per_image.is_empty() {
            for img in &v.images {
                let b = bars.add(ProgressBar::new(img.tiles_total as u64).with_style(style.clone()));
                b.set_prefix(img.name.clone());
                per_image.push(b);
            }
        }
        for (b, img) in per_image.iter().zip(&v.images) {
            // An image rendered to a target error gains tiles round by round.
            b.set_length(img.tiles_total as u64);
            b.set_position(img.tiles_done as u64);
            let left = match (img.done, img.eta_s) {
                (true, _) => "done".to_string(),
                (false, Some(eta)) => format!("{eta:.0} s left"),
                (false, None) => String::new(),
            };
            b.set_message(match error_words(img) {
                Some(e) => format!("{e}; {left}"),
                None => left,
            });
        }
        match v.state {
            JobState::Done => {
                per_image.iter().for_each(ProgressBar::finish);
                return Ok(v);
            }
            JobState::Failed => {
                per_image.iter().for_each(ProgressBar::abandon);
                bail!("job {job} failed: {}", v.error.as_deref().unwrap_or("no reason given"))
            }
            JobState::Cancelled => {
                per_image.iter().for_each(ProgressBar::abandon);
                bail!("job {job} was cancelled")
            }
            JobState::Queued | JobState::Running => std::thread::sleep(Duration::from_millis(250)),
        }
    }
}

/// A line above the bars, or on stderr when there are none (not a terminal).
fn say(bars: &indicatif::MultiProgress, line: String) {
    if bars.is_hidden() {
        eprintln!("{line}");
    } else {
        let _ = bars.println(line);
    }
}

/// Downloads a finished job's images into `out`.
fn fetch(farm: &Farm, v: &JobView, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut written = Vec::new();
    for img in &v.images {
        // A server of the release before `files` was named: its EXR and PNG.
        let before = [format!("{}.exr", img.name), format!("{}.png", img.name)];
        let files = if img.files.is_empty() { &before[..] } else { &img.files[..] };
        for name in files {
            // A file name from the server: a plain name in `out`, never a path out of it.
            anyhow::ensure!(
                !name.is_empty() && !name.contains(['/', '\\']) && name != ".." && name != ".",
                "fetch: the server names an image file `{name}`, which is not a plain file name"
            );
            // Image names may hold spaces, `#` or `%`: the path segment is encoded.
            let path = format!("/jobs/{}/images/{}", encode_segment(&v.id), encode_segment(name));
            let bytes = farm.get("fetch", &path)?;
            let p = out.join(name);
            std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))?;
            written.push(p);
        }
    }
    Ok(written)
}

/// DELETE once: the job's view if it was cancelled, `None` if it was removed.
fn delete_once(farm: &Farm, job: &str) -> Result<Option<JobView>> {
    let path = format!("/jobs/{}", encode_segment(job));
    let r = answer_bytes(farm.api.delete(&path).call());
    let (status, body) = r.map_err(|e| farm.explain("delete", &path, e))?;
    Ok(if status == 204 { None } else { Some(serde_json::from_slice(&body)?) })
}

fn percent(v: &JobView) -> f64 {
    let total: u64 = v.images.iter().map(|i| i.tiles_total as u64).sum();
    // Work-weighted progress per image, averaged by tiles: what the bars show.
    let done: f64 = v.images.iter().map(|i| i.progress * i.tiles_total as f64).sum();
    if total == 0 {
        0.0
    } else {
        100.0 * done / total as f64
    }
}

/// `YYYY-MM-DD HH:MM` (UTC) of Unix seconds.
fn when(unix: i64) -> String {
    match time::OffsetDateTime::from_unix_timestamp(unix) {
        Ok(t) => format!("{:04}-{:02}-{:02} {:02}:{:02}", t.year(), t.month() as u8, t.day(), t.hour(), t.minute()),
        Err(_) => format!("@{unix}"),
    }
}

fn job_table(page: &JobPage) -> String {
    let mut out = format!(
        "{:<16} {:<20} {:<9} {:>6} {:>7} {:>8}  {:<16}  SCENE\n",
        "JOB", "NAME", "STATE", "DONE", "IMAGES", "TILES", "CREATED (UTC)"
    );
    for j in &page.jobs {
        let name: String = j.name.chars().take(20).collect();
        out += &format!(
            "{:<16} {:<20} {:<9} {:>5.1}% {:>7} {:>8}  {:<16}  {}{}\n",
            j.id,
            name,
            if j.paused { "paused".to_string() } else { j.state.to_string() },
            percent(j),
            j.images.len(),
            format!("{}/{}", j.tiles_done, j.tiles_total),
            when(j.created),
            j.scene,
            if j.warnings.is_empty() { String::new() } else { format!("  ({} warnings)", j.warnings.len()) }
        );
    }
    if let Some(next) = &page.next {
        out += &format!("(more: --after is {next} in the REST API)\n");
    }
    out
}

/// An image rendered to a target error: its estimate against its target.
fn error_words(i: &tessera_proto::rest::ImageView) -> Option<String> {
    let target = i.target_error?;
    let estimate = i.estimated_error.map_or("not estimated yet".to_string(), |e| format!("{e:.2e}"));
    let spp = i.spp.map_or(String::new(), |s| format!(", {:.0} spp (min {}, max {})", s.mean, s.min, s.max));
    Some(if target > 0.0 {
        format!("error {estimate} (target {target:.1e}){spp}")
    } else {
        format!("error {estimate}{spp}")
    })
}

fn job_details(v: &JobView) -> String {
    let mut out = format!(
        "job {} \"{}\" ({}): {}{}, {:.1}% done, {} of {} tiles, created {}\n",
        v.id,
        v.name,
        v.scene,
        v.state,
        if v.paused { ", paused" } else { "" },
        percent(v),
        v.tiles_done,
        v.tiles_total,
        when(v.created)
    );
    if let Some(e) = &v.error {
        out += &format!("error: {e}\n");
    }
    if let Some(w) = &v.waiting {
        out += &format!("waiting: {w}\n");
    }
    out += &format!("{:<24} {:>11} {:>6} {:>11} {:>7} {:>9}\n", "IMAGE", "SIZE", "SPP", "TILES", "DONE", "LEFT");
    for i in &v.images {
        out += &format!(
            "{:<24} {:>11} {:>6} {:>11} {:>6.1}% {:>9}\n",
            i.name,
            format!("{}x{}", i.width, i.height),
            // An image of varying samples shows their mean, not its cap.
            i.spp.map_or(i.samples.to_string(), |s| format!("{:.0}", s.mean)),
            format!("{}/{}", i.tiles_done, i.tiles_total),
            100.0 * i.progress,
            match (i.done, i.eta_s) {
                (true, _) => "ready".to_string(),
                (false, Some(s)) => format!("{s:.0} s"),
                (false, None) => "-".to_string(),
            }
        );
        if let Some(e) = error_words(i) {
            out += &format!("    {e}\n");
        }
        for e in &i.errors {
            out += &format!("    error: {e}\n");
        }
    }
    for w in &v.warnings {
        out += &format!("warning: {w}\n");
    }
    out
}

fn worker_table(workers: &[WorkerView]) -> String {
    let mut out = format!(
        "{:<22} {:<9} {:<24} {:>7} {:>5} {:>6} {:>10}  {:<28} REASON\n",
        "WORKER", "STATE", "HOST", "THREADS", "HELD", "DONE", "LAST SEEN", "RENDERING"
    );
    for w in workers {
        // The tile it said it renders; the rest of what it holds is fetched ahead.
        let rendering = w.rendering.as_ref().map_or("-".to_string(), |k| format!("{} tile {}", k.job_id, k.tile));
        out += &format!(
            "{:<22} {:<9} {:<24} {:>7} {:>5} {:>6} {:>8.1} s  {:<28} {}\n",
            w.id,
            w.state.as_str(),
            w.hostname,
            w.threads,
            w.tiles,
            w.tiles_done,
            w.last_seen_ms as f64 / 1000.0,
            rendering,
            w.reason
        );
    }
    out
}

/// PATCH a job; a 409 (it has ended) in words.
fn change(farm: &Farm, job: &str, c: JobChange) -> Result<JobView> {
    let path = format!("/jobs/{}", encode_segment(job));
    let r = answer_bytes(farm.api.patch(&path).send_json(c));
    let (_, body) = r.map_err(|e| match e {
        CallError::Status { status: 409, message: m } => anyhow!("job {job} cannot change: {m}"),
        e => farm.explain("change", &path, e),
    })?;
    Ok(serde_json::from_slice(&body)?)
}

fn set_paused(server: &ServerArg, job: &str, paused: bool) -> Result<()> {
    let farm = Farm::new(server)?;
    let v = change(&farm, job, JobChange { priority: None, paused: Some(paused) })?;
    println!("job {job} ({}) is {}", v.state, if v.paused { "paused" } else { "not paused" });
    Ok(())
}

/// A resolution scale, in (0, MAX_SCALE]: checked as written, since `1e-300` is 0 once
/// an f32, and "not 0" would name what nobody typed.
pub(crate) fn resolution_scale(s: &str) -> Result<f32, String> {
    let top = tessera_tracer::scene::desc::MAX_SCALE;
    match s.trim().parse::<f64>() {
        Ok(v) if v > 0.0 && v <= f64::from(top) && v as f32 > 0.0 => Ok(v as f32),
        Ok(v) if v > 0.0 && v <= f64::from(top) => {
            Err(format!("`{s}` is too small a scale (it is 0 as a 32-bit float)"))
        }
        _ => Err(format!("must be a number in (0, {top}], not `{s}`")),
    }
}

/// A pass list as `tessera render --passes` takes it, checked here and sent as written.
fn pass_names(s: &str) -> Result<String, String> {
    tessera_tracer::passes::parse_passes(s).map(|_| s.to_string())
}

/// A whole number, as the API takes one: `7` and `7.0`, not `7.5`.
fn whole_number(s: &str) -> Result<i64, String> {
    if let Ok(n) = s.parse::<i64>() {
        return Ok(n);
    }
    match s.parse::<f64>() {
        Ok(f) if f.fract() == 0.0 && f.abs() < 2f64.powi(53) => Ok(f as i64),
        _ => Err(format!("`{s}` is not a whole number")),
    }
}

/// A job's event log, a line an event.
fn event_lines(log: &JobEvents) -> String {
    let mut out = String::new();
    for e in &log.events {
        let kind = serde_json::to_value(e.kind).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
        out += &format!("{}  {:<15} {}\n", when(e.at), kind, e.detail);
    }
    if log.truncated {
        out += "(the log is at its bound: later events of its kinds are not kept)\n";
    }
    out
}

pub fn run(cmd: FarmCommand) -> Result<()> {
    match cmd {
        FarmCommand::Submit {
            scene,
            scene_in_archive,
            server,
            name,
            priority,
            tile_size,
            wait: wait_dir,
            strict,
            target_error,
            time_limit,
            max_samples,
            samples,
            scale,
            passes,
            denoise,
        } => {
            let farm = Farm::new(&server)?;
            let options = SubmitOptions {
                name,
                priority,
                tile_size,
                strict,
                target_error,
                time_limit,
                max_samples,
                samples,
                scale,
                passes,
                denoise,
            };
            let answer = submit(&farm, &scene, scene_in_archive.as_deref(), &options)?;
            for w in &answer.warnings {
                eprintln!("warning: {w}");
            }
            println!("{}", answer.id);
            if let Some(dir) = wait_dir {
                let v = follow(&farm, &answer.id)?;
                for p in fetch(&farm, &v, &dir)? {
                    println!("{}", p.display());
                }
            }
        }
        FarmCommand::Status { job, json, server } => {
            let farm = Farm::new(&server)?;
            match &job {
                Some(j) => {
                    let v: JobView = farm.get_json("status", &format!("/jobs/{}", encode_segment(j)))?;
                    print!("{}", if json { serde_json::to_string_pretty(&v)? + "\n" } else { job_details(&v) });
                }
                None => {
                    let page: JobPage = farm.get_json("status", "/jobs")?;
                    print!("{}", if json { serde_json::to_string_pretty(&page)? + "\n" } else { job_table(&page) });
                }
            }
        }
        FarmCommand::Workers { json, server } => {
            let farm = Farm::new(&server)?;
            let workers: Vec<WorkerView> = farm.get_json("workers", "/workers")?;
            print!("{}", if json { serde_json::to_string_pretty(&workers)? + "\n" } else { worker_table(&workers) });
        }
        FarmCommand::Fetch { job, out, wait, server } => {
            let farm = Farm::new(&server)?;
            let v: JobView = if wait {
                follow(&farm, &job)?
            } else {
                farm.get_json("fetch", &format!("/jobs/{}", encode_segment(&job)))?
            };
            match v.state {
                JobState::Done => {}
                JobState::Queued | JobState::Running => {
                    bail!("job {job} is not finished: {:.1}% done ({}); add --wait to follow it", percent(&v), v.state)
                }
                s => bail!("job {job} is {s}: {}", v.error.as_deref().unwrap_or("it has no images")),
            }
            for p in fetch(&farm, &v, &out)? {
                println!("{}", p.display());
            }
        }
        FarmCommand::Priority { job, priority, server } => {
            let farm = Farm::new(&server)?;
            let v = change(&farm, &job, JobChange { priority: Some(priority), paused: None })?;
            println!("job {job} ({}) has priority {}", v.state, v.priority);
        }
        FarmCommand::Pause { job, server } => set_paused(&server, &job, true)?,
        FarmCommand::Resume { job, server } => set_paused(&server, &job, false)?,
        FarmCommand::Requeue { job, server } => {
            let farm = Farm::new(&server)?;
            let path = format!("/jobs/{}/requeue", encode_segment(&job));
            let r = answer_bytes(farm.api.post(&path).send_empty());
            let (_, body) = r.map_err(|e| match e {
                CallError::Status { status: 409, message: m } => anyhow!("job {job} cannot be requeued: {m}"),
                e => farm.explain("requeue", &path, e),
            })?;
            let v: JobView = serde_json::from_slice(&body)?;
            println!("job {job} is {} again ({} of {} tiles were done)", v.state, v.tiles_done, v.tiles_total);
        }
        FarmCommand::Rerun { job, server } => {
            let farm = Farm::new(&server)?;
            let path = format!("/jobs/{}/rerun", encode_segment(&job));
            let r = answer_bytes(farm.api.post(&path).send_empty());
            let (_, body) = r.map_err(|e| farm.explain("rerun", &path, e))?;
            let answer: SubmitAnswer = serde_json::from_slice(&body)?;
            println!("{}", answer.id);
        }
        FarmCommand::Events { job, json, server } => {
            let farm = Farm::new(&server)?;
            let log: JobEvents = farm.get_json("events", &format!("/jobs/{}/events", encode_segment(&job)))?;
            print!("{}", if json { serde_json::to_string_pretty(&log)? + "\n" } else { event_lines(&log) });
        }
        FarmCommand::Cancel { job, server } => {
            let farm = Farm::new(&server)?;
            let path = format!("/jobs/{}/cancel", encode_segment(&job));
            let r = answer_bytes(farm.api.post(&path).send_empty());
            let (_, body) = r.map_err(|e| match e {
                CallError::Status { status: 409, message: m } => anyhow!("job {job} cannot be cancelled: {m}"),
                e => farm.explain("cancel", &path, e),
            })?;
            let v: JobView = serde_json::from_slice(&body)?;
            println!("job {job} is {} ({} of {} tiles were done)", v.state, v.tiles_done, v.tiles_total);
        }
        FarmCommand::Delete { job, server } => {
            let farm = Farm::new(&server)?;
            if let Some(v) = delete_once(&farm, &job)? {
                println!("job {job} was active; cancelled it");
                if delete_once(&farm, &job)?.is_some() {
                    bail!("job {job} is still there after cancelling and deleting it ({})", v.state);
                }
            }
            println!("job {job} deleted with its files");
        }
    }
    Ok(())
}

/// A URL path segment: everything but RFC 3986's unreserved characters percent-encoded.
fn encode_segment(s: &str) -> String {
    use percent_encoding::{utf8_percent_encode, AsciiSet, NON_ALPHANUMERIC};
    const SEGMENT: &AsciiSet = &NON_ALPHANUMERIC.remove(b'-').remove(b'.').remove(b'_').remove(b'~');
    utf8_percent_encode(s, SEGMENT).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_segments_are_percent_encoded() {
        assert_eq!(encode_segment("front view #2 100%.png"), "front%20view%20%232%20100%25.png");
    }

    #[test]
    fn the_workers_table_names_the_tile_each_renders() {
        let w: WorkerView = serde_json::from_value(serde_json::json!({
            "id": "w1", "hostname": "h", "threads": 2, "tiles": 3, "last_seen_ms": 1500,
            "current": [], "rendering": { "job_id": "j7", "tile": 12 }, "state": "draining", "reason": "disk"
        }))
        .unwrap();
        let idle = WorkerView { id: "w2".into(), rendering: None, ..w.clone() };
        let table = worker_table(&[w, idle]);
        let lines: Vec<&str> = table.lines().collect();
        assert!(lines[0].contains("RENDERING") && lines[0].ends_with("REASON"), "{table}");
        assert!(lines[1].contains("j7 tile 12") && lines[1].ends_with("disk"), "{table}");
        assert!(lines[2].contains(" - ") && !lines[2].contains("j7"), "{table}");
    }

    #[test]
    fn dates_are_civil() {
        assert_eq!(when(0), "1970-01-01 00:00");
        assert_eq!(when(1_797_325_200), "2026-12-15 09:00");
    }
}
