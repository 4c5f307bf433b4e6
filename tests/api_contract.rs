//! The API's contract as a client generator sees it: the OpenAPI 3.1 document at
//! /api/v1/openapi.json lists exactly the routes the server serves (each documented
//! method answers, every other method is 405), its viewer is at /api/docs, and
//! schemathesis, driving every operation from the document with valid and invalid
//! requests, finds no answer the document does not describe.

mod support;

use std::process::Command;
use support::*;

const CLIENT: &str = "contract-client-0123456789";
const ADMIN: &str = "contract-admin-0123456789";
const WORKER: &str = "contract-worker-0123456789";

fn start(data: &std::path::Path) -> Server {
    Server::start(data, 0, &["--token", CLIENT, "--admin-token", ADMIN, "--worker-token", WORKER])
}

fn document(server: &Server) -> serde_json::Value {
    let (code, body) = http(agent().get(&format!("{}/api/v1/openapi.json", server.url)).call());
    assert_eq!(code, 200);
    serde_json::from_slice(&body).expect("the document is JSON")
}

/// A request with the admin token, whatever its method.
fn call(server: &Server, method: &str, path: &str) -> (u16, serde_json::Value) {
    let url = format!("{}{path}", server.url);
    let req = ureq::http::Request::builder()
        .method(method)
        .uri(&url)
        .header("Authorization", format!("Bearer {ADMIN}"))
        .body(())
        .unwrap();
    let (code, body) = http(agent().run(req));
    (code, serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null))
}

#[test]
fn the_document_lists_exactly_the_routes_served() {
    let tmp = tempfile::tempdir().unwrap();
    let server = start(&tmp.path().join("data"));
    let doc = document(&server);
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"), "{}", doc["openapi"]);
    let paths = doc["paths"].as_object().expect("paths");
    assert!(paths.len() >= 15, "only {} paths documented", paths.len());
    const METHODS: [&str; 5] = ["get", "put", "post", "delete", "patch"];
    for (path, item) in paths {
        // Any value reaches the handler: what matters is that the router has the route.
        let concrete = path
            .replace("{hash}", &"0".repeat(64))
            .replace("{tile}", "0")
            .replace("{file}", "x.png")
            .replace(['{', '}'], "");
        for m in METHODS {
            let (code, body) = call(&server, &m.to_uppercase(), &concrete);
            if item.get(m).is_some() {
                assert_ne!(code, 405, "{m} {path} is documented but not served");
                assert_ne!(body["error"]["message"], "no such route", "{m} {path} is documented but not served");
                let op = &item[m];
                assert!(op["responses"].get(code.to_string()).is_some(), "{m} {path} answered {code}, undocumented");
            } else {
                assert_eq!(code, 405, "{m} {path} is served but not documented ({body})");
                assert_eq!(body["error"]["code"], "method_not_allowed");
            }
        }
    }
    // A path the document lacks is the JSON 404, not some route served on the side.
    let (code, body) = call(&server, "GET", "/api/v1/not-a-route");
    assert_eq!((code, body["error"]["message"].as_str()), (404, Some("no such route")));
    // The only routes outside the document are its viewer's; the router registers every
    // other route through `routes!`, which documents it.
    for f in std::fs::read_dir(repo().join("server/src/api")).unwrap() {
        let path = f.unwrap().path();
        let api = std::fs::read_to_string(&path).unwrap();
        assert!(!api.contains(".route("), "{} registers a route outside the document", path.display());
    }
    let (code, page) = http(agent().get(&format!("{}/api/docs/", server.url)).call());
    assert_eq!(code, 200);
    assert!(String::from_utf8_lossy(&page).contains("swagger"), "the docs page is not Swagger UI");
    // Its scripts come from the server (vendored), not from a CDN.
    let (code, js) = http(agent().get(&format!("{}/api/docs/swagger-ui-bundle.js", server.url)).call());
    assert_eq!(code, 200);
    assert!(js.len() > 100_000, "swagger-ui-bundle.js is {} bytes", js.len());
}

/// The `schemathesis` command: on PATH, or beside the Python that has the package (a
/// fresh pip install may not be on PATH yet); under CI its absence fails the test.
fn schemathesis() -> Option<std::path::PathBuf> {
    let runs = |p: &std::path::Path| Command::new(p).arg("--version").output().is_ok_and(|o| o.status.success());
    let on_path = std::path::PathBuf::from("schemathesis");
    if runs(&on_path) {
        return Some(on_path);
    }
    let scripts = Command::new("python3")
        .args(["-c", "import sysconfig; print(sysconfig.get_path('scripts'))"])
        .output()
        .ok()
        .map(|o| std::path::PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()).join("schemathesis"));
    if let Some(p) = scripts.filter(|p| runs(p)) {
        return Some(p);
    }
    skip(&current_test(), "schemathesis is not installed (pip install schemathesis; .ci/run installs it)");
    None
}

#[test]
fn schemathesis_finds_no_answer_the_document_does_not_describe() {
    let Some(st) = schemathesis() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let server = start(&tmp.path().join("data"));
    // A job (queued: no workers) for the job routes to find.
    let job = submit_as(&server.url, CLIENT, &repo().join("scenes/demo/showcase.xml"), &[]);
    let report = out_dir("schemathesis");
    let run = Command::new(&st)
        .args(["--config-file"])
        .arg(repo().join("tests/schemathesis.toml"))
        .args(["run", &format!("{}/api/v1/openapi.json", server.url)])
        // One worker: hypothesis is not thread-safe in every version.
        .args(["--workers", "1", "--max-examples", "25", "--seed", "1", "--no-color"])
        .arg("--report-dir")
        .arg(&report)
        .args(["--report", "junit"])
        .env("TESSERA_ADMIN_TOKEN", ADMIN)
        .env("TESSERA_WORKER_TOKEN", WORKER)
        .env("TESSERA_JOB_ID", &job)
        // Its cache (`.schemathesis/`) goes in the working folder: the report's, not the repo.
        .current_dir(&report)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "schemathesis found failures:\n{text}\n{}", String::from_utf8_lossy(&run.stderr));
    assert!(text.contains("passed"), "{text}");
}

#[test]
fn entity_tags_answer_304_until_something_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let server = start(&tmp.path().join("data"));
    let job = submit_as(&server.url, ADMIN, &repo().join("scenes/demo/showcase.xml"), &[]);
    let get = |path: &str, tag: Option<&str>| {
        let mut r = agent().get(&format!("{}{path}", server.url)).header("Authorization", format!("Bearer {ADMIN}"));
        if let Some(t) = tag {
            r = r.header("If-None-Match", t);
        }
        let resp = r.call().unwrap();
        let etag = resp.headers().get("etag").map(|v| v.to_str().unwrap().to_string());
        (resp.status().as_u16(), etag)
    };
    for path in [format!("/api/v1/jobs/{job}"), format!("/api/v1/jobs/{job}/tiles"), "/api/v1/jobs".to_string()] {
        let (code, tag) = get(&path, None);
        let tag = tag.unwrap_or_else(|| panic!("{path}: no ETag"));
        assert_eq!(code, 200);
        assert_eq!(get(&path, Some(&tag)), (304, Some(tag.clone())), "{path}: unchanged, so 304");
        assert_eq!(get(&path, Some("\"other\"")).0, 200, "{path}: another tag gets the body");
    }
    // A change (the job cancelled) is a new version: the old tag gets the body again.
    let (_, before) = get(&format!("/api/v1/jobs/{job}"), None);
    let cancel = agent()
        .post(&format!("{}/api/v1/jobs/{job}/cancel", server.url))
        .header("Authorization", format!("Bearer {ADMIN}"))
        .send_empty()
        .unwrap();
    assert_eq!(cancel.status().as_u16(), 200);
    let (code, after) = get(&format!("/api/v1/jobs/{job}"), before.as_deref());
    assert_eq!(code, 200);
    assert_ne!(after, before);
}
