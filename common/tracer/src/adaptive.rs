//! Rendering to a target error. An image is cut into fixed tiles (`TILE_SIDE`), each
//! rendered in passes of a fixed length; a tile's error is estimated from its own passes
//! (the even passes against the odd ones), and each round gives more passes to the tiles
//! whose estimated error contributes most, until the image's estimate reaches the target
//! or every tile has the sample cap. Every decision is a function of the tiles' pass
//! sums alone — never of time, thread, worker or order of arrival — so whoever feeds an
//! `AdaptiveImage` the same passes (a direct render, the farm) makes the same rounds and
//! gets the same image to the bit.
//!
//! The estimator (also in ARCHITECTURE.md): for a value with mean μ over n samples,
//! split into the even passes' mean a (m_e samples) and the odd passes' b (m_o),
//! `(a − b)² · m_e · m_o / n²` is an unbiased estimate of Var(μ) whatever the split, and
//! as a sum of the same independent samples it has the same spread as the error
//! `(μ − r)²` it estimates. It is made relative as `tessera bench` makes the true error,
//! `/ (μ² + 0.01)` (μ standing in for the reference, which slightly lowers the estimate
//! where the noise is comparable to the value) and capped at 1 per value, like the
//! bench's firefly-robust `rel_mse_capped`. A tile's estimate is the mean of its values',
//! the image's the mean of its tiles' weighted by area.

use rayon::prelude::*;
use std::ops::Range;
use std::time::Instant;

use crate::compare::OUTLIER_TERM;
use crate::image::{HdrImage, LdrImage};
use crate::render::{render_rect_into, Rect, RenderStats};
use crate::world::World;

/// The side of the tiles whose error is estimated and refined on its own.
pub const TILE_SIDE: u32 = 32;
/// The longest pass: short passes keep the first round cheap and let a time limit stop
/// close to its mark.
pub const MAX_PASS_SAMPLES: u32 = 8;
/// The least share of the mean allocation a tile is given.
pub const FLOOR_SHARE: f64 = 0.125;
/// How many times its samples a tile may grow by in one round.
pub const MAX_GROWTH: f64 = 4.0;
/// The sample cap of a render to a target error when `--max-samples` does not give one.
pub const DEFAULT_CAP: u32 = 4096;
/// The largest cap. A round takes a grid tile from a quarter of the cap to all of it at
/// most: at this cap 768 passes of 12 KiB, 9 MiB of sums, under the largest tile result
/// the farm takes (12 MiB; `server::tiles`' tests hold it).
pub const MAX_CAP: u32 = 8192;

/// The passes of a tile to render next, by pass index.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Work {
    pub tile: usize,
    pub passes: Range<u32>,
}

/// A pass given out of order, or a result of the wrong size.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AdaptiveError {
    #[error("tile {tile} has no pass {pass} to add (it expects pass {expected})")]
    OutOfOrder { tile: usize, pass: u32, expected: u32 },
    #[error("tile {tile}: {got} values where its rectangle holds {want}")]
    WrongSize { tile: usize, got: usize, want: usize },
    #[error("no tile {0}")]
    NoTile(usize),
    #[error("{0:?} is not a run of whole tiles of one grid row")]
    NotARun(Rect),
    #[error("the run from tile {tile} reports rays that are not two integers below 2^24")]
    BadRays { tile: usize },
}

/// The f32 values a run's result gives each of its grid tiles' rays.
pub const RAY_WORDS: usize = 2;

/// A ray count as two f32 holding integers below 2^24 (exact, finite), most significant
/// first: a result is f32 throughout, and the allocation needs the count exactly (summed
/// in any grouping of passes, it must come out the same on the farm as in one process).
pub fn encode_rays(rays: u64) -> [f32; RAY_WORDS] {
    let rays = rays.min((1 << 48) - 1);
    [(rays >> 24) as f32, (rays & 0xff_ffff) as f32]
}

/// `encode_rays` back; None unless both are integers in [0, 2^24).
pub fn decode_rays([hi, lo]: [f32; RAY_WORDS]) -> Option<u64> {
    let word = |v: f32| (v >= 0.0 && v < (1 << 24) as f32 && v.fract() == 0.0).then_some(v as u64);
    Some(word(hi)? << 24 | word(lo)?)
}

/// The rays of each grid tile of a run over `rect` (left to right), from its pixels'
/// rays (row-major, as `render::render_passes` gives them).
pub fn rays_by_tile(rect: Rect, pixel_rays: &[u64]) -> Vec<u64> {
    let mut out = vec![0u64; rect.width.div_ceil(TILE_SIDE) as usize];
    for (i, &r) in pixel_rays.iter().enumerate() {
        out[(i % rect.width as usize) / TILE_SIDE as usize] += r;
    }
    out
}

/// Values in the result of a run over `rect` of `passes` passes: the sums, and with
/// `rays` each grid tile's rays (`RAY_WORDS` values a tile).
pub fn run_result_len(rect: Rect, passes: usize, rays: bool) -> usize {
    rect.area() * 3 * passes + if rays { rect.width.div_ceil(TILE_SIDE) as usize * RAY_WORDS } else { 0 }
}

/// The pass length of a render capped at `cap` samples: a function of the cap alone.
pub fn pass_len(cap: u32) -> u32 {
    (cap.max(1) / 2).clamp(1, MAX_PASS_SAMPLES)
}

/// Tiles of one row of the grid that take the same passes in a round, as one rectangle:
/// the farm's unit of work (one lease, one result of every pass's sums in pass order).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TileRun {
    pub rect: Rect,
    pub passes: Range<u32>,
}

/// An image being rendered to a target error: its tiles' pass sums and the estimates made
/// from them.
#[derive(Debug, Clone)]
pub struct AdaptiveImage {
    pub width: u32,
    pub height: u32,
    /// Samples per pixel at most.
    pub cap: u32,
    pass_len: u32,
    tiles: Vec<TileSums>,
}

/// One tile's passes so far. Each tile keeps its own sums, so that tiles render and add
/// in parallel.
#[derive(Debug, Clone)]
struct TileSums {
    rect: Rect,
    /// Passes received: always passes `0..passes`.
    passes: u32,
    /// Every pass's sums, added in pass order (the image), row-major in the tile.
    sums: Vec<f64>,
    /// The even passes' sums alone.
    even: Vec<f64>,
    /// The estimate, once the tile has both an even and an odd pass.
    error: Option<f64>,
    /// Rays traced for its passes so far (0 where its results carried none: an image
    /// submitted to a farm before tiles reported them).
    rays: u64,
}

impl AdaptiveImage {
    pub fn new(width: u32, height: u32, cap: u32) -> Self {
        let cap = cap.max(1);
        let mut tiles = Vec::new();
        for y in (0..height).step_by(TILE_SIDE as usize) {
            for x in (0..width).step_by(TILE_SIDE as usize) {
                let rect = Rect { x, y, width: TILE_SIDE.min(width - x), height: TILE_SIDE.min(height - y) };
                let n = rect.area() * 3;
                tiles.push(TileSums { rect, passes: 0, sums: vec![0.0; n], even: vec![0.0; n], error: None, rays: 0 });
            }
        }
        AdaptiveImage { width, height, cap, pass_len: pass_len(cap), tiles }
    }

    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }

    pub fn tile_rect(&self, t: usize) -> Rect {
        self.tiles[t].rect
    }

    /// How many passes make up the cap.
    pub fn pass_count(&self) -> u32 {
        self.cap.div_ceil(self.pass_len)
    }

    /// The sample indices of pass `p`.
    pub fn pass_samples(&self, p: u32) -> Range<u32> {
        p * self.pass_len..((p + 1) * self.pass_len).min(self.cap)
    }

    /// The sample indices of passes `passes`.
    pub fn passes_samples(&self, passes: &Range<u32>) -> Range<u32> {
        self.pass_samples(passes.start).start..self.pass_samples(passes.end.max(passes.start + 1) - 1).end
    }

    /// A round's work as runs of neighbouring tiles of one grid row with the same passes,
    /// each at most `max_work` pixel-samples (but at least one tile).
    pub fn runs(&self, round: &[Work], max_work: u64) -> Vec<TileRun> {
        let columns = self.width.div_ceil(TILE_SIDE) as usize;
        let mut work: Vec<&Work> = round.iter().collect();
        work.sort_by_key(|w| w.tile);
        let mut runs: Vec<(TileRun, usize)> = Vec::new();
        for w in work {
            let r = self.tiles[w.tile].rect;
            let samples = self.passes_samples(&w.passes).len() as u64;
            if let Some((run, last)) = runs.last_mut() {
                let next_to = *last + 1 == w.tile && w.tile % columns != 0;
                let work = (run.rect.area() + r.area()) as u64 * samples;
                if next_to && run.passes == w.passes && work <= max_work {
                    run.rect.width += r.width;
                    *last = w.tile;
                    continue;
                }
            }
            runs.push((TileRun { rect: r, passes: w.passes.clone() }, w.tile));
        }
        runs.into_iter().map(|(run, _)| run).collect()
    }

    /// Adds a run's result (`run_result_len` values): for each of its passes in order,
    /// the sums of its whole rectangle, row-major; then, when it carries them, each grid
    /// tile's rays (`encode_rays`), left to right.
    pub fn add_run(&mut self, run: &TileRun, data: &[f32]) -> Result<(), AdaptiveError> {
        let area = run.rect.area();
        let sums = area * 3 * run.passes.len();
        let first = self.tile_at(run.rect.x, run.rect.y).ok_or(AdaptiveError::NotARun(run.rect))?;
        let with_rays = run_result_len(run.rect, run.passes.len(), true);
        if data.len() != sums && data.len() != with_rays {
            return Err(AdaptiveError::WrongSize { tile: first, got: data.len(), want: with_rays });
        }
        let rays: Vec<u64> = data[sums..]
            .chunks_exact(RAY_WORDS)
            .map(|w| decode_rays([w[0], w[1]]).ok_or(AdaptiveError::BadRays { tile: first }))
            .collect::<Result<_, _>>()?;
        // The tiles the run covers, left to right, each with its column offset.
        let mut covered = Vec::new();
        let mut x = run.rect.x;
        while x < run.rect.x + run.rect.width {
            let t = self.tile_at(x, run.rect.y).ok_or(AdaptiveError::NotARun(run.rect))?;
            let r = self.tiles[t].rect;
            if r.x != x || r.y != run.rect.y || r.height != run.rect.height || x + r.width > run.rect.x + run.rect.width
            {
                return Err(AdaptiveError::NotARun(run.rect));
            }
            covered.push((t, (x - run.rect.x) as usize));
            x += r.width;
        }
        if !rays.is_empty() && rays.len() != covered.len() {
            return Err(AdaptiveError::NotARun(run.rect));
        }
        for &(t, _) in &covered {
            if self.tiles[t].passes != run.passes.start {
                return Err(AdaptiveError::OutOfOrder {
                    tile: t,
                    pass: run.passes.start,
                    expected: self.tiles[t].passes,
                });
            }
        }
        let row = run.rect.width as usize * 3;
        let mut buf = Vec::new();
        for (k, p) in run.passes.clone().enumerate() {
            let pass = &data[k * area * 3..(k + 1) * area * 3];
            for &(t, dx) in &covered {
                let w = self.tiles[t].rect.width as usize * 3;
                buf.clear();
                for y in 0..run.rect.height as usize {
                    buf.extend_from_slice(&pass[y * row + dx * 3..][..w]);
                }
                self.add(t, p, &buf)?;
            }
        }
        for (&(t, _), r) in covered.iter().zip(rays) {
            self.tiles[t].rays += r;
        }
        Ok(())
    }

    /// The tile whose top-left corner is at or before (x, y) in its cell.
    fn tile_at(&self, x: u32, y: u32) -> Option<usize> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let columns = self.width.div_ceil(TILE_SIDE);
        Some(((y / TILE_SIDE) * columns + x / TILE_SIDE) as usize)
    }

    /// Samples per pixel after `passes` passes.
    fn samples_after(&self, passes: u32) -> u32 {
        (passes * self.pass_len).min(self.cap)
    }

    /// Samples tile `t` has per pixel.
    pub fn tile_samples(&self, t: usize) -> u32 {
        self.samples_after(self.tiles[t].passes)
    }

    /// Passes tile `t` has received.
    pub fn tile_passes(&self, t: usize) -> u32 {
        self.tiles[t].passes
    }

    /// Tile `t`'s estimated relative MSE, once it has an even and an odd pass.
    pub fn tile_error(&self, t: usize) -> Option<f64> {
        self.tiles[t].error
    }

    /// Adds the sample sums of tile `t`'s pass `pass`, which must be its next.
    pub fn add(&mut self, t: usize, pass: u32, pixels: &[f32]) -> Result<(), AdaptiveError> {
        if t >= self.tiles.len() {
            return Err(AdaptiveError::NoTile(t));
        }
        let halves = self.halves(pass + 1);
        let total = self.pass_count();
        add_pass(&mut self.tiles[t], t, pass, total, halves, pixels)
    }

    /// Samples in the even and in the odd passes among the first `passes`.
    fn halves(&self, passes: u32) -> (u32, u32) {
        let l = self.pass_len;
        let (mut even, mut odd) = (passes.div_ceil(2) * l, passes / 2 * l);
        if passes == self.pass_count() {
            // Only the last pass can be short: it stops at the cap.
            let short = passes * l - self.cap;
            if (passes - 1).is_multiple_of(2) {
                even -= short
            } else {
                odd -= short
            }
        }
        (even, odd)
    }

    /// The image's estimated relative MSE: its tiles' estimates weighted by area; None
    /// while some tile has no estimate.
    pub fn estimate(&self) -> Option<f64> {
        let mut sum = 0.0;
        for tile in &self.tiles {
            sum += tile.error? * tile.rect.area() as f64;
        }
        Some(sum / (self.width as f64 * self.height as f64).max(1.0))
    }

    /// The next round's work: nothing when the estimate is at most `target` or no tile
    /// can take more samples. The first round gives every tile two passes (one of each
    /// half). A later one moves every tile towards the allocation that would meet the
    /// target in the least time: a tile's estimate is its per-sample variance σ² over its
    /// samples n, so the image's is Σ aσ²/n (a the tile's area), least for a given cost
    /// Σ acn (c its rays per pixel-sample, counted, so deterministic where time is not)
    /// when n ∝ σ/√c (Lagrange), tiles that would pass the cap held at it. A tile
    /// grows at most `MAX_GROWTH` times in a round (its σ is itself estimated), in whole
    /// pairs of passes, and gets at least `FLOOR_SHARE` of the mean allocation. With a target of 0 (a time limit alone) each round aims at a
    /// quarter of the estimate. Ties go to the lower tile index: the round is a function
    /// of the sums alone.
    pub fn next_round(&self, target: f64) -> Vec<Work> {
        let total = self.pass_count();
        if self.tiles.iter().any(|t| t.error.is_none()) {
            // Until every tile has an estimate, nothing else is decided.
            return (0..self.tiles.len())
                .filter(|&t| self.tiles[t].error.is_none() && self.tiles[t].passes < total)
                .map(|t| Work { tile: t, passes: self.tiles[t].passes..2.min(total) })
                .collect();
        }
        let area = |t: &TileSums| t.rect.area() as f64;
        let sum: f64 = self.tiles.iter().map(|t| t.error.unwrap_or(0.0) * area(t)).sum();
        let pixels = self.width as f64 * self.height as f64;
        if sum <= target * pixels || sum == 0.0 {
            return Vec::new();
        }
        let goal = if target > 0.0 { target * pixels } else { sum / 4.0 };
        let n: Vec<f64> = (0..self.tiles.len()).map(|t| self.tile_samples(t) as f64).collect();
        let sigma: Vec<f64> = self.tiles.iter().zip(&n).map(|(t, &n)| (t.error.unwrap_or(0.0) * n).sqrt()).collect();
        let cap = self.cap as f64;
        // The square root of each tile's cost per sample: its rays per pixel-sample, at
        // least the camera ray's 1 (and 1 where no rays were reported).
        let rc: Vec<f64> = self
            .tiles
            .iter()
            .zip(&n)
            .map(|(t, &n)| if t.rays == 0 { 1.0 } else { (t.rays as f64 / (n * t.rect.area() as f64)).max(1.0).sqrt() })
            .collect();
        // Water-filling: k σ samples each, the tiles it would put past the cap held there.
        let mut at_cap: Vec<bool> = n.iter().map(|&n| n >= cap).collect();
        let k = loop {
            let (mut fixed, mut free) = (0.0, 0.0);
            for (t, tile) in self.tiles.iter().enumerate() {
                if at_cap[t] {
                    fixed += area(tile) * sigma[t] * sigma[t] / cap;
                } else {
                    free += area(tile) * sigma[t] * rc[t];
                }
            }
            if goal - fixed <= 0.0 {
                break f64::INFINITY;
            }
            let k = free / (goal - fixed);
            let mut moved = false;
            for t in 0..self.tiles.len() {
                if !at_cap[t] && k * sigma[t] / rc[t] >= cap {
                    at_cap[t] = true;
                    moved = true;
                }
            }
            if !moved {
                break k;
            }
        };
        // A floor of a share of the mean allocation: a tile whose rare bright paths no
        // sample has found yet looks smooth, and would otherwise never be looked at again.
        // (k is infinite when the target cannot be met under the cap: every tile with any
        // deviation is then bound for the cap.)
        let alloc = |t: usize| if sigma[t] == 0.0 { 0.0 } else { (k * sigma[t] / rc[t]).min(cap) };
        let mean = self.tiles.iter().enumerate().map(|(t, tile)| area(tile) * alloc(t)).sum::<f64>() / pixels;
        let floor = mean * FLOOR_SHARE;
        let mut round = Vec::new();
        for (t, tile) in self.tiles.iter().enumerate() {
            if tile.passes >= total {
                continue;
            }
            let want = alloc(t).max(floor).min(n[t] * MAX_GROWTH);
            if want <= n[t] {
                continue;
            }
            let passes = ((want / self.pass_len as f64).ceil() as u32).next_multiple_of(2).min(total);
            if passes > tile.passes {
                round.push(Work { tile: t, passes: tile.passes..passes });
            }
        }
        if round.is_empty() {
            // The allocation is met, yet the estimate is not (passes are whole): one pair
            // more for the tile with the most error per sample and cost.
            let best =
                (0..self.tiles.len()).filter(|&t| self.tiles[t].passes < total && sigma[t] > 0.0).max_by(|&a, &b| {
                    let gain = |t: usize| sigma[t] * sigma[t] / n[t] / n[t] / (rc[t] * rc[t]);
                    gain(a).total_cmp(&gain(b)).then(b.cmp(&a))
                });
            if let Some(t) = best {
                let from = self.tiles[t].passes;
                round.push(Work { tile: t, passes: from..(from + 2).min(total) });
            }
        }
        round
    }

    /// The image: each pixel's sum over its tile's samples.
    pub fn image(&self) -> HdrImage {
        let mut data = vec![0.0f32; self.width as usize * self.height as usize * 3];
        let w = self.width as usize;
        for (t, tile) in self.tiles.iter().enumerate() {
            let n = self.tile_samples(t).max(1) as f64;
            let r = tile.rect;
            let row_len = r.width as usize * 3;
            for (row, sums) in tile.sums.chunks_exact(row_len).enumerate() {
                let start = ((r.y as usize + row) * w + r.x as usize) * 3;
                for (d, &s) in data[start..start + row_len].iter_mut().zip(sums) {
                    *d = (s / n) as f32;
                }
            }
        }
        HdrImage { width: self.width, height: self.height, data }
    }

    /// Samples per pixel over the image: mean, least, most.
    pub fn samples_per_pixel(&self) -> SamplesPerPixel {
        let px = (self.width as f64 * self.height as f64).max(1.0);
        let counts = (0..self.tiles.len()).map(|t| self.tile_samples(t));
        let weighted: f64 = counts.clone().zip(&self.tiles).map(|(n, t)| n as f64 * t.rect.area() as f64).sum();
        SamplesPerPixel { mean: weighted / px, min: counts.clone().min().unwrap_or(0), max: counts.max().unwrap_or(0) }
    }

    /// Each pixel's samples, row-major (the `spp` render pass).
    pub fn pixel_samples(&self) -> Vec<u32> {
        let mut out = vec![0u32; self.width as usize * self.height as usize];
        for (t, tile) in self.tiles.iter().enumerate() {
            let (r, n) = (tile.rect, self.tile_samples(t));
            for row in 0..r.height as usize {
                let start = (r.y as usize + row) * self.width as usize + r.x as usize;
                out[start..start + r.width as usize].fill(n);
            }
        }
        out
    }

    /// A heat map of samples per pixel, on a log scale from 1 to the cap (dark blue few,
    /// yellow many).
    pub fn sample_map(&self) -> LdrImage {
        let mut data = vec![0u8; self.width as usize * self.height as usize * 3];
        let top = (self.cap.max(2) as f32).ln();
        for (t, tile) in self.tiles.iter().enumerate() {
            let r = tile.rect;
            let rgb = heat((self.tile_samples(t).max(1) as f32).ln() / top);
            for row in 0..r.height as usize {
                let start = ((r.y as usize + row) * self.width as usize + r.x as usize) * 3;
                for px in data[start..start + r.width as usize * 3].chunks_exact_mut(3) {
                    px.copy_from_slice(&rgb);
                }
            }
        }
        LdrImage { width: self.width, height: self.height, data }
    }
}

/// Adds pass `pass` of tile number `t` (of `total` passes at most), after which its
/// halves hold `halves` samples, and estimates its error again.
fn add_pass(
    tile: &mut TileSums,
    t: usize,
    pass: u32,
    total: u32,
    halves: (u32, u32),
    pixels: &[f32],
) -> Result<(), AdaptiveError> {
    if pass != tile.passes || pass >= total {
        return Err(AdaptiveError::OutOfOrder { tile: t, pass, expected: tile.passes });
    }
    if pixels.len() != tile.sums.len() {
        return Err(AdaptiveError::WrongSize { tile: t, got: pixels.len(), want: tile.sums.len() });
    }
    for (s, &v) in tile.sums.iter_mut().zip(pixels) {
        *s += v as f64;
    }
    if pass.is_multiple_of(2) {
        for (s, &v) in tile.even.iter_mut().zip(pixels) {
            *s += v as f64;
        }
    }
    tile.passes += 1;
    tile.error = estimate_tile(tile, halves);
    Ok(())
}

/// A tile's estimate from its sums, its halves holding `(m_e, m_o)` samples.
fn estimate_tile(tile: &TileSums, (me, mo): (u32, u32)) -> Option<f64> {
    if me == 0 || mo == 0 {
        return None;
    }
    let (me, mo) = (me as f64, mo as f64);
    let n = me + mo;
    let scale = me * mo / (n * n);
    let total: f64 = tile
        .sums
        .iter()
        .zip(&tile.even)
        .map(|(&s, &e)| {
            let (a, b, mean) = (e / me, (s - e) / mo, s / n);
            ((a - b) * (a - b) * scale / (mean * mean + 0.01)).min(OUTLIER_TERM)
        })
        .sum();
    Some(total / tile.sums.len() as f64)
}

/// A colour for `level` in [0, 1], through dark blue, magenta, orange and yellow.
fn heat(level: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] =
        [[13., 8., 135.], [126., 3., 168.], [204., 71., 120.], [248., 149., 64.], [240., 249., 33.]];
    let x = level.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|c| (STOPS[i][c] + (STOPS[i + 1][c] - STOPS[i][c]) * f).round() as u8)
}

pub use tessera_proto::rest::SamplesPerPixel;

/// What a render to a target error ended with.
#[derive(Debug, Clone)]
pub struct AdaptiveRender {
    pub image: AdaptiveImage,
    pub stats: RenderStats,
    pub rounds: u32,
    /// Whether the time limit ended it.
    pub timed_out: bool,
}

/// Renders camera `camera` until its estimated error is at most `target`, every tile has
/// `cap` samples, or `deadline` passes. The first pass reaches every tile whatever the
/// deadline (an image needs every pixel); after it the deadline is checked before each
/// tile's pass, so it is overrun by at most one pass of one tile per thread. Without a
/// deadline the result is the farm's to the bit. The tiles of a round render in
/// parallel, each its passes in order.
pub fn render_adaptive(
    world: &World,
    camera: usize,
    target: f64,
    cap: u32,
    deadline: Option<Instant>,
    mut progress: impl FnMut(&AdaptiveImage),
) -> AdaptiveRender {
    let cam = &world.cameras[camera];
    let mut img = AdaptiveImage::new(cam.width, cam.height, cap);
    let (mut stats, mut rounds) = (RenderStats::default(), 0);
    let late = || deadline.is_some_and(|d| Instant::now() >= d);
    loop {
        let round = img.next_round(target);
        if round.is_empty() {
            return AdaptiveRender { image: img, stats, rounds, timed_out: false };
        }
        rounds += 1;
        // The first round pass by pass, so that the first pass covers the image before
        // the deadline is looked at.
        let steps: Vec<(Vec<Work>, bool)> = if rounds == 1 {
            let only = |p: u32| {
                round
                    .iter()
                    .filter(|w| w.passes.contains(&p))
                    .map(|w| Work { tile: w.tile, passes: p..p + 1 })
                    .collect()
            };
            vec![(only(0), false), (only(1), true)]
        } else {
            vec![(round, true)]
        };
        for (work, check) in steps {
            let (rays, cut) = render_round(world, camera, &mut img, &work, if check { &late } else { &|| false });
            stats.rays += rays;
            progress(&img);
            if cut {
                return AdaptiveRender { image: img, stats, rounds, timed_out: true };
            }
        }
    }
}

/// Renders `work` into `img`, tiles in parallel; returns the rays traced and whether
/// `late` cut it short.
fn render_round(
    world: &World,
    camera: usize,
    img: &mut AdaptiveImage,
    work: &[Work],
    late: &(dyn Fn() -> bool + Sync),
) -> (u64, bool) {
    let total = img.pass_count();
    let mut passes_of = vec![None; img.tiles.len()];
    for w in work {
        passes_of[w.tile] = Some(w.passes.clone());
    }
    // Everything a tile's passes need from the image, read before its tiles are lent out.
    let (pass_samples, halves): (Vec<Range<u32>>, Vec<(u32, u32)>) =
        (0..total).map(|p| (img.pass_samples(p), img.halves(p + 1))).unzip();
    let results: Vec<(u64, bool)> = img
        .tiles
        .par_iter_mut()
        .enumerate()
        .filter_map(|(t, tile)| passes_of[t].clone().map(|passes| (t, tile, passes)))
        .map(|(t, tile, passes)| {
            let mut buf = vec![0.0f32; tile.rect.area() * 3];
            let mut rays = 0;
            for p in passes {
                if late() {
                    return (rays, true);
                }
                let r = render_rect_into(world, camera, tile.rect, pass_samples[p as usize].clone(), &mut buf).rays;
                rays += r;
                tile.rays += r;
                add_pass(tile, t, p, total, halves[p as usize], &buf).expect("passes are given in order");
            }
            (rays, false)
        })
        .collect();
    (results.iter().map(|r| r.0).sum(), results.iter().any(|r| r.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Feeds an image passes whose every value is `value(tile, pass)` per sample, for
    /// rounds until `next_round` ends.
    fn run(img: &mut AdaptiveImage, target: f64, value: impl Fn(usize, u32) -> f32) -> u32 {
        let mut rounds = 0;
        loop {
            let round = img.next_round(target);
            if round.is_empty() {
                return rounds;
            }
            rounds += 1;
            for w in round {
                for p in w.passes.clone() {
                    let n = img.pass_samples(p).len() as f32;
                    let px = vec![value(w.tile, p) * n; img.tile_rect(w.tile).area() * 3];
                    img.add(w.tile, p, &px).unwrap();
                }
            }
        }
    }

    #[test]
    fn tiles_cover_the_image_and_passes_the_cap() {
        let img = AdaptiveImage::new(70, 33, 100);
        let area: usize = (0..img.tile_count()).map(|t| img.tile_rect(t).area()).sum();
        assert_eq!(area, 70 * 33);
        assert_eq!(img.tile_count(), 3 * 2);
        assert_eq!(img.pass_count(), 13);
        assert_eq!(img.pass_samples(12), 96..100);
        assert_eq!(AdaptiveImage::new(8, 8, 3).pass_samples(1), 1..2);
        // The halves' samples, pass by pass, for caps that passes divide and do not.
        for cap in [2, 3, 16, 100, 101] {
            let img = AdaptiveImage::new(8, 8, cap);
            for passes in 1..=img.pass_count() {
                let (mut even, mut odd) = (0, 0);
                for p in 0..passes {
                    *if p % 2 == 0 { &mut even } else { &mut odd } += img.pass_samples(p).len() as u32;
                }
                assert_eq!(img.halves(passes), (even, odd), "cap {cap}, {passes} passes");
            }
        }
    }

    #[test]
    fn a_noiseless_image_stops_after_the_first_round() {
        let mut img = AdaptiveImage::new(64, 64, 256);
        assert_eq!(run(&mut img, 1e-6, |_, _| 0.5), 1);
        assert_eq!(img.estimate(), Some(0.0));
        assert_eq!(img.samples_per_pixel(), SamplesPerPixel { mean: 16.0, min: 16, max: 16 });
        assert!(img.image().data.iter().all(|&v| v == 0.5));
    }

    #[test]
    fn the_estimate_is_the_variance_of_the_mean() {
        // A value alternating 0 and 2 between passes: the halves are 0 and 2, the mean
        // 1, so Var(mean) = (0 − 2)² · ½ · ½ = 1, relative 1 / 1.01.
        let mut img = AdaptiveImage::new(32, 32, 16);
        run(&mut img, 0.0, |_, p| (p % 2) as f32 * 2.0);
        let e = img.tile_error(0).unwrap();
        assert!((e - 1.0 / 1.01).abs() < 1e-12, "{e}");
    }

    #[test]
    fn rounds_go_to_the_noisy_tiles_and_stop_at_the_cap() {
        // Tile 0 noisy, the others flat: only tile 0 is refined, up to the cap.
        let mut img = AdaptiveImage::new(96, 32, 128);
        let rounds = run(&mut img, 1e-9, |t, p| if t == 0 { 1.0 + (p % 2) as f32 } else { 1.0 });
        assert_eq!(img.tile_samples(0), 128);
        assert_eq!((img.tile_samples(1), img.tile_samples(2)), (16, 16));
        // 16 → 64 → 128 (four times at most a round), after the first round.
        assert_eq!(rounds, 3);
        assert!(img.next_round(1e-9).is_empty());
    }

    #[test]
    fn a_round_allocates_samples_by_the_deviation_to_meet_the_target() {
        let mut img = AdaptiveImage::new(128, 32, 4096);
        // Noise growing with the tile index: tile 3 the noisiest.
        let noise = |t: usize, p: u32| 1.0 + (p % 2) as f32 * 0.1 * (t + 1) as f32;
        run(&mut img, f64::INFINITY, noise);
        let now = img.estimate().unwrap();
        let target = now / 3.0;
        let round = img.next_round(target);
        assert_eq!(round.len(), 4);
        let after: Vec<f64> = round.iter().map(|w| img.pass_samples(w.passes.end - 1).end as f64).collect();
        // More samples where the deviation is larger, four times the first round's at most.
        assert!(after.windows(2).all(|w| w[0] <= w[1]) && after[3] <= 64.0, "{after:?}");
        // The allocation meets the target if each tile's variance per sample holds.
        let predicted: f64 = (0..4).map(|t| img.tile_error(t).unwrap() * 16.0 / after[t]).sum::<f64>() / 4.0;
        assert!(predicted <= target, "{predicted} > {target}");
        assert!(img.next_round(now).is_empty());
    }

    #[test]
    fn runs_join_neighbours_of_a_row_and_add_as_their_tiles() {
        // 3 × 2 tiles; the round gives tiles 0, 1, 2 and 4 the same passes, 5 others.
        let mut img = AdaptiveImage::new(80, 40, 64);
        let work = |tile, passes| Work { tile, passes };
        let round = vec![work(4, 0..2), work(0, 0..2), work(1, 0..2), work(2, 0..2), work(5, 0..1)];
        let runs = img.runs(&round, u64::MAX);
        let rect = |x, y, width, height| Rect { x, y, width, height };
        assert_eq!(
            runs,
            vec![
                TileRun { rect: rect(0, 0, 80, 32), passes: 0..2 },
                TileRun { rect: rect(32, 32, 32, 8), passes: 0..2 },
                TileRun { rect: rect(64, 32, 16, 8), passes: 0..1 },
            ]
        );
        // A work cap splits a row.
        assert_eq!(img.runs(&round, 64 * 32 * 16).len(), 4);
        // A run's result is each pass over its rectangle; every pixel its x + pass.
        let run = &runs[0];
        let mut data = Vec::new();
        for p in run.passes.clone() {
            for _y in 0..run.rect.height {
                for x in 0..run.rect.width {
                    data.extend([(x + p) as f32; 3]);
                }
            }
        }
        img.add_run(run, &data).unwrap();
        assert_eq!((img.tile_passes(1), img.tile_passes(3)), (2, 0));
        let px = img.image().pixel(40, 5);
        // Two passes of 16 samples in all: (40 + 41) / 16.
        assert_eq!(px, [81.0 / 16.0; 3]);
        assert!(matches!(img.add_run(run, &data), Err(AdaptiveError::OutOfOrder { .. })));
        let bad = TileRun { rect: rect(16, 32, 32, 8), passes: 0..1 };
        assert_eq!(img.add_run(&bad, &[0.0; 32 * 8 * 3]), Err(AdaptiveError::NotARun(bad.rect)));
    }

    #[test]
    fn ray_counts_travel_as_exact_f32_pairs() {
        for rays in [0u64, 1, (1 << 24) - 1, 1 << 24, 123_456_789_012, (1 << 48) - 1] {
            let words = encode_rays(rays);
            assert!(words.iter().all(|w| w.is_finite() && *w >= 0.0));
            assert_eq!(decode_rays(words), Some(rays));
        }
        for bad in [[0.5, 0.0], [-1.0, 0.0], [0.0, 16_777_216.0], [f32::NAN, 0.0], [0.0, f32::INFINITY]] {
            assert_eq!(decode_rays(bad), None, "{bad:?}");
        }
        // A run's rays by grid tile, from its pixels' (the last tile narrower).
        let rect = Rect { x: 32, y: 0, width: 40, height: 2 };
        let px: Vec<u64> = (0..80).map(|i| (i % 40) as u64).collect();
        assert_eq!(rays_by_tile(rect, &px), vec![2 * (0..32).sum::<u64>(), 2 * (32..40).sum::<u64>()]);
    }

    #[test]
    fn a_run_with_rays_adds_them_to_its_tiles_and_bad_words_are_refused() {
        let mut img = AdaptiveImage::new(80, 32, 64);
        let run = TileRun { rect: Rect { x: 0, y: 0, width: 80, height: 32 }, passes: 0..2 };
        let mut data = vec![1.0f32; run_result_len(run.rect, 2, false)];
        data.extend([7u64, 1 << 30, 5].into_iter().flat_map(encode_rays));
        assert_eq!(data.len(), run_result_len(run.rect, 2, true));
        let mut bad = data.clone();
        *bad.last_mut().unwrap() = 0.5;
        assert_eq!(img.add_run(&run, &bad), Err(AdaptiveError::BadRays { tile: 0 }));
        assert!(matches!(img.add_run(&run, &data[..data.len() - 1]), Err(AdaptiveError::WrongSize { .. })));
        img.add_run(&run, &data).unwrap();
        assert_eq!(img.tiles.iter().map(|t| t.rays).collect::<Vec<_>>(), [7, 1 << 30, 5]);
    }

    #[test]
    fn a_tile_of_costlier_samples_gets_fewer_of_them() {
        // Two tiles of the same noise; tile 1's samples trace four times the rays. The
        // least time to the target gives it half tile 0's samples (n ∝ σ/√c).
        let mut img = AdaptiveImage::new(64, 32, 4096);
        let area = 32 * 32;
        for p in 0..2 {
            for t in 0..2 {
                let n = img.pass_samples(p).len() as f32;
                img.add(t, p, &vec![n * (1.0 + 0.5 * p as f32); area * 3]).unwrap();
                img.tiles[t].rays += (area as u64) * n as u64 * [2, 8][t];
            }
        }
        assert_eq!(img.tile_error(0), img.tile_error(1));
        let target = img.estimate().unwrap() / 2.0;
        let round = img.next_round(target);
        let after: Vec<u32> = (0..2)
            .map(|t| round.iter().find(|w| w.tile == t).map_or(16, |w| img.pass_samples(w.passes.end - 1).end))
            .collect();
        // σ/√c: 1/√2 against 1/√8, so twice the samples, within a pair of passes.
        assert!((after[0] as f64 / after[1] as f64 - 2.0).abs() <= 0.5, "{after:?}");
    }

    #[test]
    fn passes_out_of_order_or_of_the_wrong_size_are_refused() {
        let mut img = AdaptiveImage::new(40, 40, 64);
        let area = img.tile_rect(1).area();
        assert_eq!(
            img.add(1, 1, &vec![0.0; area * 3]),
            Err(AdaptiveError::OutOfOrder { tile: 1, pass: 1, expected: 0 })
        );
        assert!(matches!(img.add(1, 0, &[0.0; 3]), Err(AdaptiveError::WrongSize { .. })));
        assert_eq!(img.add(9, 0, &[]), Err(AdaptiveError::NoTile(9)));
    }
}
