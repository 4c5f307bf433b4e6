//! Eight-wide BVHs with float child boxes, walked nearest child first: a mesh's, over
//! leaves of four triangles tested at once (`triangle::intersect_pack`), and the top
//! level's, over leaves of one instance each. obvhs builds the binary tree (PLOC,
//! reinsertion, leaves of up to four triangles by SAH); this module collapses it to
//! eight wide, as Embree's BVH8 is laid out. obvhs' own CWBVH (quantised boxes, children
//! visited in ray-octant order, one primitive per test) traced camera rays at ~0.65×
//! Embree's rate; here the float boxes cost no decoding, the distance order lets a
//! closest-hit walk skip boxes beyond its hit, and a mesh's leaf is one test.

use glam::Vec3A;
use obvhs::aabb::Aabb;
use obvhs::bvh2::builder::build_bvh2;
use obvhs::bvh2::Bvh2;
use obvhs::BvhBuildParams;
use std::mem::MaybeUninit;
use std::time::Duration;

use super::triangle::{intersect_pack, ShearRay, TriPack};

/// A child reference with this bit set is a leaf: the rest is its index in `leaves`.
const LEAF: u32 = 1 << 31;

/// Eight child boxes, a lane each, and what they hold.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
struct Node {
    /// Rows 0–2: the children's minimum x, y, z; rows 3–5: their maximum. An empty slot
    /// has min +∞ and max −∞, which no ray enters.
    bounds: [[f32; 8]; 6],
    /// Per child: a node's index, or `LEAF` | a leaf's index. An empty slot refers to
    /// leaf 0: a ray with a NaN in it enters every box, and must not enter the root again.
    child: [u32; 8],
}

const EMPTY_NODE: Node = Node {
    bounds: [
        [f32::INFINITY; 8],
        [f32::INFINITY; 8],
        [f32::INFINITY; 8],
        [f32::NEG_INFINITY; 8],
        [f32::NEG_INFINITY; 8],
        [f32::NEG_INFINITY; 8],
    ],
    child: [LEAF; 8],
};

/// An eight-wide BVH whose leaves are `L`s.
#[derive(Debug)]
pub struct Bvh8<L> {
    nodes: Vec<Node>,
    leaves: Vec<L>,
}

/// A mesh's leaf: up to four triangles, and their indices in the mesh (a leaf of fewer
/// repeats its first in both).
#[derive(Debug)]
pub struct TriLeaf {
    pack: TriPack,
    ids: [u32; 4],
}

/// A mesh's BVH.
pub type MeshBvh = Bvh8<TriLeaf>;

/// What a closest-hit walk of a mesh found: distance, triangle index and barycentrics.
pub type MeshHit = (f32, u32, [f32; 3]);

impl<L> Bvh8<L> {
    /// Builds over primitives whose boxes are `boxes` (at least one), padded as the node
    /// test needs (see `accel::padded`); `leaf` makes a leaf of one to `per_leaf` (at
    /// most four) primitives' indices.
    ///
    /// Many primitives with one and the same box (a mesh instanced in one place 60,000
    /// times, a mesh of one triangle repeated) make PLOC quadratic: every node finds all
    /// its neighbours equally good and pairs with the farthest, so one pair merges a
    /// round. Such a group (over `SAME_BOX_GROUP`) goes to obvhs as one box, and becomes
    /// a balanced subtree of its own here.
    pub fn build(boxes: &[Aabb], per_leaf: u32, mut leaf: impl FnMut(&[u32]) -> L) -> Bvh8<L> {
        assert!(!boxes.is_empty(), "a BVH over nothing");
        assert!((1..=4).contains(&per_leaf));
        let params = BvhBuildParams { max_prims_per_leaf: per_leaf, ..BvhBuildParams::medium_build() };
        let groups = same_box_groups(boxes);
        let mut out = Bvh8 { nodes: vec![EMPTY_NODE], leaves: Vec::new() };
        if groups.is_empty() {
            let bvh2 = build_bvh2(boxes, params, &mut Duration::default());
            out.collapse(&bvh2, per_leaf as usize, &mut |prims: &[u32], _: &mut Self| Err(leaf(prims)));
            return out;
        }
        // One box a group (its first member), and every primitive of no group.
        let mut grouped = vec![u32::MAX; boxes.len()];
        for (g, members) in groups.iter().enumerate() {
            for &m in members {
                grouped[m as usize] = g as u32;
            }
        }
        let standing: Vec<u32> = (0..boxes.len() as u32)
            .filter(|&i| grouped[i as usize] == u32::MAX || groups[grouped[i as usize] as usize][0] == i)
            .collect();
        let shown: Vec<Aabb> = standing.iter().map(|&i| boxes[i as usize]).collect();
        let bvh2 = build_bvh2(&shown, params, &mut Duration::default());
        let per = per_leaf as usize;
        out.collapse(&bvh2, per, &mut |prims: &[u32], out: &mut Self| {
            let mut items = Vec::new();
            for &p in prims {
                let i = standing[p as usize];
                match grouped[i as usize] {
                    u32::MAX => items.push(i),
                    g => items.extend_from_slice(&groups[g as usize]),
                }
            }
            if items.len() <= per {
                return Err(leaf(&items));
            }
            Ok(out.subtree(&items, boxes, per, &mut leaf))
        });
        out
    }

    /// A balanced subtree over `items` (leaves of `per_leaf`, nodes of eight, in order);
    /// returns its root's reference.
    fn subtree(&mut self, items: &[u32], boxes: &[Aabb], per_leaf: usize, leaf: &mut impl FnMut(&[u32]) -> L) -> u32 {
        let union = |ids: &[u32]| ids.iter().fold(Aabb::INVALID, |b, &i| b.union(&boxes[i as usize]));
        let mut level: Vec<(Aabb, u32)> = items
            .chunks(per_leaf)
            .map(|c| {
                self.leaves.push(leaf(c));
                (union(c), LEAF | (self.leaves.len() - 1) as u32)
            })
            .collect();
        while level.len() > 1 {
            level = level
                .chunks(8)
                .map(|c| {
                    let mut node = EMPTY_NODE;
                    let mut b = Aabb::INVALID;
                    for (lane, (cb, child)) in c.iter().enumerate() {
                        for a in 0..3 {
                            node.bounds[a][lane] = cb.min[a];
                            node.bounds[a + 3][lane] = cb.max[a];
                        }
                        node.child[lane] = *child;
                        b = b.union(cb);
                    }
                    self.nodes.push(node);
                    (b, (self.nodes.len() - 1) as u32)
                })
                .collect();
        }
        level[0].1
    }

    /// Bytes on the heap.
    pub fn heap_bytes(&self) -> usize {
        std::mem::size_of_val(self.nodes.as_slice()) + std::mem::size_of_val(self.leaves.as_slice())
    }

    /// Collapses the binary tree: each node takes its binary node's two children, opened
    /// largest surface first until there are eight or only leaves remain. A loop over a
    /// work list rather than recursion, since nothing bounds a binary tree's depth much.
    /// `leaf` makes a binary leaf's primitives a leaf (`Err`), or a subtree of its own
    /// (`Ok`, its reference).
    fn collapse(&mut self, bvh2: &Bvh2, per_leaf: usize, leaf: &mut impl FnMut(&[u32], &mut Self) -> Result<u32, L>) {
        let n2 = &bvh2.nodes;
        // Binary nodes waiting, each with the node it fills.
        let mut work = vec![(0usize, 0usize)];
        while let Some((at, slot)) = work.pop() {
            let mut kids = [0usize; 8];
            let mut count = if n2[at].is_leaf() {
                kids[0] = at; // a tree that is one leaf
                1
            } else {
                kids[0] = n2[at].first_index as usize;
                kids[1] = kids[0] + 1;
                2
            };
            while count < 8 {
                let widest = (0..count)
                    .filter(|&i| !n2[kids[i]].is_leaf())
                    .max_by(|&a, &b| n2[kids[a]].aabb.half_area().total_cmp(&n2[kids[b]].aabb.half_area()));
                let Some(i) = widest else { break };
                let first = n2[kids[i]].first_index as usize;
                kids[i] = first;
                kids[count] = first + 1;
                count += 1;
            }
            let mut node = EMPTY_NODE;
            for (lane, &k) in kids[..count].iter().enumerate() {
                let b = &n2[k].aabb;
                for a in 0..3 {
                    node.bounds[a][lane] = b.min[a];
                    node.bounds[a + 3][lane] = b.max[a];
                }
                node.child[lane] = if n2[k].is_leaf() {
                    let first = n2[k].first_index as usize;
                    let prims = &bvh2.primitive_indices[first..first + n2[k].prim_count as usize];
                    // A leaf larger than asked would lose primitives in `leaf`.
                    assert!(
                        (1..=per_leaf).contains(&prims.len()),
                        "obvhs made a leaf of {} primitives (asked for {per_leaf} at most)",
                        prims.len()
                    );
                    match leaf(prims, self) {
                        Ok(subtree) => subtree,
                        Err(l) => {
                            self.leaves.push(l);
                            LEAF | (self.leaves.len() - 1) as u32
                        }
                    }
                } else {
                    self.nodes.push(EMPTY_NODE);
                    work.push((k, self.nodes.len() - 1));
                    (self.nodes.len() - 1) as u32
                };
            }
            self.nodes[slot] = node;
        }
    }

    /// Walks the boxes along o + t·d for t in [0, tmax], nearest first. `test(leaf,
    /// tmax)` returns the leaf's closest hit within (0, tmax), if any; its distance then
    /// bounds the rest of the walk. With `ANY` the walk stops at the first hit.
    #[inline(always)]
    pub fn walk<const ANY: bool, H>(
        &self,
        o: Vec3A,
        d: Vec3A,
        tmax: f32,
        mut test: impl FnMut(&L, f32) -> Option<(f32, H)>,
    ) -> Option<(f32, H)> {
        let ray = NodeRay::new(o, d);
        let mut tmax = tmax;
        let mut best = None;
        let mut stack = Stack::new();
        let mut at = 0u32;
        loop {
            if at & LEAF == 0 {
                // SAFETY: child references are built by `collapse`, in bounds of `nodes`.
                let node = unsafe { self.nodes.get_unchecked(at as usize) };
                let (mut mask, near) = ray.enter(node, tmax);
                if mask != 0 {
                    let first = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    if mask == 0 {
                        at = node.child[first];
                        continue;
                    }
                    // Several: the nearest next, the others on the stack, farthest deepest.
                    let mut order = [(0f32, 0u32); 8];
                    order[0] = (near[first], node.child[first]);
                    let mut n = 1;
                    while mask != 0 {
                        let i = mask.trailing_zeros() as usize;
                        mask &= mask - 1;
                        let entry = (near[i], node.child[i]);
                        let mut j = n;
                        while j > 0 && order[j - 1].0 < entry.0 {
                            order[j] = order[j - 1];
                            j -= 1;
                        }
                        order[j] = entry;
                        n += 1;
                    }
                    for &(t, child) in &order[..n - 1] {
                        stack.push(Entry { child, t });
                    }
                    at = order[n - 1].1;
                    continue;
                }
            } else {
                // SAFETY: leaf references are built by `collapse`, in bounds of `leaves`
                // (an empty slot's refers to leaf 0, and there is always one).
                let leaf = unsafe { self.leaves.get_unchecked((at & !LEAF) as usize) };
                if let Some(hit) = test(leaf, tmax) {
                    if ANY {
                        return Some(hit);
                    }
                    tmax = hit.0;
                    best = Some(hit);
                }
            }
            // The nearest box left that starts before the closest hit so far.
            loop {
                let Some(e) = stack.pop() else { return best };
                if e.t <= tmax {
                    at = e.child;
                    break;
                }
            }
        }
    }
}

impl MeshBvh {
    /// A mesh's BVH over `tris` (at least one), whose boxes `boxes` are padded as the
    /// node test needs.
    pub fn over_triangles(tris: &[[Vec3A; 3]], boxes: &[Aabb]) -> MeshBvh {
        assert_eq!(tris.len(), boxes.len());
        Bvh8::build(boxes, 4, |prims| {
            let mut verts = [[Vec3A::ZERO; 3]; 4];
            for (v, &p) in verts.iter_mut().zip(prims) {
                *v = tris[p as usize];
            }
            TriLeaf {
                pack: TriPack::new(&verts[..prims.len()]),
                ids: std::array::from_fn(|i| prims[i.min(prims.len() - 1)]),
            }
        })
    }

    /// The closest hit along o + t·d for t in (0, tmax). With `CULL_BACK`, triangles met
    /// from behind are passed through.
    #[inline(always)]
    pub fn closest<const CULL_BACK: bool>(&self, o: Vec3A, d: Vec3A, tmax: f32) -> Option<MeshHit> {
        self.triangles::<false, CULL_BACK>(o, d, tmax)
    }

    /// Whether any triangle lies along o + t·d for t in (0, tmax); stops at the first.
    #[inline(always)]
    pub fn occluded(&self, o: Vec3A, d: Vec3A, tmax: f32) -> bool {
        self.triangles::<true, false>(o, d, tmax).is_some()
    }

    #[inline(always)]
    fn triangles<const ANY: bool, const CULL_BACK: bool>(&self, o: Vec3A, d: Vec3A, tmax: f32) -> Option<MeshHit> {
        // Built at the first leaf: a ray that misses every box never needs it.
        let mut shear: Option<ShearRay> = None;
        let hit = self.walk::<ANY, _>(o, d, tmax, |leaf, tmax| {
            let sr = shear.get_or_insert_with(|| ShearRay::new(o, d));
            intersect_pack::<CULL_BACK>(sr, &leaf.pack, tmax).map(|(lane, h)| (h.t, (leaf.ids[lane], h.b)))
        });
        hit.map(|(t, (id, b))| (t, id, b))
    }
}

/// The node test's per-ray constants.
struct NodeRay {
    origin: [f32; 3],
    inv: [f32; 3],
    /// Per axis, the bounds row of the near plane (the minimum where the direction is
    /// positive) and of the far plane.
    near: [usize; 3],
    far: [usize; 3],
}

impl NodeRay {
    fn new(o: Vec3A, d: Vec3A) -> NodeRay {
        // 1/d exactly: ±∞ on an axis the ray is parallel to, with the sign of its zero,
        // so that the sign picks the planes consistently with the products.
        let inv = Vec3A::ONE / d;
        let row = |a: usize, far: bool| if inv[a].is_sign_negative() != far { a + 3 } else { a };
        NodeRay {
            origin: o.to_array(),
            inv: inv.to_array(),
            near: [row(0, false), row(1, false), row(2, false)],
            far: [row(0, true), row(1, true), row(2, true)],
        }
    }

    /// The children the ray enters within [0, tmax], as a bit mask, and the distance at
    /// which it enters each. A NaN slab distance (a ray in a box's plane, 0·∞) constrains
    /// nothing: the comparison order drops it, so the test errs towards entering.
    #[inline(always)]
    fn enter(&self, node: &Node, tmax: f32) -> (u32, [f32; 8]) {
        #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
        {
            // SAFETY: AVX2 is enabled for this build (the cfg above); `Node` is 32-byte aligned.
            unsafe { self.enter_avx2(node, tmax) }
        }
        #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
        {
            self.enter_scalar(node, tmax)
        }
    }

    /// `enter` lane by lane: max and min as SSE's `maxps` and `minps` take them (the
    /// second operand when either is NaN).
    #[cfg_attr(all(target_arch = "x86_64", target_feature = "avx2"), allow(dead_code))]
    fn enter_scalar(&self, node: &Node, tmax: f32) -> (u32, [f32; 8]) {
        let max = |a: f32, b: f32| if a > b { a } else { b };
        let min = |a: f32, b: f32| if a < b { a } else { b };
        let mut mask = 0;
        let mut near = [0f32; 8];
        for (i, t) in near.iter_mut().enumerate() {
            let slab = |row: usize, a: usize| (node.bounds[row][i] - self.origin[a]) * self.inv[a];
            let n = max(slab(self.near[0], 0), max(slab(self.near[1], 1), max(slab(self.near[2], 2), 0.0)));
            let f = min(slab(self.far[0], 0), min(slab(self.far[1], 1), min(slab(self.far[2], 2), tmax)));
            mask |= ((n <= f) as u32) << i;
            *t = n;
        }
        (mask, near)
    }

    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    #[inline(always)]
    unsafe fn enter_avx2(&self, node: &Node, tmax: f32) -> (u32, [f32; 8]) {
        use std::arch::x86_64::*;
        let slab = |row: usize, a: usize| {
            let b = _mm256_load_ps(node.bounds[row].as_ptr());
            _mm256_mul_ps(_mm256_sub_ps(b, _mm256_set1_ps(self.origin[a])), _mm256_set1_ps(self.inv[a]))
        };
        let (nx, ny, nz) = (slab(self.near[0], 0), slab(self.near[1], 1), slab(self.near[2], 2));
        let (fx, fy, fz) = (slab(self.far[0], 0), slab(self.far[1], 1), slab(self.far[2], 2));
        let n = _mm256_max_ps(nx, _mm256_max_ps(ny, _mm256_max_ps(nz, _mm256_setzero_ps())));
        let f = _mm256_min_ps(fx, _mm256_min_ps(fy, _mm256_min_ps(fz, _mm256_set1_ps(tmax))));
        let mask = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(n, f)) as u32;
        let mut near = [0f32; 8];
        _mm256_storeu_ps(near.as_mut_ptr(), n);
        (mask, near)
    }
}

/// A child waiting on the stack, with the distance at which the ray enters it.
#[derive(Clone, Copy)]
struct Entry {
    child: u32,
    t: f32,
}

/// Entries kept in place; a deeper stack spills to the heap. The unit tests keep few, so
/// that every walk they make spills.
const INLINE: usize = if cfg!(test) { 4 } else { 64 };

struct Stack {
    len: usize,
    items: [MaybeUninit<Entry>; INLINE],
    spill: Vec<Entry>,
}

impl Stack {
    #[inline(always)]
    fn new() -> Stack {
        Stack { len: 0, items: [MaybeUninit::uninit(); INLINE], spill: Vec::new() }
    }

    #[inline(always)]
    fn push(&mut self, e: Entry) {
        if self.len < INLINE {
            self.items[self.len].write(e);
            self.len += 1;
        } else {
            self.spill.push(e);
        }
    }

    #[inline(always)]
    fn pop(&mut self) -> Option<Entry> {
        if !self.spill.is_empty() {
            return self.spill.pop();
        }
        if self.len == 0 {
            return None;
        }
        self.len -= 1;
        // SAFETY: every slot below `len` was written by `push`.
        Some(unsafe { self.items[self.len].assume_init() })
    }
}

/// Primitives sharing one box, in groups of more than this, are built as one
/// (`Bvh8::build`); fewer cost PLOC little.
const SAME_BOX_GROUP: usize = 16;

/// The groups of more than `SAME_BOX_GROUP` primitives with bit-identical boxes, each in
/// index order, the groups in order of their first member.
fn same_box_groups(boxes: &[Aabb]) -> Vec<Vec<u32>> {
    let key = |b: &Aabb| {
        let (lo, hi) = (b.min.to_array(), b.max.to_array());
        [lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]].map(f32::to_bits)
    };
    let mut by_box: std::collections::HashMap<[u32; 6], Vec<u32>> = std::collections::HashMap::new();
    for (i, b) in boxes.iter().enumerate() {
        by_box.entry(key(b)).or_default().push(i as u32);
    }
    let mut groups: Vec<Vec<u32>> = by_box.into_values().filter(|g| g.len() > SAME_BOX_GROUP).collect();
    groups.sort_unstable_by_key(|g| g[0]);
    groups
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_rng;
    use crate::geometry::triangle::intersect_facing;
    use glam::vec3a;

    fn boxes(tris: &[[Vec3A; 3]]) -> Vec<Aabb> {
        tris.iter()
            .map(|&[a, b, c]| crate::geometry::accel::padded(Aabb::new(a.min(b).min(c), a.max(b).max(c))))
            .collect()
    }

    /// Random triangles: small ones anywhere, some flat in an axis, some repeated.
    fn soup(next: &mut impl FnMut() -> f32, n: usize) -> Vec<[Vec3A; 3]> {
        let mut tris = Vec::new();
        while tris.len() < n {
            let c = vec3a(next(), next(), next()) * 20.0 - 10.0;
            let mut t = [0; 3].map(|_| c + (vec3a(next(), next(), next()) - 0.5) * 2.0);
            if next() < 0.2 {
                let y = t[0].y;
                t.iter_mut().for_each(|p| p.y = y); // axis-aligned, as floors are
            }
            tris.push(t);
            if next() < 0.05 {
                tris.push(t); // a duplicate: equal distances
            }
        }
        tris
    }

    fn brute(tris: &[[Vec3A; 3]], o: Vec3A, d: Vec3A, tmax: f32, cull: bool) -> Option<f32> {
        let sr = ShearRay::new(o, d);
        let hit = |t: &[Vec3A; 3]| {
            if cull {
                intersect_facing::<true>(&sr, t[0], t[1], t[2], tmax)
            } else {
                intersect_facing::<false>(&sr, t[0], t[1], t[2], tmax)
            }
        };
        tris.iter().filter_map(|t| hit(t).map(|h| h.t)).min_by(f32::total_cmp)
    }

    /// Closest and any hits agree with testing every triangle, for random rays,
    /// axis-parallel ones and ones with negative zeros among them.
    #[test]
    fn walks_find_what_testing_every_triangle_finds() {
        let mut next = test_rng(0x0dd_b1a5);
        let tris = soup(&mut next, 3000);
        let bvh = MeshBvh::over_triangles(&tris, &boxes(&tris));
        let (mut hits, mut culled) = (0, 0);
        for k in 0..4000 {
            let o = vec3a(next(), next(), next()) * 30.0 - 15.0;
            let mut d = vec3a(next(), next(), next()) * 2.0 - 1.0;
            match k % 5 {
                0 => d.x = 0.0,
                1 => d = vec3a(-0.0, if d.y < 0.0 { -0.0 } else { 0.0 }, d.z),
                _ => {}
            }
            let tmax = if next() < 0.5 { f32::INFINITY } else { 12.0 };
            let ours = bvh.closest::<false>(o, d, tmax);
            let expect = brute(&tris, o, d, tmax, false);
            assert_eq!(ours.map(|h| h.0), expect, "o {o} d {d}");
            if let Some((t, id, b)) = ours {
                let [p0, p1, p2] = tris[id as usize];
                let p = p0 * b[0] + p1 * b[1] + p2 * b[2];
                assert!((p - (o + d * t)).length() < 1e-3, "triangle {id} is not where the hit is");
                hits += 1;
            }
            assert_eq!(bvh.occluded(o, d, tmax), expect.is_some());
            let front = bvh.closest::<true>(o, d, tmax).map(|h| h.0);
            assert_eq!(front, brute(&tris, o, d, tmax, true));
            culled += (front != expect) as u32;
        }
        assert!(hits > 500 && culled > 100, "{hits} hits, {culled} changed by culling");
    }

    /// A soup with groups of one triangle repeated thousands of times (which made the
    /// build quadratic) is walked as testing every triangle finds, and builds at once.
    #[test]
    fn triangles_repeated_thousands_of_times_build_at_once_and_walk_right() {
        let mut next = test_rng(0x5a_3e_b0);
        let mut tris = soup(&mut next, 500);
        let repeated = [tris[7], tris[300]];
        for k in 0..20_000 {
            tris.push(repeated[k % 2]);
        }
        // And one repeated 17 times, just past the group size, at the end.
        tris.extend(std::iter::repeat_n(tris[42], SAME_BOX_GROUP + 1));
        let groups = same_box_groups(&boxes(&tris));
        assert_eq!(groups.iter().map(Vec::len).collect::<Vec<_>>(), [10_001, SAME_BOX_GROUP + 2, 10_001]);
        let t0 = std::time::Instant::now();
        let bvh = MeshBvh::over_triangles(&tris, &boxes(&tris));
        eprintln!("built over {} triangles in {:?}", tris.len(), t0.elapsed());
        let mut hits = 0;
        for _ in 0..2000 {
            let o = vec3a(next(), next(), next()) * 30.0 - 15.0;
            // Half the rays aimed at a repeated triangle.
            let d = if next() < 0.5 {
                let t = repeated[(next() * 2.0) as usize % 2];
                ((t[0] + t[1] + t[2]) / 3.0 - o).normalize()
            } else {
                vec3a(next(), next(), next()) * 2.0 - 1.0
            };
            let ours = bvh.closest::<false>(o, d, f32::INFINITY).map(|h| h.0);
            assert_eq!(ours, brute(&tris, o, d, f32::INFINITY, false), "o {o} d {d}");
            assert_eq!(bvh.occluded(o, d, f32::INFINITY), ours.is_some());
            hits += ours.is_some() as u32;
        }
        assert!(hits > 1000, "{hits} hits");
    }

    #[test]
    fn a_single_triangle_is_a_tree() {
        let t = [[vec3a(0.0, 0.0, 0.0), vec3a(1.0, 0.0, 0.0), vec3a(0.0, 1.0, 0.0)]];
        let bvh = MeshBvh::over_triangles(&t, &boxes(&t));
        let h = bvh.closest::<false>(vec3a(0.25, 0.25, 2.0), vec3a(0.0, 0.0, -1.0), f32::INFINITY).unwrap();
        assert_eq!((h.0, h.1), (2.0, 0));
        assert!(bvh.closest::<false>(vec3a(0.25, 0.25, 2.0), vec3a(0.0, 0.0, 1.0), f32::INFINITY).is_none());
    }

    /// A ray with a NaN in it (a degenerate normalisation upstream) enters every box; the
    /// walk still ends, and finds nothing. (When empty slots led back to the root it never
    /// ended: the walk runs on a thread so that such a loop fails the test, not hangs it.)
    #[test]
    fn rays_with_nans_end_without_a_hit() {
        let (done, finished) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut next = test_rng(0xbad_f00d);
            let tris = soup(&mut next, 500);
            let bvh = MeshBvh::over_triangles(&tris, &boxes(&tris));
            let nan = f32::NAN;
            let rays =
                [(Vec3A::ZERO, vec3a(nan, 0.0, 1.0)), (Vec3A::splat(nan), Vec3A::Z), (Vec3A::ZERO, Vec3A::splat(nan))];
            let found = rays
                .map(|(o, d)| (bvh.closest::<false>(o, d, f32::INFINITY).is_some(), bvh.occluded(o, d, f32::INFINITY)));
            done.send(found).unwrap();
        });
        let found = finished.recv_timeout(std::time::Duration::from_secs(20)).expect("a walk did not end");
        assert_eq!(found, [(false, false); 3]);
    }

    /// The AVX2 node test (where built) gives the scalar one's mask and distances.
    #[test]
    fn node_test_lanes_match_the_scalar_test() {
        let mut next = test_rng(0x5ca1_ab1e);
        let tris = soup(&mut next, 2000);
        let bvh = MeshBvh::over_triangles(&tris, &boxes(&tris));
        for k in 0..500 {
            let o = vec3a(next(), next(), next()) * 30.0 - 15.0;
            let mut d = vec3a(next(), next(), next()) * 2.0 - 1.0;
            if k % 3 == 0 {
                d.z = 0.0;
            }
            let ray = NodeRay::new(o, d);
            for node in &bvh.nodes {
                let (m, n) = ray.enter(node, 9.0);
                let (ms, ns) = ray.enter_scalar(node, 9.0);
                assert_eq!(m, ms);
                assert_eq!(n.map(f32::to_bits), ns.map(f32::to_bits));
            }
        }
    }
}
