//! Reassembly: an image's tiles summed in floating point in pass order (the same
//! `ImageAccumulator` that `tessera render` uses, so the farm's EXR is bit-identical),
//! then the outputs written durably from the complete image.

use anyhow::{Context, Result};
use std::sync::{Condvar, Mutex};

use tessera_proto::wire::decode_pixels;
use tessera_tracer::adaptive::AdaptiveImage;
use tessera_tracer::image::ExrChannel;
use tessera_tracer::image::HdrImage;
use tessera_tracer::output::{encode, ldr_image, Format, OutputFile};
use tessera_tracer::passes::{aux_samples, AuxImage, AUX_FLOATS};
use tessera_tracer::render::ImageAccumulator;
use tessera_tracer::Rect;

use crate::files::DataDir;
use crate::job::{ImageInfo, TileRecord};

/// The image's tiles summed, band by band: a grid's tiles share their rows, so a band of
/// tile rows is summed (in f64, 28 bytes a pixel) and divided on its own, and only the
/// f32 image (12 bytes a pixel) is whole. Each pixel still adds its tiles in pass order.
fn accumulate(
    files: &DataDir,
    job: &str,
    image: u32,
    info: &ImageInfo,
    tiles: &[TileRecord],
) -> Result<(HdrImage, Option<AuxImage>)> {
    let (w, h) = (info.width, info.height);
    let bands = bands_of(tiles, h);
    let mut by_band: Vec<Vec<&TileRecord>> = vec![Vec::new(); bands.len()];
    for t in tiles {
        let b = bands.partition_point(|&(y0, _)| y0 <= t.rect.y) - 1;
        by_band[b].push(t);
    }
    let mut img = HdrImage::new(w, h);
    // The passes' sums, from the tiles that carry them (each pixel's once).
    let mut aux = empty_aux(info);
    let mut source = files.tile_source(job, image);
    for (&(y0, rows), mut band) in bands.iter().zip(by_band) {
        let mut acc = ImageAccumulator::new(w, rows);
        // Pass order per pixel is what makes the sum reproducible.
        band.sort_by_key(|t| (t.samples_start, t.index));
        for t in band {
            let bytes = source.read(t)?;
            let px = decode_pixels(&bytes).context("a tile's result is not f32 data")?;
            let beauty = t.rect.area() * 3;
            anyhow::ensure!(
                px.len() == beauty + t.aux_len(),
                "tile {} has {} values, expected {}",
                t.index,
                px.len(),
                beauty + t.aux_len()
            );
            acc.add(Rect { y: t.rect.y - y0, ..t.rect }, &px[..beauty], t.samples_end - t.samples_start);
            if let (Some(a), true) = (aux.as_mut(), t.aux) {
                put_aux(a, t.rect, &px[beauty..]);
            }
        }
        let part = acc.finish(info.num_samples);
        let at = y0 as usize * w as usize * 3;
        img.data[at..at + part.data.len()].copy_from_slice(&part.data);
    }
    Ok((img, aux))
}

/// The bands of rows the tiles fall in, as (first row, rows): the tiles' own row ranges
/// when they cut the image into bands (a grid), else the whole image as one.
fn bands_of(tiles: &[TileRecord], height: u32) -> Vec<(u32, u32)> {
    let mut rows: Vec<(u32, u32)> = tiles.iter().map(|t| (t.rect.y, t.rect.height)).collect();
    rows.sort_unstable();
    rows.dedup();
    let mut next = 0;
    for &(y, h) in &rows {
        if y != next {
            return vec![(0, height)];
        }
        next = y + h;
    }
    if next == height {
        rows
    } else {
        vec![(0, height)]
    }
}

/// The passes' sums of an image that has them (passes or a denoise), all zero.
fn empty_aux(info: &ImageInfo) -> Option<AuxImage> {
    (!info.passes.is_empty() || info.denoise).then(|| AuxImage {
        width: info.width,
        height: info.height,
        sums: vec![0.0; info.width as usize * info.height as usize * AUX_FLOATS],
        aux_samples: aux_samples(info.num_samples),
    })
}

/// A tile's passes' sums (`values`, its rectangle's pixels in rows) into the image's.
fn put_aux(aux: &mut AuxImage, rect: Rect, values: &[f32]) {
    let row = rect.width as usize * AUX_FLOATS;
    for (r, line) in values.chunks_exact(row).enumerate() {
        let at = ((rect.y as usize + r) * aux.width as usize + rect.x as usize) * AUX_FLOATS;
        aux.sums[at..at + row].copy_from_slice(line);
    }
}

/// Assembles a complete image and writes `{name}.exr`, `{name}.png` (tone-mapped or
/// clamped as the camera asks) and, when the scene asked for one, `{name}.hdr`
/// (`finish_image`). Returns the denoise's seconds.
pub fn assemble_image(
    files: &DataDir,
    job: &str,
    image: u32,
    info: &ImageInfo,
    tiles: &[TileRecord],
    denoiser: &crate::denoiser::Denoiser,
) -> Result<Option<f64>> {
    let (img, aux) = accumulate(files, job, image, info, tiles)?;
    // Every pixel has the image's samples: the spp pass is that count.
    finish_image(files, job, info, &img, aux.as_ref(), &|_| info.num_samples as f32, denoiser)
}

/// Writes an image rendered to a target error from its passes' sums (`sums`), with the
/// render passes its first round's tiles carried (`aux_tiles`) and each pixel's samples
/// as the spp pass, as `tessera render --target-error --passes` writes it.
pub fn assemble_adaptive(
    files: &DataDir,
    job: &str,
    image: u32,
    info: &ImageInfo,
    sums: &AdaptiveImage,
    aux_tiles: &[TileRecord],
    denoiser: &crate::denoiser::Denoiser,
) -> Result<Option<f64>> {
    let mut aux = empty_aux(info);
    if let Some(a) = aux.as_mut() {
        let mut source = files.tile_source(job, image);
        for t in aux_tiles.iter().filter(|t| t.aux) {
            let px = decode_pixels(&source.read(t)?).context("a tile's result is not f32 data")?;
            let at = px.len().checked_sub(t.aux_len());
            let values = at.map(|at| &px[at..]).filter(|_| px.len() * 4 == t.result_bytes());
            let values = values.with_context(|| format!("tile {} has {} values, not its size", t.index, px.len()))?;
            put_aux(a, t.rect, values);
        }
    }
    let counts = aux.as_ref().map(|_| sums.pixel_samples()).unwrap_or_default();
    finish_image(files, job, info, &sums.image(), aux.as_ref(), &|i| counts[i] as f32, denoiser)
}

/// Writes an assembled image's files: its EXR with the render passes asked for as
/// layers (`spp` gives each pixel's samples); an image submitted with `denoise` is
/// denoised as `tessera render --denoise` does (the RT filter with the albedo and
/// normal passes, OIDN's own thread count and the server's `--denoise-mb`), written as
/// `{name}_denoised.exr`, and its 8-bit files made from that. Returns the denoise's
/// seconds.
fn finish_image(
    files: &DataDir,
    job: &str,
    info: &ImageInfo,
    img: &HdrImage,
    aux: Option<&AuxImage>,
    spp: &dyn Fn(usize) -> f32,
    denoiser: &crate::denoiser::Denoiser,
) -> Result<Option<f64>> {
    let layers = aux.map(|a| a.channels(&info.passes, spp)).unwrap_or_default();
    let denoised = match (aux, info.denoise) {
        (Some(aux), true) => {
            let oidn = denoiser.get().map_err(|e| anyhow::anyhow!("denoising image `{}`: {e}", info.name))?;
            let t = std::time::Instant::now();
            let mb = denoiser.max_memory_mb();
            let d = oidn.denoise(img, &aux.albedo(), &aux.normal(), 0, mb)?;
            Some((d, t.elapsed().as_secs_f64()))
        }
        _ => None,
    };
    write_outputs(files, job, info, img, &layers, denoised.as_ref().map(|(d, _)| d))?;
    Ok(denoised.map(|(_, s)| s))
}

/// Memory for assemblies at once (`--max-assembly-mb`): each takes its share before it
/// begins and waits while the others hold too much. Every image was checked at submit to
/// fit in the whole, so a wait always ends.
pub struct MemoryBudget {
    total: u64,
    used: Mutex<u64>,
    freed: Condvar,
}

/// A share of the budget, given back when dropped.
pub struct Share<'a> {
    budget: &'a MemoryBudget,
    bytes: u64,
}

impl MemoryBudget {
    pub fn new(total: u64) -> MemoryBudget {
        MemoryBudget { total, used: Mutex::new(0), freed: Condvar::new() }
    }

    /// Waits until `bytes` fit beside what the others hold (an image larger than the whole
    /// budget, from before the limit was lowered, waits until it is alone).
    pub fn take(&self, bytes: u64) -> Share<'_> {
        let mut used = self.used.lock().unwrap_or_else(|e| e.into_inner());
        while *used > 0 && *used + bytes > self.total {
            used = self.freed.wait(used).unwrap_or_else(|e| e.into_inner());
        }
        *used += bytes;
        Share { budget: self, bytes }
    }
}

impl Drop for Share<'_> {
    fn drop(&mut self) {
        let mut used = self.budget.used.lock().unwrap_or_else(|e| e.into_inner());
        *used -= self.bytes;
        self.budget.freed.notify_all();
    }
}

/// Images of more pixels than this encode their EXR and PNG one after the other: at
/// once, both encoders' buffers sit beside the image.
const ENCODE_APART_PIXELS: usize = 1 << 22;

/// Writes the files a complete image becomes (`ImageInfo::outputs`), each durably; the
/// EXR with `layers` (the render passes) beside the beauty; with `denoised`, that as
/// `{name}_denoised.exr` and the 8-bit files from it.
pub fn write_outputs(
    files: &DataDir,
    job: &str,
    info: &ImageInfo,
    img: &HdrImage,
    layers: &[ExrChannel],
    denoised: Option<&HdrImage>,
) -> Result<()> {
    if let (Some(d), Some(name)) = (denoised, info.denoised_output()) {
        files.write_output(job, &name, &d.encode_exr()?)?;
    }
    let shown = denoised.unwrap_or(img);
    let (hdr, ldr): (Vec<OutputFile>, Vec<OutputFile>) = info.outputs().into_iter().partition(|f| f.format.is_hdr());
    let write_hdr = || -> Result<()> {
        for f in &hdr {
            let bytes = match f.format {
                Format::Exr if !layers.is_empty() => img.encode_exr_with(layers)?,
                _ => encode(f.format, img, None)?,
            };
            files.write_output(job, &f.name, &bytes)?;
        }
        Ok(())
    };
    let write_ldr = || -> Result<()> {
        let eight_bit = ldr_image(shown, info.tonemap.as_ref());
        for f in &ldr {
            files.write_output(job, &f.name, &encode(f.format, shown, Some(&eight_bit))?)?;
        }
        Ok(())
    };
    if img.data.len() / 3 > ENCODE_APART_PIXELS {
        write_hdr()?;
        write_ldr()
    } else {
        // The EXR compresses while the 8-bit image is tone-mapped and encoded.
        let (h, l) = rayon::join(write_hdr, write_ldr);
        h.and(l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(x: u32, y: u32, width: u32, height: u32) -> TileRecord {
        TileRecord {
            index: 0,
            image: 0,
            rect: Rect { x, y, width, height },
            samples_start: 0,
            samples_end: 1,
            pass_samples: 0,
            ray_counts: false,
            aux: false,
            stored: None,
        }
    }

    #[test]
    fn assemblies_wait_for_their_share_of_the_memory() {
        let budget = std::sync::Arc::new(MemoryBudget::new(100));
        let a = budget.take(60);
        let waited = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let t = {
            let (budget, waited) = (budget.clone(), waited.clone());
            std::thread::spawn(move || {
                let _b = budget.take(60);
                waited.store(true, std::sync::atomic::Ordering::SeqCst);
            })
        };
        drop(a);
        t.join().unwrap();
        assert!(waited.load(std::sync::atomic::Ordering::SeqCst));
        // Alone, an image past the whole budget still goes; every share came back.
        drop(budget.take(500));
        assert_eq!(*budget.used.lock().unwrap(), 0);
    }

    #[test]
    fn a_grid_is_summed_by_its_rows_and_anything_else_whole() {
        let grid = [tile(0, 0, 8, 8), tile(8, 0, 8, 8), tile(0, 8, 8, 5), tile(8, 8, 8, 5)];
        assert_eq!(bands_of(&grid, 13), [(0, 8), (8, 5)]);
        let skewed = [tile(0, 0, 8, 8), tile(8, 0, 8, 6), tile(0, 8, 8, 5), tile(8, 6, 8, 7)];
        assert_eq!(bands_of(&skewed, 13), [(0, 13)]);
        assert_eq!(bands_of(&grid[..2], 13), [(0, 13)], "rows no tile covers");
    }
}
