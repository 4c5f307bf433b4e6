//! Where a secondary ray starts: a hit point pushed off its surface by an amount
//! proportional to the point's largest coordinate. A hit point's rounding error grows
//! with its magnitude (barycentric interpolation and the instance transform each round
//! relative to it), so a fixed epsilon either fails far away or eats detail up close.
//! Wächter and Binder ("A Fast and Robust Method for Avoiding Self-Intersection", Ray
//! Tracing Gems, 2019) push 256 ulps per coordinate, but switch to a fixed absolute
//! offset near the origin, which breaks scale invariance: a scene scaled by 1e-3 would
//! leak light. Here the push is the same relative amount at every scale (about 256 ulps
//! of the largest coordinate), and the world is built around the camera (see `World`),
//! so the magnitudes stay those of the scene's own size.

use glam::Vec3A;

/// 2⁻¹⁵ of the largest coordinate: about 256 ulps, far above the few ulps a hit point
/// is off by.
const RELATIVE: f32 = 1.0 / 32768.0;

/// Moves `p` off the surface along `n` (which points to the side the new ray leaves into).
#[inline]
pub fn offset_ray_origin(p: Vec3A, n: Vec3A) -> Vec3A {
    let magnitude = p.abs().max_element().max(f32::MIN_POSITIVE);
    p + n * (magnitude * RELATIVE)
}

/// The origin of a ray leaving a surface at `p` towards the side of `n`: the scene's own
/// epsilon where the file asks for one, then the magnitude-scaled offset.
#[inline]
pub fn spawn_origin(p: Vec3A, n: Vec3A, scene_epsilon: f32) -> Vec3A {
    offset_ray_origin(p + n * scene_epsilon, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_moves_to_the_normal_side_at_any_magnitude() {
        for mag in [1e-6f32, 1e-3, 1.0, 1e3, 1e5, 1e6] {
            let p = Vec3A::new(mag, -mag, mag);
            let n = Vec3A::new(0.0, 1.0, 0.0);
            let o = offset_ray_origin(p, n);
            assert!(o.y > p.y, "at {mag}: {o} not above {p}");
            assert_eq!(o.x, p.x);
        }
    }

    #[test]
    fn offset_scales_with_the_scene() {
        let (p, n) = (Vec3A::new(0.01, -0.8, -13.0), Vec3A::new(0.0, 1.0, 0.0));
        let base = offset_ray_origin(p, n) - p;
        for s in [1e-3f32, 1e3] {
            let scaled = (offset_ray_origin(p * s, n) - p * s) / s;
            assert!((scaled.y / base.y - 1.0).abs() < 1e-3, "at scale {s}: {scaled} vs {base}");
        }
    }
}
