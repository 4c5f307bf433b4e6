//! The server's logs as an operator reads them: one line per refused request with its
//! method, path, status, latency and request id (the id also on the answer), as JSON
//! with `--log-format json`, and text without colour codes when stderr is not a terminal.

mod support;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use support::*;

/// Runs a server with `format`, asks it for a job that does not exist, stops it; its
/// stderr and the answer's request id.
fn one_refusal(format: &str) -> (String, String) {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("server.log");
    let port = free_port();
    let mut child = Command::new(bin("tessera-server"))
        .args(["--listen", &format!("127.0.0.1:{port}"), "--workers", "0", "--log-format", format, "--data"])
        .arg(tmp.path().join("data"))
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
        .spawn()
        .unwrap();
    let url = format!("http://127.0.0.1:{port}/api/v1/jobs/nope");
    let t0 = Instant::now();
    let id = loop {
        if let Ok(r) = agent().get(&url).call() {
            assert_eq!(r.status().as_u16(), 404);
            break r.headers().get("x-request-id").expect("a request id on the answer").to_str().unwrap().to_string();
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the server did not come up");
        std::thread::sleep(Duration::from_millis(50));
    };
    // SIGTERM: a clean stop flushes the log.
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    child.wait().unwrap();
    (std::fs::read_to_string(&log).unwrap(), id)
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
