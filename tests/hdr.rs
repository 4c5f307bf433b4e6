//! HDR imaging against the course: its own EXR outputs tone-mapped with the scene's
//! settings must give its PNGs (this checks the operator independently of rendering),
//! and the directional-light reference scene must be matched.

mod support;

use std::path::Path;
use support::*;
use tessera_common::compare::{diff_ldr, read_png};
use tessera_common::scene::desc::{Gamma, TonemapDesc};
use tessera_common::tonemap::tonemap_photographic;
use tessera_common::HdrImage;

const PAIRS: &[(&str, f32, f32)] = &[
    ("2019/hw5/outputs/glass_sphere_env", 0.18, 1.0),
    ("2019/hw5/outputs/mirror_sphere_env", 0.18, 1.0),
    ("2019/hw5/outputs/sphere_env_light", 0.18, 1.0),
    ("2019/hw5/outputs/head_env_light", 0.18, 1.0),
    ("2019/hw5/outputs/sphere_point_hdr_texture", 0.01, 2.0),
];

#[test]
fn course_exrs_tone_map_to_the_course_pngs() {
    let Some(root) = course_scenes() else { return };
    let mut report = String::new();
    let mut failures = Vec::new();
    for (stem, key, burn) in PAIRS {
        let hdr = HdrImage::read_exr(&root.join(format!("{stem}.exr"))).unwrap();
        let t = TonemapDesc { key: *key, burn_percent: *burn, saturation: 1.0, gamma: Gamma::Power(2.2) };
        let ours = tonemap_photographic(&hdr, &t);
        let theirs = read_png(&root.join(format!("{stem}.png"))).unwrap();
        let exact = ours.data.chunks_exact(3).zip(theirs.data.chunks_exact(3)).filter(|(a, b)| a == b).count() as f64
            / (ours.data.len() / 3) as f64;
        let d = diff_ldr(&ours, &theirs).unwrap();
        report.push_str(&format!(
            "{stem}: {:.2}% of pixels exactly equal, max diff {}/255\n",
            exact * 100.0,
            d.max_abs
        ));
        if exact < 0.97 || d.max_abs > 1 {
            let out = repo().join("target/test-output/tonemap");
            std::fs::create_dir_all(&out).unwrap();
            let name = Path::new(stem).file_name().unwrap().to_string_lossy().into_owned();
            ours.write(&out.join(format!("{name}.png"))).unwrap();
            failures.push(format!(
                "{stem}: {:.2}% exact (≥ 97% needed), max {} (≤ 1 allowed); ours in {}",
                exact * 100.0,
                d.max_abs,
                out.display()
            ));
        }
    }
    eprintln!("{report}");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn directional_light_scene_matches_its_reference() {
    let Some(root) = course_scenes() else { return };
    let out = repo().join("target/test-output/hdr-directional");
    std::fs::create_dir_all(&out).unwrap();
    tessera(&[
        "render",
        root.join("2019/hw5/inputs/cube_directional.xml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let ours = read_png(&out.join("cube_directional.png")).unwrap();
    let theirs = read_png(&root.join("2019/hw5/outputs/cube_directional.png")).unwrap();
    let d = diff_ldr(&ours, &theirs).unwrap();
    eprintln!("cube_directional: {d}");
    assert!(d.mean_abs <= 1.5 && d.within_8 >= 0.99, "{d}");
}
