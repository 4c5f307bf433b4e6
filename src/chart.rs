//! Log–log charts of named series, drawn with plotters into a buffer and written with
//! the `image` crate: the bench's (error against time, build and trace costs against
//! scene size) and the farm simulation's (`examples/farm_sim`, which includes this
//! file). Labels need a TrueType font: `TESSERA_PLOT_FONT`, or DejaVu Sans where Debian
//! puts it.

use anyhow::{bail, Context, Result};
use plotters::coord::combinators::IntoLogRange;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers a font for plotters once per process; the error says where it looked.
fn font() -> Result<()> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<PathBuf> = std::env::var_os("TESSERA_PLOT_FONT")
            .map(PathBuf::from)
            .into_iter()
            .chain(FONT_PATHS.iter().map(PathBuf::from))
            .collect();
        let path = candidates.iter().find(|p| p.exists()).ok_or_else(|| {
            format!(
                "no font for the plots' labels (looked for TESSERA_PLOT_FONT and {}); install fonts-dejavu-core",
                FONT_PATHS.join(", ")
            )
        })?;
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice()))
            .map_err(|_| format!("{}: not a font plotters can read", path.display()))
    })
    .clone()
    .map_err(anyhow::Error::msg)
}

/// A log–log chart of named series of (x, y) points, as a PNG. Points with a
/// non-positive coordinate cannot be shown on it and are left out.
pub fn log_log(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
    path: &Path,
) -> Result<()> {
    font()?;
    let (w, h) = (720u32, 520u32);
    let shown = |line: &[(f64, f64)]| -> Vec<(f64, f64)> {
        line.iter().copied().filter(|&(x, y)| x > 0.0 && y > 0.0 && x.is_finite() && y.is_finite()).collect()
    };
    let all: Vec<(f64, f64)> = series.iter().flat_map(|(_, l)| shown(l)).collect();
    if all.is_empty() {
        bail!("{title}: nothing to plot (no positive values)");
    }
    let (xmin, xmax) = all.iter().fold((f64::MAX, 0.0f64), |(a, b), &(x, _)| (a.min(x), b.max(x)));
    let (ymin, ymax) = all.iter().fold((f64::MAX, 0.0f64), |(a, b), &(_, y)| (a.min(y), b.max(y)));
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((xmin / 1.5..xmax * 1.5).log_scale(), (ymin / 2.0..ymax * 2.0).log_scale())
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        for (i, (label, line)) in series.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let line = shown(line);
            chart
                .draw_series(LineSeries::new(line.clone(), colour.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            chart
                .draw_series(line.iter().map(|&(x, y)| Circle::new((x, y), 3, colour.filled())))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    image::RgbImage::from_raw(w, h, buf)
        .context("plot buffer")?
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
