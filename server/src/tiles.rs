//! Cutting a job's images into tiles: a rectangle of one image over one sample pass.
//! Tiles carry about the same work whatever the sample count, and are ordered so that
//! a preview fills in evenly over the whole image rather than row by row.

use tessera_common::render::{sample_passes, Rect};

use crate::store::{ImageInfo, TileRecord};

/// Pixel-samples a tile aims at: big enough that a round trip (about 1 ms on loopback)
/// is small beside the render, small enough that a few workers share an image
/// (see the farm overhead figures in BENCHMARKS.md).
const TARGET_TILE_WORK: u32 = 262_144;
const MIN_SIDE: u32 = 16;
const MAX_SIDE: u32 = 128;

/// The tile side for an image: `requested` if non-zero, else from the work target.
pub fn tile_side(info: &ImageInfo, requested: u32) -> u32 {
    if requested > 0 {
        return requested.clamp(1, 4096);
    }
    let pass = sample_passes(info.num_samples)[0].len() as u32;
    let side = ((TARGET_TILE_WORK / pass.max(1)) as f64).sqrt() as u32;
    // At least 16 tiles per image, so that a few workers balance.
    let cap = (((info.width * info.height) as f64 / 16.0).sqrt() as u32).max(MIN_SIDE);
    side.clamp(MIN_SIDE, MAX_SIDE).min(cap) / 8 * 8
}

/// Every tile of every image, in dispatch order: image by image, pass by pass, and
/// within a pass in a golden-ratio stride through the grid.
pub fn plan_tiles(images: &[ImageInfo], requested_side: u32) -> Vec<TileRecord> {
    let mut out = Vec::new();
    for (ii, info) in images.iter().enumerate() {
        let side = tile_side(info, requested_side).max(1);
        let (nx, ny) = (info.width.div_ceil(side), info.height.div_ceil(side));
        let n = (nx * ny) as u64;
        let mut step = ((n as f64) * 0.618_033_988_75) as u64;
        while step > 1 && gcd(step, n) != 1 {
            step -= 1;
        }
        let step = step.max(1);
        for pass in sample_passes(info.num_samples) {
            for k in 0..n {
                let g = (k * step) % n;
                let (tx, ty) = ((g % nx as u64) as u32, (g / nx as u64) as u32);
                let rect = Rect {
                    x: tx * side,
                    y: ty * side,
                    width: side.min(info.width - tx * side),
                    height: side.min(info.height - ty * side),
                };
                out.push(TileRecord {
                    index: out.len() as u32,
                    image: ii as u32,
                    rect,
                    samples_start: pass.start,
                    samples_end: pass.end,
                    done: false,
                });
            }
        }
    }
    out
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(w: u32, h: u32, spp: u32) -> ImageInfo {
        ImageInfo {
            camera: 0,
            camera_id: "1".into(),
            image_name: "a.png".into(),
            name: "a".into(),
            width: w,
            height: h,
            num_samples: spp,
            tonemap: None,
        }
    }

    #[test]
    fn tiles_cover_every_pixel_once_per_pass() {
        for (w, h, spp, side) in [(37, 23, 1, 8), (800, 800, 100, 0), (5, 3, 1, 0)] {
            let t = plan_tiles(&[info(w, h, spp)], side);
            let passes = sample_passes(spp);
            for p in &passes {
                let mut cover = vec![0u8; (w * h) as usize];
                for tile in t.iter().filter(|t| t.samples_start == p.start) {
                    for y in tile.rect.y..tile.rect.y + tile.rect.height {
                        for x in tile.rect.x..tile.rect.x + tile.rect.width {
                            cover[(y * w + x) as usize] += 1;
                        }
                    }
                }
                assert!(cover.iter().all(|&c| c == 1), "{w}x{h} spp {spp}");
            }
            assert!(t.iter().enumerate().all(|(i, t)| t.index == i as u32));
        }
    }
}
