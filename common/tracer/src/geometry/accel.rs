//! The two-level acceleration structure. Each distinct mesh has one bottom-level BVH
//! (`bvh8::Bvh8`) in its own object space, shared by every instance of it; spheres are
//! instances of the unit sphere. The top level is a `Bvh8` over instance bounds, a leaf
//! an instance, and its leaf test carries each ray into instance space. Meshes that
//! no instance shares are flattened into one world-space mesh, which saves a level of
//! traversal and the per-ray transform where there is nothing to share.

use glam::{Affine3A, Mat3A, Vec2, Vec3, Vec3A};
use obvhs::aabb::Aabb;

use super::bvh8::{Bvh8, MeshBvh};
use super::sphere::intersect_unit;

/// Triangle geometry with its BVH (which keeps its own copy of the vertices, in leaf order).
#[derive(Debug)]
pub struct MeshGeometry {
    bvh: Option<MeshBvh>,
    pub positions: Vec<Vec3A>,
    pub triangles: Vec<[u32; 3]>,
    /// Per-vertex shading normals, present when any triangle is smooth-shaded.
    pub normals: Option<Vec<Vec3A>>,
    pub uvs: Option<Vec<Vec2>>,
    /// Per triangle: material index << 1 | smooth flag.
    pub tri_flags: Vec<u32>,
    /// Per triangle: its unit geometric normal, (p1 − p0) × (p2 − p0) normalised, read at
    /// every hit of an untransformed instance instead of computed: the cross product and
    /// the square root lay on the path from one hit to the next ray (4% of a scienceTree
    /// or bunny render). Three floats rather than an aligned four: 12 bytes a triangle.
    face_normals: Vec<Vec3>,
    pub bounds: Aabb,
}

impl MeshGeometry {
    pub fn new(
        positions: Vec<Vec3A>,
        triangles: Vec<[u32; 3]>,
        normals: Option<Vec<Vec3A>>,
        uvs: Option<Vec<Vec2>>,
        tri_flags: Vec<u32>,
    ) -> Self {
        let mut bounds = Aabb::empty();
        for p in &positions {
            bounds.extend(*p);
        }
        let bvh = (!triangles.is_empty()).then(|| {
            let corners: Vec<[Vec3A; 3]> = triangles.iter().map(|t| t.map(|i| positions[i as usize])).collect();
            let boxes: Vec<Aabb> =
                corners.iter().map(|&[a, b, c]| padded(Aabb::new(a.min(b).min(c), a.max(b).max(c)))).collect();
            MeshBvh::over_triangles(&corners, &boxes)
        });
        let face_normals = triangles
            .iter()
            .map(|t| {
                let [p0, p1, p2] = t.map(|i| positions[i as usize]);
                Vec3::from((p1 - p0).cross(p2 - p0).normalize_or(Vec3A::Z))
            })
            .collect();
        MeshGeometry { bvh, positions, triangles, normals, uvs, tri_flags, face_normals, bounds }
    }

    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// Bytes this mesh holds on the heap: its arrays and its BVH.
    pub fn heap_bytes(&self) -> usize {
        fn vec<T>(v: &[T]) -> usize {
            std::mem::size_of_val(v)
        }
        vec(&self.positions)
            + vec(&self.triangles)
            + self.normals.as_deref().map_or(0, vec)
            + self.uvs.as_deref().map_or(0, vec)
            + vec(&self.tri_flags)
            + vec(&self.face_normals)
            + self.bvh.as_ref().map_or(0, MeshBvh::heap_bytes)
    }

    /// Closest hit: (t, triangle index, barycentrics). With `CULL_BACK`, triangles the
    /// ray meets from behind (their geometric normal along the ray) are passed through.
    #[inline]
    fn closest<const CULL_BACK: bool>(&self, o: Vec3A, d: Vec3A, tmax: f32) -> Option<(f32, u32, [f32; 3])> {
        self.bvh.as_ref()?.closest::<CULL_BACK>(o, d, tmax)
    }

    #[inline]
    fn occluded(&self, o: Vec3A, d: Vec3A, tmax: f32) -> bool {
        self.bvh.as_ref().is_some_and(|b| b.occluded(o, d, tmax))
    }
}

#[derive(Debug, Clone, Copy)]
pub enum InstanceShape {
    Mesh(u32),
    Sphere,
}

/// One placement of a shape in the world.
#[derive(Debug, Clone)]
pub struct Instance {
    pub shape: InstanceShape,
    /// The material of the whole instance; `None` takes each triangle's own.
    pub material: Option<u32>,
    pub object_to_world: Affine3A,
    pub world_to_object: Affine3A,
    /// Inverse transpose of the linear part: carries normals to world space.
    pub normal_to_world: Mat3A,
    pub identity: bool,
    /// World-space translation over the shutter time [0, 1] (MotionBlur); the BVH bounds
    /// the whole sweep, so nothing is rebuilt per ray.
    pub motion: Vec3A,
    /// Where the unit shape sits in the object's own space (the space of the file's
    /// coordinates, before its Transformations): a sphere's radius and centre (spheres
    /// are unit spheres scaled and moved by them); 1 and 0 for meshes. Solid textures
    /// and bump maps work in object space.
    pub shape_scale: f32,
    pub shape_offset: Vec3A,
}

impl Instance {
    pub fn new(shape: InstanceShape, material: Option<u32>, object_to_world: Affine3A) -> Self {
        let identity = object_to_world == Affine3A::IDENTITY;
        Instance {
            shape,
            material,
            object_to_world,
            world_to_object: object_to_world.inverse(),
            normal_to_world: object_to_world.matrix3.inverse().transpose(),
            identity,
            motion: Vec3A::ZERO,
            shape_scale: 1.0,
            shape_offset: Vec3A::ZERO,
        }
    }

    pub fn with_shape_placement(mut self, scale: f32, offset: Vec3A) -> Self {
        self.shape_scale = scale;
        self.shape_offset = offset;
        self
    }

    pub fn with_motion(mut self, motion: Vec3A) -> Self {
        self.motion = motion;
        self
    }

    fn world_bounds(&self, object: &Aabb) -> Aabb {
        let mut out = Aabb::empty();
        for k in 0..8 {
            let c = Vec3A::new(
                if k & 1 == 0 { object.min.x } else { object.max.x },
                if k & 2 == 0 { object.min.y } else { object.max.y },
                if k & 4 == 0 { object.min.z } else { object.max.z },
            );
            let p = self.object_to_world.transform_point3a(c);
            out.extend(p);
            out.extend(p + self.motion);
        }
        out
    }
}

/// What the closest-hit query found; `surface` turns it into shading data.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f32,
    pub instance: u32,
    pub primitive: u32,
    /// The ray's time, for moving instances.
    pub time: f32,
    /// Barycentrics for triangles; the object-space hit point for spheres.
    pub local: [f32; 3],
}

/// A hit point in world space with its normals.
#[derive(Debug, Clone, Copy)]
pub struct SurfacePoint {
    pub p: Vec3A,
    /// Geometric normal, unit length, as the geometry is oriented (not flipped to the ray).
    pub ng: Vec3A,
    /// Shading normal, on the same side as `ng`.
    pub ns: Vec3A,
    pub material: u32,
}

#[derive(Debug)]
pub struct Accel {
    pub meshes: Vec<MeshGeometry>,
    pub instances: Vec<Instance>,
    /// Over the instances' bounds, a leaf an instance: each keeps its own box in its
    /// node, so that a ray tests only the instances whose boxes it enters (leaves of
    /// four traced the 100,000-tree forest 10–30% slower).
    tlas: Option<Bvh8<u32>>,
    pub bounds: Aabb,
}

impl Accel {
    pub fn new(meshes: Vec<MeshGeometry>, instances: Vec<Instance>) -> Self {
        let unit = Aabb::new(Vec3A::splat(-1.0), Vec3A::splat(1.0));
        // Instances of empty meshes have nothing to hit and stay out of the tree: their
        // bounds are the empty box (±inf), which a transform turns into NaN corners.
        let (ids, boxes): (Vec<u32>, Vec<Aabb>) = instances
            .iter()
            .enumerate()
            .filter_map(|(k, i)| {
                let object = match i.shape {
                    InstanceShape::Mesh(m) => &meshes[m as usize].bounds,
                    InstanceShape::Sphere => &unit,
                };
                let valid = object.min.cmple(object.max).all();
                valid.then(|| (k as u32, padded(i.world_bounds(object))))
            })
            .unzip();
        let mut bounds = Aabb::empty();
        for b in &boxes {
            bounds = bounds.union(b);
        }
        let tlas = (!boxes.is_empty()).then(|| Bvh8::build(&boxes, 1, |leaf| ids[leaf[0] as usize]));
        Accel { meshes, instances, tlas, bounds }
    }

    #[inline]
    fn to_local(inst: &Instance, o: Vec3A, d: Vec3A, time: f32) -> (Vec3A, Vec3A) {
        let o = if inst.motion == Vec3A::ZERO { o } else { o - inst.motion * time };
        if inst.identity {
            (o, d)
        } else {
            (inst.world_to_object.transform_point3a(o), inst.world_to_object.transform_vector3a(d))
        }
    }

    /// The closest hit on instance `index` for t in (0, tmax).
    #[inline(always)]
    fn hit_instance<const CULL_BACK: bool>(&self, index: u32, o: Vec3A, d: Vec3A, tmax: f32, time: f32) -> Option<Hit> {
        let inst = &self.instances[index as usize];
        let (lo, ld) = Self::to_local(inst, o, d, time);
        match inst.shape {
            InstanceShape::Sphere => intersect_unit(lo, ld, 0.0, tmax).map(|t| Hit {
                t,
                instance: index,
                primitive: 0,
                time,
                local: (lo + ld * t).to_array(),
            }),
            InstanceShape::Mesh(m) => self.meshes[m as usize]
                .closest::<CULL_BACK>(lo, ld, tmax)
                .map(|(t, primitive, b)| Hit { t, instance: index, primitive, time, local: b }),
        }
    }

    #[inline(always)]
    fn occludes(&self, index: u32, o: Vec3A, d: Vec3A, tmax: f32, time: f32) -> bool {
        let inst = &self.instances[index as usize];
        let (lo, ld) = Self::to_local(inst, o, d, time);
        match inst.shape {
            InstanceShape::Sphere => intersect_unit(lo, ld, 0.0, tmax).is_some(),
            InstanceShape::Mesh(m) => self.meshes[m as usize].occluded(lo, ld, tmax),
        }
    }

    /// The closest hit along o + t·d for t in (0, tmax). `d` need not be unit length;
    /// instance-space rays keep the world's t because their direction is not renormalised.
    pub fn closest(&self, o: Vec3A, d: Vec3A, tmax: f32) -> Option<Hit> {
        self.closest_at(o, d, tmax, 0.0)
    }

    /// `closest` for a ray at shutter time `time` in [0, 1].
    pub fn closest_at(&self, o: Vec3A, d: Vec3A, tmax: f32, time: f32) -> Option<Hit> {
        self.closest_impl::<false>(o, d, tmax, time)
    }

    /// The closest hit of a ray `depth` bounces from the camera: a camera ray's
    /// (`camera_hit`) at depth 0, any face's after.
    #[inline]
    pub fn hit_at_depth(&self, o: Vec3A, d: Vec3A, depth: u32, time: f32) -> Option<Hit> {
        if depth == 0 {
            self.camera_hit(o, d, time)
        } else {
            self.closest_at(o, d, f32::INFINITY, time)
        }
    }

    /// The closest hit of a camera ray: triangles seen from behind are culled, as the
    /// course's tracers cull them (2021/cornellbox_boxes_dynamic closes its box with a
    /// front wall that faces inwards; seen from the camera, outside, it is a back face,
    /// and without culling it would hide the whole room). Spheres are never culled.
    pub fn camera_hit(&self, o: Vec3A, d: Vec3A, time: f32) -> Option<Hit> {
        self.closest_impl::<true>(o, d, f32::INFINITY, time)
    }

    #[inline(always)]
    fn closest_impl<const CULL_BACK: bool>(&self, o: Vec3A, d: Vec3A, tmax: f32, time: f32) -> Option<Hit> {
        let tlas = self.tlas.as_ref()?;
        // One instance (the common flattened scene): no top level to walk.
        if self.instances.len() == 1 {
            return self.hit_instance::<CULL_BACK>(0, o, d, tmax, time);
        }
        let hit = tlas.walk::<false, _>(o, d, tmax, |&id, tmax| {
            self.hit_instance::<CULL_BACK>(id, o, d, tmax, time).map(|h| (h.t, h))
        });
        hit.map(|(_, h)| h)
    }

    /// Whether anything lies along o + t·d for t in (0, tmax); stops at the first hit.
    pub fn occluded(&self, o: Vec3A, d: Vec3A, tmax: f32) -> bool {
        self.occluded_at(o, d, tmax, 0.0)
    }

    /// `occluded` for a ray at shutter time `time` in [0, 1].
    pub fn occluded_at(&self, o: Vec3A, d: Vec3A, tmax: f32, time: f32) -> bool {
        let Some(tlas) = self.tlas.as_ref() else {
            return false;
        };
        if self.instances.len() == 1 {
            return self.occludes(0, o, d, tmax, time);
        }
        let hit =
            tlas.walk::<true, _>(o, d, tmax, |&id, tmax| self.occludes(id, o, d, tmax, time).then_some((0.0, ())));
        hit.is_some()
    }

    /// World-space position, normals, uv and material of a hit.
    pub fn surface(&self, hit: &Hit) -> SurfacePoint {
        let inst = &self.instances[hit.instance as usize];
        match inst.shape {
            InstanceShape::Sphere => {
                // Project onto the sphere: exact in object space, whatever t's rounding.
                let local = Vec3A::from_array(hit.local).normalize_or(Vec3A::Z);
                let p = inst.object_to_world.transform_point3a(local) + inst.motion * hit.time;
                let ng = (inst.normal_to_world * local).normalize_or(Vec3A::Z);
                SurfacePoint { p, ng, ns: ng, material: inst.material.unwrap_or(0) }
            }
            InstanceShape::Mesh(m) => {
                let g = &self.meshes[m as usize];
                let tri = g.triangles[hit.primitive as usize];
                let [b0, b1, b2] = hit.local;
                let [p0, p1, p2] = tri.map(|i| g.positions[i as usize]);
                let local = p0 * b0 + p1 * b1 + p2 * b2;
                let to_world = |n: Vec3A| {
                    if inst.identity {
                        n.normalize_or(Vec3A::Z)
                    } else {
                        (inst.normal_to_world * n).normalize_or(Vec3A::Z)
                    }
                };
                let ng = if inst.identity {
                    Vec3A::from(g.face_normals[hit.primitive as usize])
                } else {
                    to_world((p1 - p0).cross(p2 - p0))
                };
                let flags = g.tri_flags[hit.primitive as usize];
                let ns = match (&g.normals, flags & 1) {
                    (Some(n), 1) => {
                        let s = n[tri[0] as usize] * b0 + n[tri[1] as usize] * b1 + n[tri[2] as usize] * b2;
                        let s = to_world(s);
                        if s.dot(ng) < 0.0 {
                            -s
                        } else {
                            s
                        }
                    }
                    _ => ng,
                };
                let p = if inst.identity { local } else { inst.object_to_world.transform_point3a(local) };
                let p = p + inst.motion * hit.time;
                SurfacePoint { p, ng, ns, material: inst.material.unwrap_or(flags >> 1) }
            }
        }
    }

    /// Texture coordinates and world-space derivatives dp/du, dp/dv of a hit, for
    /// textured materials only (untextured shading never pays for them). Triangles
    /// interpolate their vertices' uv (zero without any); spheres use the course's
    /// spherical coordinates. Where uv is degenerate the derivatives are left zero.
    pub fn texture_point(&self, hit: &Hit, sp: &SurfacePoint) -> TexPoint {
        let inst = &self.instances[hit.instance as usize];
        let to_world = |v: Vec3A| if inst.identity { v } else { inst.object_to_world.matrix3 * v };
        let (uv, dpdu, dpdv, n_object, p_object) = match inst.shape {
            InstanceShape::Sphere => {
                let l = Vec3A::from_array(hit.local).normalize_or(Vec3A::Z);
                let tau = std::f32::consts::TAU;
                let rho = (l.x * l.x + l.z * l.z).sqrt();
                let dpdu = Vec3A::new(l.z, 0.0, -l.x) * tau;
                let dpdv = if rho > 1e-6 {
                    Vec3A::new(l.y * l.x / rho, -rho, l.y * l.z / rho) * std::f32::consts::PI
                } else {
                    Vec3A::ZERO
                };
                (sphere_uv(l), to_world(dpdu), to_world(dpdv), l, inst.shape_offset + l * inst.shape_scale)
            }
            InstanceShape::Mesh(m) => {
                let g = &self.meshes[m as usize];
                let tri = g.triangles[hit.primitive as usize];
                let [p0, p1, p2] = tri.map(|i| g.positions[i as usize]);
                let (e1, e2) = (p1 - p0, p2 - p0);
                let n_object = e1.cross(e2).normalize_or(Vec3A::Z);
                let [b0, b1, b2] = hit.local;
                let p_object = p0 * b0 + p1 * b1 + p2 * b2;
                match &g.uvs {
                    None => (Vec2::ZERO, Vec3A::ZERO, Vec3A::ZERO, n_object, p_object),
                    Some(uvs) => {
                        let [t0, t1, t2] = tri.map(|i| uvs[i as usize]);
                        let uv = t0 * b0 + t1 * b1 + t2 * b2;
                        let (d1, d2) = (t1 - t0, t2 - t0);
                        let det = d1.x * d2.y - d1.y * d2.x;
                        if det.abs() < 1e-20 {
                            (uv, Vec3A::ZERO, Vec3A::ZERO, n_object, p_object)
                        } else {
                            let inv = 1.0 / det;
                            let dpdu = (e1 * d2.y - e2 * d1.y) * inv;
                            let dpdv = (e2 * d1.x - e1 * d2.x) * inv;
                            (uv, to_world(dpdu), to_world(dpdv), n_object, p_object)
                        }
                    }
                }
            }
        };
        // On the side of the world normal, scaled as the object's transformation scales it.
        let up = to_world(n_object) / inst.shape_scale;
        let up = if up.dot(sp.ng) < 0.0 { -up } else { up };
        let gradient_to_world = if inst.identity { Mat3A::IDENTITY } else { inst.normal_to_world * inst.shape_scale };
        TexPoint { uv, p: p_object, dpdu, dpdv, n: sp.ns, up, gradient_to_world }
    }

    /// Triangles stored: each mesh once, however many instances place it.
    pub fn triangle_count(&self) -> usize {
        self.meshes.iter().map(MeshGeometry::triangle_count).sum()
    }

    /// Bytes the acceleration structure holds: meshes once each, plus per instance its
    /// placement and the top level's share.
    pub fn heap_bytes(&self) -> usize {
        self.meshes.iter().map(MeshGeometry::heap_bytes).sum::<usize>() + self.instance_bytes()
    }

    /// Bytes for the placements alone: the instances and the top level over them.
    pub fn instance_bytes(&self) -> usize {
        std::mem::size_of_val(self.instances.as_slice()) + self.tlas.as_ref().map_or(0, Bvh8::heap_bytes)
    }

    /// Triangles in the scene, every instance expanded.
    pub fn instanced_triangle_count(&self) -> u64 {
        self.instances
            .iter()
            .map(|i| match i.shape {
                InstanceShape::Mesh(m) => self.meshes[m as usize].triangle_count() as u64,
                InstanceShape::Sphere => 0,
            })
            .sum()
    }
}

/// Spherical coordinates of an object-space point on the unit sphere, as the course
/// maps textures onto spheres: u from the azimuth about y, v from the polar angle.
pub fn sphere_uv(local: Vec3A) -> Vec2 {
    Vec2::new(
        (-local.z).atan2(local.x) * 0.5 / std::f32::consts::PI + 0.5,
        local.y.clamp(-1.0, 1.0).acos() / std::f32::consts::PI,
    )
}

/// A box grown by a few ulps of its coordinates: the BVH's slab tests round, and a flat
/// box (an axis-aligned face) or a ray through a shared edge would otherwise be culled by
/// the node test even though the watertight triangle test hits.
pub(crate) fn padded(b: Aabb) -> Aabb {
    let mag = b.min.abs().max(b.max.abs()).max_element();
    let pad = Vec3A::splat(mag * 1e-6 + f32::MIN_POSITIVE * 1e3) + (b.max - b.min) * 1e-6;
    Aabb::new(b.min - pad, b.max + pad)
}

/// Area-weighted vertex normals, for smooth shading where the file gives none (or NaNs).
pub fn vertex_normals(positions: &[Vec3A], triangles: &[[u32; 3]]) -> Vec<Vec3A> {
    let mut n = vec![Vec3A::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let f = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += f;
        }
    }
    n.iter().map(|v| v.normalize_or_zero()).collect()
}

/// Where a texture is looked up: the hit's texture coordinates, its position in the
/// object's own space (for solid textures, which so stay on a moving or transformed
/// object) and the surface's world-space derivatives along u and v (for normal and bump
/// maps), with the shading normal they perturb.
#[derive(Debug, Clone, Copy)]
pub struct TexPoint {
    pub uv: Vec2,
    pub p: Vec3A,
    pub dpdu: Vec3A,
    pub dpdv: Vec3A,
    /// Unit shading normal, on the side the geometry faces.
    pub n: Vec3A,
    /// The object-space unit normal carried to world space by the object's own
    /// transformation (not normalised): the direction and scale of a bump map's
    /// displacement, so that bumps keep their depth relative to the object however it
    /// is scaled.
    pub up: Vec3A,
    /// Carries an object-space gradient (of a solid bump map) to world space: the inverse
    /// transpose of the object's transformation.
    pub gradient_to_world: Mat3A,
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{vec3a, Vec3};

    fn cube() -> MeshGeometry {
        // A closed unit cube, 12 triangles sharing edges and vertices.
        let p: Vec<Vec3A> =
            (0..8).map(|k| vec3a((k & 1) as f32, ((k >> 1) & 1) as f32, ((k >> 2) & 1) as f32)).collect();
        let quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]];
        let mut tris = Vec::new();
        for q in quads {
            tris.push([q[0], q[1], q[2]]);
            tris.push([q[0], q[2], q[3]]);
        }
        let flags = vec![0; tris.len()];
        MeshGeometry::new(p, tris, None, None, flags)
    }

    #[test]
    fn camera_rays_pass_through_back_faces_and_other_rays_do_not() {
        // One triangle facing +z, and a moving instance of it behind, facing -z.
        let tri = || {
            MeshGeometry::new(
                vec![vec3a(-1.0, -1.0, 0.0), vec3a(1.0, -1.0, 0.0), vec3a(0.0, 1.0, 0.0)],
                vec![[0, 1, 2]],
                None,
                None,
                vec![0],
            )
        };
        let flipped = Affine3A::from_translation(glam::Vec3::new(0.0, 0.0, -2.0))
            * Affine3A::from_rotation_y(std::f32::consts::PI);
        let accel = Accel::new(
            vec![tri()],
            vec![
                Instance::new(InstanceShape::Mesh(0), None, Affine3A::IDENTITY),
                Instance::new(InstanceShape::Mesh(0), None, flipped),
            ],
        );
        // From +z: the first triangle faces the ray.
        let front = accel.camera_hit(vec3a(0.0, 0.0, 5.0), -Vec3A::Z, 0.0).unwrap();
        assert_eq!((front.instance, front.t), (0, 5.0));
        // From -z: the flipped copy faces the ray; the first one is seen from behind.
        let o = vec3a(0.0, 0.0, -5.0);
        assert_eq!(accel.camera_hit(o, Vec3A::Z, 0.0).unwrap().instance, 1);
        let o = vec3a(0.0, 0.0, -1.0);
        assert!(accel.camera_hit(o, Vec3A::Z, 0.0).is_none(), "a back face stopped a camera ray");
        assert_eq!(accel.closest(o, Vec3A::Z, f32::INFINITY).unwrap().instance, 0);
    }

    #[test]
    fn rays_with_negative_zero_components_still_hit() {
        let accel = Accel::new(
            vec![cube()],
            vec![
                Instance::new(InstanceShape::Mesh(0), None, Affine3A::IDENTITY),
                Instance::new(InstanceShape::Mesh(0), None, Affine3A::from_translation(glam::Vec3::new(5.0, 0.0, 0.0))),
            ],
        );
        for d in [vec3a(0.0, 0.0, -1.0), vec3a(-0.0, -0.0, -1.0), vec3a(-0.0, 0.0, -1.0)] {
            assert!(accel.closest(vec3a(0.1, 0.2, 5.0), d, f32::INFINITY).is_some(), "missed along {d:?}");
            assert!(accel.occluded(vec3a(0.1, 0.2, 5.0), d, f32::INFINITY), "not occluded along {d:?}");
        }
    }

    #[test]
    fn rays_through_cube_edges_and_vertices_never_leak() {
        let accel = Accel::new(vec![cube()], vec![Instance::new(InstanceShape::Mesh(0), Some(0), Affine3A::IDENTITY)]);
        let mut s = 0x9e37_79b9_7f4a_7c15_u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let edge_points = |r: f32, k: usize| -> Vec3A {
            // A point on one of the cube's 12 edges or 8 vertices.
            let mut c = [(k & 1) as f32, ((k >> 1) & 1) as f32, ((k >> 2) & 1) as f32];
            if k < 12 {
                c[k % 3] = r;
            }
            Vec3A::from_array(c)
        };
        for i in 0..20000 {
            let target = edge_points(rnd(), i % 20);
            // From outside, through the edge point into the inside: the first hit must be
            // at the edge, not at the far wall.
            let inside = vec3a(0.1 + 0.8 * rnd(), 0.1 + 0.8 * rnd(), 0.1 + 0.8 * rnd());
            let o = target + (target - inside) * (1.0 + 2.0 * rnd());
            let dir = (inside - o).normalize();
            let h = accel.closest(o, dir, f32::INFINITY);
            let expect = (target - o).length();
            assert!(h.is_some_and(|h| (h.t - expect).abs() < 1e-4), "leak from outside: o={o} d={dir} {h:?}");
            // From inside: every ray hits a wall.
            let d = (target - inside).normalize();
            assert!(accel.closest(inside, d, f32::INFINITY).is_some(), "leak from inside: o={inside} d={d}");
            assert!(accel.occluded(inside, d, f32::INFINITY));
        }
    }

    #[test]
    fn instances_share_geometry_and_transform_rays() {
        let m = Affine3A::from_scale_rotation_translation(
            Vec3::splat(2.0),
            glam::Quat::from_rotation_y(0.5),
            Vec3::new(10.0, 0.0, 0.0),
        );
        let accel = Accel::new(
            vec![cube()],
            vec![
                Instance::new(InstanceShape::Mesh(0), Some(0), Affine3A::IDENTITY),
                Instance::new(InstanceShape::Mesh(0), Some(1), m),
            ],
        );
        assert_eq!(accel.meshes.len(), 1);
        let center = m.transform_point3a(vec3a(0.5, 0.5, 0.5));
        let o = center + vec3a(0.0, 10.0, 0.0);
        let h = accel.closest(o, vec3a(0.0, -1.0, 0.0), f32::INFINITY).unwrap();
        assert_eq!(h.instance, 1);
        let sp = accel.surface(&h);
        assert!((sp.p.y - 2.0).abs() < 1e-4, "top face of the scaled cube at y=2: {}", sp.p);
        assert!((sp.ng.dot(vec3a(0.0, 1.0, 0.0)).abs() - 1.0).abs() < 1e-5);
        assert_eq!(sp.material, 1);
    }

    /// An instance of an empty mesh (a PLY without faces, `<Faces/>`) sits beside real
    /// ones: it stays out of the top level (its empty box would turn NaN under a
    /// rotation, found by fuzzing the scene reader), and the others are still hit.
    #[test]
    fn instances_of_empty_meshes_are_left_out_of_the_top_level() {
        let empty = MeshGeometry::new(vec![], vec![], None, None, vec![]);
        let rot = Affine3A::from_rotation_y(0.7);
        let accel = Accel::new(
            vec![empty, cube()],
            vec![
                Instance::new(InstanceShape::Mesh(0), Some(0), rot),
                Instance::new(InstanceShape::Mesh(1), Some(1), Affine3A::IDENTITY),
                Instance::new(InstanceShape::Mesh(0), Some(0), Affine3A::from_translation(Vec3::X)),
            ],
        );
        assert!(accel.bounds.min.is_finite() && accel.bounds.max.is_finite(), "{:?}", accel.bounds);
        let h = accel.closest(vec3a(0.5, 0.5, 5.0), vec3a(0.0, 0.0, -1.0), f32::INFINITY).unwrap();
        assert_eq!(h.instance, 1, "the cube keeps its own index");
        assert!(accel.closest(vec3a(5.0, 5.0, 5.0), vec3a(0.0, 0.0, -1.0), f32::INFINITY).is_none());
    }

    /// The top level finds what testing every instance finds: 400 spheres and boxes
    /// scattered, scaled and rotated, and random rays (some axis-parallel).
    #[test]
    fn the_top_level_finds_what_testing_every_instance_finds() {
        let mut next = crate::geometry::test_rng(0x7_1a5);
        let instances: Vec<Instance> = (0..400)
            .map(|k| {
                let m = Affine3A::from_scale_rotation_translation(
                    Vec3::splat(1.0 + 2.0 * next()),
                    glam::Quat::from_rotation_y(next() * 6.0),
                    Vec3::new(next(), next(), next()) * 40.0 - 20.0,
                );
                let shape = if k % 2 == 0 { InstanceShape::Sphere } else { InstanceShape::Mesh(0) };
                Instance::new(shape, Some(0), m)
            })
            .collect();
        let accel = Accel::new(vec![cube()], instances);
        let mut hits = 0;
        for k in 0..3000 {
            let o = vec3a(next(), next(), next()) * 60.0 - 30.0;
            let mut d = vec3a(next(), next(), next()) * 2.0 - 1.0;
            if k % 4 == 0 {
                d.y = 0.0;
            }
            let tmax = if k % 3 == 0 { 15.0 } else { f32::INFINITY };
            let expect = (0..accel.instances.len() as u32)
                .filter_map(|i| accel.hit_instance::<false>(i, o, d, tmax, 0.0))
                .min_by(|a, b| a.t.total_cmp(&b.t));
            let found = accel.closest(o, d, tmax);
            assert_eq!(found.map(|h| (h.instance, h.t)), expect.map(|h| (h.instance, h.t)), "o {o} d {d}");
            assert_eq!(accel.occluded(o, d, tmax), expect.is_some());
            hits += found.is_some() as u32;
        }
        assert!(hits > 600, "{hits} hits");
    }

    #[test]
    fn moving_instances_are_hit_where_they_are_at_the_ray_time() {
        let moving =
            Instance::new(InstanceShape::Sphere, Some(0), Affine3A::IDENTITY).with_motion(vec3a(10.0, 0.0, 0.0));
        let still =
            Instance::new(InstanceShape::Sphere, Some(1), Affine3A::from_translation(Vec3::new(0.0, 50.0, 0.0)));
        let accel = Accel::new(vec![], vec![moving, still]);
        let (o, d) = (vec3a(10.0, 0.0, 5.0), vec3a(0.0, 0.0, -1.0));
        assert!(accel.closest_at(o, d, f32::INFINITY, 0.0).is_none());
        let h = accel.closest_at(o, d, f32::INFINITY, 1.0).expect("the sphere has moved into the ray");
        assert!((accel.surface(&h).p - vec3a(10.0, 0.0, 1.0)).length() < 1e-4);
        assert!(accel.occluded_at(o, d, f32::INFINITY, 0.5) == accel.closest_at(o, d, f32::INFINITY, 0.5).is_some());
    }

    #[test]
    fn texture_frames_follow_the_transformation() {
        // A unit quad in z = 0 with u along +x and v along +y, rotated 90° about z
        // (u now runs along world +y), scaled by 3 and mirrored in x.
        let p = vec![vec3a(0.0, 0.0, 0.0), vec3a(1.0, 0.0, 0.0), vec3a(1.0, 1.0, 0.0), vec3a(0.0, 1.0, 0.0)];
        let uv = vec![Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0), Vec2::new(1.0, 1.0), Vec2::new(0.0, 1.0)];
        let quad = MeshGeometry::new(p, vec![[0, 1, 2], [0, 2, 3]], None, Some(uv), vec![0, 0]);
        let m = Affine3A::from_scale(Vec3::new(-1.0, 1.0, 1.0))
            * Affine3A::from_rotation_z(std::f32::consts::FRAC_PI_2)
            * Affine3A::from_scale(Vec3::splat(3.0));
        let accel = Accel::new(vec![quad], vec![Instance::new(InstanceShape::Mesh(0), Some(0), m)]);
        let target = m.transform_point3a(vec3a(0.25, 0.5, 0.0));
        let h = accel.closest(target + Vec3A::Z * 5.0, -Vec3A::Z, f32::INFINITY).unwrap();
        let sp = accel.surface(&h);
        let at = accel.texture_point(&h, &sp);
        assert!((at.uv - Vec2::new(0.25, 0.5)).length() < 1e-5, "{}", at.uv);
        assert!((at.dpdu - vec3a(0.0, 3.0, 0.0)).length() < 1e-4, "dp/du {}", at.dpdu);
        assert!((at.dpdv - vec3a(3.0, 0.0, 0.0)).length() < 1e-4, "dp/dv {}", at.dpdv);
        // The object-space point stays in the file's coordinates.
        assert!((at.p - vec3a(0.25, 0.5, 0.0)).length() < 1e-5);
        assert!((at.up.length() - 3.0).abs() < 1e-4 && at.up.dot(sp.ns) > 0.0);
    }

    #[test]
    fn ellipsoid_normals_use_the_inverse_transpose() {
        let m = Affine3A::from_scale(Vec3::new(4.0, 1.0, 1.0));
        let accel = Accel::new(vec![], vec![Instance::new(InstanceShape::Sphere, Some(0), m)]);
        let d = vec3a(-1.0, -1.0, 0.0).normalize();
        let h = accel.closest(vec3a(2.0, 0.866_025_4, 0.0) - d * 5.0, d, f32::INFINITY).unwrap();
        let sp = accel.surface(&h);
        // On x²/16 + y² = 1 the normal is ∝ (x/16, y).
        let expect = vec3a(sp.p.x / 16.0, sp.p.y, 0.0).normalize();
        assert!(sp.ng.dot(expect) > 0.9999, "{} vs {}", sp.ng, expect);
        // A camera inside a sphere sees its inside.
        assert!(accel.closest(Vec3A::ZERO, vec3a(0.0, 1.0, 0.0), f32::INFINITY).is_some());
    }
}
