//! Load on loopback, bounded in count and time: 100 concurrent list callers over 2,000
//! jobs beside a worker handing in tiles, and 200 clients polling a job while it renders.
//! Timings are printed for RELIABILITY.md, never asserted (the machine is shared); what
//! is asserted is that every request is answered and the image is still exact.

mod support;

use serde_json::Value;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::*;
use ureq::unversioned::multipart::{Form, Part};

fn scene(w: u32, h: u32, spp: u32) -> String {
    format!(
        r#"<Scene><BackgroundColor>10 10 10</BackgroundColor>
  <Cameras><Camera id="c"><Position>0 0 5</Position><Gaze>0 0 -1</Gaze><Up>0 1 0</Up>
    <NearPlane>-1 1 -1 1</NearPlane><NearDistance>2</NearDistance>
    <ImageResolution>{w} {h}</ImageResolution><NumSamples>{spp}</NumSamples><ImageName>ball.png</ImageName></Camera></Cameras>
  <Lights><AmbientLight>20 20 20</AmbientLight>
    <PointLight id="1"><Position>4 4 6</Position><Intensity>40000 40000 40000</Intensity></PointLight></Lights>
  <Materials><Material id="1"><AmbientReflectance>1 1 1</AmbientReflectance>
    <DiffuseReflectance>0.8 0.3 0.2</DiffuseReflectance><MirrorReflectance>0 0 0</MirrorReflectance></Material></Materials>
  <VertexData>0 0 0</VertexData>
  <Objects><Sphere id="1"><Material>1</Material><Center>1</Center><Radius>1</Radius></Sphere></Objects></Scene>"#
    )
}

fn submit(url: &str, xml: &str, fields: &[(&str, &str)]) -> String {
    let mut form = Form::new().part("scene", Part::bytes(xml.as_bytes()).file_name("ball.xml"));
    for (k, v) in fields {
        form = form.text(k, v);
    }
    let (code, body) = http(agent().post(&format!("{url}/api/v1/jobs")).send(form));
    assert_eq!(code, 201, "{}", String::from_utf8_lossy(&body));
    let v: Value = serde_json::from_slice(&body).unwrap();
    v["id"].as_str().unwrap().to_string()
}

/// Hands in `n` tiles as a worker would (leasing each, sending valid pixels); tiles/s.
fn hand_in(worker: &FakeWorker, n: usize) -> f64 {
    let t0 = Instant::now();
    for _ in 0..n {
        let t = worker.lease();
        let px = (t["rect"]["width"].as_u64().unwrap() * t["rect"]["height"].as_u64().unwrap() * 3) as usize;
        let body: Vec<u8> = std::iter::repeat_n(0.5f32.to_le_bytes(), px).flatten().collect();
        let (code, v) = worker.hand_in(t["job_id"].as_str().unwrap(), t["tile"].as_u64().unwrap(), &body);
        assert_eq!(code, 200, "{v}");
    }
    n as f64 / t0.elapsed().as_secs_f64()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn list_calls_over_2000_jobs_beside_a_worker() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 0, &[]);
    let url = server.url.clone();
    // 2,000 small jobs, four clients at a time.
    let small = scene(8, 8, 1);
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..4 {
            s.spawn(|| {
                for _ in 0..500 {
                    submit(&url, &small, &[]);
                }
            });
        }
    });
    eprintln!("load: 2,000 jobs submitted in {:.1} s", t0.elapsed().as_secs_f64());
    // The job the worker serves: first in line, 4,096 tiles of 8².
    submit(&url, &scene(512, 512, 1), &[("priority", "10"), ("tile_size", "8")]);
    let worker = FakeWorker::register(&url, None);

    hand_in(&worker, 100); // warm up
    let quiet = hand_in(&worker, 600);
    let stop = AtomicBool::new(false);
    let calls = Mutex::new(Vec::new());
    let busy = std::thread::scope(|s| {
        for _ in 0..100 {
            s.spawn(|| {
                // The callers run at the lowest priority (nice is per thread on Linux): on
                // two cores, 100 busy client threads would otherwise starve this test's own
                // worker thread, and the figure would measure the test, not the server.
                // SAFETY: setpriority on the calling thread only changes its niceness.
                unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 19) };
                let a = agent();
                while !stop.load(Ordering::Relaxed) {
                    let t = Instant::now();
                    let (code, body) = http(a.get(&format!("{url}/api/v1/jobs")).call());
                    assert_eq!(code, 200);
                    assert!(body.len() > 10_000);
                    calls.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                }
            });
        }
        // The hand-ins start once the callers have had 100 answers: the flood is on.
        while calls.lock().unwrap().len() < 100 {
            std::thread::sleep(Duration::from_millis(10));
        }
        let busy = hand_in(&worker, 600);
        stop.store(true, Ordering::Relaxed);
        busy
    });
    let mut ms = calls.into_inner().unwrap();
    ms.sort_by(f64::total_cmp);
    eprintln!(
        "load: tiles handed in {quiet:.0}/s alone, {busy:.0}/s beside 100 list callers ({:.2}); {} list calls, \
         p50 {:.1} ms, p99 {:.1} ms",
        busy / quiet,
        ms.len(),
        percentile(&ms, 0.5),
        percentile(&ms, 0.99)
    );
    let (code, _) = server.get("/api/v1/health");
    assert_eq!(code, 200);
}

/// `clients` pollers of one URL on one thread, each on its own keep-alive connection,
/// spread over the first interval and then asking again `every` after each answer until
/// `done`; the latencies in ms. One async thread rather than a blocking thread per
/// client: on two cores, 200 blocking clients' own CPU was most of the render's slowdown
/// (0.6–0.8 CPU s a render), and the figure measured the test. It runs at normal
/// priority: at the lowest, the render's threads would starve it, and its latencies
/// would be its own waits for the CPU.
fn poll_until(addr: &str, path: &str, clients: usize, every: Duration, done: Arc<AtomicBool>) -> Vec<f64> {
    use http_body_util::{BodyExt, Empty};
    use hyper::body::Bytes;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let tasks: Vec<_> = (0..clients)
            .map(|k| {
                let (addr, path, done) = (addr.to_string(), path.to_string(), done.clone());
                tokio::spawn(async move {
                    tokio::time::sleep(every * k as u32 / clients as u32).await;
                    let tcp = tokio::net::TcpStream::connect(&addr).await.unwrap();
                    let io = hyper_util::rt::TokioIo::new(tcp);
                    let (mut conn, driver) =
                        hyper::client::conn::http1::handshake::<_, Empty<Bytes>>(io).await.unwrap();
                    tokio::spawn(driver);
                    let mut lat = Vec::new();
                    while !done.load(Ordering::Relaxed) {
                        let t = Instant::now();
                        conn.ready().await.unwrap();
                        let req = hyper::Request::get(&path).header("host", &addr).body(Empty::new()).unwrap();
                        let res = conn.send_request(req).await.unwrap();
                        assert_eq!(res.status(), 200);
                        res.into_body().collect().await.unwrap();
                        lat.push(t.elapsed().as_secs_f64() * 1e3);
                        tokio::time::sleep(every).await;
                    }
                    lat
                })
            })
            .collect();
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.unwrap());
        }
        all
    })
}

#[test]
fn two_hundred_pollers_while_a_job_renders() {
    let tmp = tempfile::tempdir().unwrap();
    let ball = tmp.path().join("ball.xml");
    // Long enough (about 6 s alone here) that starting 200 clients is not the figure.
    let xml = scene(320, 240, 2048);
    std::fs::write(&ball, &xml).unwrap();
    let direct = tmp.path().join("direct");
    tessera(&["render", ball.to_str().unwrap(), "--out", direct.to_str().unwrap(), "--exr"]);
    let server = Server::start(&tmp.path().join("data"), 2, &[]);
    let url = server.url.clone();
    let addr = url.trim_start_matches("http://").to_string();
    let server_pid = server.child.id();
    // (render seconds, server CPU seconds, this process's CPU seconds, poll latencies)
    let render = |pollers: usize| -> (f64, f64, f64, Vec<f64>) {
        let (server_cpu, own_cpu) = (cpu_seconds(server_pid), cpu_seconds(std::process::id()));
        let job = submit(&url, &xml, &[]);
        let done = Arc::new(AtomicBool::new(false));
        let t0 = Instant::now();
        let mut lat = std::thread::scope(|s| {
            // Every 250 ms, as `tessera submit --wait` polls.
            let path = format!("/api/v1/jobs/{job}");
            let polls = (pollers > 0).then(|| {
                let (addr, done) = (&addr, done.clone());
                s.spawn(move || poll_until(addr, &path, pollers, Duration::from_millis(250), done))
            });
            server.wait_state(&job, "done", Duration::from_secs(300));
            done.store(true, Ordering::Relaxed);
            polls.map(|p| p.join().unwrap()).unwrap_or_default()
        });
        let secs = t0.elapsed().as_secs_f64();
        let server_cpu = cpu_seconds(server_pid) - server_cpu;
        let own_cpu = cpu_seconds(std::process::id()) - own_cpu;
        let (code, exr) = server.get(&format!("/api/v1/jobs/{job}/images/ball.exr"));
        assert_eq!(code, 200);
        assert!(exr == std::fs::read(direct.join("ball.exr")).unwrap(), "polling changed the image");
        lat.sort_by(f64::total_cmp);
        (secs, server_cpu, own_cpu, lat)
    };
    render(0); // the workers build the scene once
               // Alternated rounds, as the machine is shared: a single render's time varies by ±10%.
    let mut rounds = Vec::new();
    for _ in 0..3 {
        let (alone, quiet_cpu, _, _) = render(0);
        let (polled, busy_cpu, pollers_cpu, lat) = render(200);
        assert!(lat.len() >= 200, "every poller was answered at least once: {} polls", lat.len());
        let per_poll_us = (busy_cpu - quiet_cpu) / lat.len() as f64 * 1e6;
        eprintln!(
            "load: render {alone:.2} s alone, {polled:.2} s beside 200 pollers ({:.3}); {} polls, p50 {:.1} ms, \
             p99 {:.1} ms; server CPU {quiet_cpu:.2} s alone, {busy_cpu:.2} s polled ({per_poll_us:.0} µs a poll); \
             the pollers' own CPU {pollers_cpu:.2} s",
            polled / alone,
            lat.len(),
            percentile(&lat, 0.5),
            percentile(&lat, 0.99)
        );
        rounds.push(polled / alone);
    }
    rounds.sort_by(f64::total_cmp);
    eprintln!("load: median render time beside 200 pollers over 3 rounds: {:.3} of the unpolled render", rounds[1]);
}
