//! Faults survived, end to end on loopback: workers SIGKILLed every 2 s, ten times; the
//! server SIGKILLed ten times at seeded random moments (uploads in flight, tiles
//! arriving, images assembling) and restarted on the same data; the server stopped
//! (SIGSTOP) for 30 s while workers hold finished tiles; SIGTERM for both. Every job
//! ends byte-identical to `tessera render`, and the workers' own logs count the tiles
//! rendered, so a tile rendered twice shows.

mod support;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};
use support::*;
use ureq::unversioned::multipart::{Form, Part};

const IMAGES: [&str; 3] = ["showcase_front", "showcase_top", "showcase_side"];

/// The demo scene with a third camera, at `front_spp` samples for the front camera.
fn three_camera_scene(dir: &Path, front: (u32, u32, u32)) -> PathBuf {
    let src = repo().join("scenes/demo");
    std::fs::create_dir_all(dir.join("ply")).unwrap();
    for f in ["ply/icosahedron.ply", "ply/box.ply"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let xml = std::fs::read_to_string(src.join("showcase.xml")).unwrap();
    let top_start = xml.find("<Camera id=\"top\"").unwrap();
    let top_end = top_start + xml[top_start..].find("</Camera>").unwrap() + "</Camera>".len();
    let side = xml[top_start..top_end]
        .replace("id=\"top\"", "id=\"side\"")
        .replace("showcase_top.png", "showcase_side.png")
        .replace("<Position>6 9 6</Position>", "<Position>-8 4 5</Position>")
        .replace(
            "<ImageResolution>360 360</ImageResolution>",
            "<ImageResolution>128 96</ImageResolution><NumSamples>16</NumSamples>",
        );
    let (w, h, spp) = front;
    let xml = xml
        .replace("</Cameras>", &format!("{side}\n    </Cameras>"))
        .replace("<NumSamples>4</NumSamples>", &format!("<NumSamples>{spp}</NumSamples>"))
        .replace("<ImageResolution>640 360</ImageResolution>", &format!("<ImageResolution>{w} {h}</ImageResolution>"))
        .replace("<ImageResolution>360 360</ImageResolution>", "<ImageResolution>96 96</ImageResolution>");
    let p = dir.join("three.xml");
    std::fs::write(&p, xml).unwrap();
    p
}

fn direct_render(scene: &Path, out: &Path) {
    tessera(&["render", scene.to_str().unwrap(), "--out", out.to_str().unwrap(), "--exr"]);
}

fn assert_same(direct: &Path, server: &Server, job: &str, names: &[&str]) {
    for n in names {
        for ext in ["exr", "png"] {
            let (code, farm) = server.get(&format!("/api/v1/jobs/{job}/images/{n}.{ext}"));
            assert_eq!(code, 200, "{n}.{ext}");
            let mine = std::fs::read(direct.join(format!("{n}.{ext}"))).unwrap();
            assert!(farm == mine, "{n}.{ext} of job {job} differs from tessera render");
        }
    }
}

/// A worker whose debug log (one "rendered" line a tile) goes to `log`.
fn rendered_tiles(logs: &[PathBuf]) -> usize {
    logs.iter()
        .map(|l| std::fs::read_to_string(l).unwrap_or_default().lines().filter(|l| l.contains(" rendered")).count())
        .sum()
}

fn submit(server: &Server, scene: &Path) -> String {
    let out = tessera(&["submit", scene.to_str().unwrap(), "--server", &server.url, "--tile-size", "24"]);
    out.lines().next().unwrap().trim().to_string()
}

/// xorshift64 with a fixed seed: the "random" moments are the same every run.
struct Moments(u64);
impl Moments {
    fn next_ms(&mut self, lo: u64, hi: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        lo + self.0 % (hi - lo)
    }
}

#[test]
fn workers_killed_every_two_seconds_ten_times_lose_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    // Long enough to outlast ten kills: a restarted worker asks tile by tile until its
    // results show its speed, so a kill loses little and the job goes fast.
    let scene = three_camera_scene(&tmp.path().join("scene"), (384, 216, 2048));
    let server = Server::start(&tmp.path().join("data"), 0, &["--lease-ms", "600"]);
    let job = submit(&server, &scene);
    let started = std::time::Instant::now();
    let total = server.json(&format!("/api/v1/jobs/{job}"))["tiles_total"].as_u64().unwrap() as usize;
    let cache = tmp.path().join("cache");
    let logs: Vec<PathBuf> = (0..2).map(|k| tmp.path().join(format!("w{k}.log"))).collect();
    let mut workers: Vec<Child> = logs.iter().map(|l| start_worker(&server.url, &cache, Some(l))).collect();
    let direct = tmp.path().join("direct");
    // The direct render runs beside the farm (it is the reference, and it takes a while).
    let reference = {
        let (scene, direct) = (scene.clone(), direct.clone());
        std::thread::spawn(move || direct_render(&scene, &direct))
    };
    let mut kills = 0;
    while kills < 10 {
        std::thread::sleep(Duration::from_secs(2));
        let v = server.json(&format!("/api/v1/jobs/{job}"));
        assert_ne!(v["state"], "done", "the job finished after {kills} kills; the test needs a longer job");
        let k = kills % 2;
        workers[k].kill().unwrap();
        workers[k].wait().unwrap();
        workers[k] = start_worker(&server.url, &cache, Some(&logs[k]));
        kills += 1;
    }
    server.wait_state(&job, "done", Duration::from_secs(300));
    let secs = started.elapsed().as_secs_f64();
    reference.join().unwrap();
    assert_same(&direct, &server, &job, &IMAGES);
    let rendered = rendered_tiles(&logs);
    // A kill loses at most what the worker held: its tile in hand and, batching, the
    // results waiting for their upload or still in its queue to the comms thread, and
    // the rest of its batch (about 2 s of its work, asked for with 1 s left: 3 s of
    // rendering in all, and a third of a lease of results). Far fewer in practice (33–45
    // on a quiet machine, 131 beside a test suite), as most of a batch is not begun.
    let per_worker = rendered as f64 / secs / 2.0;
    let bound = kills * (1 + (per_worker * 3.5).ceil() as usize);
    eprintln!(
        "10 worker kills: {rendered} tiles rendered for {total} ({} lost in flight; {per_worker:.0} tiles/s a \
         worker, at most {bound} could be)",
        rendered - total
    );
    assert!(rendered >= total && rendered <= total + bound, "{rendered} tiles rendered for {total} with {kills} kills");
    for mut w in workers {
        let _ = w.kill();
        let _ = w.wait();
    }
}

/// A scene of its own for the jobs uploaded while the server is being killed, with an
/// unreferenced 40 MB file beside it so that an upload is in flight for a while.
fn upload_job(url: &str, xml: &str, big: &[u8]) -> Option<String> {
    let form = Form::new()
        .part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml"))
        .part("assets", Part::bytes(big).file_name("padding.bin"));
    let agent = tessera_client::agent(Duration::from_secs(10), Duration::from_secs(30), Vec::new());
    let mut r = agent.post(&format!("{url}/api/v1/jobs")).send(form).ok()?;
    if r.status().as_u16() != 201 {
        return None;
    }
    let v: Value = serde_json::from_slice(&r.body_mut().read_to_vec().ok()?).ok()?;
    Some(v["id"].as_str()?.to_string())
}

const BALL: &str = r#"<Scene><BackgroundColor>10 10 10</BackgroundColor>
  <Cameras><Camera id="c"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance>
    <ImageResolution>96 96</ImageResolution><NumSamples>16</NumSamples><ImageName>ball.png</ImageName></Camera></Cameras>
  <Lights><AmbientLight>20 20 20</AmbientLight>
    <PointLight id="1"><Position>4 4 6</Position><Intensity>40000 40000 40000</Intensity></PointLight></Lights>
  <Materials><Material id="1"><AmbientReflectance>1 1 1</AmbientReflectance>
    <DiffuseReflectance>0.8 0.3 0.2</DiffuseReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#;

#[test]
fn the_server_killed_ten_times_at_random_moments_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = three_camera_scene(&tmp.path().join("scene"), (192, 108, 256));
    let ball = tmp.path().join("ball");
    std::fs::create_dir_all(&ball).unwrap();
    std::fs::write(ball.join("ball.xml"), BALL).unwrap();
    let data = tmp.path().join("data");
    let listen = format!("127.0.0.1:{}", free_port());
    let args = ["--lease-ms", "1000"];
    let mut server = Server::start_at(&data, &listen, 0, &args);
    let url = server.url.clone();
    let main_job = submit(&server, &scene);
    let cache = tmp.path().join("cache");
    let logs: Vec<PathBuf> = (0..2).map(|k| tmp.path().join(format!("w{k}.log"))).collect();
    let mut workers: Vec<Child> = logs.iter().map(|l| start_worker(&url, &cache, Some(l))).collect();
    let big = vec![0x5au8; 40 << 20];
    let mut accepted = vec![main_job.clone()];
    let mut done_before = 0;
    let mut moments = Moments(0x1234_5678_9abc_def1);
    for round in 0..10 {
        // Every other round, an upload is in flight when the kill comes (or lands before).
        let upload = (round % 2 == 0).then(|| {
            let (url, big) = (url.clone(), big.clone());
            std::thread::spawn(move || upload_job(&url, BALL, &big))
        });
        std::thread::sleep(Duration::from_millis(moments.next_ms(150, 1500)));
        let v = server.json(&format!("/api/v1/jobs/{main_job}"));
        done_before = done_before.max(v["tiles_done"].as_u64().unwrap());
        server.kill();
        if let Some(u) = upload {
            if let Some(id) = u.join().unwrap() {
                accepted.push(id);
            }
        }
        server = Server::start_at(&data, &listen, 0, &args);
        for id in &accepted {
            let (code, _) = server.get(&format!("/api/v1/jobs/{id}"));
            assert_eq!(code, 200, "round {round}: accepted job {id} was lost");
        }
        let after = server.json(&format!("/api/v1/jobs/{main_job}"))["tiles_done"].as_u64().unwrap();
        assert!(after >= done_before, "round {round}: finished tiles were lost ({done_before} before, {after} after)");
    }
    let mut total = 0;
    for id in &accepted {
        let v = server.wait_state(id, "done", Duration::from_secs(300));
        total += v["tiles_total"].as_u64().unwrap() as usize;
    }
    let direct = tmp.path().join("direct");
    direct_render(&scene, &direct);
    assert_same(&direct, &server, &main_job, &IMAGES);
    let direct_ball = tmp.path().join("direct-ball");
    direct_render(&ball.join("ball.xml"), &direct_ball);
    for id in &accepted[1..] {
        assert_same(&direct_ball, &server, id, &["ball"]);
    }
    for mut w in workers.drain(..) {
        let _ = w.kill();
        let _ = w.wait();
    }
    server.kill();
    assert_eq!(TestStore::for_data(&data).integrity(), "ok");
    let rendered = rendered_tiles(&logs);
    eprintln!(
        "10 server kills: {} jobs accepted, {rendered} tiles rendered for {total} ({} again)",
        accepted.len(),
        rendered - total
    );
    // A kill loses at most what the two workers had in hand (rendering, or finished and
    // not yet accepted): no finished tile is rendered again.
    assert!(rendered >= total && rendered <= total + 10 * 2 * 2, "{rendered} tiles rendered for {total}");
}

#[test]
fn a_server_stopped_for_30_s_renders_nothing_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = three_camera_scene(&tmp.path().join("scene"), (192, 108, 256));
    let server = Server::start(&tmp.path().join("data"), 0, &["--lease-ms", "3000"]);
    let job = submit(&server, &scene);
    let total = server.json(&format!("/api/v1/jobs/{job}"))["tiles_total"].as_u64().unwrap() as usize;
    let cache = tmp.path().join("cache");
    let logs: Vec<PathBuf> = (0..2).map(|k| tmp.path().join(format!("w{k}.log"))).collect();
    let mut workers: Vec<Child> = logs.iter().map(|l| start_worker(&server.url, &cache, Some(l))).collect();
    let start = Instant::now();
    while server.json(&format!("/api/v1/jobs/{job}"))["tiles_done"].as_u64().unwrap() < 4 {
        assert!(start.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(20));
    }
    signal(&server.child, "-STOP");
    std::thread::sleep(Duration::from_secs(30));
    signal(&server.child, "-CONT");
    server.wait_state(&job, "done", Duration::from_secs(120));
    let direct = tmp.path().join("direct");
    direct_render(&scene, &direct);
    assert_same(&direct, &server, &job, &IMAGES);
    let rendered = rendered_tiles(&logs);
    eprintln!("server stopped 30 s: {rendered} tiles rendered for {total}");
    assert_eq!(rendered, total, "tiles were rendered twice");

    // SIGTERM: a worker finishes its tile, hands the rest back and exits 0; so does the server.
    let second = submit(&server, &scene);
    while server.json(&format!("/api/v1/jobs/{second}"))["tiles_done"].as_u64().unwrap() < 2 {
        std::thread::sleep(Duration::from_millis(20));
    }
    for w in &workers {
        signal(w, "-TERM");
    }
    for w in &mut workers {
        assert!(w.wait().unwrap().success(), "a worker did not exit cleanly on SIGTERM");
    }
    let log = std::fs::read_to_string(&logs[0]).unwrap();
    assert!(log.contains("signed off"), "{log}");
    // Nothing is leased any more: a new worker gets the handed-back tiles at once.
    let v = server.json(&format!("/api/v1/jobs/{second}"));
    assert_ne!(v["state"], "done");
    let mut late = start_worker(&server.url, &cache, Some(&tmp.path().join("late.log")));
    server.wait_state(&second, "done", Duration::from_secs(120));
    assert_same(&direct, &server, &second, &IMAGES);
    let _ = late.kill();
    let _ = late.wait();
    let mut server = server;
    signal(&server.child, "-TERM");
    let status = server.child.wait().unwrap();
    assert!(status.success(), "the server exited with {status} on SIGTERM");
}

/// A worker told to stop while its server is gone stops at once rather than retrying
/// until the server is back (a pod's grace period is 30 s).
#[test]
fn a_worker_stops_on_sigterm_when_its_server_is_gone() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = three_camera_scene(&tmp.path().join("scene"), (384, 216, 1024));
    let mut server = Server::start(&tmp.path().join("data"), 0, &[]);
    let job = submit(&server, &scene);
    let log = tmp.path().join("worker.log");
    let mut worker = start_worker(&server.url, &tmp.path().join("cache"), Some(&log));
    let start = Instant::now();
    while server.json(&format!("/api/v1/jobs/{job}"))["tiles_done"].as_u64().unwrap() < 2 {
        assert!(start.elapsed() < Duration::from_secs(60), "no tiles done");
        std::thread::sleep(Duration::from_millis(20));
    }
    server.kill();
    // Once it has noticed (its calls fail and it backs off, retrying), it is told to stop.
    let start = Instant::now();
    while !std::fs::read_to_string(&log).unwrap_or_default().contains("retrying") {
        assert!(start.elapsed() < Duration::from_secs(60), "the worker did not notice its server had gone");
        std::thread::sleep(Duration::from_millis(20));
    }
    signal(&worker, "-TERM");
    let (status, took) = exit_within(&mut worker, Duration::from_secs(15), "the worker");
    eprintln!("a worker whose server is gone stopped {:.1} s after SIGTERM ({status})", took.as_secs_f64());
}
