//! Where a secondary ray starts: a hit point pushed off its surface by an amount that
//! grows with the point's magnitude, so that geometry far from the origin or scaled by
//! 1000 does not shadow itself (Wächter and Binder, "A Fast and Robust Method for
//! Avoiding Self-Intersection", Ray Tracing Gems, 2019).

use glam::Vec3A;

const ORIGIN: f32 = 1.0 / 32.0;
const FLOAT_SCALE: f32 = 1.0 / 65536.0;
const INT_SCALE: f32 = 256.0;

/// Moves `p` off the surface along `n` (which points to the side the new ray leaves into)
/// by a few units in the last place of each coordinate.
#[inline]
pub fn offset_ray_origin(p: Vec3A, n: Vec3A) -> Vec3A {
    let mut out = [0.0f32; 3];
    for i in 0..3 {
        let of = (INT_SCALE * n[i]) as i32;
        let bits = p[i].to_bits() as i32;
        let moved = f32::from_bits(bits.wrapping_add(if p[i] < 0.0 { -of } else { of }) as u32);
        out[i] = if p[i].abs() < ORIGIN { p[i] + FLOAT_SCALE * n[i] } else { moved };
    }
    Vec3A::from_array(out)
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
        for mag in [0.0f32, 1e-3, 1.0, 1e3, 1e5, 1e6] {
            let p = Vec3A::new(mag, -mag, mag);
            let n = Vec3A::new(0.0, 1.0, 0.0);
            let o = offset_ray_origin(p, n);
            assert!(o.y > p.y, "at {mag}: {o} not above {p}");
            assert_eq!(o.x, p.x);
        }
    }
}
