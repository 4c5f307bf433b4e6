//! `tessera`: the command line. Renders scenes directly (`render`), and talks to a farm
//! (`submit`, `status`, `fetch`).

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use tessera_common::compare::{diff_ldr, diff_picture, read_png, relative_mse};
use tessera_common::image::finish_outputs;
use tessera_common::scene::desc::{Gamma, TonemapDesc};
use tessera_common::tonemap::tonemap_photographic;
use tessera_common::HdrImage;
use tessera_common::{load_scene, render_image, World};

mod bench;
mod client;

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
        #[arg(long, default_value_t = 1.0)]
        scale: f32,
        /// Render at most this many samples per pixel.
        #[arg(long)]
        max_samples: Option<u32>,
        /// Another independent set of sample positions (for converged references).
        #[arg(long, default_value_t = 0)]
        seed: u32,
    },
    /// Compare two images: 8-bit PNGs (mean absolute difference, pixels within 4 and 8 /255)
    /// or EXRs (relative MSE, bitwise equality).
    Compare {
        image: PathBuf,
        reference: PathBuf,
        /// Write a false-colour difference image here.
        #[arg(long)]
        diff: Option<PathBuf>,
    },
    /// Tone-map a complete HDR image (EXR or .hdr) to PNG, with settings given here or
    /// taken from a scene's camera.
    Tonemap {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// The key value (the scene's TMOOptions, first number).
        #[arg(long, required_unless_present = "scene")]
        key: Option<f32>,
        /// The burn percent (TMOOptions, second number).
        #[arg(long, default_value_t = 0.0)]
        burn: f32,
        #[arg(long, default_value_t = 1.0)]
        saturation: f32,
        /// A number, or `sRGB`.
        #[arg(long, default_value = "2.2")]
        gamma: String,
        /// Take the settings from this scene's camera instead.
        #[arg(long, requires = "camera")]
        scene: Option<PathBuf>,
        #[arg(long)]
        camera: Option<String>,
    },
    /// Benchmarks. `--rays`: closest-hit and occlusion throughput of each scene's primary
    /// rays, one thread and all threads, with the BVH build time.
    Bench {
        scenes: Vec<PathBuf>,
        #[arg(long)]
        rays: bool,
        /// Runs per measurement; the best is reported.
        #[arg(long, default_value_t = 5)]
        reps: usize,
    },
    #[command(flatten)]
    Farm(client::FarmCommand),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Render { scene, out, camera, threads, exr, scale, max_samples, seed } => {
            render(scene, out, camera, threads, exr, Reduce { scale, max_samples, seed })
        }
        Command::Compare { image, reference, diff } => compare(&image, &reference, diff.as_deref()),
        Command::Bench { scenes, rays, reps } => bench(&scenes, rays, reps),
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
    key: Option<f32>,
    burn: f32,
    saturation: f32,
    gamma: &str,
    scene: Option<&Path>,
    camera: Option<&str>,
) -> Result<()> {
    let settings = match (scene, camera) {
        (Some(scene), Some(id)) => {
            let desc = load_scene(scene)?;
            let cam = desc
                .cameras
                .iter()
                .find(|c| c.id == id)
                .with_context(|| format!("{}: no camera with id `{id}`", scene.display()))?;
            cam.tonemap.with_context(|| format!("{}: camera `{id}` has no <Tonemap>", scene.display()))?
        }
        _ => TonemapDesc {
            key: key.context("--key is required without --scene")?,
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

fn bench(scenes: &[PathBuf], rays: bool, reps: usize) -> Result<()> {
    if !rays {
        bail!("the sample-count ladder harness is not implemented yet; `tessera bench --rays SCENE...` measures traversal");
    }
    println!("| scene | triangles | instances | BVH build (s) | primary Mrays/s 1 thread | all threads | shadow Mrays/s 1 thread | all threads |");
    println!("|---|---|---|---|---|---|---|---|");
    for s in scenes {
        let b = bench::ray_bench(s, reps.max(1))?;
        println!(
            "| {} | {} | {} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} |",
            s.display(),
            b.triangles,
            b.instances,
            b.build_s,
            b.primary_1t,
            b.primary_nt,
            b.shadow_1t,
            b.shadow_nt
        );
    }
    Ok(())
}

fn compare(image: &Path, reference: &Path, diff: Option<&Path>) -> Result<()> {
    if image.extension().is_some_and(|e| e == "exr") {
        let a = HdrImage::read_exr(image)?;
        let b = HdrImage::read_exr(reference)?;
        if (a.width, a.height) != (b.width, b.height) {
            bail!("sizes differ: {}x{} vs {}x{}", a.width, a.height, b.width, b.height);
        }
        let differing = a.data.iter().zip(&b.data).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
        let max = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        println!(
            "{}: relative MSE {:.3e}, max abs diff {max:.3e}, {differing} of {} values differ in their bits",
            image.display(),
            relative_mse(&a, &b),
            a.data.len()
        );
        return Ok(());
    }
    let a = read_png(image).map_err(anyhow::Error::msg)?;
    let b = read_png(reference).map_err(anyhow::Error::msg)?;
    let d = diff_ldr(&a, &b).map_err(anyhow::Error::msg)?;
    println!("{}: {d}", image.display());
    if let Some(p) = diff {
        diff_picture(&a, &b).write(p)?;
    }
    Ok(())
}

/// Lighter renders for previews and tests: fewer pixels, fewer samples.
struct Reduce {
    scale: f32,
    max_samples: Option<u32>,
    seed: u32,
}

fn render(
    scene: PathBuf,
    out: PathBuf,
    camera: Option<String>,
    threads: Option<usize>,
    exr: bool,
    reduce: Reduce,
) -> Result<()> {
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("cannot set the thread count")?;
    }
    let t0 = Instant::now();
    let mut desc = load_scene(&scene)?;
    if !(reduce.scale > 0.0 && reduce.scale <= 16.0) {
        bail!("--scale must be in (0, 16], not {}", reduce.scale);
    }
    for c in &mut desc.cameras {
        c.width = ((c.width as f32 * reduce.scale).round() as u32).max(1);
        c.height = ((c.height as f32 * reduce.scale).round() as u32).max(1);
        if let Some(m) = reduce.max_samples {
            c.num_samples = c.num_samples.min(m.max(1));
        }
        c.seed = reduce.seed;
    }
    let t_parse = t0.elapsed();
    for w in &desc.warnings {
        eprintln!("warning: {}: {w}", scene.display());
    }
    let t1 = Instant::now();
    let world = World::build(&desc)?;
    let t_build = t1.elapsed();
    let cameras: Vec<usize> = match &camera {
        Some(id) => match world.camera_index(id) {
            Some(i) => vec![i],
            None => bail!("{}: no camera with id `{id}`", scene.display()),
        },
        None => (0..world.cameras.len()).collect(),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    println!(
        "{}: parsed in {:.3} s, built in {:.3} s ({} triangles, {} instances)",
        scene.display(),
        t_parse.as_secs_f64(),
        t_build.as_secs_f64(),
        world.accel.triangle_count(),
        world.accel.instances.len()
    );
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
        let (img, stats) = render_image(&world, ci, |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        });
        bar.finish_and_clear();
        let t_render = t2.elapsed().as_secs_f64();
        let outputs = finish_outputs(&img, &cam.image_name, cam.tonemap.as_ref());
        let ldr_path = out.join(&outputs.ldr_name);
        outputs.ldr.write(&ldr_path)?;
        let mut written = vec![ldr_path.display().to_string()];
        let hdr_name = outputs.hdr_name.clone().or_else(|| exr.then(|| format!("{}.exr", cam.image_stem())));
        if let Some(h) = hdr_name {
            let p = out.join(h);
            img.write_hdr_file(&p)?;
            written.push(p.display().to_string());
        }
        println!(
            "  camera {} {}x{} x{} spp: rendered in {:.3} s, {} rays, {:.2} Mrays/s -> {}",
            cam.id,
            cam.width,
            cam.height,
            cam.num_samples,
            t_render,
            stats.rays,
            stats.rays as f64 / t_render.max(1e-9) / 1e6,
            written.join(", ")
        );
    }
    Ok(())
}
