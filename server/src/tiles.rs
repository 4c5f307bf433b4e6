//! Cutting a job's images into tiles: a rectangle of one image over one sample pass.
//! Tiles carry about the same work whatever the sample count, and are ordered so that
//! a preview fills in evenly over the whole image rather than row by row. The job caps
//! are checked here too, by arithmetic before any tile is planned, so that a small upload
//! that asks for a huge render costs nothing.

use serde_json::json;
use tessera_tracer::adaptive::{AdaptiveImage, Work};
use tessera_tracer::render::{sample_passes, Rect, PASS_SAMPLES};

use crate::error::ApiError;
use crate::job::{ImageInfo, TileRecord};

/// The largest tile side: a tile result is at most this² × 12 bytes (12 MiB), which is
/// what the tile upload route reads at most.
pub const MAX_TILE_SIDE: u32 = 1024;
pub const MAX_TILE_BYTES: usize = (MAX_TILE_SIDE * MAX_TILE_SIDE * 12) as usize;

/// What one job may ask for (each a server flag).
#[derive(Debug, Clone, Copy)]
pub struct JobCaps {
    pub max_pixel_samples: u64,
    pub max_tiles: u64,
    pub min_tile_side: u32,
    /// Bytes the assembly of one image may take (`assembly_bytes`).
    pub max_assembly_bytes: u64,
    /// The scratch of one denoise (`--denoise-mb`), counted in a denoised image's.
    pub denoise_scratch_bytes: u64,
}

/// The server's peak memory a pixel while it assembles an image: measured 36.8 at 4096²
/// (`memory::a_4096_image_is_assembled_in_a_bounded_number_of_bytes_a_pixel`), rounded
/// up. Its f32 image (12), the EXR's compressed blocks and the file's bytes, or the
/// tone-mapped copy and the PNG.
pub const ASSEMBLY_BYTES_PER_PIXEL: u64 = 40;

/// Bytes a pixel the render passes add to an assembly: their sums (`AUX_FLOATS` f32)
/// and their channels (an f32 each), and the EXR's planes of every channel.
pub fn passes_bytes_per_pixel(passes: &[tessera_tracer::passes::Pass]) -> u64 {
    if passes.is_empty() {
        return 0;
    }
    let channels: usize = passes.iter().map(|p| p.channels().len()).sum();
    (4 * tessera_tracer::passes::AUX_FLOATS + 8 * (channels + 3)) as u64
}

/// Bytes a pixel a denoise adds: the passes' sums, the albedo and normal taken out of
/// them, OIDN's copies of its inputs and its output, and the denoised image's EXR
/// (7 × 12 f32 triples and the sums' 32). OIDN's scratch comes on top, within the
/// library's own cap.
pub const DENOISE_BYTES_PER_PIXEL: u64 = 7 * 12 + 4 * tessera_tracer::passes::AUX_FLOATS as u64;

/// An image's assembly at its peak, about: `ASSEMBLY_BYTES_PER_PIXEL` a pixel and what
/// its passes and denoise add, and the denoise's scratch (`denoise_scratch`, OIDN's
/// `maxMemoryMB`) when it is denoised.
pub fn assembly_bytes(info: &ImageInfo, denoise_scratch: u64) -> u64 {
    let pixels = u64::from(info.width) * u64::from(info.height);
    let scratch = if info.denoise { denoise_scratch } else { 0 };
    pixels.saturating_mul(assembly_bytes_per_pixel(info)).saturating_add(scratch)
}

fn assembly_bytes_per_pixel(info: &ImageInfo) -> u64 {
    ASSEMBLY_BYTES_PER_PIXEL
        + passes_bytes_per_pixel(&info.passes)
        + if info.denoise { DENOISE_BYTES_PER_PIXEL } else { 0 }
}

fn cap_error(cap: &str, flag: &str, limit: u64, value: u64, msg: String) -> ApiError {
    ApiError::unprocessable("job_too_large", msg)
        .with_details(json!({ "cap": cap, "limit": limit, "value": value, "flag": flag }))
}

/// Checks a job against the caps; returns the number of tiles it will have.
pub fn check_caps(images: &[ImageInfo], requested_side: u32, caps: &JobCaps) -> Result<u64, ApiError> {
    if requested_side > 0 && requested_side < caps.min_tile_side {
        return Err(cap_error(
            "min_tile_size",
            "--min-tile-size",
            caps.min_tile_side as u64,
            requested_side as u64,
            format!(
                "tile_size {requested_side} is below the server's minimum of {} pixels (--min-tile-size)",
                caps.min_tile_side
            ),
        ));
    }
    if requested_side > MAX_TILE_SIDE {
        return Err(ApiError::unprocessable(
            "bad_tile_size",
            format!("tile_size {requested_side} is above the largest tile side, {MAX_TILE_SIDE} pixels"),
        ));
    }
    let work: u64 = images.iter().map(|i| i.work()).fold(0u64, u64::saturating_add);
    if work > caps.max_pixel_samples {
        return Err(cap_error(
            "max_pixel_samples",
            "--max-pixel-samples",
            caps.max_pixel_samples,
            work,
            format!(
                "the job asks for {work} pixel-samples (width × height × samples over its cameras), more than the \
                 server's limit of {} (--max-pixel-samples)",
                caps.max_pixel_samples
            ),
        ));
    }
    let tiles: u64 = images.iter().map(|i| tile_count(i, requested_side)).fold(0u64, u64::saturating_add);
    if tiles > caps.max_tiles {
        return Err(cap_error(
            "max_tiles",
            "--max-tiles",
            caps.max_tiles,
            tiles,
            format!(
                "the job would be cut into {tiles} tiles, more than the server's limit of {} (--max-tiles); \
                 ask for larger tiles or fewer samples",
                caps.max_tiles
            ),
        ));
    }
    for i in images {
        let bytes = assembly_bytes(i, caps.denoise_scratch_bytes);
        if bytes > caps.max_assembly_bytes {
            return Err(cap_error(
                "max_assembly_mb",
                "--max-assembly-mb",
                caps.max_assembly_bytes >> 20,
                bytes >> 20,
                format!(
                    "image `{}` is {}×{}: assembling it would take about {} MiB{}, more than the server's limit of {} \
                     MiB (--max-assembly-mb)",
                    i.name,
                    i.width,
                    i.height,
                    bytes >> 20,
                    if i.denoise {
                        format!(" ({} MiB of it the denoise's scratch, --denoise-mb)", caps.denoise_scratch_bytes >> 20)
                    } else {
                        String::new()
                    },
                    caps.max_assembly_bytes >> 20
                ),
            ));
        }
    }
    Ok(tiles)
}

/// How many tiles `plan_tiles` cuts an image into, without planning them; for an image
/// rendered to a target error, the most its rounds can add up to (every grid tile in
/// every round: the first, then one a doubling up to the cap).
pub fn tile_count(info: &ImageInfo, requested_side: u32) -> u64 {
    if info.adaptive.is_some() {
        let img = AdaptiveImage::new(info.width, info.height, info.num_samples);
        let doublings = (img.pass_count().max(2) as f64 / 2.0).log2().ceil() as u64;
        return img.tile_count() as u64 * (1 + doublings);
    }
    let side = tile_side(info, requested_side).max(1) as u64;
    let passes = info.num_samples.max(1).div_ceil(PASS_SAMPLES) as u64;
    (info.width as u64).div_ceil(side) * (info.height as u64).div_ceil(side) * passes
}

/// Pixel-samples a tile aims at: big enough that a round trip (about 1 ms on loopback)
/// is small beside the render, small enough that a few workers share an image
/// (see the farm overhead figures in BENCHMARKS.md).
const TARGET_TILE_WORK: u32 = 262_144;
const MIN_SIDE: u32 = 16;
const MAX_SIDE: u32 = 128;

/// The tile side for an image: `requested` if non-zero, else from the work target.
pub fn tile_side(info: &ImageInfo, requested: u32) -> u32 {
    if requested > 0 {
        return requested.clamp(1, MAX_TILE_SIDE);
    }
    // The first pass's length (not `sample_passes`, which lists every pass).
    let pass = info.num_samples.clamp(1, PASS_SAMPLES);
    let side = ((TARGET_TILE_WORK / pass.max(1)) as f64).sqrt() as u32;
    // At least 16 tiles per image, so that a few workers balance.
    let cap = (((info.width * info.height) as f64 / 16.0).sqrt() as u32).max(MIN_SIDE);
    side.clamp(MIN_SIDE, MAX_SIDE).min(cap) / 8 * 8
}

/// The tiles of one round of an image rendered to a target error (`image`, numbered from
/// `first_index`): the round's runs of grid tiles (`AdaptiveImage::runs`), each about the
/// work of a tile of a uniform image, every pass's sums in one result.
pub fn plan_round(
    image: u32,
    info: &ImageInfo,
    img: &AdaptiveImage,
    round: &[Work],
    first_index: u32,
) -> Vec<TileRecord> {
    img.runs(round, TARGET_TILE_WORK as u64)
        .into_iter()
        .enumerate()
        .map(|(k, run)| {
            let samples = img.passes_samples(&run.passes);
            TileRecord {
                index: first_index + k as u32,
                image,
                rect: run.rect,
                samples_start: samples.start,
                samples_end: samples.end,
                pass_samples: info.pass_samples(),
                ray_counts: info.ray_counts(),
                // The first round's runs cover every pixel once, from sample 0.
                aux: info.carries_aux(samples.start),
                stored: None,
            }
        })
        .collect()
}

/// Every tile of every image, in dispatch order: image by image, pass by pass, and
/// within a pass in a golden-ratio stride through the grid. An image rendered to a
/// target error gets its first round only; the job book plans the others.
pub fn plan_tiles(images: &[ImageInfo], requested_side: u32) -> Vec<TileRecord> {
    let mut out = Vec::new();
    for (ii, info) in images.iter().enumerate() {
        if let Some(spec) = info.adaptive {
            out.extend(first_round(ii as u32, info, spec, out.len() as u32));
            continue;
        }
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
                    pass_samples: 0,
                    ray_counts: false,
                    aux: info.carries_aux(pass.start),
                    stored: None,
                });
            }
        }
    }
    out
}

/// The first round of an image rendered to a target error.
fn first_round(image: u32, info: &ImageInfo, spec: crate::job::AdaptiveSpec, first: u32) -> Vec<TileRecord> {
    let img = AdaptiveImage::new(info.width, info.height, info.num_samples);
    let round = img.next_round(spec.target_error);
    plan_round(image, info, &img, &round, first)
}

/// The tiles of a re-run: the same images rendered as `old` (the first job's tiles)
/// planned them, so that the re-run's tiles, and so its bytes, are the first job's.
/// Images of sample counts get `old`'s tiles again, unfinished; an image rendered to a
/// target error its first round (the book plans the others, as for any job).
pub fn replan(images: &[ImageInfo], old: &[TileRecord]) -> Vec<TileRecord> {
    let mut out: Vec<TileRecord> = Vec::new();
    for (ii, info) in images.iter().enumerate() {
        if let Some(spec) = info.adaptive {
            out.extend(first_round(ii as u32, info, spec, out.len() as u32));
            continue;
        }
        for t in old.iter().filter(|t| t.image == ii as u32) {
            out.push(TileRecord { index: out.len() as u32, stored: None, ..*t });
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
    use crate::job::Stored;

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
            adaptive: None,
            scale: None,
            passes: Vec::new(),
            denoise: false,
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
            assert_eq!(t.len() as u64, tile_count(&info(w, h, spp), side));
        }
    }

    #[test]
    fn a_re_run_gets_the_tiles_its_first_job_was_planned() {
        let mut adaptive = info(40, 30, 64);
        adaptive.adaptive = Some(crate::job::AdaptiveSpec { target_error: 1e-3, time_limit_s: None, ray_counts: true });
        let images = [info(37, 23, 300), adaptive, info(5, 3, 1)];
        let first = plan_tiles(&images, 8);
        // The first job's adaptive rounds went on and its tiles finished: a re-run starts over.
        let mut old: Vec<TileRecord> = first.iter().map(|t| TileRecord { stored: Some(Stored::File), ..*t }).collect();
        old.extend(plan_tiles(&images[1..2], 0).into_iter().map(|t| TileRecord { image: 1, ..t }));
        assert_eq!(replan(&images, &old), first);
    }

    proptest::proptest! {
    // A fixed seed: the suite is deterministic (a failure reproduces as it is).
    #![proptest_config(proptest::test_runner::Config {
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_0002),
        failure_persistence: None,
        ..proptest::test_runner::Config::default()
    })]
    /// Property: for any sizes, sample counts and tile sides, the tiles of each image
    /// cover every pixel-sample exactly once, and `tile_count` counts them.
    #[test]
    fn tiles_cover_every_pixel_sample_exactly_once(
        sizes in proptest::collection::vec((1u32..90, 1u32..70, 1u32..200), 1..4),
        side in proptest::prop_oneof![proptest::strategy::Just(0u32), 1u32..40],
    ) {
        let images: Vec<ImageInfo> = sizes.iter().map(|&(w, h, spp)| info(w, h, spp)).collect();
        let tiles = plan_tiles(&images, side);
        assert_eq!(tiles.len() as u64, images.iter().map(|i| tile_count(i, side)).sum::<u64>());
        for (k, img) in images.iter().enumerate() {
            let mut cover = vec![0u32; (img.width * img.height) as usize];
            for t in tiles.iter().filter(|t| t.image == k as u32) {
                assert!(t.samples_start < t.samples_end && t.samples_end <= img.num_samples);
                for y in t.rect.y..t.rect.y + t.rect.height {
                    for x in t.rect.x..t.rect.x + t.rect.width {
                        cover[(y * img.width + x) as usize] += t.samples_end - t.samples_start;
                    }
                }
            }
            assert!(cover.iter().all(|&c| c == img.num_samples), "{img:?} side {side}");
        }
    }
    }

    #[test]
    fn caps_refuse_before_planning() {
        let caps = JobCaps {
            max_pixel_samples: 100_000_000_000,
            max_tiles: 100_000,
            min_tile_side: 8,
            max_assembly_bytes: u64::MAX,
            denoise_scratch_bytes: 0,
        };
        let huge = info(16384, 16384, 1_000_000);
        let e = check_caps(&[huge], 0, &caps).unwrap_err();
        assert_eq!((e.status.as_u16(), e.details["flag"].as_str()), (422, Some("--max-pixel-samples")));
        let e = check_caps(&[info(16384, 16384, 1)], 8, &caps).unwrap_err();
        assert_eq!(e.details["flag"], "--max-tiles");
        let e = check_caps(&[info(64, 64, 1)], 4, &caps).unwrap_err();
        assert_eq!(e.details["flag"], "--min-tile-size");
        assert_eq!(check_caps(&[info(64, 64, 100)], 16, &caps).unwrap(), 16 * 2);
        // A denoised image counts the filter's scratch: one that fits without it does
        // not with it, and the message names the flag that sets it.
        let caps = JobCaps { max_assembly_bytes: 64 << 20, denoise_scratch_bytes: 512 << 20, ..caps };
        let mut denoised = info(256, 256, 4);
        assert!(check_caps(std::slice::from_ref(&denoised), 0, &caps).is_ok());
        denoised.denoise = true;
        let e = check_caps(&[denoised], 0, &caps).unwrap_err();
        assert_eq!(e.details["flag"], "--max-assembly-mb");
        assert!(e.message.contains("512 MiB of it the denoise's scratch, --denoise-mb"), "{}", e.message);
    }

    #[test]
    fn the_largest_round_at_the_largest_cap_fits_a_tile_body() {
        use tessera_tracer::adaptive::MAX_CAP;
        // One grid tile whose halves always differ: refined round after round to the cap,
        // as fast as a tile may grow.
        let mut i = info(32, 32, MAX_CAP);
        i.adaptive = Some(crate::job::AdaptiveSpec { target_error: 0.0, time_limit_s: None, ray_counts: true });
        let mut img = AdaptiveImage::new(32, 32, MAX_CAP);
        let mut largest = 0;
        loop {
            let round = img.next_round(1e-12);
            if round.is_empty() {
                break;
            }
            for t in plan_round(0, &i, &img, &round, 0) {
                largest = largest.max(t.result_bytes());
                let passes = t.samples_start / t.pass_samples..t.samples_end.div_ceil(t.pass_samples);
                for p in passes {
                    let n = img.pass_samples(p).len() as f32;
                    img.add(0, p, &vec![n * (1 + p % 2) as f32; 32 * 32 * 3]).unwrap();
                }
            }
        }
        assert_eq!(img.tile_samples(0), MAX_CAP);
        assert!((MAX_TILE_BYTES / 2..=MAX_TILE_BYTES).contains(&largest), "{largest} bytes");
        // And the worst a round can do: a grid tile from a quarter of the cap to all of it.
        let passes = img.pass_count() as usize;
        assert!(32 * 32 * 12 * (passes - passes / 4) <= MAX_TILE_BYTES);
    }
}
