//! Lights as the integrator samples them: point, directional and spot lights, the
//! course's parallelogram area lights, and object lights (`LightMesh`, `LightSphere`).
//! Each gives, for a shading point, a direction towards it, how far a shadow ray must
//! go, and the irradiance that one sample brings (before the cosine): radiance over the
//! sample's pdf in solid angle.

use std::f32::consts::PI;
use std::sync::Arc;

use glam::{Affine3A, Vec3A};

use crate::sampling::{basis, SampleRng};
use crate::scene::desc::LightDesc;

#[derive(Debug, Clone)]
pub enum Light {
    Point {
        position: Vec3A,
        intensity: Vec3A,
    },
    Directional {
        to_light: Vec3A,
        radiance: Vec3A,
    },
    Spot {
        position: Vec3A,
        axis: Vec3A,
        intensity: Vec3A,
        cos_coverage: f32,
        cos_falloff: f32,
    },
    /// A parallelogram, sampled uniformly over its area, lit on both sides.
    Area {
        corner: Vec3A,
        edge1: Vec3A,
        edge2: Vec3A,
        normal: Vec3A,
        radiance: Vec3A,
        area: f32,
    },
    /// An emissive mesh in world space: a triangle picked by area, a point uniform on it.
    Mesh(Arc<TriangleLight>),
    /// An emissive sphere that stays round in the world: sampled by the cone of
    /// directions it subtends (uniform in solid angle).
    Sphere {
        center: Vec3A,
        radius: f32,
        radiance: Vec3A,
    },
    /// An emissive sphere under a non-uniform scale: lit by the course's rule (see
    /// `EllipsoidLight`).
    Ellipsoid(Arc<EllipsoidLight>),
}

/// The triangles of a `LightMesh`, placed in the world, with their areas' running sums.
#[derive(Debug)]
pub struct TriangleLight {
    triangles: Vec<[Vec3A; 3]>,
    /// `cdf[i]`: the area of triangles 0..=i; the last is the whole area.
    cdf: Vec<f32>,
    radiance: Vec3A,
}

impl TriangleLight {
    /// `None` when the triangles have no area (nothing to emit from).
    pub fn new(triangles: Vec<[Vec3A; 3]>, radiance: Vec3A) -> Option<TriangleLight> {
        let mut sum = 0.0f64;
        let cdf: Vec<f32> = triangles
            .iter()
            .map(|[a, b, c]| {
                sum += 0.5 * f64::from((*b - *a).cross(*c - *a).length());
                sum as f32
            })
            .collect();
        (sum > 0.0 && sum.is_finite()).then_some(TriangleLight { triangles, cdf, radiance })
    }

    pub fn area(&self) -> f32 {
        *self.cdf.last().expect("a light has triangles")
    }

    /// A point uniform over the mesh's area, and the geometric normal there (the side
    /// that emits, by the winding).
    fn sample(&self, rng: &mut SampleRng) -> (Vec3A, Vec3A) {
        let total = self.area();
        let pick = rng.next_f32() * total;
        let i = self.cdf.partition_point(|&c| c <= pick).min(self.triangles.len() - 1);
        let [a, b, c] = self.triangles[i];
        let su = rng.next_f32().sqrt();
        let v = rng.next_f32();
        let p = a * (1.0 - su) + b * (su * (1.0 - v)) + c * (su * v);
        (p, (b - a).cross(c - a).normalize_or_zero())
    }
}

/// A `LightSphere` under a placement that does not keep it round (an ellipsoid). The
/// course's images light with it as their renderer did: the unit sphere sampled by the
/// cone it subtends in its own space, and that cone's irradiance (L · 2π(1 − cos θmax))
/// taken as the world's. That is not the light of the ellipsoid the camera sees, which
/// would follow the placement's stretch; but it is the course's, and its image
/// (`2019/hw6/directLighting/cornellbox_jaroslav_glossy_area_ellipsoid`) is matched by
/// it to 0.6% over 8×8 blocks, where the stretched ellipsoid's light is 150% off.
#[derive(Debug)]
pub struct EllipsoidLight {
    to_world: Affine3A,
    from_world: Affine3A,
    radiance: Vec3A,
}

/// A shadow ray to a point on an emitter stops this far short of it (relative to the
/// distance), so that the emitter's own surface does not shadow it.
const SHORT_OF_EMITTER: f32 = 1.0 - 1e-4;

/// One sample of an emitter's area, seen from `origin`: `pdf_area` is the density of
/// `q` per unit area, `n` the emitting side's normal at `q`.
#[inline]
fn area_sample(origin: Vec3A, q: Vec3A, n: Vec3A, pdf_area: f32, radiance: Vec3A) -> Option<LightSample> {
    let to = q - origin;
    let d2 = to.length_squared();
    if !(d2 > 0.0 && pdf_area > 0.0) {
        return None;
    }
    let distance = d2.sqrt();
    let wi = to / distance;
    let cos_light = -n.dot(wi);
    if cos_light <= 0.0 {
        return None;
    }
    // The same as the solid-angle density d² p_A / cos: one division, as before.
    Some(LightSample {
        wi,
        distance: distance * SHORT_OF_EMITTER,
        irradiance: radiance * (cos_light / (d2 * pdf_area)),
        pdf: d2 * pdf_area / cos_light,
    })
}

impl EllipsoidLight {
    /// `to_world` takes the unit sphere to the ellipsoid.
    pub fn new(to_world: Affine3A, radiance: Vec3A) -> EllipsoidLight {
        EllipsoidLight { to_world, from_world: to_world.inverse(), radiance }
    }
}

/// What a light brings to a point.
#[derive(Debug, Clone, Copy)]
pub struct LightSample {
    /// Unit direction from the point towards the light.
    pub wi: Vec3A,
    /// How far a shadow ray from the shadow origin must be clear (∞ for directional).
    pub distance: f32,
    pub irradiance: Vec3A,
    /// The density in solid angle with which `wi` was drawn: ∞ for the lights that are
    /// one direction (point, spot, directional), which nothing else can sample.
    pub pdf: f32,
}

/// The spot's smooth edge: 1 inside the falloff half-angle, 0 outside the coverage
/// half-angle, and ((cos α − cos c) / (cos f − cos c))⁴ between. With falloff ≥ coverage
/// there is no smooth band and the cone is hard-edged (no division by zero).
#[inline]
pub fn spot_factor(cos_alpha: f32, cos_coverage: f32, cos_falloff: f32) -> f32 {
    if cos_alpha < cos_coverage {
        0.0
    } else if cos_alpha >= cos_falloff || cos_falloff <= cos_coverage {
        1.0
    } else {
        let s = (cos_alpha - cos_coverage) / (cos_falloff - cos_coverage);
        (s * s) * (s * s)
    }
}

impl Light {
    pub fn new(d: &LightDesc) -> Light {
        match *d {
            LightDesc::Point { position, intensity } => {
                Light::Point { position: position.into(), intensity: intensity.into() }
            }
            LightDesc::Directional { direction, radiance } => {
                Light::Directional { to_light: -Vec3A::from(direction).normalize(), radiance: radiance.into() }
            }
            LightDesc::Area { corner, edge1, edge2, radiance } => {
                let (e1, e2) = (Vec3A::from(edge1), Vec3A::from(edge2));
                let n = e1.cross(e2);
                Light::Area {
                    corner: corner.into(),
                    edge1: e1,
                    edge2: e2,
                    normal: n.normalize_or_zero(),
                    radiance: radiance.into(),
                    area: n.length(),
                }
            }
            LightDesc::Spot { position, direction, intensity, coverage_deg, falloff_deg } => Light::Spot {
                position: position.into(),
                axis: Vec3A::from(direction).normalize(),
                intensity: intensity.into(),
                cos_coverage: (coverage_deg.to_radians() * 0.5).cos(),
                cos_falloff: (falloff_deg.to_radians() * 0.5).cos(),
            },
        }
    }

    /// An emissive sphere placed by `to_world` (the unit sphere to the world): round
    /// when the placement scales every axis alike, an ellipsoid otherwise.
    pub fn sphere(to_world: Affine3A, radiance: Vec3A) -> Light {
        let m = to_world.matrix3;
        let (x, y, z) = (m.x_axis, m.y_axis, m.z_axis);
        let r = x.length();
        let tol = 1e-5 * r * r;
        let round = (y.length() - r).abs() <= 1e-5 * r
            && (z.length() - r).abs() <= 1e-5 * r
            && x.dot(y).abs() <= tol
            && y.dot(z).abs() <= tol
            && x.dot(z).abs() <= tol;
        if round {
            Light::Sphere { center: to_world.translation, radius: r, radiance }
        } else {
            Light::Ellipsoid(Arc::new(EllipsoidLight::new(to_world, radiance)))
        }
    }

    /// The density in solid angle with which `illuminate(_, origin, _)` draws the
    /// direction to `q`, a point on this light's front with geometric normal `n` (an
    /// object light that a bounce ray hit): what multiple importance sampling weighs the
    /// bounce against. 0 for lights that are not geometry.
    pub fn pdf_of_hit(&self, origin: Vec3A, q: Vec3A, n: Vec3A) -> f32 {
        let to = q - origin;
        let d2 = to.length_squared();
        let cos_light = -n.dot(to) / d2.sqrt();
        if !(cos_light > 0.0 && d2 > 0.0) {
            return 0.0;
        }
        match self {
            Light::Mesh(m) => d2 / (cos_light * m.area()),
            Light::Sphere { center, radius, .. } => {
                let c2 = (*center - origin).length_squared();
                let sin2_max = radius * radius / c2;
                if sin2_max >= 1.0 {
                    return 0.0;
                }
                1.0 / (2.0 * PI * sin2_max / (1.0 + (1.0 - sin2_max).sqrt()))
            }
            // Sampled by the course's rule only (see `EllipsoidLight`): bounces that
            // hit it get no weight where light samples are taken.
            Light::Ellipsoid(_) => f32::INFINITY,
            _ => 0.0,
        }
    }

    /// `illuminate` for the object lights.
    #[inline(never)]
    fn illuminate_object(&self, origin: Vec3A, rng: &mut SampleRng) -> Option<LightSample> {
        match *self {
            Light::Mesh(ref m) => {
                let (q, n) = m.sample(rng);
                area_sample(origin, q, n, 1.0 / m.area(), m.radiance)
            }
            Light::Sphere { center, radius, radiance } => sphere_sample(origin, center, radius, radiance, rng),
            Light::Ellipsoid(ref e) => {
                // The course's rule: the cone the unit sphere subtends from the point
                // taken to the light's own space, and that cone's irradiance.
                let o = e.from_world.transform_point3a(origin);
                let ls = sphere_sample(o, Vec3A::ZERO, 1.0, e.radiance, rng)?;
                let q = e.to_world.transform_point3a(o + ls.wi * (ls.distance / SHORT_OF_EMITTER));
                let to = q - origin;
                let distance = to.length();
                // No density in the world's solid angle stands behind this irradiance:
                // ∞ keeps multiple importance sampling from weighing bounces against it.
                Some(LightSample {
                    wi: to / distance,
                    distance: distance * SHORT_OF_EMITTER,
                    irradiance: ls.irradiance,
                    pdf: f32::INFINITY,
                })
            }
            _ => None,
        }
    }

    /// Whether the light is also geometry (a `LightMesh` or `LightSphere`): rays can hit
    /// it, so bounce rays and light samples both reach it.
    pub fn is_object(&self) -> bool {
        matches!(self, Light::Mesh(_) | Light::Sphere { .. } | Light::Ellipsoid(_))
    }

    /// The light's position, for lights that have one.
    pub fn position(&self) -> Option<Vec3A> {
        match self {
            Light::Point { position, .. } | Light::Spot { position, .. } => Some(*position),
            Light::Area { corner, edge1, edge2, .. } => Some(*corner + (*edge1 + *edge2) * 0.5),
            Light::Sphere { center, .. } => Some(*center),
            Light::Mesh(m) => Some(m.triangles[0][0]),
            Light::Ellipsoid(e) => Some(e.to_world.translation),
            Light::Directional { .. } => None,
        }
    }

    /// What the light brings to `p`; `origin` is where the shadow ray will start. Area
    /// lights draw their point from `rng` (the pixel sample's generator).
    // Always inlined: a call per light sample cost the point-lit scenes 2% of their
    // instructions (callgrind, hw1/spheres.xml).
    #[inline(always)]
    pub fn illuminate(&self, p: Vec3A, origin: Vec3A, rng: &mut SampleRng) -> Option<LightSample> {
        match *self {
            // Out of line: the point lights' code stays small enough to inline.
            Light::Mesh(_) | Light::Sphere { .. } | Light::Ellipsoid(_) => self.illuminate_object(origin, rng),
            Light::Point { position, intensity } => {
                let to = position - origin;
                let distance = to.length();
                Some(LightSample {
                    wi: to / distance,
                    distance,
                    irradiance: intensity / (position - p).length_squared(),
                    pdf: f32::INFINITY,
                })
            }
            Light::Directional { to_light, radiance } => {
                Some(LightSample { wi: to_light, distance: f32::INFINITY, irradiance: radiance, pdf: f32::INFINITY })
            }
            Light::Area { corner, edge1, edge2, normal, radiance, area } => {
                let q = corner + edge1 * rng.next_f32() + edge2 * rng.next_f32();
                let to = q - origin;
                let distance = to.length();
                if !(distance > 0.0 && area > 0.0) {
                    return None;
                }
                let wi = to / distance;
                // Radiance × area × cos at the light / d²: one sample of the light's area.
                let cos_light = normal.dot(wi).abs();
                let d2 = (q - p).length_squared();
                Some(LightSample {
                    wi,
                    distance,
                    irradiance: radiance * (area * cos_light / d2),
                    pdf: d2 / (area * cos_light),
                })
            }
            Light::Spot { position, axis, intensity, cos_coverage, cos_falloff } => {
                let to = position - origin;
                let distance = to.length();
                let wi = to / distance;
                // The cone's angle from the surface point itself: between 8° and 10° the
                // factor is (s⁴ of) a difference of cosines 0.0014 wide, and measuring it
                // from the shadow ray's lifted origin moved the edge by 10% of its light.
                let f = spot_factor((p - position).normalize().dot(axis), cos_coverage, cos_falloff);
                if f == 0.0 {
                    return None;
                }
                Some(LightSample {
                    wi,
                    distance,
                    irradiance: intensity * f / (position - p).length_squared(),
                    pdf: f32::INFINITY,
                })
            }
        }
    }
}

/// A direction uniform in the cone that a sphere subtends from `origin`; from inside or on
/// the sphere (which does not light its own inside), nothing.
#[inline]
fn sphere_sample(
    origin: Vec3A,
    center: Vec3A,
    radius: f32,
    radiance: Vec3A,
    rng: &mut SampleRng,
) -> Option<LightSample> {
    let to_center = center - origin;
    let d2 = to_center.length_squared();
    let r2 = radius * radius;
    if d2 <= r2 {
        return None;
    }
    let sin2_max = r2 / d2;
    // 1 − cos θmax without the cancellation of a small, far sphere.
    let one_minus_cos_max = sin2_max / (1.0 + (1.0 - sin2_max).sqrt());
    let cos_t = 1.0 - rng.next_f32() * one_minus_cos_max;
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let phi = 2.0 * PI * rng.next_f32();
    let axis = to_center / d2.sqrt();
    let (u, v) = basis(axis);
    let wi = (u * (sin_t * phi.cos()) + v * (sin_t * phi.sin()) + axis * cos_t).normalize();
    // Where wi meets the sphere: the nearer root of |origin + t·wi − center| = r.
    let b = wi.dot(to_center);
    let disc = (r2 - (to_center - wi * b).length_squared()).max(0.0);
    let distance = (b - disc.sqrt()).max(0.0);
    Some(LightSample {
        wi,
        distance: distance * SHORT_OF_EMITTER,
        irradiance: radiance * (2.0 * PI * one_minus_cos_max),
        pdf: 1.0 / (2.0 * PI * one_minus_cos_max),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spot_falloff_at_its_edges() {
        let (c, f) = ((10f32.to_radians() / 2.0).cos(), (8f32.to_radians() / 2.0).cos());
        assert_eq!(spot_factor(1.0, c, f), 1.0);
        assert_eq!(spot_factor(f, c, f), 1.0);
        assert_eq!(spot_factor(c, c, f), 0.0);
        assert_eq!(spot_factor(c - 1e-4, c, f), 0.0);
        let mid = (c + f) / 2.0;
        assert!((spot_factor(mid, c, f) - 0.0625).abs() < 1e-4);
        // Falloff equal to coverage: a hard edge, no NaN.
        assert_eq!(spot_factor(c, c, c), 1.0);
        assert_eq!(spot_factor(c - 1e-3, c, c), 0.0);
    }

    #[test]
    fn directional_light_has_no_falloff() {
        let l = Light::new(&LightDesc::Directional {
            direction: glam::Vec3::new(0.0, -2.0, 0.0),
            radiance: glam::Vec3::ONE,
        });
        let s = l.illuminate(Vec3A::splat(1e4), Vec3A::splat(1e4), &mut SampleRng::new(0, 0, 0, 0)).unwrap();
        assert_eq!(s.wi, Vec3A::Y);
        assert_eq!(s.irradiance, Vec3A::ONE);
        assert!(s.distance.is_infinite());
    }

    /// The mean over `n` samples of what `light` brings to a surface at `p` facing `n_p`
    /// (irradiance × cosine), with no occluders.
    fn irradiance(light: &Light, p: Vec3A, n_p: Vec3A, n: u32) -> f64 {
        let mut sum = 0.0f64;
        for k in 0..n {
            let mut rng = SampleRng::new(7, k, 3, 1);
            if let Some(s) = light.illuminate(p, p, &mut rng) {
                sum += f64::from(s.irradiance.x * s.wi.dot(n_p).max(0.0));
            }
        }
        sum / f64::from(n)
    }

    /// A unit sphere cut into 2·m·(m−1)... triangles (a UV sphere), under `to_world`.
    fn tessellated_sphere(to_world: Affine3A, m: u32) -> Vec<[Vec3A; 3]> {
        let at = |i: u32, j: u32| {
            let (theta, phi) = (PI * i as f32 / m as f32, 2.0 * PI * j as f32 / (2 * m) as f32);
            to_world.transform_point3a(Vec3A::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()))
        };
        let mut tris = Vec::new();
        for i in 0..m {
            for j in 0..2 * m {
                let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                // Wound so that the normal points out.
                tris.push([a, b, c]);
                tris.push([a, c, d]);
            }
        }
        tris.retain(|[a, b, c]| (*b - *a).cross(*c - *a).length() > 0.0);
        tris
    }

    #[test]
    fn a_sphere_light_gives_its_analytic_irradiance() {
        // Facing the centre of a sphere of radiance 1 and radius r at distance d, the
        // irradiance is π (r/d)²; cone sampling is exact up to the estimate's noise.
        let (r, d) = (0.5f32, 2.0f32);
        let light = Light::sphere(
            Affine3A::from_translation(glam::Vec3::new(0.0, 0.0, d)) * Affine3A::from_scale(glam::Vec3::splat(r)),
            Vec3A::ONE,
        );
        assert!(matches!(light, Light::Sphere { .. }));
        let e = irradiance(&light, Vec3A::ZERO, Vec3A::Z, 20_000);
        let exact = f64::from(PI * (r / d) * (r / d));
        assert!((e / exact - 1.0).abs() < 0.01, "{e} vs {exact}");
        // From inside, nothing (a light does not light its own inside).
        assert!(light
            .illuminate(Vec3A::new(0.0, 0.0, d), Vec3A::new(0.0, 0.0, d), &mut SampleRng::new(0, 0, 0, 0))
            .is_none());
    }

    #[test]
    fn a_mesh_light_picks_its_triangles_by_area() {
        // The same sphere as 1,800 triangles, sampled by area, gives the same irradiance.
        let (r, d) = (0.5f32, 2.0f32);
        let place =
            Affine3A::from_translation(glam::Vec3::new(0.0, 0.0, d)) * Affine3A::from_scale(glam::Vec3::splat(r));
        let mesh = Light::Mesh(Arc::new(TriangleLight::new(tessellated_sphere(place, 30), Vec3A::ONE).unwrap()));
        let e = irradiance(&mesh, Vec3A::ZERO, Vec3A::Z, 200_000);
        let exact = f64::from(PI * (r / d) * (r / d));
        assert!((e / exact - 1.0).abs() < 0.02, "{e} vs {exact}");
        assert!(TriangleLight::new(vec![[Vec3A::ZERO; 3]], Vec3A::ONE).is_none(), "no area, no light");
    }

    #[test]
    fn an_ellipsoid_light_lights_by_the_course_s_object_space_cone() {
        // Each sample brings the cone of the unit sphere seen from the point in the
        // light's own space (2π(1 − cos θmax) there), towards a point on the ellipsoid.
        let place = Affine3A::from_translation(glam::Vec3::new(0.0, 0.0, 1.0))
            * Affine3A::from_scale(glam::Vec3::new(1.0, 0.2, 0.2));
        let ellipsoid = Light::sphere(place, Vec3A::ONE);
        assert!(matches!(ellipsoid, Light::Ellipsoid(_)));
        for p in [Vec3A::ZERO, Vec3A::new(-1.5, 0.0, 1.0), Vec3A::new(0.3, 2.0, -1.0)] {
            let o = place.inverse().transform_point3a(p);
            let d2 = o.length_squared();
            let cone = 2.0 * PI * (1.0 - (1.0 - 1.0 / d2).sqrt());
            for s in 0..100 {
                let ls = ellipsoid.illuminate(p, p, &mut SampleRng::new(3, s, 0, 0)).unwrap();
                assert!((ls.irradiance.x / cone - 1.0).abs() < 1e-4, "from {p}: {} vs {cone}", ls.irradiance.x);
                let q = place.inverse().transform_point3a(p + ls.wi * (ls.distance / SHORT_OF_EMITTER));
                assert!((q.length() - 1.0).abs() < 1e-3, "the sample is not on the ellipsoid: {q}");
                assert!(ls.pdf.is_infinite());
            }
        }
        // A placement that keeps the sphere round gives the round light, sampled by its
        // world cone: the two rules agree there.
        let round =
            Affine3A::from_translation(glam::Vec3::new(0.0, 0.0, 2.0)) * Affine3A::from_scale(glam::Vec3::splat(0.5));
        let (a, b) =
            (Light::sphere(round, Vec3A::ONE), Light::Ellipsoid(Arc::new(EllipsoidLight::new(round, Vec3A::ONE))));
        let e =
            |l: &Light| l.illuminate(Vec3A::ZERO, Vec3A::ZERO, &mut SampleRng::new(0, 0, 0, 0)).unwrap().irradiance.x;
        assert!((e(&a) / e(&b) - 1.0).abs() < 1e-4);
    }

    #[test]
    fn each_sample_pdf_is_the_density_a_bounce_ray_is_weighed_by() {
        // For multiple importance sampling, `pdf_of_hit` at the point a light sample
        // reached must be the sample's own `pdf`: for a triangle and a round sphere, from
        // points around them. (The ellipsoid's course rule has no such density: ∞ on
        // both sides, which gives its light samples all the weight.)
        let tri = [Vec3A::new(-1.0, 2.0, -1.0), Vec3A::new(1.0, 2.0, -1.0), Vec3A::new(0.0, 2.0, 1.0)];
        let tri_n = (tri[1] - tri[0]).cross(tri[2] - tri[0]).normalize();
        let mesh = Light::Mesh(Arc::new(TriangleLight::new(vec![tri], Vec3A::ONE).unwrap()));
        let ball =
            Affine3A::from_translation(glam::Vec3::new(0.0, 3.0, 0.5)) * Affine3A::from_scale(glam::Vec3::splat(0.7));
        let sphere = Light::sphere(ball, Vec3A::ONE);
        // The outward normal of the unit sphere under `m` at world point q.
        let normal_under = |m: Affine3A, q: Vec3A| {
            let local = m.inverse().transform_point3a(q);
            (m.matrix3.inverse().transpose() * local).normalize()
        };
        let egg = Light::sphere(Affine3A::from_scale(glam::Vec3::new(1.5, 0.3, 0.6)), Vec3A::ONE);
        assert!(egg.pdf_of_hit(Vec3A::new(3.0, 0.0, 0.0), Vec3A::new(1.5, 0.0, 0.0), Vec3A::X).is_infinite());
        let mut checked = 0;
        for (k, p) in [Vec3A::ZERO, Vec3A::new(2.0, 0.5, -1.0), Vec3A::new(-1.5, 5.5, 2.0)].into_iter().enumerate() {
            for s in 0..200 {
                let mut rng = SampleRng::new(9, k as u32, s, 0);
                for (light, normal) in [
                    (&mesh, &(|_q: Vec3A| tri_n) as &dyn Fn(Vec3A) -> Vec3A),
                    (&sphere, &|q: Vec3A| normal_under(ball, q)),
                ] {
                    let Some(ls) = light.illuminate(p, p, &mut rng) else { continue };
                    let q = p + ls.wi * (ls.distance / SHORT_OF_EMITTER);
                    let back = light.pdf_of_hit(p, q, normal(q));
                    // 1%: at grazing angles the point rebuilt from the ray rounds.
                    assert!((back / ls.pdf - 1.0).abs() < 1e-2, "{light:?} from {p}: {back} against {}", ls.pdf);
                    checked += 1;
                }
            }
        }
        assert!(checked >= 800, "only {checked} samples reached a light");
    }
}
