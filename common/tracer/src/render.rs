//! The rendering API: any rectangle of a camera's image, for any range of sample
//! indices, into an f32 RGB buffer of per-pixel sample sums. Passes of samples have fixed
//! boundaries (a function of the sample count alone), and the final pixel is the sum of
//! its pass sums in pass order divided by the count, so that a whole-image render and a
//! farm's tiles round identically.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::image::HdrImage;
use crate::path::PathTracer;
use crate::sampling::{pixel_offset, SampleRng};
use crate::scene::desc::{Renderer, MAX_RAY_TREE};
use crate::whitted::Whitted;
use crate::world::World;

/// Samples per pass: the unit of work in sample space.
pub const PASS_SAMPLES: u32 = 64;

pub use tessera_proto::Rect;

/// The fixed sample passes of a pixel with `num_samples` samples.
pub fn sample_passes(num_samples: u32) -> Vec<Range<u32>> {
    let n = num_samples.max(1);
    (0..n.div_ceil(PASS_SAMPLES)).map(|p| p * PASS_SAMPLES..((p + 1) * PASS_SAMPLES).min(n)).collect()
}

#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct RenderStats {
    pub rays: u64,
}

/// A camera sample: its ray and its shutter time (drawn first, then the lens point).
pub(crate) struct CameraSample {
    pub o: glam::Vec3A,
    pub d: glam::Vec3A,
    pub time: f32,
}

/// Sample `s` of `n` of pixel (x, y): the camera ray `render_pixel` makes, for the
/// passes (`passes`), so that they see the beauty's rays. `key` and `hash` are the
/// pixel's (`pixel_key`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn camera_sample(
    world: &World,
    camera: usize,
    key: u32,
    hash: u64,
    x: u32,
    y: u32,
    s: u32,
    n: u32,
) -> CameraSample {
    let cam = &world.cameras[camera];
    let (dx, dy) = pixel_offset(hash, s, n);
    let mut rng = SampleRng::new(key, x, y, s);
    let time = if world.has_motion { rng.next_f32() } else { 0.0 };
    let (o, d) = if cam.has_lens() {
        let (a, b) = (rng.next_f32(), rng.next_f32());
        cam.lens_ray(x as f32 + dx, y as f32 + dy, a, b)
    } else {
        cam.ray(x as f32 + dx, y as f32 + dy)
    };
    CameraSample { o, d, time }
}

/// The sample key and hash of a pixel of `camera`: its seed picks another, independent
/// sample set; 0 (the default) keeps camera ids.
#[inline(always)]
pub(crate) fn pixel_key(world: &World, camera: usize, x: u32, y: u32) -> (u32, u64) {
    let key = camera as u32 ^ world.cameras[camera].seed.wrapping_mul(0x9e37_79b9);
    (key, SampleRng::pixel_hash(key, x, y))
}

/// One pixel's radiance summed over `samples`, accumulated in f64 so that long passes
/// do not drift.
/// `count` is the pixel's sample count as the image has it (one sample is the pixel's
/// centre; more are laid out by `pixel_offset`).
pub fn render_pixel(tracer: &mut Whitted, camera: usize, x: u32, y: u32, samples: Range<u32>, count: u32) -> [f32; 3] {
    let cam = &tracer.world.cameras[camera];
    let n = count;
    // The seed picks another, independent sample set; 0 (the default) keeps camera ids.
    let key = camera as u32 ^ cam.seed.wrapping_mul(0x9e37_79b9);
    let hash = SampleRng::pixel_hash(key, x, y);
    let mut sum = [0.0f64; 3];
    // A background image is the pixel's own: an image of the output's size maps texel
    // for pixel, as the course's references show (per-sample positions would blur it).
    tracer.screen = glam::Vec2::new(x as f32 / cam.width as f32, y as f32 / cam.height as f32);
    for s in samples {
        // As `camera_sample` makes it, written out here: calling it cost a Whitted scene
        // 1.15% more instructions, against 0.6% (callgrind, showcase at half size).
        let (dx, dy) = pixel_offset(hash, s, n);
        let mut rng = SampleRng::new(key, x, y, s);
        tracer.time = if tracer.world.has_motion { rng.next_f32() } else { 0.0 };
        let (o, d) = if cam.has_lens() {
            let (a, b) = (rng.next_f32(), rng.next_f32());
            cam.lens_ray(x as f32 + dx, y as f32 + dy, a, b)
        } else {
            cam.ray(x as f32 + dx, y as f32 + dy)
        };
        let c = match cam.renderer {
            Renderer::Whitted => {
                tracer.budget = MAX_RAY_TREE;
                tracer.trace(o, d, 0, None, &mut rng)
            }
            Renderer::Path(params) => {
                let mut path = PathTracer::new(tracer.world, params);
                path.time = tracer.time;
                path.screen = tracer.screen;
                let c = path.trace(o, d, &mut rng);
                tracer.rays += path.rays;
                c
            }
        };
        sum[0] += c.x as f64;
        sum[1] += c.y as f64;
        sum[2] += c.z as f64;
    }
    sum.map(|v| v as f32)
}

/// Renders `rect` of camera `camera` for sample indices `samples` into RGB sample sums,
/// row-major within the rectangle. Parallel over pixels; no locks.
pub fn render_rect(world: &World, camera: usize, rect: Rect, samples: Range<u32>) -> (Vec<f32>, RenderStats) {
    let mut out = vec![0.0f32; rect.area() * 3];
    let stats = render_rect_into(world, camera, rect, samples, &mut out);
    (out, stats)
}

/// `render_rect` for each pass of `pass_len` samples in `samples` (from its start; the
/// last may be shorter), the passes' sums one after another, for an image of `count`
/// samples per pixel: what a farm tile of an image rendered to a target error returns.
/// `pass_len` 0 is one pass. Each pixel renders all its passes in turn (the same sums as
/// a `render_rect` per pass), so the threads meet once per tile rather than once per
/// pass. Also returns each pixel's rays (row-major), which an adaptive image's
/// allocation weighs its tiles by.
///
/// `stop` is looked at before each pixel: once it is set the remaining pixels are
/// skipped and the answer is `None` (a farm tile whose job was cancelled, or that was
/// taken back, is abandoned within a pixel's time rather than finished). Unset, the
/// answer is the same bits as ever.
pub fn render_passes(
    world: &World,
    camera: usize,
    rect: Rect,
    samples: Range<u32>,
    pass_len: u32,
    count: u32,
    stop: &AtomicBool,
) -> Option<(Vec<f32>, Vec<u64>)> {
    let step = if pass_len == 0 { samples.len().max(1) as u32 } else { pass_len };
    let passes: Vec<Range<u32>> =
        (samples.start..samples.end).step_by(step as usize).map(|s0| s0..(s0 + step).min(samples.end)).collect();
    let w = rect.width as usize;
    // Pixel-major while rendering, then laid out pass by pass.
    let mut by_pixel = vec![0.0f32; rect.area() * 3 * passes.len()];
    let mut rays = vec![0u64; rect.area()];
    by_pixel
        .par_chunks_mut(3 * passes.len())
        .zip(rays.par_iter_mut())
        .enumerate()
        .with_max_len(leaf_len(rect.area()))
        .for_each(|(i, (px, rays))| {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let mut tracer = Whitted::new(world);
            let (x, y) = (rect.x + (i % w) as u32, rect.y + (i / w) as u32);
            for (k, pass) in passes.iter().enumerate() {
                px[k * 3..k * 3 + 3].copy_from_slice(&render_pixel(&mut tracer, camera, x, y, pass.clone(), count));
            }
            *rays = tracer.rays;
        });
    if stop.load(Ordering::Relaxed) {
        return None;
    }
    let mut out = vec![0.0f32; by_pixel.len()];
    let area = rect.area();
    for (i, px) in by_pixel.chunks_exact(3 * passes.len()).enumerate() {
        for k in 0..passes.len() {
            out[(k * area + i) * 3..][..3].copy_from_slice(&px[k * 3..k * 3 + 3]);
        }
    }
    Some((out, rays))
}

/// The most pixels one rayon job renders of a rectangle of `pixels`. Rayon cuts a loop
/// into about two leaves per thread and cuts further only the ones another thread
/// steals, and a leaf once started runs to its end: so the last leaf of a farm tile (or
/// of a band) could hold a quarter of it, and with uneven pixels one core idled while
/// the other finished it, 5–10% of a farm's time. With 64 leaves per thread the wait is
/// a small part of a thread's share, and a leaf is still long enough that cutting costs
/// nothing beside it (whole-process times of 1-sample scenes did not move).
fn leaf_len(pixels: usize) -> usize {
    pixels.div_ceil(rayon::current_num_threads() * 64).max(1)
}

/// `render_rect` into `out` (`rect.area() * 3` values).
pub fn render_rect_into(world: &World, camera: usize, rect: Rect, samples: Range<u32>, out: &mut [f32]) -> RenderStats {
    render_rect_counted(world, camera, rect, samples, world.cameras[camera].num_samples, out)
}

/// `render_rect_into` for an image of `count` samples per pixel whatever the camera
/// says (a farm tile of an image rendered to a target error, whose cap is the count).
pub fn render_rect_counted(
    world: &World,
    camera: usize,
    rect: Rect,
    samples: Range<u32>,
    count: u32,
    out: &mut [f32],
) -> RenderStats {
    assert_eq!(out.len(), rect.area() * 3, "the buffer does not fit the rectangle");
    // Parallel over pixels, not rows: a farm's tile is a few dozen rows, and a thread
    // left alone with the last row of each would idle a tenth of the time.
    let w = rect.width as usize;
    let rays: u64 = out
        .par_chunks_mut(3)
        .enumerate()
        .with_max_len(leaf_len(rect.area()))
        .map(|(i, px)| {
            let mut tracer = Whitted::new(world);
            let (col, row) = ((i % w) as u32, (i / w) as u32);
            px.copy_from_slice(&render_pixel(&mut tracer, camera, rect.x + col, rect.y + row, samples.clone(), count));
            tracer.rays
        })
        .sum();
    RenderStats { rays }
}

/// Sums tiles of sample sums into a whole image. Every pixel must receive its passes in
/// pass order (tiles of one pass in any order): then the f64 sum, and so the final f32,
/// is the same bit for bit however the image was cut into tiles.
#[derive(Debug, Clone)]
pub struct ImageAccumulator {
    pub width: u32,
    pub height: u32,
    sums: Vec<f64>,
    /// Samples received per pixel (for previews of incomplete images).
    samples: Vec<u32>,
}

impl ImageAccumulator {
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        ImageAccumulator { width, height, sums: vec![0.0; n * 3], samples: vec![0; n] }
    }

    /// Adds a tile's sample sums for `sample_count` samples per pixel.
    pub fn add(&mut self, rect: Rect, pixels: &[f32], sample_count: u32) {
        for row in 0..rect.height {
            let y = (rect.y + row) as usize;
            for col in 0..rect.width {
                let i = y * self.width as usize + (rect.x + col) as usize;
                let j = (row * rect.width + col) as usize * 3;
                for c in 0..3 {
                    self.sums[i * 3 + c] += pixels[j + c] as f64;
                }
                self.samples[i] += sample_count;
            }
        }
    }

    /// The final image of a pixel count of `num_samples` each.
    pub fn finish(&self, num_samples: u32) -> HdrImage {
        let n = num_samples.max(1) as f64;
        HdrImage { width: self.width, height: self.height, data: self.sums.iter().map(|&v| (v / n) as f32).collect() }
    }

    /// The image so far: each pixel divided by the samples it has received.
    pub fn preview(&self) -> HdrImage {
        let data = self
            .sums
            .chunks_exact(3)
            .zip(&self.samples)
            .flat_map(|(c, &s)| {
                let n = s.max(1) as f64;
                [(c[0] / n) as f32, (c[1] / n) as f32, (c[2] / n) as f32]
            })
            .collect();
        HdrImage { width: self.width, height: self.height, data }
    }
}

/// Renders a camera's whole image, pass by pass, as the farm assembles it.
pub fn render_image(world: &World, camera: usize, mut progress: impl FnMut(usize, usize)) -> (HdrImage, RenderStats) {
    let cam = &world.cameras[camera];
    let passes = sample_passes(cam.num_samples);
    let mut stats = RenderStats::default();
    // Bands of rows keep the progress bar moving on large single-pass images; about 16
    // of them, because threads wait for each other at the end of every band.
    let band = cam.height.div_ceil(16).max(16);
    let total = passes.len() * cam.height.div_ceil(band) as usize;
    let mut done = 0;
    let bands = || {
        (0..cam.height).step_by(band as usize).map(|y0| Rect {
            x: 0,
            y: y0,
            width: cam.width,
            height: band.min(cam.height - y0),
        })
    };
    let n = cam.num_samples.max(1) as f64;
    if let [pass] = passes.as_slice() {
        // One pass (up to 64 samples): rendered in place. The values are those
        // `ImageAccumulator` would give (0 + x, then x / n in f64), without its f64 copy
        // of the image.
        let mut data = vec![0.0f32; cam.width as usize * cam.height as usize * 3];
        for r in bands() {
            let start = r.y as usize * cam.width as usize * 3;
            stats.rays += render_rect_into(world, camera, r, pass.clone(), &mut data[start..start + r.area() * 3]).rays;
            done += 1;
            progress(done, total);
        }
        if n != 1.0 {
            data.iter_mut().for_each(|v| *v = (*v as f64 / n) as f32);
        }
        return (HdrImage { width: cam.width, height: cam.height, data }, stats);
    }
    let mut acc = ImageAccumulator::new(cam.width, cam.height);
    let mut buf = vec![0.0f32; cam.width as usize * band as usize * 3];
    for pass in &passes {
        for r in bands() {
            let px = &mut buf[..r.area() * 3];
            stats.rays += render_rect_into(world, camera, r, pass.clone(), px).rays;
            acc.add(r, px, pass.len() as u32);
            done += 1;
            progress(done, total);
        }
    }
    (acc.finish(cam.num_samples), stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_cover_the_samples_in_order() {
        assert_eq!(sample_passes(1), vec![0..1]);
        assert_eq!(sample_passes(100), vec![0..64, 64..100]);
        let p = sample_passes(1600);
        assert_eq!(p.len(), 25);
        assert_eq!(p.last().unwrap().end, 1600);
    }
}

#[cfg(test)]
mod ray_tree_tests {
    use super::*;
    use crate::scene::desc::MAX_RAY_TREE;
    use crate::scene::parse::parse_scene;
    use crate::World;

    /// Glass spheres inside a mirror sphere seen from within: every ray splits at the
    /// glass and comes back from the mirror, for ever.
    fn hall_of_glass(depth: u32) -> String {
        // Vertex 1 is the mirror's centre, 2 to 7 the glass spheres'.
        let glass: String = (2..8)
            .map(|k| format!("<Sphere><Material>2</Material><Center>{k}</Center><Radius>0.4</Radius></Sphere>"))
            .collect();
        let vertices = "0 0 -2\n1.2 0.3 -1.5\n-1.2 -0.3 -1.5\n0 1.2 -1\n0 -1.2 -2.5\n0.5 0.5 2";
        format!(
            r#"<Scene><MaxRecursionDepth>{depth}</MaxRecursionDepth>
            <Cameras><Camera id="1"><Position>0 0 0</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
              <NearPlane>-0.1 0.1 -0.1 0.1</NearPlane><NearDistance>0.1</NearDistance>
              <ImageResolution>1 1</ImageResolution><ImageName>o.png</ImageName></Camera></Cameras>
            <Lights><AmbientLight>10 10 10</AmbientLight>
              <PointLight id="1"><Position>0 0.5 0</Position><Intensity>100 100 100</Intensity></PointLight></Lights>
            <Materials>
              <Material id="1" type="mirror"><AmbientReflectance>0.1 0.1 0.1</AmbientReflectance>
                <DiffuseReflectance>0.1 0.1 0.1</DiffuseReflectance><MirrorReflectance>0.9 0.9 0.9</MirrorReflectance></Material>
              <Material id="2" type="dielectric"><AmbientReflectance>0 0 0</AmbientReflectance>
                <DiffuseReflectance>0 0 0</DiffuseReflectance><RefractionIndex>1.5</RefractionIndex>
                <AbsorptionCoefficient>0 0 0</AbsorptionCoefficient></Material></Materials>
            <VertexData>0 0 0
            {vertices}</VertexData>
            <Objects><Sphere><Material>1</Material><Center>1</Center><Radius>5</Radius></Sphere>{glass}</Objects></Scene>"#
        )
    }

    #[test]
    fn a_whitted_samples_ray_tree_is_bounded_and_said_so() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("hall.xml");
        for (depth, warned) in [(11, false), (12, true), (64, true)] {
            let desc = parse_scene(&file, &hall_of_glass(depth)).unwrap();
            let said = desc.warnings.iter().any(|w| w.element == "MaxRecursionDepth" && w.message.contains("4096"));
            assert_eq!(said, warned, "depth {depth}: {:?}", desc.warnings);
            let world = World::build(&desc).unwrap();
            let (px, stats) = render_rect(&world, 0, Rect { x: 0, y: 0, width: 1, height: 1 }, 0..1);
            assert!(px.iter().all(|v| v.is_finite()));
            // Each traced ray adds at most one shadow ray (one light); the siblings
            // pending when the budget runs out add at most one ray per level.
            let bound = 2 * (u64::from(MAX_RAY_TREE) + u64::from(depth));
            assert!(stats.rays <= bound, "depth {depth}: {} rays for one sample", stats.rays);
            if depth == 64 {
                assert!(stats.rays > u64::from(MAX_RAY_TREE), "the tree did not reach its bound: {}", stats.rays);
                // The same sample twice is the same pixel, bit for bit.
                let (again, _) = render_rect(&world, 0, Rect { x: 0, y: 0, width: 1, height: 1 }, 0..1);
                assert_eq!(
                    px.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    again.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                );
            }
        }
    }
}

#[cfg(test)]
mod determinism_tests {
    use super::*;
    use crate::{load_scene, World};

    fn showcase() -> World {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/demo/showcase.xml");
        World::build(&load_scene(&p).unwrap()).unwrap()
    }

    #[test]
    fn whole_image_equals_odd_tiles_bit_for_bit() {
        let world = showcase();
        for cam in 0..world.cameras.len() {
            let (whole, _) = render_image(&world, cam, |_, _| {});
            let c = &world.cameras[cam];
            let mut acc = ImageAccumulator::new(c.width, c.height);
            for pass in sample_passes(c.num_samples) {
                // Odd tile sizes, visited in a scrambled order.
                let (tw, th) = (37u32, 23u32);
                let mut rects = Vec::new();
                for y in (0..c.height).step_by(th as usize) {
                    for x in (0..c.width).step_by(tw as usize) {
                        rects.push(Rect { x, y, width: tw.min(c.width - x), height: th.min(c.height - y) });
                    }
                }
                rects.reverse();
                for r in rects {
                    let (px, _) = render_rect(&world, cam, r, pass.clone());
                    acc.add(r, &px, pass.len() as u32);
                }
            }
            let tiled = acc.finish(c.num_samples);
            let same = whole.data.iter().zip(&tiled.data).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "camera {cam}: tiled render differs from the whole image");
        }
    }

    #[test]
    fn passes_rendered_together_are_each_pass_rendered_alone() {
        let world = showcase();
        let r = Rect { x: 90, y: 40, width: 7, height: 5 };
        let (all, rays) = render_passes(&world, 0, r, 4..15, 4, 64, &AtomicBool::new(false)).unwrap();
        assert!(render_passes(&world, 0, r, 4..15, 4, 64, &AtomicBool::new(true)).is_none(), "a stopped tile");
        let (mut alone, mut alone_rays) = (Vec::new(), 0);
        for pass in [4..8, 8..12, 12..15] {
            let mut px = vec![0.0; r.area() * 3];
            alone_rays += render_rect_counted(&world, 0, r, pass, 64, &mut px).rays;
            alone.extend(px);
        }
        assert!(all.iter().zip(&alone).all(|(a, b)| a.to_bits() == b.to_bits()) && all.len() == alone.len());
        // The rays too, which an adaptive image's allocation weighs by: the farm's count
        // is the one process's.
        assert_eq!(rays.iter().sum::<u64>(), alone_rays);
    }

    #[test]
    fn sample_ranges_split_in_two_sum_to_the_whole() {
        let world = showcase();
        let r = Rect { x: 100, y: 50, width: 8, height: 4 };
        let (whole, _) = render_rect(&world, 0, r, 0..4);
        let (a, _) = render_rect(&world, 0, r, 0..2);
        let (b, _) = render_rect(&world, 0, r, 2..4);
        for i in 0..whole.len() {
            assert!((whole[i] - (a[i] + b[i])).abs() <= 1e-4 * whole[i].abs().max(1.0), "{i}");
        }
    }

    #[test]
    fn thread_count_does_not_change_pixels() {
        let world = showcase();
        let r = Rect { x: 0, y: 0, width: 64, height: 32 };
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| render_rect(&world, 0, r, 0..4).0);
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
            .install(|| render_rect(&world, 0, r, 0..4).0);
        assert_eq!(one, two);
    }
}
