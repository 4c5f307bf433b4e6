//! Who may do what, end to end against a real server and workers on loopback: client
//! tokens and job owners, the admin token, worker tokens and per-worker secrets, bundles,
//! the lease cap, a non-loopback start without tokens, requests from other origins, slow
//! clients, and a worker given a URL it cannot speak. SECURITY.md lists what these show.

mod support;

use serde_json::{json, Value};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use support::*;
use ureq::unversioned::multipart::{Form, Part};

const ALICE: &str = "alice-token-0123456789";
const BOB: &str = "bob-token-0123456789ab";
const ADMIN: &str = "admin-token-0123456789";
const WORKERS: &str = "worker-token-0123456789";

fn ball_xml(w: u32, spp: u32) -> String {
    format!(
        r#"<Scene>
  <BackgroundColor>10 20 30</BackgroundColor>
  <Cameras><Camera id="1"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance>
    <ImageResolution>{w} {w}</ImageResolution><NumSamples>{spp}</NumSamples><ImageName>ball.png</ImageName></Camera></Cameras>
  <Lights><AmbientLight>40 40 40</AmbientLight><PointLight id="1"><Position>4 4 4</Position><Intensity>5000 5000 5000</Intensity></PointLight></Lights>
  <Materials><Material id="1"><AmbientReflectance>1 1 1</AmbientReflectance><DiffuseReflectance>0.5 0.3 0.2</DiffuseReflectance>
    <SpecularReflectance>0 0 0</SpecularReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects>
</Scene>"#
    )
}

fn with_token<B>(r: ureq::RequestBuilder<B>, token: Option<&str>) -> ureq::RequestBuilder<B> {
    match token {
        Some(t) => r.header("Authorization", format!("Bearer {t}")),
        None => r,
    }
}

fn as_json(r: (u16, Vec<u8>)) -> (u16, Value) {
    (r.0, serde_json::from_slice(&r.1).unwrap_or(Value::Null))
}

fn get(server: &Server, token: Option<&str>, path: &str) -> (u16, Value) {
    as_json(http(with_token(agent().get(&format!("{}{path}", server.url)), token).call()))
}

fn delete(server: &Server, token: Option<&str>, path: &str) -> (u16, Value) {
    as_json(http(with_token(agent().delete(&format!("{}{path}", server.url)), token).call()))
}

fn post_empty(server: &Server, token: Option<&str>, path: &str) -> (u16, Value) {
    as_json(http(with_token(agent().post(&format!("{}{path}", server.url)), token).send_empty()))
}

fn submit(server: &Server, token: Option<&str>, xml: &str) -> (u16, Value) {
    let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml")).text("tile_size", "16");
    as_json(http(with_token(agent().post(&format!("{}/api/v1/jobs", server.url)), token).send(form)))
}

fn wait_done(server: &Server, token: &str, job: &str) {
    let t0 = Instant::now();
    loop {
        let (code, v) = get(server, Some(token), &format!("/api/v1/jobs/{job}"));
        assert_eq!(code, 200, "{v}");
        if v["state"] == "done" {
            return;
        }
        assert!(v["state"] == "queued" || v["state"] == "running", "{v}");
        assert!(t0.elapsed() < Duration::from_secs(120), "job {job} did not finish: {v}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn secured(data: &std::path::Path, workers: usize) -> Server {
    let tokens = format!("{ALICE},{BOB}");
    Server::start(data, workers, &["--token", &tokens, "--admin-token", ADMIN, "--worker-token", WORKERS])
}

#[test]
fn client_tokens_own_their_jobs_and_the_admin_sees_all() {
    let tmp = tempfile::tempdir().unwrap();
    // The local pool registers with the token the server made for it.
    let server = secured(&tmp.path().join("data"), 1);
    let xml = ball_xml(32, 1);

    // No token, or a wrong one: 401 with the JSON error body, and nothing is stored.
    for token in [None, Some("not-a-token-at-all-000")] {
        let (code, v) = submit(&server, token, &xml);
        assert_eq!((code, v["error"]["code"].as_str()), (401, Some("unauthorized")), "{v}");
        let (code, v) = get(&server, token, "/api/v1/jobs");
        assert_eq!(code, 401, "{v}");
    }
    let (_, v) = get(&server, Some(ADMIN), "/api/v1/jobs");
    assert_eq!(v["jobs"].as_array().unwrap().len(), 0, "a refused upload was stored: {v}");

    // Alice's job renders; it is hers.
    let (code, v) = submit(&server, Some(ALICE), &xml);
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    wait_done(&server, ALICE, &job);
    let (code, _) = get(&server, Some(ALICE), &format!("/api/v1/jobs/{job}/images/ball.png"));
    assert_eq!(code, 200);

    // Bob does not see it: 404 for every route, as if it did not exist.
    let (_, v) = get(&server, Some(BOB), "/api/v1/jobs");
    assert_eq!(v["jobs"].as_array().unwrap().len(), 0, "{v}");
    for path in [format!("/api/v1/jobs/{job}"), format!("/api/v1/jobs/{job}/images/ball.png")] {
        let (code, v) = get(&server, Some(BOB), &path);
        assert_eq!((code, v["error"]["code"].as_str()), (404, Some("not_found")), "{path}: {v}");
    }
    let (code, _) = post_empty(&server, Some(BOB), &format!("/api/v1/jobs/{job}/cancel"));
    assert_eq!(code, 404);
    let (code, _) = delete(&server, Some(BOB), &format!("/api/v1/jobs/{job}"));
    assert_eq!(code, 404);
    let (code, _) = get(&server, Some(BOB), &format!("/api/v1/jobs?after={job}"));
    assert_eq!(code, 404, "paging after another client's job");

    // The workers list is the admin's; the admin sees every job.
    let (code, v) = get(&server, Some(ALICE), "/api/v1/workers");
    assert_eq!((code, v["error"]["code"].as_str()), (403, Some("forbidden")), "{v}");
    let (code, v) = get(&server, Some(ADMIN), "/api/v1/workers");
    assert_eq!(code, 200, "{v}");
    assert_eq!(v.as_array().unwrap().len(), 1, "the local worker: {v}");
    let (_, v) = get(&server, Some(ADMIN), "/api/v1/jobs");
    assert_eq!(v["jobs"][0]["id"], job.as_str(), "{v}");

    // The bundle: to its owner, not to another client nor to anyone without a token.
    let bundle = bundle_hash(tmp.path(), &xml);
    let path = format!("/api/v1/bundles/{bundle}");
    assert_eq!(get(&server, None, &path).0, 401);
    assert_eq!(get(&server, Some(BOB), &path).0, 404);
    assert_eq!(http(with_token(agent().get(&format!("{}{path}", server.url)), Some(ALICE)).call()).0, 200);

    // The command line sends its token from --token or TESSERA_TOKEN.
    let out = Command::new(bin("tessera"))
        .args(["status", &job, "--json", "--server", &server.url])
        .env("TESSERA_TOKEN", ALICE)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"done\""));
    let out = Command::new(bin("tessera")).args(["status", &job, "--server", &server.url]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("401") && err.contains("--token"), "{err}");

    // Alice deletes her job.
    let (code, _) = delete(&server, Some(ALICE), &format!("/api/v1/jobs/{job}"));
    assert_eq!(code, 204);
    assert_eq!(get(&server, Some(ADMIN), &format!("/api/v1/jobs/{job}")).0, 404);
}

/// The bundle hash of a one-file upload `ball.xml`: bundles are canonical tars, so the
/// client can compute what the server stored.
fn bundle_hash(dir: &std::path::Path, xml: &str) -> String {
    let p = dir.join("bundle-ball.xml");
    std::fs::write(&p, xml).unwrap();
    let files = std::collections::BTreeMap::from([("ball.xml".to_string(), p)]);
    tessera_proto::bundle::pack(&files, std::io::sink()).unwrap().0.hash
}

#[test]
fn workers_need_the_worker_token_and_their_own_secret() {
    let tmp = tempfile::tempdir().unwrap();
    let server = secured(&tmp.path().join("data"), 0);
    let (code, v) = submit(&server, Some(ALICE), &ball_xml(64, 1));
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();

    // Registration: no token, a client token, a wrong token: 401.
    for token in [None, Some(ALICE), Some("worker-token-9876543210")] {
        let r = with_token(agent().post(&format!("{}/api/v1/workers", server.url)), token)
            .send_json(json!({ "hostname": "x", "threads": 1, "protocol": tessera_proto::wire::PROTOCOL }));
        let (code, v) = as_json(http(r));
        assert_eq!(code, 401, "{token:?}: {v}");
    }
    // The right token, another release's protocol (or none, as before it was sent): 409,
    // naming both.
    for body in [json!({ "hostname": "x", "threads": 1, "protocol": 1 }), json!({ "hostname": "x", "threads": 1 })] {
        let r = with_token(agent().post(&format!("{}/api/v1/workers", server.url)), Some(WORKERS)).send_json(&body);
        let (code, v) = as_json(http(r));
        assert_eq!((code, v["error"]["code"].as_str()), (409, Some("protocol")), "{body}: {v}");
        let msg = v["error"]["message"].as_str().unwrap();
        let ours = tessera_proto::wire::PROTOCOL;
        let named =
            if body.get("protocol").is_some() { "this worker speaks protocol 1" } else { "names no `protocol`" };
        assert!(
            msg.contains(named)
                && [format!("this server {ours}"), format!("speaks protocol {ours}")].iter().any(|s| msg.contains(s)),
            "{msg}"
        );
    }
    let mallory = FakeWorker::register(&server.url, Some(WORKERS));
    let honest = FakeWorker::register(&server.url, Some(WORKERS));
    // Another worker's id with my secret, a made-up id, no secret: 401, no tile handed out.
    let forged = agent().post(&honest.url("/work")).header("Authorization", mallory.bearer()).send_empty();
    assert_eq!(http(forged).0, 401);
    let (code, _) = as_json(http(agent().post(&honest.url("/work")).send_empty()));
    assert_eq!(code, 401);
    let fake = FakeWorker { id: "w99-abc".into(), ..FakeWorker::register(&server.url, Some(WORKERS)) };
    assert_eq!(fake.post("/work", Value::Null).0, 401);

    // A worker holds a few leases at most: it cannot sit on the job's tiles.
    let mut held = Vec::new();
    loop {
        let a = mallory.ask();
        if a["kind"] != "tile" {
            break;
        }
        held.push(a);
        assert!(held.len() <= 8, "a worker was handed more than 8 tiles at once");
    }
    assert_eq!(held.len(), 4, "the lease cap");
    // Until one of them hands a result in, registrations from one host share that cap:
    // the other gets a tile once mallory gives one back.
    assert_eq!(honest.ask()["kind"], "idle", "a second registration from this host got a tile");
    let (code, v) = mallory.post(&format!("/jobs/{job}/tiles/{}/failure", held[0]["tile"]), json!({ "error": "x" }));
    assert_eq!(code, 200, "{v}");
    // Its result for the honest worker's tile is refused.
    let theirs = honest.lease();
    let n = (theirs["rect"]["width"].as_u64().unwrap() * theirs["rect"]["height"].as_u64().unwrap() * 3) as usize;
    let red: Vec<u8> = std::iter::repeat_n(1.0f32.to_le_bytes(), n).flatten().collect();
    let (code, v) = mallory.hand_in(&job, theirs["tile"].as_u64().unwrap(), &red);
    assert_eq!((code, v["error"]["code"].as_str()), (409, Some("not_lease_holder")), "{v}");
    // Bundles go to registered workers by their secret.
    let bundle = theirs["bundle"].as_str().unwrap();
    let fetch = |auth: Option<String>| {
        let mut r = agent().get(&format!("{}/api/v1/bundles/{bundle}", server.url));
        if let Some(a) = auth {
            r = r.header("Authorization", a);
        }
        http(r.call()).0
    };
    assert_eq!(fetch(Some(honest.bearer())), 200);
    assert_eq!(fetch(None), 401);
    // A token that is neither a worker's secret nor a client's is told so (401); a client
    // who may not see the bundle is not told it exists (404, above).
    assert_eq!(fetch(Some(format!("Bearer {WORKERS}"))), 401, "the registration token is not a worker's secret");

    // A worker without the token says so and exits, instead of retrying for ever.
    let out = Command::new(bin("tessera-worker"))
        .args(["--server", &server.url, "--threads", "1", "--cache"])
        .arg(tmp.path().join("cache0"))
        .env_remove("TESSERA_WORKER_TOKEN")
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("401") && err.contains("--worker-token"), "{err}");

    // With the token, a real worker renders the job (the tiles others held come back
    // once they sign off) and the image is tessera render's to the byte.
    let (code, _) = as_json(http(agent().delete(&mallory.url("")).header("Authorization", mallory.bearer()).call()));
    assert_eq!(code, 204);
    let (code, _) = as_json(http(agent().delete(&honest.url("")).header("Authorization", honest.bearer()).call()));
    assert_eq!(code, 204);
    let mut w = Command::new(bin("tessera-worker"))
        .args(["--server", &server.url, "--threads", "1", "--cache"])
        .arg(tmp.path().join("cache"))
        .env("TESSERA_WORKER_TOKEN", WORKERS)
        .env("RUST_LOG", "error")
        .spawn()
        .unwrap();
    wait_done(&server, ALICE, &job);
    w.kill().unwrap();
    let _ = w.wait();
    let scene = tmp.path().join("ball.xml");
    std::fs::write(&scene, ball_xml(64, 1)).unwrap();
    let direct = tmp.path().join("direct");
    tessera(&["render", scene.to_str().unwrap(), "--out", direct.to_str().unwrap(), "--exr"]);
    let (code, exr) =
        http(with_token(agent().get(&format!("{}/api/v1/jobs/{job}/images/ball.exr", server.url)), Some(ALICE)).call());
    assert_eq!(code, 200);
    assert!(exr == std::fs::read(direct.join("ball.exr")).unwrap(), "the farm's EXR differs from tessera render");
}

#[test]
fn an_exposed_server_needs_tokens_or_insecure() {
    let tmp = tempfile::tempdir().unwrap();
    // Refused before it binds: nothing listens beyond loopback.
    for extra in [&[][..], &["--token", ALICE][..], &["--worker-token", WORKERS][..]] {
        let out = Command::new(bin("tessera-server"))
            .args(["--listen", "0.0.0.0:0", "--workers", "0", "--data"])
            .arg(tmp.path().join("data"))
            .args(extra)
            .env_remove("TESSERA_TOKEN")
            .env_remove("TESSERA_WORKER_TOKEN")
            .output()
            .unwrap();
        assert!(!out.status.success(), "{extra:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--insecure"), "{err}");
        if !extra.contains(&"--token") {
            assert!(err.contains("--token"), "{err}");
        }
        if !extra.contains(&"--worker-token") {
            assert!(err.contains("--worker-token"), "{err}");
        }
    }
    // --insecure serves, and says so; the test talks to it on loopback only.
    let server = Server::start_at(&tmp.path().join("data"), "0.0.0.0:0", 0, &["--insecure"]);
    let url = server.url.replace("0.0.0.0", "127.0.0.1");
    let (code, body) = http(agent().get(&format!("{url}/api/v1/health")).call());
    assert_eq!(code, 200);
    let v: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!((v["insecure"].as_bool(), v["auth"].as_bool()), (Some(true), Some(false)), "{v}");
    // A server with tokens on loopback is not "insecure".
    let tokened = secured(&tmp.path().join("data2"), 0);
    assert_eq!(get(&tokened, None, "/api/v1/health").1["auth"], true);
}

#[test]
fn pages_of_other_origins_and_other_host_names_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let xml = ball_xml(8, 1);
    let addr = server.url.trim_start_matches("http://").to_string();
    // Requests written whole before the answer is read, as a browser sends a small form:
    // a refusal that comes before the body is read then cannot cut the write short.
    let raw = |method: &str, host: &str, headers: &str, body: &str| {
        let mut c = TcpStream::connect(&addr).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let req = format!(
            "{method} /api/v1/jobs HTTP/1.1\r\nHost: {host}\r\n{headers}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        c.write_all(req.as_bytes()).unwrap();
        let mut answer = Vec::new();
        let _ = c.read_to_end(&mut answer);
        String::from_utf8_lossy(&answer[9..12]).to_string()
    };
    let form = format!(
        "--X\r\nContent-Disposition: form-data; name=\"scene\"; filename=\"ball.xml\"\r\n\r\n{xml}\r\n--X--\r\n"
    );
    let multipart = "Content-Type: multipart/form-data; boundary=X\r\n";
    // A form on another site's page, posted cross-origin.
    assert_eq!(raw("POST", &addr, &format!("Origin: http://evil.example\r\n{multipart}"), &form), "403");
    assert_eq!(raw("POST", &addr, &format!("Origin: null\r\n{multipart}"), &form), "403");
    // The dashboard's own requests (same origin) and tools (no Origin) go through.
    assert_eq!(raw("POST", &addr, &format!("Origin: {}\r\n{multipart}", server.url), &form), "201");
    // DNS rebinding: the page's own name resolving to 127.0.0.1, with its own Host.
    assert_eq!(raw("GET", "evil.example:8080", "", ""), "403");
    assert_eq!(raw("GET", &addr.replace("127.0.0.1", "localhost"), "", ""), "200");
    assert_eq!(raw("GET", &addr, "", ""), "200");
    // No CORS: a preflight for the bearer header gets no Access-Control-Allow-Origin.
    let r = agent()
        .options(&format!("{}/api/v1/jobs", server.url))
        .header("Origin", "http://evil.example")
        .header("Access-Control-Request-Method", "POST")
        .header("Access-Control-Request-Headers", "authorization")
        .call()
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    assert_eq!(server.json("/api/v1/jobs")["jobs"].as_array().unwrap().len(), 1);
}

#[test]
fn slow_clients_are_cut_off_and_the_server_keeps_answering() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(
        &tmp.path().join("data"),
        0,
        &["--header-timeout-secs", "1", "--body-timeout-secs", "1", "--max-connections", "64"],
    );
    let addr = server.url.trim_start_matches("http://").to_string();
    // 200 connections that send half a request line and stop (more than the limit).
    let stuck: Vec<TcpStream> = (0..200)
        .map(|_| {
            let mut c = TcpStream::connect(&addr).unwrap();
            c.write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: x").unwrap();
            c
        })
        .collect();
    // They are closed after the header timeout (read sees the end), and the server
    // answers others meanwhile: within the timeouts of the ones ahead of it.
    let t0 = Instant::now();
    let (code, _) = server.get("/api/v1/health");
    assert_eq!(code, 200);
    eprintln!("health with 200 stuck connections: {:?}", t0.elapsed());
    for mut c in stuck.into_iter().take(20) {
        c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let mut buf = Vec::new();
        let _ = c.read_to_end(&mut buf);
        assert!(!String::from_utf8_lossy(&buf).contains("200 OK"), "a half-sent request was answered");
    }
    assert!(t0.elapsed() < Duration::from_secs(30));
    // A body that stops half way: the request fails after the body timeout.
    let mut c = TcpStream::connect(&addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    c.write_all(
        format!(
            "POST /api/v1/jobs HTTP/1.1\r\nHost: {addr}\r\nContent-Type: multipart/form-data; boundary=X\r\n\
             Content-Length: 100000\r\n\r\n--X\r\nContent-Disposition: form-data; name=\"scene\"; filename=\"a.xml\"\r\n\r\n<Sc"
        )
        .as_bytes(),
    )
    .unwrap();
    let t1 = Instant::now();
    let mut head = [0u8; 12];
    c.read_exact(&mut head).unwrap();
    let status = String::from_utf8_lossy(&head).to_string();
    assert!(status.starts_with("HTTP/1.1 4"), "{status}");
    assert!(t1.elapsed() < Duration::from_secs(20), "{:?}", t1.elapsed());
    assert_eq!(server.json("/api/v1/jobs")["jobs"].as_array().unwrap().len(), 0);
}

#[test]
fn a_worker_given_a_url_it_cannot_use_says_why() {
    // (A bare `HOST:PORT` is taken as `http://HOST:PORT`, as the command line takes it;
    // `https://` and a path prefix reach a server through a TLS proxy: tests/tls_proxy.rs.)
    let tmp = tempfile::tempdir().unwrap();
    let no_ca = tmp.path().join("ca.pem");
    std::fs::write(&no_ca, "no certificate here\n").unwrap();
    // A server that is there, under another path than the URL's prefix: 404, for good.
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let wrong_prefix = format!("{}/nope", server.url);
    for (url, ca, says) in [
        ("ftp://127.0.0.1:9", None, "http://"),
        ("http://127.0.0.1:9/api/v1", None, "without /api/v1"),
        ("http://127.0.0.1:9?x=1", None, "query"),
        ("https://[::1:9/tessera", None, "no host"),
        ("https://lab host:9/t", None, "not a host name"),
        ("https://127.0.0.1:9/tessera", Some(&no_ca), "no PEM certificate"),
        (&wrong_prefix, None, "answered 404 to the registration"),
    ] {
        let t0 = Instant::now();
        let mut cmd = Command::new(bin("tessera-worker"));
        cmd.args(["--server", url]);
        if let Some(ca) = ca {
            cmd.arg("--ca-file").arg(ca);
        }
        let out = cmd.output().unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{url}: {err}");
        // It stops instead of retrying for ever (the bound is loose: a first exec can be slow here).
        assert!(t0.elapsed() < Duration::from_secs(120), "{url}: it took {:?}", t0.elapsed());
    }
}

#[test]
fn with_client_tokens_only_worker_routes_still_answer_only_to_loopback_names() {
    let tmp = tempfile::tempdir().unwrap();
    // Client tokens and no worker token: registration is open, so the page of a name
    // that resolves to 127.0.0.1 (DNS rebinding) must not get to register, lease or
    // read bundles.
    let server = Server::start(&tmp.path().join("data"), 0, &["--token", ALICE]);
    let addr = server.url.trim_start_matches("http://").to_string();
    let evil = format!("evil.example:{}", addr.rsplit(':').next().unwrap());
    let raw_with = |method: &str, path: &str, host: &str, headers: &str, body: &str| {
        let mut c = TcpStream::connect(&addr).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let req = format!(
            "{method} {path} HTTP/1.1\r\nHost: {host}\r\nOrigin: http://{host}\r\n{headers}Content-Type: application/json\r\n\
             Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        c.write_all(req.as_bytes()).unwrap();
        let mut answer = Vec::new();
        let _ = c.read_to_end(&mut answer);
        let text = String::from_utf8_lossy(&answer).to_string();
        (text.chars().skip(9).take(3).collect::<String>(), text)
    };
    let raw = |method: &str, path: &str, host: &str, body: &str| raw_with(method, path, host, "", body);
    let registration =
        json!({ "hostname": "page", "threads": 1, "protocol": tessera_proto::wire::PROTOCOL }).to_string();
    let (code, text) = raw("POST", "/api/v1/workers", &evil, &registration);
    assert_eq!(code, "403", "{text}");
    assert!(text.contains("--worker-token"), "{text}");
    let bundle = format!("/api/v1/bundles/{}", "a".repeat(64));
    assert_eq!(raw("GET", &bundle, &evil, "").0, "403");
    // A worker call with a real worker's id and secret, from that page: refused too.
    let w = FakeWorker::register(&server.url, None);
    let auth = format!("Authorization: {}\r\n", w.bearer());
    let (code, text) = raw_with("POST", &format!("/api/v1/workers/{}/work", w.id), &evil, &auth, r#"{"work": 1}"#);
    assert_eq!(code, "403", "{text}");
    // The job routes have their token: another name is fine there (a proxy's), and
    // loopback names still register.
    let (code, text) = raw("POST", "/api/v1/workers", &addr, &registration);
    assert_eq!(code, "200", "{text}");
    let (code, text) = raw_with("GET", "/api/v1/jobs", &evil, &format!("Authorization: Bearer {ALICE}\r\n"), "");
    assert_eq!(code, "200", "{text}");
}

/// An admin drains, disables and removes workers, the reason kept through a restart;
/// nobody else may, and a worker cannot change itself.
#[test]
fn the_admin_drains_disables_and_removes_workers_and_nobody_else_may() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut server = secured(&data, 0);
    let (code, v) = submit(&server, Some(ALICE), &ball_xml(64, 1));
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    let w = FakeWorker::register(&server.url, Some(WORKERS));
    let put = |server: &Server, token: Option<&str>, wid: &str, body: Value| {
        as_json(http(
            with_token(agent().put(&format!("{}/api/v1/workers/{wid}/state", server.url)), token).send_json(body),
        ))
    };
    let body = json!({ "state": "disabled", "reason": "fan noise" });
    // A client, the worker's own secret, no token: refused; nothing changed.
    for token in [Some(ALICE), None] {
        assert!(matches!(put(&server, token, &w.id, body.clone()).0, 401 | 403), "{token:?}");
    }
    let own = agent().put(&format!("{}/api/v1/workers/{}/state", server.url, w.id)).header("Authorization", w.bearer());
    assert!(matches!(http(own.send_json(&body)).0, 401 | 403), "a worker changed itself");
    let held = w.ask();
    assert_eq!(held["kind"], "tile", "a refused change took effect");
    // The admin: disabled, the worker is given nothing, and its tile goes back at once.
    let (code, v) = put(&server, Some(ADMIN), &w.id, body.clone());
    assert_eq!(
        (code, v["state"].as_str(), v["reason"].as_str(), v["tiles"].as_u64()),
        (200, Some("disabled"), Some("fan noise"), Some(0)),
        "{v}"
    );
    assert_eq!(w.ask()["kind"], "idle");
    // Its only worker disabled, the job says why it waits, on its page and in the CLI.
    let waiting = |server: &Server| get(server, Some(ALICE), &format!("/api/v1/jobs/{job}")).1["waiting"].clone();
    let why = waiting(&server);
    assert!(why.as_str().is_some_and(|s| s.contains("no worker is active: 0 draining, 1 disabled")), "{why}");
    let out = Command::new(bin("tessera"))
        .args(["status", &job, "--server", &server.url])
        .env("TESSERA_TOKEN", ALICE)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("waiting: no worker is active"), "{out:?}");
    // And one following it (`fetch --wait`, as `submit --wait`) is told as well.
    let mut follower = Command::new(bin("tessera"))
        .args(["fetch", &job, "--wait", "--server", &server.url, "--out"])
        .arg(tempfile::tempdir().unwrap().path())
        .env("TESSERA_TOKEN", ALICE)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let lines = std::io::BufReader::new(follower.stderr.take().unwrap());
    std::thread::spawn(move || std::io::BufRead::lines(lines).map_while(Result::ok).for_each(|l| drop(tx.send(l))));
    let deadline = Instant::now() + Duration::from_secs(60);
    let told = std::iter::from_fn(|| rx.recv_timeout(deadline.saturating_duration_since(Instant::now())).ok())
        .find(|l| l.contains("waits: no worker is active"));
    follower.kill().unwrap();
    follower.wait().unwrap();
    assert!(told.is_some(), "fetch --wait never said why the job waits");
    let other = FakeWorker::register(&server.url, Some(WORKERS));
    assert_eq!(waiting(&server), Value::Null, "an active worker is there");
    assert_eq!(other.ask()["kind"], "tile", "the disabled worker's tile was not handed out again");
    // It is cut off: what it still renders is refused, and an ask of it is not held
    // (a held ask takes wake-ups the active workers need; held to its end it says
    // `retry_ms: 0`).
    let tile = held["tile"].as_u64().unwrap();
    let (code, v) = w.hand_in(&job, tile, &vec![0u8; 16 * 16 * 12]);
    assert_eq!((code, v["error"]["code"].as_str()), (409, Some("worker_disabled")), "{v}");
    let (code, v) = w.post("/work", json!({ "wait_ms": 20000 }));
    assert!(code == 200 && v["kind"] == "idle" && v["retry_ms"].as_u64() > Some(0), "{v}");
    // A change names its state: a reason alone is refused, not read as `active`.
    assert_eq!(put(&server, Some(ADMIN), &w.id, json!({ "reason": "ticket 42" })).0, 422);
    assert_eq!(w.ask()["kind"], "idle");
    // Bad input: an unknown state, a two-line reason, an unknown worker.
    assert_eq!(put(&server, Some(ADMIN), &w.id, json!({ "state": "asleep" })).0, 422);
    for reason in ["a\nb", "right\u{202e}to left"] {
        assert_eq!(put(&server, Some(ADMIN), &w.id, json!({ "state": "draining", "reason": reason })).0, 400);
    }
    assert_eq!(put(&server, Some(ADMIN), "w999-nope", json!({ "state": "draining" })).0, 404);
    // Kept through a restart (on the same address, which the worker calls), with its reason.
    server.kill();
    let addr = server.url.trim_start_matches("http://").to_string();
    let tokens = format!("{ALICE},{BOB}");
    let server =
        Server::start_at(&data, &addr, 0, &["--token", &tokens, "--admin-token", ADMIN, "--worker-token", WORKERS]);
    let (_, list) = get(&server, Some(ADMIN), "/api/v1/workers");
    let mine = list.as_array().unwrap().iter().find(|x| x["id"] == w.id.as_str()).cloned().unwrap_or_default();
    assert_eq!((mine["state"].as_str(), mine["reason"].as_str()), (Some("disabled"), Some("fan noise")), "{list}");
    assert_eq!(w.ask()["kind"], "idle", "a restart forgot the worker was disabled");
    // Removed: it is gone, and its next call is refused as unknown.
    let remove = |token: Option<&str>, wid: &str| {
        as_json(http(
            with_token(agent().post(&format!("{}/api/v1/workers/{wid}/remove", server.url)), token)
                .send_json(json!({ "reason": "retired" })),
        ))
    };
    assert!(matches!(remove(Some(BOB), &w.id).0, 401 | 403));
    assert_eq!(remove(Some(ADMIN), &w.id).0, 204);
    assert_eq!(remove(Some(ADMIN), &w.id).0, 404);
    assert_eq!(w.post("/work", Value::Null).0, 401);
}
