//! The ladder's results as CSV, as a Markdown table for BENCHMARKS.md, and, when
//! variants are compared, the ratio of the times they take to reach equal error.

use std::fmt::Write as _;

use super::ladder::Point;

/// A CSV field, quoted when it holds a comma, a quote or a line break (RFC 4180):
/// variant labels are `key=value,key=value`.
fn field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub fn csv(points: &[Point]) -> String {
    let mut s = String::from(
        "scene,variant,spp,render_s,wall_s,rays,peak_rss_mib,triangles,texels,rel_mse,rel_mse_capped,outliers,rmse,psnr_db,mad_255,flip,target,estimated\n",
    );
    for p in points {
        let e = &p.errors;
        let hdr = |f: fn(&tessera_tracer::compare::HdrErrors) -> String| e.hdr.as_ref().map(f).unwrap_or_default();
        let _ = writeln!(
            s,
            "{},{},{},{:.4},{:.4},{},{},{},{},{},{},{},{},{:.3},{:.4},{:.5},{},{}",
            field(&p.scene),
            field(&p.variant),
            p.spp,
            p.render_s,
            p.wall_s,
            p.rays,
            p.peak_rss_bytes.map_or(String::new(), |b| format!("{:.1}", b as f64 / 1048576.0)),
            p.triangles,
            p.texels,
            hdr(|h| format!("{:.4e}", h.rel_mse)),
            hdr(|h| format!("{:.4e}", h.rel_mse_capped)),
            hdr(|h| h.outliers.to_string()),
            hdr(|h| format!("{:.4e}", h.rmse)),
            e.psnr_db,
            e.mad_255,
            e.flip,
            p.target.map_or(String::new(), |t| format!("{t:e}")),
            p.estimated.map_or(String::new(), |t| format!("{t:.4e}")),
        );
    }
    s
}

pub fn markdown(points: &[Point], references: &[(String, String)]) -> String {
    let mut s = String::from(
        "| scene | variant | spp | render (s) | wall (s) | Mrays | peak MiB | relMSE (HDR) | relMSE capped | outlier px | RMSE (HDR) | PSNR 8-bit (dB) | MAD (1/255) | FLIP |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for p in points {
        let e = &p.errors;
        let h = e.hdr.as_ref();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.3} | {:.3} | {:.2} | {} | {} | {} | {} | {} | {:.2} | {:.3} | {:.4} |",
            p.scene,
            p.variant,
            p.spp,
            p.render_s,
            p.wall_s,
            p.rays as f64 / 1e6,
            p.peak_rss_bytes.map_or("-".into(), |b| format!("{:.0}", b as f64 / 1048576.0)),
            h.map_or("-".into(), |h| format!("{:.3e}", h.rel_mse)),
            h.map_or("-".into(), |h| format!("{:.3e}", h.rel_mse_capped)),
            h.map_or("-".into(), |h| h.outliers.to_string()),
            h.map_or("-".into(), |h| format!("{:.3e}", h.rmse)),
            e.psnr_db,
            e.mad_255,
            e.flip
        );
    }
    s.push_str(
        "\n| scene | triangles stored | texels loaded | peak RSS (MiB, most over its renders) |\n|---|---|---|---|\n",
    );
    let mut seen: Vec<&str> = Vec::new();
    for p in points {
        if seen.contains(&p.scene.as_str()) {
            continue;
        }
        seen.push(&p.scene);
        let peak = points.iter().filter(|q| q.scene == p.scene).filter_map(|q| q.peak_rss_bytes).max();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} |",
            p.scene,
            p.triangles,
            p.texels,
            peak.map_or("-".into(), |b| format!("{:.0}", b as f64 / 1048576.0))
        );
    }
    s.push_str("\nReferences:\n");
    for (scene, what) in references {
        let _ = writeln!(s, "- {scene}: {what}");
    }
    s
}

/// Adaptive renders' own estimates against their true error (relative MSE capped per
/// value, the form the estimate takes), as a ratio: 1 is a perfect prediction.
pub fn estimates(points: &[Point]) -> String {
    let mut s = String::from(
        "| scene | variant | target | spp (mean) | render (s) | estimated | true (capped relMSE) | estimated / true |\n|---|---|---|---|---|---|---|---|\n",
    );
    for p in points.iter().filter(|p| p.estimated.is_some()) {
        let est = p.estimated.unwrap_or(f64::NAN);
        let truth = p.errors.hdr.map(|h| h.rel_mse_capped);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.3} | {est:.3e} | {} | {} |",
            p.scene,
            p.variant,
            p.target.map_or("-".into(), |t| format!("{t:.0e}")),
            p.spp,
            p.render_s,
            truth.map_or("- (8-bit reference)".into(), |t| format!("{t:.3e}")),
            truth.map_or("-".into(), |t| format!("{:.2}", est / t)),
        );
    }
    s
}

/// The render time at which a ladder reaches `target` error, interpolated log–log between
/// the rungs around it; `None` if it never does.
pub fn time_to_error(points: &[&Point], target: f64) -> Option<f64> {
    let pts: Vec<(f64, f64)> = points.iter().map(|p| (p.render_s, p.errors.primary())).collect();
    if let Some(&(t, e)) = pts.first() {
        if e <= target {
            return Some(t);
        }
    }
    for w in pts.windows(2) {
        let ((t0, e0), (t1, e1)) = (w[0], w[1]);
        if e0 >= target && target >= e1 && e0 > 0.0 && e1 > 0.0 && t0 > 0.0 && t1 > 0.0 {
            if e0 == e1 {
                return Some(t0);
            }
            let f = (target.ln() - e0.ln()) / (e1.ln() - e0.ln());
            return Some((t0.ln() + f * (t1.ln() - t0.ln())).exp());
        }
    }
    None
}

/// Past the last rung: along the line through the last two rungs in log-log (an
/// unbiased Monte Carlo estimate's relative MSE falls as 1/time, a slope of −1), when
/// that line's slope is within 30% of −1.
pub fn extrapolated_time(points: &[&Point], target: f64) -> Option<f64> {
    let [.., a, b] = points else { return None };
    let ((t0, e0), (t1, e1)) = ((a.render_s, a.errors.primary()), (b.render_s, b.errors.primary()));
    if !(t0 > 0.0 && t1 > t0 && e0 > e1 && e1 > target && target > 0.0) {
        return None;
    }
    let slope = (e1.ln() - e0.ln()) / (t1.ln() - t0.ln());
    // Only in the Monte Carlo regime: a ladder still dominated by fireflies falls by
    // some other slope, and a line through it says nothing of where it will go.
    if !(-1.3..=-0.7).contains(&slope) {
        return None;
    }
    Some((t1.ln() + (target.ln() - e1.ln()) / slope).exp())
}

/// Per scene: the first variant's error at its most samples is the target; each other
/// variant's time to reach it, as a ratio to the first's (below 1: faster).
pub fn comparison(points: &[Point], variants: &[String]) -> String {
    let mut s = String::from(
        "| scene | target error (first variant, most samples) | variant | time to target (s) | ratio to the first |\n|---|---|---|---|---|\n",
    );
    let scenes: Vec<&str> = points.iter().map(|p| p.scene.as_str()).fold(Vec::new(), |mut v, x| {
        if !v.contains(&x) {
            v.push(x);
        }
        v
    });
    for scene in scenes {
        let ladder = |v: &str| points.iter().filter(|p| p.scene == scene && p.variant == v).collect::<Vec<_>>();
        let base = ladder(&variants[0]);
        let Some(last) = base.last() else { continue };
        let target = last.errors.primary();
        let t_base = last.render_s;
        for v in variants {
            let points = ladder(v);
            let (time, ratio) = match (time_to_error(&points, target), extrapolated_time(&points, target)) {
                (Some(t), _) => (format!("{t:.3}"), format!("{:.3}", t / t_base)),
                (None, Some(t)) => (format!("~{t:.1} (extrapolated)"), format!("~{:.1}", t / t_base)),
                (None, None) => ("not reached".into(), "-".into()),
            };
            let _ = writeln!(s, "| {scene} | {target:.3e} | {v} | {time} | {ratio} |");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::super::ladder::{Errors, Metric};
    use super::*;

    fn point(t: f64, e: f64) -> Point {
        Point {
            scene: "s".into(),
            variant: "v".into(),
            spp: 1,
            target: None,
            estimated: None,
            render_s: t,
            wall_s: t,
            rays: 0,
            peak_rss_bytes: None,
            triangles: 0,
            texels: 0,
            errors: Errors { hdr: None, psnr_db: 0.0, mse_8bit: e, mad_255: 0.0, flip: 0.0, metric: Metric::RelMse },
            exr: Default::default(),
        }
    }

    #[test]
    fn csv_quotes_labels_with_commas() {
        assert_eq!(field("sampler=uniform"), "sampler=uniform");
        assert_eq!(field("bin=/a,sampler=x"), "\"bin=/a,sampler=x\"");
        assert_eq!(field("say \"hi\""), "\"say \"\"hi\"\"\"");
    }

    #[test]
    fn time_to_error_interpolates_log_log() {
        let (a, b) = (point(1.0, 1.0), point(4.0, 0.25));
        let t = time_to_error(&[&a, &b], 0.5).unwrap();
        assert!((t - 2.0).abs() < 1e-9, "{t}");
        assert_eq!(time_to_error(&[&a, &b], 0.1), None);
        assert_eq!(time_to_error(&[&a, &b], 2.0), Some(1.0));
        // Past the last rung, along the slope of −1: a quarter of the error, 4× the time.
        let t = extrapolated_time(&[&a, &b], 0.0625).unwrap();
        assert!((t - 16.0).abs() < 1e-9, "{t}");
        assert_eq!(extrapolated_time(&[&b, &a], 0.1), None, "a rising line is not followed");
        let c = point(4.0, 0.8);
        assert_eq!(extrapolated_time(&[&a, &c], 0.1), None, "nor one far from the 1/time regime");
    }
}
