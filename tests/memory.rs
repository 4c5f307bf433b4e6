//! The server's memory follows its configuration, not what clients send: large uploads
//! (multipart and tar) stream to disk, compressed bombs are refused as they unpack, and
//! a preview of a huge image is drawn small. Each test reads the server's peak resident
//! memory (`VmHWM`) before and after, on a server of its own.

mod support;

use serde_json::Value;
use std::io::{Read, Write};
use std::path::Path;
use std::time::Instant;
use support::*;
use ureq::unversioned::multipart::{Form, Part};

const MIB: u64 = 1 << 20;

fn scene(w: u32, h: u32) -> String {
    format!(
        r#"<Scene><Cameras><Camera id="c"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
  <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance><ImageResolution>{w} {h}</ImageResolution>
  <ImageName>big.exr</ImageName></Camera></Cameras>
  <Lights><AmbientLight>20 20 20</AmbientLight></Lights>
  <Materials><Material id="1"><AmbientReflectance>1 1 1</AmbientReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#
    )
}

/// A server whose idle peak memory has been reached (one small job accepted).
fn warm_server(dir: &Path) -> (Server, u64) {
    // A 16384² job (whose preview is drawn) is accepted: it is never assembled here.
    let server =
        Server::start(dir, 0, &["--max-job-mb", "6000", "--max-upload-mb", "6000", "--max-assembly-mb", "16384"]);
    let xml = scene(8, 8);
    let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("s.xml"));
    let (code, _) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    assert_eq!(code, 201);
    let idle = vm_hwm(server.child.id());
    (server, idle)
}

fn post(server: &Server, form: Form) -> (u16, Value) {
    let (code, body) = http(agent().post(&format!("{}/api/v1/jobs", server.url)).send(form));
    (code, serde_json::from_slice(&body).unwrap_or(Value::Null))
}

fn files_under(p: &Path) -> u64 {
    let mut total = 0;
    for e in std::fs::read_dir(p).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            total += files_under(&e.path());
        } else {
            total += e.metadata().unwrap().len();
        }
    }
    total
}

#[test]
fn a_300_mb_upload_streams_to_disk_and_is_stored_once() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let (server, idle) = warm_server(&data);
    let size = 300 * MIB;
    // Multipart: the scene and a 300 MB asset beside it.
    let xml = scene(8, 8);
    let form = Form::new()
        .part("scene", Part::bytes(xml.as_bytes()).file_name("s.xml"))
        .part("assets", Part::owned_reader(std::io::repeat(7).take(size)).file_name("data/big.bin"));
    let (code, v) = post(&server, form);
    assert_eq!(code, 201, "{v}");
    let grew = vm_hwm(server.child.id()).saturating_sub(idle);
    eprintln!("multipart 300 MB: peak memory +{} MiB", grew / MIB);
    assert!(grew < 100 * MIB, "a 300 MB multipart upload grew the server's peak memory by {} MiB", grew / MIB);
    // Stored once: the bundle, nothing else of it left in the data folder.
    let stored = files_under(&data.join("blobs"));
    assert!(stored > size && stored < size + 2 * MIB, "blobs hold {stored} bytes");
    assert_eq!(files_under(&data.join("tmp")), 0, "the upload's temporary files were not removed");

    // The same as one tar archive.
    let tar_path = tmp.path().join("job.tar");
    {
        let mut b = tar::Builder::new(std::io::BufWriter::new(std::fs::File::create(&tar_path).unwrap()));
        let mut h = tar::Header::new_gnu();
        h.set_size(xml.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, "s.xml", xml.as_bytes()).unwrap();
        let mut h = tar::Header::new_gnu();
        h.set_size(size);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, "data/other.bin", std::io::repeat(9).take(size)).unwrap();
        b.into_inner().unwrap().flush().unwrap();
    }
    let form = Form::new().part("bundle", Part::file(&tar_path).unwrap().file_name("job.tar"));
    let (code, v) = post(&server, form);
    assert_eq!(code, 201, "{v}");
    let grew = vm_hwm(server.child.id()).saturating_sub(idle);
    eprintln!("tar 300 MB: peak memory +{} MiB", grew / MIB);
    assert!(grew < 100 * MIB, "a 300 MB tar upload grew the server's peak memory by {} MiB", grew / MIB);
}

/// Writes a compressed archive of one file of `size` zeros.
fn bomb(path: &Path, size: u64, zip: bool) {
    let zeros = vec![0u8; MIB as usize];
    let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    if zip {
        let mut z = zip::ZipWriter::new(f);
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated)
            .large_file(true);
        z.start_file("zeros.bin", opts).unwrap();
        for _ in 0..size / MIB {
            z.write_all(&zeros).unwrap();
        }
        z.finish().unwrap();
    } else {
        let gz = flate2::write::GzEncoder::new(f, flate2::Compression::best());
        let mut b = tar::Builder::new(gz);
        let mut h = tar::Header::new_gnu();
        h.set_size(size);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, "zeros.bin", std::io::repeat(0).take(size)).unwrap();
        b.into_inner().unwrap().finish().unwrap();
    }
}

#[test]
fn five_gib_bombs_are_refused_without_memory() {
    let tmp = tempfile::tempdir().unwrap();
    let (server, idle) = warm_server(&tmp.path().join("data"));
    let kinds = [("bomb.zip", true), ("bomb.tar.gz", false)];
    // Compressing 5 GiB takes about 11 s each; both at once.
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for (name, zip) in kinds {
            let path = tmp.path().join(name);
            s.spawn(move || bomb(&path, 5 << 30, zip));
        }
    });
    let made = t0.elapsed();
    for (name, _) in kinds {
        let path = tmp.path().join(name);
        let t0 = Instant::now();
        let form = Form::new().part("bundle", Part::file(&path).unwrap().file_name(name));
        let (code, v) = post(&server, form);
        let grew = vm_hwm(server.child.id()).saturating_sub(idle);
        eprintln!(
            "{name}: {} KiB made in {made:?}, refused in {:?}; peak memory +{} MiB",
            std::fs::metadata(&path).unwrap().len() >> 10,
            t0.elapsed(),
            grew / MIB
        );
        assert_eq!(code, 413, "{v}");
        assert!(v["error"]["message"].as_str().unwrap().contains("--max-unpack-ratio"), "{v}");
        assert!(grew < 100 * MIB, "{name} grew the server's peak memory by {} MiB", grew / MIB);
    }
    assert_eq!(files_under(&tmp.path().join("data/tmp")), 0);
}

#[test]
fn a_preview_of_a_16k_image_is_drawn_small() {
    let tmp = tempfile::tempdir().unwrap();
    let (server, idle) = warm_server(&tmp.path().join("data"));
    let xml = scene(16384, 16384);
    let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("s.xml")).text("tile_size", "512");
    let (code, v) = post(&server, form);
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    // A worker of our own hands in a few tiles (the job's tiles are 512², 1,024 of them).
    let w = FakeWorker::register(&server.url, None);
    let px: Vec<u8> = std::iter::repeat_n(0.25f32.to_le_bytes(), 512 * 512 * 3).flatten().collect();
    for _ in 0..8 {
        let a = w.lease();
        let (jid, tile) = (a["job_id"].as_str().unwrap(), a["tile"].as_u64().unwrap());
        if jid != job {
            // The warm-up job's one tile comes first.
            let (code, _) = w.hand_in(jid, tile, &pixels_for(&a));
            assert_eq!(code, 200);
            continue;
        }
        let (code, v) = w.hand_in(&job, tile, &px);
        assert_eq!(code, 200, "{v}");
    }
    let t0 = Instant::now();
    let (code, png) = server.get(&format!("/api/v1/jobs/{job}/images/big.png?preview=1"));
    assert_eq!(code, 200);
    let img = image::load_from_memory(&png).unwrap();
    assert_eq!((img.width(), img.height()), (1024, 1024));
    let (code, _) = server.get(&format!("/api/v1/jobs/{job}/images/big.exr?preview=1"));
    assert_eq!(code, 200);
    let grew = vm_hwm(server.child.id()).saturating_sub(idle);
    eprintln!("16384² preview: {:?}, peak memory +{} MiB", t0.elapsed(), grew / MIB);
    assert!(grew < 200 * MIB, "a 16384² preview grew the server's peak memory by {} MiB", grew / MIB);
}

fn pixels_for(a: &Value) -> Vec<u8> {
    let n = a["rect"]["width"].as_u64().unwrap() * a["rect"]["height"].as_u64().unwrap() * 3;
    std::iter::repeat_n(0.5f32.to_le_bytes(), n as usize).flatten().collect()
}

#[test]
fn a_4096_image_is_assembled_in_a_bounded_number_of_bytes_a_pixel() {
    let tmp = tempfile::tempdir().unwrap();
    let (server, _) = warm_server(&tmp.path().join("data"));
    let side = 4096u32;
    let xml = scene(side, side);
    let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("s.xml")).text("tile_size", "512");
    let (code, v) = post(&server, form);
    assert_eq!(code, 201, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    // Every tile handed in by a worker of our own, with values as noisy as a render's
    // (the EXR does not compress them away).
    let w = FakeWorker::register(&server.url, None);
    let mut state = 0x9e37_79b9u32;
    let (mut handed, mut before) = (0, 0);
    while handed < 64 {
        let a = w.lease();
        let (jid, tile) = (a["job_id"].as_str().unwrap(), a["tile"].as_u64().unwrap());
        let n = (a["rect"]["width"].as_u64().unwrap() * a["rect"]["height"].as_u64().unwrap() * 3) as usize;
        let px: Vec<u8> = (0..n)
            .flat_map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                (0.2 + (state >> 8) as f32 / (1u32 << 24) as f32 * 0.1).to_le_bytes()
            })
            .collect();
        if jid == job && handed == 63 {
            // The last tile starts the assembly: its peak is measured from here.
            before = vm_hwm(server.child.id());
        }
        let (code, v) = w.hand_in(jid, tile, &px);
        assert_eq!(code, 200, "{v}");
        handed += usize::from(jid == job);
    }
    server.wait_state(&job, "done", std::time::Duration::from_secs(120));
    let grew = vm_hwm(server.child.id()).saturating_sub(before);
    let per_pixel = grew as f64 / (side as f64 * side as f64);
    eprintln!("{side}² assembly: peak memory +{} MiB, {per_pixel:.1} bytes a pixel", grew / MIB);
    // The server plans assemblies at 40 bytes a pixel (--max-assembly-mb); it took 48.
    assert!(per_pixel < 40.0, "assembling {side}² took {per_pixel:.1} bytes a pixel");
}

#[test]
fn a_scene_of_millions_of_elements_is_refused_within_four_times_its_size() {
    let tmp = tempfile::tempdir().unwrap();
    let (server, idle) = warm_server(&tmp.path().join("data"));
    // 60 MiB of `<a/>`: 15 million elements, past the million the reader keeps.
    let mut xml = String::from("<Scene>");
    while xml.len() < 60 << 20 {
        xml.push_str("<a/>");
    }
    xml.push_str("</Scene>");
    let t0 = Instant::now();
    let form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("s.xml"));
    let (code, v) = post(&server, form);
    let took = t0.elapsed();
    assert_eq!((code, v["error"]["code"].as_str()), (422, Some("invalid_scene")), "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("1000000"), "{v}");
    let grew = vm_hwm(server.child.id()).saturating_sub(idle);
    eprintln!("a 60 MiB scene of 15M elements: refused in {took:?}, peak memory +{} MiB", grew / MIB);
    assert!(grew < 4 * 60 * MIB, "parsing 60 MiB grew the server's peak memory by {} MiB", grew / MIB);
}
