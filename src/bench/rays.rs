//! `tessera bench --rays`: traversal throughput without shading — the camera's primary
//! rays (closest hit), shadow rays from their hit points (occlusion), and as many random
//! rays in the scene's bounds (closest hit, incoherent), on one thread and on all
//! threads, with the BVH build time.

use anyhow::{Context, Result};
use glam::Vec3A;
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

use tessera_tracer::geometry::offset::spawn_origin;
use tessera_tracer::sampling::SampleRng;
use tessera_tracer::{load_scene, World};

pub struct RayBench {
    pub triangles: usize,
    pub instances: usize,
    pub build_s: f64,
    pub primary_1t: f64,
    pub primary_nt: f64,
    pub shadow_1t: f64,
    pub shadow_nt: f64,
    pub random_1t: f64,
    pub random_nt: f64,
}

fn time_best<F: Fn() -> usize>(reps: usize, f: F) -> (f64, usize) {
    let mut best = f64::INFINITY;
    let mut n = 0;
    for _ in 0..reps {
        let t = Instant::now();
        n = f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    (best, n)
}

/// Measures one scene; throughputs in million rays per second, best of `reps` runs.
pub fn ray_bench(scene: &Path, reps: usize) -> Result<RayBench> {
    let desc = load_scene(scene)?;
    let t = Instant::now();
    let world = World::build_without_unsupported(&desc)?;
    let build_s = t.elapsed().as_secs_f64();
    let cam = world.cameras.first().context("the scene has no camera")?;
    let (w, h) = (cam.width, cam.height);
    let rays: Vec<(Vec3A, Vec3A)> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| cam.ray(x as f32 + 0.5, y as f32 + 0.5))
        .collect();
    // The shadow rays: from each primary hit towards the first light (or above the scene).
    let light = world.lights.iter().find_map(|l| l.position()).unwrap_or_else(|| {
        let b = world.accel.bounds;
        (b.min + b.max) * 0.5 + Vec3A::new(0.0, (b.max - b.min).length(), 0.0)
    });
    let shadows: Vec<(Vec3A, Vec3A, f32)> = rays
        .par_iter()
        .filter_map(|&(o, d)| {
            let hit = world.accel.closest(o, d, f32::INFINITY)?;
            let sp = world.accel.surface(&hit);
            let n = if sp.ng.dot(d) < 0.0 { sp.ng } else { -sp.ng };
            let so = spawn_origin(sp.p, n, world.shadow_epsilon);
            let to = light - so;
            let dist = to.length();
            Some((so, to / dist, dist))
        })
        .collect();
    // Random rays: origins uniform in the scene's box, directions uniform on the sphere.
    let b = world.accel.bounds;
    let random: Vec<(Vec3A, Vec3A)> = (0..rays.len() as u32)
        .map(|i| {
            let mut rng = SampleRng::new(0x5eed, i, 0, 0);
            let o = b.min + (b.max - b.min) * Vec3A::new(rng.next_f32(), rng.next_f32(), rng.next_f32());
            let z = 1.0 - 2.0 * rng.next_f32();
            let phi = std::f32::consts::TAU * rng.next_f32();
            let r = (1.0 - z * z).max(0.0).sqrt();
            (o, Vec3A::new(r * phi.cos(), r * phi.sin(), z))
        })
        .collect();
    let primary = || rays.par_iter().filter(|&&(o, d)| world.accel.closest(o, d, f32::INFINITY).is_some()).count();
    let shadow = || shadows.par_iter().filter(|&&(o, d, t)| world.accel.occluded(o, d, t)).count();
    let incoherent = || random.par_iter().filter(|&&(o, d)| world.accel.closest(o, d, f32::INFINITY).is_some()).count();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (p1, _) = one.install(|| time_best(reps, primary));
    let (pn, _) = time_best(reps, primary);
    let (s1, _) = one.install(|| time_best(reps, shadow));
    let (sn, _) = time_best(reps, shadow);
    let (r1, _) = one.install(|| time_best(reps, incoherent));
    let (rn, _) = time_best(reps, incoherent);
    let m = |n: usize, t: f64| n as f64 / t / 1e6;
    Ok(RayBench {
        triangles: world.accel.triangle_count(),
        instances: world.accel.instances.len(),
        build_s,
        primary_1t: m(rays.len(), p1),
        primary_nt: m(rays.len(), pn),
        shadow_1t: m(shadows.len(), s1),
        shadow_nt: m(shadows.len(), sn),
        random_1t: m(random.len(), r1),
        random_nt: m(random.len(), rn),
    })
}
