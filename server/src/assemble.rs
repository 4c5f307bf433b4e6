//! Reassembly: an image's tiles summed in floating point in pass order (the same
//! `ImageAccumulator` that `tessera render` uses, so the farm's EXR is bit-identical),
//! then the outputs written from the complete image. Previews tone-map whatever is done
//! so far, as a whole.

use anyhow::{Context, Result};

use tessera_common::image::{finish_outputs, HdrImage};
use tessera_common::render::ImageAccumulator;
use tessera_common::wire::decode_pixels;

use crate::store::{ImageInfo, Store, TileRecord};

fn accumulate<'a>(
    store: &Store,
    job: &str,
    info: &ImageInfo,
    tiles: impl Iterator<Item = &'a TileRecord>,
) -> Result<ImageAccumulator> {
    let mut acc = ImageAccumulator::new(info.width, info.height);
    let mut tiles: Vec<&TileRecord> = tiles.collect();
    // Pass order per pixel is what makes the sum reproducible.
    tiles.sort_by_key(|t| (t.samples_start, t.index));
    for t in tiles {
        let bytes = store.load_tile(job, t.index)?;
        let px = decode_pixels(&bytes).context("tile file is not f32 data")?;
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

/// Assembles a complete image and writes `{name}.exr` and `{name}.png` (tone-mapped or
/// clamped as the camera asks).
pub fn assemble_image(store: &Store, job: &str, info: &ImageInfo, tiles: &[TileRecord]) -> Result<()> {
    let acc = accumulate(store, job, info, tiles.iter())?;
    let img = acc.finish(info.num_samples);
    write_outputs(store, job, info, &img)
}

pub fn write_outputs(store: &Store, job: &str, info: &ImageInfo, img: &HdrImage) -> Result<()> {
    let out = finish_outputs(img, &info.image_name, info.tonemap.as_ref());
    let exr = store.output_path(job, &format!("{}.exr", info.name));
    img.write_exr(&exr)?;
    if out.hdr_name.as_deref().is_some_and(|n| n.to_ascii_lowercase().ends_with(".hdr")) {
        img.write_hdr(&store.output_path(job, &format!("{}.hdr", info.name)))?;
    }
    let png = out.ldr.encode_png().map_err(anyhow::Error::msg)?;
    crate::store::write_atomic(&store.output_path(job, &format!("{}.png", info.name)), &png)?;
    Ok(())
}

/// The image so far, tone-mapped as a whole, as PNG bytes.
pub fn preview_png(store: &Store, job: &str, info: &ImageInfo, done: &[TileRecord]) -> Result<Vec<u8>> {
    let acc = accumulate(store, job, info, done.iter())?;
    let out = finish_outputs(&acc.preview(), &info.image_name, info.tonemap.as_ref());
    out.ldr.encode_png().map_err(anyhow::Error::msg)
}

/// The image so far as EXR bytes.
pub fn preview_exr(store: &Store, job: &str, info: &ImageInfo, done: &[TileRecord]) -> Result<Vec<u8>> {
    let acc = accumulate(store, job, info, done.iter())?;
    acc.preview().encode_exr().map_err(anyhow::Error::msg)
}
