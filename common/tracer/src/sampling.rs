//! Deterministic per-sample random numbers: every value is a hash of (camera, pixel,
//! sample index, dimension), so a sample renders the same wherever and whenever it is
//! rendered — on any tile, thread count, worker or retry.

use glam::Vec3A;

/// A counter-based generator for one pixel sample.
#[derive(Clone, Copy, Debug)]
pub struct SampleRng {
    key: u64,
    counter: u64,
}

#[inline]
fn mix(mut z: u64) -> u64 {
    // SplitMix64's finaliser: a bijective avalanche of the counter.
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl SampleRng {
    pub fn new(camera: u32, x: u32, y: u32, sample: u32) -> Self {
        let pixel = mix(((camera as u64) << 48) ^ ((y as u64) << 24) ^ x as u64 ^ 0x5851_f42d_4c95_7f2d);
        SampleRng { key: mix(pixel ^ (sample as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)), counter: 0 }
    }

    /// A per-pixel value shared by all of the pixel's samples (for sequence scrambling).
    pub fn pixel_hash(camera: u32, x: u32, y: u32) -> u64 {
        mix(((camera as u64) << 48) ^ ((y as u64) << 24) ^ x as u64 ^ 0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in [0, 1).
    #[inline]
    pub fn next_f32(&mut self) -> f32 {
        self.counter += 1;
        let bits = mix(self.key ^ self.counter.wrapping_mul(0xd1b5_4a32_d192_ed03));
        (bits >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }
}

/// The position of sample `index` inside the pixel, in [0,1)²: the centre for a single
/// sample; otherwise the R2 low-discrepancy sequence (Roberts 2018), which stratifies any
/// sample count (not only squares), shifted per pixel so that neighbours decorrelate.
pub fn pixel_offset(pixel_hash: u64, index: u32, count: u32) -> (f32, f32) {
    if count <= 1 {
        return (0.5, 0.5);
    }
    const G: f64 = 1.324_717_957_244_746;
    let (a1, a2) = (1.0 / G, 1.0 / (G * G));
    let s1 = (pixel_hash >> 40) as f64 / (1u64 << 24) as f64;
    let s2 = ((pixel_hash >> 16) & 0xff_ffff) as f64 / (1u64 << 24) as f64;
    let i = index as f64;
    let x = (s1 + a1 * i).fract() as f32;
    let y = (s2 + a2 * i).fract() as f32;
    (x.min(0.999_999_94), y.min(0.999_999_94))
}

/// An orthonormal basis around the unit vector n (Duff et al. 2017).
#[inline]
pub fn basis(n: Vec3A) -> (Vec3A, Vec3A) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (Vec3A::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x), Vec3A::new(b, sign + n.y * n.y * a, -n.y))
}

/// A direction about the unit vector `n`, distributed by the cosine (density cos θ / π),
/// from two uniform numbers.
#[inline]
pub fn cosine_about(n: Vec3A, u1: f32, u2: f32) -> Vec3A {
    let (t, b) = basis(n);
    let r = u1.sqrt();
    let phi = 2.0 * std::f32::consts::PI * u2;
    t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u1).max(0.0).sqrt()
}

/// A direction uniform over the hemisphere about `n` (density 1 / 2π).
#[inline]
pub fn uniform_about(n: Vec3A, u1: f32, u2: f32) -> Vec3A {
    let (t, b) = basis(n);
    let r = (1.0 - u1 * u1).max(0.0).sqrt();
    let phi = 2.0 * std::f32::consts::PI * u2;
    t * (r * phi.cos()) + b * (r * phi.sin()) + n * u1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_inputs_same_numbers_and_different_samples_differ() {
        let mut a = SampleRng::new(0, 3, 4, 7);
        let mut b = SampleRng::new(0, 3, 4, 7);
        let mut c = SampleRng::new(0, 3, 4, 8);
        let (x, y, z) = (a.next_f32(), b.next_f32(), c.next_f32());
        assert_eq!(x, y);
        assert_ne!(x, z);
        assert!((0.0..1.0).contains(&x));
    }

    #[test]
    fn offsets_cover_the_pixel_for_any_count() {
        for n in [4u32, 9, 100, 37] {
            let h = SampleRng::pixel_hash(0, 1, 2);
            let mut cells = vec![0u32; 4];
            for i in 0..n {
                let (x, y) = pixel_offset(h, i, n);
                assert!((0.0..1.0).contains(&x) && (0.0..1.0).contains(&y));
                cells[(x >= 0.5) as usize + 2 * (y >= 0.5) as usize] += 1;
            }
            // Each quadrant holds about a quarter of the samples.
            for c in cells {
                assert!((c as f32 - n as f32 / 4.0).abs() <= 1.0 + n as f32 * 0.05, "n={n}: {c}");
            }
        }
    }

    /// The share of `n` directions drawn by `draw` in each of 10 bands of cos θ about
    /// `axis`, against each band's probability under the claimed density: both cosine
    /// (cos θ / π: the band [a, b) holds b² − a²) and uniform (1 / 2π: b − a).
    fn bands(axis: Vec3A, draw: impl Fn(f32, f32) -> Vec3A, expected: impl Fn(f32, f32) -> f32) {
        let n = 200_000u32;
        let mut counts = [0u32; 10];
        let mut rng = SampleRng::new(1, 2, 3, 4);
        for _ in 0..n {
            let d = draw(rng.next_f32(), rng.next_f32());
            assert!((d.length() - 1.0).abs() < 1e-4, "not unit: {d}");
            let c = d.dot(axis);
            assert!(c >= -1e-6, "below the hemisphere: {c}");
            counts[((c * 10.0) as usize).min(9)] += 1;
        }
        for (k, &count) in counts.iter().enumerate() {
            let (a, b) = (k as f32 / 10.0, (k + 1) as f32 / 10.0);
            let (got, want) = (count as f32 / n as f32, expected(a, b));
            // Four standard deviations of a binomial share.
            let sigma = (want * (1.0 - want) / n as f32).sqrt();
            assert!((got - want).abs() < 4.0 * sigma + 1e-4, "band {k}: {got} against {want}");
        }
    }

    #[test]
    fn hemisphere_samplers_match_their_densities() {
        for axis in [Vec3A::Z, Vec3A::new(0.3, -0.8, 0.52).normalize(), -Vec3A::Z] {
            bands(axis, |u, v| cosine_about(axis, u, v), |a, b| b * b - a * a);
            bands(axis, |u, v| uniform_about(axis, u, v), |a, b| b - a);
        }
    }
}
