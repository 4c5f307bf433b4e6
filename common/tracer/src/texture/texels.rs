//! Texture images: loaded once per scene and shared by every map that names them. 8-bit
//! images keep their bytes (a 4k texture costs 48 MiB, not 192 as floats); EXR and HDR
//! images keep floats. Lookups return raw values (0–255 for 8-bit images), which the
//! map's Normalizer divides.

use glam::{Vec2, Vec3A};
use std::path::Path;

use crate::image::{HdrImage, ImageError};
use crate::scene::desc::{Interpolation, Wrap};

#[derive(Debug)]
enum Texels {
    Ldr(Vec<[u8; 3]>),
    /// Three floats a texel: the image's own buffer, kept as it was read.
    Hdr(Vec<f32>),
}

#[derive(Debug)]
pub struct TexImage {
    pub width: u32,
    pub height: u32,
    texels: Texels,
}

impl TexImage {
    /// Reads PNG, JPEG, EXR or HDR (by the file's extension).
    pub fn load(path: &Path) -> Result<TexImage, ImageError> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        if ext == "exr" || ext == "hdr" {
            let img = HdrImage::read_hdr_file(path)?;
            return Ok(TexImage { width: img.width, height: img.height, texels: Texels::Hdr(img.data) });
        }
        let img = image::open(path).map_err(|e| ImageError::Io {
            path: path.to_path_buf(),
            message: format!("cannot read the texture image: {e}"),
        })?;
        let rgb = img.into_rgb8();
        let (width, height) = rgb.dimensions();
        let texels = rgb.pixels().map(|p| p.0).collect();
        Ok(TexImage::from_ldr(width, height, texels))
    }

    pub fn from_ldr(width: u32, height: u32, texels: Vec<[u8; 3]>) -> TexImage {
        assert_eq!(texels.len(), width as usize * height as usize);
        TexImage { width, height, texels: Texels::Ldr(texels) }
    }

    /// The texel at integer coordinates, wrapped or clamped into the image.
    #[inline]
    fn texel(&self, x: i64, y: i64, wrap: Wrap) -> Vec3A {
        let (w, h) = (self.width as i64, self.height as i64);
        // Most coordinates are inside already: the division of rem_euclid, two per texel
        // and four texels per bilinear lookup, was most of a textured hit's lookup.
        let repeat = |i: i64, n: i64| if (0..n).contains(&i) { i } else { i.rem_euclid(n) };
        let (x, y) = match wrap {
            Wrap::Repeat => (repeat(x, w), repeat(y, h)),
            Wrap::Clamp => (x.clamp(0, w - 1), y.clamp(0, h - 1)),
        };
        self.texel_at((y * w + x) as usize)
    }

    /// The texel at index `i` of the row-major image.
    #[inline]
    fn texel_at(&self, i: usize) -> Vec3A {
        match &self.texels {
            Texels::Ldr(t) => Vec3A::new(t[i][0] as f32, t[i][1] as f32, t[i][2] as f32),
            Texels::Hdr(t) => Vec3A::from_slice(&t[i * 3..i * 3 + 3]),
        }
    }

    /// The value at texture coordinates `uv` (v = 0 is the image's top row). Repeat
    /// wraps any coordinate, negative ones included, into [0, 1).
    pub fn lookup(&self, uv: Vec2, interpolation: Interpolation, wrap: Wrap) -> Vec3A {
        let (u, v) = match wrap {
            Wrap::Repeat => (uv.x - uv.x.floor(), uv.y - uv.y.floor()),
            Wrap::Clamp => (uv.x.clamp(0.0, 1.0), uv.y.clamp(0.0, 1.0)),
        };
        // Texel (i, j) covers [i, i+1) × [j, j+1) of the image, as the course maps it.
        let (x, y) = (u * self.width as f32, v * self.height as f32);
        match interpolation {
            Interpolation::Nearest => self.texel(x as i64, y as i64, Wrap::Clamp),
            Interpolation::Bilinear => {
                // The course blends texel (⌊x⌋, ⌊y⌋) with its right and lower neighbours by
                // the fractional parts: texel corners, not centres, are where a texel's
                // own value is exact (its references match this to 0.2/255).
                let (x0, y0) = (x.floor(), y.floor());
                let (dx, dy) = (x - x0, y - y0);
                let (x0, y0) = (x0 as i64, y0 as i64);
                let (w, h) = (self.width as i64, self.height as i64);
                // Away from the last row and column (nearly every lookup) the four texels
                // are at i, i + 1, i + w and i + w + 1 whatever the wrap mode.
                let [t00, t10, t01, t11] = if (0..w - 1).contains(&x0) && (0..h - 1).contains(&y0) {
                    let (i, w) = ((y0 * w + x0) as usize, w as usize);
                    [self.texel_at(i), self.texel_at(i + 1), self.texel_at(i + w), self.texel_at(i + w + 1)]
                } else {
                    [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)].map(|(x, y)| self.texel(x, y, wrap))
                };
                let top = t00 * (1.0 - dx) + t10 * dx;
                let bottom = t01 * (1.0 - dx) + t11 * dx;
                top * (1.0 - dy) + bottom * dy
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_by_two() -> TexImage {
        TexImage::from_ldr(2, 2, vec![[0, 0, 0], [100, 0, 0], [0, 200, 0], [0, 0, 40]])
    }

    #[test]
    fn nearest_picks_the_texel_the_point_falls_in() {
        let t = two_by_two();
        assert_eq!(t.lookup(Vec2::new(0.1, 0.1), Interpolation::Nearest, Wrap::Repeat), Vec3A::ZERO);
        assert_eq!(t.lookup(Vec2::new(0.9, 0.2), Interpolation::Nearest, Wrap::Repeat).x, 100.0);
        assert_eq!(t.lookup(Vec2::new(0.2, 0.9), Interpolation::Nearest, Wrap::Repeat).y, 200.0);
        // u = 1 exactly is the right edge, not past it.
        assert_eq!(t.lookup(Vec2::new(1.0, 1.0), Interpolation::Nearest, Wrap::Clamp).z, 40.0);
    }

    #[test]
    fn repeat_wraps_negative_coordinates() {
        let t = two_by_two();
        for (u, v) in [(0.3, 0.7), (0.8, 0.1), (0.55, 0.45)] {
            let at = |du: f32, dv: f32, i| t.lookup(Vec2::new(u + du, v + dv), i, Wrap::Repeat);
            for i in [Interpolation::Nearest, Interpolation::Bilinear] {
                let base = at(0.0, 0.0, i);
                for (du, dv) in [(-1.0, 0.0), (0.0, -3.0), (-2.0, -1.0), (5.0, 2.0)] {
                    assert!((at(du, dv, i) - base).abs().max_element() < 1e-3, "{i:?} ({u}+{du}, {v}+{dv})");
                }
            }
        }
    }

    #[test]
    fn bilinear_is_exact_at_texel_corners_and_blends_towards_the_next_texel() {
        let t = two_by_two();
        let b = |u, v| t.lookup(Vec2::new(u, v), Interpolation::Bilinear, Wrap::Clamp);
        assert_eq!(b(0.5, 0.0).x, 100.0);
        assert_eq!(b(0.25, 0.0).x, 50.0);
        assert_eq!(b(0.0, 0.25).y, 100.0);
        // Repeat blends the last column with the first.
        let r = t.lookup(Vec2::new(0.75, 0.0), Interpolation::Bilinear, Wrap::Repeat);
        assert_eq!(r.x, 50.0);
    }

    #[test]
    fn bilinear_blends_the_same_texels_inside_and_at_the_edges() {
        // A 5×4 image of distinct texels; lookups all over it, past its edges too, against
        // the four texels fetched one by one with the wrap mode.
        let texels: Vec<[u8; 3]> = (0..20u8).map(|i| [i * 12, 255 - i * 7, (i * 37) % 251]).collect();
        let t = TexImage::from_ldr(5, 4, texels);
        let mut rng = crate::sampling::SampleRng::new(3, 1, 4, 1);
        for wrap in [Wrap::Repeat, Wrap::Clamp] {
            for _ in 0..2000 {
                let uv = Vec2::new(rng.next_f32() * 1.6 - 0.3, rng.next_f32() * 1.6 - 0.3);
                let (u, v) = match wrap {
                    Wrap::Repeat => (uv.x - uv.x.floor(), uv.y - uv.y.floor()),
                    Wrap::Clamp => (uv.x.clamp(0.0, 1.0), uv.y.clamp(0.0, 1.0)),
                };
                let (x, y) = (u * 5.0, v * 4.0);
                let (x0, y0) = (x.floor(), y.floor());
                let (dx, dy) = (x - x0, y - y0);
                let at = |i: i64, j: i64| t.texel(x0 as i64 + i, y0 as i64 + j, wrap);
                let want =
                    (at(0, 0) * (1.0 - dx) + at(1, 0) * dx) * (1.0 - dy) + (at(0, 1) * (1.0 - dx) + at(1, 1) * dx) * dy;
                assert_eq!(t.lookup(uv, Interpolation::Bilinear, wrap), want, "{wrap:?} at {uv}");
            }
        }
    }
}
