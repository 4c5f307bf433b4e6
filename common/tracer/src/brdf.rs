//! The reflection models a material can name (`Material@BRDF`, HW6), evaluated for light
//! arriving along `wi` and leaving along `wo`: `f(wi, wo) · cos θi`, per unit of the
//! light's irradiance at normal incidence. Without a BRDF a material shades as HW1–HW5
//! did (`Brdf::Default`).
//!
//! The course's definitions (θi between `n` and `wi`; α_r between `wo` and `wi`
//! mirrored about `n`; α_h between `n` and the half vector; p the exponent):
//! - Original Phong: `kd + ks cos^p α_r / cos θi`; Modified: `kd + ks cos^p α_r`,
//!   normalised `kd/π + ks (p+2)/(2π) cos^p α_r`.
//! - Original Blinn-Phong: `kd + ks cos^p α_h / cos θi` (HW1's shading); Modified:
//!   `kd + ks cos^p α_h`, normalised `kd/π + ks (p+8)/(8π) cos^p α_h`.
//! - Torrance-Sparrow: `kd/π + ks D F G / (4 cos θi cos θo)` with the Blinn distribution
//!   `D = (p+2)/(2π) cos^p α_h`, the conductor's or dielectric's Fresnel term at the
//!   angle between `wo` and the half vector, and the V-cavity masking
//!   `G = min(1, 2 cos α_h cos θo / (wo·h), 2 cos α_h cos θi / (wo·h))`; with
//!   `kdfresnel` the diffuse part is scaled by `1 − F`.

use glam::Vec3A;
use std::f32::consts::PI;

use crate::material::Material;
use crate::scene::desc::Brdf;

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

/// `d` mirrored about the unit normal `n`.
#[inline]
pub fn reflect(d: Vec3A, n: Vec3A) -> Vec3A {
    d - n * (2.0 * d.dot(n))
}

/// `f(wi, wo) cos θi` for a unit shading normal `ns` on the side `wo` is on.
#[inline(always)]
pub fn reflected(m: &Material, ns: Vec3A, wi: Vec3A, wo: Vec3A) -> Vec3A {
    // HW1's shading, unchanged and inlined: a scene without BRDFs pays one compare (the
    // specular lobe is not cut at the shading normal's horizon: the caller has already
    // skipped lights below the geometric one).
    if m.brdf == Brdf::Default {
        let mut c = m.diffuse * ns.dot(wi).max(0.0);
        if m.specular != Vec3A::ZERO {
            let h = (wi + wo).normalize_or_zero();
            c += m.specular * ns.dot(h).max(0.0).powf(m.phong_exponent);
        }
        return c;
    }
    named(m, ns, wi, wo)
}

/// The BRDFs a material names (`Material@BRDF`), kept out of line.
#[inline(never)]
fn named(m: &Material, ns: Vec3A, wi: Vec3A, wo: Vec3A) -> Vec3A {
    let cos_i = ns.dot(wi).max(0.0);
    let p = m.phong_exponent;
    // cos^p of the angle between `wo` and the mirrored light direction.
    let phong = || wo.dot(reflect(-wi, ns)).max(0.0).powf(p);
    let half = || (wi + wo).normalize_or_zero();
    match m.brdf {
        // The same as HW1's shading (the course's "original" Blinn-Phong).
        Brdf::Default | Brdf::OriginalBlinnPhong => {
            let mut c = m.diffuse * cos_i;
            if m.specular != Vec3A::ZERO {
                c += m.specular * ns.dot(half()).max(0.0).powf(p);
            }
            c
        }
        Brdf::OriginalPhong => {
            let mut c = m.diffuse * cos_i;
            if m.specular != Vec3A::ZERO {
                c += m.specular * phong();
            }
            c
        }
        Brdf::ModifiedPhong { normalized } => {
            let (kd, ks) = if normalized { (1.0 / PI, (p + 2.0) / (2.0 * PI)) } else { (1.0, 1.0) };
            (m.diffuse * kd + m.specular * (ks * phong())) * cos_i
        }
        Brdf::ModifiedBlinnPhong { normalized } => {
            let (kd, ks) = if normalized { (1.0 / PI, (p + 8.0) / (8.0 * PI)) } else { (1.0, 1.0) };
            (m.diffuse * kd + m.specular * (ks * ns.dot(half()).max(0.0).powf(p))) * cos_i
        }
        Brdf::TorranceSparrow { kd_fresnel } => {
            let cos_o = ns.dot(wo);
            if cos_i <= 0.0 || cos_o <= 0.0 {
                return Vec3A::ZERO;
            }
            let h = half();
            let cos_h = ns.dot(h).max(0.0);
            let wo_h = wo.dot(h).max(1e-8);
            let f = match m.k > 0.0 {
                true => fresnel_conductor(wo_h, m.eta, m.k),
                false => fresnel_dielectric(wo_h, 1.0, m.eta).map_or(1.0, |(r, _)| r),
            };
            let d = (p + 2.0) / (2.0 * PI) * cos_h.powf(p);
            let g = (2.0 * cos_h * cos_o / wo_h).min(2.0 * cos_h * cos_i / wo_h).min(1.0);
            let kd = if kd_fresnel { (1.0 - f) / PI } else { 1.0 / PI };
            m.diffuse * (kd * cos_i) + m.specular * (d * f * g / (4.0 * cos_o))
        }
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

    fn material(brdf: Brdf, diffuse: f32, specular: f32, p: f32) -> Material {
        Material {
            kind: crate::scene::desc::MaterialKind::Plain,
            brdf,
            ambient: Vec3A::ZERO,
            diffuse: Vec3A::splat(diffuse),
            specular: Vec3A::splat(specular),
            phong_exponent: p,
            mirror: Vec3A::ZERO,
            eta: 0.37,
            k: 2.82,
            absorption: Vec3A::ZERO,
            roughness: 0.0,
            emission: Vec3A::ZERO,
            textures: (0, 0),
        }
    }

    /// ∫ f(wi, wo) cos θi dωi over the hemisphere about +z, by the midpoint rule.
    fn albedo(m: &Material, wo: Vec3A) -> f32 {
        let (nt, np) = (1024, 512);
        let n = Vec3A::Z;
        let mut sum = 0.0f64;
        for i in 0..nt {
            let theta = (i as f32 + 0.5) / nt as f32 * std::f32::consts::FRAC_PI_2;
            for j in 0..np {
                let phi = (j as f32 + 0.5) / np as f32 * 2.0 * PI;
                let wi = Vec3A::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos());
                let dw = theta.sin() * (std::f32::consts::FRAC_PI_2 / nt as f32) * (2.0 * PI / np as f32);
                sum += (reflected(m, n, wi, wo).x * dw) as f64;
            }
        }
        sum as f32
    }

    #[test]
    fn normalised_lobes_conserve_energy() {
        // A white normalised diffuse reflects all it receives; the normalised Phong lobe,
        // seen along the normal, exactly all too; nothing reflects more.
        for brdf in [Brdf::ModifiedPhong { normalized: true }, Brdf::ModifiedBlinnPhong { normalized: true }] {
            let a = albedo(&material(brdf, 1.0, 0.0, 50.0), Vec3A::Z);
            assert!((a - 1.0).abs() < 0.01, "{brdf:?} diffuse: {a}");
        }
        let a = albedo(&material(Brdf::ModifiedPhong { normalized: true }, 0.0, 1.0, 50.0), Vec3A::Z);
        assert!((a - 1.0).abs() < 0.01, "normalised Phong along the normal: {a}");
        // Blinn-Phong's (p+8)/(8π) is the usual approximate normalisation (Real-Time
        // Rendering's), a few percent high near the normal: allowed its own margin.
        let oblique = Vec3A::new(0.6, 0.0, 0.8);
        for (brdf, limit) in [
            (Brdf::ModifiedPhong { normalized: true }, 1.01),
            (Brdf::ModifiedBlinnPhong { normalized: true }, 1.05),
            (Brdf::TorranceSparrow { kd_fresnel: true }, 1.01),
        ] {
            for wo in [Vec3A::Z, oblique] {
                let a = albedo(&material(brdf, 0.0, 1.0, 50.0), wo);
                assert!(a <= limit, "{brdf:?} reflects {a} of the light along {wo}");
            }
        }
    }

    #[test]
    fn modified_and_microfacet_brdfs_are_reciprocal() {
        let n = Vec3A::Z;
        let a = Vec3A::new(0.3, 0.2, 0.9).normalize();
        let b = Vec3A::new(-0.5, 0.1, 0.7).normalize();
        for brdf in [
            Brdf::ModifiedPhong { normalized: false },
            Brdf::ModifiedPhong { normalized: true },
            Brdf::ModifiedBlinnPhong { normalized: true },
            Brdf::TorranceSparrow { kd_fresnel: false },
        ] {
            let m = material(brdf, 0.4, 0.6, 20.0);
            let f_ab = reflected(&m, n, a, b) / n.dot(a);
            let f_ba = reflected(&m, n, b, a) / n.dot(b);
            assert!((f_ab - f_ba).abs().max_element() < 1e-4 * f_ab.max_element(), "{brdf:?}: {f_ab} vs {f_ba}");
        }
    }
}
