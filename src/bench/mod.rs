//! `tessera bench`: speed against error. The sample-count ladder over a list of scenes
//! (`ladder`), judged against references by several metrics (`flip` adds NVIDIA's FLIP),
//! reported as CSV, Markdown and plots (`report`, `plot`), with a comparison of variants;
//! `--rays`, traversal throughput without shading (`rays`); and `--scaling`, growth with
//! scene size on generated scenes (`scaling`).

pub mod flip;
pub mod ladder;
pub mod list;
pub mod plot;
pub mod rays;
pub mod report;
pub mod scaling;

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Scene lists (`.txt`, one `NAME PATH [key=value]` a line) or scene files; default
    /// `scenes/bench.txt`.
    pub inputs: Vec<PathBuf>,
    /// Traversal throughput of each scene's primary and shadow rays instead.
    #[arg(long)]
    pub rays: bool,
    /// With --rays: runs per measurement; the best is reported.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// The sample counts of the ladder.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16,64,256")]
    pub spp: Vec<u32>,
    /// The target errors of adaptive variants (`--variant adaptive=CAP`).
    #[arg(long, value_delimiter = ',', default_value = "1e-2,3e-3,1e-3,3e-4")]
    pub targets: Vec<f64>,
    /// The HDR error the ladder is judged and compared by.
    #[arg(long, value_enum, default_value = "rel-mse")]
    pub metric: ladder::Metric,
    /// Samples of a converged reference, for scenes without the course's image.
    #[arg(long, default_value_t = 1024)]
    pub ref_spp: u32,
    /// Where converged references are cached (and reused).
    #[arg(long, default_value = "target/bench/references")]
    pub refs: PathBuf,
    /// Where the CSV, the Markdown, the plots, the difference images and the renders go.
    #[arg(long, default_value = "target/bench")]
    pub out: PathBuf,
    /// What renders, repeatable: `key=value[,...]` with `bin=PATH` (another build) and
    /// render settings (`sampler=uniform`). Two or more are compared by the time each
    /// takes to reach the first one's error.
    #[arg(long = "variant")]
    pub variants: Vec<String>,
    /// Scale every scene's resolution by this instead of the list's scale.
    #[arg(long)]
    pub scale: Option<f32>,
    /// Render threads per child process (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Growth with scene size instead, on generated scenes: spheres of --spheres
    /// triangles, forests of --forests instances of a --tree-triangle tree, and the
    /// memory of --instancing copies against one.
    #[arg(long)]
    pub scaling: bool,
    #[arg(long, value_delimiter = ',', default_value = "1000000,4000000,16000000")]
    pub spheres: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_value = "10000,100000,1000000")]
    pub forests: Vec<usize>,
    #[arg(long, default_value_t = 10_000)]
    pub tree: usize,
    /// INSTANCESxTRIANGLES.
    #[arg(long, default_value = "1000x100000")]
    pub instancing: String,
    /// The generated scenes' resolution (square).
    #[arg(long, default_value_t = 400)]
    pub resolution: u32,
}

pub fn run(args: BenchArgs) -> Result<()> {
    let inputs = if args.inputs.is_empty() { vec![PathBuf::from("scenes/bench.txt")] } else { args.inputs.clone() };
    if args.rays {
        return rays_table(&inputs, args.reps);
    }
    let this_bin = std::env::current_exe().context("cannot find this executable")?;
    if args.scaling {
        let sizes = scaling::Sizes {
            spheres: &args.spheres,
            forests: &args.forests,
            tree: args.tree,
            instancing: scaling::parse_instancing(&args.instancing)?,
            resolution: args.resolution,
        };
        return scaling::run(&sizes, &args.out, &this_bin);
    }
    if args.spp.is_empty() || args.spp.contains(&0) {
        bail!("--spp needs sample counts of at least 1");
    }
    let scenes = list::read_inputs(&inputs)?;
    let specs = if args.variants.is_empty() { vec![String::new()] } else { args.variants.clone() };
    let variants = specs.iter().map(|s| ladder::parse_variant(s, &this_bin)).collect::<Result<Vec<_>>>()?;
    for dir in [&args.out, &args.refs, &args.out.join("plots"), &args.out.join("diffs")] {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let tracer_hash = {
        use sha2::Digest;
        let bytes = std::fs::read(&this_bin).with_context(|| format!("cannot read {}", this_bin.display()))?;
        sha2::Sha256::digest(&bytes).to_vec()
    };
    let opts = ladder::Options {
        ladder: &args.spp,
        targets: &args.targets,
        metric: args.metric,
        ref_spp: args.ref_spp,
        refs: &args.refs,
        out: &args.out,
        scale: args.scale,
        threads: args.threads,
        this_bin: &this_bin,
        tracer_hash: &tracer_hash,
    };
    let mut points = Vec::new();
    let mut references = Vec::new();
    for scene in &scenes {
        let setup = ladder::setup(scene, &opts)?;
        let reference = ladder::reference(&setup, &opts)?;
        references.push((scene.name.clone(), reference.what.clone()));
        let mut scene_points = Vec::new();
        for v in &variants {
            let ladder_points = ladder::climb(&setup, v, &reference, &opts)?;
            // The false-colour difference of the most-sampled render against the reference.
            if let Some(last) = ladder_points.last() {
                let img = tessera_tracer::HdrImage::read_hdr_file(&last.exr)?;
                let ldr = tessera_tracer::output::ldr_image(&img, setup.camera.tonemap.as_ref());
                let p = args.out.join("diffs").join(format!("{}-{}.png", scene.name, ladder::slug(&v.label)));
                flip::flip_picture(&ldr, &reference.ldr).write(&p)?;
            }
            scene_points.extend(ladder_points);
        }
        let metric = if reference.hdr.is_some() { "relative MSE (linear HDR)" } else { "MSE of the 8-bit image" };
        let refs: Vec<&ladder::Point> = scene_points.iter().collect();
        let plot = args.out.join("plots").join(format!("{}.png", scene.name));
        if let Err(e) = plot::error_vs_time(&scene.name, metric, &refs, &plot) {
            eprintln!("warning: no plot for {}: {e:#}", scene.name);
        }
        points.extend(scene_points);
    }
    let csv = report::csv(&points);
    std::fs::write(args.out.join("bench.csv"), &csv)?;
    let mut md = report::markdown(&points, &references);
    if variants.len() > 1 {
        let labels: Vec<String> = variants.iter().map(|v| v.label.clone()).collect();
        md.push_str("\nTime to reach equal error (the first variant's, at its most samples):\n\n");
        md.push_str(&report::comparison(&points, &labels));
    }
    if points.iter().any(|p| p.estimated.is_some()) {
        md.push_str("\nAdaptive renders' estimated error against the true one:\n\n");
        md.push_str(&report::estimates(&points));
    }
    std::fs::write(args.out.join("bench.md"), &md)?;
    println!("{md}");
    println!(
        "written: {}, {}, plots in {}, difference images in {}",
        args.out.join("bench.csv").display(),
        args.out.join("bench.md").display(),
        args.out.join("plots").display(),
        args.out.join("diffs").display()
    );
    Ok(())
}

fn rays_table(scenes: &[PathBuf], reps: usize) -> Result<()> {
    println!(
        "| scene | triangles | instances | BVH build (s) | primary Mrays/s 1 thread | all threads | shadow 1 thread | all threads | random 1 thread | all threads |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for s in scenes {
        let b = rays::ray_bench(s, reps.max(1))?;
        println!(
            "| {} | {} | {} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            s.display(),
            b.triangles,
            b.instances,
            b.build_s,
            b.primary_1t,
            b.primary_nt,
            b.shadow_1t,
            b.shadow_nt,
            b.random_1t,
            b.random_nt
        );
    }
    Ok(())
}
