//! HDR imaging against the course: its own EXR outputs tone-mapped with the scene's
//! settings must give its PNGs (this checks the operator independently of rendering),
//! and the directional-light reference scene must be matched.

mod support;

use std::path::Path;
use support::*;
use tessera_tracer::compare::{diff_ldr, read_png};
use tessera_tracer::image::LdrImage;
use tessera_tracer::scene::desc::{Gamma, TonemapDesc};
use tessera_tracer::tonemap::tonemap_photographic;
use tessera_tracer::HdrImage;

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

/// Renders `2019/hw5/inputs/NAME.xml` at full size into target/test-output/OUT and reads
/// it with the course's `2019/hw5/outputs/NAME.png`.
fn render_with_reference(root: &Path, name: &str, out: &str) -> (LdrImage, LdrImage) {
    let out = out_dir(out);
    let scene = root.join(format!("2019/hw5/inputs/{name}.xml"));
    tessera(&["render", scene.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let ours = read_png(&out.join(format!("{name}.png"))).unwrap();
    let theirs = read_png(&root.join(format!("2019/hw5/outputs/{name}.png"))).unwrap();
    (ours, theirs)
}

#[test]
fn directional_light_scene_matches_its_reference() {
    let Some(root) = course_scenes() else { return };
    let (ours, theirs) = render_with_reference(&root, "cube_directional", "hdr-directional");
    let d = diff_ldr(&ours, &theirs).unwrap();
    eprintln!("cube_directional: {d}");
    assert!(d.mean_abs <= 1.5 && d.within_8 >= 0.99, "{d}");
}

/// The shared copy of the spot-light scene lost its dragon: only the floor is in the file.
/// The floor is compared where the dragon and its shadow are not (below row 520, and
/// left of column 140), which takes in the spot's falloff band on both sides: there the
/// factor is s⁴ of a cosine difference 0.0014 wide, and measuring it from the shadow
/// ray's lifted origin had made the band 7–14% too bright.
#[test]
fn spot_light_floor_matches_its_reference() {
    let Some(root) = course_scenes() else { return };
    let (ours, theirs) = render_with_reference(&root, "dragon_spot_light_msaa", "hdr-spot");
    let (mut sum, mut n, mut within_4) = (0u64, 0u64, 0u64);
    for y in 0..ours.height as usize {
        for x in 0..ours.width as usize {
            if y < 520 && x >= 140 {
                continue;
            }
            let i = (y * ours.width as usize + x) * 3;
            let d = (0..3).map(|c| ours.data[i + c].abs_diff(theirs.data[i + c])).collect::<Vec<_>>();
            sum += d.iter().map(|&v| v as u64).sum::<u64>();
            within_4 += (d.iter().all(|&v| v <= 4)) as u64;
            n += 1;
        }
    }
    let (mad, share) = (sum as f64 / (3 * n) as f64, within_4 as f64 / n as f64);
    eprintln!(
        "dragon_spot_light_msaa, the floor away from the dragon: mean abs diff {mad:.3}/255, {:.2}% within 4/255",
        share * 100.0
    );
    assert!(mad <= 0.2 && share >= 0.999, "mean abs diff {mad:.3}/255, {:.2}% within 4/255", share * 100.0);
}

fn cc0() -> Option<std::path::PathBuf> {
    course_scenes().map(|r| r.join("2019/hw5/inputs/cc0"))
}

fn mean_abs_over_mean(a: &HdrImage, b: &HdrImage) -> f64 {
    let d: f64 = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs() as f64).sum();
    let m: f64 = b.data.iter().map(|&y| y as f64).sum();
    d / m
}

#[test]
fn one_environment_through_both_mappings_agrees() {
    let Some(dir) = cc0() else { return };
    let out = out_dir("env-mappings");
    for f in ["empty_environment_latlong", "empty_environment_probe"] {
        tessera(&["render", dir.join(format!("{f}.xml")).to_str().unwrap(), "--out", out.to_str().unwrap()]);
    }
    let a = HdrImage::read_exr(&out.join("empty_environment_latlong.exr")).unwrap();
    let b = HdrImage::read_exr(&out.join("empty_environment_probe.exr")).unwrap();
    let r = mean_abs_over_mean(&b, &a);
    eprintln!("latlong vs probe: mean abs diff = {:.2}% of the mean radiance", r * 100.0);
    assert!(r <= 0.05, "latlong and probe differ by {:.2}% of the mean radiance (limit 5%)", r * 100.0);
}

#[test]
fn dwab_exr_reads_and_matches_its_lossless_twin() {
    let Some(root) = course_scenes() else { return };
    let env = root.join("../../envmaps");
    let lossy = HdrImage::read_exr(&env.join("studio_dwab.exr")).unwrap();
    let zip = HdrImage::read_exr(&env.join("studio_latlong.exr")).unwrap();
    assert_eq!((lossy.width, lossy.height), (zip.width, zip.height));
    let r = mean_abs_over_mean(&lossy, &zip);
    eprintln!("DWAB vs ZIP: mean abs diff {:.3}% of the mean", r * 100.0);
    assert!(r < 0.02, "DWAB decode differs by {:.3}% of the mean", r * 100.0);
}

#[test]
fn every_cc0_scene_renders_without_nan() {
    let Some(dir) = cc0() else { return };
    let out = out_dir("env-cc0");
    let mut names = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "xml") {
            names.push(p);
        }
    }
    names.sort();
    for p in names {
        let text = std::fs::read_to_string(&p).unwrap();
        if text.contains("<TextureMap") || text.contains("<Texture>") {
            continue; // textures come with the distribution-and-textures issue
        }
        render_quick(&p, &out);
    }
    let checked = assert_exrs_finite(&out).len();
    assert!(checked >= 4, "only {checked} images rendered");
}

#[test]
fn all_three_env_samplers_converge_to_the_same_image() {
    let Some(dir) = cc0() else { return };
    let out = out_dir("env-samplers");
    let xml = std::fs::read_to_string(dir.join("sphere_env_light.xml")).unwrap();
    let mut imgs = Vec::new();
    for sampler in ["uniform", "cosine", "importance"] {
        let s = xml
            .replace(
                "<SphericalDirectionalLight id=\"1\">",
                &format!("<SphericalDirectionalLight id=\"1\" sampler=\"{sampler}\">"),
            )
            .replace("textures/", &format!("{}/textures/", dir.display()))
            .replace("<NumSamples>100</NumSamples>", "<NumSamples>256</NumSamples>")
            .replace("sphere_env_light_cc0.exr", &format!("{sampler}.exr"));
        let p = out.join(format!("{sampler}.xml"));
        std::fs::write(&p, s).unwrap();
        tessera(&["render", p.to_str().unwrap(), "--out", out.to_str().unwrap(), "--scale", "0.15"]);
        imgs.push(HdrImage::read_exr(&out.join(format!("{sampler}.exr"))).unwrap());
    }
    let uniform = tessera_tracer::compare::relative_mse(&imgs[0], &imgs[2]);
    let cosine = tessera_tracer::compare::relative_mse(&imgs[1], &imgs[2]);
    eprintln!("relative MSE against importance at 256 spp: uniform {uniform:.2e}, cosine {cosine:.2e}");
    // A biased sampler (a pdf off by any constant factor) gives relative MSE above 0.1.
    assert!(uniform < 3e-3 && cosine < 1e-3, "uniform {uniform:.2e}, cosine {cosine:.2e}");
}
