//! Rendering to a target error, as a user asks for it: `tessera render --target-error`
//! and `--time-limit`. The estimate is held against the true error (a converged render
//! with another seed), the result against itself under another thread count, and the
//! time limit against the clock.

mod support;

use std::path::Path;
use support::*;
use tessera_tracer::compare::hdr_errors;
use tessera_tracer::HdrImage;

/// `tessera render ARGS --json`: the report of its one camera.
fn render_json(args: &[&str]) -> serde_json::Value {
    let mut all = vec!["render"];
    all.extend(args);
    all.push("--json");
    let out = tessera(&all);
    let line = out.lines().rfind(|l| l.starts_with('{')).expect("a JSON report");
    serde_json::from_str(line).unwrap()
}

fn exr_of(report: &serde_json::Value) -> HdrImage {
    let files = report["files"].as_array().unwrap();
    let exr = files.iter().filter_map(|f| f.as_str()).find(|f| f.ends_with(".exr")).expect("an EXR");
    HdrImage::read_exr(Path::new(exr)).unwrap()
}

/// The adaptive render's own estimate against its error from a 4096-sample render with
/// another seed (whose own noise adds at most an eighth of the render's, at the cap of
/// 512): the ratio is held to 0.5–2.
fn estimate_against_truth(name: &str, scene: &Path, scale: &str, target: &str) {
    let out = out_dir(&format!("adaptive-estimate-{name}"));
    let (s, o) = (scene.to_str().unwrap(), out.to_str().unwrap());
    let refdir = out.join("reference");
    let reference =
        render_json(&[s, "--out", refdir.to_str().unwrap(), "--scale", scale, "--samples", "4096", "--exr"]);
    let reference = exr_of(&reference);
    let args = [s, "--out", o, "--scale", scale, "--target-error", target, "--max-samples", "512", "--exr"];
    let report = render_json(&args);
    let estimate = report["estimated_error"].as_f64().expect("an estimate");
    let truth = hdr_errors(&exr_of(&report), &reference).rel_mse_capped;
    let ratio = estimate / truth;
    eprintln!("{name}: estimated {estimate:.3e}, true {truth:.3e} (ratio {ratio:.2}), {}", report["spp"]);
    assert!(estimate <= target.parse::<f64>().unwrap() || report["spp"]["min"] == 512, "the target was not met");
    assert!((0.5..=2.0).contains(&ratio), "{name}: estimate / true error = {ratio:.2}, outside 0.5–2");
}

#[test]
fn the_estimate_predicts_the_true_error_on_an_area_lit_box() {
    let Some(root) = course_scenes() else { return };
    estimate_against_truth("cornell_area", &root.join("2021/cornellbox_area.xml"), "0.125", "1e-3");
}

#[test]
fn the_estimate_predicts_the_true_error_on_a_path_traced_box() {
    estimate_against_truth("path_cornell", &repo().join("scenes/demo/path_cornell.xml"), "0.5", "5e-3");
}

#[test]
fn an_adaptive_render_is_the_same_on_one_thread_and_spends_samples_unevenly() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let s = scene.to_str().unwrap();
    let mut images = Vec::new();
    for threads in ["1", "2"] {
        let out = out_dir(&format!("adaptive-threads-{threads}"));
        let args = [
            s,
            "--out",
            out.to_str().unwrap(),
            "--threads",
            threads,
            "--target-error",
            "5e-3",
            "--sample-map",
            "--exr",
        ];
        let report = render_json(&args);
        let spp = &report["spp"];
        assert!(spp["min"].as_u64() < spp["max"].as_u64(), "every tile got the same samples: {spp}");
        let map = out.join("path_cornell_spp.png");
        let map = tessera_tracer::compare::read_png(&map).unwrap();
        assert_eq!((map.width, map.height), (128, 128));
        images.push(std::fs::read(out.join("path_cornell.exr")).unwrap());
    }
    assert!(images[0] == images[1], "the EXRs differ between one and two threads");
}

#[test]
fn the_time_limit_ends_the_render() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let out = out_dir("adaptive-time-limit");
    let args = [scene.to_str().unwrap(), "--out", out.to_str().unwrap(), "--time-limit", "1.5"];
    let report = render_json(&[&args[..], &["--max-samples", "8192"]].concat());
    assert_eq!(report["timed_out"], true, "{report}");
    let took = report["render_s"].as_f64().unwrap();
    // One 8-sample pass of this image takes about 0.05 s; the margin is for a busy machine.
    assert!((1.5..2.0).contains(&took), "a 1.5 s limit took {took:.3} s");
    assert!(report["estimated_error"].as_f64().is_some_and(|e| e > 0.0), "{report}");
}

#[test]
fn adaptive_options_are_checked() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let s = scene.to_str().unwrap();
    let run = |args: &[&str]| {
        let mut all = vec!["render", s, "--out", "/nonexistent/out"];
        all.extend(args);
        let o = std::process::Command::new(bin("tessera")).args(&all).output().unwrap();
        assert!(!o.status.success(), "{args:?} was accepted");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    assert!(run(&["--sample-map"]).contains("--sample-map needs --target-error"));
    assert!(run(&["--target-error", "1e-3", "--max-samples", "1"]).contains("--max-samples must be from 2"));
    assert!(run(&["--target-error=-1"]).contains("--target-error must be"));
    assert!(run(&["--time-limit", "0"]).contains("--time-limit must be"));
    assert!(run(&["--target-error", "1e-3", "--samples", "4"]).contains("cannot be used with"));
}

/// The farm's image rendered to a target error is `tessera render --target-error`'s, byte
/// for byte, with one worker (through `tessera submit --wait`) and with three; its job
/// view reports the same estimate.
#[test]
fn the_farm_renders_to_a_target_error_as_tessera_render_does() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let s = scene.to_str().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let direct = tmp.path().join("direct");
    let report = render_json(&[s, "--out", direct.to_str().unwrap(), "--target-error", "5e-3", "--exr"]);
    let same = |dir: &Path| {
        for ext in ["exr", "png"] {
            let a = std::fs::read(direct.join(format!("path_cornell.{ext}"))).unwrap();
            let b = std::fs::read(dir.join(format!("path_cornell.{ext}"))).unwrap();
            assert!(a == b, "path_cornell.{ext} differs between the direct render and {}", dir.display());
        }
    };
    {
        let server = Server::start(&tmp.path().join("data1"), 1, &[]);
        let out = tmp.path().join("farm1");
        let o = out.to_str().unwrap();
        server.tessera(&["submit", s, "--server", &server.url, "--target-error", "5e-3", "--wait", o]);
        same(&out);
    }
    let server = Server::start(&tmp.path().join("data3"), 3, &[]);
    let answer = server.tessera(&["submit", s, "--server", &server.url, "--target-error", "5e-3"]);
    let job = answer.lines().next().unwrap().trim().to_string();
    let view = server.wait_state(&job, "done", std::time::Duration::from_secs(120));
    let out = tmp.path().join("farm3");
    server.tessera(&["fetch", &job, "--out", out.to_str().unwrap(), "--server", &server.url]);
    same(&out);
    let image = &view["images"][0];
    assert_eq!(image["estimated_error"], report["estimated_error"], "{image}");
    assert_eq!(image["spp"], report["spp"], "{image}");
    assert_eq!(image["target_error"], 5e-3);
    let details = server.tessera(&["status", &job, "--server", &server.url]);
    assert!(details.contains("(target 5.0e-3)"), "{details}");
}

/// Render passes and a denoise of an image rendered to a target error, on the farm as
/// with `tessera render`: the first round's tiles carry the passes, the spp layer is each
/// pixel's own count, and the EXR (beauty and layers), the denoised EXR and the PNG equal
/// the direct render's to the bit, with two workers.
#[test]
fn passes_and_denoise_of_an_image_rendered_to_a_target_error_are_the_farms_too() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let s = scene.to_str().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let direct = tmp.path().join("direct");
    let options = ["--scale", "0.5", "--target-error", "1e-2", "--passes", "spp,albedo", "--denoise"];
    render_json(&[&[s, "--out", direct.to_str().unwrap()][..], &options].concat());
    let server = Server::start(&tmp.path().join("data"), 2, &[]);
    let answer = server.tessera(&[&["submit", s, "--server", &server.url][..], &options].concat());
    let job = answer.lines().next().unwrap().trim().to_string();
    let view = server.wait_state(&job, "done", std::time::Duration::from_secs(120));
    let (min, max) = (&view["images"][0]["spp"]["min"], &view["images"][0]["spp"]["max"]);
    assert!(min.as_u64() < max.as_u64(), "the samples did not vary: {view}");
    let out = tmp.path().join("farm");
    server.tessera(&["fetch", &job, "--out", out.to_str().unwrap(), "--server", &server.url]);
    for name in ["path_cornell.exr", "path_cornell_denoised.exr", "path_cornell.png"] {
        let (a, b) = (std::fs::read(direct.join(name)).unwrap(), std::fs::read(out.join(name)).unwrap());
        assert!(a == b, "{name} differs between the direct render and the farm");
    }
    let exr = std::fs::read(out.join("path_cornell.exr")).unwrap();
    for name in ["albedo.R", "spp.V"] {
        assert!(exr.windows(name.len()).any(|w| w == name.as_bytes()), "no {name} channel in the farm's EXR");
    }
}

/// A time limit on the farm stops handing out tiles when it is up: the image is
/// assembled from what it has, with its estimate.
#[test]
fn the_farm_keeps_to_a_time_limit() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 2, &[]);
    let args = ["submit", scene.to_str().unwrap(), "--server", &server.url, "--time-limit", "1.5"];
    let answer = server.tessera(&[&args[..], &["--max-samples", "8192"]].concat());
    let job = answer.lines().next().unwrap().trim().to_string();
    // While it renders, a preview of the tiles (of several passes each) done so far.
    let start = std::time::Instant::now();
    while server.json(&format!("/api/v1/jobs/{job}"))["tiles_done"].as_u64().unwrap() < 2 {
        assert!(start.elapsed().as_secs() < 30, "no tiles done");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let (code, png) = server.get(&format!("/api/v1/jobs/{job}/images/path_cornell.png?preview=1"));
    assert_eq!((code, &png[1..4]), (200, &b"PNG"[..]), "{}", String::from_utf8_lossy(&png));
    let view = server.wait_state(&job, "done", std::time::Duration::from_secs(60));
    let image = &view["images"][0];
    let took = image["elapsed_s"].as_f64().unwrap();
    // The last tiles handed out before the limit finish after it: a tile is at most a
    // few tenths of a second here.
    assert!((1.5..2.5).contains(&took), "a 1.5 s limit took {took:.3} s: {image}");
    eprintln!("adaptive: a 1.5 s limit on the farm took {took:.3} s from the first tile to the image");
    assert!(image["estimated_error"].as_f64().is_some_and(|e| e > 0.0), "{image}");
    assert!(image["spp"]["max"].as_u64().unwrap() < 8192, "{image}");
    let (code, png) = server.get(&format!("/api/v1/jobs/{job}/images/path_cornell.png"));
    assert_eq!((code, &png[1..4]), (200, &b"PNG"[..]));
}

/// The farm's fields are checked as the command line's are, with the field named.
#[test]
fn the_farm_refuses_bad_adaptive_fields() {
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let refused = |args: &[&str]| {
        let mut all = vec!["submit", scene.to_str().unwrap(), "--server", &server.url];
        all.extend(args);
        let o = std::process::Command::new(bin("tessera")).args(&all).output().unwrap();
        assert!(!o.status.success(), "{args:?} was accepted");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    assert!(refused(&["--target-error=-1"]).contains("target_error must be a finite number >= 0"));
    assert!(refused(&["--time-limit", "0"]).contains("time_limit must be a positive number"));
    assert!(refused(&["--target-error", "1e-3", "--max-samples", "1"])
        .contains("max_samples must be a whole number from 2"));
    assert!(refused(&["--max-samples", "64"]).contains("max_samples caps a render to target_error or time_limit"));
    // A tile side the farm would not use is refused, not dropped.
    assert!(refused(&["--time-limit", "5", "--tile-size", "64"]).contains("tile_size does not apply"));
    let (_, body) = server.get("/api/v1/jobs");
    assert!(String::from_utf8_lossy(&body).contains("\"jobs\":[]"), "a refused job was kept");
}
