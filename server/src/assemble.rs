//! Reassembly: an image's tiles summed in floating point in pass order (the same
//! `ImageAccumulator` that `tessera render` uses, so the farm's EXR is bit-identical),
//! then the outputs written durably from the complete image.

use anyhow::{Context, Result};

use tessera_common::image::HdrImage;
use tessera_common::output::finish_outputs;
use tessera_common::render::ImageAccumulator;
use tessera_common::wire::decode_pixels;

use crate::files::DataDir;
use crate::job::{ImageInfo, TileRecord};

fn accumulate(
    files: &DataDir,
    job: &str,
    image: u32,
    info: &ImageInfo,
    tiles: &[TileRecord],
) -> Result<ImageAccumulator> {
    let mut acc = ImageAccumulator::new(info.width, info.height);
    let mut tiles: Vec<&TileRecord> = tiles.iter().collect();
    // Pass order per pixel is what makes the sum reproducible.
    tiles.sort_by_key(|t| (t.samples_start, t.index));
    let mut source = files.tile_source(job, image);
    for t in tiles {
        let bytes = source.read(t)?;
        let px = decode_pixels(&bytes).context("a tile's result is not f32 data")?;
        anyhow::ensure!(
            px.len() == t.rect.area() * 3,
            "tile {} has {} values, expected {}",
            t.index,
            px.len(),
            t.rect.area() * 3
        );
        acc.add(t.rect, &px, t.samples_end - t.samples_start);
    }
    Ok(acc)
}

/// Assembles a complete image and writes `{name}.exr`, `{name}.png` (tone-mapped or
/// clamped as the camera asks) and, when the scene asked for one, `{name}.hdr`.
pub fn assemble_image(files: &DataDir, job: &str, image: u32, info: &ImageInfo, tiles: &[TileRecord]) -> Result<()> {
    let acc = accumulate(files, job, image, info, tiles)?;
    let img = acc.finish(info.num_samples);
    write_outputs(files, job, info, &img)
}

pub fn write_outputs(files: &DataDir, job: &str, info: &ImageInfo, img: &HdrImage) -> Result<()> {
    // The EXR compresses while the 8-bit image is tone-mapped and encoded.
    let (exr, png) = rayon::join(
        || img.encode_exr(),
        || finish_outputs(img, &info.image_name, info.tonemap.as_ref()).ldr.encode_png(),
    );
    files.write_output(job, &format!("{}.exr", info.name), &exr?)?;
    if info.wants_hdr() {
        let hdr = img.encode_hdr()?;
        files.write_output(job, &format!("{}.hdr", info.name), &hdr)?;
    }
    files.write_output(job, &format!("{}.png", info.name), &png?)?;
    Ok(())
}
