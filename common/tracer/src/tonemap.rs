//! From a complete HDR image to 8 bits: clamping for LDR scenes, and Reinhard's global
//! photographic operator for scenes that ask for it. Both take the whole image, because the
//! operator's log-average and white point are properties of the whole image.

use crate::image::{HdrImage, LdrImage};
use crate::scene::desc::{Gamma, TonemapDesc};
use rayon::prelude::*;

/// The δ in the log-average luminance exp(mean(ln(δ + Lw))): keeps black pixels finite.
/// 1e-6 is what the course's images show: with it, its EXR outputs tone-map to its PNGs
/// (98–99% of pixels exactly, none off by more than 1; 1e-5 gives 81% on
/// mirror_sphere_env and errors of 60/255 on sphere_point_hdr_texture, whose black
/// background pulls the log-average down). Tested in tests/hdr.rs.
pub const LOG_AVERAGE_DELTA: f64 = 1e-6;

/// Rounds to nearest in [0, 255]; NaN maps to 0 (`max` passes over NaN). Before the
/// conversion the value lies in [0.5, 255.5], where truncating is flooring and nothing
/// can overflow, so it needs no saturating `as`: without one a whole image's conversion
/// vectorises (a 1440×720 image: 3.3–5.5 ms with it on one thread, 1.8–2.7 without).
#[inline]
// Not `clamp`: it keeps NaN, which the unchecked conversion must never see.
#[allow(clippy::manual_clamp)]
fn to_byte(v: f32) -> u8 {
    let c = v.max(0.0).min(255.0) + 0.5;
    // SAFETY: c is finite and within [0.5, 255.5], so it fits an i32.
    unsafe { c.to_int_unchecked::<i32>() as u8 }
}

/// Clamps radiance to [0, 255] and rounds, as the course's LDR images are written.
pub fn clamp_to_8bit(img: &HdrImage) -> LdrImage {
    LdrImage { width: img.width, height: img.height, data: img.data.par_iter().map(|&v| to_byte(v)).collect() }
}

/// An image viewer's look at HDR: radiance times `scale` (2^stops of an exposure),
/// clamped to [0, 1], encoded with `gamma` (sRGB's curve or a power) and rounded to
/// bytes. Display values for looking at an image, not the scene's tone mapping
/// (`tonemap_photographic`).
pub fn exposed(img: &HdrImage, scale: f64, gamma: Gamma) -> LdrImage {
    let encode = |v: f32| {
        // `max` maps NaN to 0.
        let x = (v.max(0.0) as f64 * scale).min(1.0);
        let e = match gamma {
            Gamma::Srgb => srgb_encode(x),
            Gamma::Power(g) => x.powf(1.0 / g as f64),
        };
        to_byte((255.0 * e) as f32)
    };
    LdrImage { width: img.width, height: img.height, data: img.data.par_iter().map(|&v| encode(v)).collect() }
}

#[inline]
fn luminance(c: [f32; 3]) -> f64 {
    0.2126 * c[0].max(0.0) as f64 + 0.7152 * c[1].max(0.0) as f64 + 0.0722 * c[2].max(0.0) as f64
}

fn srgb_encode(v: f64) -> f64 {
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// The gamma-encoded byte of a display value v in [0, 1]: ⌊255 · encode(v)⌋ (truncation,
/// as the course quantises tone-mapped images: rounding matches only 15% of its pixels
/// exactly, truncation 98%). The encoding is monotone, so each byte k is reached from the
/// least v whose encoded value reaches k. Those 255 thresholds are found once by
/// bisection on the f64 values themselves, with the same encoding arithmetic, and a
/// byte is then a search among them: the same byte as the pow per channel it replaces
/// (a pow per channel was a third of a small HDR render's whole process).
///
/// The search starts from a table indexed by v's exponent and top 7 mantissa bits
/// (`BUCKET_SHIFT`): within one such bucket v changes by under 1%, so the byte by at most
/// two, and a byte costs one or two comparisons instead of a binary search of eight
/// poorly predicted steps (a sixth of a small HDR render's tone mapping).
struct Quantizer {
    /// `thresholds[k − 1]`: the least v with byte(v) ≥ k, for k = 1..=255.
    thresholds: [f64; 255],
    /// The bucket of `thresholds[0]`: the table's first entry.
    base: usize,
    /// `start[i]`: the byte of the least v of bucket `base + i`, up to 1's bucket.
    start: Vec<u8>,
}

/// v's bucket is `v.to_bits() >> BUCKET_SHIFT`: for v ≥ 0, bits order as values do.
const BUCKET_SHIFT: u32 = 52 - 7;
/// The table's most entries; a gamma so steep that its first threshold lies further below
/// 1 falls back to the binary search for the values under the table.
const MAX_BUCKETS: usize = 1 << 16;

impl Quantizer {
    fn new(gamma: Gamma) -> Quantizer {
        let direct = |v: f64| {
            let e = match gamma {
                Gamma::Srgb => srgb_encode(v),
                Gamma::Power(g) => v.powf(1.0 / g as f64),
            };
            (e * 255.0) as u8
        };
        let mut thresholds = [f64::INFINITY; 255];
        for (k, t) in thresholds.iter_mut().enumerate() {
            let k = (k + 1) as u8;
            if direct(1.0) < k {
                continue;
            }
            // Bisection over the ordered bit patterns of [0, 1] (non-negative f64s
            // order as their bits do).
            let (mut lo, mut hi) = (0u64, 1f64.to_bits());
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if direct(f64::from_bits(mid)) >= k {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            *t = f64::from_bits(lo);
        }
        let search = |v: f64| thresholds.partition_point(|&t| t <= v) as u8;
        let top = (1f64.to_bits() >> BUCKET_SHIFT) as usize;
        let base =
            ((thresholds[0].to_bits() >> BUCKET_SHIFT) as usize).min(top).max(top.saturating_sub(MAX_BUCKETS - 1));
        let start = (base..=top).map(|b| search(f64::from_bits((b as u64) << BUCKET_SHIFT))).collect();
        Quantizer { thresholds, base, start }
    }

    /// The byte of v (NaN gives 0, as the cast did).
    #[inline]
    fn byte(&self, v: f64) -> u8 {
        // Black (and NaN) first: the commonest byte of all.
        if v.is_nan() || v < self.thresholds[0] {
            return 0;
        }
        let bucket = (v.to_bits() >> BUCKET_SHIFT) as usize;
        match bucket.checked_sub(self.base).and_then(|i| self.start.get(i)) {
            Some(&b) => {
                let mut b = b as usize;
                while b < 255 && self.thresholds[b] <= v {
                    b += 1;
                }
                b as u8
            }
            None => self.thresholds.partition_point(|&t| t <= v) as u8,
        }
    }
}

/// Reinhard et al. 2002, global operator with the white point at the (100 − burn)th
/// percentile of scaled luminance; colour = Ld·(C/Lw)^s, then gamma, then 8 bits.
pub fn tonemap_photographic(img: &HdrImage, t: &TonemapDesc) -> LdrImage {
    tonemap_photographic_over(img, t, None)
}

/// The operator with its statistics (log-average and white point) taken over the pixels
/// `rendered` marks only, for a preview of an unfinished image: pixels not rendered yet
/// would darken the log-average and wash the rest out. Unmarked pixels stay black.
pub fn tonemap_photographic_over(img: &HdrImage, t: &TonemapDesc, rendered: Option<&[bool]>) -> LdrImage {
    let lum: Vec<f64> = img
        .data
        .par_chunks_exact(3)
        .map(|c| {
            let l = luminance([c[0], c[1], c[2]]);
            if l.is_finite() {
                l
            } else {
                0.0
            }
        })
        .collect();
    let counted = |i: usize| rendered.is_none_or(|m| m.get(i).copied().unwrap_or(false));
    let n = match rendered {
        None => lum.len(),
        Some(_) => (0..lum.len()).filter(|&i| counted(i)).count(),
    }
    .max(1);
    let log_avg = (log_sum(&lum, &counted) / n as f64).exp();
    let scale = t.key as f64 / log_avg;
    let l_white = {
        let burn = t.burn_percent as f64 / 100.0;
        // The luminance at the (100 − burn)th percentile; burn 0 is the maximum. Scaling
        // by a positive factor keeps the order, so it is the scaled luminance of the
        // pixel of that rank.
        let idx = (((1.0 - burn) * n as f64) as usize).min(n - 1);
        nth_smallest(&lum, &counted, idx).map_or(0.0, |l| l * scale)
    };
    let lw2 = l_white * l_white;
    let gamma = Quantizer::new(t.gamma);
    let saturation = t.saturation as f64;
    // Each pixel on its own, in parallel.
    let mut out = vec![0u8; img.data.len()];
    out.par_chunks_exact_mut(3).zip(img.data.par_chunks_exact(3)).zip(lum.par_iter()).for_each(|((o, c), l_in)| {
        let l = l_in * scale;
        let ld = if lw2 > 0.0 && lw2.is_finite() { l * (1.0 + l / lw2) / (1.0 + l) } else { l / (1.0 + l) };
        for (o, &ch) in o.iter_mut().zip(c) {
            let ratio = if *l_in > 0.0 {
                let r = ch.max(0.0) as f64 / l_in;
                // x¹ is x exactly: the usual saturation of 1 costs no pow.
                if saturation == 1.0 {
                    r
                } else {
                    r.powf(saturation)
                }
            } else {
                0.0
            };
            *o = gamma.byte((ld * ratio).clamp(0.0, 1.0));
        }
    });
    LdrImage { width: img.width, height: img.height, data: out }
}

/// Σ ln(δ + l) over the counted luminances. Each term is a positive normal f64 (l is
/// finite and not negative), m·2^e with m in [1, 2): the sum is taken as Σ ln(Π m) over
/// runs of 16 terms (a product under 2^16, exact to a few ulps) plus (Σ e)·ln 2, one ln
/// for 16 pixels where a ln each was a third of tone mapping. The runs and the chunks
/// summed in parallel are fixed by pixel index, so the result is the same bits on any
/// number of threads.
fn log_sum(lum: &[f64], counted: &(impl Fn(usize) -> bool + Sync)) -> f64 {
    const CHUNK: usize = 1 << 12;
    const MANTISSA: u64 = (1 << 52) - 1;
    let chunk_sums: Vec<f64> = lum
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let (mut sum, mut exponents, mut product, mut run) = (0.0f64, 0i64, 1.0f64, 0);
            for (j, &l) in chunk.iter().enumerate() {
                if !counted(c * CHUNK + j) {
                    continue;
                }
                let bits = (LOG_AVERAGE_DELTA + l).to_bits();
                exponents += (bits >> 52) as i64 - 1023;
                product *= f64::from_bits(bits & MANTISSA | 1.0f64.to_bits());
                run += 1;
                if run == 16 {
                    sum += product.ln();
                    (product, run) = (1.0, 0);
                }
            }
            sum + product.ln() + exponents as f64 * std::f64::consts::LN_2
        })
        .collect();
    chunk_sums.iter().sum()
}

/// The counted value of rank `idx` in `total_cmp` order (clamped to the last), the
/// element `select_nth_unstable_by` would give, found from a histogram of the top 16 bits
/// of an order-keeping integer key and a selection within the one bucket that holds
/// that rank: a few operations a pixel, where the selection over all of them was half
/// of tone mapping. `None` when nothing is counted.
fn nth_smallest(values: &[f64], counted: &impl Fn(usize) -> bool, idx: usize) -> Option<f64> {
    // total_cmp's order as unsigned integers: negatives flipped below the positives.
    let key = |v: f64| {
        let b = v.to_bits();
        if b >> 63 == 1 {
            !b
        } else {
            b | 1 << 63
        }
    };
    let bucket = |v: f64| (key(v) >> 48) as usize;
    let mut histogram = vec![0usize; 1 << 16];
    let mut total = 0;
    for (i, &v) in values.iter().enumerate() {
        if counted(i) {
            histogram[bucket(v)] += 1;
            total += 1;
        }
    }
    if total == 0 {
        return None;
    }
    let idx = idx.min(total - 1);
    let (mut below, mut b) = (0, 0);
    while below + histogram[b] <= idx {
        below += histogram[b];
        b += 1;
    }
    let mut within: Vec<f64> =
        values.iter().enumerate().filter(|&(i, &v)| bucket(v) == b && counted(i)).map(|(_, &v)| v).collect();
    Some(*within.select_nth_unstable_by(idx - below, |x, y| x.total_cmp(y)).1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(px: &[[f32; 3]]) -> HdrImage {
        HdrImage { width: px.len() as u32, height: 1, data: px.iter().flatten().copied().collect() }
    }

    const T: TonemapDesc = TonemapDesc { key: 0.18, burn_percent: 0.0, saturation: 1.0, gamma: Gamma::Power(1.0) };

    #[test]
    fn bytes_round_to_nearest_and_clamp() {
        let cases = [
            (f32::NAN, 0),
            (f32::NEG_INFINITY, 0),
            (-3.0, 0),
            (-0.0, 0),
            (0.49, 0),
            (0.5, 1),
            (127.5, 128),
            (254.49, 254),
            (254.5, 255),
            (255.0, 255),
            (1e9, 255),
            (f32::INFINITY, 255),
        ];
        for (v, b) in cases {
            assert_eq!(to_byte(v), b, "{v}");
        }
    }

    #[test]
    fn grey_image_maps_the_key_through_the_curve() {
        // Uniform grey: L̄w = Lw, so L = key; the white point is key; Ld = key(1+1/key)/(1+key) = 1.
        let out = tonemap_photographic(&img(&[[2.0; 3]; 4]), &T);
        assert!(out.data.iter().all(|&v| v == 255), "{:?}", out.data);
        // With burn 100% the white point is the minimum, which is the same here.
        let out = tonemap_photographic(&img(&[[0.0; 3], [1.0; 3]]), &TonemapDesc { burn_percent: 50.0, ..T });
        assert_eq!(&out.data[0..3], &[0, 0, 0]);
    }

    #[test]
    fn one_pixel_by_hand_with_saturation_and_gamma() {
        // L = 0.294125; a single pixel is its own log-average and white point, so the
        // scaled L is the key and Ld = 1. Saturation 0.5, gamma 2.2: (C/L)^0.5, clamped,
        // ^(1/2.2), ×255, truncated — computed by hand as 255, 245, 209.
        let px = img(&[[0.5, 0.25, 0.125]]);
        let t = TonemapDesc { key: 0.18, burn_percent: 0.0, saturation: 0.5, gamma: Gamma::Power(2.2) };
        assert_eq!(tonemap_photographic(&px, &t).data, vec![255, 245, 209]);
        // Saturation 1 with the sRGB curve: 254, 237, 174.
        let t = TonemapDesc { saturation: 1.0, gamma: Gamma::Srgb, ..t };
        assert_eq!(tonemap_photographic(&px, &t).data, vec![254, 237, 174]);
    }

    #[test]
    fn extremes_stay_finite_and_black_stays_black() {
        let out = tonemap_photographic(&img(&[[0.0; 3]; 3]), &T);
        assert!(out.data.iter().all(|&v| v == 0));
        let out = tonemap_photographic(&img(&[[1e30, 1e30, 1e30], [0.1, 0.2, 0.3], [0.0; 3]]), &T);
        assert_eq!(&out.data[6..9], &[0, 0, 0]);
        assert_eq!(&out.data[0..3], &[255, 255, 255]);
    }

    #[test]
    fn a_preview_takes_its_statistics_from_rendered_pixels_only() {
        let t = TonemapDesc { key: 0.18, burn_percent: 1.0, saturation: 1.0, gamma: Gamma::Power(2.2) };
        // Fifty rendered pixels of a gradient, alone and interleaved with fifty black ones
        // not rendered yet.
        let lit: Vec<[f32; 3]> = (1..=50).map(|k| [k as f32 / 50.0, k as f32 / 60.0, k as f32 / 80.0]).collect();
        let whole = tonemap_photographic(&img(&lit), &t);
        let half = img(&lit.iter().flat_map(|&p| [p, [0.0; 3]]).collect::<Vec<_>>());
        let mask: Vec<bool> = (0..100).map(|i| i % 2 == 0).collect();
        let masked = tonemap_photographic_over(&half, &t, Some(&mask));
        for k in 0..50 {
            assert_eq!(
                masked.data[6 * k..6 * k + 3],
                whole.data[3 * k..3 * k + 3],
                "pixel {k} as in the finished image"
            );
            assert_eq!(masked.data[6 * k + 3..6 * k + 6], [0, 0, 0]);
        }
        let naive = tonemap_photographic(&half, &t);
        let sum = |d: &[u8]| d.iter().map(|&v| v as u64).sum::<u64>();
        assert!(sum(&naive.data) > sum(&masked.data) + 500, "the black half washes the naive preview out");
        // No mask is the operator itself, bit for bit.
        assert_eq!(tonemap_photographic_over(&half, &t, None).data, naive.data);
    }

    #[test]
    fn clamp_rounds() {
        let out = clamp_to_8bit(&img(&[[-1.0, 127.4, 127.6], [300.0, f32::NAN, 0.5]]));
        assert_eq!(out.data, vec![0, 127, 128, 255, 0, 1]);
    }

    #[test]
    fn the_quantizer_gives_the_byte_of_the_pow_it_replaces() {
        let gammas = [Gamma::Srgb, Gamma::Power(2.2), Gamma::Power(1.0), Gamma::Power(1.8), Gamma::Power(0.5)];
        // 100: a first threshold (2^-800) below the table's reach, so the search serves it.
        for gamma in gammas.into_iter().chain([Gamma::Power(100.0)]) {
            let q = Quantizer::new(gamma);
            let direct = |v: f64| {
                let e = match gamma {
                    Gamma::Srgb => srgb_encode(v),
                    Gamma::Power(g) => v.powf(1.0 / g as f64),
                };
                (e * 255.0) as u8
            };
            // Every threshold and its neighbours, where a byte changes.
            for &t in q.thresholds.iter().filter(|t| t.is_finite()) {
                for v in [f64::from_bits(t.to_bits() - 1), t, f64::from_bits(t.to_bits() + 1)] {
                    assert_eq!(q.byte(v), direct(v), "{gamma:?} at {v:e}");
                }
            }
            // And a million values across [0, 1], denser near 0.
            let mut rng = crate::sampling::SampleRng::new(1, 2, 3, 4);
            for _ in 0..1_000_000 {
                let v = (rng.next_f32() as f64).powi(3);
                assert_eq!(q.byte(v), direct(v), "{gamma:?} at {v:e}");
            }
            // Each bucket's least value and the one below it, where the table's start changes.
            for b in q.base..q.base + q.start.len() {
                let low = f64::from_bits((b as u64) << BUCKET_SHIFT);
                for v in [f64::from_bits(low.to_bits() - 1), low] {
                    assert_eq!(q.byte(v), direct(v), "{gamma:?} at {v:e}");
                }
            }
            for v in [0.0, 1.0, f64::NAN, 1e-300, f64::MIN_POSITIVE] {
                assert_eq!(q.byte(v), direct(v), "{gamma:?} at {v}");
            }
        }
    }

    #[test]
    fn the_rank_selection_gives_the_element_a_full_selection_gives() {
        let mut rng = crate::sampling::SampleRng::new(5, 6, 7, 8);
        // Mostly one narrow range (so most values share a bucket), wide outliers, ties,
        // and the zeros, negative zeros and negatives total_cmp orders.
        let mut values: Vec<f64> = (0..20_000)
            .map(|i| match i % 10 {
                0 => (rng.next_f32() as f64 * 80.0 - 40.0).exp2(),
                1 => 0.25,
                2 => 0.0,
                3 => -0.0,
                4 => -(rng.next_f32() as f64),
                _ => 1.0 + rng.next_f32() as f64 * 1e-3,
            })
            .collect();
        values.push(f64::MAX);
        let mask: Vec<bool> = (0..values.len()).map(|i| i % 3 != 0).collect();
        for masked in [false, true] {
            let counted = |i: usize| !masked || mask[i];
            let mut all: Vec<f64> = values.iter().enumerate().filter(|&(i, _)| counted(i)).map(|(_, &v)| v).collect();
            all.sort_by(|a, b| a.total_cmp(b));
            for idx in [0, 1, 2000, 6000, all.len() / 2, all.len() - 2, all.len() - 1, all.len() + 5] {
                let want = all[idx.min(all.len() - 1)];
                let got = nth_smallest(&values, &counted, idx).unwrap();
                assert_eq!(got.to_bits(), want.to_bits(), "rank {idx}, masked {masked}");
            }
        }
        assert_eq!(nth_smallest(&values, &|_| false, 0), None);
    }

    #[test]
    fn the_log_sum_is_the_sum_of_logs_and_the_same_bits_on_any_thread_count() {
        let mut rng = crate::sampling::SampleRng::new(9, 8, 7, 6);
        let lum: Vec<f64> =
            (0..50_001).map(|i| if i % 7 == 0 { 0.0 } else { (rng.next_f32() as f64 * 60.0 - 30.0).exp2() }).collect();
        let mask: Vec<bool> = (0..lum.len()).map(|i| i % 5 != 1).collect();
        for masked in [false, true] {
            let counted = |i: usize| !masked || mask[i];
            let naive: f64 =
                lum.iter().enumerate().filter(|&(i, _)| counted(i)).map(|(_, &l)| (LOG_AVERAGE_DELTA + l).ln()).sum();
            let sum = log_sum(&lum, &counted);
            assert!((sum - naive).abs() <= 1e-12 * naive.abs(), "{sum} against {naive}");
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                assert_eq!(pool.install(|| log_sum(&lum, &counted)).to_bits(), sum.to_bits(), "{threads} threads");
            }
        }
    }

    #[test]
    fn an_exposure_scales_by_stops_and_a_gamma_encodes() {
        let img = HdrImage {
            width: 4,
            height: 1,
            data: vec![0.25, 0.5, 1.0, 2.0, f32::NAN, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        };
        let linear = exposed(&img, 1.0, Gamma::Power(1.0)).data;
        assert_eq!(&linear[..6], [64, 128, 255, 255, 0, 0]);
        // One stop up doubles; sRGB lifts the middle (0.5 → 188).
        assert_eq!(&exposed(&img, 2.0, Gamma::Power(1.0)).data[..3], [128, 255, 255]);
        assert_eq!(exposed(&img, 1.0, Gamma::Srgb).data[1], 188);
        assert_eq!(exposed(&img, 1.0, Gamma::Power(2.0)).data[0], 128);
    }
}
