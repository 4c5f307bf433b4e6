//! Scene warnings reach the user: `tessera render` prints them (with the element meant),
//! the farm's submit answer and job view carry them (across a restart), `tessera submit`
//! prints them, and `--strict` / `strict=1` refuse such a scene.

mod support;

use serde_json::Value;
use std::process::Command;
use std::time::Duration;
use support::*;
use ureq::unversioned::multipart::{Form, Part};

/// A small scene with its lights misspelt: it renders, unlit, and warns.
fn misspelt() -> String {
    r#"<Scene>
  <BackgroundColor>10 20 30</BackgroundColor>
  <Cameras><Camera id="1"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance>
    <ImageResolution>16 16</ImageResolution><NumSample>4</NumSample><ImageName>ball.png</ImageName></Camera></Cameras>
  <Lihgts><PointLight id="1"><Position>4 4 4</Position><Intensity>5000 5000 5000</Intensity></PointLight></Lihgts>
  <Materials><Material id="1"><DiffuseReflectance>0.5 0.3 0.2</DiffuseReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects>
</Scene>"#
        .to_string()
}

#[test]
fn render_prints_warnings_and_strict_refuses() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("ball.xml");
    std::fs::write(&scene, misspelt()).unwrap();
    let run = |strict: bool| {
        let mut c = Command::new(bin("tessera"));
        c.args(["render", scene.to_str().unwrap(), "--out", tmp.path().to_str().unwrap()]);
        if strict {
            c.arg("--strict");
        }
        c.output().unwrap()
    };
    let out = run(false);
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("ball.xml:6: <Lihgts>") && err.contains("did you mean <Lights>?"), "{err}");
    assert!(err.contains("<NumSample>") && err.contains("did you mean <NumSamples>?"), "{err}");
    let out = run(true);
    assert!(!out.status.success(), "--strict rendered a scene with warnings");
    assert!(String::from_utf8_lossy(&out.stderr).contains("2 warnings (--strict)"));
}

#[test]
fn the_farm_keeps_the_warnings_on_the_job_and_strict_refuses() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut server = Server::start(&data, 1, &[]);
    let xml = misspelt();
    let post = |strict: Option<&str>| {
        let mut form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml"));
        if let Some(s) = strict {
            form = form.text("strict", s);
        }
        let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
        (code, serde_json::from_slice::<Value>(&body).unwrap_or(Value::Null))
    };
    // A field's bad value, and a pass the farm does not know, are named.
    for (field, value, says) in
        [("denoise", "yes", "denoise must be 1 or 0"), ("passes", "albedo,glow", "`glow` is not a pass")]
    {
        let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml")).text(field, value);
        let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
        let text = String::from_utf8_lossy(&body);
        assert!(code == 400 && text.contains(says), "{field}: {code} {text}");
    }
    // strict=1: 422 with the warnings listed, nothing stored.
    let (code, v) = post(Some("1"));
    assert_eq!((code, v["error"]["code"].as_str()), (422, Some("scene_warnings")), "{v}");
    assert_eq!(v["error"]["details"]["warnings"].as_array().unwrap().len(), 2, "{v}");
    // Accepted otherwise, with the warnings in the answer.
    let (code, v) = post(None);
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    let w = &v["warnings"];
    assert_eq!(w.as_array().unwrap().len(), 2, "{v}");
    let lights = w.as_array().unwrap().iter().find(|w| w["element"] == "Lihgts").unwrap();
    assert_eq!((lights["file"].as_str(), lights["line"].as_u64()), (Some("ball.xml"), Some(6)), "{lights}");
    assert_eq!(lights["suggestion"], "Lights");
    server.wait_state(&job, "done", Duration::from_secs(60));
    // The job keeps them, across a restart.
    server.kill();
    let server = Server::start(&data, 0, &[]);
    let view = server.json(&format!("/api/v1/jobs/{job}"));
    assert_eq!(view["warnings"], *w, "{view}");
    // The command line prints them.
    let scene = tmp.path().join("ball.xml");
    std::fs::write(&scene, &xml).unwrap();
    let out = Command::new(bin("tessera"))
        .args(["submit", scene.to_str().unwrap(), "--server", &server.url])
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("warning: ball.xml:6: <Lihgts>") && err.contains("did you mean <Lights>?"), "{err}");
    let out = Command::new(bin("tessera"))
        .args(["submit", scene.to_str().unwrap(), "--server", &server.url, "--strict"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("422"));
}

#[test]
fn a_job_keeps_a_bounded_number_of_warnings() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let junk: String = (0..200).map(|k| format!("<Junk{k}/>")).collect();
    let xml = misspelt().replace("<VertexData>", &format!("{junk}<VertexData>"));
    let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml"));
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    let v: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(code, 201, "{v}");
    let w = v["warnings"].as_array().unwrap();
    assert_eq!(w.len(), 51, "{v}");
    assert_eq!(w[50]["message"], "152 more warnings not kept");
}
