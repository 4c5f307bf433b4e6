//! What a scene's images (texture maps, the environment map) cost in memory once
//! decoded, read from their headers alone: a 373 KB PNG can claim 16000×8000 texels
//! (366 MiB as we keep them), and three small ZIP EXRs several GiB. The server checks the
//! sum against its budget at upload, the worker and `tessera render` before they decode
//! anything (`World::build_within`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use super::desc::{SceneDesc, TextureSource};
use super::error::SceneError;

/// The default budget for a scene's decoded images, in MiB (`--max-texture-mb`).
pub const DEFAULT_MAX_TEXTURE_MB: u64 = 4096;

/// One image a scene names, and its bytes once decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageCost {
    pub path: PathBuf,
    pub line: usize,
    pub element: &'static str,
    pub bytes: u64,
}

/// Bytes `path` takes at the peak of its decoding, from its header: EXR images are read
/// straight into three floats a texel; other images are decoded as they are stored (a
/// 16-bit RGBA PNG, eight bytes a texel) and then copied into what we keep (three bytes,
/// or three floats for Radiance HDR), both held for a moment.
pub fn decoded_bytes(path: &Path) -> Result<u64, String> {
    use image::ImageDecoder;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    if ext == "exr" {
        let meta = exr::meta::MetaData::read_from_file(path, false).map_err(|e| format!("cannot read EXR: {e}"))?;
        let size = meta.headers.first().ok_or("an EXR without a header")?.layer_size;
        return Ok(size.width() as u64 * size.height() as u64 * 12);
    }
    let decoder = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| format!("cannot read the image: {e}"))?
        .into_decoder()
        .map_err(|e| format!("cannot read the image: {e}"))?;
    let (w, h) = decoder.dimensions();
    let stored = u64::from(decoder.color_type().bytes_per_pixel());
    let kept = if ext == "hdr" { 12 } else { 3 };
    // An 8-bit RGB image is kept as it was decoded, without a copy.
    let peak = if decoder.color_type() == image::ColorType::Rgb8 { 3 } else { stored + kept };
    Ok(u64::from(w) * u64::from(h) * peak)
}

/// A size in MiB with one decimal (a small image is not "0 MiB").
fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / f64::from(1 << 20))
}

/// Every distinct image the scene names, with its decoded size.
pub fn image_costs(desc: &SceneDesc) -> Result<Vec<ImageCost>, SceneError> {
    let mut seen = HashSet::new();
    let mut named: Vec<(&Path, usize, &'static str)> = Vec::new();
    for t in &desc.textures {
        if let TextureSource::Image { path, .. } = &t.source {
            named.push((path, t.line, "TextureMap"));
        }
    }
    if let Some(e) = &desc.env_light {
        named.push((&e.path, e.line, "SphericalDirectionalLight"));
    }
    let mut out = Vec::new();
    for (path, line, element) in named {
        if !seen.insert(path) {
            continue;
        }
        let bytes = decoded_bytes(path).map_err(|message| SceneError::Element {
            file: desc.file.clone(),
            line,
            element: element.into(),
            message: format!("{}: {message}", path.display()),
        })?;
        out.push(ImageCost { path: path.to_path_buf(), line, element, bytes });
    }
    Ok(out)
}

/// Checks that the scene's images fit in `budget` bytes decoded; the error names the
/// image that crosses it, the sum and the flag. Returns the sum.
pub fn check_image_budget(desc: &SceneDesc, budget: u64) -> Result<u64, SceneError> {
    check_costs(desc, &image_costs(desc)?, budget)
}

/// `check_image_budget` over costs already read (an image that cannot be read is another
/// error than one that is too large).
pub fn check_costs(desc: &SceneDesc, costs: &[ImageCost], budget: u64) -> Result<u64, SceneError> {
    let mut total = 0u64;
    for c in costs {
        total += c.bytes;
        if total > budget {
            return Err(SceneError::Element {
                file: desc.file.clone(),
                line: c.line,
                element: c.element.into(),
                message: format!(
                    "{} takes {} decoded, which brings the scene's images to {}, past the budget of {} \
                     (--max-texture-mb)",
                    c.path.display(),
                    mib(c.bytes),
                    mib(total),
                    mib(budget)
                ),
            });
        }
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::parse_scene;

    #[test]
    fn images_are_costed_from_their_headers_and_a_scene_past_the_budget_is_refused_naming_one() {
        let d = tempfile::tempdir().unwrap();
        // A PNG of 2000×1000 (a few KB of zeros compressed) and an EXR of 300×200.
        image::RgbImage::new(2000, 1000).save(d.path().join("big.png")).unwrap();
        let exr = crate::image::HdrImage::new(300, 200);
        exr.write_exr(&d.path().join("env.exr")).unwrap();
        assert_eq!(decoded_bytes(&d.path().join("big.png")).unwrap(), 2000 * 1000 * 3);
        assert_eq!(decoded_bytes(&d.path().join("env.exr")).unwrap(), 300 * 200 * 12);
        let xml = r#"<Scene><Cameras><Camera id="1"><Position>0 0 0</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
            <NearPlane>-1 1 -1 1</NearPlane><NearDistance>1</NearDistance><ImageResolution>4 4</ImageResolution>
            <ImageName>a.png</ImageName></Camera></Cameras>
            <Lights><SphericalDirectionalLight id="1" type="latlong"><ImageId>2</ImageId></SphericalDirectionalLight></Lights>
            <Textures><Images><Image id="1">big.png</Image><Image id="2">env.exr</Image></Images>
              <TextureMap id="1" type="image"><ImageId>1</ImageId><DecalMode>replace_kd</DecalMode></TextureMap>
              <TextureMap id="2" type="image"><ImageId>1</ImageId><DecalMode>replace_kd</DecalMode></TextureMap></Textures>
            <Materials><Material id="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material></Materials>
            <VertexData>0 0 -2</VertexData>
            <Objects><Sphere id="1"><Material>1</Material><Textures>1 2</Textures><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#;
        let desc = parse_scene(&d.path().join("s.xml"), xml).unwrap();
        let costs = image_costs(&desc).unwrap();
        // The PNG once, though two maps name it.
        assert_eq!(costs.iter().map(|c| c.bytes).collect::<Vec<_>>(), [6_000_000, 720_000], "{costs:?}");
        // A 16-bit RGBA PNG is decoded at eight bytes a texel, then copied to three.
        image::ImageBuffer::<image::Rgba<u16>, _>::new(100, 10).save(d.path().join("deep.png")).unwrap();
        assert_eq!(decoded_bytes(&d.path().join("deep.png")).unwrap(), 100 * 10 * (8 + 3));
        assert_eq!(check_image_budget(&desc, 7 << 20).unwrap(), 6_720_000);
        let e = check_image_budget(&desc, 6 << 20).unwrap_err().to_string();
        assert!(
            e.contains("env.exr") && e.contains("--max-texture-mb") && e.contains("SphericalDirectionalLight"),
            "{e}"
        );
        // A file that is not an image is the scene's error, naming the element.
        std::fs::write(d.path().join("big.png"), b"not a png").unwrap();
        let e = image_costs(&desc).unwrap_err().to_string();
        assert!(e.contains("big.png") && e.contains("TextureMap"), "{e}");
    }
}
