//! The farm's command line as a user meets it: `submit --wait` riding out a server
//! restart, `submit` of a folder or an archive, tables for jobs and workers, `fetch` of
//! an unfinished job, `cancel` of an ended one, URLs typed loosely, network errors in
//! words, and `tonemap` refusing an extension it does not write.

mod support;

use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};
use support::*;

fn run(args: &[&str]) -> Output {
    Command::new(bin("tessera")).args(args).output().expect("run tessera")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn submit_wait_rides_out_a_server_restart() {
    let tmp = tempfile::tempdir().unwrap();
    // Four times the samples of `slow_scene`: the worker hands results in by the batch
    // (up to 3 s apart), and the restart must come with most of the job still to do.
    let scene = slow_scene(&tmp.path().join("scene"));
    let xml =
        std::fs::read_to_string(&scene).unwrap().replace("<NumSamples>96</NumSamples>", "<NumSamples>384</NumSamples>");
    std::fs::write(&scene, xml).unwrap();
    let data = tmp.path().join("data");
    let listen = format!("127.0.0.1:{}", free_port());
    let args = ["--tile-size", "32"];
    let mut server = Server::start_at(&data, &listen, 1, &args);
    // The URL as a user might type it: no scheme, a trailing slash.
    let loose = format!("{listen}/");
    let out = tmp.path().join("out");
    // Its stderr goes to a file, read while it runs: the restart waits for it to say it
    // is retrying.
    let said = tmp.path().join("client.err");
    let client = Command::new(bin("tessera"))
        .args(["submit", scene.to_str().unwrap(), "--server", &loose, "--wait", out.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&said).unwrap())
        .spawn()
        .unwrap();
    // Some tiles in, the server goes away for a while and comes back on the same data.
    let t0 = Instant::now();
    loop {
        let v = server.json("/api/v1/jobs");
        if v["jobs"].as_array().is_some_and(|j| j.first().is_some_and(|j| j["tiles_done"].as_u64() > Some(3))) {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no progress: {v}");
        std::thread::sleep(Duration::from_millis(50));
    }
    server.kill();
    let t0 = Instant::now();
    while !std::fs::read_to_string(&said).unwrap().contains("retrying") {
        assert!(t0.elapsed() < Duration::from_secs(60), "the client did not notice the server had gone");
        std::thread::sleep(Duration::from_millis(50));
    }
    let server = Server::start_at(&data, &listen, 1, &args);
    let done = client.wait_with_output().unwrap();
    let err = std::fs::read_to_string(&said).unwrap();
    assert!(done.status.success(), "submit --wait failed across the restart: {err}");
    let lines = stdout(&done);
    assert!(lines.lines().next().unwrap().starts_with('j'), "{lines}");
    for f in ["showcase_front.exr", "showcase_front.png", "showcase_top.exr", "showcase_top.png"] {
        assert!(out.join(f).exists(), "{f} missing: {lines}");
    }
    assert!(err.contains("retrying") && err.contains("the server is back"), "{err}");

    // Tables: the job list, one job, the workers.
    let url = server.url.clone();
    let job = lines.lines().next().unwrap().trim().to_string();
    let list = run(&["status", "--server", &url]);
    assert!(list.status.success(), "{}", stderr(&list));
    let text = stdout(&list);
    assert!(
        text.starts_with("JOB") && text.contains(&job) && text.contains("done") && text.contains("100.0%"),
        "{text}"
    );
    let one = stdout(&run(&["status", &job, "--server", &url]));
    assert!(
        one.contains("IMAGE") && one.contains("showcase_front") && one.contains("256x144") && one.contains("ready"),
        "{one}"
    );
    let json = stdout(&run(&["status", &job, "--json", "--server", &url]));
    assert_eq!(serde_json::from_str::<serde_json::Value>(&json).unwrap()["state"], "done");
    let workers = stdout(&run(&["workers", "--server", &url]));
    assert!(workers.starts_with("WORKER") && workers.lines().count() == 2, "{workers}");

    // Cancelling an ended job says so and fails.
    let c = run(&["cancel", &job, "--server", &url]);
    assert!(!c.status.success());
    assert!(stderr(&c).contains("cannot be cancelled") && stderr(&c).contains("done"), "{}", stderr(&c));
}

#[test]
fn fetch_of_an_unfinished_job_says_how_far_it_is() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = slow_scene(&tmp.path().join("scene"));
    // No workers: the job stays queued.
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let s = run(&["submit", scene.to_str().unwrap(), "--server", &server.url]);
    assert!(s.status.success(), "{}", stderr(&s));
    let job = stdout(&s).trim().to_string();
    // An empty TESSERA_CA_FILE (or any empty TESSERA_ variable) counts as unset.
    let f = Command::new(bin("tessera"))
        .args(["fetch", &job, "--server", &server.url, "--out", tmp.path().join("o").to_str().unwrap()])
        .env("TESSERA_CA_FILE", "")
        .output()
        .unwrap();
    assert!(!f.status.success());
    assert!(stderr(&f).contains("not finished: 0.0% done (queued)") && stderr(&f).contains("--wait"), "{}", stderr(&f));
    // A long id is named briefly, by the server's words and by the URL the CLI prints.
    let long = "j".repeat(5000);
    let f = run(&["status", &long, "--server", &server.url]);
    assert!(!f.status.success() && stderr(&f).len() < 1000 && stderr(&f).contains("bytes)"), "{}", stderr(&f));
    let d = run(&["delete", &job, "--server", &server.url]);
    assert!(d.status.success());
    assert!(stdout(&d).contains("cancelled it") && stdout(&d).contains("deleted"), "{}", stdout(&d));
}

#[test]
fn network_errors_name_the_url_and_say_what_happened() {
    let tmp = tempfile::tempdir().unwrap();
    // Nothing listening.
    let free = format!("127.0.0.1:{}", free_port());
    let o = run(&["status", "--server", &free]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains(&format!("http://{free}/api/v1/jobs")) && e.contains("connection refused"), "{e}");
    // A URL that cannot name a server is refused before any call (https:// and a path
    // prefix reach one through a TLS proxy: tests/tls_proxy.rs).
    let o = run(&["status", "--server", "https://127.0.0.1:9/api/v1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("without /api/v1"), "{}", stderr(&o));
    // An upload over the server's limit names the flag.
    let server = Server::start(&tmp.path().join("data"), 0, &["--max-upload-mb", "1"]);
    let dir = tmp.path().join("big");
    std::fs::create_dir_all(&dir).unwrap();
    let xml = std::fs::read_to_string(repo().join("scenes/demo/showcase.xml")).unwrap();
    std::fs::write(dir.join("big.xml"), xml).unwrap();
    std::fs::create_dir_all(dir.join("ply")).unwrap();
    std::fs::copy(repo().join("scenes/demo/ply/box.ply"), dir.join("ply/box.ply")).unwrap();
    std::fs::write(dir.join("ply/icosahedron.ply"), vec![b' '; 3 << 20]).unwrap();
    let o = run(&["submit", dir.join("big.xml").to_str().unwrap(), "--server", &server.url]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--max-upload-mb"), "{}", stderr(&o));
    // tonemap writes what the extension says or refuses.
    let o = run(&["tonemap", "in.exr", "--key", "0.18", "--out", tmp.path().join("x.exr").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains(".png or .ppm"), "{}", stderr(&o));
}

/// Copies `names` (files or folders) from scenes/demo into `dir`.
fn demo_copy(dir: &std::path::Path, names: &[&str]) {
    std::fs::create_dir_all(dir).unwrap();
    for n in names {
        let status = Command::new("cp").arg("-r").arg(repo().join("scenes/demo").join(n)).arg(dir).status().unwrap();
        assert!(status.success(), "cp {n}");
    }
}

/// `submit` takes a folder holding one scene, or an archive of a scene and its files
/// (unpacked by the server); a folder of several scenes lists them, and so does the
/// server for an archive of several, until one is named; a scene whose files are
/// missing names every one of them, not the first alone.
#[test]
fn submit_takes_a_folder_or_an_archive_and_names_every_missing_file() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let submit = |what: &std::path::Path, extra: &[&str]| {
        run(&[&["submit", what.to_str().unwrap(), "--server", &server.url], extra].concat())
    };
    let o = submit(&repo().join("scenes/demo"), &[]);
    assert!(!o.status.success());
    for part in ["several scenes; submit the path of one", "showcase.xml", "textures.xml"] {
        assert!(stderr(&o).contains(part), "{part}: {}", stderr(&o));
    }

    let one = tmp.path().join("one");
    demo_copy(&one, &["textures.xml", "textures"]);
    let o = submit(&one, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let job = stdout(&o).lines().next().unwrap().to_string();
    assert_eq!(server.json(&format!("/api/v1/jobs/{job}"))["images"][0]["name"], "textures");

    // An archive of that folder, and one of every demo scene.
    let archive = tmp.path().join("one.tar.gz");
    let status = Command::new("tar").arg("-czf").arg(&archive).arg("-C").arg(&one).arg(".").status().unwrap();
    assert!(status.success());
    let o = submit(&archive, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let all = tmp.path().join("all.zip");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&all).unwrap());
    for name in ["showcase.xml", "textures.xml"] {
        zip.start_file(name, zip::write::SimpleFileOptions::default()).unwrap();
        std::io::Write::write_all(&mut zip, &std::fs::read(repo().join("scenes/demo").join(name)).unwrap()).unwrap();
    }
    for entry in std::fs::read_dir(repo().join("scenes/demo/textures")).unwrap() {
        let p = entry.unwrap().path();
        let name = format!("textures/{}", p.file_name().unwrap().to_string_lossy());
        zip.start_file(name, zip::write::SimpleFileOptions::default()).unwrap();
        std::io::Write::write_all(&mut zip, &std::fs::read(&p).unwrap()).unwrap();
    }
    zip.finish().unwrap();
    let o = submit(&all, &[]);
    assert!(!o.status.success());
    for part in ["several .xml", "--scene-in-archive", "showcase.xml, textures.xml"] {
        assert!(stderr(&o).contains(part), "{part}: {}", stderr(&o));
    }
    let o = submit(&all, &["--scene-in-archive", "textures.xml"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = submit(&one.join("textures.xml"), &["--scene-in-archive", "textures.xml"]);
    assert!(stderr(&o).contains("is none"), "{}", stderr(&o));

    // Every missing file is named.
    let bare = tmp.path().join("bare");
    demo_copy(&bare, &["textures.xml"]);
    let o = submit(&bare.join("textures.xml"), &[]);
    assert!(!o.status.success());
    let named = stderr(&o).lines().filter(|l| l.contains("textures.xml:") && l.contains("names")).count();
    assert!(named >= 2, "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("{named} of the files the scene names cannot be read")), "{}", stderr(&o));
}

/// `compare` holds an image to limits and exits 1 past them; it compares an EXR with a
/// PNG through the scene's tone map (the PNG `tessera render` wrote from that EXR is
/// equal to it); `tonemap` takes a scene's only camera without `--camera` and a key of
/// 0.18 without `--key`.
#[test]
fn compare_holds_limits_and_tonemap_needs_no_camera_for_one() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join("scenes/demo/textures.xml");
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    render_quick(&scene, &a);
    // Another image of the same size: one sample where the first had four.
    tessera(&["render", scene.to_str().unwrap(), "--out", b.to_str().unwrap(), "--scale", "0.25", "--samples", "1"]);
    let (exr, png, other) = (a.join("textures.exr"), a.join("textures.png"), b.join("textures.png"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let o = run(&["compare", &s(&png), &s(&png), "--max-mean-abs", "0", "--min-within-8", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["compare", &s(&other), &s(&png), "--max-mean-abs", "0.01"]);
    assert_eq!(o.status.code(), Some(1), "{}{}", stdout(&o), stderr(&o));
    assert!(stderr(&o).contains("is over --max-mean-abs 0.01"), "{}", stderr(&o));
    let o = run(&["compare", &s(&exr), &s(&exr), "--max-rel-mse", "0"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // A comparison that cannot be made exits 2, not 1: a limit that cannot judge, a
    // metric of the other kind, images of two sizes.
    let o = run(&["compare", &s(&exr), &s(&exr), "--max-mean-abs", "1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("take --max-rel-mse"), "{}", stderr(&o));
    for (flag, value) in [("--max-mean-abs", "NaN"), ("--min-within-8", "1.5"), ("--max-rel-mse", "-1")] {
        let o = run(&["compare", &s(&png), &s(&png), flag, value]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {}", stderr(&o));
    }
    let small = tmp.path().join("small");
    tessera(&["render", scene.to_str().unwrap(), "--out", small.to_str().unwrap(), "--scale", "0.1", "--samples", "1"]);
    let o = run(&["compare", &s(&small.join("textures.png")), &s(&png)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // Two HDR images draw their difference too.
    let d = tmp.path().join("d.png");
    assert!(run(&["compare", &s(&exr), &s(&exr), "--diff", &s(&d)]).status.success());
    assert!(d.exists(), "no difference image for two EXRs");
    // Render overrides are held to the farm's bounds.
    let o = run(&["render", &s(&scene), "--out", &s(&small), "--samples", "0"]);
    assert!(stderr(&o).contains("--samples must be from 1"), "{}", stderr(&o));
    // The EXR tone-mapped as its scene says is the PNG written beside it.
    let o = run(&["compare", &s(&exr), &s(&png), "--scene", &s(&scene), "--max-mean-abs", "0"]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("mean abs diff 0.000/255"), "{}", stdout(&o));
    // A scene of several cameras needs one named.
    let o = run(&["compare", &s(&exr), &s(&png), "--scene", &s(&repo().join("scenes/demo/showcase.xml"))]);
    assert!(stderr(&o).contains("name one with --camera"), "{}", stderr(&o));
    // tonemap: the only camera's settings, or the default key.
    let out = tmp.path().join("t.png");
    let o = run(&["tonemap", &s(&exr), "--out", &s(&out), "--scene", &s(&scene)]);
    let has_tonemap = std::fs::read_to_string(&scene).unwrap().contains("<Tonemap>");
    assert_eq!(o.status.success(), has_tonemap, "{}", stderr(&o));
    let o = run(&["tonemap", &s(&exr), "--out", &s(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.exists());
}
