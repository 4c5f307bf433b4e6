//! End to end through the farm: submit over REST, poll, download, and compare with
//! `tessera render` bit for bit; workers killed mid-tile and a server restarted mid-job
//! lose nothing; bad uploads get the right status and a clear message.

mod support;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use support::*;
use ureq::unversioned::multipart::{Form, Part};

const SHOWCASE: &str = "scenes/demo/showcase.xml";
const IMAGES: [&str; 2] = ["showcase_front", "showcase_top"];

fn direct_render(scene: &Path, out: &Path) {
    tessera(&["render", scene.to_str().unwrap(), "--out", out.to_str().unwrap(), "--exr"]);
}

fn assert_same_files(a: &Path, b: &Path, names: &[&str]) {
    for n in names {
        for ext in ["exr", "png"] {
            let fa = std::fs::read(a.join(format!("{n}.{ext}"))).unwrap();
            let fb = std::fs::read(b.join(format!("{n}.{ext}"))).unwrap();
            assert!(fa == fb, "{n}.{ext} differs between {} and {}", a.display(), b.display());
        }
    }
}

fn submit(server: &Server, scene: &Path, tile_size: Option<u32>) -> String {
    let mut args = vec!["submit".to_string(), scene.display().to_string(), "--server".into(), server.url.clone()];
    if let Some(t) = tile_size {
        args.extend(["--tile-size".into(), t.to_string()]);
    }
    let out = server.tessera(&args.iter().map(String::as_str).collect::<Vec<_>>());
    out.lines().next().unwrap().trim().to_string()
}

fn fetch(server: &Server, job: &str, out: &Path) {
    server.tessera(&["fetch", job, "--out", out.to_str().unwrap(), "--server", &server.url]);
}

#[test]
fn farm_output_is_bit_identical_to_direct_render() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join(SHOWCASE);
    let direct = tmp.path().join("direct");
    direct_render(&scene, &direct);

    // One local worker, the server's own tile size, through `tessera submit --wait`.
    {
        let server = Server::start(&tmp.path().join("data1"), 1, &[]);
        let out = tmp.path().join("farm1");
        tessera(&["submit", scene.to_str().unwrap(), "--server", &server.url, "--wait", out.to_str().unwrap()]);
        assert_same_files(&direct, &out, &IMAGES);
    }
    // Three workers and two tile sizes that do not divide the images.
    let server = Server::start(&tmp.path().join("data3"), 3, &[]);
    for tile in [16, 40] {
        let job = submit(&server, &scene, Some(tile));
        server.wait_state(&job, "done", Duration::from_secs(120));
        let out = tmp.path().join(format!("farm3-{tile}"));
        fetch(&server, &job, &out);
        assert_same_files(&direct, &out, &IMAGES);
    }
}

/// Textures (image maps with their images uploaded beside the scene, Perlin and
/// checkerboard maps, a normal map and bump maps) come out of the farm as they come out
/// of `tessera render`.
#[test]
fn textured_scene_through_the_farm_is_bit_identical() {
    farm_matches_direct("scenes/demo/textures.xml", "textures");
}

/// A path-traced scene (HW6: object lights, BRDFs, glass) comes out of the farm as it
/// comes out of `tessera render`: each path depends only on its pixel and sample.
#[test]
fn path_traced_scene_through_the_farm_is_bit_identical() {
    farm_matches_direct("scenes/demo/path_cornell.xml", "path_cornell");
}

/// `scene` (relative to the repository) rendered by two workers in 24-pixel tiles gives
/// the images `tessera render` gives, byte for byte.
fn farm_matches_direct(scene: &str, image: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join(scene);
    let direct = tmp.path().join("direct");
    direct_render(&scene, &direct);
    let server = Server::start(&tmp.path().join("data"), 2, &[]);
    let job = submit(&server, &scene, Some(24));
    server.wait_state(&job, "done", Duration::from_secs(120));
    let out = tmp.path().join("farm");
    fetch(&server, &job, &out);
    assert_same_files(&direct, &out, &[image]);
}

/// A scene whose ImageNames ask for a .ppm and a .hdr gets them from the farm too, the
/// bytes `tessera render` writes, beside the EXR and PNG every image is served as; and
/// `tessera fetch` brings them.
/// A quick look on the farm: `submit --samples --scale` renders what `tessera render
/// --samples --scale` does, to the bit, and the job records both; a worker of the
/// protocol before the scale is refused at registration, so none renders the scene's
/// own size into a scaled job's tiles.
#[test]
fn the_farm_renders_samples_and_scale_overrides_as_tessera_render_does() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join(SHOWCASE);
    let direct = tmp.path().join("direct");
    let s = scene.to_str().unwrap();
    tessera(&["render", s, "--out", direct.to_str().unwrap(), "--exr", "--samples", "3", "--scale", "0.35"]);
    let server = Server::start(&tmp.path().join("data"), 1, &[]);
    let out = server.tessera(&[
        "submit",
        s,
        "--server",
        &server.url,
        "--samples",
        "3",
        "--scale",
        "0.35",
        "--tile-size",
        "32",
    ]);
    let job = out.lines().next().unwrap().trim().to_string();
    let v = server.wait_state(&job, "done", Duration::from_secs(120));
    // 640×360 and 360×360 at 0.35: 224×126 and 126×126, each at 3 samples.
    let sizes: Vec<(u64, u64, u64)> = v["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| (i["width"].as_u64().unwrap(), i["height"].as_u64().unwrap(), i["samples"].as_u64().unwrap()))
        .collect();
    assert_eq!(sizes, [(224, 126, 3), (126, 126, 3)], "{v}");
    let recorded = |i: &serde_json::Value| i["scale"].as_f64().is_some_and(|s| (s - 0.35).abs() < 1e-6);
    assert!(v["images"].as_array().unwrap().iter().all(recorded), "the scale is not recorded: {v}");
    let farm = tmp.path().join("farm");
    fetch(&server, &job, &farm);
    assert_same_files(&direct, &farm, &IMAGES);
    // Bad overrides are refused with the rule.
    for (flag, value, rule) in [("--scale", "0", "(0, 16]"), ("--scale", "17", "(0, 16]"), ("--samples", "0", "from 1")]
    {
        let o = std::process::Command::new(bin("tessera"))
            .args(["submit", s, "--server", &server.url, flag, value])
            .output()
            .unwrap();
        assert!(!o.status.success(), "{flag} {value} accepted");
        assert!(String::from_utf8_lossy(&o.stderr).contains(rule), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let o = std::process::Command::new(bin("tessera"))
        .args(["submit", s, "--server", &server.url, "--samples", "4", "--target-error", "0.01"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("takes max_samples"), "{}", String::from_utf8_lossy(&o.stderr));
    // A setting given twice is refused, not taken last-wins.
    let form = ureq::unversioned::multipart::Form::new()
        .part("scene", ureq::unversioned::multipart::Part::bytes(b"<Scene/>").file_name("s.xml"))
        .text("samples", "4")
        .text("samples", "8");
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    assert_eq!(code, 400);
    assert!(String::from_utf8_lossy(&body).contains("gives `samples` twice"), "{}", String::from_utf8_lossy(&body));
    let (code, body) = http(
        agent()
            .post(&format!("{}/api/v1/workers", server.url))
            .send_json(serde_json::json!({ "hostname": "old", "threads": 1, "protocol": 2 })),
    );
    assert_eq!(code, 409, "{}", String::from_utf8_lossy(&body));
}

/// Render passes through the farm: each rectangle's first tile carries them, the server
/// writes them as layers of the EXR, and both files equal `tessera render --passes`'s to
/// the bit. 70 samples are two sample passes, so the second pass's tiles carry none.
#[test]
fn render_passes_through_the_farm_are_bit_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join(SHOWCASE);
    let s = scene.to_str().unwrap();
    let direct = tmp.path().join("direct");
    let options = ["--samples", "70", "--scale", "0.25", "--passes", "albedo,normal,depth,spp"];
    let mut args = vec!["render", s, "--out", direct.to_str().unwrap()];
    args.extend(options);
    tessera(&args);
    let server = Server::start(&tmp.path().join("data"), 1, &[]);
    let mut args = vec!["submit", s, "--server", &server.url, "--tile-size", "16"];
    args.extend(options);
    let out = server.tessera(&args);
    let job = out.lines().next().unwrap().trim().to_string();
    server.wait_state(&job, "done", Duration::from_secs(120));
    let farm = tmp.path().join("farm");
    fetch(&server, &job, &farm);
    assert_same_files(&direct, &farm, &IMAGES);
    // The layers are there (not two files without passes that happen to agree).
    let exr = std::fs::read(farm.join("showcase_front.exr")).unwrap();
    for name in ["albedo.R", "normal.X", "depth.Z", "spp.V"] {
        assert!(exr.windows(name.len()).any(|w| w == name.as_bytes()), "no {name} channel in the farm's EXR");
    }
    // The viewer shows each pass (the job view lists them), each its own picture.
    let v = server.json(&format!("/api/v1/jobs/{job}"));
    assert_eq!(v["images"][0]["passes"], serde_json::json!(["albedo", "normal", "depth", "spp"]), "{v}");
    let view = |q: &str| server.get(&format!("/api/v1/jobs/{job}/images/showcase_front.png?exposure=0&{q}"));
    let mut seen = Vec::new();
    for source in ["raw", "albedo", "normal", "depth", "spp"] {
        let (code, png) = view(&format!("source={source}"));
        assert_eq!((code, &png[1..4]), (200, &b"PNG"[..]), "{source}: {}", String::from_utf8_lossy(&png));
        assert!(!seen.contains(&png), "the {source} view is another source's");
        seen.push(png);
    }
    let (code, body) = view("source=denoised");
    assert!(code == 400 && String::from_utf8_lossy(&body).contains("not denoised"), "{code}");
    let (code, body) = view("source=shadow");
    let text = String::from_utf8_lossy(&body);
    assert!(code == 400 && text.contains("raw, albedo, normal, depth, spp"), "{code} {text}");
}

#[test]
fn the_farm_writes_the_files_an_image_name_asks_for() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("scene");
    std::fs::create_dir_all(dir.join("ply")).unwrap();
    for f in ["icosahedron.ply", "box.ply"] {
        std::fs::copy(repo().join("scenes/demo/ply").join(f), dir.join("ply").join(f)).unwrap();
    }
    let xml = std::fs::read_to_string(repo().join(SHOWCASE))
        .unwrap()
        .replace("showcase_front.png", "showcase_front.ppm")
        .replace("showcase_top.png", "showcase_top.hdr");
    let scene = dir.join("showcase.xml");
    std::fs::write(&scene, xml).unwrap();
    let direct = tmp.path().join("direct");
    direct_render(&scene, &direct);
    let server = Server::start(&tmp.path().join("data"), 1, &[]);
    let job = submit(&server, &scene, Some(32));
    let v = server.wait_state(&job, "done", Duration::from_secs(120));
    let files: Vec<&str> = v["images"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|i| i["files"].as_array().unwrap())
        .map(|f| f.as_str().unwrap())
        .collect();
    assert_eq!(
        files,
        [
            "showcase_front.ppm",
            "showcase_front.exr",
            "showcase_front.png",
            "showcase_top.hdr",
            "showcase_top.png",
            "showcase_top.exr"
        ]
    );
    let out = tmp.path().join("farm");
    fetch(&server, &job, &out);
    for f in ["showcase_front.ppm", "showcase_front.exr", "showcase_top.hdr", "showcase_top.png", "showcase_top.exr"] {
        let (a, b) = (std::fs::read(direct.join(f)).unwrap(), std::fs::read(out.join(f)).unwrap());
        assert!(a == b, "{f} differs between the farm and `tessera render`");
    }
    let (code, _) = server.get(&format!("/api/v1/jobs/{job}/images/showcase_front.hdr"));
    assert_eq!(code, 404, "an image served as a file its name did not ask for");
    let res = agent().get(&format!("{}/api/v1/jobs/{job}/images/showcase_front.ppm", server.url)).call().unwrap();
    assert_eq!(res.headers().get("content-type").unwrap(), "image/x-portable-pixmap");
}

fn tiles_done(server: &Server, job: &str) -> u64 {
    server.json(&format!("/api/v1/jobs/{job}"))["tiles_done"].as_u64().unwrap()
}

fn wait_for_tiles(server: &Server, job: &str, n: u64) {
    let start = Instant::now();
    while tiles_done(server, job) < n {
        assert!(start.elapsed() < Duration::from_secs(60), "no progress on {job}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn killed_worker_and_restarted_server_lose_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = slow_scene(&tmp.path().join("scene"));
    let direct = tmp.path().join("direct");
    direct_render(&scene, &direct);
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let listen = format!("127.0.0.1:{}", free_port());
    // With tokens on: the workers and the client present theirs across the restart.
    const WORKERS: &str = "farm-worker-token-0123";
    let args =
        ["--lease-ms", "600", "--tile-size", "32", "--admin-token", "farm-admin-token-0123", "--worker-token", WORKERS];
    // A fixed port, so that the same worker finds the restarted server.
    let server = Server::start_at(&data, &listen, 0, &args);
    let job = submit(&server, &scene, None);
    let total = server.json(&format!("/api/v1/jobs/{job}"))["tiles_total"].as_u64().unwrap();
    assert!(total > 20, "the test needs many tiles, got {total}");

    // Two workers; kill one in the middle of its work.
    let mut w1 = start_worker_with(&server.url, &cache, None, Some(WORKERS));
    let mut w2 = start_worker_with(&server.url, &cache, None, Some(WORKERS));
    wait_for_tiles(&server, &job, 4);
    // Before completion: a preview of the tiles done so far, tone-mapped as a whole.
    let (code, png) = server.get(&format!("/api/v1/jobs/{job}/images/showcase_front.png?preview=1"));
    assert_eq!((code, &png[1..4]), (200, &b"PNG"[..]));
    let (code, exr) = server.get(&format!("/api/v1/jobs/{job}/images/showcase_front.exr?preview=1"));
    assert_eq!((code, &exr[..4]), (200, &[0x76, 0x2f, 0x31, 0x01][..]), "an EXR preview");
    let (code, _) = server.get(&format!("/api/v1/jobs/{job}/images/showcase_front.png"));
    assert_eq!(code, 409, "the final image is not there before the job is done");
    w1.kill().unwrap();
    w1.wait().unwrap();

    // Kill the server itself mid-job (no clean shutdown), start it again on the same data.
    wait_for_tiles(&server, &job, total / 3);
    let mut server = server;
    server.kill();
    let before = tiles_done_on_disk(&data);
    let server = Server::start_at(&data, &listen, 0, &args);
    let after = tiles_done(&server, &job);
    assert!(after >= before && after > 0, "finished tiles were lost: {before} before, {after} after the restart");
    // w2 re-registers with the new server and finishes the job alone.
    server.wait_state(&job, "done", Duration::from_secs(180));
    let out = tmp.path().join("farm");
    fetch(&server, &job, &out);
    assert_same_files(&direct, &out, &IMAGES);
    w2.kill().unwrap();
    let _ = w2.wait();
}

/// Tiles the killed server committed as finished.
fn tiles_done_on_disk(data: &Path) -> u64 {
    TestStore::for_data(data).tiles_done()
}

fn post_form(server: &Server, form: Form) -> (u16, serde_json::Value) {
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    (code, serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null))
}

#[test]
fn bad_uploads_get_clear_errors_and_the_server_keeps_serving() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 1, &["--max-upload-mb", "2", "--max-job-mb", "3"]);
    let demo = repo().join("scenes/demo");
    let xml = std::fs::read(demo.join("showcase.xml")).unwrap();
    let ico = std::fs::read(demo.join("ply/icosahedron.ply")).unwrap();
    let bx = std::fs::read(demo.join("ply/box.ply")).unwrap();

    // Malformed XML: 422 naming the line.
    let (code, v) = post_form(
        &server,
        Form::new().part("scene", Part::bytes(b"<Scene>\n<Cameras>\n</Scene>").file_name("bad.xml")),
    );
    assert_eq!(code, 422, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("bad.xml:3"), "{v}");

    // A missing PLY: 422 listing it.
    let (code, v) = post_form(
        &server,
        Form::new()
            .part("scene", Part::bytes(&xml).file_name("showcase.xml"))
            .part("assets", Part::bytes(&ico).file_name("ply/icosahedron.ply")),
    );
    assert_eq!(code, 422, "{v}");
    assert_eq!(v["error"]["code"], "missing_files");
    assert_eq!(v["error"]["details"]["missing"][0]["path"], "ply/box.ply", "{v}");

    // A path escaping the job: 400.
    let (code, v) = post_form(
        &server,
        Form::new()
            .part("scene", Part::bytes(&xml).file_name("showcase.xml"))
            .part("assets", Part::bytes(&bx).file_name("../../etc/box.ply")),
    );
    assert_eq!(code, 400, "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains(".."), "{v}");

    // An archive that unpacks past the job limit (a bomb small enough to upload): 413.
    let mut bomb = Vec::new();
    {
        let mut gz = flate2::write::GzEncoder::new(&mut bomb, flate2::Compression::best());
        let mut t = tar::Builder::new(&mut gz);
        let zeros = vec![0u8; 8 << 20];
        let mut h = tar::Header::new_gnu();
        h.set_size(zeros.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        t.append_data(&mut h, "zeros.bin", zeros.as_slice()).unwrap();
        t.finish().unwrap();
        drop(t);
        gz.finish().unwrap();
    }
    assert!(bomb.len() < 1 << 20);
    let (code, v) = post_form(&server, Form::new().part("bundle", Part::bytes(&bomb).file_name("bomb.tar.gz")));
    assert_eq!(code, 413, "{v}");

    // An upload over the request limit: 413. The server answers as soon as the limit is
    // passed and closes the connection; a client still sending (ureq has no
    // `Expect: 100-continue`, curl does) may see the reset before the answer, so a reset
    // counts too, provided the server goes on serving and accepted nothing.
    let big = vec![b' '; 3 << 20];
    let form = Form::new().part("scene", Part::bytes(&big).file_name("big.xml"));
    match agent().post(&format!("{}/api/v1/jobs", server.url)).send(form) {
        Ok(mut r) => {
            let body = r.body_mut().read_to_string().unwrap_or_default();
            assert_eq!(r.status().as_u16(), 413, "{body}");
            assert!(body.contains("too_large"), "{body}");
        }
        Err(e) => eprintln!("oversize upload: connection closed before the answer was read ({e})"),
    }
    assert_eq!(server.json("/api/v1/jobs")["jobs"].as_array().unwrap().len(), 0);

    // Unknown job and image: 404 with a JSON error.
    let (code, body) = server.get("/api/v1/jobs/nope");
    assert_eq!(code, 404);
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["error"]["code"], "not_found");

    // A good job as a zip bundle still renders after all of that.
    let mut zip_bytes = std::io::Cursor::new(Vec::new());
    {
        let mut z = zip::ZipWriter::new(&mut zip_bytes);
        let o = zip::write::SimpleFileOptions::default();
        for (name, data) in [("showcase.xml", &xml), ("ply/icosahedron.ply", &ico), ("ply/box.ply", &bx)] {
            z.start_file(name, o).unwrap();
            std::io::Write::write_all(&mut z, data).unwrap();
        }
        z.finish().unwrap();
    }
    let (code, v) =
        post_form(&server, Form::new().part("bundle", Part::bytes(zip_bytes.get_ref()).file_name("scene.zip")));
    assert_eq!(code, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(v["images"], serde_json::json!(IMAGES));
    server.wait_state(&id, "done", Duration::from_secs(120));
    let (code, png) = server.get(&format!("/api/v1/jobs/{id}/images/showcase_top.png"));
    assert_eq!(code, 200);
    assert_eq!(&png[1..4], b"PNG");
    let (code, _) = server.get(&format!("/api/v1/jobs/{id}/images/nothing.png"));
    assert_eq!(code, 404);
}

/// Denoised on the server once assembled, as `tessera render --denoise` denoises: the
/// raw EXR, the denoised one and the PNG made from it equal the direct render's to the bit
/// (OIDN on the CPU at the same thread count repeats itself, `tests/passes.rs`); the
/// denoised EXR is fetched beside the raw one and the time is in the event log. A server
/// told of a library that is not there does not start.
#[test]
fn denoised_on_the_farm_as_tessera_render_denoises() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let s = scene.to_str().unwrap();
    let options = ["--samples", "24", "--scale", "0.5"];
    let direct = tmp.path().join("direct");
    let mut args = vec!["render", s, "--out", direct.to_str().unwrap(), "--denoise"];
    args.extend(options);
    tessera(&args);
    let server = Server::start(&tmp.path().join("data"), 1, &[]);
    let mut args = vec!["submit", s, "--server", &server.url, "--tile-size", "16", "--denoise"];
    args.extend(options);
    let out = server.tessera(&args);
    let job = out.lines().next().unwrap().trim().to_string();
    let v = server.wait_state(&job, "done", Duration::from_secs(120));
    let files = v["images"][0]["files"].as_array().unwrap();
    assert!(files.iter().any(|f| f == "path_cornell_denoised.exr"), "{v}");
    let farm = tmp.path().join("farm");
    fetch(&server, &job, &farm);
    assert_same_files(&direct, &farm, &["path_cornell"]);
    let denoised = |dir: &Path| std::fs::read(dir.join("path_cornell_denoised.exr")).unwrap();
    assert!(denoised(&direct) == denoised(&farm), "the farm's denoised EXR differs from tessera render's");
    let events = server.json(&format!("/api/v1/jobs/{job}/events"));
    assert!(events.to_string().contains("path_cornell, denoised in "), "{events}");
    let (code, tar) = server.get(&format!("/api/v1/jobs/{job}/outputs"));
    let name = b"path_cornell_denoised.exr";
    assert!(code == 200 && tar.windows(name.len()).any(|w| w == name), "the archive lacks the denoised EXR");
    // The viewer's exposure applies to the denoised EXR unless asked for the raw one.
    let view = |q: &str| server.get(&format!("/api/v1/jobs/{job}/images/path_cornell.png?{q}"));
    let (d, raw) = (view("exposure=1&source=denoised"), view("exposure=1&source=raw"));
    assert!(d.0 == 200 && raw.0 == 200 && d.1 != raw.1, "{} {}", d.0, raw.0);
    assert_eq!(view("exposure=1").1, d.1, "the default is the denoised image");
    for q in ["source=raw", "exposure=1&source=both"] {
        assert_eq!(view(q).0, 400, "{q}");
    }
    // A camera whose image is named as another's denoised EXR: refused on the farm and by
    // `tessera render` alike, before anything renders.
    let dir = tmp.path().join("clash");
    std::fs::create_dir_all(dir.join("ply")).unwrap();
    for f in ["icosahedron.ply", "box.ply"] {
        std::fs::copy(repo().join("scenes/demo/ply").join(f), dir.join("ply").join(f)).unwrap();
    }
    let xml = std::fs::read_to_string(repo().join(SHOWCASE)).unwrap();
    std::fs::write(dir.join("s.xml"), xml.replace("showcase_top.png", "showcase_front_denoised.png")).unwrap();
    let clash = dir.join("s.xml");
    for args in [
        vec!["submit", clash.to_str().unwrap(), "--server", &server.url, "--denoise"],
        vec!["render", clash.to_str().unwrap(), "--out", dir.to_str().unwrap(), "--denoise"],
    ] {
        let o = Command::new(bin("tessera")).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("would write") && err.contains("showcase_front_denoised.exr"),
            "{err}"
        );
    }
    assert!(!dir.join("showcase_front.png").exists(), "rendered before the refusal");
    let o = Command::new(bin("tessera-server"))
        .args(["--listen", "127.0.0.1:0", "--workers", "0", "--oidn-lib", "/nonexistent-oidn", "--data"])
        .arg(tmp.path().join("data2"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--oidn-lib") && err.contains("pip install pyoidn"), "{err}");
}

/// A server killed after an image's last tile came in and before its denoise was written
/// (1024², about 1.5 s of denoising on 2 cores) assembles and denoises it again when it
/// starts: the files equal `tessera render --denoise`'s, and the log tells one denoise.
#[test]
fn a_server_killed_while_it_denoises_denoises_again_at_its_restart() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = repo().join("scenes/demo/path_cornell.xml");
    let s = scene.to_str().unwrap();
    let options = ["--samples", "1", "--scale", "2"];
    let direct = tmp.path().join("direct");
    tessera(&[&["render", s, "--out", direct.to_str().unwrap(), "--denoise"][..], &options].concat());
    let data = tmp.path().join("data");
    let mut server = Server::start(&data, 1, &[]);
    let out = server.tessera(&[&["submit", s, "--server", &server.url, "--denoise"][..], &options].concat());
    let job = out.lines().next().unwrap().trim().to_string();
    let start = std::time::Instant::now();
    loop {
        let v = server.json(&format!("/api/v1/jobs/{job}"));
        let image = &v["images"][0];
        assert!(image["done"] == false, "the image was written before its last tile was seen in: {v}");
        if v["tiles_done"] == v["tiles_total"] {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "the tiles never all came in: {v}");
        std::thread::sleep(Duration::from_millis(5));
    }
    server.kill();
    let server = Server::start(&data, 0, &[]);
    let v = server.wait_state(&job, "done", Duration::from_secs(120));
    assert!(v["images"][0]["files"].as_array().unwrap().iter().any(|f| f == "path_cornell_denoised.exr"), "{v}");
    let farm = tmp.path().join("farm");
    fetch(&server, &job, &farm);
    assert_same_files(&direct, &farm, &["path_cornell"]);
    let denoised = |dir: &Path| std::fs::read(dir.join("path_cornell_denoised.exr")).unwrap();
    assert!(denoised(&direct) == denoised(&farm), "the denoise after the restart differs from tessera render's");
    let events = server.json(&format!("/api/v1/jobs/{job}/events")).to_string();
    assert_eq!(events.matches("denoised in ").count(), 1, "{events}");
}

#[test]
fn cancel_stops_handing_out_tiles() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = slow_scene(&tmp.path().join("scene"));
    let server = Server::start(&tmp.path().join("data"), 0, &["--tile-size", "16"]);
    let job = submit(&server, &scene, None);
    let (code, body) = http(agent().delete(&format!("{}/api/v1/jobs/{job}", server.url)).call());
    assert_eq!(code, 200, "{}", String::from_utf8_lossy(&body));
    // A worker asking for work is told there is none: the server's answer, not a wait
    // in which nothing happened to be handed out.
    let w = FakeWorker::register(&server.url, None);
    let v = w.ask();
    assert_eq!(v["kind"], "idle", "a cancelled job's tile was handed out: {v}");
    let v = server.json(&format!("/api/v1/jobs/{job}"));
    assert_eq!(v["state"], "cancelled");
    assert_eq!(v["tiles_done"], 0);
    // Its map says no tile will be rendered, not that they wait in the queue.
    let map = server.json(&format!("/api/v1/jobs/{job}/tiles"));
    let states: Vec<&str> = map["images"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|i| i["tiles"].as_array().unwrap())
        .map(|t| t["state"].as_str().unwrap())
        .collect();
    assert!(!states.is_empty() && states.iter().all(|s| *s == "skipped"), "{map}");
    let (code, _) = server.get(&format!("/api/v1/jobs/{job}/images/showcase_front.png"));
    assert_eq!(code, 409);
}

/// The pids of a process's children (Linux: each thread lists the children it started).
fn children(pid: u32) -> Vec<u32> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return Vec::new() };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("children")).ok())
        .flat_map(|s| s.split_whitespace().filter_map(|p| p.parse().ok()).collect::<Vec<u32>>())
        .collect()
}

#[test]
fn a_local_worker_that_dies_is_restarted() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 1, &[]);
    let pid = server.child.id();
    let start = Instant::now();
    let first = loop {
        if let Some(&w) = children(pid).first() {
            break w;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "no local worker started");
        std::thread::sleep(Duration::from_millis(20));
    };
    Command::new("kill").args(["-9", &first.to_string()]).status().unwrap();
    let start = Instant::now();
    while !children(pid).iter().any(|&c| c != first) {
        assert!(start.elapsed() < Duration::from_secs(10), "the dead worker was not replaced");
        std::thread::sleep(Duration::from_millis(20));
    }
    // The replacement renders.
    let job = submit(&server, &repo().join(SHOWCASE), None);
    server.wait_state(&job, "done", Duration::from_secs(120));
}
