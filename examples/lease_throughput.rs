//! How many leases one server hands out a second: N simulated workers on loopback, each
//! asking for work and handing in its (zero) pixels at once, over and over, against a
//! real `tessera-server` with the embedded store or PostgreSQL. One round trip is a work
//! request plus an upload, of 8×8 tiles at 1 sample (768 bytes each): the coordinator's
//! own cost per lease, with rendering taken out. With `--batch 1` a round trip is one
//! tile (an empty work request, a tile's PUT); with `--batch K` a batched lease of K
//! tiles' work and one upload of their results (`POST /workers/{id}/results`), as
//! `tessera-worker` does once it knows its speed. SCALING.md has the figures.
//!
//!     cargo build --release --workspace
//!     cargo run --release --example lease_throughput -- [--postgres postgres://USER@HOST:PORT] \
//!         [--workers 1,8,64] [--batch 1,64] [--seconds 10]
//!
//! With `--postgres`, each run gets a database of its own under that server (created).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tessera_proto::wire::{
    encode_results, RegisterRequest, RegisterResponse, ResultRecord, ResultsResponse, TileAssignment, WorkRequest,
    WorkResponse, PROTOCOL,
};

fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // target/release/examples/lease_throughput → target/release/NAME
    exe.parent().unwrap().parent().unwrap().join(name)
}

fn arg(args: &[String], flag: &str) -> Option<String> {
    args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1).cloned())
}

/// A scene of one sphere and a 2048×2048 camera at 1 sample: 65,536 tiles of 8×8.
fn scene(dir: &Path) -> PathBuf {
    let xml = r#"<Scene>
  <BackgroundColor>0 0 0</BackgroundColor>
  <Cameras><Camera id="1"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>1</NearDistance>
    <ImageResolution>2048 2048</ImageResolution><ImageName>lease.png</ImageName></Camera></Cameras>
  <Lights><AmbientLight>25 25 25</AmbientLight></Lights>
  <Materials><Material id="1"><AmbientReflectance>1 1 1</AmbientReflectance>
    <DiffuseReflectance>1 1 1</DiffuseReflectance><SpecularReflectance>0 0 0</SpecularReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects>
</Scene>"#;
    let p = dir.join("lease.xml");
    std::fs::write(&p, xml).unwrap();
    p
}

struct Server(Child, String);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start(data: &Path, store: &str) -> Server {
    let mut child = Command::new(bin("tessera-server"))
        .args(["--listen", "127.0.0.1:0", "--workers", "0", "--store", store, "--data"])
        .arg(data)
        .env("RUST_LOG", "error")
        .stdout(Stdio::piped())
        .spawn()
        .expect("start tessera-server (cargo build --release --workspace first)");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let url = line.split_whitespace().find(|w| w.starts_with("http://")).expect("a banner").to_string();
    Server(child, url)
}

/// Round trips and tiles a second with `n` workers, `batch` tiles a lease, for `secs` seconds.
fn measure(url: &str, n: usize, batch: u64, secs: f64) -> (f64, f64) {
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let stop = Arc::new(AtomicBool::new(false));
    let trips = Arc::new(AtomicU64::new(0));
    let count = Arc::new(AtomicU64::new(0));
    let threads: Vec<_> = (0..n)
        .map(|_| {
            let (agent, url, stop, trips, count) =
                (agent.clone(), url.to_string(), stop.clone(), trips.clone(), count.clone());
            std::thread::spawn(move || {
                let reg: RegisterResponse = agent
                    .post(&format!("{url}/api/v1/workers"))
                    .send_json(RegisterRequest { hostname: "bench".into(), threads: 1, protocol: PROTOCOL })
                    .unwrap()
                    .body_mut()
                    .read_json()
                    .unwrap();
                let auth = format!("Bearer {}", reg.secret);
                let w = reg.worker_id;
                while !stop.load(Ordering::Relaxed) {
                    let ask = agent.post(&format!("{url}/api/v1/workers/{w}/work")).header("Authorization", &auth);
                    // A tile here is 8×8 at 1 sample: 64 pixel-samples of work.
                    let work: WorkResponse = if batch == 1 {
                        ask.send_empty()
                    } else {
                        ask.send_json(WorkRequest { work: 64 * batch, wait_ms: 0 })
                    }
                    .unwrap()
                    .body_mut()
                    .read_json()
                    .unwrap();
                    let tiles: Vec<TileAssignment> = match work {
                        WorkResponse::Tile(t) => vec![t],
                        WorkResponse::Tiles { tiles, .. } => tiles,
                        WorkResponse::Idle { .. } => {
                            std::thread::sleep(Duration::from_millis(5));
                            continue;
                        }
                    };
                    let px: Vec<Vec<u8>> =
                        tiles.iter().map(|t| vec![0u8; (t.rect.width * t.rect.height * 12) as usize]).collect();
                    if batch == 1 {
                        let t = &tiles[0];
                        let r = agent
                            .put(&format!("{url}/api/v1/workers/{w}/jobs/{}/tiles/{}", t.job_id, t.tile))
                            .header("Authorization", &auth)
                            .header("Content-Type", "application/octet-stream")
                            .send(&px[0][..])
                            .unwrap();
                        assert!(r.status().is_success(), "tile refused: {}", r.status());
                    } else {
                        let records: Vec<ResultRecord> = tiles
                            .iter()
                            .zip(&px)
                            .map(|(t, px)| ResultRecord { job_id: &t.job_id, tile: t.tile, render_us: 0, pixels: px })
                            .collect();
                        let answer: ResultsResponse = agent
                            .post(&format!("{url}/api/v1/workers/{w}/results"))
                            .header("Authorization", &auth)
                            .header("Content-Type", "application/octet-stream")
                            .send(&encode_results(&records)[..])
                            .unwrap()
                            .body_mut()
                            .read_json()
                            .unwrap();
                        assert!(answer.results.iter().all(|o| o.status == 200), "results refused: {answer:?}");
                    }
                    trips.fetch_add(1, Ordering::Relaxed);
                    count.fetch_add(tiles.len() as u64, Ordering::Relaxed);
                }
            })
        })
        .collect();
    // Registration and the first requests warm up; count from here.
    std::thread::sleep(Duration::from_millis(500));
    let (r0, c0, t0) = (trips.load(Ordering::Relaxed), count.load(Ordering::Relaxed), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(secs));
    let (r1, c1, t1) = (trips.load(Ordering::Relaxed), count.load(Ordering::Relaxed), Instant::now());
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        t.join().unwrap();
    }
    let dt = (t1 - t0).as_secs_f64();
    ((r1 - r0) as f64 / dt, (c1 - c0) as f64 / dt)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let counts: Vec<usize> =
        arg(&args, "--workers").unwrap_or("1,8,64".into()).split(',').map(|s| s.parse().unwrap()).collect();
    let secs: f64 = arg(&args, "--seconds").map(|s| s.parse().unwrap()).unwrap_or(10.0);
    let batches: Vec<u64> =
        arg(&args, "--batch").unwrap_or("1,64".into()).split(',').map(|s| s.parse().unwrap()).collect();
    let postgres = arg(&args, "--postgres");
    let tmp = tempfile::tempdir().unwrap();
    let scene = scene(tmp.path());
    let mut stores = vec![("SQLite".to_string(), None)];
    if let Some(base) = &postgres {
        stores.push(("PostgreSQL".to_string(), Some(base.trim_end_matches('/').to_string())));
    }
    println!("| store | workers | tiles a lease | round trips/s | tiles/s |");
    println!("|---|---|---|---|---|");
    for (name, base) in &stores {
        for (k, &n) in counts.iter().enumerate() {
            for (b, &batch) in batches.iter().enumerate() {
                let data = tmp.path().join(format!("data-{name}-{k}-{b}"));
                let store = match base {
                    None => "sqlite:".to_string(),
                    Some(base) => {
                        let db = format!("lease_{}_{k}_{b}", std::process::id());
                        let mut admin =
                            postgres::Client::connect(&format!("{base}/postgres"), postgres::NoTls).unwrap();
                        admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db} WITH (FORCE)")).unwrap();
                        admin.batch_execute(&format!("CREATE DATABASE {db}")).unwrap();
                        format!("{base}/{db}")
                    }
                };
                let server = start(&data, &store);
                for _ in 0..2 {
                    let out = Command::new(bin("tessera"))
                        .args(["submit", scene.to_str().unwrap(), "--server", &server.1, "--tile-size", "8"])
                        .output()
                        .unwrap();
                    assert!(out.status.success(), "submit: {}", String::from_utf8_lossy(&out.stderr));
                }
                let (trips, tiles) = measure(&server.1, n, batch, secs);
                println!("| {name} | {n} | {batch} | {trips:.0} | {tiles:.0} |");
            }
        }
    }
}
