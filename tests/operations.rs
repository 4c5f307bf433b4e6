//! The farm as an operator watches it: the server's logs (one line per refused request
//! with its method, path, status, latency and request id, the id also on the answer; as
//! JSON with `--log-format json`, and text without colour codes off a terminal), and
//! `/metrics` in Prometheus' text format.

mod support;

use serde_json::json;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use support::*;

/// Runs a server (`workers` local workers) logging as `format` at `rust_log`, calls
/// `requests` with its URL, stops it; its stderr.
fn logged_server(format: &str, rust_log: &str, workers: usize, requests: impl FnOnce(&str)) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("server.log");
    let port = free_port();
    let mut child = KillOnDrop(
        Command::new(bin("tessera-server"))
            .args(["--listen", &format!("127.0.0.1:{port}"), "--workers", &workers.to_string(), "--threads", "1"])
            .args(["--log-format", format, "--data"])
            .arg(tmp.path().join("data"))
            .env("TESSERA_WORKER_BIN", bin("tessera-worker"))
            .env("RUST_LOG", rust_log)
            .stdout(Stdio::null())
            .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
            .spawn()
            .unwrap(),
    );
    let url = format!("http://127.0.0.1:{port}");
    let t0 = Instant::now();
    while agent().get(&format!("{url}/api/v1/health")).call().is_err() {
        assert!(t0.elapsed() < Duration::from_secs(30), "the server did not come up");
        std::thread::sleep(Duration::from_millis(50));
    }
    requests(&url);
    // SIGTERM: a clean stop flushes the log.
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    child.wait().unwrap();
    std::fs::read_to_string(&log).unwrap()
}

/// As `logged_server`, with every request logged: asks for a job that does not exist;
/// the log and the answer's request id.
fn one_refusal(format: &str) -> (String, String) {
    let mut id = String::new();
    let log = logged_server(format, "info,tower_http=debug", 0, |url| {
        let r = agent().get(&format!("{url}/api/v1/jobs/nope")).call().unwrap();
        assert_eq!(r.status().as_u16(), 404);
        id = r.headers().get("x-request-id").expect("a request id on the answer").to_str().unwrap().to_string();
    });
    (log, id)
}

/// At `info` the log holds a line per job event, not per request: a refusal repeated
/// ten times within a minute says so once; a refused scene says why; a job says it was
/// submitted, started, done and deleted, once each.
#[test]
fn the_log_tells_job_events_and_repeated_refusals_not_every_request() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.xml");
    std::fs::write(&bad, "<Scene><Cameras></Scene>").unwrap();
    let log = logged_server("text", "info", 1, |url| {
        for _ in 0..12 {
            assert_eq!(http(agent().get(&format!("{url}/api/v1/jobs/nope")).call()).0, 404);
        }
        let form = ureq::unversioned::multipart::Form::new()
            .part("scene", ureq::unversioned::multipart::Part::bytes(b"<Scene><Cameras></Scene>").file_name("bad.xml"));
        assert_eq!(http(agent().post(&format!("{url}/api/v1/jobs")).send(form)).0, 422);
        let out = Command::new(bin("tessera"))
            .args(["submit"])
            .arg(repo().join("scenes/demo/showcase.xml"))
            .args(["--server", url, "--wait", tmp.path().join("out").to_str().unwrap()])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let job = String::from_utf8_lossy(&out.stdout).lines().next().unwrap().to_string();
        let (code, _) = http(agent().delete(&format!("{url}/api/v1/jobs/{job}")).call());
        assert_eq!(code, 204, "an ended job is deleted at once");
    });
    let count = |what: &str| log.lines().filter(|l| l.contains(what)).count();
    assert_eq!(count("10 requests answered 404 within a minute"), 1, "{log}");
    assert_eq!(count("answered status=404"), 0, "a refusal logged on its own at info:\n{log}");
    let refused = log.lines().find(|l| l.contains("refused:") && l.contains("invalid_scene"));
    let refused = refused.unwrap_or_else(|| panic!("no line says why the scene was refused:\n{log}"));
    assert!(refused.contains("bad.xml"), "{refused}");
    for event in ["job accepted", "job started", "job done", "job deleted"] {
        assert_eq!(count(event), 1, "{event}:\n{log}");
    }
}

#[test]
fn refusals_are_logged_with_their_request_id_as_json_or_plain_text() {
    let (json, id) = one_refusal("json");
    let line = json
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["fields"]["status"] == 404)
        .unwrap_or_else(|| panic!("no JSON line for the 404:\n{json}"));
    assert_eq!(line["span"]["id"], id.as_str(), "{line}");
    assert_eq!(line["span"]["method"], "GET");
    assert_eq!(line["span"]["path"], "/api/v1/jobs/nope");
    assert!(line["fields"]["latency_ms"].as_f64().is_some(), "{line}");
    let (text, id) = one_refusal("text");
    assert!(!text.contains('\u{1b}'), "colour codes in a log that is not a terminal:\n{text}");
    assert!(text.lines().any(|l| l.contains("status=404") && l.contains(&format!("id={id}"))), "{text}");
}

#[test]
fn metrics_count_jobs_tiles_workers_and_throughput() {
    let tmp = tempfile::tempdir().unwrap();
    const ADMIN: &str = "metrics-admin-token-0123";
    let server = Server::start(&tmp.path().join("data"), 1, &["--admin-token", ADMIN, "--tile-size", "64"]);
    let out = Command::new(bin("tessera"))
        .args(["submit"])
        .arg(repo().join("scenes/demo/showcase.xml"))
        .args(["--server", &server.url, "--wait", tmp.path().join("out").to_str().unwrap()])
        .env("TESSERA_TOKEN", ADMIN)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let job = server.json(&format!("/api/v1/jobs/{}", String::from_utf8_lossy(&out.stdout).lines().next().unwrap()));
    let tiles = job["tiles_total"].as_u64().unwrap();
    // The admin's, like the workers list.
    let (code, _) = http(agent().get(&format!("{}/metrics", server.url)).call());
    assert_eq!(code, 401);
    let (code, body) = server.get("/metrics");
    assert_eq!(code, 200);
    let text = String::from_utf8(body).unwrap();
    let value = |name: &str| -> f64 {
        let line = text.lines().find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '));
        line.unwrap_or_else(|| panic!("no {name} in\n{text}")).rsplit(' ').next().unwrap().parse().unwrap()
    };
    assert_eq!(value("tessera_jobs{state=\"done\"}"), 1.0);
    assert_eq!(value("tessera_jobs{state=\"running\"}"), 0.0);
    assert_eq!(value("tessera_tiles{state=\"done\"}"), tiles as f64);
    assert_eq!(value("tessera_tiles{state=\"queued\"}"), 0.0);
    assert_eq!(value("tessera_workers"), 1.0);
    assert_eq!(value("tessera_tile_render_seconds_count"), tiles as f64);
    assert_eq!(value("tessera_tile_round_trip_seconds_count"), tiles as f64);
    assert!(value("tessera_tile_render_seconds_sum") > 0.0);
    // The demo: 640×360 at 4 spp and 360×360 at 1 spp.
    assert_eq!(value("tessera_pixel_samples_total"), (640 * 360 * 4 + 360 * 360) as f64);
    assert!(value("tessera_uploaded_bytes_total{kind=\"job\"}") > 1000.0);
    assert_eq!(value("tessera_uploaded_bytes_total{kind=\"tile\"}"), ((640 * 360 + 360 * 360) * 12) as f64);
    assert_eq!(value("tessera_jobs_ended_total{state=\"done\"}"), 1.0);
    // The scrape without a token was answered 401, and counted so.
    assert_eq!(value("tessera_http_requests_total{route=\"metrics\",code=\"401\"}"), 1.0);
    assert!(value("tessera_http_requests_total{route=\"workers\",code=\"200\"}") >= 1.0);
    // The process, as Prometheus' client libraries name it.
    assert!(value("process_cpu_seconds_total") > 0.0);
    assert!(value("process_resident_memory_bytes") > 1e6);
    assert!(value("process_open_fds") > 3.0);
    let started = value("process_start_time_seconds");
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    assert!(started <= now && started > now - 3600.0, "started at {started}, now {now}");
    assert!(text.contains(&format!("tessera_build_info{{version=\"{}\"", env!("CARGO_PKG_VERSION"))), "{text}");
}

/// Prometheus scrapes with a token of its own, which opens /metrics and nothing else;
/// the admin token still reads it; a client token does not.
#[test]
fn metrics_have_a_credential_of_their_own() {
    let tmp = tempfile::tempdir().unwrap();
    const SCRAPE: &str = "metrics-scrape-token-0123";
    const CLIENT: &str = "metrics-client-token-0123";
    let server = Server::start(
        &tmp.path().join("data"),
        0,
        &["--token", CLIENT, "--admin-token", "metrics-admin-token-0123", "--metrics-token", SCRAPE],
    );
    let get = |path: &str, token: &str| {
        http(agent().get(&format!("{}{path}", server.url)).header("Authorization", format!("Bearer {token}")).call())
    };
    let (code, body) = get("/metrics", SCRAPE);
    assert_eq!(code, 200, "{}", String::from_utf8_lossy(&body));
    assert!(String::from_utf8_lossy(&body).contains("tessera_jobs{state=\"queued\"} 0"));
    assert_eq!(get("/metrics", "metrics-admin-token-0123").0, 200);
    assert_eq!(get("/metrics", CLIENT).0, 403);
    assert_eq!(get("/metrics", "metrics-nobody-token-0123").0, 401);
    let bundle = format!("/api/v1/bundles/{}", "a".repeat(64));
    for path in ["/api/v1/jobs", "/api/v1/workers", bundle.as_str()] {
        assert_eq!(get(path, SCRAPE).0, 401, "the metrics token opened {path}");
    }
    // A server with a metrics token and no client token answers the scrape to any Host
    // (its credential is configured), and nothing without the token.
    let open = Server::start(&tmp.path().join("open"), 0, &["--metrics-token", SCRAPE]);
    let scrape = |token: Option<&str>| {
        let mut r = agent().get(&format!("{}/metrics", open.url)).header("Host", "10.0.0.5");
        if let Some(t) = token {
            r = r.header("Authorization", format!("Bearer {t}"));
        }
        http(r.call()).0
    };
    assert_eq!(scrape(Some(SCRAPE)), 200);
    assert_eq!(scrape(None), 401);
    // Its OpenAPI document says so.
    let doc = server.json("/api/v1/openapi.json");
    assert_eq!(
        doc["paths"]["/metrics"]["get"]["security"][0],
        json!({ "metrics": [] }),
        "{}",
        doc["paths"]["/metrics"]
    );
}

#[test]
fn a_render_time_past_any_duration_is_dropped_not_a_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let scene = repo().join("scenes/demo/showcase.xml");
    let out = Command::new(bin("tessera"))
        .args(["submit", scene.to_str().unwrap(), "--server", &server.url])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let w = FakeWorker::register(&server.url, None);
    let a = w.lease();
    let n = (a["rect"]["width"].as_u64().unwrap() * a["rect"]["height"].as_u64().unwrap() * 3) as usize;
    let px: Vec<u8> = std::iter::repeat_n(0.5f32.to_le_bytes(), n).flatten().collect();
    for ms in ["1e300", "-5", "NaN", "soon"] {
        let r = agent()
            .put(&w.url(&format!("/jobs/{}/tiles/{}", a["job_id"].as_str().unwrap(), a["tile"])))
            .header("Authorization", w.bearer())
            .header("x-tessera-render-ms", ms)
            .send(&px[..]);
        assert_eq!(http(r).0, 200, "{ms}");
    }
    // Counted from the book's events, a moment after the answer.
    wait_for_metric(&server, "tessera_tile_round_trip_seconds_count 1");
    let (_, body) = server.get("/metrics");
    let text = String::from_utf8(body).unwrap();
    assert!(text.contains("tessera_tile_render_seconds_count 0"), "{text}");
    // A tile failure is counted.
    let b = w.lease();
    let (code, v) = w
        .post(&format!("/jobs/{}/tiles/{}/failure", b["job_id"].as_str().unwrap(), b["tile"]), json!({ "error": "x" }));
    assert_eq!(code, 200, "{v}");
    wait_for_metric(&server, "tessera_tile_failures_total 1");
    // A worker that signs off is counted as gone so.
    let (code, _) = http(agent().delete(&w.url("")).header("Authorization", w.bearer()).call());
    assert_eq!(code, 204);
    wait_for_metric(&server, "tessera_workers_gone_total{why=\"signed_off\"} 1");
}
