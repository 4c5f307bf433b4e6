//! Scene building: `SceneDesc` → the immutable `World` the tracer renders. Materials and
//! lights become render types, meshes become BVHs (one per distinct mesh), and nothing
//! after this point looks anything up by name or id.

use glam::{Affine3A, Mat4, Vec3, Vec3A};
use std::collections::HashSet;

use crate::camera::Camera;
use crate::envmap::{sanitize, EnvMap};
use crate::geometry::accel::{vertex_normals, Accel, Instance, InstanceShape, MeshGeometry};
use crate::image::HdrImage;
use crate::lights::Light;
use crate::scene::desc::{MaterialKind, MeshDesc, SceneDesc};
use crate::scene::error::SceneError;

#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub kind: MaterialKind,
    pub ambient: Vec3A,
    pub diffuse: Vec3A,
    pub specular: Vec3A,
    pub phong_exponent: f32,
    pub mirror: Vec3A,
    pub eta: f32,
    pub k: f32,
    pub absorption: Vec3A,
    pub roughness: f32,
}

/// Everything a render needs, immutable and shared by all threads.
#[derive(Debug)]
pub struct World {
    pub accel: Accel,
    pub materials: Vec<Material>,
    pub lights: Vec<Light>,
    /// The environment light: escaping rays' radiance, and a light sampled per shading point.
    pub env: Option<EnvMap>,
    /// Whether anything moves: only then does each camera sample draw a shutter time.
    pub has_motion: bool,
    pub ambient: Vec3A,
    pub background: Vec3A,
    pub max_depth: u32,
    pub shadow_epsilon: f32,
    pub cameras: Vec<Camera>,
    pub warnings: Vec<String>,
}

fn affine(m: &Mat4) -> Affine3A {
    Affine3A::from_mat4(*m)
}

impl World {
    /// Builds the world; a scene that uses a feature not rendered yet is an error naming it.
    pub fn build(desc: &SceneDesc) -> Result<World, SceneError> {
        if !desc.unsupported.is_empty() {
            return Err(SceneError::Unsupported { file: desc.file.clone(), feature: desc.unsupported.join("; ") });
        }
        Self::build_inner(desc, Vec::new())
    }

    /// Builds the world without the features not rendered yet, each listed in the
    /// warnings: for benchmarks of geometry and traversal, never for images.
    pub fn build_without_unsupported(desc: &SceneDesc) -> Result<World, SceneError> {
        let dropped = desc.unsupported.iter().map(|u| format!("not rendered: {u}")).collect();
        Self::build_inner(desc, dropped)
    }

    fn build_inner(desc: &SceneDesc, extra_warnings: Vec<String>) -> Result<World, SceneError> {
        let mut warnings = desc.warnings.clone();
        warnings.extend(extra_warnings);
        let materials = desc
            .materials
            .iter()
            .map(|m| Material {
                kind: m.kind,
                ambient: m.ambient.into(),
                diffuse: m.diffuse.into(),
                specular: m.specular.into(),
                phong_exponent: m.phong_exponent,
                mirror: m.mirror.into(),
                eta: m.refraction_index,
                k: m.absorption_index,
                absorption: m.absorption_coefficient.into(),
                roughness: m.roughness,
            })
            .collect();

        // A mesh keeps its own BVH and instance when something shares it or it moves.
        let shared: HashSet<usize> = desc
            .instances
            .iter()
            .map(|i| i.mesh)
            .chain(desc.meshes.iter().enumerate().filter(|(_, m)| m.motion != Vec3::ZERO).map(|(i, _)| i))
            .collect();
        let mut meshes = Vec::new();
        let mut instances = Vec::new();
        // Meshes that no instance shares: flattened into one world-space mesh.
        let flat: Vec<&MeshDesc> = desc
            .meshes
            .iter()
            .enumerate()
            .filter(|(i, m)| !shared.contains(i) && !m.triangles.is_empty())
            .map(|(_, m)| m)
            .collect();
        if !flat.is_empty() {
            meshes.push(merge_world_space(&flat));
            instances.push(Instance::new(InstanceShape::Mesh(0), None, Affine3A::IDENTITY));
        }
        // Shared meshes: one object-space BVH, one instance per placement.
        let mut geometry_of = std::collections::HashMap::new();
        for &i in shared.iter().collect::<std::collections::BTreeSet<_>>() {
            let m = &desc.meshes[i];
            geometry_of.insert(i, meshes.len() as u32);
            meshes.push(object_space(m));
            instances.push(
                Instance::new(InstanceShape::Mesh(geometry_of[&i]), Some(m.material as u32), affine(&m.transform))
                    .with_motion(m.motion.into()),
            );
        }
        for inst in &desc.instances {
            instances.push(
                Instance::new(
                    InstanceShape::Mesh(geometry_of[&inst.mesh]),
                    Some(inst.material as u32),
                    affine(&inst.transform),
                )
                .with_motion(inst.motion.into()),
            );
        }
        for s in &desc.spheres {
            if s.radius <= 0.0 {
                warnings.push(format!("sphere {}: radius {} draws nothing; skipped", s.id, s.radius));
                continue;
            }
            let m = s.transform * Mat4::from_translation(s.center) * Mat4::from_scale(Vec3::splat(s.radius));
            if m.determinant().abs() < 1e-30 || !m.is_finite() {
                warnings.push(format!("sphere {}: its transformation is degenerate; skipped", s.id));
                continue;
            }
            instances.push(
                Instance::new(InstanceShape::Sphere, Some(s.material as u32), affine(&m)).with_motion(s.motion.into()),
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
            lights: desc.lights.iter().map(Light::new).collect(),
            env,
            has_motion,
            ambient: desc.ambient_light.into(),
            background: desc.background.into(),
            max_depth: desc.max_recursion_depth,
            shadow_epsilon: desc.shadow_ray_epsilon,
            cameras: desc.cameras.iter().map(Camera::new).collect(),
            warnings,
        })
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

fn object_space(m: &MeshDesc) -> MeshGeometry {
    let positions: Vec<Vec3A> = m.positions.iter().map(|&p| p.into()).collect();
    let normals = shading_normals(m, &positions);
    let flags = vec![(m.material as u32) << 1 | m.smooth as u32; m.triangles.len()];
    MeshGeometry::new(positions, m.triangles.clone(), normals, m.uvs.clone(), flags)
}

fn merge_world_space(meshes: &[&MeshDesc]) -> MeshGeometry {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let mut flags = Vec::new();
    let any_smooth = meshes.iter().any(|m| m.smooth);
    let any_uv = meshes.iter().any(|m| m.uvs.is_some());
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    for m in meshes {
        let xf = affine(&m.transform);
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
        flags.extend(std::iter::repeat_n((m.material as u32) << 1 | m.smooth as u32, m.triangles.len()));
    }
    MeshGeometry::new(positions, triangles, any_smooth.then_some(normals), any_uv.then_some(uvs), flags)
}
