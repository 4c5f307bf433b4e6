//! What a camera's image becomes on disk: the names its outputs are written and served
//! under (`image_stem`, the one rule for every place that names an output), and the
//! 8-bit image the camera asks for (tone-mapped or clamped) beside the HDR one.

use std::path::Path;

use crate::image::{HdrImage, LdrImage};
use crate::scene::desc::TonemapDesc;
use crate::tonemap::{clamp_to_8bit, tonemap_photographic};

/// What a camera's image becomes: the 8-bit image, and whether the HDR file is asked for.
pub struct Outputs {
    pub ldr: LdrImage,
    /// The 8-bit file's name (ImageName, or its stem + .png for HDR names).
    pub ldr_name: String,
    /// The HDR file's name, when ImageName ends in .exr or .hdr.
    pub hdr_name: Option<String>,
}

/// The name an image's outputs are written and served under: ImageName without its
/// extension (`{stem}.exr`, `{stem}.png`, `{stem}.hdr`). The one rule for every place
/// that names an output.
pub fn image_stem(image_name: &str) -> &str {
    Path::new(image_name).file_stem().and_then(|s| s.to_str()).unwrap_or(image_name)
}

/// The HDR file an ImageName asks for (itself, when it ends in .exr or .hdr).
pub fn hdr_name(image_name: &str) -> Option<String> {
    let ext = Path::new(image_name).extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    (ext == "exr" || ext == "hdr").then(|| image_name.to_string())
}

/// Applies the camera's settings to a complete image: tone mapping if it asks for it,
/// clamping otherwise. Never call it on part of an image.
pub fn finish_outputs(image: &HdrImage, image_name: &str, tonemap: Option<&TonemapDesc>) -> Outputs {
    let path = Path::new(image_name);
    let stem = image_stem(image_name);
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let hdr = hdr_name(image_name).is_some();
    let ldr = match tonemap {
        Some(t) => tonemap_photographic(image, t),
        None => clamp_to_8bit(image),
    };
    Outputs {
        ldr,
        ldr_name: if hdr || (ext != "png" && ext != "ppm") { format!("{stem}.png") } else { image_name.to_string() },
        hdr_name: hdr_name(image_name),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hdr_names_write_png_beside_them() {
        let img = HdrImage::new(1, 1);
        let o = finish_outputs(&img, "x.exr", None);
        assert_eq!(o.ldr_name, "x.png");
        assert_eq!(o.hdr_name.as_deref(), Some("x.exr"));
        let o = finish_outputs(&img, "y.ppm", None);
        assert_eq!(o.ldr_name, "y.ppm");
        assert!(o.hdr_name.is_none());
    }
    #[test]
    fn the_stem_is_the_image_name_without_its_extension() {
        assert_eq!(image_stem("a.b.png"), "a.b");
        assert_eq!(image_stem("front view.exr"), "front view");
        assert_eq!(image_stem("noext"), "noext");
    }
}
