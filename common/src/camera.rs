//! Pinhole cameras: the image plane from the file's near plane, and one primary ray per
//! pixel sample.

use glam::Vec3A;

use crate::scene::desc::CameraDesc;

#[derive(Debug, Clone)]
pub struct Camera {
    pub id: String,
    pub width: u32,
    pub height: u32,
    pub num_samples: u32,
    pub seed: u32,
    pub image_name: String,
    pub tonemap: Option<crate::scene::desc::TonemapDesc>,
    origin: Vec3A,
    /// The image plane's top-left corner and its per-unit spans along u and v.
    corner: Vec3A,
    span_u: Vec3A,
    span_v: Vec3A,
}

impl Camera {
    pub fn new(d: &CameraDesc) -> Self {
        let gaze = Vec3A::from(d.gaze).normalize();
        let mut u = gaze.cross(Vec3A::from(d.up)).normalize();
        let v = u.cross(gaze);
        if d.left_handed {
            u = -u;
        }
        let [l, r, b, t] = d.near_plane;
        let origin = Vec3A::from(d.position);
        let center = origin + gaze * d.near_distance;
        Camera {
            id: d.id.clone(),
            width: d.width,
            height: d.height,
            num_samples: d.num_samples.max(1),
            seed: d.seed,
            image_name: d.image_name.clone(),
            tonemap: d.tonemap,
            origin,
            corner: center + u * l + v * t,
            span_u: u * (r - l),
            span_v: -v * (t - b),
        }
    }

    /// The ray through image position (x, y) in pixels from the top-left corner.
    #[inline]
    pub fn ray(&self, x: f32, y: f32) -> (Vec3A, Vec3A) {
        let s = x / self.width as f32;
        let t = y / self.height as f32;
        let q = self.corner + self.span_u * s + self.span_v * t;
        (self.origin, (q - self.origin).normalize())
    }

    /// The image's file stem (ImageName without its extension).
    pub fn image_stem(&self) -> &str {
        std::path::Path::new(&self.image_name).file_stem().and_then(|s| s.to_str()).unwrap_or(&self.image_name)
    }
}
