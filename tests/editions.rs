//! Each edition's scene forms read as they were meant (SCENES.md): shared typed scenes,
//! restated in the untyped form of the 2017–2019 files (no `Material@type`; glass as
//! `Transparency`), give the same materials and render byte for byte as the originals.

mod support;

use std::path::{Path, PathBuf};
use support::*;
use tessera_tracer::scene::load_scene;

/// Shared scenes whose typed materials are all mirrors or dielectrics, and whose untyped
/// ones neither reflect nor refract: the scenes the untyped form can say.
const TYPED_SCENES: [&str; 8] = [
    "hw1/spheres.xml",
    "hw1/mirror_spheres.xml",
    "hw1/simple_reflectance.xml",
    "hw1/cornellbox.xml",
    "hw1/scienceTree.xml",
    "2019/hw5/inputs/cc0/mirror_sphere_env.xml",
    "2019/hw5/inputs/cc0/glass_sphere_env.xml",
    "2021/two_spheres.xml",
];

/// One `<Material>` element's text in the untyped form: its `type` dropped and a
/// dielectric's AbsorptionCoefficient c said as the Transparency 1 − c.
fn untype_material(m: &str) -> String {
    let dielectric = m.contains(" type=\"dielectric\"");
    let mut out = m.replace(" type=\"mirror\"", "").replace(" type=\"dielectric\"", "");
    if dielectric {
        let (open, close) = ("<AbsorptionCoefficient>", "</AbsorptionCoefficient>");
        let transparency = match (out.find(open), out.find(close)) {
            (Some(a), Some(b)) => {
                let c = &out[a + open.len()..b];
                let t: Vec<String> =
                    c.split_whitespace().map(|x| (1.0 - x.parse::<f64>().unwrap()).to_string()).collect();
                out.replace_range(a..b + close.len(), "");
                t.join(" ")
            }
            _ => "1 1 1".to_string(),
        };
        let end = out.find("</Material>").unwrap();
        out.insert_str(end, &format!("<Transparency>{transparency}</Transparency>"));
    }
    out
}

/// `scene` restated untyped, in a folder of its own beside links to the original
/// folder's files (its meshes and images).
fn untyped_copy(scene: &Path, into: &Path) -> PathBuf {
    std::fs::create_dir_all(into).unwrap();
    for e in std::fs::read_dir(scene.parent().unwrap()).unwrap() {
        let e = e.unwrap();
        std::os::unix::fs::symlink(e.path(), into.join(e.file_name())).unwrap();
    }
    let text = std::fs::read_to_string(scene).unwrap();
    let mut untyped = String::new();
    let mut rest = text.as_str();
    while let Some(a) = rest.find("<Material ") {
        let b = a + rest[a..].find("</Material>").unwrap() + "</Material>".len();
        untyped.push_str(&rest[..a]);
        untyped.push_str(&untype_material(&rest[a..b]));
        rest = &rest[b..];
    }
    untyped.push_str(rest);
    assert!(!untyped.contains(" type=\"mirror\"") && !untyped.contains(" type=\"dielectric\""));
    assert_ne!(untyped, text, "{} has no typed material", scene.display());
    let copy = into.join(format!("untyped-{}", scene.file_name().unwrap().to_string_lossy()));
    std::fs::write(&copy, untyped).unwrap();
    copy
}

#[test]
fn untyped_mirrors_and_glass_render_as_typed_ones() {
    let Some(root) = course_scenes() else { return };
    let tmp = tempfile::tempdir().unwrap();
    for (k, name) in TYPED_SCENES.iter().enumerate() {
        let scene = root.join(name);
        let copy = untyped_copy(&scene, &tmp.path().join(format!("scene{k}")));
        let (typed, untyped) = (load_scene(&scene).unwrap(), load_scene(&copy).unwrap());
        assert_eq!(typed.materials, untyped.materials, "{name}: the restated materials differ");
        assert!(
            untyped.materials.iter().any(|m| m.kind != tessera_tracer::scene::desc::MaterialKind::Plain),
            "{name}: nothing reflects"
        );

        let (typed_out, untyped_out) = (tmp.path().join(format!("typed{k}")), tmp.path().join(format!("untyped{k}")));
        render_quick(&scene, &typed_out);
        render_quick(&copy, &untyped_out);
        let exrs = assert_exrs_finite(&typed_out);
        assert!(!exrs.is_empty(), "{name} rendered nothing");
        for exr in exrs {
            let other = untyped_out.join(exr.file_name().unwrap());
            assert!(
                std::fs::read(&exr).unwrap() == std::fs::read(&other).unwrap(),
                "{name}: {} differs",
                other.display()
            );
        }
    }
}
