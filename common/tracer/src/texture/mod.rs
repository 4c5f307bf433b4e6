//! Texture maps and what they do to a surface: colours (image, Perlin noise,
//! checkerboard) that replace or blend the material's reflectances, normal maps, bump
//! maps, and the background image. A material without textures never reaches this code.

pub mod perlin;
pub mod texels;

use glam::{Vec2, Vec3A};

use crate::geometry::accel::TexPoint;
use crate::material::Material;
use crate::scene::desc::{DecalMode, Interpolation, NoiseConversion, TextureDesc, TextureSource, Wrap};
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

/// The course's 3D checkerboard, as its specification computes it: each coordinate's
/// cell index truncated towards zero (so the cells either side of 0 merge into one,
/// which keeps a floor lying at y = 0 from flickering between cells) and black where an
/// odd number of the three indices are odd.
#[inline]
fn checker_is_black(p: Vec3A, scale: f32, offset: f32) -> bool {
    let c = (p + Vec3A::splat(offset)) * scale;
    let odd = |v: f32| (v as i64) % 2 != 0;
    (odd(c.x) != odd(c.y)) != odd(c.z)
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

    /// A tangent-space normal map: RGB in [0, 1] ↦ [-1, 1]³ along (T, B, N). Not inlined
    /// (nor `bump`): inlined, the tangent frame they share was hoisted out of `apply`'s
    /// loop and computed for every textured hit, nearly a third of a textured colour's cost.
    #[inline(never)]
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
    #[inline(never)]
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
                // Turned into world space, but kept at its object-space length: the
                // noise's slope is measured in the object's own units.
                let g = (at.gradient_to_world * g).normalize_or_zero() * g.length();
                n - (g - n * n.dot(g))
            }
            Source::Image { image, wrap, .. } => {
                // The course's bump maps: the height is the texel value (0–255 in 8-bit
                // images, the mean of its channels) times BumpFactor, differentiated per
                // texel by forward differences between nearest texels whatever the map's
                // Interpolation, displacing the surface along the normal of the object's
                // own space. Its references fit exactly this (see the texture tests):
                // central differences, or bilinear heights, blur the bumps (3.5–6/255
                // off), and derivatives per unit of u over-bump them several times.
                let img = self.image(image);
                let h = |uv: Vec2| img.lookup(uv, Interpolation::Nearest, wrap).element_sum() * (t.bump_factor / 3.0);
                let (du, dv) = (Vec2::new(1.0 / img.width as f32, 0.0), Vec2::new(0.0, 1.0 / img.height as f32));
                let h0 = h(at.uv);
                let dhdu = h(at.uv + du) - h0;
                let dhdv = h(at.uv + dv) - h0;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::desc::MaterialKind;
    use glam::Mat3A;

    fn material() -> Material {
        Material {
            kind: MaterialKind::Plain,
            brdf: crate::scene::desc::Brdf::Default,
            ambient: Vec3A::ZERO,
            diffuse: Vec3A::new(0.2, 0.4, 0.6),
            specular: Vec3A::splat(0.5),
            phong_exponent: 10.0,
            mirror: Vec3A::ZERO,
            eta: 1.0,
            k: 0.0,
            absorption: Vec3A::ZERO,
            roughness: 0.0,
            emission: Vec3A::ZERO,
            textures: (0, 1),
        }
    }

    fn image_map(decal: DecalMode, normalizer: f32) -> TextureDesc {
        TextureDesc {
            id: "1".into(),
            line: 1,
            source: TextureSource::Image {
                path: "x.png".into(),
                interpolation: Interpolation::Nearest,
                wrap: Wrap::Repeat,
            },
            decal,
            normalizer,
            bump_factor: 1.0,
            degamma: false,
        }
    }

    /// One texture over a single-texel image of `texel`.
    fn textures(desc: &TextureDesc, texel: [u8; 3]) -> Textures {
        Textures {
            maps: vec![Texture::new(desc, |_| 0)],
            images: vec![TexImage::from_ldr(1, 1, vec![texel])],
            lists: vec![0],
            background: None,
        }
    }

    fn flat_point() -> TexPoint {
        TexPoint {
            uv: Vec2::new(0.3, 0.6),
            p: Vec3A::ZERO,
            dpdu: Vec3A::X,
            dpdv: Vec3A::Y,
            n: Vec3A::Z,
            up: Vec3A::Z,
            gradient_to_world: Mat3A::IDENTITY,
        }
    }

    #[test]
    fn decal_modes_replace_or_blend_what_they_name() {
        let texel = [255, 51, 0];
        let c = Vec3A::new(1.0, 0.2, 0.0);
        let m = material();
        let at = flat_point();
        let apply = |decal, normalizer| textures(&image_map(decal, normalizer), texel).apply(&[0], &m, &at);

        let r = apply(DecalMode::ReplaceKd, 255.0);
        assert!((r.material.diffuse - c).abs().max_element() < 1e-6);
        assert_eq!((r.material.specular, r.radiance, r.ns), (m.specular, None, at.n));

        let r = apply(DecalMode::BlendKd, 255.0);
        assert!((r.material.diffuse - (m.diffuse + c) * 0.5).abs().max_element() < 1e-6);

        let r = apply(DecalMode::ReplaceKs, 255.0);
        assert!((r.material.specular - c).abs().max_element() < 1e-6);
        assert_eq!(r.material.diffuse, m.diffuse);

        // replace_all: the texel over the Normalizer is the radiance itself.
        let r = apply(DecalMode::ReplaceAll, 1.0);
        assert_eq!(r.radiance, Some(Vec3A::new(255.0, 51.0, 0.0)));

        // A flat normal-map texel (0.5, 0.5, 1) leaves the normal alone.
        let r = apply(DecalMode::ReplaceNormal, 255.0);
        assert_eq!(r.material.diffuse, m.diffuse);
        let r = textures(&image_map(DecalMode::ReplaceNormal, 255.0), [128, 128, 255]).apply(&[0], &m, &at);
        assert!(r.ns.dot(at.n) > 0.9999, "{}", r.ns);

        // A bump map of constant height does not bump.
        let r = apply(DecalMode::BumpNormal, 255.0);
        assert!((r.ns - at.n).length() < 1e-6);
    }

    #[test]
    fn normal_maps_tilt_along_the_tangent_frame() {
        // (1, 0.5, 0.5) ↦ +T: the normal turns to dp/du, here world +x.
        let t = textures(&image_map(DecalMode::ReplaceNormal, 255.0), [255, 128, 128]);
        let r = t.apply(&[0], &material(), &flat_point());
        assert!(r.ns.x > 0.99, "{}", r.ns);
        // Mirrored coordinates (dp/dv flipped) flip the bitangent with them.
        let t = textures(&image_map(DecalMode::ReplaceNormal, 255.0), [128, 255, 128]);
        let r = t.apply(&[0], &material(), &TexPoint { dpdv: -Vec3A::Y, ..flat_point() });
        assert!(r.ns.y < -0.99, "{}", r.ns);
    }

    #[test]
    fn later_maps_apply_after_earlier_ones() {
        let d = image_map(DecalMode::ReplaceKd, 255.0);
        let mut t = textures(&d, [255, 255, 255]);
        t.maps.push(Texture::new(&TextureDesc { decal: DecalMode::BlendKd, ..d }, |_| 0));
        let r = t.apply(&[0, 1], &material(), &flat_point());
        assert!((r.material.diffuse - Vec3A::ONE).abs().max_element() < 1e-6);
    }

    #[test]
    fn perlin_and_checkerboard_colours() {
        let perlin = TextureDesc {
            source: TextureSource::Perlin { conversion: NoiseConversion::Absval, scale: 2.0 },
            ..image_map(DecalMode::ReplaceKd, 255.0)
        };
        let t = Textures { maps: vec![Texture::new(&perlin, |_| 0)], ..Default::default() };
        let at = TexPoint { p: Vec3A::new(0.05, 0.1, 0.15), ..flat_point() };
        let r = t.apply(&[0], &material(), &at);
        // |noise(0.1, 0.2, 0.3)|, the value the noise tests check by hand.
        assert!((r.material.diffuse - Vec3A::splat(perlin::noise(0.1, 0.2, 0.3).abs())).length() < 1e-6);
        assert!((r.material.diffuse.x - 0.351_229).abs() < 1e-5);

        // Cells of side 1/scale; truncation merges the cells either side of zero.
        for (p, black) in [
            ([0.1, 0.1, 0.1], false),
            ([0.6, 0.1, 0.1], true),
            ([0.6, 0.6, 0.1], false),
            ([0.6, 0.6, 0.6], true),
            ([-0.1, 0.1, 0.1], false),
            ([-0.6, 0.1, 0.1], true),
        ] {
            assert_eq!(checker_is_black(Vec3A::from_array(p), 2.0, 0.0), black, "{p:?}");
        }
    }
}
