//! The bench's charts: error against render time, one line per variant (drawn by
//! `chart::log_log`).

use anyhow::Result;
use std::path::Path;

use super::ladder::Point;
use crate::chart::log_log;

/// One scene's plot: error (`metric` names it) against render time for each variant.
pub fn error_vs_time(scene: &str, metric: &str, points: &[&Point], path: &Path) -> Result<()> {
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for p in points {
        let xy = (p.render_s, p.errors.primary());
        match series.iter_mut().find(|(v, _)| *v == p.variant) {
            Some((_, line)) => line.push(xy),
            None => series.push((p.variant.clone(), vec![xy])),
        }
    }
    log_log(&format!("{scene}: error against render time"), "render time (s)", metric, &series, path)
}
