//! The job lifecycle end to end, against a real server on loopback: results are taken
//! only from the worker holding the lease and only when every value is sound; jobs over
//! the caps are refused before anything is stored; DELETE cancels, then removes; lists
//! page; a second server cannot open the same data folder; tile files go once their
//! image is assembled; a cancel survives a restart; old jobs are retired.

mod support;

use serde_json::{json, Value};
use std::path::Path;
use std::time::{Duration, Instant};
use support::*;
use ureq::unversioned::multipart::{Form, Part};

/// A one-sphere scene of `w`×`h` pixels at `spp` samples.
fn sphere_xml(w: u32, h: u32, spp: u64) -> String {
    format!(
        r#"<Scene>
  <BackgroundColor>10 10 10</BackgroundColor>
  <Cameras><Camera id="c">
    <Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance>
    <ImageResolution>{w} {h}</ImageResolution><NumSamples>{spp}</NumSamples>
    <ImageName>ball.png</ImageName>
  </Camera></Cameras>
  <Lights><AmbientLight>20 20 20</AmbientLight>
    <PointLight id="1"><Position>4 4 6</Position><Intensity>40000 40000 40000</Intensity></PointLight></Lights>
  <Materials><Material id="1">
    <AmbientReflectance>1 1 1</AmbientReflectance><DiffuseReflectance>0.8 0.3 0.2</DiffuseReflectance>
    <SpecularReflectance>0 0 0</SpecularReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects>
</Scene>"#
    )
}

fn post_scene(server: &Server, xml: &str, tile_size: Option<u32>) -> (u16, Value) {
    let mut form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml"));
    let t = tile_size.map(|t| t.to_string());
    if let Some(t) = &t {
        form = form.text("tile_size", t);
    }
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    (code, serde_json::from_slice(&body).unwrap_or(Value::Null))
}

fn submit_ok(server: &Server, xml: &str, tile_size: Option<u32>) -> String {
    let (code, v) = post_scene(server, xml, tile_size);
    assert_eq!(code, 201, "{v}");
    v["id"].as_str().unwrap().to_string()
}

fn post_json(server: &Server, path: &str, body: Value) -> (u16, Value) {
    let (code, b) = http(agent().post(&format!("{}{path}", server.url)).send_json(body));
    (code, serde_json::from_slice(&b).unwrap_or(Value::Null))
}

fn put_bytes(server: &Server, path: &str, bytes: &[u8]) -> (u16, Value) {
    let (code, b) = http(agent().put(&format!("{}{path}", server.url)).send(bytes));
    (code, serde_json::from_slice(&b).unwrap_or(Value::Null))
}

fn delete(server: &Server, path: &str) -> (u16, Value) {
    let (code, b) = http(agent().delete(&format!("{}{path}", server.url)).call());
    (code, serde_json::from_slice(&b).unwrap_or(Value::Null))
}

fn register(server: &Server) -> FakeWorker {
    FakeWorker::register(&server.url, None)
}

fn pixels(n: usize, value: f32) -> Vec<u8> {
    std::iter::repeat_n(value.to_le_bytes(), n * 3).flatten().collect()
}

#[test]
fn results_are_taken_only_from_the_lease_holder_and_only_when_sound() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let job = submit_ok(&server, &sphere_xml(32, 32, 1), Some(16));
    let good = pixels(16 * 16, 0.5);

    // Unregistered workers: 401, nothing stored.
    let (code, v) = put_bytes(&server, &format!("/api/v1/workers/w1-forged/jobs/{job}/tiles/0"), &good);
    assert_eq!((code, v["error"]["code"].as_str()), (401, Some("unauthorized")), "{v}");
    // A registered worker that was never handed the tile: 409.
    let thief = register(&server);
    let (code, v) = thief.hand_in(&job, 0, &good);
    assert_eq!((code, v["error"]["code"].as_str()), (409, Some("not_lease_holder")), "{v}");
    let (code, v) = thief.post(&format!("/jobs/{job}/tiles/0/failure"), json!({ "error": "x" }));
    assert_eq!(code, 409, "a failure report for someone else's tile: {v}");

    // The holder: a wrong size is 422; NaN, inf or a negative value is 422 and the tile
    // goes back to the queue.
    let holder = register(&server);
    let a = holder.lease();
    let t = a["tile"].as_u64().unwrap();
    let (code, v) = holder.hand_in(&job, t, &good[..good.len() - 4]);
    assert_eq!((code, v["error"]["code"].as_str()), (422, Some("wrong_size")), "{v}");
    for bad in [f32::NAN, f32::INFINITY, -1e30] {
        let mut px = good.clone();
        px[40..44].copy_from_slice(&bad.to_le_bytes());
        let (code, v) = holder.hand_in(&job, t, &px);
        assert_eq!((code, v["error"]["code"].as_str()), (422, Some("bad_values")), "{bad}: {v}");
        // Refused values put the tile back in the queue: lease it again.
        if bad != -1e30 {
            assert_eq!(holder.lease()["tile"].as_u64(), Some(t));
        }
    }
    // Three refused results keep that worker off the job.
    let v = holder.ask();
    assert_eq!(v["kind"].as_str(), Some("idle"), "kept off the job: {v}");
    let view = server.json(&format!("/api/v1/jobs/{job}"));
    assert_eq!(view["tiles_done"], 0, "{view}");
    assert!(view["images"][0]["errors"].as_array().unwrap().len() >= 3, "{view}");

    // A real worker renders the job; the forged attempts left no trace in the image.
    let mut w = start_worker(&server.url, &tmp.path().join("cache"), None);
    server.wait_state(&job, "done", Duration::from_secs(60));
    w.kill().unwrap();
    let _ = w.wait();
    let scene = tmp.path().join("ball.xml");
    std::fs::write(&scene, sphere_xml(32, 32, 1)).unwrap();
    let direct = tmp.path().join("direct");
    tessera(&["render", scene.to_str().unwrap(), "--out", direct.to_str().unwrap(), "--exr"]);
    let (code, exr) = server.get(&format!("/api/v1/jobs/{job}/images/ball.exr"));
    assert_eq!(code, 200);
    assert!(exr == std::fs::read(direct.join("ball.exr")).unwrap(), "the farm's EXR differs from tessera render");
    // A duplicate from the old holder of a done tile changes nothing.
    let (code, _) = thief.hand_in(&job, 0, &pixels(16 * 16, 9.0));
    assert!(code == 200 || code == 409, "{code}");
    let (_, again) = server.get(&format!("/api/v1/jobs/{job}/images/ball.exr"));
    assert!(again == exr);
}

/// A batch upload (`POST /workers/{id}/results`) of `(job, tile, pixels)`.
fn hand_in_batch(w: &FakeWorker, results: &[(&str, u64, &[u8])]) -> (u16, Value) {
    hand_in_batch_to(w, "/results", results)
}

/// A batch upload to `path` (`/results` with a query).
fn hand_in_batch_to(w: &FakeWorker, path: &str, results: &[(&str, u64, &[u8])]) -> (u16, Value) {
    use tessera_proto::wire::{encode_results, ResultRecord};
    let records: Vec<ResultRecord> = results
        .iter()
        .map(|&(job_id, tile, pixels)| ResultRecord { job_id, tile: tile as u32, render_us: 1000, pixels })
        .collect();
    w.post_bytes(path, &encode_results(&records))
}

/// An idle worker's request for work waits at the server (a long poll): it is answered
/// with tiles as soon as a job is submitted, idle when its wait is up, and at once when
/// the server stops; an upload of a worker's last results may wait so too, its results
/// stored first; and a real worker waiting so still stops at once on SIGTERM.
#[test]
fn an_idle_workers_request_for_work_waits_for_tiles() {
    let tmp = tempfile::tempdir().unwrap();
    let mut server = Server::start(&tmp.path().join("data"), 0, &[]);
    let a = register(&server);
    // Nothing queued: held for its wait, then answered idle.
    let t0 = Instant::now();
    let (code, v) = a.post("/work", json!({ "work": 1000, "wait_ms": 300 }));
    assert_eq!((code, v["kind"].as_str()), (200, Some("idle")), "{v}");
    assert!(t0.elapsed() >= Duration::from_millis(300), "answered before its wait was up");

    // Held when the job comes: answered with its tiles.
    let held = |a: &FakeWorker| {
        let a = a.clone();
        std::thread::spawn(move || a.post("/work", json!({ "work": 1000, "wait_ms": 20_000 })))
    };
    let waiting = held(&a);
    wait_for_metric(&server, "tessera_workers_waiting 1");
    let job = submit_ok(&server, &sphere_xml(64, 64, 1), Some(16));
    let (code, v) = waiting.join().unwrap();
    assert_eq!((code, v["kind"].as_str(), v["waited"].as_bool()), (200, Some("tiles"), Some(true)), "{v}");
    assert_eq!(server.json(&format!("/api/v1/jobs/{job}"))["state"], "running");
    wait_for_metric(&server, "tessera_workers_waiting 0");
    // The only worker takes the rest of the job (sixteen tiles of 256 pixel-samples),
    // handing results in as it goes (it is given what its results showed it renders),
    // then hands the last in asking for more: the results are stored at once, and the
    // answer waits for the next job's tiles.
    let tiles = |v: &Value| -> Vec<u64> {
        v["tiles"].as_array().unwrap().iter().map(|t| t["tile"].as_u64().unwrap()).collect()
    };
    let good = pixels(16 * 16, 0.5);
    let mut mine = tiles(&v);
    let mut leased = mine.len();
    while leased < 16 {
        for t in mine.drain(..) {
            assert_eq!(a.hand_in(&job, t, &good).0, 200);
        }
        let (_, v) = a.post("/work", json!({ "work": 16 * 256 }));
        mine = tiles(&v);
        assert!(!mine.is_empty(), "{v}");
        leased += mine.len();
    }
    assert_eq!(leased, 16);
    let upload = {
        let a = a.clone();
        let job = job.clone();
        std::thread::spawn(move || {
            let batch: Vec<(&str, u64, &[u8])> = mine.iter().map(|&t| (job.as_str(), t, &good[..])).collect();
            hand_in_batch_to(&a, "/results?work=1000&wait_ms=20000", &batch)
        })
    };
    wait_for_metric(&server, "tessera_workers_waiting 1");
    server.wait_state(&job, "done", Duration::from_secs(30));
    let second = submit_ok(&server, &sphere_xml(64, 64, 1), Some(16));
    let (code, v) = upload.join().unwrap();
    assert_eq!(code, 200, "{v}");
    assert!(v["results"].as_array().unwrap().iter().all(|o| o["status"] == 200), "{v}");
    assert_eq!((v["next"]["kind"].as_str(), v["next"]["waited"].as_bool()), (Some("tiles"), Some(true)), "{v}");
    assert_eq!(v["next"]["tiles"][0]["job_id"], second.as_str(), "{v}");
    let (code, _) = delete(&server, &format!("/api/v1/jobs/{second}"));
    assert_eq!(code, 200);

    // A real worker with nothing to do waits at the server, and stops at once on
    // SIGTERM rather than when its wait is up.
    let mut w = start_worker(&server.url, &tmp.path().join("cache"), None);
    wait_for_metric(&server, "tessera_workers_waiting 1");
    signal(&w, "-TERM");
    let (status, _) = exit_within(&mut w, Duration::from_secs(10), "the idle worker");
    assert!(status.success(), "{status}");

    // A request held when the server stops is answered, and the server does not wait
    // for its 20 s.
    let waiting = held(&a);
    wait_for_metric(&server, "tessera_workers_waiting 1");
    signal(&server.child, "-TERM");
    let t0 = Instant::now();
    let (code, v) = waiting.join().unwrap();
    assert_eq!((code, v["kind"].as_str()), (200, Some("idle")), "{v}");
    let status = server.child.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(t0.elapsed() < Duration::from_secs(10), "the server waited out a held request");
}

#[test]
fn batched_leases_take_a_share_and_batched_results_are_checked_one_by_one() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let xml = sphere_xml(128, 64, 1);
    let job = submit_ok(&server, &xml, Some(16));
    let (a, b) = (register(&server), register(&server));
    let good = pixels(16 * 16, 0.5);
    // Thirty-two tiles of 256 pixel-samples. Until a hands in results, it is given one
    // tile an ask; then at most twice the work it handed in.
    let mut sizes = Vec::new();
    for _ in 0..3 {
        let (code, v) = a.post("/work", json!({ "work": 16 * 256 }));
        assert_eq!(code, 200, "{v}");
        let got = v["tiles"].as_array().unwrap();
        sizes.push(got.len());
        for t in got {
            assert_eq!(a.hand_in(&job, t["tile"].as_u64().unwrap(), &good).0, 200);
        }
    }
    assert_eq!(sizes, [1, 2, 6]);
    // Asked for sixteen tiles' work (it may hold eighteen), a gets its share of the 23
    // queued between the two workers.
    let (code, v) = a.post("/work", json!({ "work": 16 * 256 }));
    assert_eq!((code, v["kind"].as_str()), (200, Some("tiles")), "{v}");
    let mine: Vec<u64> = v["tiles"].as_array().unwrap().iter().map(|t| t["tile"].as_u64().unwrap()).collect();
    assert_eq!(mine.len(), 12, "{v}");
    let theirs = b.lease()["tile"].as_u64().unwrap();
    assert!(!mine.contains(&theirs));

    let mut nan = good.clone();
    nan[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
    let mut batch: Vec<(&str, u64, &[u8])> = mine[..6].iter().map(|&t| (job.as_str(), t, &good[..])).collect();
    batch.push((&job, mine[6], &good[..good.len() - 4]));
    batch.push((&job, mine[7], &nan));
    batch.push((&job, theirs, &good));
    let (code, v) = hand_in_batch(&a, &batch);
    assert_eq!(code, 200, "{v}");
    let got: Vec<(u64, Option<&str>)> =
        v["results"].as_array().unwrap().iter().map(|o| (o["status"].as_u64().unwrap(), o["code"].as_str())).collect();
    let mut want = vec![(200, None); 6];
    want.extend([(422, Some("wrong_size")), (422, Some("bad_values")), (409, Some("not_lease_holder"))]);
    assert_eq!(got, want, "{v}");
    assert_eq!(server.json(&format!("/api/v1/jobs/{job}"))["tiles_done"], 9 + 6);
    // The same batch again: the six are duplicates, kept once.
    let (_, v) = hand_in_batch(&a, &batch[..6]);
    assert!(v["results"].as_array().unwrap().iter().all(|o| o["status"] == 200 && o["duplicate"] == true), "{v}");
    // A body that is not a sequence of records is refused whole, and names where.
    let body = tessera_proto::wire::encode_results(&[tessera_proto::wire::ResultRecord {
        job_id: &job,
        tile: mine[6] as u32,
        render_us: 0,
        pixels: &good,
    }]);
    let (code, v) = a.post_bytes("/results", &body[..body.len() - 1]);
    assert_eq!((code, v["error"]["code"].as_str()), (400, Some("bad_request")), "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("result 0"), "{v}");
    // An unregistered worker's batch: 401.
    let (code, _) = hand_in_batch(&FakeWorker { secret: "forged".into(), ..register(&server) }, &batch[..1]);
    assert_eq!(code, 401);

    // A real worker (which asks for batches once it knows its speed) finishes the job.
    // (Its image is not the direct render's: six tiles here are flat grey. The farm
    // tests hold real workers' images to `tessera render`.)
    let mut w = start_worker(&server.url, &tmp.path().join("cache"), None);
    // a and b still hold tiles until their leases run out (30 s here): sign them off.
    for fake in [&a, &b] {
        let (code, _) = http(agent().delete(&fake.url("")).header("Authorization", fake.bearer()).call());
        assert_eq!(code, 204);
    }
    let v = server.wait_state(&job, "done", Duration::from_secs(60));
    w.kill().unwrap();
    let _ = w.wait();
    assert_eq!(v["tiles_done"], 32, "{v}");
}

#[test]
fn jobs_over_the_caps_are_refused_at_once_without_memory() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let pid = server.child.id();
    // Warm up (the first upload allocates the server's pools).
    submit_ok(&server, &sphere_xml(16, 16, 1), None);
    let before = vm_hwm(pid) / 1024;
    let t0 = Instant::now();
    let (code, v) = post_scene(&server, &sphere_xml(16384, 16384, 1_000_000), None);
    let took = t0.elapsed();
    assert_eq!((code, v["error"]["code"].as_str()), (422, Some("job_too_large")), "{v}");
    assert_eq!(v["error"]["details"]["flag"], "--max-pixel-samples", "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("--max-pixel-samples"), "{v}");
    let (code, v) = post_scene(&server, &sphere_xml(16384, 16384, 1), Some(8));
    assert_eq!((code, v["error"]["details"]["flag"].as_str()), (422, Some("--max-tiles")), "{v}");
    let (code, v) = post_scene(&server, &sphere_xml(64, 64, 1), Some(1));
    assert_eq!((code, v["error"]["details"]["flag"].as_str()), (422, Some("--min-tile-size")), "{v}");
    // 16384² would take some 10 GiB to assemble.
    let (code, v) = post_scene(&server, &sphere_xml(16384, 16384, 1), None);
    assert_eq!((code, v["error"]["details"]["flag"].as_str()), (422, Some("--max-assembly-mb")), "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("10240 MiB"), "{v}");
    let grew = (vm_hwm(pid) / 1024).saturating_sub(before);
    eprintln!("caps: refused in {took:?}; the server's peak memory grew by {grew} KiB");
    assert!(grew < 20 * 1024, "refusing grew the server's peak memory by {grew} KiB");
    // Nothing was stored: only the warm-up job exists.
    assert_eq!(server.json("/api/v1/jobs")["jobs"].as_array().unwrap().len(), 1);
    // The caps are flags.
    let server2 = Server::start(&tmp.path().join("data2"), 0, &["--max-pixel-samples", "100"]);
    let (code, v) = post_scene(&server2, &sphere_xml(16, 16, 1), None);
    assert_eq!((code, v["error"]["details"]["limit"].as_u64()), (422, Some(100)), "{v}");
}

fn dir_files(p: &Path) -> usize {
    std::fs::read_dir(p).map(|d| d.count()).unwrap_or(0)
}

/// Bytes in a job's tile logs (`tiles-{image}.log`).
fn tile_log_bytes(job_dir: &Path) -> u64 {
    let Ok(d) = std::fs::read_dir(job_dir) else { return 0 };
    d.map(|e| e.unwrap())
        .filter(|e| e.file_name().to_string_lossy().starts_with("tiles-"))
        .map(|e| e.metadata().unwrap().len())
        .sum()
}

#[test]
fn delete_cancels_then_removes_and_the_list_pages() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let server = Server::start(&data, 1, &["--tile-size", "16"]);
    let done = submit_ok(&server, &sphere_xml(32, 32, 1), None);
    server.wait_state(&done, "done", Duration::from_secs(60));
    // Tiles go once the image's outputs are on disk (just after the job shows done).
    let start = Instant::now();
    while tile_log_bytes(&data.join("jobs").join(&done)) > 0 {
        assert!(start.elapsed() < Duration::from_secs(5), "the tile log outlived assembly");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(dir_files(&data.join("jobs").join(&done).join("out")), 2, "ball.exr and ball.png");
    let blobs = dir_files(&data.join("blobs"));
    assert_eq!(blobs, 1, "one bundle, the upload stored once");

    // An ended job: DELETE removes it (204), then it is 404 and its files are gone.
    let (code, _) = delete(&server, &format!("/api/v1/jobs/{done}"));
    assert_eq!(code, 204);
    let (code, _) = server.get(&format!("/api/v1/jobs/{done}"));
    assert_eq!(code, 404);
    assert!(!data.join("jobs").join(&done).exists(), "the job's folder is still there");
    assert_eq!(dir_files(&data.join("blobs")), 0, "the bundle no job uses is still there");
    let (code, _) = delete(&server, &format!("/api/v1/jobs/{done}"));
    assert_eq!(code, 404);

    // Jobs that cannot run (no samples to spare: a long one ahead of them on one worker).
    let long = submit_ok(&server, &sphere_xml(256, 256, 4096), None);
    let ids: Vec<String> = (0..5).map(|k| submit_ok(&server, &sphere_xml(8 + k, 8, 1), None)).collect();
    // A queued job: the first DELETE cancels (200 with its view), the second removes it.
    let (code, v) = delete(&server, &format!("/api/v1/jobs/{}", ids[0]));
    assert_eq!((code, v["state"].as_str()), (200, Some("cancelled")), "{v}");
    // `tessera cancel` refuses an ended job; `tessera delete` removes it.
    let out =
        std::process::Command::new(bin("tessera")).args(["cancel", &ids[0], "--server", &server.url]).output().unwrap();
    assert!(!out.status.success(), "cancel of a cancelled job must fail");
    let text = tessera(&["delete", &ids[0], "--server", &server.url]);
    assert!(text.contains("deleted"), "{text}");
    let (code, _) = server.get(&format!("/api/v1/jobs/{}", ids[0]));
    assert_eq!(code, 404);

    // The list pages newest first and filters by state.
    let mut seen = Vec::new();
    let mut after: Option<String> = None;
    loop {
        let q = match &after {
            Some(a) => format!("/api/v1/jobs?limit=2&after={a}"),
            None => "/api/v1/jobs?limit=2".to_string(),
        };
        let page = server.json(&q);
        let jobs = page["jobs"].as_array().unwrap();
        assert!(jobs.len() <= 2);
        seen.extend(jobs.iter().map(|j| j["id"].as_str().unwrap().to_string()));
        match page["next"].as_str() {
            Some(n) => after = Some(n.to_string()),
            None => break,
        }
    }
    let mut expect: Vec<String> = ids[1..].iter().rev().cloned().collect();
    expect.push(long.clone());
    assert_eq!(seen, expect);
    let queued = server.json("/api/v1/jobs?state=queued");
    let queued: Vec<&Value> = queued["jobs"].as_array().unwrap().iter().collect();
    assert!(queued.iter().all(|j| j["state"] == "queued"), "{queued:?}");
    for id in &ids[1..] {
        assert!(queued.iter().any(|j| j["id"] == id.as_str()), "{id} is missing from {queued:?}");
    }
    let (code, _) = server.get("/api/v1/jobs?state=sleeping");
    assert_eq!(code, 400);
    // A waiting job's priority changes (`tessera priority`); an ended one's cannot, and a
    // change names only what it may change.
    let text = tessera(&["priority", &ids[2], "-3", "--server", &server.url]);
    assert!(text.contains("has priority -3"), "{text}");
    assert_eq!(server.json(&format!("/api/v1/jobs/{}", ids[2]))["priority"], -3);
    // A job id is one path segment: `ID?x` names no job, not ID with a query.
    let odd = format!("{}?x", ids[2]);
    let out = std::process::Command::new(bin("tessera"))
        .args(["priority", &odd, "5", "--server", &server.url])
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("404"), "{out:?}");
    assert_eq!(server.json(&format!("/api/v1/jobs/{}", ids[2]))["priority"], -3);
    let patch = |id: &str, body: &str| {
        http(agent().patch(&format!("{}/api/v1/jobs/{id}", server.url)).content_type("application/json").send(body))
    };
    assert_eq!(patch(&ids[2], r#"{"priority": 2, "state": "done"}"#).0, 422);
    assert_eq!(patch(&ids[2], r#"{"priority": 1.5}"#).0, 422);
    assert_eq!(patch("j999-nosuchjob", r#"{"priority": 1}"#).0, 404);
    assert_eq!(delete(&server, &format!("/api/v1/jobs/{}", ids[4])).0, 200, "cancelled");
    let (code, body) = patch(&ids[4], r#"{"priority": 1}"#);
    assert_eq!(code, 409, "{}", String::from_utf8_lossy(&body));
    // Search finds jobs by their id in any case, with the state filter too,
    // and pages through the found ones alone.
    let piece = ids[1].to_uppercase();
    let found = server.json(&format!("/api/v1/jobs?search={piece}&state=queued&limit=1"));
    assert_eq!(found["jobs"][0]["id"], ids[1].as_str(), "{found}");
    assert!(found["next"].is_null(), "{found}");
    assert_eq!(server.json("/api/v1/jobs?search=no%7Csuch")["jobs"], serde_json::json!([]));
    assert_eq!(server.json("/api/v1/jobs?after=&limit=1")["jobs"][0]["id"], ids[4].as_str(), "an empty cursor is none");
    let (code, _) = server.get(&format!("/api/v1/jobs?search={}x", "%20".repeat(200)));
    assert_eq!(code, 400, "spaces count towards the bound");
    let (code, body) = server.get(&format!("/api/v1/jobs?search={}", "x".repeat(201)));
    assert_eq!(code, 400);
    assert!(String::from_utf8_lossy(&body).contains("at most 200"));
    for bad in ["0", "1001"] {
        let (code, body) = server.get(&format!("/api/v1/jobs?limit={bad}"));
        assert_eq!(code, 400, "limit={bad} must be refused, not capped");
        assert!(String::from_utf8_lossy(&body).contains("limit must be 1 to 1000"));
    }
    // A worker's JSON bodies are small: a 2 MiB heartbeat is refused past 1 MiB. (Sent
    // by hand: the server answers and closes before the body ends, and a client that
    // reads only after writing it all would see the closed connection, not the 413.)
    let w = register(&server);
    let mut conn = std::net::TcpStream::connect(server.url.trim_start_matches("http://")).unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let head = format!(
        "POST /api/v1/workers/{}/heartbeat HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n\
         Authorization: {}\r\nContent-Length: {}\r\n\r\n",
        w.id,
        w.bearer(),
        2 << 20
    );
    let mut writer = conn.try_clone().unwrap();
    let sending = std::thread::spawn(move || {
        let _ = std::io::Write::write_all(&mut writer, head.as_bytes());
        // The write fails once the server has answered and closed: that is the point.
        let _ = std::io::Write::write_all(&mut writer, &vec![b' '; 2 << 20]);
    });
    let mut answer = [0u8; 12];
    std::io::Read::read_exact(&mut conn, &mut answer).unwrap();
    assert_eq!(&answer, b"HTTP/1.1 413", "{}", String::from_utf8_lossy(&answer));
    drop(conn);
    sending.join().unwrap();
    let (code, _) = delete(&server, &format!("/api/v1/jobs/{long}"));
    assert_eq!(code, 200);
}

#[test]
fn a_second_server_on_the_same_data_refuses_to_start() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    // The embedded store's folder lock (servers of a PostgreSQL store share folders).
    // The first server's banner means its folder is taken: the second is refused at once.
    let _first = Server::start(&data, 0, &["--store", "sqlite:"]);
    let mut second = KillOnDrop(
        std::process::Command::new(bin("tessera-server"))
            .args(["--listen", "127.0.0.1:0", "--workers", "0", "--data"])
            .arg(&data)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    // Bounded: a second server that did start would otherwise hold the test for ever.
    let (status, _) = exit_within(&mut second, Duration::from_secs(30), "the second server");
    let mut err = String::new();
    std::io::Read::read_to_string(&mut second.0.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!status.success(), "the second server started");
    assert!(err.contains("another tessera-server") && err.contains("--data"), "{err}");
}

#[test]
fn a_cancel_and_a_priority_survive_a_restart_and_old_jobs_are_retired() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut server = Server::start(&data, 0, &[]);
    let cancelled = submit_ok(&server, &sphere_xml(64, 64, 16), Some(16));
    tessera(&["priority", &cancelled, "4", "--server", &server.url]);
    // Lease a tile so the job is running, then cancel it.
    let w = register(&server);
    w.lease();
    let (code, v) = post_json(&server, &format!("/api/v1/jobs/{cancelled}/cancel"), json!(null));
    assert_eq!((code, v["state"].as_str()), (200, Some("cancelled")), "{v}");
    let (code, _) = post_json(&server, &format!("/api/v1/jobs/{cancelled}/cancel"), json!(null));
    assert_eq!(code, 409, "cancelling an ended job");
    server.kill();
    // Restarted with a worker and a retention of about 9 s.
    let server = Server::start(&data, 1, &["--keep-days", "0.0001"]);
    let v = server.json(&format!("/api/v1/jobs/{cancelled}"));
    assert_eq!(v["state"], "cancelled", "{v}");
    assert_eq!(v["priority"], 4, "{v}");
    assert_eq!(v["tiles_done"], 0, "a cancelled job rendered after the restart: {v}");
    let job = submit_ok(&server, &sphere_xml(16, 16, 1), None);
    server.wait_state(&job, "done", Duration::from_secs(60));
    let start = Instant::now();
    loop {
        let (a, _) = server.get(&format!("/api/v1/jobs/{cancelled}"));
        let (b, _) = server.get(&format!("/api/v1/jobs/{job}"));
        if a == 404 && b == 404 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "old jobs were not retired ({a}, {b})");
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(!data.join("jobs").join(&job).exists());
}

#[test]
fn tiles_are_kept_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let server = Server::start(&data, 1, &["--keep-tiles"]);
    let job = submit_ok(&server, &sphere_xml(32, 32, 1), Some(16));
    server.wait_state(&job, "done", Duration::from_secs(60));
    // Four 16² tiles, each a 16-byte record header and f32 RGB.
    assert_eq!(tile_log_bytes(&data.join("jobs").join(&job)), 4 * (16 + 16 * 16 * 12));
}

#[test]
fn a_tile_that_fails_on_every_worker_of_a_small_farm_fails_its_job() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let job = submit_ok(&server, &sphere_xml(32, 32, 1), Some(16));
    // Two workers (fewer than the three distinct failures that fail a tile), each
    // reporting every tile it gets as failed: once both are kept off, nobody would
    // render the job, which stayed "running" for ever.
    let ws = [register(&server), register(&server)];
    for _ in 0..3 {
        for w in &ws {
            let t = w.lease()["tile"].as_u64().unwrap();
            let (code, v) = w.post(&format!("/jobs/{job}/tiles/{t}/failure"), json!({ "error": "no such texture" }));
            assert_eq!(code, 200, "{v}");
        }
    }
    let view = server.wait_state(&job, "failed", Duration::from_secs(10));
    let error = view["error"].as_str().unwrap_or("");
    assert!(error.contains("tile ") && error.contains("every registered worker (2)"), "{view}");
    assert!(error.contains("no such texture"), "{view}");
}

#[test]
fn one_hosts_registrations_neither_hoard_a_job_nor_fail_it() {
    let tmp = tempfile::tempdir().unwrap();
    // 2 s leases: hoarded tiles come back within the test.
    let server = Server::start(&tmp.path().join("data"), 0, &["--lease-ms", "2000"]);
    // 64 tiles of 8x8.
    let job = submit_ok(&server, &sphere_xml(64, 64, 1), Some(8));
    // Five registrations from this address ask for 1e18 pixel-samples, again and again:
    // before any of them handed in a result, they hold a host's few tiles among them
    // (the first took every tile before).
    let hoarders: Vec<FakeWorker> = (0..5).map(|_| register(&server)).collect();
    let mut held = Vec::new();
    for w in &hoarders {
        let mut n = 0;
        for _ in 0..8 {
            let (code, v) = w.post("/work", json!({ "work": 1_000_000_000_000_000_000u64 }));
            assert_eq!(code, 200, "{v}");
            n += match v["kind"].as_str() {
                Some("tile") => 1,
                Some("tiles") => v["tiles"].as_array().map_or(0, Vec::len),
                _ => 0,
            };
        }
        held.push(n);
    }
    assert_eq!(held.iter().sum::<usize>(), 4, "tiles the registrations hold after asking for 1e18: {held:?}");
    for w in &hoarders {
        let (code, _) = http(agent().delete(&w.url("")).header("Authorization", w.bearer()).call());
        assert_eq!(code, 204);
    }
    // Three registrations from this one address each lease a tile and report it failed,
    // twice over: one witness, not three, and the job goes on.
    let mut reported = 0;
    let accusers = [register(&server), register(&server), register(&server)];
    for _ in 0..2 {
        for w in &accusers {
            let v = w.ask();
            if v["kind"] == "tile" {
                let t = v["tile"].as_u64().unwrap();
                let (code, v) = w.post(&format!("/jobs/{job}/tiles/{t}/failure"), json!({ "error": "forged" }));
                assert_eq!(code, 200, "{v}");
                reported += 1;
            }
        }
    }
    assert_eq!(reported, 6);
    let view = server.json(&format!("/api/v1/jobs/{job}"));
    assert_ne!(view["state"], "failed", "one host's registrations failed the job: {view}");
    // A real worker finishes it once the hoarded leases run out.
    let mut w = start_worker(&server.url, &tmp.path().join("cache"), None);
    server.wait_state(&job, "done", Duration::from_secs(60));
    w.kill().unwrap();
    w.wait().unwrap();
}

#[test]
fn a_cancelled_jobs_tile_is_abandoned_mid_render_and_the_worker_moves_on() {
    let tmp = tempfile::tempdir().unwrap();
    // 3 s leases: the worker heartbeats every second while it renders.
    let server = Server::start(&tmp.path().join("data"), 0, &["--lease-ms", "3000"]);
    let log = tmp.path().join("worker.log");
    let mut w = start_worker(&server.url, &tmp.path().join("cache"), Some(&log));
    // One tile of 1024x1024 at 64 samples (one pass): seconds to minutes on the worker's
    // one thread. Cancelled once the worker has begun rendering it.
    let big = submit_ok(&server, &sphere_xml(1024, 1024, 64), Some(1024));
    let t0 = Instant::now();
    while !std::fs::read_to_string(&log).unwrap_or_default().contains(&format!("rendering job={big}")) {
        assert!(t0.elapsed() < Duration::from_secs(60), "the worker never began the tile");
        std::thread::sleep(Duration::from_millis(20));
    }
    let (code, v) = http(agent().post(&format!("{}/api/v1/jobs/{big}/cancel", server.url)).send_empty());
    assert_eq!(code, 200, "{}", String::from_utf8_lossy(&v));
    let t0 = Instant::now();
    let small = submit_ok(&server, &sphere_xml(16, 16, 1), None);
    server.wait_state(&small, "done", Duration::from_secs(60));
    eprintln!("a small job submitted after cancelling a job mid-tile was done in {:?}", t0.elapsed());
    w.kill().unwrap();
    let _ = w.wait();
    let log = std::fs::read_to_string(&log).unwrap();
    assert!(log.contains("tile abandoned"), "the worker finished the cancelled tile:\n{log}");
}

/// A job's life as a farm user drives it from the command line: named at submission, it
/// fails, is requeued, paused (and stays paused through a restart: a worker asking gets
/// nothing), resumed and finished; a re-run of it makes the same bytes; its event log
/// tells each step.
#[test]
fn a_failed_job_is_requeued_paused_resumed_and_rerun_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let scene = tmp.path().join("sphere.xml");
    std::fs::write(&scene, sphere_xml(32, 32, 4)).unwrap();
    let mut server = Server::start(&data, 0, &[]);
    let url = server.url.clone();
    let out = tessera(&[
        "submit",
        scene.to_str().unwrap(),
        "--name",
        "  Sphere study ",
        "--tile-size",
        "16",
        "--server",
        &url,
    ]);
    let job = out.lines().last().unwrap().trim().to_string();
    let v = server.json(&format!("/api/v1/jobs/{job}"));
    assert_eq!((v["name"].as_str(), v["paused"].as_bool()), (Some("Sphere study"), Some(false)), "{v}");
    // Found by its name, case-insensitively.
    let page = server.json("/api/v1/jobs?search=sphere%20STUDY");
    assert_eq!(page["jobs"].as_array().map(Vec::len), Some(1), "{page}");
    // A name is one line of at most 200 characters.
    let long = "n".repeat(201);
    for bad in ["two\nlines", long.as_str()] {
        let xml = sphere_xml(8, 8, 1);
        let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml")).text("name", bad);
        let (code, body) = http(agent().post(&format!("{url}/api/v1/jobs")).send(form));
        assert_eq!(code, 400, "{}", String::from_utf8_lossy(&body));
    }
    // Nothing finished: no archive, and no view at an exposure.
    assert_eq!(server.get(&format!("/api/v1/jobs/{job}/outputs")).0, 409);
    assert_eq!(server.get(&format!("/api/v1/jobs/{job}/images/ball.png?exposure=1")).0, 409);
    // Two workers fail every tile they get, until the job fails.
    let ws = [register(&server), register(&server)];
    'failing: for _ in 0..3 {
        for w in &ws {
            let t = w.ask();
            if t["kind"] != "tile" {
                break 'failing;
            }
            let tile = t["tile"].as_u64().unwrap();
            w.post(&format!("/jobs/{job}/tiles/{tile}/failure"), json!({ "error": "no such texture" }));
        }
    }
    server.wait_state(&job, "failed", Duration::from_secs(10));
    let err = std::process::Command::new(bin("tessera")).args(["pause", &job, "--server", &url]).output().unwrap();
    let words = String::from_utf8_lossy(&err.stderr);
    assert!(!err.status.success() && words.contains("cannot change") && words.contains("failed"), "{words}");
    let out = tessera(&["requeue", &job, "--server", &url]);
    assert!(out.contains("again"), "{out}");
    assert_eq!(server.json(&format!("/api/v1/jobs/{job}"))["error"], Value::Null);
    tessera(&["pause", &job, "--server", &url]);
    tessera(&["priority", &job, "3.0", "--server", &url]);
    server.kill();
    let mut server = Server::start(&data, 0, &[]);
    let v = server.json(&format!("/api/v1/jobs/{job}"));
    assert_eq!((v["paused"].as_bool(), v["priority"].as_i64()), (Some(true), Some(3)), "{v}");
    assert_eq!(register(&server).ask()["kind"], "idle", "a paused job handed out a tile");
    server.kill();
    let server = Server::start(&data, 1, &[]);
    let url = server.url.clone();
    tessera(&["resume", &job, "--server", &url]);
    server.wait_state(&job, "done", Duration::from_secs(60));
    let out = tessera(&["rerun", &job, "--server", &url]);
    let again = out.lines().last().unwrap().trim().to_string();
    assert_ne!(again, job);
    let v = server.wait_state(&again, "done", Duration::from_secs(60));
    assert_eq!((v["name"].as_str(), v["priority"].as_i64()), (Some("Sphere study"), Some(3)), "{v}");
    let (_, first) = server.get(&format!("/api/v1/jobs/{job}/images/ball.exr"));
    let (_, second) = server.get(&format!("/api/v1/jobs/{again}/images/ball.exr"));
    assert!(first.len() > 1000 && first == second, "a re-run made other bytes");
    // Every finished file in one tar, under the job's id, the bytes served one by one.
    let (code, tar_bytes) = server.get(&format!("/api/v1/jobs/{job}/outputs"));
    assert_eq!(code, 200);
    let mut names = Vec::new();
    for entry in tar::Archive::new(&tar_bytes[..]).entries().unwrap() {
        let mut entry = entry.unwrap();
        let name = entry.path().unwrap().to_string_lossy().into_owned();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut bytes).unwrap();
        let file = name.strip_prefix(&format!("{job}/")).unwrap_or_else(|| panic!("{name} is not under the job's id"));
        assert_eq!(server.get(&format!("/api/v1/jobs/{job}/images/{file}")).1, bytes, "{name}");
        names.push(file.to_string());
    }
    names.sort();
    assert_eq!(names, ["ball.exr", "ball.png"]);
    // The viewer's look: the EXR at an exposure and gamma, as a PNG of the image's size;
    // out of bounds, or asked of the EXR, it is refused.
    let (code, png) = server.get(&format!("/api/v1/jobs/{job}/images/ball.png?exposure=1.5&gamma=2.2"));
    assert_eq!(code, 200);
    let view = image::load_from_memory(&png).unwrap();
    assert_eq!((view.width(), view.height()), (32, 32));
    let scene_png = server.get(&format!("/api/v1/jobs/{job}/images/ball.png")).1;
    assert_ne!(png, scene_png, "the scene's PNG, not a look");
    // A scene that clamps (no tone mapping) at 0 stops and gamma 1 is its own PNG, to
    // the rounding.
    let (_, flat) = server.get(&format!("/api/v1/jobs/{job}/images/ball.png?exposure=0&gamma=1"));
    let (a, b) =
        (image::load_from_memory(&flat).unwrap().to_rgb8(), image::load_from_memory(&scene_png).unwrap().to_rgb8());
    let worst = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| x.abs_diff(*y)).max();
    assert!(worst.is_some_and(|d| d <= 1), "0 stops is {worst:?} from the scene's PNG");
    for bad in ["ball.png?exposure=25", "ball.png?gamma=0", "ball.png?exposure=NaN", "ball.exr?exposure=1"] {
        let (code, body) = server.get(&format!("/api/v1/jobs/{job}/images/{bad}"));
        assert!(code == 400 || code == 409, "{bad}: {code} {}", String::from_utf8_lossy(&body));
    }
    let log = tessera(&["events", &job, "--server", &url]);
    let kinds: Vec<&str> = log.lines().filter_map(|l| l.split_whitespace().nth(2)).collect();
    for k in ["submitted", "started", "tile_failed", "failed", "requeued", "paused", "priority", "resumed"] {
        assert!(kinds.contains(&k), "no {k} in the log:\n{log}");
    }
    assert_eq!(kinds.last(), Some(&"done"), "{log}");
    assert!(log.contains("no such texture"), "{log}");
    let v = server.json(&format!("/api/v1/jobs/{again}/events"));
    assert!(v["events"][0]["detail"].as_str().unwrap().contains(&job), "{v}");
}
