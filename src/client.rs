//! Farm commands of the command line: submit a scene (with every file it references) to a
//! server, poll jobs, fetch results, cancel and delete. Answers are read as the REST
//! contract's types (`tessera_common::rest`), the same the server writes.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::time::Duration;
use ureq::unversioned::multipart::{Form, Part};

use tessera_common::rest::{ErrorBody, JobPage, JobState, JobView, SubmitAnswer};
use tessera_common::scene::assets::referenced_files;

/// Which server, and the client token it wants (if any): every farm command's flags.
#[derive(Args, Clone)]
pub struct ServerArg {
    /// The server's base URL.
    #[arg(long, env = "TESSERA_SERVER", default_value = "http://127.0.0.1:8080")]
    server: String,
    /// The client token, when the server has --token: sent as `Authorization: Bearer`.
    #[arg(long, env = "TESSERA_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

impl ServerArg {
    fn url(&self, path: &str) -> String {
        format!("{}/api/v1{path}", self.server.trim_end_matches('/'))
    }

    fn authed<B>(&self, r: ureq::RequestBuilder<B>) -> ureq::RequestBuilder<B> {
        match self.token.as_deref().filter(|t| !t.is_empty()) {
            Some(t) => r.header("Authorization", format!("Bearer {t}")),
            None => r,
        }
    }

    fn get(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.authed(agent().get(&self.url(path)))
    }

    fn post(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithBody> {
        self.authed(agent().post(&self.url(path)))
    }

    fn delete(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.authed(agent().delete(&self.url(path)))
    }

    fn get_json<T: serde::de::DeserializeOwned>(&self, path: &str) -> Result<T> {
        let url = self.url(path);
        let (_, body) = read_answer(self.get(path).call(), &url)?;
        serde_json::from_slice(&body).with_context(|| format!("{url}: the answer is not what this client expects"))
    }
}

#[derive(Subcommand)]
pub enum FarmCommand {
    /// Upload a scene and its assets as a job; prints the job id.
    Submit {
        scene: PathBuf,
        #[command(flatten)]
        server: ServerArg,
        /// Jobs with a higher priority are rendered first.
        #[arg(long, default_value_t = 0)]
        priority: i64,
        /// Tile side in pixels (0: the server's choice).
        #[arg(long)]
        tile_size: Option<u32>,
        /// Wait for the job and download its images into this folder.
        #[arg(long)]
        wait: Option<PathBuf>,
        /// Have the server refuse the scene if it has warnings (an unknown element, a
        /// capped value).
        #[arg(long)]
        strict: bool,
    },
    /// Show one job, or list all.
    Status {
        job: Option<String>,
        #[command(flatten)]
        server: ServerArg,
    },
    /// Download a finished job's images (EXR and PNG).
    Fetch {
        job: String,
        #[arg(long, default_value = ".")]
        out: PathBuf,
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

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(3600)))
        .build()
        .into()
}

/// The status and body of an answer; an error status becomes an error carrying the
/// server's message.
fn read_answer(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>, what: &str) -> Result<(u16, Vec<u8>)> {
    let mut r = r.with_context(|| format!("{what}: cannot reach the server"))?;
    let status = r.status().as_u16();
    let body = r.body_mut().with_config().limit(u64::MAX).read_to_vec()?;
    if !(200..300).contains(&status) {
        let msg = serde_json::from_slice::<ErrorBody>(&body)
            .map(|e| e.error.message)
            .unwrap_or_else(|_| String::from_utf8_lossy(&body).into_owned());
        if status == 401 {
            bail!("{what}: the server answered 401: {msg} (pass --token or set TESSERA_TOKEN)");
        }
        bail!("{what}: the server answered {status}: {msg}");
    }
    Ok((status, body))
}

/// Uploads a scene with every file it references; returns the job's JSON answer.
pub fn submit(
    server: &ServerArg,
    scene: &Path,
    priority: i64,
    tile_size: Option<u32>,
    strict: bool,
) -> Result<SubmitAnswer> {
    let text = std::fs::read_to_string(scene).with_context(|| format!("cannot read {}", scene.display()))?;
    let dir = scene.parent().unwrap_or(Path::new("."));
    let refs = referenced_files(scene, &text)?;
    let scene_name =
        scene.file_name().and_then(|n| n.to_str()).ok_or_else(|| anyhow!("bad scene file name"))?.to_string();
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    for r in &refs {
        let p = dir.join(&r.path);
        let bytes = std::fs::read(&p).with_context(|| {
            format!("{}:{}: <{}> names {}, which cannot be read", scene.display(), r.line, r.element, p.display())
        })?;
        files.push((r.path.clone(), bytes));
    }
    let priority = priority.to_string();
    let tile = tile_size.map(|t| t.to_string());
    let mut form =
        Form::new().part("scene", Part::bytes(text.as_bytes()).file_name(&scene_name)).text("priority", &priority);
    if let Some(t) = &tile {
        form = form.text("tile_size", t);
    }
    if strict {
        form = form.text("strict", "1");
    }
    for (name, bytes) in &files {
        form = form.part("assets", Part::bytes(bytes).file_name(name));
    }
    let (_, body) = read_answer(server.post("/jobs").send(form), "submit")?;
    Ok(serde_json::from_slice(&body)?)
}

/// Polls a job until it ends; returns its final view.
pub fn wait(server: &ServerArg, job: &str) -> Result<JobView> {
    loop {
        let v: JobView = server.get_json(&format!("/jobs/{job}"))?;
        match v.state {
            JobState::Done => return Ok(v),
            JobState::Failed => bail!("job {job} failed: {}", v.error.as_deref().unwrap_or("no reason given")),
            JobState::Cancelled => bail!("job {job} was cancelled"),
            JobState::Queued | JobState::Running => std::thread::sleep(Duration::from_millis(250)),
        }
    }
}

pub fn fetch(server: &ServerArg, job: &str, out: &Path) -> Result<Vec<PathBuf>> {
    let v: JobView = server.get_json(&format!("/jobs/{job}"))?;
    std::fs::create_dir_all(out)?;
    let mut written = Vec::new();
    for img in &v.images {
        for ext in ["exr", "png"] {
            // Image names may hold spaces, `#` or `%`: the path segment is encoded.
            let path = format!("/jobs/{job}/images/{}", encode_segment(&format!("{}.{ext}", img.name)));
            let (_, bytes) = read_answer(server.get(&path).call(), &server.url(&path))?;
            let p = out.join(format!("{}.{ext}", img.name));
            std::fs::write(&p, bytes)?;
            written.push(p);
        }
    }
    Ok(written)
}

/// DELETE once: the job's view if it was cancelled, `None` if it was removed.
fn delete_once(server: &ServerArg, job: &str) -> Result<Option<JobView>> {
    let path = format!("/jobs/{job}");
    let (status, body) = read_answer(server.delete(&path).call(), &format!("DELETE {}", server.url(&path)))?;
    Ok(if status == 204 { None } else { Some(serde_json::from_slice(&body)?) })
}

pub fn run(cmd: FarmCommand) -> Result<()> {
    match cmd {
        FarmCommand::Submit { scene, server, priority, tile_size, wait: wait_dir, strict } => {
            let answer = submit(&server, &scene, priority, tile_size, strict)?;
            for w in &answer.warnings {
                eprintln!("warning: {w}");
            }
            println!("{}", answer.id);
            if let Some(dir) = wait_dir {
                wait(&server, &answer.id)?;
                for p in fetch(&server, &answer.id, &dir)? {
                    println!("{}", p.display());
                }
            }
        }
        FarmCommand::Status { job, server } => {
            let text = match &job {
                Some(j) => serde_json::to_string_pretty(&server.get_json::<JobView>(&format!("/jobs/{j}"))?)?,
                None => serde_json::to_string_pretty(&server.get_json::<JobPage>("/jobs")?)?,
            };
            println!("{text}");
        }
        FarmCommand::Fetch { job, out, server } => {
            for p in fetch(&server, &job, &out)? {
                println!("{}", p.display());
            }
        }
        FarmCommand::Cancel { job, server } => {
            let (_, body) =
                read_answer(server.post(&format!("/jobs/{job}/cancel")).send_empty(), &format!("cancel {job}"))?;
            let v: JobView = serde_json::from_slice(&body)?;
            println!("job {job} is {}", v.state);
        }
        FarmCommand::Delete { job, server } => {
            if let Some(v) = delete_once(&server, &job)? {
                println!("job {job} was {}; cancelled it", v.state);
                if delete_once(&server, &job)?.is_some() {
                    bail!("job {job} is still there after cancelling and deleting it");
                }
            }
            println!("job {job} deleted");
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
    #[test]
    fn path_segments_are_percent_encoded() {
        assert_eq!(super::encode_segment("front view #2 100%.png"), "front%20view%20%232%20100%25.png");
    }
}
