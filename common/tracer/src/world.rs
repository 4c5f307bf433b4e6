//! Scene building: `SceneDesc` → the immutable `World` the tracer renders. Materials and
//! lights become render types, meshes become BVHs (one per distinct mesh), and nothing
//! after this point looks anything up by name or id.

use glam::{Affine3A, Mat4, Vec3, Vec3A};
use std::collections::{HashMap, HashSet};

use crate::camera::Camera;
use crate::envmap::{sanitize, EnvMap};
use crate::geometry::accel::{vertex_normals, Accel, Hit, Instance, InstanceShape, MeshGeometry, SurfacePoint};
use crate::image::HdrImage;
use crate::lights::{Light, TriangleLight};
use crate::scene::desc::{DecalMode, MeshDesc, SceneDesc, TextureSource};
use crate::scene::error::SceneError;
use crate::scene::image_cost::{check_image_budget, DEFAULT_MAX_TEXTURE_MB};
use crate::texture::{TexImage, Texture, Textures};
use std::sync::Arc;

use crate::material::Material;

/// Everything a render needs, immutable and shared by all threads.
#[derive(Debug)]
pub struct World {
    pub accel: Accel,
    pub materials: Vec<Material>,
    pub lights: Vec<Light>,
    /// Per material, the index in `lights` of the object light that emits with it
    /// (`NO_LIGHT` for the rest): what a bounce ray that hits an emitter weighs itself
    /// against.
    pub light_of_material: Vec<u32>,
    /// The environment light: escaping rays' radiance, and a light sampled per shading point.
    pub env: Option<EnvMap>,
    pub textures: Textures,
    /// Whether anything moves: only then does each camera sample draw a shutter time.
    pub has_motion: bool,
    pub ambient: Vec3A,
    pub background: Vec3A,
    pub max_depth: u32,
    pub shadow_epsilon: f32,
    pub cameras: Vec<Camera>,
    /// Where the world's frame sits in the file's coordinates.
    pub frame: WorldFrame,
    /// What building found and skipped or repaired (the scene's own warnings are
    /// `SceneDesc::warnings`).
    pub warnings: Vec<String>,
}

/// The frame the world is built in: the file's coordinates moved so that the first
/// camera is at the origin, and scaled by a power of two so that the scene spans at
/// least `MIN_EXTENT` units. Both keep hit points precise: far from the file's origin,
/// coordinates would round to the ulps of their distance from it; and any absolute
/// threshold (a BVH walk that skips boxes nearer than 1e-4, as obvhs' own does) would
/// eat small scenes. A power of two changes no bit of any number's mantissa, so the image of a
/// scene that needs no scaling is the same bit for bit (the stability suite checks it).
/// Lights, epsilons, absorption and lenses are converted with the geometry
/// (`SceneDesc::relocated`), so radiance is unchanged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldFrame {
    /// The file's point that is the world's origin.
    pub origin: Vec3,
    /// World units per file unit: a power of two, at least 1.
    pub scale: f32,
}

/// `World::light_of_material` for a material that no light emits with.
pub const NO_LIGHT: u32 = u32::MAX;

/// The extent, in world units, below which the world is scaled up.
pub const MIN_EXTENT: f32 = 1024.0;

impl WorldFrame {
    fn of(desc: &SceneDesc) -> WorldFrame {
        let origin = desc.cameras.first().map_or(Vec3::ZERO, |c| c.position);
        let extent = scene_extent(desc);
        let scale = if extent.is_finite() && extent > 0.0 && extent < MIN_EXTENT {
            // At most 2^60: beyond it the scene is degenerate, not small.
            2f32.powi(((MIN_EXTENT / extent).log2().ceil() as i32).clamp(0, 60))
        } else {
            1.0
        };
        WorldFrame { origin, scale }
    }

    /// File coordinates → world coordinates.
    pub fn matrix(&self) -> Mat4 {
        Mat4::from_scale(Vec3::splat(self.scale)) * Mat4::from_translation(-self.origin)
    }

    /// The translation of `SceneDesc::relocated` that puts a file point into the world.
    fn offset(&self) -> Vec3 {
        -self.origin * self.scale
    }

    /// A world point back in the file's coordinates.
    pub fn to_file(&self, p: Vec3A) -> Vec3 {
        Vec3::from(p) / self.scale + self.origin
    }
}

/// The largest side of the box around every object, in file units (the boxes of
/// transformed objects are their transformed corners: an over-estimate is harmless).
fn scene_extent(desc: &SceneDesc) -> f32 {
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    let mut add_box = |m: &Mat4, a: Vec3, b: Vec3| {
        for i in 0..8 {
            let c = Vec3::new(
                if i & 1 == 0 { a.x } else { b.x },
                if i & 2 == 0 { a.y } else { b.y },
                if i & 4 == 0 { a.z } else { b.z },
            );
            let p = m.transform_point3(c);
            lo = lo.min(p);
            hi = hi.max(p);
        }
    };
    let local: Vec<(Vec3, Vec3)> = desc
        .meshes
        .iter()
        .map(|m| {
            m.positions
                .iter()
                .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(a, b), &p| (a.min(p), b.max(p)))
        })
        .collect();
    for (m, &(a, b)) in desc.meshes.iter().zip(&local) {
        if a.x <= b.x {
            add_box(&m.transform, a, b);
            add_box(&m.transform, a + m.motion, b + m.motion);
        }
    }
    for i in &desc.instances {
        let (a, b) = local[i.mesh];
        if a.x <= b.x {
            add_box(&i.transform, a, b);
        }
    }
    for s in &desc.spheres {
        let r = Vec3::splat(s.radius.abs());
        add_box(&s.transform, s.center - r, s.center + r);
    }
    (hi - lo).max_element()
}

fn affine(m: &Mat4) -> Affine3A {
    Affine3A::from_mat4(*m)
}

impl World {
    /// Builds the world; a scene that uses a feature not rendered yet is an error naming it.
    pub fn build(desc: &SceneDesc) -> Result<World, SceneError> {
        Self::build_within(desc, DEFAULT_MAX_TEXTURE_MB << 20)
    }

    /// `build`, refusing (before decoding any) images that take more than
    /// `image_budget` bytes decoded in all (`image_cost`).
    pub fn build_within(desc: &SceneDesc, image_budget: u64) -> Result<World, SceneError> {
        if !desc.unsupported.is_empty() {
            return Err(SceneError::Unsupported { file: desc.file.clone(), feature: desc.unsupported.join("; ") });
        }
        check_image_budget(desc, image_budget)?;
        Self::build_inner(desc, Vec::new())
    }

    /// Builds the world without the features not rendered yet, each listed in the
    /// warnings: for benchmarks of geometry and traversal, never for images.
    pub fn build_without_unsupported(desc: &SceneDesc) -> Result<World, SceneError> {
        let dropped = desc.unsupported.iter().map(|u| format!("not rendered: {u}")).collect();
        Self::build_inner(desc, dropped)
    }

    fn build_inner(desc: &SceneDesc, extra_warnings: Vec<String>) -> Result<World, SceneError> {
        // The description's own warnings stay with it (`SceneDesc::warnings`); these are
        // what building finds.
        let mut warnings = extra_warnings;
        let frame = WorldFrame::of(desc);
        let mut materials: Vec<Material> = desc
            .materials
            .iter()
            .map(|m| Material {
                kind: m.kind,
                brdf: m.brdf,
                ambient: m.ambient.into(),
                diffuse: m.diffuse.into(),
                specular: m.specular.into(),
                phong_exponent: m.phong_exponent,
                mirror: m.mirror.into(),
                eta: m.refraction_index,
                k: m.absorption_index,
                absorption: Vec3A::from(m.absorption_coefficient) / frame.scale,
                roughness: m.roughness,
                emission: Vec3A::ZERO,
                textures: (0, 0),
            })
            .collect();
        let mut textures = build_textures(desc, &mut warnings)?;
        let mut textured = TexturedMaterials::default();
        let mut material_of =
            |material: usize, list: &[usize]| -> usize { textured.material_for(&mut materials, material, list) };
        let mesh_materials: Vec<usize> = desc.meshes.iter().map(|m| material_of(m.material, &m.textures)).collect();
        let instance_materials: Vec<usize> =
            desc.instances.iter().map(|i| material_of(i.material, &i.textures)).collect();
        let sphere_materials: Vec<usize> = desc.spheres.iter().map(|s| material_of(s.material, &s.textures)).collect();
        textures.lists = textured.lists;
        // An object light shades with a copy of its material that emits its radiance.
        let mut emitting = |material: usize, emission: Vec3| -> usize {
            if emission == Vec3::ZERO {
                return material;
            }
            let mut m = materials[material];
            m.emission = emission.into();
            materials.push(m);
            materials.len() - 1
        };
        let mesh_materials: Vec<usize> =
            desc.meshes.iter().zip(mesh_materials).map(|(m, i)| emitting(i, m.emission)).collect();
        let sphere_materials: Vec<usize> =
            desc.spheres.iter().zip(sphere_materials).map(|(s, i)| emitting(i, s.emission)).collect();
        let mut lights: Vec<Light> =
            desc.lights.iter().map(|l| Light::new(&l.relocated(frame.offset(), frame.scale))).collect();

        // A mesh keeps its own BVH and instance when something shares it, it moves, or a
        // texture works in its own space (solid textures, bump maps).
        let textured_in_object_space = |m: &MeshDesc| {
            m.textures.iter().any(|&t| {
                let t = &desc.textures[t];
                t.decal == DecalMode::BumpNormal || !matches!(t.source, TextureSource::Image { .. })
            })
        };
        let shared: HashSet<usize> = desc
            .instances
            .iter()
            .map(|i| i.mesh)
            .chain(
                desc.meshes
                    .iter()
                    .enumerate()
                    .filter(|(_, m)| m.motion != Vec3::ZERO || textured_in_object_space(m))
                    .map(|(i, _)| i),
            )
            .collect();
        let to_origin = frame.matrix();
        let mut light_of_material = vec![NO_LIGHT; materials.len()];
        for (m, &material) in desc.meshes.iter().zip(&mesh_materials).filter(|(m, _)| m.emission != Vec3::ZERO) {
            let xf = affine(&(to_origin * m.transform));
            let triangles =
                m.triangles.iter().map(|t| t.map(|i| xf.transform_point3a(m.positions[i as usize].into()))).collect();
            match TriangleLight::new(triangles, m.emission.into()) {
                Some(l) => {
                    light_of_material[material] = lights.len() as u32;
                    lights.push(Light::Mesh(Arc::new(l)));
                }
                None => warnings.push(format!("light mesh {}: its faces have no area, so it lights nothing", m.id)),
            }
        }
        let mut meshes = Vec::new();
        let mut instances = Vec::new();
        // Meshes that no instance shares: flattened into one world-space mesh.
        let flat: Vec<(&MeshDesc, usize)> = desc
            .meshes
            .iter()
            .enumerate()
            .filter(|(i, m)| !shared.contains(i) && !m.triangles.is_empty())
            .map(|(i, m)| (m, mesh_materials[i]))
            .collect();
        if !flat.is_empty() {
            meshes.push(merge_world_space(&flat, &to_origin));
            instances.push(Instance::new(InstanceShape::Mesh(0), None, Affine3A::IDENTITY));
        }
        // Shared meshes: one object-space BVH, one instance per placement.
        let mut geometry_of = HashMap::new();
        for &i in shared.iter().collect::<std::collections::BTreeSet<_>>() {
            let m = &desc.meshes[i];
            geometry_of.insert(i, meshes.len() as u32);
            meshes.push(object_space(m, mesh_materials[i]));
            instances.push(
                Instance::new(
                    InstanceShape::Mesh(geometry_of[&i]),
                    Some(mesh_materials[i] as u32),
                    affine(&(to_origin * m.transform)),
                )
                .with_motion(Vec3A::from(m.motion) * frame.scale),
            );
        }
        for (inst, &material) in desc.instances.iter().zip(&instance_materials) {
            instances.push(
                Instance::new(
                    InstanceShape::Mesh(geometry_of[&inst.mesh]),
                    Some(material as u32),
                    affine(&(to_origin * inst.transform)),
                )
                .with_motion(Vec3A::from(inst.motion) * frame.scale),
            );
        }
        for (s, &material) in desc.spheres.iter().zip(&sphere_materials) {
            if s.radius <= 0.0 {
                warnings.push(format!("sphere {}: radius {} draws nothing; skipped", s.id, s.radius));
                continue;
            }
            let m =
                to_origin * s.transform * Mat4::from_translation(s.center) * Mat4::from_scale(Vec3::splat(s.radius));
            if m.determinant().abs() < 1e-30 || !m.is_finite() {
                warnings.push(format!("sphere {}: its transformation is degenerate; skipped", s.id));
                continue;
            }
            if s.emission != Vec3::ZERO {
                light_of_material[material] = lights.len() as u32;
                lights.push(Light::sphere(affine(&m), s.emission.into()));
            }
            instances.push(
                Instance::new(InstanceShape::Sphere, Some(material as u32), affine(&m))
                    .with_motion(Vec3A::from(s.motion) * frame.scale)
                    .with_shape_placement(s.radius, s.center.into()),
            );
        }
        let has_motion = instances.iter().any(|i| i.motion != Vec3A::ZERO);
        let accel = Accel::new(meshes, instances);
        let env = match &desc.env_light {
            Some(e) => {
                let mut img = HdrImage::read_hdr_file(&e.path).map_err(|err| SceneError::Element {
                    file: desc.file.clone(),
                    line: e.line,
                    element: "SphericalDirectionalLight".into(),
                    message: err.to_string(),
                })?;
                let bad = sanitize(&mut img);
                if bad > 0 {
                    warnings.push(format!("{}: {bad} NaN or infinite values replaced by 0", e.path.display()));
                }
                Some(EnvMap::new(img, e.mapping, e.sampler))
            }
            None => None,
        };
        Ok(World {
            accel,
            materials,
            lights,
            light_of_material,
            env,
            textures,
            has_motion,
            ambient: desc.ambient_light.into(),
            background: desc.background.into(),
            max_depth: desc.max_recursion_depth,
            shadow_epsilon: desc.shadow_ray_epsilon * frame.scale,
            cameras: desc.cameras.iter().map(|c| Camera::new(&c.relocated(frame.offset(), frame.scale))).collect(),
            frame,
            warnings,
        })
    }

    /// What a ray sees at `sp` (the hit's surface point): the material and shading
    /// normal after its textures (a textured copy is kept in `slot`; an untextured
    /// material is borrowed, with no copy and no branch per use), or `Err` with the
    /// radiance of a `replace_all` texture, which is not shaded at all.
    #[inline]
    pub fn seen<'a>(
        &'a self,
        hit: &Hit,
        sp: &SurfacePoint,
        slot: &'a mut Option<Material>,
    ) -> Result<(&'a Material, Vec3A), Vec3A> {
        let m = &self.materials[sp.material as usize];
        if !m.is_textured() {
            return Ok((m, sp.ns));
        }
        let list = &self.textures.lists[m.textures.0 as usize..m.textures.1 as usize];
        let t = self.textures.apply(list, m, &self.accel.texture_point(hit, sp));
        if let Some(r) = t.radiance {
            return Err(r);
        }
        Ok((slot.insert(t.material), t.ns))
    }

    /// Texels loaded: texture images and the environment map.
    pub fn texel_count(&self) -> u64 {
        let images: u64 = self.textures.images.iter().map(|i| i.width as u64 * i.height as u64).sum();
        images + self.env.as_ref().map_or(0, EnvMap::texel_count)
    }

    pub fn camera_index(&self, id: &str) -> Option<usize> {
        self.cameras.iter().position(|c| c.id == id)
    }
}

fn shading_normals(m: &MeshDesc, positions: &[Vec3A]) -> Option<Vec<Vec3A>> {
    if !m.smooth {
        return None;
    }
    let computed = vertex_normals(positions, &m.triangles);
    Some(match &m.normals {
        // A file's normal that is NaN or zero is replaced by the computed one.
        Some(n) => n
            .iter()
            .zip(&computed)
            .map(|(given, c)| {
                let g = Vec3A::from(*given);
                if g.is_finite() && g.length_squared() > 0.0 {
                    g.normalize()
                } else {
                    *c
                }
            })
            .collect(),
        None => computed,
    })
}

fn object_space(m: &MeshDesc, material: usize) -> MeshGeometry {
    let positions: Vec<Vec3A> = m.positions.iter().map(|&p| p.into()).collect();
    let normals = shading_normals(m, &positions);
    let flags = vec![(material as u32) << 1 | m.smooth as u32; m.triangles.len()];
    MeshGeometry::new(positions, m.triangles.clone(), normals, m.uvs.clone(), flags)
}

fn merge_world_space(meshes: &[(&MeshDesc, usize)], to_origin: &Mat4) -> MeshGeometry {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let mut flags = Vec::new();
    let any_smooth = meshes.iter().any(|(m, _)| m.smooth);
    let any_uv = meshes.iter().any(|(m, _)| m.uvs.is_some());
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    for &(m, material) in meshes {
        let xf = affine(&(*to_origin * m.transform));
        let nm = xf.matrix3.inverse().transpose();
        let base = positions.len() as u32;
        let local: Vec<Vec3A> = m.positions.iter().map(|&p| p.into()).collect();
        let world: Vec<Vec3A> = local.iter().map(|&p| xf.transform_point3a(p)).collect();
        if any_smooth {
            match shading_normals(m, &local) {
                Some(n) => normals.extend(n.into_iter().map(|n| (nm * n).normalize_or_zero())),
                None => normals.extend(std::iter::repeat_n(Vec3A::ZERO, world.len())),
            }
        }
        if any_uv {
            match &m.uvs {
                Some(u) => uvs.extend_from_slice(u),
                None => uvs.extend(std::iter::repeat_n(glam::Vec2::ZERO, world.len())),
            }
        }
        positions.extend(world);
        triangles.extend(m.triangles.iter().map(|t| t.map(|i| i + base)));
        flags.extend(std::iter::repeat_n((material as u32) << 1 | m.smooth as u32, m.triangles.len()));
    }
    MeshGeometry::new(positions, triangles, any_smooth.then_some(normals), any_uv.then_some(uvs), flags)
}

/// Textured objects shade with a copy of their material that carries their texture
/// list; one copy per distinct (material, list) pair.
#[derive(Default)]
struct TexturedMaterials {
    copies: HashMap<(usize, Vec<usize>), usize>,
    lists: Vec<u32>,
}

impl TexturedMaterials {
    fn material_for(&mut self, materials: &mut Vec<Material>, material: usize, list: &[usize]) -> usize {
        if list.is_empty() {
            return material;
        }
        *self.copies.entry((material, list.to_vec())).or_insert_with(|| {
            let start = self.lists.len() as u32;
            self.lists.extend(list.iter().map(|&t| t as u32));
            let mut m = materials[material];
            m.textures = (start, self.lists.len() as u32);
            materials.push(m);
            materials.len() - 1
        })
    }
}

/// Loads the images of the texture maps that objects use (each file once, however many
/// maps name it); maps nothing uses are not loaded.
fn build_textures(desc: &SceneDesc, warnings: &mut Vec<String>) -> Result<Textures, SceneError> {
    let mut used = vec![false; desc.textures.len()];
    let lists = desc
        .meshes
        .iter()
        .map(|m| &m.textures)
        .chain(desc.spheres.iter().map(|s| &s.textures))
        .chain(desc.instances.iter().map(|i| &i.textures));
    for list in lists {
        for &t in list {
            used[t] = true;
        }
    }
    if let Some(b) = desc.background_texture {
        used[b] = true;
    }
    let mut images: Vec<TexImage> = Vec::new();
    let mut image_of: HashMap<&std::path::Path, u32> = HashMap::new();
    let mut maps = Vec::with_capacity(desc.textures.len());
    for (i, (t, &is_used)) in desc.textures.iter().zip(&used).enumerate() {
        if !is_used {
            warnings.push(format!("texture map {} (line {}) is not used by any object; not loaded", t.id, t.line));
        } else if t.decal == DecalMode::ReplaceBackground && desc.background_texture != Some(i) {
            warnings
                .push(format!("texture map {} (line {}): replace_background on an object does nothing", t.id, t.line));
        }
        if let (TextureSource::Image { path, .. }, true) = (&t.source, is_used) {
            if !image_of.contains_key(path.as_path()) {
                let img = TexImage::load(path).map_err(|e| SceneError::Element {
                    file: desc.file.clone(),
                    line: t.line,
                    element: "TextureMap".into(),
                    message: e.to_string(),
                })?;
                image_of.insert(path.as_path(), images.len() as u32);
                images.push(img);
            }
        }
        // An unused map keeps its place (lists index maps by position) but no image.
        maps.push(Texture::new(t, |p| image_of.get(p).copied().unwrap_or(u32::MAX)));
    }
    Ok(Textures { maps, images, lists: Vec::new(), background: desc.background_texture.map(|b| b as u32) })
}
