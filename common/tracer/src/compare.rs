//! Image comparison for tests and benchmarks: 8-bit against 8-bit (the course's references
//! are PNG), and HDR against HDR (relative MSE), each metric named where it is reported.

use std::path::Path;

use crate::image::{HdrImage, ImageError, LdrImage};

/// Differences between two 8-bit images of the same size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LdrDiff {
    /// Mean absolute difference per channel, in 1/255 units.
    pub mean_abs: f64,
    /// Share of pixels whose channels all differ by at most 4/255.
    pub within_4: f64,
    /// Share of pixels whose channels all differ by at most 8/255.
    pub within_8: f64,
    pub max_abs: u8,
}

impl std::fmt::Display for LdrDiff {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "mean abs diff {:.3}/255 per channel, {:.2}% of pixels within 4/255, {:.2}% within 8/255, max {}/255",
            self.mean_abs,
            self.within_4 * 100.0,
            self.within_8 * 100.0,
            self.max_abs
        )
    }
}

/// Two images that cannot be compared pixel for pixel.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("sizes differ: {}x{} vs {}x{}", .a.0, .a.1, .b.0, .b.1)]
pub struct SizeMismatch {
    pub a: (u32, u32),
    pub b: (u32, u32),
}

/// An 8-bit image file (PNG, or any format `image` reads), as RGB.
pub fn read_png(path: &Path) -> Result<LdrImage, ImageError> {
    let img =
        image::open(path).map_err(|e| ImageError::Io { path: path.to_path_buf(), message: e.to_string() })?.to_rgb8();
    Ok(LdrImage { width: img.width(), height: img.height(), data: img.into_raw() })
}

pub fn diff_ldr(a: &LdrImage, b: &LdrImage) -> Result<LdrDiff, SizeMismatch> {
    if (a.width, a.height) != (b.width, b.height) {
        return Err(SizeMismatch { a: (a.width, a.height), b: (b.width, b.height) });
    }
    let mut sum = 0u64;
    let (mut w4, mut w8, mut max) = (0usize, 0usize, 0u8);
    for (pa, pb) in a.data.chunks_exact(3).zip(b.data.chunks_exact(3)) {
        let d = [0, 1, 2].map(|c| pa[c].abs_diff(pb[c]));
        let m = *d.iter().max().expect("three channels");
        sum += d.iter().map(|&x| x as u64).sum::<u64>();
        w4 += (m <= 4) as usize;
        w8 += (m <= 8) as usize;
        max = max.max(m);
    }
    let n = (a.data.len() / 3).max(1) as f64;
    Ok(LdrDiff { mean_abs: sum as f64 / (n * 3.0), within_4: w4 as f64 / n, within_8: w8 as f64 / n, max_abs: max })
}

/// A false-colour picture of |a − b|: black where equal, through red to yellow to white.
pub fn diff_picture(a: &LdrImage, b: &LdrImage) -> LdrImage {
    let data = a
        .data
        .chunks_exact(3)
        .zip(b.data.chunks_exact(3))
        .flat_map(|(pa, pb)| {
            let m = (0..3).map(|c| pa[c].abs_diff(pb[c])).max().unwrap_or(0) as f32 / 32.0;
            let m = m.min(3.0);
            [
                (m * 255.0).min(255.0) as u8,
                ((m - 1.0) * 255.0).clamp(0.0, 255.0) as u8,
                ((m - 2.0) * 255.0).clamp(0.0, 255.0) as u8,
            ]
        })
        .collect();
    LdrImage { width: a.width, height: a.height, data }
}

/// Relative MSE of `a` against reference `r`: mean over channels of (a − r)² / (r² + 0.01).
pub fn relative_mse(a: &HdrImage, r: &HdrImage) -> f64 {
    let n = a.data.len().max(1) as f64;
    a.data
        .iter()
        .zip(&r.data)
        .map(|(&x, &y)| {
            let d = (x - y) as f64;
            d * d / ((y as f64) * (y as f64) + 0.01)
        })
        .sum::<f64>()
        / n
}

/// Errors of an HDR image against an HDR reference, in linear radiance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HdrErrors {
    /// Relative MSE: the mean over values of (a − r)² / (r² + 0.01).
    pub rel_mse: f64,
    /// The same with each value's term capped at `OUTLIER_TERM`: fireflies are counted
    /// in `outliers` instead of dominating the mean.
    pub rel_mse_capped: f64,
    /// Root mean squared error.
    pub rmse: f64,
    /// Pixels with a channel whose relative squared error exceeds `OUTLIER_TERM`.
    pub outliers: usize,
}

/// A value whose error is as large as the reference itself is an outlier.
pub const OUTLIER_TERM: f64 = 1.0;

pub fn hdr_errors(a: &HdrImage, r: &HdrImage) -> HdrErrors {
    let (mut rel, mut capped, mut sq) = (0.0f64, 0.0f64, 0.0f64);
    let mut outliers = 0;
    for (pa, pr) in a.data.chunks_exact(3).zip(r.data.chunks_exact(3)) {
        let mut outlier = false;
        for c in 0..3 {
            let (x, y) = (pa[c] as f64, pr[c] as f64);
            let d2 = (x - y) * (x - y);
            let term = d2 / (y * y + 0.01);
            rel += term;
            capped += term.min(OUTLIER_TERM);
            sq += d2;
            outlier |= term > OUTLIER_TERM;
        }
        outliers += outlier as usize;
    }
    let n = a.data.len().max(1) as f64;
    HdrErrors { rel_mse: rel / n, rel_mse_capped: capped / n, rmse: (sq / n).sqrt(), outliers }
}

/// How far an HDR image is from a reference once per-pixel noise is averaged out: the
/// images cut into `block`×`block` squares, each square's mean radiance (the three
/// channels summed) compared.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockDiff {
    /// The mean over squares of |a − r| / (r + ε), with ε 1% of the reference's mean
    /// square (so that black squares do not divide by zero).
    pub mean_rel: f64,
    /// The whole image's mean over the reference's: 1 when neither is brighter.
    pub ratio: f64,
}

pub fn block_diff(a: &HdrImage, r: &HdrImage, block: u32) -> BlockDiff {
    let block = block.max(1);
    let (bw, bh) = (a.width.div_ceil(block), a.height.div_ceil(block));
    let mut sums = vec![(0.0f64, 0.0f64); (bw * bh) as usize];
    for y in 0..a.height.min(r.height) {
        for x in 0..a.width.min(r.width) {
            let i = (y * a.width + x) as usize * 3;
            let s = &mut sums[((y / block) * bw + x / block) as usize];
            s.0 += a.data[i..i + 3].iter().map(|&v| v as f64).sum::<f64>();
            s.1 += r.data[i..i + 3].iter().map(|&v| v as f64).sum::<f64>();
        }
    }
    let (total_a, total_r) = sums.iter().fold((0.0, 0.0), |(x, y), s| (x + s.0, y + s.1));
    let eps = 0.01 * total_r / sums.len().max(1) as f64;
    let mean_rel = sums.iter().map(|&(x, y)| (x - y).abs() / (y + eps)).sum::<f64>() / sums.len().max(1) as f64;
    BlockDiff { mean_rel, ratio: if total_r > 0.0 { total_a / total_r } else { f64::NAN } }
}

/// Mean squared error of two 8-bit images, in (1/255)² units.
pub fn mse_ldr(a: &LdrImage, b: &LdrImage) -> f64 {
    let sum: f64 = a.data.iter().zip(&b.data).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    sum / a.data.len().max(1) as f64
}

/// PSNR of two 8-bit images in dB (infinite when they are equal).
pub fn psnr(a: &LdrImage, b: &LdrImage) -> f64 {
    10.0 * (255.0f64 * 255.0 / mse_ldr(a, b)).log10()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hdr(data: Vec<f32>) -> HdrImage {
        HdrImage { width: data.len() as u32 / 3, height: 1, data }
    }

    #[test]
    fn hdr_errors_count_and_cap_outliers() {
        let r = hdr(vec![1.0; 6]);
        let e = hdr_errors(&hdr(vec![1.0, 1.0, 1.0, 1.0, 1.0, 11.0]), &r);
        // One value off by 10: term 100/1.01, capped at 1.
        assert_eq!(e.outliers, 1);
        assert!((e.rel_mse - 100.0 / 1.01 / 6.0).abs() < 1e-9);
        assert!((e.rel_mse_capped - 1.0 / 6.0).abs() < 1e-9);
        assert!((e.rmse - (100.0f64 / 6.0).sqrt()).abs() < 1e-9);
        assert_eq!(hdr_errors(&r, &r).rel_mse, 0.0);
    }

    #[test]
    fn psnr_of_a_known_error() {
        let a = LdrImage { width: 1, height: 1, data: vec![10, 10, 10] };
        let b = LdrImage { width: 1, height: 1, data: vec![20, 20, 20] };
        assert!((psnr(&a, &b) - 10.0 * (65025.0f64 / 100.0).log10()).abs() < 1e-9);
        assert!(psnr(&a, &a).is_infinite());
    }
}
