//! The course's Whitted integrator: ambient, Lambert and Blinn-Phong from point lights
//! with shadow rays, and recursive mirror, conductor and dielectric bounces up to
//! MaxRecursionDepth, with Beer–Lambert absorption inside dielectrics.

use glam::{Vec2, Vec3A};

use crate::geometry::offset::spawn_origin;
use crate::material::Material;
use crate::sampling::SampleRng;
use crate::scene::desc::MaterialKind;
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
}

#[inline]
fn reflect(d: Vec3A, n: Vec3A) -> Vec3A {
    d - n * (2.0 * d.dot(n))
}

/// Lambert plus Blinn-Phong for light arriving along `wi`, per unit of irradiance.
#[inline]
fn blinn_phong(m: &Material, ns: Vec3A, wi: Vec3A, wo: Vec3A) -> Vec3A {
    let mut c = m.diffuse * ns.dot(wi).max(0.0);
    if m.specular != Vec3A::ZERO {
        let h = (wi + wo).normalize_or_zero();
        c += m.specular * ns.dot(h).max(0.0).powf(m.phong_exponent);
    }
    c
}

/// The course's glossy perturbation: the direction moved within a square of side
/// `roughness` in the plane perpendicular to it. No change (and no random numbers
/// drawn) for a perfect mirror.
#[inline]
fn glossy(r: Vec3A, roughness: f32, rng: &mut SampleRng) -> Vec3A {
    if roughness <= 0.0 {
        return r;
    }
    let helper = if r.x.abs() < 0.9 { Vec3A::X } else { Vec3A::Y };
    let u = r.cross(helper).normalize();
    let v = r.cross(u);
    let (a, b) = (rng.next_f32() - 0.5, rng.next_f32() - 0.5);
    (r + (u * a + v * b) * roughness).normalize()
}

/// Fresnel reflectance of a dielectric interface; `None` on total internal reflection.
/// Returns (reflectance, cos of the transmitted angle).
#[inline]
pub fn fresnel_dielectric(cos_i: f32, n1: f32, n2: f32) -> Option<(f32, f32)> {
    let ratio = n1 / n2;
    let sin2_t = ratio * ratio * (1.0 - cos_i * cos_i).max(0.0);
    if sin2_t >= 1.0 {
        return None;
    }
    let cos_t = (1.0 - sin2_t).sqrt();
    let r_par = (n2 * cos_i - n1 * cos_t) / (n2 * cos_i + n1 * cos_t);
    let r_perp = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t);
    Some(((r_par * r_par + r_perp * r_perp) * 0.5, cos_t))
}

/// Fresnel reflectance of a conductor with complex index η + iκ.
#[inline]
pub fn fresnel_conductor(cos_i: f32, eta: f32, k: f32) -> f32 {
    let c2 = cos_i * cos_i;
    let nk = eta * eta + k * k;
    let two_n_c = 2.0 * eta * cos_i;
    let rs = (nk - two_n_c + c2) / (nk + two_n_c + c2);
    let rp = (nk * c2 - two_n_c + 1.0) / (nk * c2 + two_n_c + 1.0);
    (rs + rp) * 0.5
}

impl<'a> Whitted<'a> {
    pub fn new(world: &'a World) -> Self {
        Whitted { world, rays: 0, time: 0.0, screen: Vec2::ZERO }
    }

    /// Radiance along o + t·d (d unit length). `absorption` is the coefficient of the
    /// dielectric the ray travels through, if it starts inside one.
    /// `rng` is the pixel sample's generator: environment-light directions draw from it.
    pub fn trace(&mut self, o: Vec3A, d: Vec3A, depth: u32, absorption: Option<Vec3A>, rng: &mut SampleRng) -> Vec3A {
        let w = self.world;
        self.rays += 1;
        let hit = if depth == 0 {
            w.accel.camera_hit(o, d, self.time)
        } else {
            w.accel.closest_at(o, d, f32::INFINITY, self.time)
        };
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
        let mut m = &w.materials[sp.material as usize];
        let mut ns = sp.ns;
        let textured;
        if m.is_textured() {
            let list = &w.textures.lists[m.textures.0 as usize..m.textures.1 as usize];
            textured = w.textures.apply(list, m, &w.accel.texture_point(&hit, &sp));
            if let Some(radiance) = textured.radiance {
                return absorb(radiance, absorption, hit.t);
            }
            m = &textured.material;
            ns = textured.ns;
        }
        let front = d.dot(sp.ng) < 0.0;
        // Shade the side the ray arrived on.
        let (ng, ns) = if front { (sp.ng, ns) } else { (-sp.ng, -ns) };
        let eps = w.shadow_epsilon;
        let wo = -d;

        // Inside a dielectric, a hit on its own surface from within is not lit: only the
        // Fresnel split continues (as the course's references show).
        let lit = front || m.kind != MaterialKind::Dielectric;
        let mut color = if lit { m.ambient * w.ambient } else { Vec3A::ZERO };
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
                color += blinn_phong(m, ns, wi, wo) * ls.irradiance;
            }
            // The environment, as a directional light from one sampled direction.
            if let Some(env) = &w.env {
                if let Some((wi, weight)) = env.sample(ng, rng) {
                    self.rays += 1;
                    if !w.accel.occluded_at(shadow_origin, wi, f32::INFINITY, self.time) {
                        color += blinn_phong(m, ns, wi, wo) * weight;
                    }
                }
            }
        }

        if depth < w.max_depth {
            let cos_i = wo.dot(ns).clamp(0.0, 1.0);
            let rough = m.roughness;
            let reflected = |rng: &mut SampleRng| {
                let r = glossy(reflect(d, ns).normalize(), rough, rng);
                (spawn_origin(sp.p, ng, eps), r)
            };
            match m.kind {
                MaterialKind::Plain => {}
                MaterialKind::Mirror => {
                    if m.mirror != Vec3A::ZERO {
                        let (ro, rd) = reflected(rng);
                        color += m.mirror * self.trace(ro, rd, depth + 1, absorption, rng);
                    }
                }
                MaterialKind::Conductor => {
                    let (ro, rd) = reflected(rng);
                    let fr = fresnel_conductor(cos_i, m.eta, m.k);
                    color += m.mirror * fr * self.trace(ro, rd, depth + 1, absorption, rng);
                }
                MaterialKind::Dielectric => {
                    let (n1, n2) = if front { (1.0, m.eta) } else { (m.eta, 1.0) };
                    let (ro, rd) = reflected(rng);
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
fn absorb(color: Vec3A, absorption: Option<Vec3A>, t: f32) -> Vec3A {
    match absorption {
        Some(c) if c != Vec3A::ZERO => color * (-c * t).exp(),
        _ => color,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresnel_limits() {
        // Normal incidence on glass: ((1.5−1)/(1.5+1))² = 0.04.
        let (fr, _) = fresnel_dielectric(1.0, 1.0, 1.5).unwrap();
        assert!((fr - 0.04).abs() < 1e-6);
        // Index 1 passes everything.
        let (fr, ct) = fresnel_dielectric(0.3, 1.0, 1.0).unwrap();
        assert!(fr.abs() < 1e-7 && (ct - 0.3).abs() < 1e-6);
        // Total internal reflection past the critical angle.
        assert!(fresnel_dielectric(0.1, 1.5, 1.0).is_none());
        // A conductor reflects everything at grazing angles.
        assert!((fresnel_conductor(0.0, 0.37, 2.82) - 1.0).abs() < 1e-5);
    }
}
