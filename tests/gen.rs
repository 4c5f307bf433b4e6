//! `tessera gen` and `tessera export`: generated scenes load and render with the counts
//! they promise, instancing stores one mesh, and the export expands every instance into
//! world-space triangles (with one ray per pixel when asked).

mod support;

use std::process::Command;

fn json(out: &str) -> serde_json::Value {
    serde_json::from_str(out.lines().rfind(|l| l.starts_with('{')).expect("a JSON line")).unwrap()
}

#[test]
fn generated_scenes_render_and_export() {
    let dir = support::out_dir("gen");
    let d = dir.to_str().unwrap();
    let made = support::tessera(&["gen", "sphere", "--triangles", "5000", "--out", d, "--resolution", "32"]);
    let sphere = made.split(':').next().unwrap().trim().to_string();
    let r = json(&support::tessera(&["render", &sphere, "--out", d, "--json"]));
    let tris = r["triangles"].as_u64().unwrap();
    assert!((4500..=5500).contains(&tris), "{r}");
    assert!(r["rays"].as_u64().unwrap() >= 32 * 32);

    let made = support::tessera(&[
        "gen",
        "forest",
        "--instances",
        "50",
        "--triangles",
        "300",
        "--out",
        d,
        "--resolution",
        "32",
    ]);
    let forest = made.split(':').next().unwrap().trim().to_string();
    let r = json(&support::tessera(&["render", &forest, "--out", d, "--json"]));
    // The ground (flattened) and one tree, stored once; 50 placements of the tree.
    let stored = r["triangles"].as_u64().unwrap();
    assert_eq!(r["instances"].as_u64().unwrap(), 51, "{r}");
    assert_eq!(r["instanced_triangles"].as_u64().unwrap(), 2 + 50 * (stored - 2), "{r}");

    let ply = dir.join("forest.ply");
    let rays = dir.join("forest.rays");
    support::tessera(&["export", &forest, "--ply", ply.to_str().unwrap(), "--rays", rays.to_str().unwrap()]);
    let mesh = tessera_tracer::scene::ply::read_ply(&ply).unwrap();
    assert_eq!(mesh.triangles.len() as u64, 2 + 50 * (stored - 2));
    assert_eq!(std::fs::metadata(&rays).unwrap().len(), 32 * 32 * 6 * 4);
    // The exported triangles are where the scene puts them: inside its bounds, above
    // the ground at y = 0 and below the tallest tree.
    assert!(mesh.positions.iter().all(|p| p.y >= -1e-3 && p.y < 10.0), "a vertex outside the forest");
}

#[test]
fn gen_rejects_sizes_it_cannot_make() {
    let o = Command::new(support::bin("tessera"))
        .args(["gen", "forest", "--instances", "0", "--out", "/tmp/never"])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--instances must be at least 1"));
}
