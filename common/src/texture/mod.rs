//! Texture maps and what they do to a surface: colours (image, Perlin noise,
//! checkerboard) that replace or blend the material's reflectances, normal maps, bump
//! maps, and the background image. A material without textures never reaches this code.

pub mod perlin;
pub mod texels;

use glam::{Vec2, Vec3A};

use crate::scene::desc::{DecalMode, Interpolation, NoiseConversion, TextureDesc, TextureSource, Wrap};
use crate::world::Material;
pub use texels::TexImage;

#[derive(Debug, Clone, Copy)]
enum Source {
    Image { image: u32, interpolation: Interpolation, wrap: Wrap },
    Perlin { conversion: NoiseConversion, scale: f32 },
    Checkerboard { black: Vec3A, white: Vec3A, scale: f32, offset: f32 },
}

#[derive(Debug, Clone, Copy)]
pub struct Texture {
    source: Source,
    pub decal: DecalMode,
    inv_normalizer: f32,
    bump_factor: f32,
    degamma: bool,
}

/// Where a texture is looked up: the hit's texture coordinates, its world-space position
/// (for solid textures) and the surface's derivatives along u and v (for normal and bump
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
}

/// What the textures made of a surface point.
#[derive(Debug, Clone, Copy)]
pub struct Textured {
    pub material: Material,
    pub ns: Vec3A,
    /// `replace_all`: the radiance seen, with no shading at all.
    pub radiance: Option<Vec3A>,
}

/// Every texture of a world: maps, the images they share, and per-material lists.
#[derive(Debug, Default)]
pub struct Textures {
    pub maps: Vec<Texture>,
    pub images: Vec<TexImage>,
    /// Concatenated per-material lists of map indices (see `Material::textures`).
    pub lists: Vec<u32>,
    /// A `replace_background` map, looked up at the camera sample's image-plane position.
    pub background: Option<u32>,
}

impl Texture {
    /// `image_index` resolves an image texture's file to its index in `Textures::images`.
    pub fn new(d: &TextureDesc, image_index: impl FnOnce(&std::path::Path) -> u32) -> Texture {
        let source = match &d.source {
            TextureSource::Image { path, interpolation, wrap } => {
                Source::Image { image: image_index(path), interpolation: *interpolation, wrap: *wrap }
            }
            TextureSource::Perlin { conversion, scale } => Source::Perlin { conversion: *conversion, scale: *scale },
            TextureSource::Checkerboard { black, white, scale, offset } => {
                Source::Checkerboard { black: (*black).into(), white: (*white).into(), scale: *scale, offset: *offset }
            }
        };
        Texture {
            source,
            decal: d.decal,
            inv_normalizer: 1.0 / d.normalizer,
            bump_factor: d.bump_factor,
            degamma: d.degamma,
        }
    }
}

/// Perlin noise at `p`, converted to [0, 1].
#[inline]
fn perlin_value(p: Vec3A, conversion: NoiseConversion, scale: f32) -> f32 {
    let q = p * scale;
    let n = perlin::noise(q.x, q.y, q.z);
    match conversion {
        NoiseConversion::Linear => (n + 1.0) * 0.5,
        NoiseConversion::Absval => n.abs(),
    }
}

/// The course's 3D checkerboard: cells of side 1/scale, black where the cell
/// coordinates' sum is odd.
#[inline]
fn checker_is_black(p: Vec3A, scale: f32, offset: f32) -> bool {
    let c = ((p + Vec3A::splat(offset)) * scale).floor();
    (c.x as i64 + c.y as i64 + c.z as i64) & 1 == 1
}

/// Any unit vector perpendicular to `n`.
fn perpendicular(n: Vec3A) -> Vec3A {
    let helper = if n.x.abs() < 0.9 { Vec3A::X } else { Vec3A::Y };
    n.cross(helper).normalize()
}

impl Textures {
    fn image(&self, i: u32) -> &TexImage {
        &self.images[i as usize]
    }

    /// A texture's colour at a point, Normalizer and degamma applied.
    fn color(&self, t: &Texture, uv: Vec2, p: Vec3A) -> Vec3A {
        let c = match t.source {
            Source::Image { image, interpolation, wrap } => {
                self.image(image).lookup(uv, interpolation, wrap) * t.inv_normalizer
            }
            Source::Perlin { conversion, scale } => Vec3A::splat(perlin_value(p, conversion, scale)),
            Source::Checkerboard { black, white, scale, offset } => {
                if checker_is_black(p, scale, offset) {
                    black
                } else {
                    white
                }
            }
        };
        if t.degamma {
            c.max(Vec3A::ZERO).powf(2.2)
        } else {
            c
        }
    }

    /// The background at image-plane coordinates (0, 0 top-left; 1, 1 bottom-right).
    /// Like BackgroundColor it is radiance in the image's own units (0–255 shows as
    /// 0–255), so an 8-bit image's values are used as they are, without its Normalizer.
    pub fn background(&self, screen: Vec2) -> Option<Vec3A> {
        let t = &self.maps[self.background? as usize];
        let raw = Texture { inv_normalizer: 1.0, ..*t };
        Some(self.color(&raw, screen, Vec3A::ZERO))
    }

    /// The material and shading normal after the textures in `list`, applied in order.
    pub fn apply(&self, list: &[u32], material: &Material, at: &TexPoint) -> Textured {
        let mut out = Textured { material: *material, ns: at.n, radiance: None };
        for &i in list {
            let t = &self.maps[i as usize];
            match t.decal {
                DecalMode::ReplaceKd => out.material.diffuse = self.color(t, at.uv, at.p),
                DecalMode::BlendKd => out.material.diffuse = (out.material.diffuse + self.color(t, at.uv, at.p)) * 0.5,
                DecalMode::ReplaceKs => out.material.specular = self.color(t, at.uv, at.p),
                DecalMode::ReplaceAll => out.radiance = Some(self.color(t, at.uv, at.p)),
                DecalMode::ReplaceNormal => out.ns = self.normal_map(t, at),
                DecalMode::BumpNormal => out.ns = self.bump(t, at),
                // Drawn behind the scene, not on surfaces.
                DecalMode::ReplaceBackground => {}
            }
        }
        out
    }

    /// The tangent frame (T along u, B along v, N) of a point, orthonormalised about N.
    /// B keeps the side of dp/dv, so mirrored texture coordinates stay mirrored.
    fn frame(at: &TexPoint) -> (Vec3A, Vec3A, Vec3A) {
        let n = at.n;
        let t = at.dpdu - n * n.dot(at.dpdu);
        let t = if t.length_squared() > 1e-20 { t.normalize() } else { perpendicular(n) };
        let b = n.cross(t);
        let b = if b.dot(at.dpdv) < 0.0 { -b } else { b };
        (t, b, n)
    }

    /// A tangent-space normal map: RGB in [0, 1] ↦ [-1, 1]³ along (T, B, N).
    fn normal_map(&self, t: &Texture, at: &TexPoint) -> Vec3A {
        let Source::Image { image, interpolation, wrap } = t.source else {
            return at.n;
        };
        let c = self.image(image).lookup(at.uv, interpolation, wrap) * (1.0 / 255.0);
        let local = c * 2.0 - Vec3A::ONE;
        let (tt, b, n) = Self::frame(at);
        let ns = (tt * local.x + b * local.y + n * local.z).normalize_or(n);
        if ns.dot(n) > 0.0 {
            ns
        } else {
            n
        }
    }

    /// A bump map: the texture's height (mean of RGB, normalised; or the Perlin value)
    /// times BumpFactor displaces the surface along N; the normal of the displaced
    /// surface is the new shading normal.
    fn bump(&self, t: &Texture, at: &TexPoint) -> Vec3A {
        let n = at.n;
        let bumped = match t.source {
            Source::Perlin { conversion, scale } => {
                // The gradient of the height field in space, less its normal part.
                let e = 1e-3;
                let h = |q: Vec3A| perlin_value(q, conversion, scale);
                let g = Vec3A::new(
                    h(at.p + Vec3A::X * e) - h(at.p - Vec3A::X * e),
                    h(at.p + Vec3A::Y * e) - h(at.p - Vec3A::Y * e),
                    h(at.p + Vec3A::Z * e) - h(at.p - Vec3A::Z * e),
                ) * (t.bump_factor / (2.0 * e));
                n - (g - n * n.dot(g))
            }
            Source::Image { image, interpolation, wrap } => {
                // The course's bump maps: the height is the texel value (0–255 in 8-bit
                // images, the mean of its channels) times BumpFactor, differentiated per
                // texel (central differences), displacing the surface along the normal
                // of the object's own space. Its references fit this best (see the
                // texture tests); derivatives per unit of u over-bump them several times.
                let img = self.image(image);
                let h = |uv: Vec2| img.lookup(uv, interpolation, wrap).element_sum() * (t.bump_factor / 3.0);
                let (du, dv) = (Vec2::new(1.0 / img.width as f32, 0.0), Vec2::new(0.0, 1.0 / img.height as f32));
                let dhdu = (h(at.uv + du) - h(at.uv - du)) * 0.5;
                let dhdv = (h(at.uv + dv) - h(at.uv - dv)) * 0.5;
                let c = (at.dpdu + at.up * dhdu).cross(at.dpdv + at.up * dhdv);
                // dp/du × dp/dv faces away from N where the coordinates are mirrored.
                if n.dot(at.dpdu.cross(at.dpdv)) < 0.0 {
                    -c
                } else {
                    c
                }
            }
            Source::Checkerboard { .. } => n,
        };
        let ns = bumped.normalize_or(n);
        if ns.is_finite() && ns.dot(n) > 0.0 {
            ns
        } else {
            n
        }
    }
}
