//! The course's Whitted integrator: ambient, Lambert and Blinn-Phong from point lights
//! with shadow rays, and recursive mirror, conductor and dielectric bounces up to
//! MaxRecursionDepth, with Beer–Lambert absorption inside dielectrics. Area and object
//! lights are sampled once per camera sample, and object lights are seen where rays hit them.

use glam::{Vec2, Vec3A};

use crate::brdf::{fresnel_conductor, fresnel_dielectric, reflect, reflected};
use crate::geometry::offset::spawn_origin;
use crate::sampling::SampleRng;
use crate::scene::desc::{MaterialKind, MAX_RAY_TREE};
use crate::world::World;

/// Traces rays through one world and counts them.
pub struct Whitted<'a> {
    pub world: &'a World,
    pub rays: u64,
    /// The current camera sample's shutter time in [0, 1] (0 when nothing moves).
    pub time: f32,
    /// The current pixel's position on the image, in [0, 1]² from the top left: where
    /// camera rays that miss look up a background texture.
    pub screen: Vec2,
    /// Rays the current camera sample may still spawn (`MAX_RAY_TREE`, set per sample).
    pub budget: u32,
}

/// The course's glossy perturbation: the direction moved within a square of side
/// `roughness` in the plane perpendicular to it. No change (and no random numbers
/// drawn) for a perfect mirror.
#[inline]
pub(crate) fn glossy(r: Vec3A, roughness: f32, rng: &mut SampleRng) -> Vec3A {
    if roughness <= 0.0 {
        return r;
    }
    let helper = if r.x.abs() < 0.9 { Vec3A::X } else { Vec3A::Y };
    let u = r.cross(helper).normalize();
    let v = r.cross(u);
    let (a, b) = (rng.next_f32() - 0.5, rng.next_f32() - 0.5);
    (r + (u * a + v * b) * roughness).normalize()
}

impl<'a> Whitted<'a> {
    pub fn new(world: &'a World) -> Self {
        Whitted { world, rays: 0, time: 0.0, screen: Vec2::ZERO, budget: MAX_RAY_TREE }
    }

    /// Radiance along o + t·d (d unit length). `absorption` is the coefficient of the
    /// dielectric the ray travels through, if it starts inside one.
    /// `rng` is the pixel sample's generator: environment-light directions draw from it.
    pub fn trace(&mut self, o: Vec3A, d: Vec3A, depth: u32, absorption: Option<Vec3A>, rng: &mut SampleRng) -> Vec3A {
        let w = self.world;
        self.rays += 1;
        self.budget = self.budget.saturating_sub(1);
        let hit = w.accel.hit_at_depth(o, d, depth, self.time);
        let Some(hit) = hit else {
            if let Some(env) = &w.env {
                return env.radiance(d);
            }
            // A background image is behind the image plane only: reflections see the colour.
            if depth == 0 {
                if let Some(c) = w.textures.background(self.screen) {
                    return c;
                }
            }
            return w.background;
        };
        let sp = w.accel.surface(&hit);
        let mut textured = None;
        let (m, ns) = match w.seen(&hit, &sp, &mut textured) {
            Ok(seen) => seen,
            Err(radiance) => return absorb(radiance, absorption, hit.t),
        };
        let front = d.dot(sp.ng) < 0.0;
        // Shade the side the ray arrived on.
        let (ng, ns) = if front { (sp.ng, ns) } else { (-sp.ng, -ns) };
        let eps = w.shadow_epsilon;
        let wo = -d;

        // Inside a dielectric, a hit on its own surface from within is not lit: only the
        // Fresnel split continues (as the course's references show).
        let lit = front || m.kind != MaterialKind::Dielectric;
        let mut color = if lit { m.ambient * w.ambient } else { Vec3A::ZERO };
        // An object light, seen from its emitting side (camera and bounce rays alike; its
        // light reaches other surfaces as a sampled light).
        if front {
            color += m.emission;
        }
        if lit && (m.diffuse != Vec3A::ZERO || m.specular != Vec3A::ZERO) {
            let shadow_origin = spawn_origin(sp.p, ng, eps);
            for light in &w.lights {
                let Some(ls) = light.illuminate(sp.p, shadow_origin, rng) else { continue };
                let wi = ls.wi;
                if wi.dot(ng) <= 0.0 {
                    continue;
                }
                self.rays += 1;
                if w.accel.occluded_at(shadow_origin, wi, ls.distance, self.time) {
                    continue;
                }
                color += reflected(m, ns, wi, wo) * ls.irradiance;
            }
            // The environment, as a directional light from one sampled direction.
            if let Some(env) = &w.env {
                if let Some((wi, weight)) = env.sample(ng, rng) {
                    self.rays += 1;
                    if !w.accel.occluded_at(shadow_origin, wi, f32::INFINITY, self.time) {
                        color += reflected(m, ns, wi, wo) * weight;
                    }
                }
            }
        }

        if depth < w.max_depth && self.budget > 0 {
            let cos_i = wo.dot(ns).clamp(0.0, 1.0);
            let rough = m.roughness;
            // The reflected ray, drawn only by the kinds that reflect (a plain fn: as a
            // closure it was not inlined, 1.5% of a mirror scene's instructions).
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn reflection(
                d: Vec3A,
                ns: Vec3A,
                rough: f32,
                p: Vec3A,
                ng: Vec3A,
                eps: f32,
                rng: &mut SampleRng,
            ) -> (Vec3A, Vec3A) {
                (spawn_origin(p, ng, eps), glossy(reflect(d, ns).normalize(), rough, rng))
            }
            match m.kind {
                MaterialKind::Plain => {}
                MaterialKind::Mirror => {
                    if m.mirror != Vec3A::ZERO {
                        let (ro, rd) = reflection(d, ns, rough, sp.p, ng, eps, rng);
                        color += m.mirror * self.trace(ro, rd, depth + 1, absorption, rng);
                    }
                }
                MaterialKind::Conductor => {
                    let (ro, rd) = reflection(d, ns, rough, sp.p, ng, eps, rng);
                    let fr = fresnel_conductor(cos_i, m.eta, m.k);
                    color += m.mirror * fr * self.trace(ro, rd, depth + 1, absorption, rng);
                }
                MaterialKind::Dielectric => {
                    let (n1, n2) = if front { (1.0, m.eta) } else { (m.eta, 1.0) };
                    let (ro, rd) = reflection(d, ns, rough, sp.p, ng, eps, rng);
                    match fresnel_dielectric(cos_i, n1, n2) {
                        None => color += self.trace(ro, rd, depth + 1, absorption, rng),
                        Some((fr, cos_t)) => {
                            let ratio = n1 / n2;
                            let td = glossy((d * ratio + ns * (ratio * cos_i - cos_t)).normalize(), rough, rng);
                            let to = spawn_origin(sp.p, -ng, eps);
                            let inside = if front { Some(m.absorption) } else { None };
                            if fr > 0.0 {
                                color += fr * self.trace(ro, rd, depth + 1, absorption, rng);
                            }
                            color += (1.0 - fr) * self.trace(to, td, depth + 1, inside, rng);
                        }
                    }
                }
            }
        }
        absorb(color, absorption, hit.t)
    }
}

/// Beer–Lambert attenuation over a path of length `t` inside a dielectric.
#[inline]
pub(crate) fn absorb(color: Vec3A, absorption: Option<Vec3A>, t: f32) -> Vec3A {
    match absorption {
        Some(c) if c != Vec3A::ZERO => color * (-c * t).exp(),
        _ => color,
    }
}
