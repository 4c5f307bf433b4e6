//! `tessera bench --scaling`: how parse and build time, peak memory and the cost of a ray
//! grow with scene size, on `tessera gen` scenes — displaced spheres of growing triangle
//! counts, forests of growing instance counts — and what instancing costs: many copies
//! of a mesh against one. Each scene renders in its own process (its peak memory is its
//! own) at a small resolution, one sample per pixel.

use anyhow::{bail, Context, Result};
use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

use super::ladder::run_json;
use crate::gen;

pub struct Sizes<'a> {
    pub spheres: &'a [usize],
    pub forests: &'a [usize],
    pub tree: usize,
    /// (instances, triangles): measured against one copy of the same mesh.
    pub instancing: (usize, usize),
    pub resolution: u32,
}

struct Row {
    kind: &'static str,
    instances: usize,
    /// Stored: each mesh once.
    triangles: u64,
    /// In the scene, every instance expanded.
    instanced: u64,
    parse_s: f64,
    build_s: f64,
    peak_mib: f64,
    /// What the acceleration structure itself holds (meshes, BVHs, instances).
    accel_mib: f64,
    /// Of that, the instances and the top level.
    instance_bytes: f64,
    render_s: f64,
    ns_per_ray: f64,
}

pub fn parse_instancing(spec: &str) -> Result<(usize, usize)> {
    let (a, b) = spec.split_once('x').context("--instancing expects INSTANCESxTRIANGLES, e.g. 1000x100000")?;
    let (a, b) = (a.parse().context("--instancing: instances")?, b.parse().context("--instancing: triangles")?);
    if a == 0 || b < 16 {
        bail!("--instancing needs at least 1 instance of at least 16 triangles");
    }
    Ok((a, b))
}

fn measure(bin: &Path, xml: &Path, kind: &'static str, instances: usize) -> Result<Row> {
    let dir = xml.parent().unwrap_or(Path::new("."));
    let mut cmd = Command::new(bin);
    cmd.arg("render").arg(xml).arg("--out").arg(dir).arg("--json");
    let (v, _) = run_json(cmd, &xml.display().to_string())?;
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let row = Row {
        kind,
        instances,
        triangles: v["triangles"].as_u64().unwrap_or(0),
        instanced: v["instanced_triangles"].as_u64().unwrap_or(0),
        parse_s: f("parse_s"),
        build_s: f("build_s"),
        peak_mib: f("peak_rss_bytes") / 1048576.0,
        accel_mib: f("accel_bytes") / 1048576.0,
        instance_bytes: f("instance_bytes"),
        render_s: f("render_s"),
        ns_per_ray: f("render_s") / f("rays") * 1e9,
    };
    eprintln!(
        "{kind}: {instances} x {} triangles: build {:.3} s, {:.0} MiB, {:.0} ns/ray",
        row.triangles, row.build_s, row.peak_mib, row.ns_per_ray
    );
    Ok(row)
}

pub fn run(sizes: &Sizes, out: &Path, bin: &Path) -> Result<()> {
    let scenes = out.join("scaling");
    let mut rows = Vec::new();
    for &n in sizes.spheres {
        rows.push(measure(bin, &gen::sphere(n, &scenes, sizes.resolution)?, "sphere", 1)?);
    }
    for &n in sizes.forests {
        rows.push(measure(bin, &gen::forest(n, sizes.tree, &scenes, sizes.resolution)?, "forest", n)?);
    }
    let (many, tris) = sizes.instancing;
    let one = measure(bin, &gen::forest(1, tris, &scenes, sizes.resolution)?, "one copy", 1)?;
    let all = measure(bin, &gen::forest(many, tris, &scenes, sizes.resolution)?, "instanced", many)?;
    let extra = (many.max(2) - 1) as f64;
    let per_instance_kib = (all.peak_mib - one.peak_mib) * 1024.0 / extra;
    // Placements only: the two scenes' mesh BVHs differ a little (one is built in world
    // space, the other in object space), by more than the instances weigh.
    let per_instance_accel = (all.instance_bytes - one.instance_bytes) / extra;
    rows.push(one);
    rows.push(all);

    let mut md = String::from(
        "| scene | instances | triangles stored | triangles in the scene | parse (s) | BVH build (s) | peak RSS (MiB) | acceleration structure (MiB) | render (s) | ns per ray |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in &rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:.3} | {:.3} | {:.0} | {:.1} | {:.3} | {:.0} |",
            r.kind,
            r.instances,
            r.triangles,
            r.instanced,
            r.parse_s,
            r.build_s,
            r.peak_mib,
            r.accel_mib,
            r.render_s,
            r.ns_per_ray
        );
    }
    let _ = writeln!(
        md,
        "\nInstancing: {many} copies of a {tris}-triangle mesh hold {per_instance_accel:.0} bytes each beyond the \
         first in the acceleration structure, and add {per_instance_kib:.2} KiB each to the peak RSS of the whole \
         process (the XML parse included)."
    );
    std::fs::write(out.join("scaling.md"), &md)?;
    println!("{md}");
    let series = |kind: &str, x: fn(&Row) -> f64, y: fn(&Row) -> f64| -> (String, Vec<(f64, f64)>) {
        (kind.to_string(), rows.iter().filter(|r| r.kind == kind).map(|r| (x(r), y(r))).collect())
    };
    let total = |r: &Row| r.instanced as f64;
    let plots = out.join("plots");
    std::fs::create_dir_all(&plots)?;
    let build = [
        series("sphere", |r| r.triangles as f64, |r| r.build_s),
        series("forest", |r| r.instances as f64, |r| r.build_s),
    ];
    let trace = [series("sphere", total, |r| r.ns_per_ray), series("forest", total, |r| r.ns_per_ray)];
    for (name, title, x, y, s) in [
        ("scaling-build.png", "BVH build time", "triangles (spheres) or instances (forests)", "build (s)", &build),
        ("scaling-trace.png", "cost of a ray", "triangles in the scene, instances expanded", "ns per ray", &trace),
    ] {
        if let Err(e) = crate::chart::log_log(title, x, y, s, &plots.join(name)) {
            eprintln!("warning: no plot {name}: {e:#}");
        }
    }
    println!("written: {}, plots in {}", out.join("scaling.md").display(), plots.display());
    Ok(())
}
