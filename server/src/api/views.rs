//! The book's snapshots as the REST contract's answers (`tessera_proto::rest`): the one
//! place that decides how a job, its tiles and the workers are shown — progress and the
//! time left included.

use tessera_proto::rest::{
    ImageTiles, ImageView, JobEventView, JobEvents, JobPage, JobView, TileMap, TileStateView, TileView, WorkerView,
};

use crate::job::{ImageSnapshot, JobEvent, JobSnapshot, TileStatus, TilesSnapshot, WorkerSnapshot};

pub(super) fn job_view(j: &JobSnapshot) -> JobView {
    // A pause ends with its job (it is not shown on an ended one).
    let paused = j.rec.paused && !j.rec.state.is_final();
    // Neither an ended nor a paused job has a time left to show.
    let stalled = j.rec.state.is_final() || paused;
    let images: Vec<ImageView> =
        j.rec.images.iter().zip(&j.images).map(|(info, p)| image_view(info, p, stalled)).collect();
    JobView {
        id: j.rec.id.clone(),
        name: j.rec.name.clone(),
        state: j.rec.state,
        paused,
        waiting: j.waiting.clone(),
        priority: j.rec.priority,
        created: j.rec.created_unix,
        started: j.rec.started_unix,
        finished: j.rec.finished_unix,
        scene: j.rec.scene_path.clone(),
        error: j.rec.error.clone(),
        tiles_done: images.iter().map(|i| i.tiles_done).sum(),
        tiles_total: images.iter().map(|i| i.tiles_total).sum(),
        images,
        warnings: j.rec.warnings.clone(),
    }
}

pub(super) fn job_events(events: Vec<JobEvent>, truncated: bool) -> JobEvents {
    let events = events.into_iter().map(|e| JobEventView { at: e.at_unix, kind: e.kind, detail: e.detail }).collect();
    JobEvents { events, truncated }
}

/// Progress is the share of the image's pixel-samples done, and the time left follows
/// the rate so far. For an image rendered to a target error, progress is how far the
/// lowest estimate so far has come from the first round's towards the target, on a log
/// scale (so it never runs backwards), and the time left follows the log–log line of
/// its last two rounds (or its time limit).
fn image_view(info: &crate::job::ImageInfo, p: &ImageSnapshot, stalled: bool) -> ImageView {
    let elapsed = p.elapsed_s;
    let mut progress = if p.work_total > 0 { p.work_done as f64 / p.work_total as f64 } else { 0.0 };
    // The rate is this run's: work done before a restart or a requeue took none of
    // `elapsed` (counting it made a requeued job's time left near zero).
    let since = p.work_done.saturating_sub(p.work_before);
    let mut eta = if p.assembled {
        Some(0.0)
    } else if since > 0 && !stalled {
        Some(elapsed * p.work_total.saturating_sub(p.work_done) as f64 / since as f64)
    } else {
        None
    };
    if let (Some(a), false) = (&p.adaptive, p.assembled) {
        let target = a.spec.target_error;
        let to_error = match (a.first_estimate, a.best_estimate) {
            (Some(e0), Some(e)) if e0 > target && target > 0.0 => ((e0 / e).ln() / (e0 / target).ln()).clamp(0.0, 0.99),
            _ => 0.0,
        };
        // Rendered for a time: how much of it has gone (whichever ends it first).
        let to_time = a.spec.time_limit_s.map_or(0.0, |l| (elapsed / l.max(f64::MIN_POSITIVE)).clamp(0.0, 0.99));
        progress = to_error.max(to_time);
        eta = if stalled {
            None
        } else {
            let to_target = a.time_to_target.map(|t| (t - elapsed).max(0.0));
            let to_limit = a.spec.time_limit_s.map(|l| (l - elapsed).max(0.0));
            match (to_target, to_limit) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            }
        };
    }
    // An assembled image is done, whatever share of its planned tiles a time limit or
    // a met target left unrendered.
    if p.assembled {
        progress = 1.0;
    }
    ImageView {
        name: info.name.clone(),
        image_name: info.image_name.clone(),
        files: info.outputs().into_iter().map(|f| f.name).chain(info.denoised_output()).collect(),
        passes: info.passes.iter().map(|p| p.name().to_string()).collect(),
        camera: info.camera_id.clone(),
        width: info.width,
        height: info.height,
        samples: info.num_samples,
        scale: info.scale,
        tiles_done: p.tiles_done,
        tiles_total: p.tiles_total,
        progress,
        done: p.assembled,
        elapsed_s: elapsed,
        eta_s: eta,
        errors: p.errors.clone(),
        target_error: p.adaptive.as_ref().map(|a| a.spec.target_error),
        time_limit_s: p.adaptive.as_ref().and_then(|a| a.spec.time_limit_s),
        estimated_error: p.adaptive.as_ref().and_then(|a| a.estimate),
        spp: p.adaptive.as_ref().map(|a| a.spp),
    }
}

/// A page of jobs; `more`: the next page starts after its last.
pub(super) fn job_page(jobs: &[JobSnapshot], more: bool) -> JobPage {
    let jobs: Vec<JobView> = jobs.iter().map(job_view).collect();
    let next = if more { jobs.last().map(|j| j.id.clone()) } else { None };
    JobPage { jobs, next }
}

pub(super) fn tile_map(t: &TilesSnapshot) -> TileMap {
    let mut images: Vec<ImageTiles> = t
        .rec
        .images
        .iter()
        .map(|i| ImageTiles { name: i.name.clone(), width: i.width, height: i.height, tiles: Vec::new() })
        .collect();
    for (rec, status) in &t.tiles {
        let (state, worker) = match status {
            TileStatus::Queued => (TileStateView::Queued, None),
            TileStatus::Rendering(w) => (TileStateView::Rendering, Some(w.clone())),
            TileStatus::Held(w) => (TileStateView::Leased, Some(w.clone())),
            TileStatus::Done => (TileStateView::Done, None),
            TileStatus::Skipped => (TileStateView::Skipped, None),
        };
        if let Some(img) = images.get_mut(rec.image as usize) {
            img.tiles.push(TileView {
                index: rec.index,
                x: rec.rect.x,
                y: rec.rect.y,
                width: rec.rect.width,
                height: rec.rect.height,
                samples_start: rec.samples_start,
                samples_end: rec.samples_end,
                state,
                worker,
            });
        }
    }
    TileMap { job: t.rec.id.clone(), state: t.rec.state, images }
}

pub(super) fn worker_view(w: &WorkerSnapshot) -> WorkerView {
    WorkerView {
        id: w.id.clone(),
        hostname: w.hostname.clone(),
        threads: w.threads,
        tiles: w.held.len(),
        current: w.held.clone(),
        rendering: w.rendering.clone(),
        tiles_done: w.tiles_done,
        last_seen_ms: w.since_seen.as_millis() as u64,
        registered_ms: w.since_registered.as_millis() as u64,
        state: w.mode,
        reason: w.reason.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::{AdaptiveSnapshot, AdaptiveSpec, ImageInfo};

    fn adaptive_info() -> ImageInfo {
        ImageInfo {
            camera: 0,
            camera_id: "c".into(),
            image_name: "a.png".into(),
            name: "a".into(),
            width: 8,
            height: 8,
            num_samples: 64,
            tonemap: None,
            adaptive: Some(AdaptiveSpec { target_error: 1e-3, time_limit_s: None, ray_counts: true }),
            scale: None,
            passes: Vec::new(),
            denoise: false,
        }
    }

    fn adaptive_image(estimate: f64, best: f64) -> ImageView {
        let info = adaptive_info();
        let snapshot = ImageSnapshot {
            tiles_done: 1,
            tiles_total: 2,
            work_done: 1,
            work_total: 2,
            work_before: 0,
            assembled: false,
            elapsed_s: 1.0,
            errors: vec![],
            adaptive: Some(AdaptiveSnapshot {
                spec: info.adaptive.unwrap(),
                estimate: Some(estimate),
                first_estimate: Some(1e-1),
                best_estimate: Some(best),
                spp: tessera_proto::rest::SamplesPerPixel { mean: 4.0, min: 2, max: 8 },
                time_to_target: None,
            }),
        };
        image_view(&info, &snapshot, false)
    }

    /// A round whose estimate rose (a refined estimate of the error) does not take
    /// progress back: it follows the lowest estimate so far, on a log scale from the
    /// first round's to the target.
    #[test]
    fn target_error_progress_never_runs_backwards() {
        let before = adaptive_image(1e-2, 1e-2);
        let after = adaptive_image(3e-2, 1e-2);
        assert!((before.progress - 0.5).abs() < 1e-9, "{}", before.progress);
        assert_eq!(after.progress, before.progress);
    }

    /// After a requeue or a restart, the time left follows this run's rate, not the
    /// work done before it (which made a requeued job's time left near zero).
    #[test]
    fn the_time_left_follows_what_this_run_rendered() {
        let info = ImageInfo { adaptive: None, ..adaptive_info() };
        let p = ImageSnapshot {
            tiles_done: 6,
            tiles_total: 10,
            work_done: 60,
            work_total: 100,
            work_before: 50,
            assembled: false,
            elapsed_s: 10.0,
            errors: vec![],
            adaptive: None,
        };
        assert_eq!(image_view(&info, &p, false).eta_s, Some(40.0));
        assert_eq!(
            image_view(&info, &ImageSnapshot { work_before: 0, ..p.clone() }, false).eta_s,
            Some(10.0 * 40.0 / 60.0)
        );
        assert_eq!(
            image_view(&info, &ImageSnapshot { work_before: 60, ..p.clone() }, false).eta_s,
            None,
            "no rate yet"
        );
        assert_eq!(image_view(&info, &p, true).eta_s, None, "stalled");
    }
}
