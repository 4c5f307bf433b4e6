//! A server whose disk runs low, against a real server on loopback: it starts, says so on
//! health and `/metrics`, refuses new jobs with 507 naming the floor, and takes them
//! again once space returns. Space is taken by writing a file beside the data folder
//! (alone in this test binary, so no other test's writes move the free space).

mod support;

use serde_json::Value;
use std::io::Write;
use std::time::{Duration, Instant};
use support::*;
use ureq::unversioned::multipart::{Form, Part};

const XML: &str = r#"<Scene><Cameras><Camera id="1"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
  <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance><ImageResolution>8 8</ImageResolution>
  <ImageName>o.png</ImageName></Camera></Cameras>
  <Materials><Material id="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#;

fn submit(server: &Server) -> (u16, Value) {
    let form = Form::new().part("scene", Part::bytes(XML.as_bytes()).file_name("s.xml"));
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    (code, serde_json::from_slice(&body).unwrap_or(Value::Null))
}

fn metric(server: &Server, name: &str) -> String {
    let (_, body) = server.get("/metrics");
    let text = String::from_utf8_lossy(&body).into_owned();
    text.lines().find_map(|l| l.strip_prefix(&format!("{name} ")).map(str::to_string)).unwrap_or_default()
}

#[test]
fn a_low_disk_refuses_new_jobs_until_space_returns() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    // What is free here, as the server sees it.
    let free_mb = {
        let s = Server::start(&data, 0, &[]);
        let h = s.json("/api/v1/health");
        assert_eq!(h["disk_low"], false, "{h}");
        h["disk_free_mb"].as_u64().unwrap()
    };
    assert!(free_mb > 1024, "the test needs 1 GiB free beside its temp folder ({free_mb} MiB)");
    // 512 MiB taken (written, not sparse), and a floor 256 MiB under what was free: low.
    let filler = tmp.path().join("filler");
    {
        let mut f = std::fs::File::create(&filler).unwrap();
        let block = vec![1u8; 1 << 20];
        for _ in 0..512 {
            f.write_all(&block).unwrap();
        }
        f.sync_all().unwrap();
    }
    let floor = (free_mb - 256).to_string();
    let server = Server::start(&data, 0, &["--min-free-mb", &floor]);
    let h = server.json("/api/v1/health");
    assert_eq!(h["disk_low"], true, "{h}");
    assert_eq!(metric(&server, "tessera_disk_low"), "1");
    let (code, v) = submit(&server);
    assert_eq!((code, v["error"]["code"].as_str()), (507, Some("insufficient_storage")), "{v}");
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(msg.contains("--min-free-mb") && msg.contains(&floor), "{msg}");
    assert_eq!(server.json("/api/v1/jobs")["jobs"].as_array().map(Vec::len), Some(0), "nothing was kept");
    // Space returns: accepted again, without a restart.
    std::fs::remove_file(&filler).unwrap();
    let t0 = Instant::now();
    while server.json("/api/v1/health")["disk_low"] == true {
        assert!(t0.elapsed() < Duration::from_secs(30), "the freed space was never seen");
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, v) = submit(&server);
    assert_eq!(code, 201, "{v}");
    assert_eq!(metric(&server, "tessera_disk_low"), "0");
}
