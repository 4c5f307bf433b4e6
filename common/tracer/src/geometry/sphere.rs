//! Ray/unit-sphere intersection in object space: every sphere, ellipsoids included, is
//! the unit sphere under an affine transform. The discriminant is computed from the
//! ray's closest approach (Haines et al., Ray Tracing Gems ch. 7), which keeps grazing
//! and far-away rays accurate where b² − ac cancels.

use glam::Vec3A;

/// The nearest t in (tmin, tmax) where origin + t·dir meets the unit sphere, if any.
#[inline]
pub fn intersect_unit(origin: Vec3A, dir: Vec3A, tmin: f32, tmax: f32) -> Option<f32> {
    let a = dir.length_squared();
    if a == 0.0 {
        return None;
    }
    let b = origin.dot(dir);
    let c = origin.length_squared() - 1.0;
    let l = origin - dir * (b / a);
    let disc = a * (1.0 - l.length_squared());
    if disc < 0.0 {
        return None;
    }
    // disc = b² − ac; the roots are c/q and q/a with q = −(b + sign(b)·√disc).
    let q = -(b + b.signum() * disc.sqrt());
    let (mut t0, mut t1) = if q != 0.0 { (c / q, q / a) } else { (0.0, 0.0) };
    if t0 > t1 {
        std::mem::swap(&mut t0, &mut t1);
    }
    if t0 > tmin && t0 < tmax {
        Some(t0)
    } else if t1 > tmin && t1 < tmax {
        Some(t1)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::vec3a;

    #[test]
    fn outside_inside_and_miss() {
        let t = intersect_unit(vec3a(0., 0., 5.), vec3a(0., 0., -1.), 0.0, f32::INFINITY).unwrap();
        assert!((t - 4.0).abs() < 1e-6);
        let t = intersect_unit(Vec3A::ZERO, vec3a(0., 2., 0.), 0.0, f32::INFINITY).unwrap();
        assert!((t - 0.5).abs() < 1e-6, "from inside, the far root: {t}");
        assert!(intersect_unit(vec3a(0., 2., 5.), vec3a(0., 0., -1.), 0.0, f32::INFINITY).is_none());
        assert!(intersect_unit(vec3a(0., 0., 5.), vec3a(0., 0., 1.), 0.0, f32::INFINITY).is_none());
    }

    #[test]
    fn grazing_far_rays_stay_accurate() {
        // From 1e5 away, the naive discriminant loses every digit; this one does not.
        let o = vec3a(0.0, 0.999, 1.0e5);
        let t = intersect_unit(o, vec3a(0., 0., -1.), 0.0, f32::INFINITY).unwrap();
        let p = o + vec3a(0., 0., -1.) * t;
        assert!((p.length() - 1.0).abs() < 0.05, "hit point off the sphere: {p}");
        // Tangent ray: hits at most at the tangent point, never NaN.
        let r = intersect_unit(vec3a(0., 1., 5.), vec3a(0., 0., -1.), 0.0, f32::INFINITY);
        assert!(r.is_none_or(|t| t.is_finite()));
    }
}
