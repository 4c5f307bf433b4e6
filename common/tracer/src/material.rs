//! A surface's render material: the scene's material in the world's units (absorption
//! per world unit), with the range of texture maps that modulate it. Shared by the
//! world that builds it, the textures that modulate it and the integrator that shades
//! with it.

use glam::Vec3A;

use crate::scene::desc::{Brdf, MaterialKind};

#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub kind: MaterialKind,
    pub brdf: Brdf,
    pub ambient: Vec3A,
    pub diffuse: Vec3A,
    pub specular: Vec3A,
    pub phong_exponent: f32,
    pub mirror: Vec3A,
    pub eta: f32,
    pub k: f32,
    pub absorption: Vec3A,
    pub roughness: f32,
    /// Radiance emitted from the front side: an object light's (zero for the rest).
    pub emission: Vec3A,
    /// This material's texture maps: a range of `Textures::lists` (empty for most).
    pub textures: (u32, u32),
}

impl Material {
    pub fn is_textured(&self) -> bool {
        self.textures.0 != self.textures.1
    }
}
