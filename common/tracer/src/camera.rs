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
    pub renderer: crate::scene::desc::Renderer,
    origin: Vec3A,
    /// The lens: its half-extent along u and v, the gaze, and the focus distance.
    lens_u: Vec3A,
    lens_v: Vec3A,
    gaze: Vec3A,
    focus_distance: f32,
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
            renderer: d.renderer,
            origin,
            lens_u: u * d.aperture,
            lens_v: v * d.aperture,
            gaze,
            focus_distance: d.focus_distance,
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

    pub fn has_lens(&self) -> bool {
        self.lens_u != Vec3A::ZERO
    }

    /// The thin-lens ray through (x, y) from lens position (a, b) in [0,1)²: it starts on
    /// the square aperture and passes through the pinhole ray's point at the focus distance.
    #[inline]
    pub fn lens_ray(&self, x: f32, y: f32, a: f32, b: f32) -> (Vec3A, Vec3A) {
        let (o, d) = self.ray(x, y);
        let focus = o + d * (self.focus_distance / d.dot(self.gaze));
        let start = o + self.lens_u * (a - 0.5) + self.lens_v * (b - 0.5);
        (start, (focus - start).normalize())
    }

    /// The image's file stem (ImageName without its extension).
    pub fn image_stem(&self) -> &str {
        crate::output::image_stem(&self.image_name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn every_lens_ray_passes_through_the_focus_point() {
        let d = CameraDesc {
            id: "1".into(),
            position: Vec3::ZERO,
            gaze: Vec3::new(0.0, 0.0, -1.0),
            up: Vec3::Y,
            near_plane: [-1.0, 1.0, -1.0, 1.0],
            near_distance: 1.0,
            width: 10,
            height: 10,
            image_name: "a.png".into(),
            num_samples: 1,
            seed: 0,
            left_handed: false,
            tonemap: None,
            aperture: 1.5,
            focus_distance: 21.0,
            renderer: Default::default(),
        };
        let cam = Camera::new(&d);
        let (o, dir) = cam.ray(3.3, 7.1);
        let focus = o + dir * (21.0 / dir.dot(Vec3A::NEG_Z));
        for (a, b) in [(0.0, 0.0), (0.99, 0.2), (0.5, 0.5), (0.1, 0.9)] {
            let (lo, ld) = cam.lens_ray(3.3, 7.1, a, b);
            let t = (focus - lo).dot(ld);
            assert!((lo + ld * t - focus).length() < 1e-4, "lens ({a}, {b}) misses the focus point");
        }
        let (lo, _) = cam.lens_ray(3.3, 7.1, 0.0, 0.0);
        assert!((lo - o).length() > 0.5, "the lens ray must start off the pinhole");
    }
}
