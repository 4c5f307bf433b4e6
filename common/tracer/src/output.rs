//! What a camera's image becomes on disk, for `tessera render` and for the farm's
//! assembly alike: the names its files are written and served under (`image_stem`, the
//! one rule for every place that names an output), their formats and content types
//! (`Format`), which files a camera's ImageName asks for (`output_files`), and the 8-bit
//! image (tone-mapped or clamped) beside the HDR one.

use std::path::Path;

use crate::image::{HdrImage, ImageError, LdrImage};
use crate::scene::desc::TonemapDesc;
use crate::tonemap::{clamp_to_8bit, tonemap_photographic};

/// A file format an image is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Exr,
    Hdr,
    Png,
    Ppm,
}

impl Format {
    pub const ALL: [Format; 4] = [Format::Exr, Format::Hdr, Format::Png, Format::Ppm];

    /// The format a file extension names (any case), if it is one of ours.
    pub fn of_extension(ext: &str) -> Option<Format> {
        Format::ALL.into_iter().find(|f| f.extension().eq_ignore_ascii_case(ext.trim()))
    }

    pub fn extension(self) -> &'static str {
        match self {
            Format::Exr => "exr",
            Format::Hdr => "hdr",
            Format::Png => "png",
            Format::Ppm => "ppm",
        }
    }

    /// What the farm serves the file as.
    pub fn content_type(self) -> &'static str {
        match self {
            Format::Exr => "image/x-exr",
            Format::Hdr => "image/vnd.radiance",
            Format::Png => "image/png",
            Format::Ppm => "image/x-portable-pixmap",
        }
    }

    /// Holds the image's floating-point values (rather than the 8-bit image).
    pub fn is_hdr(self) -> bool {
        matches!(self, Format::Exr | Format::Hdr)
    }
}

/// One file an image becomes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputFile {
    pub name: String,
    pub format: Format,
}

/// The name an image's outputs are written and served under: ImageName without its
/// extension (`{stem}.exr`, `{stem}.png`, …). The one rule for every place that names
/// an output.
pub fn image_stem(image_name: &str) -> &str {
    Path::new(image_name).file_stem().and_then(|s| s.to_str()).unwrap_or(image_name)
}

/// The denoised EXR a denoise writes beside a camera's image (`STEM_denoised.exr`) that
/// another camera's image would be written as too (its stem is `STEM_denoised`): its
/// name, which a denoised render refuses.
pub fn denoised_name_clash<'a>(image_names: impl Iterator<Item = &'a str> + Clone) -> Option<String> {
    let stems: Vec<&str> = image_names.map(image_stem).collect();
    stems.iter().find(|s| stems.contains(&format!("{s}_denoised").as_str())).map(|s| format!("{s}_denoised.exr"))
}

/// The files a camera's image becomes: the one its ImageName asks for (PNG when the
/// extension is none of ours), a PNG beside an HDR one (the tone-mapped or clamped
/// image), and the formats in `also` not there already. `tessera render` asks `also`
/// for EXR with `--exr`; the farm always for EXR and PNG, which its API and dashboard
/// serve for every image.
pub fn output_files(image_name: &str, also: &[Format]) -> Vec<OutputFile> {
    let stem = image_stem(image_name);
    let ext = Path::new(image_name).extension().and_then(|e| e.to_str()).unwrap_or("");
    let asked = Format::of_extension(ext).unwrap_or(Format::Png);
    let mut formats = vec![asked];
    if asked.is_hdr() {
        formats.push(Format::Png);
    }
    for f in also {
        if !formats.contains(f) {
            formats.push(*f);
        }
    }
    formats.into_iter().map(|format| OutputFile { name: format!("{stem}.{}", format.extension()), format }).collect()
}

/// The 8-bit image of a complete image, as the camera asks: tone-mapped with its
/// settings, clamped otherwise. Never call it on part of an image.
pub fn ldr_image(image: &HdrImage, tonemap: Option<&TonemapDesc>) -> LdrImage {
    match tonemap {
        Some(t) => tonemap_photographic(image, t),
        None => clamp_to_8bit(image),
    }
}

/// A file's bytes: an HDR format's from the image, an 8-bit one's from `ldr` (made
/// once by the caller with `ldr_image`, for every 8-bit file).
pub fn encode(format: Format, image: &HdrImage, ldr: Option<&LdrImage>) -> Result<Vec<u8>, ImageError> {
    let ldr = || ldr.ok_or_else(|| ImageError::Encode { format: format.extension(), message: "no 8-bit image".into() });
    match format {
        Format::Exr => image.encode_exr(),
        Format::Hdr => image.encode_hdr(),
        Format::Png => ldr()?.encode_png(),
        Format::Ppm => Ok(ldr()?.encode_ppm()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_denoised_exr_named_as_another_cameras_image_is_found() {
        let clash = |names: &[&str]| denoised_name_clash(names.iter().copied());
        assert_eq!(clash(&["a.png", "a_denoised.exr"]), Some("a_denoised.exr".into()));
        assert_eq!(clash(&["a_denoised.png", "a.hdr"]), Some("a_denoised.exr".into()));
        assert_eq!(clash(&["a.png", "b_denoised.png", "a_denoised2.png"]), None);
    }

    fn names(image_name: &str, also: &[Format]) -> Vec<String> {
        output_files(image_name, also).into_iter().map(|f| f.name).collect()
    }

    #[test]
    fn an_image_becomes_what_its_name_asks_and_the_farm_adds_exr_and_png() {
        assert_eq!(names("x.png", &[]), ["x.png"]);
        assert_eq!(names("x.ppm", &[]), ["x.ppm"]);
        assert_eq!(names("x.exr", &[]), ["x.exr", "x.png"]);
        assert_eq!(names("x.hdr", &[Format::Exr]), ["x.hdr", "x.png", "x.exr"]);
        assert_eq!(names("x.tga", &[]), ["x.png"], "an extension of none of ours is a PNG");
        let farm = [Format::Exr, Format::Png];
        assert_eq!(names("x.ppm", &farm), ["x.ppm", "x.exr", "x.png"]);
        assert_eq!(names("x.PNG", &farm), ["x.png", "x.exr"]);
        assert_eq!(names("front view.exr", &farm), ["front view.exr", "front view.png"]);
    }

    #[test]
    fn formats_are_named_by_their_extension_in_any_case() {
        assert_eq!(Format::of_extension("EXR"), Some(Format::Exr));
        assert_eq!(Format::of_extension("ppm"), Some(Format::Ppm));
        assert_eq!(Format::of_extension("jpg"), None);
        assert_eq!(Format::Ppm.content_type(), "image/x-portable-pixmap");
    }

    #[test]
    fn eight_bit_files_come_from_the_eight_bit_image() {
        let img = HdrImage::new(2, 1);
        let ldr = ldr_image(&img, None);
        let ppm = encode(Format::Ppm, &img, Some(&ldr)).unwrap();
        assert_eq!(&ppm[..11], b"P6\n2 1\n255\n");
        assert!(encode(Format::Png, &img, None).is_err(), "a PNG needs the 8-bit image");
        assert_eq!(&encode(Format::Exr, &img, None).unwrap()[..4], [0x76, 0x2f, 0x31, 0x01]);
    }

    #[test]
    fn the_stem_is_the_image_name_without_its_extension() {
        assert_eq!(image_stem("a.b.png"), "a.b");
        assert_eq!(image_stem("front view.exr"), "front view");
        assert_eq!(image_stem("noext"), "noext");
    }
}
