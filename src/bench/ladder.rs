//! The sample-count ladder: each scene rendered at each sample count by each variant (a
//! `tessera` binary with settings), every render a child process so that its wall time
//! and peak memory are its own, and each judged against the scene's reference.

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use tessera_tracer::compare::{diff_ldr, hdr_errors, mse_ldr, psnr, HdrErrors};
use tessera_tracer::image::LdrImage;
use tessera_tracer::output::ldr_image;
use tessera_tracer::scene::desc::CameraDesc;
use tessera_tracer::{load_scene, HdrImage};

use super::list::BenchScene;

/// What renders: a binary (this one, or another build to compare with) and settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    pub label: String,
    pub bin: PathBuf,
    /// `--set KEY=VALUE` arguments for `tessera render`.
    pub settings: Vec<String>,
    /// Rendered to each of the ladder's target errors with this sample cap
    /// (`--target-error E --max-samples CAP`) instead of at its sample counts.
    pub adaptive_cap: Option<u32>,
    /// Denoised (`--denoise`): judged on the denoised image, timed with the passes'
    /// rays and the filter.
    pub denoise: bool,
}

/// `key=value[,key=value]`: `bin=PATH` picks another build, `adaptive=CAP` renders to
/// the `--targets` errors under that sample cap, `denoise=1` denoises each render (Open
/// Image Denoise, as `tessera render --denoise`), anything else is a render setting
/// (`sampler=importance`). The empty spec is this binary as it is.
pub fn parse_variant(spec: &str, this_bin: &Path) -> Result<Variant> {
    let mut v = Variant {
        label: if spec.is_empty() { "default".into() } else { spec.into() },
        bin: this_bin.to_path_buf(),
        settings: Vec::new(),
        adaptive_cap: None,
        denoise: false,
    };
    for kv in spec.split(',').filter(|s| !s.is_empty()) {
        let (k, val) = kv.split_once('=').with_context(|| format!("--variant: expected key=value, not `{kv}`"))?;
        match k {
            "bin" => v.bin = PathBuf::from(val),
            "adaptive" => {
                let cap = val.parse().ok().filter(|&c: &u32| c >= 2);
                v.adaptive_cap =
                    Some(cap.with_context(|| format!("--variant adaptive=CAP: a sample cap >= 2, not `{val}`"))?);
            }
            "denoise" => {
                v.denoise = match val {
                    "1" => true,
                    "0" => false,
                    _ => bail!("--variant denoise=1 (or 0), not `{val}`"),
                }
            }
            _ => v.settings.push(kv.to_string()),
        }
    }
    Ok(v)
}

/// A rung: a sample count, or a target error for an adaptive variant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rung {
    Samples(u32),
    Target { error: f64, cap: u32 },
}

/// Which error the ladder is judged by where the reference is HDR.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Metric {
    /// Relative MSE.
    RelMse,
    /// Relative MSE with each value's term capped at 1 (what `--target-error` estimates).
    Capped,
}

#[derive(Debug, Clone, Copy)]
pub struct Options<'a> {
    pub ladder: &'a [u32],
    /// The target errors of adaptive variants' ladders.
    pub targets: &'a [f64],
    pub metric: Metric,
    pub ref_spp: u32,
    pub refs: &'a Path,
    pub out: &'a Path,
    pub scale: Option<f32>,
    pub threads: Option<usize>,
    pub this_bin: &'a Path,
    /// SHA-256 of this binary: part of every cached reference's key.
    pub tracer_hash: &'a [u8],
}

/// A scene's reference image and how it was obtained.
pub struct Reference {
    pub hdr: Option<HdrImage>,
    pub ldr: LdrImage,
    pub what: String,
}

/// Errors of one render against its reference, each named where it is reported.
#[derive(Debug, Clone, Copy)]
pub struct Errors {
    /// In linear HDR, when the reference is HDR.
    pub hdr: Option<HdrErrors>,
    /// Of the tone-mapped (or clamped) 8-bit images.
    pub psnr_db: f64,
    pub mse_8bit: f64,
    pub mad_255: f64,
    /// Mean FLIP error (NVIDIA's perceptual metric, 67 pixels per degree), in [0, 1].
    pub flip: f64,
    pub metric: Metric,
}

impl Errors {
    /// The error the ladder and the comparison are judged by: relative MSE in HDR (capped
    /// or not, as `--metric` says) where there is an HDR reference, else the 8-bit MSE.
    pub fn primary(&self) -> f64 {
        self.hdr.map_or(self.mse_8bit, |h| match self.metric {
            Metric::RelMse => h.rel_mse,
            Metric::Capped => h.rel_mse_capped,
        })
    }
}

/// One rung of the ladder.
#[derive(Debug, Clone)]
pub struct Point {
    pub scene: String,
    pub variant: String,
    /// Samples per pixel (an adaptive render's mean, rounded).
    pub spp: u32,
    /// An adaptive render's target error and its own estimate at the end.
    pub target: Option<f64>,
    pub estimated: Option<f64>,
    pub render_s: f64,
    pub wall_s: f64,
    pub rays: u64,
    pub peak_rss_bytes: Option<u64>,
    /// What the scene holds, to set its memory against.
    pub triangles: u64,
    pub texels: u64,
    pub errors: Errors,
    /// The render itself, kept for difference images.
    pub exr: PathBuf,
}

/// A finished `tessera render` of one camera.
struct Run {
    exr: PathBuf,
    spp: Option<f64>,
    estimated: Option<f64>,
    render_s: f64,
    wall_s: f64,
    rays: u64,
    peak_rss_bytes: Option<u64>,
    triangles: u64,
    texels: u64,
}

pub struct SceneSetup {
    pub scene: BenchScene,
    pub camera: CameraDesc,
    pub scale: f32,
}

pub fn setup(scene: &BenchScene, opts: &Options) -> Result<SceneSetup> {
    let desc = load_scene(&scene.path)?;
    let camera = match &scene.camera {
        Some(id) => desc.cameras.iter().find(|c| &c.id == id).cloned(),
        None => desc.cameras.first().cloned(),
    }
    .with_context(|| format!("{}: no such camera in {}", scene.name, scene.path.display()))?;
    let scale = if scene.reference.is_some() { 1.0 } else { opts.scale.unwrap_or(scene.scale) };
    Ok(SceneSetup { scene: scene.clone(), camera, scale })
}

/// How one render is made beside its scene and rung: its seed, its `--set` settings
/// and whether it is denoised.
struct Recipe<'a> {
    seed: u32,
    settings: &'a [String],
    denoise: bool,
}

fn render(bin: &Path, s: &SceneSetup, rung: Rung, how: Recipe<'_>, dir: &Path, opts: &Options) -> Result<Run> {
    let Recipe { seed, settings, denoise } = how;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut cmd = Command::new(bin);
    cmd.arg("render").arg(&s.scene.path).arg("--out").arg(dir);
    cmd.args(["--camera", &s.camera.id, "--scale", &s.scale.to_string()]);
    match rung {
        Rung::Samples(n) => cmd.args(["--samples", &n.to_string()]),
        Rung::Target { error, cap } => {
            cmd.args(["--target-error", &error.to_string(), "--max-samples", &cap.to_string()])
        }
    };
    cmd.args(["--seed", &seed.to_string(), "--exr", "--json"]);
    if denoise {
        cmd.arg("--denoise");
    }
    for kv in settings {
        cmd.args(["--set", kv]);
    }
    if let Some(t) = opts.threads {
        cmd.args(["--threads", &t.to_string()]);
    }
    let (v, wall_s) = run_json(cmd, &format!("{} ({rung:?})", s.scene.name))?;
    let exr = if denoise {
        v["denoised"].as_str().map(PathBuf::from).context("the render wrote no denoised image")?
    } else {
        v["files"]
            .as_array()
            .and_then(|f| f.iter().filter_map(|x| x.as_str()).find(|x| x.ends_with(".exr") || x.ends_with(".hdr")))
            .map(PathBuf::from)
            .context("the render wrote no HDR image")?
    };
    // A denoised image costs its passes' rays and the filter as well.
    let extra_s =
        if denoise { v["aux_s"].as_f64().unwrap_or(0.0) + v["denoise_s"].as_f64().unwrap_or(0.0) } else { 0.0 };
    Ok(Run {
        exr,
        spp: v["spp"]["mean"].as_f64(),
        estimated: v["estimated_error"].as_f64(),
        render_s: v["render_s"].as_f64().unwrap_or(f64::NAN) + extra_s,
        wall_s,
        rays: v["rays"].as_u64().unwrap_or(0),
        peak_rss_bytes: v["peak_rss_bytes"].as_u64(),
        triangles: v["triangles"].as_u64().unwrap_or(0),
        texels: v["texels"].as_u64().unwrap_or(0),
    })
}

/// Runs a `tessera render --json` command; returns its report and wall time.
pub fn run_json(mut cmd: Command, what: &str) -> Result<(serde_json::Value, f64)> {
    let bin = cmd.get_program().to_string_lossy().into_owned();
    let t = Instant::now();
    let out = cmd.output().with_context(|| format!("cannot run {bin}"))?;
    let wall_s = t.elapsed().as_secs_f64();
    if !out.status.success() {
        bail!("{what}: {bin} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .rfind(|l| l.starts_with('{'))
        .with_context(|| format!("{what}: {bin} printed no JSON report (is it a tessera that knows --json?)"))?;
    Ok((serde_json::from_str(line).context("the render's JSON report")?, wall_s))
}

fn ldr_of(img: &HdrImage, cam: &CameraDesc) -> LdrImage {
    ldr_image(img, cam.tonemap.as_ref())
}

/// The course's image where the list names one; else a converged render (`ref_spp`
/// samples, an independent seed) cached under `refs`, keyed by the scene file's bytes,
/// the camera, the scale, the sample count and the tracer itself (the binary's bytes:
/// a reference from a tracer that renders differently would judge wrongly).
pub fn reference(s: &SceneSetup, opts: &Options) -> Result<Reference> {
    if let Some(p) = &s.scene.reference {
        let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        if ext == "exr" || ext == "hdr" {
            let hdr = HdrImage::read_hdr_file(p)?;
            let ldr = ldr_of(&hdr, &s.camera);
            return Ok(Reference { hdr: Some(hdr), ldr, what: format!("course image {}", p.display()) });
        }
        let ldr = tessera_tracer::compare::read_png(p)?;
        return Ok(Reference { hdr: None, ldr, what: format!("course image {}", p.display()) });
    }
    let xml = std::fs::read(&s.scene.path).with_context(|| format!("cannot read {}", s.scene.path.display()))?;
    let mut h = Sha256::new();
    h.update(&xml);
    h.update(format!("{}|{}|{}", s.camera.id, s.scale, opts.ref_spp).as_bytes());
    for set in &s.scene.reference_set {
        h.update(format!("|{set}").as_bytes());
    }
    h.update(opts.tracer_hash);
    let key: String = h.finalize().iter().take(6).map(|b| format!("{b:02x}")).collect();
    let cached = opts.refs.join(format!("{}-{}spp-{key}.exr", s.scene.name, opts.ref_spp));
    if !cached.exists() {
        eprintln!("{}: rendering a converged reference ({} spp)", s.scene.name, opts.ref_spp);
        let tmp = opts.refs.join(format!("tmp-{}", s.scene.name));
        let how = Recipe { seed: 1, settings: &s.scene.reference_set, denoise: false };
        let run = render(opts.this_bin, s, Rung::Samples(opts.ref_spp), how, &tmp, opts)?;
        std::fs::rename(&run.exr, &cached).with_context(|| format!("cannot keep {}", cached.display()))?;
        let _ = std::fs::remove_dir_all(&tmp);
    }
    let hdr = HdrImage::read_hdr_file(&cached)?;
    let ldr = ldr_of(&hdr, &s.camera);
    Ok(Reference {
        hdr: Some(hdr),
        ldr,
        what: format!(
            "converged render, {} spp, seed 1{} ({})",
            opts.ref_spp,
            s.scene.reference_set.iter().map(|set| format!(", {set}")).collect::<String>(),
            cached.display()
        ),
    })
}

pub fn errors(img: &HdrImage, cam: &CameraDesc, r: &Reference, metric: Metric) -> Result<Errors> {
    let ldr = ldr_of(img, cam);
    if (ldr.width, ldr.height) != (r.ldr.width, r.ldr.height) {
        bail!("the render is {}x{}, its reference {}x{}", ldr.width, ldr.height, r.ldr.width, r.ldr.height);
    }
    let d = diff_ldr(&ldr, &r.ldr)?;
    Ok(Errors {
        hdr: r.hdr.as_ref().map(|h| hdr_errors(img, h)),
        psnr_db: psnr(&ldr, &r.ldr),
        mse_8bit: mse_ldr(&ldr, &r.ldr),
        mad_255: d.mean_abs,
        flip: super::flip::mean_flip(&ldr, &r.ldr),
        metric,
    })
}

/// Every rung of the ladder for one scene and one variant.
pub fn climb(s: &SceneSetup, v: &Variant, r: &Reference, opts: &Options) -> Result<Vec<Point>> {
    let rungs: Vec<Rung> = match v.adaptive_cap {
        None => opts.ladder.iter().map(|&n| Rung::Samples(n)).collect(),
        Some(cap) => opts.targets.iter().map(|&error| Rung::Target { error, cap }).collect(),
    };
    let mut points = Vec::new();
    for rung in rungs {
        let name = match rung {
            Rung::Samples(n) => n.to_string(),
            Rung::Target { error, .. } => format!("e{error:e}"),
        };
        let dir = opts.out.join("renders").join(&s.scene.name).join(slug(&v.label)).join(name);
        let how = Recipe { seed: 0, settings: &v.settings, denoise: v.denoise };
        let run = render(&v.bin, s, rung, how, &dir, opts)?;
        let img = HdrImage::read_hdr_file(&run.exr)?;
        let errors = errors(&img, &s.camera, r, opts.metric).with_context(|| s.scene.name.clone())?;
        let spp = match rung {
            Rung::Samples(n) => n,
            Rung::Target { .. } => run.spp.unwrap_or(0.0).round() as u32,
        };
        let estimate = run.estimated.map_or(String::new(), |e| format!(", estimated {e:.3e}"));
        eprintln!(
            "{} [{}] {spp} spp: {:.3} s, error {:.3e}{estimate}, FLIP {:.4}",
            s.scene.name,
            v.label,
            run.render_s,
            errors.primary(),
            errors.flip
        );
        points.push(Point {
            scene: s.scene.name.clone(),
            variant: v.label.clone(),
            spp,
            target: match rung {
                Rung::Target { error, .. } => Some(error),
                Rung::Samples(_) => None,
            },
            estimated: run.estimated,
            render_s: run.render_s,
            wall_s: run.wall_s,
            rays: run.rays,
            peak_rss_bytes: run.peak_rss_bytes,
            triangles: run.triangles,
            texels: run.texels,
            errors,
            exr: run.exr,
        });
    }
    Ok(points)
}

/// A label as a file name.
pub fn slug(label: &str) -> String {
    label.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_name_a_build_and_settings() {
        let me = Path::new("/t/tessera");
        let v = parse_variant("", me).unwrap();
        assert_eq!((v.label.as_str(), v.bin.as_path(), v.settings.len()), ("default", me, 0));
        let v = parse_variant("bin=/o/tessera,sampler=importance", me).unwrap();
        assert_eq!(v.bin, Path::new("/o/tessera"));
        assert_eq!(v.settings, vec!["sampler=importance".to_string()]);
        assert!(parse_variant("sampler", me).is_err());
        assert_eq!(parse_variant("adaptive=512", me).unwrap().adaptive_cap, Some(512));
        assert!(parse_variant("adaptive=1", me).is_err());
        let v = parse_variant("denoise=1", me).unwrap();
        assert!(v.denoise && v.settings.is_empty(), "{v:?}");
        assert!(parse_variant("denoise=yes", me).is_err());
        assert_eq!(slug("bin=/o/t,sampler=x"), "bin__o_t_sampler_x");
    }
}
