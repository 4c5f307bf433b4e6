//! FLIP, NVIDIA's perceptual image difference (Andersson et al. 2020), through the
//! `nv-flip` bindings to its reference implementation: the mean error of two 8-bit
//! images, and its error map in the magma colour scale as the difference picture.

use tessera_tracer::image::LdrImage;

fn flip_map(test: &LdrImage, reference: &LdrImage) -> nv_flip::FlipImageFloat {
    let r = nv_flip::FlipImageRgb8::with_data(reference.width, reference.height, &reference.data);
    let t = nv_flip::FlipImageRgb8::with_data(test.width, test.height, &test.data);
    nv_flip::flip(r, t, nv_flip::DEFAULT_PIXELS_PER_DEGREE)
}

/// Mean FLIP error in [0, 1] (0: indistinguishable). The images must be the same size.
pub fn mean_flip(test: &LdrImage, reference: &LdrImage) -> f64 {
    nv_flip::FlipPool::from_image(&flip_map(test, reference)).mean() as f64
}

/// The FLIP error map as a false-colour image (magma: black is no error, yellow the most).
pub fn flip_picture(test: &LdrImage, reference: &LdrImage) -> LdrImage {
    let map = flip_map(test, reference).apply_color_lut(&nv_flip::magma_lut());
    LdrImage { width: map.width(), height: map.height(), data: map.to_vec() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flip_is_zero_for_equal_images_and_grows_with_difference() {
        let a = LdrImage { width: 16, height: 16, data: vec![128; 16 * 16 * 3] };
        let mut b = a.clone();
        assert!(mean_flip(&a, &a) < 1e-6);
        for v in b.data.iter_mut().step_by(7) {
            *v = 255;
        }
        let small = mean_flip(&b, &a);
        for v in b.data.iter_mut().step_by(2) {
            *v = 0;
        }
        assert!(small > 0.0 && mean_flip(&b, &a) > small);
        assert_eq!(flip_picture(&b, &a).data.len(), 16 * 16 * 3);
    }
}
