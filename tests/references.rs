//! The tracer against the course's reference images, at full size: every HW1–HW2 scene
//! with its assets renders, and those with a reference (HW6's BRDF spheres among them)
//! are held to it (8-bit against
//! 8-bit: mean absolute difference ≤ 1.5/255 and ≥ 99% of pixels within 8/255). On
//! failure the render, the reference and a false-colour difference land in target/.

mod support;

use std::path::Path;
use support::*;
use tessera_tracer::compare::{diff_ldr, diff_picture, read_png};

/// Scenes with a course reference: (scene, reference), both relative to the course folder.
const REFERENCED: &[(&str, &str)] = &[
    ("hw1/simple.xml", "hw1/simple.png"),
    ("hw1/two_spheres.xml", "hw1/two_spheres.png"),
    ("hw1/spheres.xml", "hw1/spheres.png"),
    ("hw1/bunny.xml", "hw1/bunny.png"),
    ("hw1/cornellbox_recursive.xml", "hw1/cornellbox_recursive.png"),
    ("hw1/scienceTree.xml", "hw1/scienceTree.png"),
    ("2019/hw5/inputs/cube_point.xml", "2019/hw5/outputs/cube_point.png"),
    ("2019/hw6/brdf/inputs/brdf_phong_original.xml", "2019/hw6/brdf/outputs/brdf_phong_original.png"),
    ("2019/hw6/brdf/inputs/brdf_phong_modified.xml", "2019/hw6/brdf/outputs/brdf_phong_modified.png"),
    (
        "2019/hw6/brdf/inputs/brdf_phong_modified_normalized.xml",
        "2019/hw6/brdf/outputs/brdf_phong_modified_normalized.png",
    ),
    ("2019/hw6/brdf/inputs/brdf_blinnphong_original.xml", "2019/hw6/brdf/outputs/brdf_blinnphong_original.png"),
    ("2019/hw6/brdf/inputs/brdf_blinnphong_modified.xml", "2019/hw6/brdf/outputs/brdf_blinnphong_modified.png"),
    (
        "2019/hw6/brdf/inputs/brdf_blinnphong_modified_normalized.xml",
        "2019/hw6/brdf/outputs/brdf_blinnphong_modified_normalized.png",
    ),
    ("2019/hw6/brdf/inputs/brdf_torrancesparrow.xml", "2019/hw6/brdf/outputs/brdf_torrancesparrow.png"),
    // BRDFs under a point light, seen by a lookAt camera with a Gaze direction (2019's form).
    (
        "2019/hw6/directLighting/inputs/cornellbox_jaroslav_diffuse.xml",
        "2019/hw6/directLighting/outputs/cornellbox_jaroslav_diffuse.png",
    ),
    (
        "2019/hw6/directLighting/inputs/cornellbox_jaroslav_glossy.xml",
        "2019/hw6/directLighting/outputs/cornellbox_jaroslav_glossy.png",
    ),
];

/// HW1–HW2-kind scenes whose assets are all present: they must load and render.
const RENDER_ONLY: &[&str] = &[
    "hw1/berserker.xml",
    "hw1/car.xml",
    "hw1/cornellbox.xml",
    "hw1/mirror_spheres.xml",
    "hw1/simple_reflectance.xml",
    "hw1/tower.xml",
    "hw1/windmill.xml",
    "2021/simple.xml",
    "2021/simple_transform.xml",
    "2021/spheres.xml",
    "2021/spheres_recursive.xml",
    "2021/two_spheres.xml",
    "2021/cornellbox.xml",
    "2021/cornellbox_recursive.xml",
    "2021/bunny.xml",
    "2021/ellipsoids.xml",
    "2021/low_poly.xml",
    "2021/windmill.xml",
    "2021/berserker.xml",
    "2021/car.xml",
    "2021/tower.xml",
    "2021/cube_point.xml",
    "2021/brdf_phong_original.xml",
    "2021/brdf_phong_modified.xml",
    "2021/brdf_phong_modified_normalized.xml",
    "2021/brdf_blinnphong_original.xml",
    "2021/brdf_blinnphong_modified.xml",
    "2021/brdf_blinnphong_modified_normalized.xml",
    "2021/brdf_torrancesparrow.xml",
];

fn first_png(dir: &Path) -> std::path::PathBuf {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "png") && !p.to_string_lossy().ends_with("_diff.png"))
        .expect("a rendered PNG")
}

#[test]
fn course_references_are_matched() {
    let Some(root) = course_scenes() else { return };
    let mut failures = Vec::new();
    let mut report = String::new();
    for (scene, reference) in REFERENCED {
        let name = Path::new(scene).file_stem().unwrap().to_string_lossy().into_owned();
        let out = out_dir(&format!("reference-{name}"));
        tessera(&["render", root.join(scene).to_str().unwrap(), "--out", out.to_str().unwrap()]);
        let ours = read_png(&first_png(&out)).unwrap();
        let theirs = read_png(&root.join(reference)).unwrap();
        let d = diff_ldr(&ours, &theirs).unwrap();
        report.push_str(&format!("{scene}: {d}\n"));
        if d.mean_abs > 1.5 || d.within_8 < 0.99 {
            let dp = out.join(format!("{name}_diff.png"));
            diff_picture(&ours, &theirs).write(&dp).unwrap();
            std::fs::copy(root.join(reference), out.join(format!("{name}_reference.png"))).unwrap();
            failures.push(format!("{scene}: {d} (limit: mean ≤ 1.5/255, ≥ 99% within 8/255); see {}", dp.display()));
        }
    }
    eprintln!("{report}");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn every_hw1_hw2_scene_renders() {
    let Some(root) = course_scenes() else { return };
    for scene in RENDER_ONLY {
        let out = out_dir("render-all");
        tessera(&["render", root.join(scene).to_str().unwrap(), "--out", out.to_str().unwrap()]);
    }
}

/// Distribution effects (HW3 kind): area lights, depth of field, glossy metals and glass
/// render, at reduced size and samples.
#[test]
fn distribution_scenes_render() {
    let Some(root) = course_scenes() else { return };
    let out = out_dir("distribution");
    for scene in [
        "2021/cornellbox_area.xml",
        "2021/spheres_dof.xml",
        "2021/cornellbox_brushed_metal.xml",
        "2021/metal_glass_plates.xml",
    ] {
        render_quick(&root.join(scene), &out);
    }
    for p in assert_exrs_finite(&out) {
        let img = tessera_tracer::HdrImage::read_exr(&p).unwrap();
        // cornellbox_boxes_dynamic is black seen from outside its front wall (the
        // course's renderers cull that wall's back face; ours is two-sided).
        if !p.to_string_lossy().contains("boxes_dynamic") {
            assert!(img.data.iter().any(|&v| v > 0.0), "{} is black", p.display());
        }
    }
}

/// The course's tracers cull back faces for camera rays: cornellbox_boxes_dynamic's
/// room is closed by a front wall facing inwards, which the camera (outside) must see
/// through. Without culling the image is black.
#[test]
fn camera_rays_see_through_back_faces() {
    let Some(root) = support::course_scenes() else { return };
    let out = support::out_dir("back-faces");
    support::tessera(&[
        "render",
        root.join("2021/cornellbox_boxes_dynamic.xml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--scale",
        "0.25",
        "--samples",
        "4",
    ]);
    let img = image::open(out.join("cornellbox_boxes_dynamic.png")).unwrap().to_rgb8();
    // The boxes inside are lit by 20 of ambient light at least.
    let bright = img.pixels().filter(|p| p.0.iter().any(|&c| c >= 15)).count();
    assert!(bright * 20 > (img.width() * img.height()) as usize, "the room is hidden: {bright} bright pixels");
}

/// HW6's object lights (`LightMesh`, `LightSphere`) against the course's EXRs, which are
/// Monte Carlo images of 4 to 100 samples: held to their noise. The metric is the mean
/// relative difference of 8×8-block means (`compare::block_diff`); the noise floor is the
/// same metric between two of our renders with different seeds. Ours against the
/// course's must stay within 1.25× that floor, and the whole image's brightness within 2%.
/// (The ellipsoid is lit by the course's own rule for a stretched LightSphere; SCENES.md.)
#[test]
fn object_lights_match_the_course_within_its_noise() {
    use tessera_tracer::compare::block_diff;
    use tessera_tracer::HdrImage;
    let Some(root) = course_scenes() else { return };
    let dir = root.join("2019/hw6/directLighting");
    let mut failures = Vec::new();
    let mut report = String::new();
    for name in ["diffuse_area", "glossy_area", "glossy_area_small", "glossy_area_sphere", "glossy_area_ellipsoid"] {
        let stem = format!("cornellbox_jaroslav_{name}");
        let scene = dir.join(format!("inputs/{stem}.xml"));
        let render = |seed: &str| {
            let out = out_dir(&format!("object-lights-{name}-seed{seed}"));
            tessera(&["render", scene.to_str().unwrap(), "--out", out.to_str().unwrap(), "--seed", seed]);
            HdrImage::read_exr(&out.join(format!("{stem}.exr"))).unwrap()
        };
        let (ours, other) = (render("0"), render("1"));
        let theirs = HdrImage::read_exr(&dir.join(format!("outputs/{stem}.exr"))).unwrap();
        let (d, floor) = (block_diff(&ours, &theirs, 8), block_diff(&other, &ours, 8));
        let line = format!(
            "{name}: {:.2}% from the course's (brightness {:.4}), noise floor {:.2}%",
            d.mean_rel * 100.0,
            d.ratio,
            floor.mean_rel * 100.0
        );
        report.push_str(&line);
        report.push('\n');
        if d.mean_rel > 1.25 * floor.mean_rel || (d.ratio - 1.0).abs() > 0.02 {
            failures.push(line);
        }
    }
    eprintln!("{report}");
    assert!(failures.is_empty(), "beyond the noise (limit 1.25x the floor, brightness ±2%):\n{}", failures.join("\n"));
}
