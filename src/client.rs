//! Farm commands of the command line: submit a scene (with every file it references) to a
//! server, poll jobs, fetch results, cancel.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;
use ureq::unversioned::multipart::{Form, Part};

use tessera_common::scene::assets::referenced_files;

#[derive(Args, Clone)]
pub struct ServerArg {
    /// The server's base URL.
    #[arg(long, env = "TESSERA_SERVER", default_value = "http://127.0.0.1:8080")]
    server: String,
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
    /// Cancel a job.
    Cancel {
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

fn read_answer(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>, what: &str) -> Result<Vec<u8>> {
    let mut r = r.with_context(|| format!("{what}: cannot reach the server"))?;
    let status = r.status().as_u16();
    let body = r.body_mut().with_config().limit(u64::MAX).read_to_vec()?;
    if !(200..300).contains(&status) {
        let msg = serde_json::from_slice::<Value>(&body)
            .ok()
            .and_then(|v| v["error"]["message"].as_str().map(String::from))
            .unwrap_or_else(|| String::from_utf8_lossy(&body).into_owned());
        bail!("{what}: the server answered {status}: {msg}");
    }
    Ok(body)
}

fn get_json(url: &str) -> Result<Value> {
    Ok(serde_json::from_slice(&read_answer(agent().get(url).call(), url)?)?)
}

/// Uploads a scene with every file it references; returns the job's JSON answer.
pub fn submit(server: &str, scene: &Path, priority: i64, tile_size: Option<u32>) -> Result<Value> {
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
    for (name, bytes) in &files {
        form = form.part("assets", Part::bytes(bytes).file_name(name));
    }
    let url = format!("{server}/api/v1/jobs");
    Ok(serde_json::from_slice(&read_answer(agent().post(&url).send(form), "submit")?)?)
}

/// Polls a job until it ends; returns its final JSON.
pub fn wait(server: &str, job: &str) -> Result<Value> {
    loop {
        let v = get_json(&format!("{server}/api/v1/jobs/{job}"))?;
        match v["state"].as_str() {
            Some("done") => return Ok(v),
            Some("failed") => bail!("job {job} failed: {}", v["error"].as_str().unwrap_or("?")),
            Some("cancelled") => bail!("job {job} was cancelled"),
            _ => std::thread::sleep(Duration::from_millis(250)),
        }
    }
}

pub fn fetch(server: &str, job: &str, out: &Path) -> Result<Vec<PathBuf>> {
    let v = get_json(&format!("{server}/api/v1/jobs/{job}"))?;
    std::fs::create_dir_all(out)?;
    let mut written = Vec::new();
    for img in v["images"].as_array().cloned().unwrap_or_default() {
        let name = img["name"].as_str().unwrap_or_default();
        for ext in ["exr", "png"] {
            let url = format!("{server}/api/v1/jobs/{job}/images/{name}.{ext}");
            let bytes = read_answer(agent().get(&url).call(), &url)?;
            let p = out.join(format!("{name}.{ext}"));
            std::fs::write(&p, bytes)?;
            written.push(p);
        }
    }
    Ok(written)
}

pub fn run(cmd: FarmCommand) -> Result<()> {
    match cmd {
        FarmCommand::Submit { scene, server, priority, tile_size, wait: wait_dir } => {
            let v = submit(&server.server, &scene, priority, tile_size)?;
            let id = v["id"].as_str().unwrap_or_default().to_string();
            println!("{id}");
            if let Some(dir) = wait_dir {
                wait(&server.server, &id)?;
                for p in fetch(&server.server, &id, &dir)? {
                    println!("{}", p.display());
                }
            }
        }
        FarmCommand::Status { job, server } => {
            let url = match &job {
                Some(j) => format!("{}/api/v1/jobs/{j}", server.server),
                None => format!("{}/api/v1/jobs", server.server),
            };
            println!("{}", serde_json::to_string_pretty(&get_json(&url)?)?);
        }
        FarmCommand::Fetch { job, out, server } => {
            for p in fetch(&server.server, &job, &out)? {
                println!("{}", p.display());
            }
        }
        FarmCommand::Cancel { job, server } => {
            let url = format!("{}/api/v1/jobs/{job}", server.server);
            let v: Value = serde_json::from_slice(&read_answer(agent().delete(&url).call(), "cancel")?)?;
            println!("{}", v["state"].as_str().unwrap_or("?"));
        }
    }
    Ok(())
}
