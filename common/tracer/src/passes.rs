//! Render passes (AOVs) beside the beauty image: the albedo, shading normal and depth of
//! what each camera sample sees, as Open Image Denoise and a compositor expect them, and
//! the samples per pixel.
//!
//! The passes are traced on their own, after the beauty: a render without them runs
//! exactly as before (the same bytes, the same instructions), and one with them makes
//! the same camera rays (`render::camera_sample`, the same shutter times and lens
//! points), so that they line up with the beauty pixel for pixel. A pass follows a ray
//! through perfectly specular surfaces (mirrors, conductors and glass without roughness
//! or a diffuse part) to the first surface that is not, as OIDN asks of its auxiliary
//! images: albedo is that surface's diffuse reflectance (its textures applied) tinted by
//! the mirrors on the way, and normal its shading normal in world space, facing the ray.
//! Depth is the camera distance of the first hit, in the scene file's units.
//! Albedo and normal need few samples to converge, so each pixel's passes take at most
//! the first `PASS_SAMPLES` of its samples: a pass costs at most one sample pass's
//! camera rays, whatever the beauty's count.

use glam::Vec3A;
use rayon::prelude::*;
use std::ops::Range;

use crate::brdf::{fresnel_dielectric, reflect};
use crate::geometry::offset::spawn_origin;
use crate::image::ExrChannel;
use crate::render::{camera_sample, pixel_key, Rect, PASS_SAMPLES};
use crate::scene::desc::MaterialKind;
use crate::world::World;

/// A render pass besides the beauty.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Pass {
    Albedo,
    Normal,
    Depth,
    Spp,
}

impl Pass {
    pub const ALL: [Pass; 4] = [Pass::Albedo, Pass::Normal, Pass::Depth, Pass::Spp];

    pub fn name(self) -> &'static str {
        match self {
            Pass::Albedo => "albedo",
            Pass::Normal => "normal",
            Pass::Depth => "depth",
            Pass::Spp => "spp",
        }
    }

    /// Its channels in the EXR, Nuke's and OpenEXR's `layer.channel` convention.
    pub fn channels(self) -> &'static [&'static str] {
        match self {
            Pass::Albedo => &["albedo.R", "albedo.G", "albedo.B"],
            Pass::Normal => &["normal.X", "normal.Y", "normal.Z"],
            Pass::Depth => &["depth.Z"],
            Pass::Spp => &["spp.V"],
        }
    }
}

/// A comma-separated list of passes (`albedo,normal,depth,spp`), each at most once,
/// in the order `Pass::ALL` gives them whatever the order written.
pub fn parse_passes(list: &str) -> Result<Vec<Pass>, String> {
    let mut out = Vec::new();
    for word in list.split(',').map(str::trim) {
        let Some(p) = Pass::ALL.into_iter().find(|p| p.name() == word) else {
            let names: Vec<&str> = Pass::ALL.iter().map(|p| p.name()).collect();
            return Err(format!("`{word}` is not a pass; the passes are {}", names.join(", ")));
        };
        if out.contains(&p) {
            return Err(format!("the pass `{word}` is named twice"));
        }
        out.push(p);
    }
    out.sort();
    Ok(out)
}

/// Depth where no sample of a pixel hit anything: Blender's value for the background.
pub const NO_HIT_DEPTH: f32 = 1e10;

/// Specular surfaces followed at most this many times along one ray.
const MAX_SPECULAR: u32 = 8;

/// Floats per pixel of `render_aux_rect`: albedo (3), normal (3), depth, hits.
pub const AUX_FLOATS: usize = 8;

/// What one camera ray sees, for the passes.
struct AuxSample {
    albedo: Vec3A,
    normal: Vec3A,
    /// Distance to the first hit along the unit ray, in world units.
    depth: Option<f32>,
}

/// Follows the ray through perfectly specular surfaces to the first that is not.
fn aux_sample(w: &World, mut o: Vec3A, mut d: Vec3A, time: f32) -> AuxSample {
    let mut tint = Vec3A::ONE;
    let mut depth = None;
    let clamp01 = |c: Vec3A| c.clamp(Vec3A::ZERO, Vec3A::ONE);
    for bounce in 0..=MAX_SPECULAR {
        let Some(hit) = w.accel.hit_at_depth(o, d, bounce, time) else {
            // The environment or background's colour, as OIDN takes for escaped rays.
            let seen = w.env.as_ref().map_or(w.background, |e| e.radiance(d));
            return AuxSample { albedo: tint * clamp01(seen), normal: Vec3A::ZERO, depth };
        };
        depth.get_or_insert(hit.t);
        let sp = w.accel.surface(&hit);
        let front = d.dot(sp.ng) < 0.0;
        let mut slot = None;
        let (m, ns) = match w.seen(&hit, &sp, &mut slot) {
            Ok(seen) => seen,
            // A `replace_all` texture: its colour is what is seen.
            Err(radiance) => {
                let ns = if front { sp.ns } else { -sp.ns };
                return AuxSample { albedo: tint * clamp01(radiance), normal: ns, depth };
            }
        };
        let (ng, ns) = if front { (sp.ng, ns) } else { (-sp.ng, -ns) };
        if front && m.emission != Vec3A::ZERO {
            // A light: its colour at full strength.
            let c = m.emission / m.emission.max_element().max(f32::MIN_POSITIVE);
            return AuxSample { albedo: tint * clamp01(c), normal: ns, depth };
        }
        let specular = m.kind != MaterialKind::Plain && m.roughness <= 0.0 && m.diffuse == Vec3A::ZERO;
        if !specular || bounce == MAX_SPECULAR {
            let albedo = if m.diffuse != Vec3A::ZERO { m.diffuse } else { m.specular };
            return AuxSample { albedo: tint * clamp01(albedo), normal: ns, depth };
        }
        let eps = w.shadow_epsilon;
        match m.kind {
            MaterialKind::Dielectric => {
                // Through the glass where light can pass (OIDN follows transmission),
                // reflected where it cannot.
                let (n1, n2) = if front { (1.0, m.eta) } else { (m.eta, 1.0) };
                let cos_i = (-d).dot(ns).clamp(0.0, 1.0);
                match fresnel_dielectric(cos_i, n1, n2) {
                    Some((_, cos_t)) => {
                        let ratio = n1 / n2;
                        d = (d * ratio + ns * (ratio * cos_i - cos_t)).normalize();
                        o = spawn_origin(sp.p, -ng, eps);
                    }
                    None => {
                        d = reflect(d, ns).normalize();
                        o = spawn_origin(sp.p, ng, eps);
                    }
                }
            }
            _ => {
                tint *= clamp01(m.mirror);
                d = reflect(d, ns).normalize();
                o = spawn_origin(sp.p, ng, eps);
            }
        }
    }
    unreachable!("the loop returns by its last bounce")
}

/// The passes' sums over the samples `samples` ∩ [0, `PASS_SAMPLES`) of each pixel of
/// `rect` (an image of `count` samples a pixel): `AUX_FLOATS` floats a pixel, row-major:
/// albedo and normal summed over the samples, depth (in file units) over those that
/// hit, and how many hit (`AuxImage::channels` makes them means). Deterministic: a pixel's sums depend on
/// the scene, camera, pixel and sample indices only.
pub fn render_aux_rect(world: &World, camera: usize, rect: Rect, samples: Range<u32>, count: u32) -> Vec<f32> {
    let samples = samples.start.min(PASS_SAMPLES)..samples.end.min(PASS_SAMPLES);
    let mut out = vec![0.0f32; rect.area() * AUX_FLOATS];
    out.par_chunks_mut(rect.width as usize * AUX_FLOATS).enumerate().for_each(|(row, line)| {
        let y = rect.y + row as u32;
        for (col, px) in line.chunks_exact_mut(AUX_FLOATS).enumerate() {
            let x = rect.x + col as u32;
            let (key, hash) = pixel_key(world, camera, x, y);
            let mut sum = [0.0f64; AUX_FLOATS];
            // Depth in the scene file's units (the frame's scale is a power of two: exact).
            let per_unit = 1.0 / world.frame.scale as f64;
            for s in samples.clone() {
                let c = camera_sample(world, camera, key, hash, x, y, s, count);
                let a = aux_sample(world, c.o, c.d, c.time);
                for k in 0..3 {
                    sum[k] += a.albedo[k] as f64;
                    sum[3 + k] += a.normal[k] as f64;
                }
                if let Some(t) = a.depth {
                    sum[6] += t as f64 * per_unit;
                    sum[7] += 1.0;
                }
            }
            for (o, s) in px.iter_mut().zip(sum) {
                *o = s as f32;
            }
        }
    });
    out
}

/// The samples a pixel's passes are over, in an image of `count` samples a pixel.
pub fn aux_samples(count: u32) -> u32 {
    count.clamp(1, PASS_SAMPLES)
}

/// The passes of a whole image, from `render_aux_rect`'s sums.
pub struct AuxImage {
    pub width: u32,
    pub height: u32,
    /// `AUX_FLOATS` a pixel.
    pub sums: Vec<f32>,
    /// Samples each pixel's sums are over.
    pub aux_samples: u32,
}

impl AuxImage {
    /// Renders the passes of camera `camera`'s whole image of `count` samples a pixel.
    pub fn render(world: &World, camera: usize, count: u32) -> AuxImage {
        let cam = &world.cameras[camera];
        let rect = Rect { x: 0, y: 0, width: cam.width, height: cam.height };
        let n = aux_samples(count);
        AuxImage {
            width: cam.width,
            height: cam.height,
            sums: render_aux_rect(world, camera, rect, 0..n, count),
            aux_samples: n,
        }
    }

    /// The mean albedo (`offset` 0) or normal (3) of each pixel, three f32 a pixel,
    /// row-major: the denoiser's auxiliary images.
    fn triples(&self, offset: usize) -> Vec<f32> {
        let inv = 1.0 / self.aux_samples.max(1) as f32;
        self.sums.chunks_exact(AUX_FLOATS).flat_map(|px| [0, 1, 2].map(|k| px[offset + k] * inv)).collect()
    }

    pub fn albedo(&self) -> Vec<f32> {
        self.triples(0)
    }

    pub fn normal(&self) -> Vec<f32> {
        self.triples(3)
    }

    /// The EXR channels of `passes`, one value a pixel each: albedo and normal the means
    /// over the pixel's samples, depth the mean over those that hit (`NO_HIT_DEPTH`
    /// where none did), and spp `spp` of each pixel (row-major).
    pub fn channels(&self, passes: &[Pass], spp: &dyn Fn(usize) -> f32) -> Vec<ExrChannel> {
        let n = (self.width * self.height) as usize;
        let inv = 1.0 / self.aux_samples.max(1) as f32;
        let px = |i: usize| &self.sums[i * AUX_FLOATS..(i + 1) * AUX_FLOATS];
        let mut out = Vec::new();
        for &p in passes {
            let names = p.channels();
            for (k, name) in names.iter().enumerate() {
                let values: Vec<f32> = (0..n)
                    .map(|i| {
                        let s = px(i);
                        match p {
                            Pass::Albedo => s[k] * inv,
                            Pass::Normal => s[3 + k] * inv,
                            Pass::Depth if s[7] > 0.0 => s[6] / s[7],
                            Pass::Depth => NO_HIT_DEPTH,
                            Pass::Spp => spp(i),
                        }
                    })
                    .collect();
                out.push(ExrChannel { name: name.to_string(), values });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::parse::parse_scene;
    use std::path::Path;

    /// The passes of a one-pixel, one-sample image of a unit sphere 3 units in front
    /// of the camera, made of `material`, against `background`.
    fn centre(material: &str, background: &str) -> Vec<(String, f32)> {
        let text = format!(
            r#"<Scene><BackgroundColor>{background}</BackgroundColor>
            <Cameras><Camera id="1"><Position>0 0 3</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
            <NearPlane>-0.01 0.01 -0.01 0.01</NearPlane><NearDistance>1</NearDistance>
            <ImageResolution>1 1</ImageResolution><NumSamples>1</NumSamples><ImageName>p.exr</ImageName></Camera></Cameras>
            <Materials>{material}</Materials>
            <VertexData>0 0 0</VertexData>
            <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects>
            </Scene>"#
        );
        let desc = parse_scene(Path::new("p.xml"), &text).unwrap();
        let world = World::build(&desc).unwrap();
        let aux = AuxImage::render(&world, 0, 1);
        aux.channels(&Pass::ALL, &|_| 1.0).into_iter().map(|c| (c.name, c.values[0])).collect()
    }

    fn value(passes: &[(String, f32)], name: &str) -> f32 {
        passes.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no {name} in {passes:?}")).1
    }

    #[test]
    fn a_diffuse_sphere_gives_its_reflectance_its_normal_and_its_distance() {
        let p =
            centre(r#"<Material id="1"><DiffuseReflectance>0.25 0.5 0.75</DiffuseReflectance></Material>"#, "0 0 0");
        for (name, want) in
            [("albedo.R", 0.25), ("albedo.G", 0.5), ("albedo.B", 0.75), ("normal.Z", 1.0), ("depth.Z", 2.0)]
        {
            assert!((value(&p, name) - want).abs() < 1e-4, "{name}: {p:?}");
        }
        assert!(value(&p, "normal.X").abs() < 1e-4 && value(&p, "normal.Y").abs() < 1e-4, "{p:?}");
        assert_eq!(value(&p, "spp.V"), 1.0);
    }

    /// A perfect mirror is seen through: the albedo is what it reflects (the
    /// background), tinted by it; depth stays the mirror's own distance.
    #[test]
    fn a_mirror_is_followed_to_what_it_reflects() {
        let mirror = r#"<Material id="1" type="mirror"><DiffuseReflectance>0 0 0</DiffuseReflectance>
            <MirrorReflectance>0.5 0.5 0.5</MirrorReflectance></Material>"#;
        let p = centre(mirror, "0.2 0.4 0.6");
        for (name, want) in
            [("albedo.R", 0.1), ("albedo.G", 0.2), ("albedo.B", 0.3), ("depth.Z", 2.0), ("normal.Z", 0.0)]
        {
            assert!((value(&p, name) - want).abs() < 1e-4, "{name}: {p:?}");
        }
    }

    /// A pixel that sees nothing has Blender's background depth, not infinity.
    #[test]
    fn a_miss_has_the_background_depth() {
        let p = centre(r#"<Material id="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material>"#, "0 0 0");
        assert!(value(&p, "depth.Z") < NO_HIT_DEPTH);
        let text = r#"<Scene><Cameras><Camera id="1"><Position>0 0 3</Position><Gaze>0 0 1</Gaze><Up>0 1 0</Up>
            <NearPlane>-0.01 0.01 -0.01 0.01</NearPlane><NearDistance>1</NearDistance>
            <ImageResolution>1 1</ImageResolution><NumSamples>1</NumSamples><ImageName>p.exr</ImageName></Camera></Cameras>
            <Materials><Material id="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material></Materials>
            <VertexData>0 0 0</VertexData>
            <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#;
        let world = World::build(&parse_scene(Path::new("p.xml"), text).unwrap()).unwrap();
        let c = AuxImage::render(&world, 0, 1).channels(&[Pass::Depth], &|_| 1.0);
        assert_eq!(c[0].values, [NO_HIT_DEPTH], "looking away from the sphere");
    }

    #[test]
    fn pass_lists_are_read_in_a_fixed_order_and_refuse_strangers_and_repeats() {
        assert_eq!(parse_passes("spp, albedo,depth").unwrap(), [Pass::Albedo, Pass::Depth, Pass::Spp]);
        assert_eq!(parse_passes("normal").unwrap(), [Pass::Normal]);
        assert!(parse_passes("albedo,shadow").unwrap_err().contains("`shadow` is not a pass"));
        assert!(parse_passes("depth,depth").unwrap_err().contains("named twice"));
        assert!(parse_passes("").is_err());
    }
}
