//! An independent check of the path tracer: the course's jaroslav Cornell box
//! (`2021/cornellbox_jaroslav_path_diffuse.xml`: Lambertian walls and spheres, a small
//! LightMesh, a point light) against Mitsuba 3's path tracer on the same scene, converted
//! by `tests/mitsuba_reference.py` (which writes down the conventions it carries over).
//! Held to 2% mean relative difference over 8×8 blocks, and 1% in brightness.

mod support;

use std::process::Command;
use support::*;
use tessera_tracer::compare::block_diff;
use tessera_tracer::HdrImage;

/// Whether Python can import Mitsuba; with CI=true its absence is a failure.
fn mitsuba_available() -> bool {
    let ok = Command::new("python3").args(["-c", "import mitsuba"]).status().is_ok_and(|s| s.success());
    if !ok {
        skip(&current_test(), "Python's mitsuba is missing (pip install mitsuba)");
    }
    ok
}

#[test]
fn the_path_tracer_agrees_with_mitsuba_on_the_cornell_box() {
    let Some(root) = course_scenes() else { return };
    if !mitsuba_available() {
        return;
    }
    let scene = root.join("2021/cornellbox_jaroslav_path_diffuse.xml");
    let out = out_dir("mitsuba");
    let reference = out.join("mitsuba.exr");
    // 128×128 (the file's 2048² at 1/16) with 1,024 samples: each 8×8 block's noise is
    // well under the limit (our two seeds differ by 0.8%).
    let status = Command::new("python3")
        .arg(repo().join("tests/mitsuba_reference.py"))
        .args([scene.to_str().unwrap(), reference.to_str().unwrap(), "--width", "128", "--height", "128"])
        .args(["--spp", "1024"])
        .status()
        .expect("run python3");
    assert!(status.success(), "mitsuba_reference.py failed");
    let scene = scene.to_str().unwrap();
    tessera(&["render", scene, "--out", out.to_str().unwrap(), "--scale", "0.0625", "--samples", "1024"]);
    let ours = HdrImage::read_exr(&out.join("diffuse_next_importance_russian.exr")).unwrap();
    let theirs = HdrImage::read_exr(&reference).unwrap();
    let d = block_diff(&ours, &theirs, 8);
    eprintln!("against Mitsuba: {:.2}% over 8x8 blocks, brightness {:.4}", d.mean_rel * 100.0, d.ratio);
    assert!(d.mean_rel < 0.02 && (d.ratio - 1.0).abs() < 0.01, "{d:?} (limit: 2% and brightness ±1%)");
}
