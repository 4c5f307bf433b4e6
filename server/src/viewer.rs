//! Finished images as an image viewer shows HDR (the dashboard's viewer): the EXR times
//! 2^exposure (from the scene's own display scale, `Look::scale`), gamma-encoded, as PNG;
//! or one of its render passes, brought into [0, 1] as compositors show them (`pass_image`)
//! and then exposed the same way. One at a time, and only for images whose pixels fit
//! the assembly budget (`--max-assembly-mb`): a view is read whole.

use std::path::PathBuf;

use tessera_tracer::image::{read_exr_channels, HdrImage};
use tessera_tracer::passes::Pass;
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

    /// The PNG of a finished image's EXR (`exr`) at `look`: its beauty, or the render
    /// pass `pass` of its layers.
    pub async fn png(&self, exr: PathBuf, info: &ImageInfo, look: Look, pass: Option<Pass>) -> ApiResult<Vec<u8>> {
        // The EXR's pixels as f32 (every channel of the file, for a pass), the image
        // shown, and the PNG's rows.
        let channels = match pass {
            None => 3,
            Some(_) => 3 + info.passes.iter().map(|p| p.channels().len()).sum::<usize>(),
        };
        let bytes = info.width as u64 * info.height as u64 * (4 * channels as u64 + 4);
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
        // A pass is shown as it is, not at the beauty's display scale.
        let scale = if pass.is_some() { 2f64.powf(look.stops as f64) } else { look.scale(info) };
        blocking(move || -> ApiResult<Vec<u8>> {
            let img = match pass {
                None => HdrImage::read_exr(&exr).map_err(ApiError::internal)?,
                Some(p) => {
                    let (w, h, planes) = read_exr_channels(&exr, p.channels()).map_err(ApiError::internal)?;
                    pass_image(p, w, h, &planes)
                }
            };
            exposed(&img, scale, look.gamma).encode_png().map_err(ApiError::internal)
        })
        .await?
    }
}

/// A render pass's channels (`planes`, as `Pass::channels` names them) as an image in
/// [0, 1], as compositors show them: albedo as it is; a normal as 0.5 + 0.5·n; depth from
/// white at the nearest hit to black at the farthest, and black where nothing was hit;
/// samples per pixel over the most any pixel took.
pub fn pass_image(pass: Pass, width: u32, height: u32, planes: &[Vec<f32>]) -> HdrImage {
    let n = width as usize * height as usize;
    let mut img = HdrImage::new(width, height);
    let grey = |img: &mut HdrImage, f: &dyn Fn(f32) -> f32, plane: &[f32]| {
        for (px, &v) in img.data.chunks_exact_mut(3).zip(plane) {
            px.fill(f(v));
        }
    };
    match pass {
        Pass::Albedo | Pass::Normal => {
            let f = |v: f32| if pass == Pass::Normal { 0.5 + 0.5 * v } else { v };
            for (i, px) in img.data.chunks_exact_mut(3).enumerate().take(n) {
                for (c, v) in px.iter_mut().enumerate() {
                    *v = f(planes[c][i]);
                }
            }
        }
        Pass::Depth => {
            let hit = |d: f32| d.is_finite() && d < tessera_tracer::passes::NO_HIT_DEPTH;
            let (near, far) = planes[0]
                .iter()
                .filter(|d| hit(**d))
                .fold((f32::INFINITY, 0.0f32), |(lo, hi), &d| (lo.min(d), hi.max(d)));
            let span = (far - near).max(f32::MIN_POSITIVE);
            grey(&mut img, &|d| if hit(d) { 1.0 - (d - near) / span } else { 0.0 }, &planes[0]);
        }
        Pass::Spp => {
            let most = planes[0].iter().fold(0.0f32, |m, &v| m.max(v)).max(1.0);
            grey(&mut img, &|v| v / most, &planes[0]);
        }
    }
    img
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

    #[test]
    fn passes_are_brought_into_the_unit_range_as_compositors_show_them() {
        let grey = |img: &HdrImage| img.data.chunks_exact(3).map(|p| p[0]).collect::<Vec<f32>>();
        // Depth: the nearest hit white, the farthest black, a miss black.
        let depth = vec![vec![2.0, 4.0, 3.0, tessera_tracer::passes::NO_HIT_DEPTH]];
        assert_eq!(grey(&pass_image(Pass::Depth, 4, 1, &depth)), [1.0, 0.0, 0.5, 0.0]);
        // Samples over the most any pixel took.
        assert_eq!(grey(&pass_image(Pass::Spp, 2, 1, &[vec![16.0, 64.0]])), [0.25, 1.0]);
        // A normal as 0.5 + 0.5·n, per channel.
        let n = pass_image(Pass::Normal, 1, 1, &[vec![-1.0], vec![0.0], vec![1.0]]);
        assert_eq!(n.data, [0.0, 0.5, 1.0]);
        let a = pass_image(Pass::Albedo, 1, 1, &[vec![0.25], vec![0.5], vec![0.75]]);
        assert_eq!(a.data, [0.25, 0.5, 0.75]);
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
        let e = Viewer::new(8 << 20).png("/nonexistent.exr".into(), &info, look, None).await.unwrap_err();
        assert_eq!(e.status, axum::http::StatusCode::PAYLOAD_TOO_LARGE);
        assert!(e.message.contains("--max-assembly-mb") && e.message.contains("16 MiB"), "{}", e.message);
    }
}
