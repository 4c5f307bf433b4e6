//! `tessera`: the command line. Renders scenes directly (`render`), compares and
//! re-tone-maps images (`compare`, `tonemap`), measures speed against error (`bench`),
//! writes stress scenes and exports geometry (`gen`, `export`), and talks to a farm
//! (`submit`, `status`, `fetch`, `cancel`).

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use tessera_tracer::adaptive::render_adaptive;
use tessera_tracer::compare::{block_diff, diff_ldr, diff_picture, read_png, relative_mse};
use tessera_tracer::denoise::Oidn;
use tessera_tracer::image::LdrImage;
use tessera_tracer::output::{encode, ldr_image, output_files, Format, OutputFile};
use tessera_tracer::passes::{AuxImage, Pass};
use tessera_tracer::scene::desc::{EnvSampler, PathParams, Renderer};
use tessera_tracer::scene::desc::{Gamma, TonemapDesc};
use tessera_tracer::tonemap::tonemap_photographic;
use tessera_tracer::HdrImage;
use tessera_tracer::SceneDesc;
use tessera_tracer::{load_scene, render_image, World};

mod bench;
mod chart;
mod client;
mod export;
mod gen;
mod ply_out;

#[derive(Parser)]
#[command(name = "tessera", version, about = "Tessera: ray-traced HDR images, locally or on a render farm")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a scene's cameras directly, without a server.
    Render {
        /// The scene's XML file (assets are read relative to it).
        scene: PathBuf,
        /// Where to write the images (default: the current directory).
        #[arg(long, default_value = ".")]
        out: PathBuf,
        /// Render only the camera with this id.
        #[arg(long)]
        camera: Option<String>,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Also write the linear image as STEM.exr.
        #[arg(long)]
        exr: bool,
        /// Scale every camera's resolution (the view stays the same): for quick looks.
        #[arg(long, default_value_t = 1.0, value_parser = client::resolution_scale)]
        scale: f32,
        /// Render at most this many samples per pixel (with --target-error or
        /// --time-limit: the cap, 4096 unless given).
        #[arg(long)]
        max_samples: Option<u32>,
        /// Render exactly this many samples per pixel, whatever the scene asks.
        #[arg(long, conflicts_with_all = ["max_samples", "target_error", "time_limit"])]
        samples: Option<u32>,
        /// Render each camera until its estimated relative MSE (the bench's capped
        /// metric, estimated from the samples themselves) is at most this: more samples
        /// where the estimate says the error is, up to --max-samples.
        #[arg(long, value_name = "E")]
        target_error: Option<f64>,
        /// Render each camera for about this long, samples going where the estimated error
        /// is (with --target-error: whichever comes first). The result then depends on the
        /// machine's speed.
        #[arg(long, value_name = "SECONDS")]
        time_limit: Option<f64>,
        /// With --target-error or --time-limit: also write a heat map of samples per
        /// pixel as STEM_spp.png (log scale; dark blue few, yellow the cap).
        #[arg(long)]
        sample_map: bool,
        /// Render passes beside the beauty, as layers of STEM.exr (written with them):
        /// albedo, normal, depth, spp, comma-separated (albedo.R/G/B, normal.X/Y/Z,
        /// depth.Z, spp.V). Their rays are extra: a render without passes is unchanged.
        #[arg(long, value_name = "LIST", value_parser = pass_list)]
        passes: Option<PassList>,
        /// Denoise with Intel Open Image Denoise 2 (its RT filter, with the albedo and
        /// normal passes): writes STEM_denoised.exr, keeps the raw image as STEM.exr, and
        /// makes the 8-bit files from the denoised one. Needs the library (`pip install
        /// pyoidn` ships it) or --oidn-lib.
        #[arg(long)]
        denoise: bool,
        /// The folder holding libOpenImageDenoise.so.2 (else TESSERA_OIDN_DIR, else
        /// pyoidn's, asked of python3).
        #[arg(long, value_name = "DIR", requires = "denoise")]
        oidn_lib: Option<PathBuf>,
        /// The denoise's scratch memory, in MiB: past it Open Image Denoise filters the
        /// image in overlapping tiles (slower; the same bits in our measurements).
        #[arg(long, value_name = "MIB", requires = "denoise", default_value_t = tessera_tracer::denoise::DEFAULT_MAX_MEMORY_MB,
              value_parser = clap::value_parser!(u32).range(16..=1 << 20))]
        denoise_mb: u32,
        /// Another independent set of sample positions (for converged references).
        #[arg(long, default_value_t = 0)]
        seed: u32,
        /// Override a setting of the scene: `sampler=uniform|cosine|importance` (the
        /// environment light's sampler); `path=nee+is+rr` (every camera path traced with
        /// those RendererParams: NextEventEstimation, ImportanceSampling, RussianRoulette;
        /// any subset joined by `+`, or `none`). Repeatable.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        settings: Vec<String>,
        /// Print one JSON object per camera (times, rays, peak memory, files) instead of text.
        #[arg(long)]
        json: bool,
        /// Refuse a scene with warnings (an unknown element, a capped value) instead of
        /// rendering it.
        #[arg(long)]
        strict: bool,
    },
    /// Compare two images: 8-bit PNGs (mean absolute difference, pixels within 4 and 8 /255),
    /// HDR images (EXR or .hdr: relative MSE, bitwise equality), or an HDR image against
    /// a PNG through the tone map. With limits, exits 1 past any of them.
    Compare {
        image: PathBuf,
        reference: PathBuf,
        /// Write a false-colour difference image here.
        #[arg(long)]
        diff: Option<PathBuf>,
        /// Fail (exit 1) past this mean absolute difference, in 1/255 (8-bit images).
        #[arg(long, value_name = "D")]
        max_mean_abs: Option<f64>,
        /// Fail unless at least this share of pixels (0–1) is within 8/255 (8-bit images).
        #[arg(long, value_name = "SHARE")]
        min_within_8: Option<f64>,
        /// Fail past this relative MSE (two HDR images).
        #[arg(long, value_name = "E")]
        max_rel_mse: Option<f64>,
        /// An HDR image against an 8-bit one is tone-mapped first: as this scene's
        /// camera says (`--camera`, or its only camera), else clamped as a scene without
        /// <Tonemap> is written.
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long, requires = "scene")]
        camera: Option<String>,
    },
    /// Tone-map a complete HDR image (EXR or .hdr) to PNG, with settings given here or
    /// taken from a scene's camera.
    Tonemap {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// The key value (the scene's TMOOptions, first number; Reinhard's middle grey).
        #[arg(long, default_value_t = 0.18)]
        key: f32,
        /// The burn percent (TMOOptions, second number).
        #[arg(long, default_value_t = 0.0)]
        burn: f32,
        #[arg(long, default_value_t = 1.0)]
        saturation: f32,
        /// A number, or `sRGB`.
        #[arg(long, default_value = "2.2")]
        gamma: String,
        /// Take the settings from this scene's camera instead (`--camera`, or its only
        /// camera).
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long, requires = "scene")]
        camera: Option<String>,
    },
    /// Speed against error: each scene rendered at a ladder of sample counts, timed and
    /// judged against a reference (CSV, Markdown, plots, difference images). `--rays`:
    /// traversal throughput (primary, shadow and random rays); `--scaling`: growth with
    /// scene size on generated scenes.
    Bench(bench::BenchArgs),
    /// Procedural stress scenes: a displaced sphere of N triangles, an instanced forest.
    #[command(subcommand)]
    Gen(gen::GenCommand),
    /// A scene's world-space triangles as one PLY (and its first camera's primary rays),
    /// for timing other tracers on the same geometry.
    Export {
        scene: PathBuf,
        #[arg(long)]
        ply: PathBuf,
        /// Also write the primary rays here (raw little-endian f32, 6 per ray).
        #[arg(long)]
        rays: Option<PathBuf>,
    },
    #[command(flatten)]
    Farm(client::FarmCommand),
}

fn main() -> std::process::ExitCode {
    // `tessera submit ... | head -1` closes stdout early: end quietly, as a Unix tool
    // does, rather than panic in `println!` (Rust ignores SIGPIPE by default).
    // SAFETY: restoring a signal's default action before any thread starts.
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    tessera_client::unset_empty_tessera_vars();
    tessera_tracer::logging::init(tessera_tracer::logging::LogFormat::Text, "warn");
    let result = match Cli::parse().command {
        Command::Render {
            scene,
            out,
            camera,
            threads,
            exr,
            scale,
            max_samples,
            samples,
            target_error,
            time_limit,
            sample_map,
            passes,
            denoise,
            oidn_lib,
            denoise_mb,
            seed,
            settings,
            json,
            strict,
        } => {
            let adaptive = (target_error.is_some() || time_limit.is_some()).then_some(Adaptive {
                target: target_error.unwrap_or(0.0),
                time_limit,
                sample_map,
            });
            let passes = passes.map(|p| p.0).unwrap_or_default();
            let options = RenderOptions {
                scale,
                max_samples,
                samples,
                adaptive,
                passes,
                denoise: denoise.then_some(DenoiseOptions { lib: oidn_lib, max_memory_mb: denoise_mb }),
                seed,
                settings,
                json,
                strict,
            };
            if sample_map && options.adaptive.is_none() {
                Err(anyhow::anyhow!(
                    "--sample-map needs --target-error or --time-limit (otherwise every pixel has the same samples)"
                ))
            } else {
                render(scene, out, camera, threads, exr, options)
            }
        }
        Command::Compare { image, reference, diff, max_mean_abs, min_within_8, max_rel_mse, scene, camera } => {
            // 0 within the limits, 1 past them, 2 when the images cannot be compared: a
            // script tells a worse image from a broken comparison.
            let limits = Limits { max_mean_abs, min_within_8, max_rel_mse };
            let compared = limits.check().and_then(|()| {
                let tonemap = scene.map(|scene| camera_tonemap(&scene, camera.as_deref())).transpose()?.flatten();
                compare(&image, &reference, diff.as_deref(), &limits, tonemap.as_ref())
            });
            return match compared {
                Ok(true) => std::process::ExitCode::SUCCESS,
                Ok(false) => std::process::ExitCode::from(1),
                Err(e) => {
                    eprintln!("error: {e:#}");
                    std::process::ExitCode::from(2)
                }
            };
        }
        Command::Bench(args) => bench::run(args),
        Command::Gen(cmd) => gen::run(cmd),
        Command::Export { scene, ply, rays } => export::run(&scene, &ply, rays.as_deref()),
        Command::Tonemap { input, out, key, burn, saturation, gamma, scene, camera } => {
            tonemap(&input, &out, key, burn, saturation, &gamma, scene.as_deref(), camera.as_deref())
        }
        Command::Farm(cmd) => client::run(cmd),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The error chain, without a backtrace: errors here are the user's to read.
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn tonemap(
    input: &Path,
    out: &Path,
    key: f32,
    burn: f32,
    saturation: f32,
    gamma: &str,
    scene: Option<&Path>,
    camera: Option<&str>,
) -> Result<()> {
    // The operator's result is 8-bit: written as the extension says, never PNG bytes
    // under another name.
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    if ext != "png" && ext != "ppm" {
        bail!("{}: tonemap writes an 8-bit .png or .ppm (the HDR input is already the .exr)", out.display());
    }
    let settings = match scene {
        Some(scene) => camera_tonemap(scene, camera)?.with_context(|| {
            format!("{}: the camera has no <Tonemap> (give --key etc. without --scene)", scene.display())
        })?,
        None => TonemapDesc {
            key,
            burn_percent: burn,
            saturation,
            gamma: if gamma.eq_ignore_ascii_case("srgb") {
                Gamma::Srgb
            } else {
                Gamma::Power(gamma.parse().with_context(|| format!("--gamma must be a number or sRGB, not `{gamma}`"))?)
            },
        },
    };
    let img = HdrImage::read_hdr_file(input)?;
    tonemap_photographic(&img, &settings).write(out)?;
    println!("{}", out.display());
    Ok(())
}

/// The tone map of a scene's camera (`id`, or its only camera); None when it has none.
fn camera_tonemap(scene: &Path, id: Option<&str>) -> Result<Option<TonemapDesc>> {
    let desc = load_scene(scene)?;
    let cam = match id {
        Some(id) => desc
            .cameras
            .iter()
            .find(|c| c.id == id)
            .with_context(|| format!("{}: no camera with id `{id}`", scene.display()))?,
        None => match desc.cameras.as_slice() {
            [one] => one,
            cams => {
                let ids: Vec<&str> = cams.iter().map(|c| c.id.as_str()).collect();
                bail!("{} has {} cameras ({}): name one with --camera", scene.display(), cams.len(), ids.join(", "))
            }
        },
    };
    Ok(cam.tonemap)
}

/// What `tessera compare` holds an image to; past any, it exits 1.
struct Limits {
    max_mean_abs: Option<f64>,
    min_within_8: Option<f64>,
    max_rel_mse: Option<f64>,
}

impl Limits {
    /// Limits that could never judge (NaN, a share outside 0–1, a negative bound) are
    /// refused rather than always passed or always failed.
    fn check(&self) -> Result<()> {
        for (flag, v) in [("--max-mean-abs", self.max_mean_abs), ("--max-rel-mse", self.max_rel_mse)] {
            if v.is_some_and(|v| v.is_nan() || v < 0.0) {
                bail!("{flag} must be a number >= 0, not {}", v.unwrap_or(0.0));
            }
        }
        if self.min_within_8.is_some_and(|v| !(0.0..=1.0).contains(&v)) {
            bail!("--min-within-8 is a share from 0 to 1, not {}", self.min_within_8.unwrap_or(0.0));
        }
        Ok(())
    }
}

/// An HDR file (EXR or Radiance .hdr) by its name.
fn is_hdr(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("exr") || e.eq_ignore_ascii_case("hdr"))
}

/// Prints the comparison; whether the image is within the limits (what it misses goes
/// to stderr).
fn compare(
    image: &Path,
    reference: &Path,
    diff: Option<&Path>,
    limits: &Limits,
    tonemap: Option<&TonemapDesc>,
) -> Result<bool> {
    let mut missed = Vec::new();
    if is_hdr(image) && is_hdr(reference) {
        if limits.max_mean_abs.is_some() || limits.min_within_8.is_some() {
            bail!("--max-mean-abs and --min-within-8 judge 8-bit images; two HDR images take --max-rel-mse");
        }
        let a = HdrImage::read_hdr_file(image)?;
        let b = HdrImage::read_hdr_file(reference)?;
        if (a.width, a.height) != (b.width, b.height) {
            bail!("sizes differ: {}x{} vs {}x{}", a.width, a.height, b.width, b.height);
        }
        let differing = a.data.iter().zip(&b.data).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
        let max = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        let blocks = block_diff(&a, &b, 8);
        let rel = relative_mse(&a, &b);
        println!(
            "{}: relative MSE {rel:.3e}, max abs diff {max:.3e}, {differing} of {} values differ in their bits; \
             over 8x8 blocks {:.2}% mean relative difference, brightness ratio {:.4}",
            image.display(),
            a.data.len(),
            blocks.mean_rel * 100.0,
            blocks.ratio
        );
        if let Some(m) = limits.max_rel_mse.filter(|&m| rel.is_nan() || rel > m) {
            missed.push(format!("relative MSE {rel:.3e} is over --max-rel-mse {m:e}"));
        }
        if let Some(p) = diff {
            let ldr = |img: &HdrImage| tessera_tracer::output::ldr_image(img, tonemap);
            diff_picture(&ldr(&a), &ldr(&b)).write(p)?;
        }
    } else {
        if limits.max_rel_mse.is_some() {
            bail!("--max-rel-mse judges two HDR images; 8-bit images take --max-mean-abs and --min-within-8");
        }
        // An HDR image against an 8-bit one: the HDR as `tessera render` writes its PNG.
        let ldr = |p: &Path| -> Result<tessera_tracer::image::LdrImage> {
            if is_hdr(p) {
                Ok(tessera_tracer::output::ldr_image(&HdrImage::read_hdr_file(p)?, tonemap))
            } else {
                Ok(read_png(p)?)
            }
        };
        let (a, b) = (ldr(image)?, ldr(reference)?);
        let d = diff_ldr(&a, &b)?;
        println!("{}: {d}", image.display());
        if let Some(p) = diff {
            diff_picture(&a, &b).write(p)?;
        }
        if let Some(m) = limits.max_mean_abs.filter(|&m| d.mean_abs > m) {
            missed.push(format!("mean abs diff {:.3}/255 is over --max-mean-abs {m}", d.mean_abs));
        }
        if let Some(m) = limits.min_within_8.filter(|&m| d.within_8 < m) {
            missed.push(format!("{:.2}% within 8/255 is under --min-within-8 {m}", d.within_8 * 100.0));
        }
    }
    if !missed.is_empty() {
        eprintln!("{} misses its limits: {}", image.display(), missed.join("; "));
    }
    Ok(missed.is_empty())
}

/// A denoise's settings: the library's folder when given (`--oidn-lib`) and the
/// filter's memory (`--denoise-mb`).
struct DenoiseOptions {
    lib: Option<PathBuf>,
    max_memory_mb: u32,
}

/// How a render departs from the scene file: fewer pixels or other sample counts (for
/// previews, tests and benchmarks), other settings, and the report's form.
struct RenderOptions {
    scale: f32,
    max_samples: Option<u32>,
    samples: Option<u32>,
    adaptive: Option<Adaptive>,
    /// Render passes written as layers of the EXR (`--passes`).
    passes: Vec<Pass>,
    /// Denoise (`--denoise`).
    denoise: Option<DenoiseOptions>,
    seed: u32,
    settings: Vec<String>,
    json: bool,
    strict: bool,
}

/// `--passes`' list, one value to clap (a `Vec` would be read as many).
#[derive(Debug, Clone)]
struct PassList(Vec<Pass>);

fn pass_list(s: &str) -> Result<PassList, String> {
    tessera_tracer::passes::parse_passes(s).map(PassList)
}

/// A render to a target error or for a time (`--target-error`, `--time-limit`).
struct Adaptive {
    /// The estimate to reach (0 with only a time limit: until the time or the cap).
    target: f64,
    time_limit: Option<f64>,
    sample_map: bool,
}

/// Applies `--set KEY=VALUE` overrides to the scene.
fn apply_settings(desc: &mut SceneDesc, settings: &[String]) -> Result<()> {
    for s in settings {
        let (key, value) = s.split_once('=').with_context(|| format!("--set expects KEY=VALUE, not `{s}`"))?;
        match key {
            "sampler" => {
                let sampler = match value {
                    "uniform" => EnvSampler::Uniform,
                    "cosine" => EnvSampler::Cosine,
                    "importance" => EnvSampler::Importance,
                    _ => bail!("--set sampler= takes uniform, cosine or importance, not `{value}`"),
                };
                let env = desc.env_light.as_mut().context("--set sampler=: the scene has no environment light")?;
                env.sampler = sampler;
            }
            "path" => {
                // Every camera path traced with these RendererParams: `+`-joined nee, is,
                // rr (NextEventEstimation, ImportanceSampling, RussianRoulette), or none.
                let mut p = PathParams::default();
                for flag in value.split('+') {
                    match flag {
                        "nee" => p.next_event = true,
                        "is" => p.importance = true,
                        "rr" => p.russian_roulette = true,
                        "none" => {}
                        _ => bail!("--set path= takes nee, is and rr joined by +, or none; not `{flag}`"),
                    }
                }
                for c in &mut desc.cameras {
                    c.renderer = Renderer::Path(p);
                }
            }
            _ => bail!("--set: unknown setting `{key}` (known: sampler, path)"),
        }
    }
    Ok(())
}

/// The peak resident memory of this process so far, in bytes (Linux; None elsewhere).
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn render(
    scene: PathBuf,
    out: PathBuf,
    camera: Option<String>,
    threads: Option<usize>,
    exr: bool,
    options: RenderOptions,
) -> Result<()> {
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("cannot set the thread count")?;
    }
    // Found before anything renders: a missing library fails at once, saying what to install.
    let oidn = match &options.denoise {
        Some(d) => Some((Oidn::load(d.lib.as_deref())?, d.max_memory_mb)),
        None => None,
    };
    let t0 = Instant::now();
    let mut desc = load_scene(&scene)?;
    if !(options.scale > 0.0 && options.scale <= tessera_tracer::scene::desc::MAX_SCALE) {
        bail!("--scale must be in (0, {}], not {}", tessera_tracer::scene::desc::MAX_SCALE, options.scale);
    }
    if options.denoise.is_some() {
        let names = desc.cameras.iter().map(|c| c.image_name.as_str());
        if let Some(name) = tessera_tracer::output::denoised_name_clash(names) {
            bail!("--denoise would write {name}, which another camera's image is named; rename one");
        }
    }
    let top = tessera_tracer::scene::desc::MAX_SAMPLES;
    for (flag, n) in [("--samples", options.samples), ("--max-samples", options.max_samples)] {
        if n.is_some_and(|n| !(1..=top).contains(&n)) {
            bail!("{flag} must be from 1 to {top}, not {}", n.unwrap_or(0));
        }
    }
    if let Some(a) = &options.adaptive {
        if !(a.target >= 0.0 && a.target.is_finite()) {
            bail!("--target-error must be a finite number >= 0, not {}", a.target);
        }
        if a.time_limit.is_some_and(|t| !(t > 0.0 && t.is_finite())) {
            bail!("--time-limit must be a positive number of seconds");
        }
        let top = tessera_tracer::adaptive::MAX_CAP;
        if options.max_samples.is_some_and(|m| !(2..=top).contains(&m)) {
            bail!(
                "with --target-error or --time-limit, --max-samples must be from 2 (the error is estimated from two \
                 halves of the samples) to {top}"
            );
        }
    }
    for c in &mut desc.cameras {
        c.scale_resolution(options.scale);
        if options.adaptive.is_some() {
            // The cap is what a pixel's sample positions are laid out for.
            c.num_samples = options.max_samples.unwrap_or(tessera_tracer::adaptive::DEFAULT_CAP);
        } else if let Some(m) = options.max_samples {
            c.num_samples = c.num_samples.min(m.max(1));
        }
        if let Some(n) = options.samples {
            c.num_samples = n.max(1);
        }
        c.seed = options.seed;
    }
    apply_settings(&mut desc, &options.settings)?;
    let t_parse = t0.elapsed();
    for w in &desc.warnings {
        eprintln!("warning: {w}");
    }
    if options.strict && !desc.warnings.is_empty() {
        bail!("{} has {} warnings (--strict)", scene.display(), desc.warnings.len());
    }
    let t1 = Instant::now();
    let world = World::build(&desc)?;
    for w in &world.warnings {
        eprintln!("warning: {}: {w}", scene.display());
    }
    let t_build = t1.elapsed();
    let cameras: Vec<usize> = match &camera {
        Some(id) => match world.camera_index(id) {
            Some(i) => vec![i],
            None => bail!("{}: no camera with id `{id}`", scene.display()),
        },
        None => (0..world.cameras.len()).collect(),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let json = options.json;
    let text = |line: String| {
        if !json {
            println!("{line}");
        }
    };
    text(format!(
        "{}: parsed in {:.3} s, built in {:.3} s ({} triangles, {} instances)",
        scene.display(),
        t_parse.as_secs_f64(),
        t_build.as_secs_f64(),
        world.accel.triangle_count(),
        world.accel.instances.len()
    ));
    let tty = std::io::stderr().is_terminal();
    for ci in cameras {
        let cam = &world.cameras[ci];
        let bar = indicatif::ProgressBar::new(1);
        if !tty {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        bar.set_style(
            indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {percent}% {elapsed}/{duration}")
                .expect("static template")
                .progress_chars("=> "),
        );
        bar.set_message(cam.image_name.clone());
        let t2 = Instant::now();
        let (img, stats, adaptive) = match &options.adaptive {
            None => {
                let (img, stats) = render_image(&world, ci, |done, total| {
                    bar.set_length(total as u64);
                    bar.set_position(done as u64);
                });
                (img, stats, None)
            }
            Some(a) => {
                let deadline = a.time_limit.map(|s| t2 + std::time::Duration::from_secs_f64(s));
                // The bar's length is the cap: it fills as the mean sample count grows.
                bar.set_length(cam.num_samples as u64);
                let r = render_adaptive(&world, ci, a.target, cam.num_samples, deadline, |img| {
                    bar.set_position(img.samples_per_pixel().mean as u64);
                    if let Some(e) = img.estimate() {
                        bar.set_message(format!("{} error {e:.2e} (target {:.2e})", cam.image_name, a.target));
                    }
                });
                (r.image.image(), r.stats, Some(r))
            }
        };
        bar.finish_and_clear();
        let t_render = t2.elapsed().as_secs_f64();
        // The files ImageName asks for (`output::output_files`, the farm's rule too). The
        // HDR ones are written while the 8-bit ones are tone-mapped and encoded: EXR's
        // compression is the largest cost after the render on small HDR scenes.
        // Passes go into the EXR, which is then written whatever ImageName asks; so does
        // the raw image of a denoised render.
        let also: &[Format] = if exr || !options.passes.is_empty() || oidn.is_some() { &[Format::Exr] } else { &[] };
        let (hdr, ldr): (Vec<OutputFile>, Vec<OutputFile>) =
            output_files(&cam.image_name, also).into_iter().partition(|f| f.format.is_hdr());
        let t_aux = Instant::now();
        let aux = (!options.passes.is_empty() || oidn.is_some()).then(|| AuxImage::render(&world, ci, cam.num_samples));
        let t_aux = t_aux.elapsed().as_secs_f64();
        let layers = match &aux {
            Some(aux) if !options.passes.is_empty() => {
                let counts = adaptive.as_ref().map(|r| r.image.pixel_samples());
                let spp = |i: usize| counts.as_ref().map_or(cam.num_samples, |c| c[i]) as f32;
                aux.channels(&options.passes, &spp)
            }
            _ => Vec::new(),
        };
        // Denoised with the albedo and normal passes; the 8-bit files are made from it.
        let t3 = Instant::now();
        let denoised = match (&oidn, &aux) {
            (Some((o, mb)), Some(aux)) => {
                Some(o.denoise(&img, &aux.albedo(), &aux.normal(), threads.unwrap_or(0), *mb)?)
            }
            _ => None,
        };
        let t_denoise = t3.elapsed().as_secs_f64();
        let shown = denoised.as_ref().unwrap_or(&img);
        let write = |f: &OutputFile, eight_bit: Option<&LdrImage>| -> Result<String> {
            let p = out.join(&f.name);
            let bytes = match f.format {
                Format::Exr if !layers.is_empty() => img.encode_exr_with(&layers)?,
                _ => encode(f.format, &img, eight_bit)?,
            };
            std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))?;
            Ok(p.display().to_string())
        };
        let (ldr_written, hdr_written) = rayon::join(
            || {
                let eight_bit = ldr_image(shown, cam.tonemap.as_ref());
                ldr.iter().map(|f| write(f, Some(&eight_bit))).collect::<Result<Vec<String>>>()
            },
            || hdr.iter().map(|f| write(f, None)).collect::<Result<Vec<String>>>(),
        );
        let mut written = ldr_written?;
        written.extend(hdr_written?);
        let files = written.clone();
        let mut denoised_file = None;
        if let Some(d) = &denoised {
            let p = out.join(format!("{}_denoised.exr", cam.image_stem()));
            d.write_exr(&p)?;
            written.push(format!("{} (denoised in {t_denoise:.3} s)", p.display()));
            denoised_file = Some(p.display().to_string());
        }
        let spp = match &adaptive {
            None => format!("x{} spp", cam.num_samples),
            Some(r) => {
                let s = r.image.samples_per_pixel();
                let estimate = r.image.estimate().map_or("none (one pass)".into(), |e| format!("{e:.3e}"));
                format!(
                    "{:.1} spp (min {}, max {}, cap {}), estimated error {estimate} after {} rounds{}",
                    s.mean,
                    s.min,
                    s.max,
                    cam.num_samples,
                    r.rounds,
                    if r.timed_out { ", stopped by the time limit" } else { "" }
                )
            }
        };
        if let (Some(r), Some(a)) = (&adaptive, &options.adaptive) {
            if a.sample_map {
                let p = out.join(format!("{}_spp.png", cam.image_stem()));
                r.image.sample_map().write(&p)?;
                written.push(p.display().to_string());
            }
        }
        text(format!(
            "  camera {} {}x{} {spp}: rendered in {:.3} s, {} rays, {:.2} Mrays/s -> {}",
            cam.id,
            cam.width,
            cam.height,
            t_render,
            stats.rays,
            stats.rays as f64 / t_render.max(1e-9) / 1e6,
            written.join(", ")
        ));
        if json {
            let mut report = serde_json::json!({
                "scene": scene.display().to_string(),
                "camera": cam.id,
                "width": cam.width,
                "height": cam.height,
                "samples": cam.num_samples,
                "parse_s": t_parse.as_secs_f64(),
                "build_s": t_build.as_secs_f64(),
                "render_s": t_render,
                "rays": stats.rays,
                "triangles": world.accel.triangle_count(),
                "instanced_triangles": world.accel.instanced_triangle_count(),
                "texels": world.texel_count(),
                "accel_bytes": world.accel.heap_bytes(),
                "instance_bytes": world.accel.instance_bytes(),
                "instances": world.accel.instances.len(),
                "peak_rss_bytes": peak_rss_bytes(),
                "files": files,
            });
            if aux.is_some() {
                // What passes and a denoise cost beside the render: their camera rays,
                // and the filter.
                report["aux_s"] = t_aux.into();
            }
            if let Some(p) = denoised_file {
                report["denoised"] = p.into();
                report["denoise_s"] = t_denoise.into();
            }
            if let (Some(r), Some(a)) = (&adaptive, &options.adaptive) {
                let spp = r.image.samples_per_pixel();
                let extra = serde_json::json!({
                    "estimated_error": r.image.estimate(),
                    "target_error": a.target,
                    "time_limit_s": a.time_limit,
                    "timed_out": r.timed_out,
                    "rounds": r.rounds,
                    "spp": { "mean": spp.mean, "min": spp.min, "max": spp.max },
                });
                report.as_object_mut().expect("an object").extend(extra.as_object().expect("an object").clone());
            }
            println!("{report}");
        }
    }
    Ok(())
}
