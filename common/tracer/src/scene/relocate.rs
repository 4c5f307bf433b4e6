//! The same scene somewhere else: moved by an offset and scaled uniformly, with what
//! depends on size (point and spot intensities, absorption, epsilons, lens) scaled to match, so that
//! the image should not change. The numerical stability suite (`tests/stability.rs`) uses
//! it to show how far from the origin, and at what scale, the tracer holds, and `World`
//! builds its frame with the same idea.

use glam::{Mat4, Vec3};

use super::desc::{CameraDesc, LightDesc, SceneDesc};

impl SceneDesc {
    /// The scene under p ↦ scale·p + offset. Intensities of point and spot lights grow
    /// by scale² (they fall off with distance squared); radiances stay as they are.
    pub fn relocated(&self, offset: Vec3, scale: f32) -> SceneDesc {
        let m = Mat4::from_translation(offset) * Mat4::from_scale(Vec3::splat(scale));
        let mut d = self.clone();
        d.shadow_ray_epsilon *= scale;
        d.intersection_test_epsilon *= scale;
        d.cameras = self.cameras.iter().map(|c| c.relocated(offset, scale)).collect();
        d.lights = self.lights.iter().map(|l| l.relocated(offset, scale)).collect();
        // Absorption is per unit of length travelled inside.
        for m in &mut d.materials {
            m.absorption_coefficient /= scale;
        }
        // Object space (where solid textures and bump maps live) is left as it was.
        for mesh in &mut d.meshes {
            mesh.transform = m * mesh.transform;
            mesh.motion *= scale;
        }
        for s in &mut d.spheres {
            s.transform = m * s.transform;
            s.motion *= scale;
        }
        for i in &mut d.instances {
            i.transform = m * i.transform;
            i.motion *= scale;
        }
        d
    }
}

impl CameraDesc {
    /// Gaze and up keep their directions, and the near plane scales with its distance
    /// (primary rays start on it), so the view is the same.
    pub fn relocated(&self, offset: Vec3, scale: f32) -> CameraDesc {
        CameraDesc {
            position: self.position * scale + offset,
            near_plane: self.near_plane.map(|v| v * scale),
            near_distance: self.near_distance * scale,
            aperture: self.aperture * scale,
            focus_distance: self.focus_distance * scale,
            ..self.clone()
        }
    }
}

impl LightDesc {
    pub fn relocated(&self, offset: Vec3, scale: f32) -> LightDesc {
        let place = |p: Vec3| p * scale + offset;
        match *self {
            LightDesc::Point { position, intensity } => {
                LightDesc::Point { position: place(position), intensity: intensity * scale * scale }
            }
            LightDesc::Directional { .. } => *self,
            LightDesc::Area { corner, edge1, edge2, radiance } => {
                LightDesc::Area { corner: place(corner), edge1: edge1 * scale, edge2: edge2 * scale, radiance }
            }
            LightDesc::Spot { position, direction, intensity, coverage_deg, falloff_deg } => LightDesc::Spot {
                position: place(position),
                direction,
                intensity: intensity * scale * scale,
                coverage_deg,
                falloff_deg,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::scene::parse_scene;
    use glam::Vec3;

    #[test]
    fn relocation_moves_everything_that_has_a_place() {
        let xml = r#"<Scene><ShadowRayEpsilon>0.01</ShadowRayEpsilon>
            <Cameras><Camera id="1"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
            <NearPlane>-1 1 -1 1</NearPlane><NearDistance>1</NearDistance><ImageResolution>4 4</ImageResolution>
            <ImageName>a.png</ImageName></Camera></Cameras>
            <Lights><PointLight id="1"><Position>1 2 3</Position><Intensity>10 10 10</Intensity></PointLight></Lights>
            <Materials><Material id="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material></Materials>
            <VertexData>0 0 0</VertexData>
            <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#;
        let d = parse_scene(std::path::Path::new("t.xml"), xml).unwrap();
        let r = d.relocated(Vec3::splat(100.0), 2.0);
        assert_eq!(r.cameras[0].position, Vec3::new(100.0, 100.0, 110.0));
        assert_eq!(r.cameras[0].gaze, d.cameras[0].gaze);
        assert!((r.shadow_ray_epsilon - 0.02).abs() < 1e-7);
        let crate::scene::desc::LightDesc::Point { position, intensity } = r.lights[0] else { panic!() };
        assert_eq!(position, Vec3::new(102.0, 104.0, 106.0));
        assert_eq!(intensity, Vec3::splat(40.0));
        let c = r.spheres[0].transform.transform_point3(r.spheres[0].center);
        assert_eq!(c, Vec3::splat(100.0));
    }
}
