//! Closest-hit and any-hit walks of an obvhs CWBVH. The walk is obvhs' own (its
//! `traverse!` macro); the traversal state is ours, because obvhs' zero-fills its 32-entry
//! stack for every ray; and with AVX2 the node test is ours too: obvhs' converts the
//! eight children's quantised planes four bytes at a time and builds the hit mask child
//! by child, where one 8-wide conversion per plane and a masked shift-and-or do the whole
//! node. It computes exactly what obvhs' does (the same products and sums, no fused
//! multiply-add, the same 1e-4 near clamp), so images do not change with it.

use glam::{UVec2, Vec3A};
use obvhs::cwbvh::node::CwBvhNode;
use obvhs::cwbvh::CwBvh;
use obvhs::faststack::FastStack;
use obvhs::ray::Ray;
use std::mem::MaybeUninit;

/// Walks `bvh` for the closest hit: `hit(ray, id)` tests primitive slot `id` against
/// `ray` (whose tmax is the closest hit so far) and returns its distance, or infinity.
#[inline(always)]
pub fn closest(bvh: &CwBvh, ray: Ray, mut hit: impl FnMut(&Ray, usize) -> f32) {
    let mut ray = ray;
    let mut stack = Stack::new();
    let mut state = Walk::new(bvh, ray.direction, &mut stack);
    let mut node;
    let planes = NodeRay::new(&ray);
    obvhs::traverse!(bvh, node, state, planes.intersect(node, ray.tmax, state.oct_inv4), {
        let t = hit(&ray, state.primitive_id as usize);
        if t < ray.tmax {
            ray.tmax = t;
        }
    });
}

/// Walks `bvh` until `hit(ray, id)` reports a primitive in reach (a distance below the
/// ray's tmax); returns whether one did.
#[inline(always)]
pub fn any(bvh: &CwBvh, ray: Ray, mut hit: impl FnMut(&Ray, usize) -> f32) -> bool {
    let mut stack = Stack::new();
    let mut state = Walk::new(bvh, ray.direction, &mut stack);
    let mut node;
    let mut found = false;
    let planes = NodeRay::new(&ray);
    'walk: {
        obvhs::traverse!(bvh, node, state, planes.intersect(node, ray.tmax, state.oct_inv4), {
            if hit(&ray, state.primitive_id as usize) < ray.tmax {
                found = true;
                break 'walk;
            }
        });
    }
    found
}

/// The per-ray constants of the node test.
struct NodeRay {
    origin: Vec3A,
    #[cfg_attr(all(target_arch = "x86_64", target_feature = "avx2"), allow(dead_code))]
    direction: Vec3A,
    inv_dir: Vec3A,
    /// Per axis: the direction is negative, so the near plane is the child's max.
    #[cfg_attr(not(all(target_arch = "x86_64", target_feature = "avx2")), allow(dead_code))]
    negative: [bool; 3],
}

/// obvhs' near clamp (its `EPSILON`), kept so that the same boxes are entered.
#[cfg_attr(not(all(target_arch = "x86_64", target_feature = "avx2")), allow(dead_code))]
const NEAR: f32 = 1e-4;

impl NodeRay {
    fn new(ray: &Ray) -> Self {
        let d = ray.direction;
        NodeRay {
            origin: ray.origin,
            direction: d,
            inv_dir: ray.inv_direction,
            negative: [d.x < 0.0, d.y < 0.0, d.z < 0.0],
        }
    }

    /// obvhs' hit mask of a node: for each child the ray enters within (NEAR, tmax), its
    /// child bits shifted by its bit index (see `CwBvhNode::get_child_and_index_bits`).
    #[inline(always)]
    fn intersect(&self, node: &CwBvhNode, tmax: f32, oct_inv4: u32) -> u32 {
        #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
        {
            // SAFETY: AVX2 is enabled for this build (the cfg above).
            unsafe { self.intersect_avx2(node, tmax, oct_inv4) }
        }
        #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
        {
            let mut ray = Ray::new(self.origin, self.direction, 0.0, tmax);
            ray.inv_direction = self.inv_dir;
            node.intersect_ray(&ray, oct_inv4)
        }
    }

    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    #[inline(always)]
    unsafe fn intersect_avx2(&self, node: &CwBvhNode, tmax: f32, oct_inv4: u32) -> u32 {
        use std::arch::x86_64::*;
        let scale = node.compute_extent() * self.inv_dir;
        let shift = (Vec3A::from(node.p) - self.origin) * self.inv_dir;
        // Eight quantised planes as eight floats.
        #[inline(always)]
        unsafe fn planes(q: &[u8; 8]) -> __m256 {
            _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(q.as_ptr() as *const __m128i)))
        }
        #[inline(always)]
        unsafe fn slab(lo: &[u8; 8], hi: &[u8; 8], negative: bool, scale: f32, shift: f32) -> (__m256, __m256) {
            let (near, far) = if negative { (hi, lo) } else { (lo, hi) };
            let (s, o) = (_mm256_set1_ps(scale), _mm256_set1_ps(shift));
            (_mm256_add_ps(_mm256_mul_ps(planes(near), s), o), _mm256_add_ps(_mm256_mul_ps(planes(far), s), o))
        }
        let (nx, fx) = slab(&node.child_min_x, &node.child_max_x, self.negative[0], scale.x, shift.x);
        let (ny, fy) = slab(&node.child_min_y, &node.child_max_y, self.negative[1], scale.y, shift.y);
        let (nz, fz) = slab(&node.child_min_z, &node.child_max_z, self.negative[2], scale.z, shift.z);
        // The same order of max/min as obvhs', so NaNs (0·∞ on a flat box) fall alike.
        let near = _mm256_max_ps(_mm256_max_ps(nx, _mm256_max_ps(ny, nz)), _mm256_set1_ps(NEAR));
        let far = _mm256_min_ps(_mm256_min_ps(fx, _mm256_min_ps(fy, fz)), _mm256_set1_ps(tmax));
        let entered = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LE_OQ>(near, far));
        let (child_bits8, bit_index8) = node.get_child_and_index_bits(oct_inv4);
        let bits = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(child_bits8 as i64));
        let index = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(bit_index8 as i64));
        let lanes = _mm256_and_si256(_mm256_sllv_epi32(bits, index), entered);
        let half = _mm_or_si128(_mm256_castsi256_si128(lanes), _mm256_extracti128_si256::<1>(lanes));
        let quarter = _mm_or_si128(half, _mm_shuffle_epi32::<0b01_00_11_10>(half));
        let one = _mm_or_si128(quarter, _mm_shuffle_epi32::<0b10_11_00_01>(quarter));
        _mm_cvtsi128_si32(one) as u32
    }
}

/// The fields `obvhs::traverse!` reads and writes (as obvhs' `Traversal` has them).
struct Walk<'s> {
    /// Apart from the rest, so that building the state does not zero-fill it.
    stack: &'s mut Stack,
    current_group: UVec2,
    primitive_group: UVec2,
    oct_inv4: u32,
    primitive_id: u32,
    hitmask: u32,
}

impl<'s> Walk<'s> {
    #[inline(always)]
    fn new(bvh: &CwBvh, d: Vec3A, stack: &'s mut Stack) -> Walk<'s> {
        // The ray's octant, inverted, in each byte (obvhs' `ray_get_octant_inv4`).
        let oct_inv4 = (if d.x < 0.0 { 0 } else { 0x0404_0404 })
            | (if d.y < 0.0 { 0 } else { 0x0202_0202 })
            | (if d.z < 0.0 { 0 } else { 0x0101_0101 });
        Walk {
            stack,
            current_group: if bvh.nodes.is_empty() { UVec2::ZERO } else { UVec2::new(0, 0x8000_0000) },
            primitive_group: UVec2::ZERO,
            oct_inv4,
            primitive_id: 0,
            hitmask: 0,
        }
    }
}

/// obvhs' bound on a CWBVH's depth (`CwBvh::validate` asserts it); a deeper push panics.
const STACK: usize = 32;

struct Stack {
    len: usize,
    items: MaybeUninit<[UVec2; STACK]>,
}

impl Stack {
    #[inline(always)]
    fn new() -> Stack {
        Stack { len: 0, items: MaybeUninit::uninit() }
    }
}

impl FastStack<UVec2> for Stack {
    #[inline(always)]
    fn push(&mut self, v: UVec2) {
        assert!(self.len < STACK, "BVH deeper than {STACK}");
        // SAFETY: in bounds (asserted); writing through the pointer reads nothing uninitialised.
        unsafe { self.items.as_mut_ptr().cast::<UVec2>().add(self.len).write(v) };
        self.len += 1;
    }
    #[inline(always)]
    fn pop_fast(&mut self) -> UVec2 {
        // obvhs' walk pops only after `is_empty`; the check keeps the read in bounds anyway.
        assert!(self.len > 0, "pop from an empty traversal stack");
        self.len -= 1;
        // SAFETY: every slot below `len` was written by `push`.
        unsafe { self.items.as_ptr().cast::<UVec2>().add(self.len).read() }
    }
    #[inline(always)]
    fn pop(&mut self) -> Option<UVec2> {
        (self.len > 0).then(|| self.pop_fast())
    }
    fn len(&self) -> usize {
        self.len
    }
    #[inline(always)]
    fn is_empty(&self) -> bool {
        self.len == 0
    }
    fn clear(&mut self) {
        self.len = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_rng;
    use glam::vec3a;
    use obvhs::aabb::Aabb;
    use obvhs::cwbvh::builder::build_cwbvh;
    use obvhs::ray::RayHit;
    use obvhs::BvhBuildParams;
    use std::time::Duration;

    /// 3,000 random boxes, a share `flat` of them flat in y, and their CWBVH.
    fn random_tree(next: &mut impl FnMut() -> f32, flat: f32) -> (Vec<Aabb>, CwBvh) {
        let boxes: Vec<Aabb> = (0..3000)
            .map(|_| {
                let c = vec3a(next(), next(), next()) * 100.0 - 50.0;
                let e = vec3a(next(), next() * (next() >= flat) as u8 as f32, next()) * 3.0;
                Aabb::new(c - e, c + e)
            })
            .collect();
        let bvh = build_cwbvh(&boxes, BvhBuildParams::medium_build(), &mut Duration::default());
        (boxes, bvh)
    }

    /// Over random boxes and rays, both walks find what obvhs' own walks find.
    #[test]
    fn walks_agree_with_obvhs() {
        let mut next = test_rng(0x9e37_79b9_7f4a_7c15);
        let (boxes, bvh) = random_tree(&mut next, 0.0);
        // A box's "hit": its entry distance.
        let entry = |r: &Ray, id: usize| {
            let t = boxes[bvh.primitive_indices[id] as usize].intersect_ray(r);
            if t > 0.0 && t < r.tmax {
                t
            } else {
                f32::INFINITY
            }
        };
        let (mut hits, mut occluded) = (0, 0);
        for _ in 0..3000 {
            let o = vec3a(next(), next(), next()) * 160.0 - 80.0;
            let d = (vec3a(next(), next(), next()) * 2.0 - 1.0).normalize();
            let ray = Ray::new(o, d, 0.0, if next() < 0.5 { f32::INFINITY } else { 40.0 });
            let mut theirs = RayHit::none();
            bvh.ray_traverse(ray, &mut theirs, entry);
            let mut ours = f32::INFINITY;
            closest(&bvh, ray, |r, id| {
                let t = entry(r, id);
                ours = ours.min(t);
                t
            });
            assert_eq!(ours, theirs.t, "o {o} d {d}");
            let blocked = any(&bvh, ray, entry);
            assert_eq!(blocked, !bvh.ray_traverse_miss(ray, entry));
            hits += ours.is_finite() as u32;
            occluded += blocked as u32;
        }
        assert!(hits > 300 && occluded > 300, "{hits} hits, {occluded} occluded");
    }

    /// Every node test of random rays against a random tree gives obvhs' own mask.
    #[test]
    fn node_masks_match_obvhs() {
        let mut next = test_rng(0x9e37_79b9_7f4a_7c15);
        // Some boxes flat on an axis, as axis-aligned triangles make them.
        let (_, bvh) = random_tree(&mut next, 0.2);
        let mut checked = 0;
        for _ in 0..2000 {
            let o = vec3a(next(), next(), next()) * 160.0 - 80.0;
            let mut d = vec3a(next(), next(), next()) * 2.0 - 1.0;
            if next() < 0.2 {
                d.y = 0.0; // axis-parallel rays: infinite inverses
            }
            let ray = Ray::new(o, d, 0.0, if next() < 0.5 { f32::INFINITY } else { 60.0 });
            let oct = bvh.new_traversal(ray.direction).oct_inv4;
            let planes = NodeRay::new(&ray);
            for node in &bvh.nodes {
                assert_eq!(planes.intersect(node, ray.tmax, oct), node.intersect_ray(&ray, oct), "o {o} d {d}");
                checked += 1;
            }
        }
        assert!(checked > 100_000);
    }
}
