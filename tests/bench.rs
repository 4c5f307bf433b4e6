//! `tessera bench`, end to end: a ladder over a small list with two variants writes its
//! CSV, Markdown, comparison, plots and difference images; errors fall as samples grow;
//! a converged reference is rendered once and reused.

mod support;

use std::process::Command;

#[test]
fn the_ladder_reports_falling_error_and_reuses_its_reference() {
    let Some(course) = support::course_scenes() else { return };
    let out = support::out_dir("bench");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let list = out.join("list.txt");
    let env = course.join("2019/hw5/inputs/cc0/sphere_env_light.xml");
    std::fs::write(&list, format!("sphere_env {} scale=0.1\n", env.display())).unwrap();
    // The third variant is another build: here the same binary, so its errors must be
    // the same.
    let other = format!("bin={},sampler=importance", support::bin("tessera").display());
    let run = || {
        let args = ["--spp", "1,4,16", "--ref-spp", "64", "--variant", "sampler=uniform", "--variant"];
        bench(&out, &list, &[&args[..], &["sampler=importance", "--variant", &other]].concat())
    };
    let first = run();
    assert!(first.contains("rendering a converged reference"), "{first}");
    let csv = std::fs::read_to_string(out.join("bench.csv")).unwrap();
    let rows: Vec<Vec<String>> = csv.lines().skip(1).map(split_csv).collect();
    assert_eq!(rows.len(), 9, "{csv}");
    for variant in ["sampler=uniform", "sampler=importance"] {
        let errors: Vec<f64> = rows.iter().filter(|r| r[1] == variant).map(|r| r[9].parse().unwrap()).collect();
        assert!(errors[0] > errors[1] && errors[1] > errors[2], "{variant}: error does not fall: {errors:?}");
        let flips: Vec<f64> = rows.iter().filter(|r| r[1] == variant).map(|r| r[15].parse().unwrap()).collect();
        assert!(flips.iter().all(|f| (0.0..1.0).contains(f)) && flips[0] > flips[2], "{variant}: FLIP {flips:?}");
    }
    let errors_of = |v: &str| rows.iter().filter(|r| r[1] == v).map(|r| r[9].clone()).collect::<Vec<_>>();
    let other = rows.iter().map(|r| r[1].clone()).find(|v| v.starts_with("bin=")).expect("the other build's rows");
    assert_eq!(errors_of("sampler=importance"), errors_of(&other), "the same tracer under another name differs");
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(md.contains("Time to reach equal error") && md.contains("converged render, 64 spp"), "{md}");
    for f in ["plots/sphere_env.png", "diffs/sphere_env-sampler_uniform.png", "diffs/sphere_env-sampler_importance.png"]
    {
        let img = image::open(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(img.width() > 0, "{f}");
    }
    let second = run();
    assert!(!second.contains("rendering a converged reference"), "the reference was not reused:\n{second}");
}

#[test]
fn bad_lists_and_settings_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("l.txt");
    std::fs::write(&list, "a demo.xml scale=zero\n").unwrap();
    let o = Command::new(support::bin("tessera")).args(["bench", list.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("l.txt:1: scale must be a number"), "{err}");
    let showcase = support::repo().join("scenes/demo/showcase.xml");
    let o = Command::new(support::bin("tessera"))
        .args(["render", showcase.to_str().unwrap(), "--set", "sampler=importance", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("the scene has no environment light"), "{err}");
}

/// `tessera bench LIST ARGS --out OUT --refs OUT/refs`, which must succeed; its output.
fn bench(out: &std::path::Path, list: &std::path::Path, args: &[&str]) -> String {
    let o = Command::new(support::bin("tessera"))
        .arg("bench")
        .arg(list)
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--refs")
        .arg(out.join("refs"))
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "tessera bench failed:\n{text}");
    text
}

/// Splits a CSV line, honouring quoted fields (the variant labels hold commas).
fn split_csv(line: &str) -> Vec<String> {
    let (mut fields, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => fields.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    fields.push(cur);
    fields
}

/// An adaptive variant renders to each target instead of each sample count, and the
/// report sets its estimates against the true error.
#[test]
fn adaptive_variants_climb_targets_and_report_their_estimates() {
    let out = support::out_dir("bench-adaptive");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let list = out.join("list.txt");
    let scene = support::repo().join("scenes/demo/path_cornell.xml");
    std::fs::write(&list, format!("box {} scale=0.5\n", scene.display())).unwrap();
    let args = ["--spp", "16,64", "--ref-spp", "1024", "--metric", "capped", "--variant", "", "--variant"];
    bench(&out, &list, &[&args[..], &["adaptive=512", "--targets", "3e-2,1e-2"]].concat());
    let csv = std::fs::read_to_string(out.join("bench.csv")).unwrap();
    let rows: Vec<Vec<String>> = csv.lines().skip(1).map(split_csv).collect();
    let adaptive: Vec<&Vec<String>> = rows.iter().filter(|r| r[1] == "adaptive=512").collect();
    assert_eq!(adaptive.len(), 2, "{csv}");
    let (est, truth): (Vec<f64>, Vec<f64>) =
        adaptive.iter().map(|r| (r[17].parse::<f64>().unwrap(), r[10].parse::<f64>().unwrap())).unzip();
    assert!(est[0] <= 3e-2 && est[1] <= 1e-2 && est[1] < est[0], "{est:?}");
    assert!(truth[1] < truth[0], "the true error does not fall: {truth:?}");
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(
        md.contains("estimated error against the true one") && md.contains("| box | adaptive=512 | 1e-2 |"),
        "{md}"
    );
}
