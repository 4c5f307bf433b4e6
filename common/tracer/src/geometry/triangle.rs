//! Watertight ray/triangle intersection (Woop, Benthin and Wald, JCGT 2013): a ray through
//! an edge or a vertex shared by two triangles hits at least one of them, whatever its
//! direction, because the edge tests are exact in the ray's shear space (with an f64 retry
//! when an edge function is exactly zero). `intersect_pack` runs the same test on four
//! triangles at once, lane by lane with the same operations, so it finds what four calls
//! of `intersect_facing` would.

use glam::{Vec3A, Vec4};

/// Per-ray constants of the shear transform, computed once per ray and shared by every
/// triangle the ray is tested against: the paper's kx, ky, kz (kz the dominant axis) and
/// Sx, Sy, Sz.
#[derive(Clone, Copy, Debug)]
pub struct ShearRay {
    pub origin: Vec3A,
    axes: [usize; 3],
    s: Vec3A,
}

impl ShearRay {
    #[inline(always)]
    pub fn new(origin: Vec3A, dir: Vec3A) -> Self {
        // Chosen by selects rather than branches: for incoherent rays the branches went
        // either way at random, on the path to the first triangle test.
        let a = dir.abs();
        let x_wins = (a.x > a.y) & (a.x > a.z);
        let kz = if x_wins { 0 } else { 2 - (a.y > a.z) as usize };
        let d = dir.to_array();
        const NEXT: [usize; 3] = [1, 2, 0];
        const PREV: [usize; 3] = [2, 0, 1];
        // A negative dominant axis swaps kx and ky, keeping the triangle's winding.
        let negative = d[kz] < 0.0;
        let (kx, ky) = if negative { (PREV[kz], NEXT[kz]) } else { (NEXT[kz], PREV[kz]) };
        // One vector division: each lane rounds as its own scalar division would.
        let s = Vec3A::new(d[kx], d[ky], 1.0) / d[kz];
        ShearRay { origin, axes: [kx, ky, kz], s }
    }

    /// A vertex in the ray's shear space, as the paper computes it: (v − o)[kx] − Sx·(v − o)[kz],
    /// (v − o)[ky] − Sy·(v − o)[kz], Sz·(v − o)[kz].
    #[inline(always)]
    fn shear(&self, v: Vec3A) -> Vec3A {
        let p = (v - self.origin).to_array();
        let [kx, ky, kz] = self.axes;
        let z = p[kz];
        Vec3A::new(p[kx] - self.s.x * z, p[ky] - self.s.y * z, self.s.z * z)
    }
}

/// Four triangles, vertex by vertex and axis by axis: `v[j][a]` holds coordinate `a` of
/// vertex `j` of each triangle, a lane each. A pack of fewer triangles repeats its first.
#[derive(Clone, Copy, Debug)]
pub struct TriPack {
    pub v: [[Vec4; 3]; 3],
}

impl TriPack {
    /// Packs up to four triangles (at least one); the missing lanes repeat the first.
    pub fn new(tris: &[[Vec3A; 3]]) -> TriPack {
        assert!((1..=4).contains(&tris.len()), "a pack holds one to four triangles");
        let lane = |i: usize| tris.get(i).unwrap_or(&tris[0]);
        let v = std::array::from_fn(|j| {
            std::array::from_fn(|a| Vec4::new(lane(0)[j][a], lane(1)[j][a], lane(2)[j][a], lane(3)[j][a]))
        });
        TriPack { v }
    }

    /// Triangle `lane`'s vertices.
    pub fn triangle(&self, lane: usize) -> [Vec3A; 3] {
        self.v.map(|p| Vec3A::new(p[0][lane], p[1][lane], p[2][lane]))
    }
}

/// A hit: distance along the ray and barycentric weights of v0, v1, v2.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TriHit {
    pub t: f32,
    pub b: [f32; 3],
}

/// Intersects the ray with triangle (v0, v1, v2), both faces, for t in (0, tmax).
#[inline(always)]
pub fn intersect(r: &ShearRay, v0: Vec3A, v1: Vec3A, v2: Vec3A, tmax: f32) -> Option<TriHit> {
    intersect_facing::<false>(r, v0, v1, v2, tmax)
}

/// `intersect`; with `CULL_BACK`, a triangle the ray meets from behind (its normal
/// (v1 − v0) × (v2 − v0) along the ray) is not hit. The side is the sign of the
/// determinant the test computes anyway: in shear space it is the triangle's signed
/// area as the ray sees it.
#[inline(always)]
pub fn intersect_facing<const CULL_BACK: bool>(
    r: &ShearRay,
    v0: Vec3A,
    v1: Vec3A,
    v2: Vec3A,
    tmax: f32,
) -> Option<TriHit> {
    let (a, b, c) = (r.shear(v0), r.shear(v1), r.shear(v2));
    let (ax, ay, bx, by, cx, cy) = (a.x, a.y, b.x, b.y, c.x, c.y);
    let mut u = cx * by - cy * bx;
    let mut v = ax * cy - ay * cx;
    let mut w = bx * ay - by * ax;
    if u == 0.0 || v == 0.0 || w == 0.0 {
        let (ax, ay, bx, by, cx, cy) = (ax as f64, ay as f64, bx as f64, by as f64, cx as f64, cy as f64);
        u = (cx * by - cy * bx) as f32;
        v = (ax * cy - ay * cx) as f32;
        w = (bx * ay - by * ax) as f32;
    }
    if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
        return None;
    }
    let det = u + v + w;
    if det == 0.0 || (CULL_BACK && det < 0.0) {
        return None;
    }
    let (az, bz, cz) = (a.z, b.z, c.z);
    let t_scaled = u * az + v * bz + w * cz;
    // Compare before dividing so that the sign of det decides, as in the paper.
    if det > 0.0 {
        if t_scaled <= 0.0 || t_scaled >= tmax * det {
            return None;
        }
    } else if t_scaled >= 0.0 || t_scaled <= tmax * det {
        return None;
    }
    let inv = 1.0 / det;
    Some(TriHit { t: t_scaled * inv, b: [u * inv, v * inv, w * inv] })
}

/// The closest of a pack's triangles the ray hits within (0, tmax), with its lane; equal
/// distances go to the lower lane. Each lane's hit, distance and barycentrics, is bit for
/// bit what `intersect_facing` gives for that triangle.
#[inline(always)]
pub fn intersect_pack<const CULL_BACK: bool>(r: &ShearRay, pack: &TriPack, tmax: f32) -> Option<(usize, TriHit)> {
    let [kx, ky, kz] = r.axes;
    let (ox, oy, oz) = (Vec4::splat(r.origin[kx]), Vec4::splat(r.origin[ky]), Vec4::splat(r.origin[kz]));
    let (sx, sy, sz) = (Vec4::splat(r.s.x), Vec4::splat(r.s.y), Vec4::splat(r.s.z));
    // `ShearRay::shear`, four lanes at a time: the same operations, so the same bits.
    let shear = |v: &[Vec4; 3]| {
        let z = v[kz] - oz;
        ((v[kx] - ox) - sx * z, (v[ky] - oy) - sy * z, sz * z)
    };
    let (ax, ay, az) = shear(&pack.v[0]);
    let (bx, by, bz) = shear(&pack.v[1]);
    let (cx, cy, cz) = shear(&pack.v[2]);
    let u = cx * by - cy * bx;
    let v = ax * cy - ay * cx;
    let w = bx * ay - by * ax;
    let zero = Vec4::ZERO;
    if (u.cmpeq(zero) | v.cmpeq(zero) | w.cmpeq(zero)).any() {
        // An edge through the ray: the scalar test's f64 retry, lane by lane.
        return one_by_one::<CULL_BACK>(r, pack, tmax);
    }
    let mixed = (u.cmplt(zero) | v.cmplt(zero) | w.cmplt(zero)) & (u.cmpgt(zero) | v.cmpgt(zero) | w.cmpgt(zero));
    let det = u + v + w;
    let t_scaled = u * az + v * bz + w * cz;
    let reach = Vec4::splat(tmax) * det;
    let front = det.cmpgt(zero) & t_scaled.cmpgt(zero) & t_scaled.cmplt(reach);
    let back = det.cmplt(zero) & t_scaled.cmplt(zero) & t_scaled.cmpgt(reach);
    let ok = if CULL_BACK { front } else { front | back };
    let mut lanes = ok.bitmask() & !mixed.bitmask();
    if lanes == 0 {
        return None;
    }
    let inv = Vec4::ONE / det;
    let t = t_scaled * inv;
    let mut best = lanes.trailing_zeros() as usize;
    lanes &= lanes - 1;
    while lanes != 0 {
        let i = lanes.trailing_zeros() as usize;
        if t[i] < t[best] {
            best = i;
        }
        lanes &= lanes - 1;
    }
    let b = [u[best] * inv[best], v[best] * inv[best], w[best] * inv[best]];
    Some((best, TriHit { t: t[best], b }))
}

#[cold]
fn one_by_one<const CULL_BACK: bool>(r: &ShearRay, pack: &TriPack, tmax: f32) -> Option<(usize, TriHit)> {
    let mut best: Option<(usize, TriHit)> = None;
    for lane in 0..4 {
        let [a, b, c] = pack.triangle(lane);
        if let Some(h) = intersect_facing::<CULL_BACK>(r, a, b, c, tmax) {
            if best.is_none_or(|(_, b)| h.t < b.t) {
                best = Some((lane, h));
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::vec3a;

    fn hit(o: Vec3A, d: Vec3A, t: [Vec3A; 3]) -> Option<TriHit> {
        intersect(&ShearRay::new(o, d), t[0], t[1], t[2], f32::INFINITY)
    }

    const T: [Vec3A; 3] = [Vec3A::new(0.0, 0.0, 0.0), Vec3A::new(1.0, 0.0, 0.0), Vec3A::new(0.0, 1.0, 0.0)];

    #[test]
    fn hits_inside_and_both_faces() {
        let h = hit(vec3a(0.25, 0.25, 1.0), vec3a(0.0, 0.0, -1.0), T).unwrap();
        assert!((h.t - 1.0).abs() < 1e-6);
        assert!((h.b.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(hit(vec3a(0.25, 0.25, -1.0), vec3a(0.0, 0.0, 1.0), T).is_some());
        assert!(hit(vec3a(2.0, 2.0, 1.0), vec3a(0.0, 0.0, -1.0), T).is_none());
    }

    #[test]
    fn behind_and_beyond_tmax_miss() {
        assert!(hit(vec3a(0.25, 0.25, -1.0), vec3a(0.0, 0.0, -1.0), T).is_none());
        let r = ShearRay::new(vec3a(0.25, 0.25, 1.0), vec3a(0.0, 0.0, -1.0));
        assert!(intersect(&r, T[0], T[1], T[2], 0.5).is_none());
    }

    #[test]
    fn shared_edge_and_vertex_never_leak() {
        // Two triangles sharing the diagonal of the unit square, and a fan around a vertex.
        let q = [
            [vec3a(0., 0., 0.), vec3a(1., 0., 0.), vec3a(1., 1., 0.)],
            [vec3a(0., 0., 0.), vec3a(1., 1., 0.), vec3a(0., 1., 0.)],
        ];
        let mut rng = 0x1234_5678_u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 40) as f32 / (1u64 << 24) as f32
        };
        for _ in 0..20000 {
            let s = next();
            let target = vec3a(s, s, 0.0); // on the shared edge
            let o = vec3a(next() * 4.0 - 2.0, next() * 4.0 - 2.0, 1.0 + next() * 3.0);
            let o = if next() < 0.5 { o } else { vec3a(o.x, o.y, -o.z) };
            let d = target - o;
            let n = q.iter().filter(|t| hit(o, d, **t).is_some()).count();
            assert!(n >= 1, "ray through the shared edge leaked: o={o} d={d}");
        }
        // Vertex shared by a fan of 6 triangles.
        let fan: Vec<[Vec3A; 3]> = (0..6)
            .map(|k| {
                let a0 = k as f32 * std::f32::consts::TAU / 6.0;
                let a1 = (k + 1) as f32 * std::f32::consts::TAU / 6.0;
                [Vec3A::ZERO, vec3a(a0.cos(), a0.sin(), 0.0), vec3a(a1.cos(), a1.sin(), 0.0)]
            })
            .collect();
        for _ in 0..20000 {
            let o = vec3a(next() * 2.0 - 1.0, next() * 2.0 - 1.0, 0.5 + next());
            let n = fan.iter().filter(|t| hit(o, -o, **t).is_some()).count();
            assert!(n >= 1, "ray through the shared vertex leaked: o={o}");
        }
    }

    #[test]
    fn grazing_and_degenerate() {
        // A ray in the triangle's plane does not report a hit.
        assert!(hit(vec3a(-1.0, 0.25, 0.0), vec3a(1.0, 0.0, 0.0), T).is_none());
        // A zero-area triangle never hits.
        let d = [Vec3A::ZERO, vec3a(1., 1., 0.), vec3a(2., 2., 0.)];
        assert!(hit(vec3a(1.0, 1.0, 1.0), vec3a(0.0, 0.0, -1.0), d).is_none());
        let p = [Vec3A::ZERO, Vec3A::ZERO, Vec3A::ZERO];
        assert!(hit(vec3a(0.0, 0.0, 1.0), vec3a(0.0, 0.0, -1.0), p).is_none());
    }

    #[test]
    fn culling_passes_exactly_the_back_faces() {
        let mut rng = crate::geometry::test_rng(0x2545_f491);
        let mut next = move || rng() * 2.0 - 1.0;
        let (mut front, mut back) = (0, 0);
        for _ in 0..20000 {
            let t = [vec3a(next(), next(), next()), vec3a(next(), next(), next()), vec3a(next(), next(), next())];
            let o = vec3a(next(), next(), next()) * 4.0;
            let target = t[0] * 0.3 + t[1] * 0.3 + t[2] * 0.4;
            let d = target - o;
            let facing = (t[1] - t[0]).cross(t[2] - t[0]).dot(d);
            if facing.abs() < 1e-3 {
                continue;
            }
            let r = ShearRay::new(o, d);
            let both = intersect(&r, t[0], t[1], t[2], f32::INFINITY);
            let culled = intersect_facing::<true>(&r, t[0], t[1], t[2], f32::INFINITY);
            assert!(both.is_some());
            assert_eq!(culled.is_some(), facing < 0.0, "o {o} d {d} facing {facing}");
            if facing < 0.0 {
                assert_eq!(culled, both);
                front += 1;
            } else {
                back += 1;
            }
        }
        assert!(front > 5000 && back > 5000, "{front} front, {back} back");
    }

    /// Each lane's hit is the scalar test's, bit for bit, and the pack reports the
    /// closest: over random triangles, rays aimed at their edges among them.
    #[test]
    fn packs_find_what_the_scalar_test_finds() {
        let mut rng = crate::geometry::test_rng(0x7ac4_5eed);
        let mut next = move || rng() * 2.0 - 1.0;
        let mut hits = 0;
        for k in 0..20000 {
            let tris: Vec<[Vec3A; 3]> = (0..1 + k % 4)
                .map(|_| [vec3a(next(), next(), next()), vec3a(next(), next(), next()), vec3a(next(), next(), next())])
                .collect();
            let pack = TriPack::new(&tris);
            let o = vec3a(next(), next(), next()) * 3.0;
            // Every eighth ray through an edge's midpoint: the f64 retry's case.
            let target = if k % 8 == 0 { (tris[0][0] + tris[0][1]) * 0.5 } else { vec3a(next(), next(), next()) * 0.5 };
            let r = ShearRay::new(o, target - o);
            let tmax = if k % 3 == 0 { 0.8 } else { f32::INFINITY };
            for cull in [false, true] {
                let scalar = |t: &[Vec3A; 3]| {
                    if cull {
                        intersect_facing::<true>(&r, t[0], t[1], t[2], tmax)
                    } else {
                        intersect_facing::<false>(&r, t[0], t[1], t[2], tmax)
                    }
                };
                let packed = if cull {
                    intersect_pack::<true>(&r, &pack, tmax)
                } else {
                    intersect_pack::<false>(&r, &pack, tmax)
                };
                let expect = tris.iter().enumerate().filter_map(|(i, t)| scalar(t).map(|h| (i, h))).fold(
                    None,
                    |best: Option<(usize, TriHit)>, (i, h)| match best {
                        Some((_, b)) if b.t <= h.t => best,
                        _ => Some((i, h)),
                    },
                );
                assert_eq!(packed, expect, "k {k} cull {cull}");
                hits += packed.is_some() as u32;
            }
        }
        assert!(hits > 2000, "{hits} hits");
    }

    #[test]
    fn ray_starting_on_the_surface_does_not_hit_it() {
        assert!(hit(vec3a(0.25, 0.25, 0.0), vec3a(0.0, 0.3, 1.0), T).is_none());
    }
}
