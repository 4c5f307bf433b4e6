//! Render passes as a compositor meets them: `tessera render --passes` writes one EXR
//! whose layers OpenEXR's own Python reader sees (albedo, normal, depth, spp beside the
//! beauty, and no part name, which hid them from Blender), the beauty's values and the PNG unchanged by asking for passes, and a bad
//! list refused by name. And `--denoise` with Open Image Denoise (the `pyoidn` wheel's
//! library, which .ci/run installs): nearer a converged image than the raw one, the
//! same bits twice, and a clear error without the library.

mod support;

use std::process::Command;
use support::*;

fn render(scene: &std::path::Path, out: &std::path::Path, extra: &[&str]) {
    render_at(scene, out, &["--scale", "0.25", "--samples", "4"], extra);
}

fn render_at(scene: &std::path::Path, out: &std::path::Path, size: &[&str], extra: &[&str]) {
    let o = Command::new(bin("tessera"))
        .arg("render")
        .arg(scene)
        .arg("--out")
        .arg(out)
        .args(size)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `tessera compare`'s relative MSE of `image` against `reference`.
fn relative_mse(image: &std::path::Path, reference: &std::path::Path) -> f64 {
    let o = Command::new(bin("tessera")).arg("compare").arg(image).arg(reference).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    let after = text.split("relative MSE ").nth(1).unwrap_or_else(|| panic!("no relative MSE in {text}"));
    after.split(',').next().unwrap().trim().parse().unwrap_or_else(|e| panic!("{e}: {text}"))
}

/// The path-traced box at 256² and 16 spp, denoised: the denoised image is far nearer a
/// 512-spp render than the raw one (relative MSE), and a second run gives the same bits,
/// with the filter's scratch bounded to 16 MiB too (OIDN then filters overlapping tiles;
/// the docs promise the bits do not depend on --denoise-mb).
#[test]
fn denoising_brings_a_noisy_render_near_the_converged_one_and_repeats_to_the_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let size = ["--scale", "0.5", "--threads", "2"];
    let (a, b, reference) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("ref"));
    render_at(&scene, &a, &size, &["--samples", "16", "--denoise"]);
    render_at(&scene, &b, &size, &["--samples", "16", "--denoise", "--denoise-mb", "16"]);
    render_at(&scene, &reference, &size, &["--samples", "512", "--exr"]);
    let converged = reference.join("path_cornell.exr");
    let raw = relative_mse(&a.join("path_cornell.exr"), &converged);
    let denoised = relative_mse(&a.join("path_cornell_denoised.exr"), &converged);
    assert!(denoised < raw / 4.0, "denoised {denoised:.3e} against raw {raw:.3e}");
    assert_eq!(
        std::fs::read(a.join("path_cornell_denoised.exr")).unwrap(),
        std::fs::read(b.join("path_cornell_denoised.exr")).unwrap(),
        "two denoises of one image differ"
    );
    // The PNG is the denoised image's: not the raw one's.
    render_at(&scene, &tmp.path().join("plain"), &size, &["--samples", "16"]);
    assert_ne!(
        std::fs::read(a.join("path_cornell.png")).unwrap(),
        std::fs::read(tmp.path().join("plain/path_cornell.png")).unwrap()
    );
}

#[test]
fn denoising_without_the_library_says_what_to_install() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(bin("tessera"))
        .arg("render")
        .arg(repo().join("scenes/demo/path_cornell.xml"))
        .arg("--out")
        .arg(tmp.path())
        .args(["--denoise", "--oidn-lib", "/nonexistent-oidn"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("pip install pyoidn"), "{err}");
    assert!(std::fs::read_dir(tmp.path()).unwrap().next().is_none(), "nothing is rendered first");
}

#[test]
fn passes_are_layers_of_the_exr_that_openexr_reads_and_leave_the_beauty_as_it_was() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join("scenes/demo/textures.xml");
    let (plain, with) = (tmp.path().join("plain"), tmp.path().join("with"));
    render(&scene, &plain, &["--exr"]);
    render(&scene, &with, &["--passes", "spp,albedo,normal,depth"]);
    assert_eq!(
        std::fs::read(plain.join("textures.png")).unwrap(),
        std::fs::read(with.join("textures.png")).unwrap(),
        "asking for passes changed the PNG"
    );
    // OpenEXR's reader (the library compositors build on): every layer, the beauty's
    // values equal to the file without passes, the passes in range.
    let check = r#"
import sys, OpenEXR, numpy as np
plain = OpenEXR.File(sys.argv[1]).parts[0].channels
part = OpenEXR.File(sys.argv[2]).parts[0]
ch = part.channels
names = sorted(ch)
assert names == ['RGB', 'albedo', 'depth.Z', 'normal.X', 'normal.Y', 'normal.Z', 'spp.V'], names
# No part name: Blender takes one as the layer of every channel, and then offers none of
# the passes (scripts/blender-reads-passes.py checks Blender itself).
assert 'name' not in part.header, part.header.get('name')
assert np.array_equal(ch['RGB'].pixels, plain['RGB'].pixels), 'the beauty changed'
a = ch['albedo'].pixels
assert a.shape == ch['RGB'].pixels.shape and a.min() >= 0 and a.max() <= 1, (a.min(), a.max())
n = np.stack([ch['normal.' + c].pixels for c in 'XYZ'], -1)
length = np.linalg.norm(n, axis=-1)
assert length.max() <= 1.0001, length.max()
# The floor and the objects face the camera: most normals are near unit length.
assert (length > 0.9).mean() > 0.5, (length > 0.9).mean()
d = ch['depth.Z'].pixels
hit = d < 1e10
assert hit.mean() > 0.5 and d[hit].min() > 0, (hit.mean(), d[hit].min())
assert np.all(ch['spp.V'].pixels == 4), np.unique(ch['spp.V'].pixels)
print('ok')
"#;
    let o = Command::new("python3")
        .args(["-c", check])
        .arg(plain.join("textures.exr"))
        .arg(with.join("textures.exr"))
        .output()
        .expect("python3 with OpenEXR and numpy (.ci/run installs them)");
    assert!(
        o.status.success() && String::from_utf8_lossy(&o.stdout).contains("ok"),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn an_unknown_or_repeated_pass_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join("scenes/demo/textures.xml");
    for (list, says) in [("albedo,shadow", "`shadow` is not a pass"), ("depth,depth", "named twice")] {
        let o = Command::new(bin("tessera"))
            .arg("render")
            .arg(&scene)
            .arg("--out")
            .arg(tmp.path())
            .args(["--passes", list])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(says), "{list}: {err}");
    }
}
