//! Hostile uploads against a real server on loopback: each is refused with a clear error
//! (its status and code listed in SECURITY.md), nothing is written outside the server's
//! data folder, nothing is kept of a refused upload, and the server goes on serving.

mod support;

use serde_json::Value;
use std::path::Path;
use std::time::Duration;
use support::*;
use ureq::unversioned::multipart::{Form, Part};

fn scene(image_name: &str, extra: &str) -> String {
    format!(
        r#"<Scene>
  <BackgroundColor>10 20 30</BackgroundColor>
  <Cameras><Camera id="front"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance>
    <ImageResolution>16 16</ImageResolution><ImageName>{image_name}</ImageName></Camera></Cameras>
  <Lights><AmbientLight>40 40 40</AmbientLight></Lights>
  <Materials><Material id="1"><AmbientReflectance>1 1 1</AmbientReflectance><DiffuseReflectance>0.5 0.3 0.2</DiffuseReflectance>
    <SpecularReflectance>0 0 0</SpecularReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere>{extra}</Objects>
</Scene>"#
    )
}

fn post(server: &Server, form: Form) -> (u16, Value) {
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    (code, serde_json::from_slice(&body).unwrap_or(Value::Null))
}

fn xml_part(xml: &str) -> Part<'_> {
    Part::bytes(xml.as_bytes()).file_name("s.xml")
}

/// Expects a refusal with this status and error code; returns the message.
fn refused(what: &str, (code, v): (u16, Value), status: u16, error: &str) -> String {
    assert_eq!((code, v["error"]["code"].as_str()), (status, Some(error)), "{what}: {v}");
    let msg = v["error"]["message"].as_str().unwrap_or("").to_string();
    assert!(!msg.is_empty(), "{what}: no message");
    eprintln!("{what}: {status} {error}: {msg}");
    msg
}

/// A tar with one entry whose header says `name` (written raw, so `..` and absolute
/// names get in) and `kind`.
fn tar_with(entries: &[(&str, tar::EntryType, &[u8])]) -> Vec<u8> {
    let mut t = tar::Builder::new(Vec::new());
    for (name, kind, data) in entries {
        let mut h = tar::Header::new_old();
        h.as_old_mut().name[..name.len()].copy_from_slice(name.as_bytes());
        h.set_entry_type(*kind);
        h.set_size(data.len() as u64);
        if kind.is_symlink() || kind.is_hard_link() {
            h.set_link_name("/etc/passwd").unwrap();
            h.set_size(0);
        }
        h.set_mode(0o644);
        h.set_cksum();
        t.append(&h, if kind.is_file() { *data } else { &[][..] }).unwrap();
    }
    t.into_inner().unwrap()
}

fn zip_with(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    let mut z = zip::ZipWriter::new(&mut out);
    for (name, data) in entries {
        z.start_file(*name, zip::write::SimpleFileOptions::default()).unwrap();
        std::io::Write::write_all(&mut z, data).unwrap();
    }
    z.finish().unwrap();
    out.into_inner()
}

fn bundle<'a>(bytes: &'a [u8], name: &'a str) -> Form<'a> {
    Form::new().part("bundle", Part::bytes(bytes).file_name(name))
}

/// Every file under `dir`, relative.
fn files_under(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn hostile_uploads_are_refused_and_nothing_lands_outside_the_job() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("srv");
    let data = root.join("data");
    let server = Server::start(&data, 0, &["--max-job-mb", "3"]);
    let xml = scene("ball.png", "");
    let sphere_ply = std::fs::read(repo().join("scenes/demo/ply/icosahedron.ply")).unwrap();

    // Asset names that leave the job, or look encoded.
    for name in ["../x.ply", "/etc/passwd", "..\\x.ply", "%2e%2e%2fx.ply", "C:\\x.ply", "ply/../../x.ply"] {
        let form = Form::new().part("scene", xml_part(&xml)).part("assets", Part::bytes(&sphere_ply).file_name(name));
        refused(&format!("asset `{name}`"), post(&server, form), 400, "bad_request");
    }
    // Archive entries: `..`, absolute, links, a device, duplicates.
    use tar::EntryType as E;
    let x = xml.as_bytes();
    for (what, entries) in [
        ("a tar entry with ..", vec![("s.xml", E::Regular, x), ("../evil.txt", E::Regular, &b"x"[..])]),
        ("an absolute tar entry", vec![("s.xml", E::Regular, x), ("/tmp/evil.txt", E::Regular, &b"x"[..])]),
        ("a symlink", vec![("s.xml", E::Regular, x), ("link", E::Symlink, &b""[..])]),
        ("a hard link", vec![("s.xml", E::Regular, x), ("hard", E::Link, &b""[..])]),
        ("a device", vec![("s.xml", E::Regular, x), ("dev", E::Char, &b""[..])]),
        ("a duplicate", vec![("s.xml", E::Regular, x), ("s.xml", E::Regular, x)]),
    ] {
        refused(what, post(&server, bundle(&tar_with(&entries), "b.tar")), 400, "bad_request");
    }
    for (what, entries) in [
        ("a zip entry with ..", vec![("s.xml", x), ("../evil.txt", &b"x"[..])]),
        ("an absolute zip entry", vec![("s.xml", x), ("/tmp/evil.txt", &b"x"[..])]),
    ] {
        refused(what, post(&server, bundle(&zip_with(&entries), "b.zip")), 400, "bad_request");
    }
    let zip_link = {
        let mut out = std::io::Cursor::new(Vec::new());
        let mut z = zip::ZipWriter::new(&mut out);
        z.start_file("s.xml", zip::write::SimpleFileOptions::default()).unwrap();
        std::io::Write::write_all(&mut z, x).unwrap();
        z.add_symlink("link", "/etc/passwd", zip::write::SimpleFileOptions::default()).unwrap();
        z.finish().unwrap();
        out.into_inner()
    };
    refused("a zip symlink", post(&server, bundle(&zip_link, "b.zip")), 400, "bad_request");
    // Bombs: small archives that unpack past the job's limit (3 MiB here; the 5 GiB
    // ones are tests/memory.rs').
    let zeros = vec![0u8; 16 << 20];
    let zip_bomb = zip_with(&[("s.xml", x), ("zeros.bin", &zeros)]);
    let mut gz_bomb = Vec::new();
    {
        let mut gz = flate2::write::GzEncoder::new(&mut gz_bomb, flate2::Compression::best());
        std::io::Write::write_all(&mut gz, &tar_with(&[("s.xml", E::Regular, x), ("zeros.bin", E::Regular, &zeros)]))
            .unwrap();
        gz.finish().unwrap();
    }
    assert!(zip_bomb.len() < 1 << 20 && gz_bomb.len() < 1 << 20);
    refused("a zip bomb", post(&server, bundle(&zip_bomb, "b.zip")), 413, "too_large");
    refused("a gzip bomb", post(&server, bundle(&gz_bomb, "b.tar.gz")), 413, "too_large");

    // XML: entity expansion and an external entity are not expanded.
    let laughs = format!(
        "<!DOCTYPE Scene [<!ENTITY a \"aaaaaaaaaa\"><!ENTITY b \"&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;\">\
         <!ENTITY c \"&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;\">]>\n{}",
        scene("&c;.png", "")
    );
    let m =
        refused("entity expansion", post(&server, Form::new().part("scene", xml_part(&laughs))), 422, "invalid_scene");
    assert!(m.contains("entity") && m.contains("s.xml:"), "{m}");
    let xxe = format!("<!DOCTYPE Scene [<!ENTITY x SYSTEM \"file:///etc/passwd\">]>\n{}", scene("&x;.png", ""));
    let m =
        refused("an external entity", post(&server, Form::new().part("scene", xml_part(&xxe))), 422, "invalid_scene");
    assert!(!m.contains("root:"), "{m}");

    // A PLY whose header claims 2^31 vertices.
    let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 2147483648\nproperty float x\nproperty float y\n\
                 property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let with_mesh = scene("ball.png", r#"<Mesh id="1"><Material>1</Material><Faces plyFile="huge.ply"/></Mesh>"#);
    let form =
        Form::new().part("scene", xml_part(&with_mesh)).part("assets", Part::bytes(&huge[..]).file_name("huge.ply"));
    let m = refused("a PLY claiming 2^31 vertices", post(&server, form), 422, "invalid_mesh");
    assert!(m.contains("huge.ply") && m.contains("2147483648"), "{m}");

    // Numbers a scene needs positive (or finite).
    for (what, from, to) in [
        ("a negative resolution", "<ImageResolution>16 16", "<ImageResolution>-16 16"),
        ("a zero resolution", "<ImageResolution>16 16", "<ImageResolution>0 16"),
        ("a NaN position", "<Position>0 0 5", "<Position>0 NaN 5"),
        ("an infinite near distance", "<NearDistance>2", "<NearDistance>inf"),
        ("a negative radius", "<Radius>1", "<Radius>-1"),
        ("a NaN radius", "<Radius>1", "<Radius>NaN"),
        ("a negative sample count", "<ImageName>", "<NumSamples>-4</NumSamples><ImageName>"),
    ] {
        let bad = xml.replacen(from, to, 1);
        assert_ne!(bad, xml, "{what}: the replacement did not apply");
        let m = refused(what, post(&server, Form::new().part("scene", xml_part(&bad))), 422, "invalid_scene");
        assert!(m.contains("s.xml:"), "{what}: the message names no line: {m}");
    }

    // Empty things.
    refused(
        "an empty scene",
        post(&server, Form::new().part("scene", xml_part("<Scene></Scene>"))),
        422,
        "invalid_scene",
    );
    refused("a 0-byte scene", post(&server, Form::new().part("scene", xml_part(""))), 422, "invalid_scene");
    let (code, body) = http(
        agent()
            .post(&format!("{}/api/v1/jobs", server.url))
            .header("Content-Type", "multipart/form-data; boundary=X")
            .send(&b""[..]),
    );
    assert_eq!(code, 400, "a 0-byte upload: {}", String::from_utf8_lossy(&body));

    // Image names that name folders or hide: 422 naming the camera.
    for name in ["../up.png", "a/b.png", "..png", ".hidden.png", "x\u{1}.png"] {
        let m = refused(
            &format!("ImageName `{name}`"),
            post(&server, Form::new().part("scene", xml_part(&scene(name, "")))),
            422,
            "invalid_scene",
        );
        assert!(m.contains("camera `front`"), "{m}");
    }

    // Nothing refused was kept, and nothing was written outside the data folder.
    assert_eq!(server.json("/api/v1/jobs")["jobs"].as_array().unwrap().len(), 0);
    let outside: Vec<String> = files_under(&root).into_iter().filter(|f| !f.starts_with("data/")).collect();
    assert!(outside.is_empty(), "written outside the data folder: {outside:?}");
    let kept: Vec<String> = files_under(&data)
        .into_iter()
        .filter(|f| !(f.starts_with("tessera.sqlite") || f == "lock" || f.starts_with("worker-cache")))
        .collect();
    assert!(kept.is_empty(), "a refused upload left files: {kept:?}");
}

#[test]
fn image_names_with_spaces_and_signs_are_served_by_their_encoded_names() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 1, &[]);
    let name = "front view #1 100%";
    let xml = scene(&format!("{name}.exr"), "");
    let (code, v) = post(&server, Form::new().part("scene", xml_part(&xml)));
    assert_eq!(code, 201, "{v}");
    assert_eq!(v["images"][0], name);
    let job = v["id"].as_str().unwrap().to_string();
    server.wait_state(&job, "done", Duration::from_secs(60));
    let path = format!("/api/v1/jobs/{job}/images/front%20view%20%231%20100%25.png");
    let (code, png) = server.get(&path);
    assert_eq!((code, &png[1..4]), (200, &b"PNG"[..]));
    // Its entity tag is a well-formed one (the name is not in it), and it works.
    let r = agent().get(&format!("{}{path}", server.url)).call().unwrap();
    let tag = r.headers().get("etag").expect("an ETag").to_str().unwrap().to_string();
    assert!(tag.len() > 2 && tag.starts_with('"') && tag.ends_with('"') && !tag[1..tag.len() - 1].contains(['"', ' ']));
    let again = agent().get(&format!("{}{path}", server.url)).header("If-None-Match", &tag).call().unwrap();
    assert_eq!(again.status().as_u16(), 304);
    // The command line encodes them too.
    let out = tmp.path().join("out");
    tessera(&["fetch", &job, "--out", out.to_str().unwrap(), "--server", &server.url]);
    assert!(out.join(format!("{name}.exr")).exists() && out.join(format!("{name}.png")).exists());
}

#[test]
fn every_error_is_the_json_error_body() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let w = FakeWorker::register(&server.url, None);
    let url = |p: &str| format!("{}{p}", server.url);
    let json = |r: Result<ureq::http::Response<ureq::Body>, ureq::Error>| {
        let (code, body) = http(r);
        let v: Value = serde_json::from_slice(&body)
            .unwrap_or_else(|_| panic!("{code}: not JSON: {}", String::from_utf8_lossy(&body)));
        (code, v["error"]["code"].as_str().unwrap_or("").to_string())
    };
    let cases = [
        (
            "a method the route does not take",
            json(agent().put(&url("/api/v1/jobs")).send(&b""[..])),
            405,
            "method_not_allowed",
        ),
        ("no such route", json(agent().get(&url("/api/v2/x")).call()), 404, "not_found"),
        (
            "malformed JSON",
            json(
                agent()
                    .post(&w.url("/heartbeat"))
                    .header("Authorization", w.bearer())
                    .header("Content-Type", "application/json")
                    .send(&b"{"[..]),
            ),
            400,
            "bad_request",
        ),
        (
            "JSON of the wrong shape",
            json(
                agent()
                    .post(&w.url("/heartbeat"))
                    .header("Authorization", w.bearer())
                    .send_json(serde_json::json!({"tiles": 3})),
            ),
            422,
            "invalid_body",
        ),
        (
            "JSON without its content type",
            json(agent().post(&w.url("/heartbeat")).header("Authorization", w.bearer()).send(&b"{\"tiles\":[]}"[..])),
            415,
            "unsupported_media_type",
        ),
        (
            "a tile number that is not one",
            json(agent().put(&w.url("/jobs/j1/tiles/abc")).header("Authorization", w.bearer()).send(&b""[..])),
            400,
            "bad_request",
        ),
        (
            "an upload that is not multipart",
            json(agent().post(&url("/api/v1/jobs")).send(&b"x"[..])),
            400,
            "bad_request",
        ),
        ("a bad query", json(agent().get(&url("/api/v1/jobs?limit=many")).call()), 400, "bad_request"),
    ];
    for (what, got, status, code) in cases {
        assert_eq!(got, (status, code.to_string()), "{what}");
    }
}

/// Status and body of a raw request written whole (`Host` and the rest as given).
fn raw(addr: &str, request: &str) -> (String, String) {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    c.write_all(request.as_bytes()).unwrap();
    let mut answer = Vec::new();
    let _ = c.read_to_end(&mut answer);
    let text = String::from_utf8_lossy(&answer).to_string();
    (text.chars().skip(9).take(3).collect(), text)
}

#[test]
fn scenes_past_the_xml_limits_are_refused_naming_the_limit() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    // 40,000 nested elements (228 KB): overflowed a thread's stack and aborted the server.
    let d = 40_000;
    let nested = format!("<Scene>{}{}</Scene>", "<a>".repeat(d), "</a>".repeat(d));
    let (code, body) = http(agent().post(&format!("{}/api/v1/scenes/assets", server.url)).send(nested.as_bytes()));
    let v: Value = serde_json::from_slice(&body).unwrap();
    let msg = refused("nested XML to /scenes/assets", (code, v), 422, "invalid_scene");
    assert!(msg.contains("nested more than 64 deep"), "{msg}");
    let msg = refused(
        "nested XML to /jobs",
        post(&server, Form::new().part("scene", xml_part(&nested))),
        422,
        "invalid_scene",
    );
    assert!(msg.contains("s.xml:1:") && msg.contains("nested more than 64 deep"), "{msg}");
    // A million and one empty elements (4 MB; each ~150 bytes in a tree).
    let many = format!("<Scene>{}</Scene>", "<a/>".repeat(1_000_001));
    let msg =
        refused("a million elements", post(&server, Form::new().part("scene", xml_part(&many))), 422, "invalid_scene");
    assert!(msg.contains("more than 1000000 elements and attributes"), "{msg}");
    // 100,000 attributes on one element: quick-xml's duplicate check is quadratic in them.
    let attrs = format!("<Scene><a {}/></Scene>", (0..100_000).map(|i| format!("x{i}=\"\" ")).collect::<String>());
    let msg =
        refused("100,000 attributes", post(&server, Form::new().part("scene", xml_part(&attrs))), 422, "invalid_scene");
    assert!(msg.contains("more than 64 attributes"), "{msg}");
    // The same files given to `tessera render` are refused the same way.
    let file = tmp.path().join("nested.xml");
    std::fs::write(&file, &nested).unwrap();
    let out = std::process::Command::new(bin("tessera")).args(["render"]).arg(&file).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("nested more than 64 deep"), "{err}");
    // The server is still there.
    assert_eq!(server.get("/api/v1/health").0, 200);
}

#[test]
fn long_names_and_repeated_hosts_are_the_clients_errors_and_are_quoted_briefly() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let xml = scene("ball.png", "");
    // An asset name longer than a file system takes: 400, not the 500 of a failed create.
    let long = format!("{}.ply", "a".repeat(300));
    let form = Form::new().part("scene", xml_part(&xml)).part("assets", Part::bytes(b"ply").file_name(&long));
    let msg = refused("a 304-byte asset name", post(&server, form), 400, "bad_request");
    assert!(msg.contains("the limit is 255") && msg.len() < 600, "{msg}");
    // A 1 MiB ImageName is quoted by a short prefix, in the message and the details.
    let name = format!("{}.png", "b".repeat(1 << 20));
    let (code, body) = http(
        agent()
            .post(&format!("{}/api/v1/jobs", server.url))
            .send(Form::new().part("scene", xml_part(&scene(&name, "")))),
    );
    assert_eq!(code, 422);
    assert!(body.len() < 2000, "the answer quotes the name whole: {} bytes", body.len());
    let v: Value = serde_json::from_slice(&body).unwrap();
    assert!(v["error"]["message"].as_str().unwrap().contains(&format!("({} bytes)", name.len())), "{v}");
    // Long values in a query or a path are quoted briefly too.
    let long = "c".repeat(4000);
    for (path, status) in [(format!("/api/v1/jobs?state={long}"), 400), (format!("/api/v1/jobs/j/images/{long}"), 404)]
    {
        let (code, body) = server.get(&path);
        assert_eq!(code, status, "{path:.40}");
        let v: Value = serde_json::from_slice(&body).unwrap();
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.len() < 600 && msg.contains("(4000 bytes)"), "{msg}");
    }
    // Two Host headers: one may pass a check the other fails.
    let addr = server.url.trim_start_matches("http://");
    let (status, text) = raw(
        addr,
        &format!("GET /api/v1/jobs HTTP/1.1\r\nHost: {addr}\r\nHost: evil.example\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(status, "400", "{text}");
    assert_eq!(server.get("/api/v1/jobs").0, 200);
}

#[test]
fn bundles_and_images_are_streamed_with_their_length_and_byte_ranges() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let pid = server.child.id();
    // A 48 MiB asset the scene does not need: a bundle far larger than the server's
    // idle memory.
    let big: Vec<u8> = (0..48u32 << 20).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();
    let xml = scene("o.png", "");
    let form = Form::new().part("scene", xml_part(&xml)).part("assets", Part::bytes(&big).file_name("extra.bin"));
    let (code, v) = post(&server, form);
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    let w = FakeWorker::register(&server.url, None);
    let t = w.lease();
    let url = format!("{}/api/v1/bundles/{}", server.url, t["bundle"].as_str().unwrap());
    let get = |range: Option<&str>, if_range: Option<&str>| {
        let mut r = agent().get(&url).header("Authorization", w.bearer());
        if let Some(v) = range {
            r = r.header("Range", v);
        }
        if let Some(v) = if_range {
            r = r.header("If-Range", v);
        }
        let mut res = r.call().unwrap();
        let h = |n: &str| res.headers().get(n).map(|v| v.to_str().unwrap().to_string());
        let (len, etag, content_range) = (h("content-length"), h("etag"), h("content-range"));
        let status = res.status().as_u16();
        let body = res.body_mut().with_config().limit(u64::MAX).read_to_vec().unwrap();
        (status, len, etag, content_range, body)
    };
    let before = vm_hwm(pid);
    let (status, len, etag, _, whole) = get(None, None);
    assert_eq!(status, 200);
    let size = whole.len();
    assert!(size > 48 << 20, "{size}");
    assert_eq!(len, Some(size.to_string()), "a bundle is served with its length");
    let etag = etag.expect("an ETag");
    // A download cut at 1 MiB resumes from there (a bundle's bytes never change under
    // its name, so a range needs no If-Range).
    let (status, len, _, content_range, rest) = get(Some("bytes=1048576-"), Some(&etag));
    assert_eq!((status, content_range), (206, Some(format!("bytes 1048576-{}/{size}", size - 1))));
    assert_eq!(len, Some((size - (1 << 20)).to_string()));
    assert!(rest == whole[1 << 20..], "the range is the bundle's tail");
    let (status, ..) = get(Some(&format!("bytes={}-", size + 10)), None);
    assert_eq!(status, 416);
    // A range under another ETag, or one that is not a plain byte range, gets it whole.
    for (range, if_range) in
        [("bytes=0-9", Some("\"another\"")), ("bytes=abc", None), ("bytes=0-1,5-9", None), ("items=0-1", None)]
    {
        let (status, len, ..) = get(Some(range), if_range);
        assert_eq!((status, len), (200, Some(size.to_string())), "{range} {if_range:?}");
    }
    let grew = vm_hwm(pid).saturating_sub(before);
    eprintln!("five fetches of a {} MiB bundle grew the server's peak memory by {} KiB", size >> 20, grew >> 10);
    assert!(grew < 16 << 20, "serving the bundle grew the server's peak memory by {} KiB", grew >> 10);
    // Finished images are served the same way, by their own ETag.
    let (code, v) = w.hand_in(&job, t["tile"].as_u64().unwrap(), &vec![0u8; 16 * 16 * 12]);
    assert_eq!(code, 200, "{v}");
    server.wait_state(&job, "done", Duration::from_secs(30));
    let img = format!("{}/api/v1/jobs/{job}/images/o.exr", server.url);
    let res = agent().get(&img).call().unwrap();
    let tag = res.headers().get("etag").unwrap().to_str().unwrap().to_string();
    let n: usize = res.headers().get("content-length").unwrap().to_str().unwrap().parse().unwrap();
    let res = agent().get(&img).header("If-None-Match", &tag).call().unwrap();
    assert_eq!(res.status().as_u16(), 304);
    // A 304 (or 416) carries no file, so it names no file type.
    assert_eq!(res.headers().get("content-type"), None, "a 304 with a content type");
    let res = agent().get(&img).header("Range", format!("bytes={}-", n + 10)).call().unwrap();
    assert_eq!((res.status().as_u16(), res.headers().get("content-type")), (416, None));
    let mut res = agent().get(&img).header("Range", "bytes=0-3").call().unwrap();
    assert_eq!(res.status().as_u16(), 206);
    assert_eq!(res.headers().get("content-type").map(|v| v.to_str().unwrap()), Some("image/x-exr"));
    assert_eq!(res.body_mut().read_to_vec().unwrap(), [0x76, 0x2f, 0x31, 0x01], "the EXR magic number");
    assert!(n > 4);
}

#[test]
fn a_scene_whose_images_decode_past_the_budget_is_refused_naming_the_image() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &["--max-texture-mb", "1"]);
    let png = |w: u32, h: u32| {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::new(w, h).write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    };
    let xml = |image: &str| {
        format!(
            r#"<Scene><Cameras><Camera id="1"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
            <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance><ImageResolution>8 8</ImageResolution>
            <ImageName>o.png</ImageName></Camera></Cameras>
            <Textures><Images><Image id="1">{image}</Image></Images>
              <TextureMap id="1" type="image"><ImageId>1</ImageId><DecalMode>replace_kd</DecalMode></TextureMap></Textures>
            <Materials><Material id="1"><DiffuseReflectance>1 1 1</DiffuseReflectance></Material></Materials>
            <VertexData>0 0 0</VertexData>
            <Objects><Sphere id="1"><Material>1</Material><Textures>1</Textures><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#
        )
    };
    // 1000×600 texels are 1.7 MiB as the tracer keeps them, from a file of a few KB.
    let (big, small) = (png(1000, 600), png(400, 400));
    let (x1, x2) = (xml("big.png"), xml("small.png"));
    let form = Form::new().part("scene", xml_part(&x1)).part("assets", Part::bytes(&big).file_name("big.png"));
    let msg = refused("a texture past --max-texture-mb", post(&server, form), 422, "images_too_large");
    assert!(msg.contains("big.png") && msg.contains("--max-texture-mb") && msg.contains(":5"), "{msg}");
    let form = Form::new().part("scene", xml_part(&x2)).part("assets", Part::bytes(&small).file_name("small.png"));
    let (code, v) = post(&server, form);
    assert_eq!(code, 201, "{v}");
}
