//! Finished images as an image viewer shows HDR (the dashboard's viewer): the EXR times
//! 2^exposure (from the scene's own display scale, `Look::scale`), gamma-encoded, as PNG. One at a time, and only for images whose pixels fit
//! the assembly budget (`--max-assembly-mb`): a view is read whole.

use std::path::PathBuf;

use tessera_tracer::image::HdrImage;
use tessera_tracer::scene::desc::Gamma;
use tessera_tracer::tonemap::exposed;

use crate::error::{blocking, ApiError};
use crate::job::ImageInfo;

type ApiResult<T> = Result<T, ApiError>;

/// The widest exposure a view takes, in stops either way.
pub const MAX_STOPS: f32 = 20.0;

/// How a view looks: its exposure in stops and its gamma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Look {
    pub stops: f32,
    pub gamma: Gamma,
}

impl Look {
    /// The query's `exposure` (stops, default 0) and `gamma` (`srgb`, the default, or a
    /// power from 0.1 to 10); `None` when it names neither (the stored PNG is wanted).
    pub fn from_query(exposure: Option<&str>, gamma: Option<&str>) -> ApiResult<Option<Look>> {
        if exposure.is_none() && gamma.is_none() {
            return Ok(None);
        }
        let stops = match exposure.map(str::trim) {
            None | Some("") => 0.0,
            Some(t) => match t.parse::<f32>() {
                Ok(v) if v.is_finite() && v.abs() <= MAX_STOPS => v,
                _ => {
                    return Err(ApiError::bad_request(format!(
                        "exposure must be a number of stops from -{MAX_STOPS} to {MAX_STOPS}, got `{t}`"
                    )))
                }
            },
        };
        let gamma = match gamma.map(str::trim) {
            None | Some("") | Some("srgb") => Gamma::Srgb,
            Some(t) => match t.parse::<f32>() {
                Ok(g) if (0.1..=10.0).contains(&g) => Gamma::Power(g),
                _ => return Err(ApiError::bad_request(format!("gamma must be srgb or from 0.1 to 10, got `{t}`"))),
            },
        };
        Ok(Some(Look { stops, gamma }))
    }

    /// What radiance is multiplied by. At 0 stops, an image the scene clamps (no tone
    /// mapping: the course's LDR scenes, radiance in [0, 255]) shows as its PNG does
    /// (radiance / 255); a tone-mapped one shows its radiance as it is, as EXR viewers do.
    pub fn scale(&self, info: &ImageInfo) -> f64 {
        let base = if info.tonemap.is_some() { 1.0 } else { 1.0 / 255.0 };
        base * 2f64.powf(self.stops as f64)
    }

    /// What tells two looks apart in a cache tag.
    pub fn key(&self) -> String {
        match self.gamma {
            Gamma::Srgb => format!("{}/srgb", self.stops),
            Gamma::Power(g) => format!("{}/{g}", self.stops),
        }
    }
}

pub struct Viewer {
    one_at_a_time: tokio::sync::Semaphore,
    max_bytes: u64,
}

impl Viewer {
    pub fn new(max_bytes: u64) -> Viewer {
        Viewer { one_at_a_time: tokio::sync::Semaphore::new(1), max_bytes }
    }

    /// The PNG of a finished image's EXR (`exr`) at `look`.
    pub async fn png(&self, exr: PathBuf, info: &ImageInfo, look: Look) -> ApiResult<Vec<u8>> {
        // The EXR's pixels as f32, the bytes, and the PNG's rows.
        let bytes = info.width as u64 * info.height as u64 * 16;
        if bytes > self.max_bytes {
            return Err(ApiError::too_large(format!(
                "image `{}` is {}x{}: viewing it takes {} MiB, more than the server's {} MiB (--max-assembly-mb); \
                 download its EXR instead",
                info.name,
                info.width,
                info.height,
                bytes >> 20,
                self.max_bytes >> 20
            )));
        }
        let _turn = self.one_at_a_time.acquire().await.map_err(ApiError::internal)?;
        let scale = look.scale(info);
        blocking(move || -> ApiResult<Vec<u8>> {
            let img = HdrImage::read_exr(&exr).map_err(ApiError::internal)?;
            exposed(&img, scale, look.gamma).encode_png().map_err(ApiError::internal)
        })
        .await?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_look_is_read_from_the_query_within_bounds() {
        assert_eq!(Look::from_query(None, None).unwrap(), None);
        let l = Look::from_query(Some("-1.5"), None).unwrap().unwrap();
        assert_eq!((l.stops, l.gamma), (-1.5, Gamma::Srgb));
        assert_eq!(Look::from_query(None, Some("2.2")).unwrap().unwrap().gamma, Gamma::Power(2.2));
        for (e, g) in
            [(Some("21"), None), (Some("NaN"), None), (Some("x"), None), (None, Some("0")), (None, Some("inf"))]
        {
            assert!(Look::from_query(e, g).is_err(), "{e:?} {g:?}");
        }
    }

    #[tokio::test]
    async fn an_image_past_the_assembly_budget_is_not_read_for_a_view() {
        let info = ImageInfo {
            camera: 0,
            camera_id: "c".into(),
            image_name: "big.png".into(),
            name: "big".into(),
            width: 1024,
            height: 1024,
            num_samples: 1,
            tonemap: None,
            adaptive: None,
            scale: None,
            passes: Vec::new(),
            denoise: false,
        };
        let look = Look { stops: 0.0, gamma: Gamma::Srgb };
        // No such file: refused before it is opened.
        let e = Viewer::new(8 << 20).png("/nonexistent.exr".into(), &info, look).await.unwrap_err();
        assert_eq!(e.status, axum::http::StatusCode::PAYLOAD_TOO_LARGE);
        assert!(e.message.contains("--max-assembly-mb") && e.message.contains("16 MiB"), "{}", e.message);
    }
}
