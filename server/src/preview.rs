//! Previews of unfinished images, drawn at most `MAX_WIDTH` pixels wide whatever the
//! image's size. Each image's preview is a grid of cells, each the sample-weighted mean
//! of the finished pixel-samples that fall in it; finished tiles are added once, as they
//! arrive, and the encoded file is kept until another tile arrives. A bounded number of
//! images is kept (the least recently asked for goes first), so a preview costs at most
//! about `MAX_WIDTH`² × 16 bytes per kept image, not the image's own size.

use anyhow::{Context, Result};
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use tessera_proto::wire::decode_pixels;
use tessera_tracer::image::HdrImage;
use tessera_tracer::tonemap::{clamp_to_8bit, tonemap_photographic_over};

use crate::files::DataDir;
use crate::job::{ImageInfo, TileRecord};

/// The widest (and tallest) a preview is drawn.
pub const MAX_WIDTH: u32 = 1024;
/// Images whose previews are kept.
const MAX_KEPT: usize = 8;

struct Grid {
    /// Image pixels per preview pixel, along each side.
    scale: u32,
    width: u32,
    height: u32,
    sums: Vec<f32>,
    samples: Vec<f32>,
    added: HashSet<u32>,
    /// The last encoding: its format (true: PNG), the tiles it saw, the bytes.
    encoded: Option<(bool, usize, Vec<u8>)>,
}

impl Grid {
    fn new(info: &ImageInfo) -> Grid {
        let scale = info.width.max(info.height).div_ceil(MAX_WIDTH).max(1);
        let (width, height) = (info.width.div_ceil(scale), info.height.div_ceil(scale));
        let cells = (width * height) as usize;
        Grid {
            scale,
            width,
            height,
            sums: vec![0.0; cells * 3],
            samples: vec![0.0; cells],
            added: HashSet::new(),
            encoded: None,
        }
    }

    fn add(&mut self, t: &TileRecord, px: &[f32]) {
        let n = (t.samples_end - t.samples_start) as f32;
        for row in 0..t.rect.height {
            let y = (t.rect.y + row) / self.scale;
            for col in 0..t.rect.width {
                let x = (t.rect.x + col) / self.scale;
                let cell = (y * self.width + x) as usize;
                let src = ((row * t.rect.width + col) * 3) as usize;
                for c in 0..3 {
                    self.sums[cell * 3 + c] += px[src + c];
                }
                self.samples[cell] += n;
            }
        }
    }

    fn image(&self) -> HdrImage {
        let mut img = HdrImage::new(self.width, self.height);
        for (cell, &n) in self.samples.iter().enumerate() {
            if n > 0.0 {
                for c in 0..3 {
                    img.data[cell * 3 + c] = self.sums[cell * 3 + c] / n;
                }
            }
        }
        img
    }
}

/// A kept preview: when it was last asked for, and its grid.
type Kept = (u64, Arc<Mutex<Grid>>);

#[derive(Default)]
pub struct Previews {
    grids: Mutex<HashMap<(String, u32), Kept>>,
    clock: std::sync::atomic::AtomicU64,
}

impl Previews {
    /// The preview of image `index` of `job` as PNG (tone-mapped as a whole over the
    /// pixels rendered so far, as the camera asks) or EXR, from the finished tiles `done`.
    pub fn render(
        &self,
        files: &DataDir,
        job: &str,
        index: u32,
        info: &ImageInfo,
        done: &[TileRecord],
        png: bool,
    ) -> Result<Vec<u8>> {
        let grid = self.grid(job, index, info);
        let mut g = grid.lock().unwrap_or_else(|e| e.into_inner());
        let mut source = files.tile_source(job, index);
        for t in done {
            if g.added.contains(&t.index) {
                continue;
            }
            let bytes = source.read(t)?;
            let mut px = decode_pixels(&bytes).context("a tile file is not f32 data")?;
            let (area, passes) = (t.rect.area() * 3, t.pass_count() as usize);
            anyhow::ensure!(px.len() * 4 == t.result_bytes(), "tile {} has {} values", t.index, px.len());
            // A tile of several passes (an adaptive image's) is drawn with all of them.
            for k in 1..passes {
                for i in 0..area {
                    px[i] += px[k * area + i];
                }
            }
            px.truncate(area);
            g.add(t, &px);
            g.added.insert(t.index);
        }
        if let Some((format, seen, bytes)) = &g.encoded {
            if *format == png && *seen == g.added.len() {
                return Ok(bytes.clone());
            }
        }
        let img = g.image();
        let bytes = if png {
            // Tone-mapped over the rendered pixels only: the black of the rest would
            // wash them out.
            let rendered: Vec<bool> = g.samples.iter().map(|&n| n > 0.0).collect();
            match &info.tonemap {
                Some(t) => tonemap_photographic_over(&img, t, Some(&rendered)),
                None => clamp_to_8bit(&img),
            }
            .encode_png()
        } else {
            img.encode_exr()
        }?;
        let seen = g.added.len();
        g.encoded = Some((png, seen, bytes.clone()));
        Ok(bytes)
    }

    fn grid(&self, job: &str, index: u32, info: &ImageInfo) -> Arc<Mutex<Grid>> {
        let now = self.clock.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut grids = self.grids.lock().unwrap_or_else(|e| e.into_inner());
        let key = (job.to_string(), index);
        if let Some((used, g)) = grids.get_mut(&key) {
            *used = now;
            return g.clone();
        }
        if grids.len() >= MAX_KEPT {
            if let Some(oldest) = grids.iter().min_by_key(|(_, (used, _))| *used).map(|(k, _)| k.clone()) {
                grids.remove(&oldest);
            }
        }
        let g = Arc::new(Mutex::new(Grid::new(info)));
        grids.insert(key, (now, g.clone()));
        g
    }

    /// Drops a job's previews (it ended or was deleted).
    pub fn forget(&self, job: &str) {
        self.grids.lock().unwrap_or_else(|e| e.into_inner()).retain(|(j, _), _| j != job);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::Stored;
    use tessera_tracer::render::Rect;

    fn info(w: u32, h: u32) -> ImageInfo {
        ImageInfo {
            camera: 0,
            camera_id: "c".into(),
            image_name: "a.png".into(),
            name: "a".into(),
            width: w,
            height: h,
            num_samples: 4,
            tonemap: None,
            adaptive: None,
            scale: None,
            passes: Vec::new(),
            denoise: false,
        }
    }

    #[test]
    fn a_small_image_previews_at_full_size_with_sample_weighted_means() {
        let mut g = Grid::new(&info(4, 2));
        assert_eq!((g.scale, g.width, g.height), (1, 4, 2));
        let t = |s0, s1| TileRecord {
            index: 0,
            image: 0,
            rect: Rect { x: 0, y: 0, width: 4, height: 2 },
            samples_start: s0,
            samples_end: s1,
            pass_samples: 0,
            ray_counts: false,
            aux: false,
            stored: Some(Stored::File),
        };
        g.add(&t(0, 3), &[3.0; 24]);
        g.add(&t(3, 4), &[5.0; 24]);
        assert!(g.image().data.iter().all(|&v| v == 2.0), "(3 + 5) / 4 samples");
    }

    #[test]
    fn a_huge_image_previews_at_most_max_width() {
        let g = Grid::new(&info(16384, 9000));
        assert_eq!((g.scale, g.width, g.height), (16, 1024, 563));
        let g = Grid::new(&info(1025, 10));
        assert!(g.width <= MAX_WIDTH && g.scale == 2);
    }
}
