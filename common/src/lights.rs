//! Lights that arrive from one direction at a point: point, directional and spot lights.
//! Each gives, for a shading point, the direction towards it, how far a shadow ray must
//! go, and the irradiance it brings (before the cosine).

use glam::Vec3A;

use crate::sampling::SampleRng;
use crate::scene::desc::LightDesc;

#[derive(Debug, Clone, Copy)]
pub enum Light {
    Point {
        position: Vec3A,
        intensity: Vec3A,
    },
    Directional {
        to_light: Vec3A,
        radiance: Vec3A,
    },
    Spot {
        position: Vec3A,
        axis: Vec3A,
        intensity: Vec3A,
        cos_coverage: f32,
        cos_falloff: f32,
    },
    /// A parallelogram, sampled uniformly over its area, lit on both sides.
    Area {
        corner: Vec3A,
        edge1: Vec3A,
        edge2: Vec3A,
        normal: Vec3A,
        radiance: Vec3A,
        area: f32,
    },
}

/// What a light brings to a point.
#[derive(Debug, Clone, Copy)]
pub struct LightSample {
    /// Unit direction from the point towards the light.
    pub wi: Vec3A,
    /// How far a shadow ray from the shadow origin must be clear (∞ for directional).
    pub distance: f32,
    pub irradiance: Vec3A,
}

/// The spot's smooth edge: 1 inside the falloff half-angle, 0 outside the coverage
/// half-angle, and ((cos α − cos c) / (cos f − cos c))⁴ between. With falloff ≥ coverage
/// there is no smooth band and the cone is hard-edged (no division by zero).
#[inline]
pub fn spot_factor(cos_alpha: f32, cos_coverage: f32, cos_falloff: f32) -> f32 {
    if cos_alpha < cos_coverage {
        0.0
    } else if cos_alpha >= cos_falloff || cos_falloff <= cos_coverage {
        1.0
    } else {
        let s = (cos_alpha - cos_coverage) / (cos_falloff - cos_coverage);
        (s * s) * (s * s)
    }
}

impl Light {
    pub fn new(d: &LightDesc) -> Light {
        match *d {
            LightDesc::Point { position, intensity } => {
                Light::Point { position: position.into(), intensity: intensity.into() }
            }
            LightDesc::Directional { direction, radiance } => {
                Light::Directional { to_light: -Vec3A::from(direction).normalize(), radiance: radiance.into() }
            }
            LightDesc::Area { corner, edge1, edge2, radiance } => {
                let (e1, e2) = (Vec3A::from(edge1), Vec3A::from(edge2));
                let n = e1.cross(e2);
                Light::Area {
                    corner: corner.into(),
                    edge1: e1,
                    edge2: e2,
                    normal: n.normalize_or_zero(),
                    radiance: radiance.into(),
                    area: n.length(),
                }
            }
            LightDesc::Spot { position, direction, intensity, coverage_deg, falloff_deg } => Light::Spot {
                position: position.into(),
                axis: Vec3A::from(direction).normalize(),
                intensity: intensity.into(),
                cos_coverage: (coverage_deg.to_radians() * 0.5).cos(),
                cos_falloff: (falloff_deg.to_radians() * 0.5).cos(),
            },
        }
    }

    /// The light's position, for lights that have one.
    pub fn position(&self) -> Option<Vec3A> {
        match *self {
            Light::Point { position, .. } | Light::Spot { position, .. } => Some(position),
            Light::Area { corner, edge1, edge2, .. } => Some(corner + (edge1 + edge2) * 0.5),
            Light::Directional { .. } => None,
        }
    }

    /// What the light brings to `p`; `origin` is where the shadow ray will start. Area
    /// lights draw their point from `rng` (the pixel sample's generator).
    #[inline]
    pub fn illuminate(&self, p: Vec3A, origin: Vec3A, rng: &mut SampleRng) -> Option<LightSample> {
        match *self {
            Light::Point { position, intensity } => {
                let to = position - origin;
                let distance = to.length();
                Some(LightSample {
                    wi: to / distance,
                    distance,
                    irradiance: intensity / (position - p).length_squared(),
                })
            }
            Light::Directional { to_light, radiance } => {
                Some(LightSample { wi: to_light, distance: f32::INFINITY, irradiance: radiance })
            }
            Light::Area { corner, edge1, edge2, normal, radiance, area } => {
                let q = corner + edge1 * rng.next_f32() + edge2 * rng.next_f32();
                let to = q - origin;
                let distance = to.length();
                if !(distance > 0.0 && area > 0.0) {
                    return None;
                }
                let wi = to / distance;
                // Radiance × area × cos at the light / d²: one sample of the light's area.
                let cos_light = normal.dot(wi).abs();
                let d2 = (q - p).length_squared();
                Some(LightSample { wi, distance, irradiance: radiance * (area * cos_light / d2) })
            }
            Light::Spot { position, axis, intensity, cos_coverage, cos_falloff } => {
                let to = position - origin;
                let distance = to.length();
                let wi = to / distance;
                // The cone's angle from the surface point itself: between 8° and 10° the
                // factor is (s⁴ of) a difference of cosines 0.0014 wide, and measuring it
                // from the shadow ray's lifted origin moved the edge by 10% of its light.
                let f = spot_factor((p - position).normalize().dot(axis), cos_coverage, cos_falloff);
                if f == 0.0 {
                    return None;
                }
                Some(LightSample { wi, distance, irradiance: intensity * f / (position - p).length_squared() })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spot_falloff_at_its_edges() {
        let (c, f) = ((10f32.to_radians() / 2.0).cos(), (8f32.to_radians() / 2.0).cos());
        assert_eq!(spot_factor(1.0, c, f), 1.0);
        assert_eq!(spot_factor(f, c, f), 1.0);
        assert_eq!(spot_factor(c, c, f), 0.0);
        assert_eq!(spot_factor(c - 1e-4, c, f), 0.0);
        let mid = (c + f) / 2.0;
        assert!((spot_factor(mid, c, f) - 0.0625).abs() < 1e-4);
        // Falloff equal to coverage: a hard edge, no NaN.
        assert_eq!(spot_factor(c, c, c), 1.0);
        assert_eq!(spot_factor(c - 1e-3, c, c), 0.0);
    }

    #[test]
    fn directional_light_has_no_falloff() {
        let l = Light::new(&LightDesc::Directional {
            direction: glam::Vec3::new(0.0, -2.0, 0.0),
            radiance: glam::Vec3::ONE,
        });
        let s = l.illuminate(Vec3A::splat(1e4), Vec3A::splat(1e4), &mut SampleRng::new(0, 0, 0, 0)).unwrap();
        assert_eq!(s.wi, Vec3A::Y);
        assert_eq!(s.irradiance, Vec3A::ONE);
        assert!(s.distance.is_infinite());
    }
}
