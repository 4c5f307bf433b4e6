//! Clients that try to hold the server's connections (slowloris headers, unauthenticated
//! trickling bodies, authenticated ones) against a real server on loopback: each is cut
//! off within its bound, and a client that sends its request at once is answered
//! meanwhile. The health latencies printed here are RELIABILITY.md's figures; the bounds
//! asserted are far from them (the machine is shared) and far below what the attacks
//! held the server to before (a header timeout, or a body's whole trickle).

mod support;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use support::*;

const CLIENT: &str = "client-token-0123456789";
const ADMIN: &str = "admin-token-0123456789";
const WORKERS: &str = "worker-token-0123456789";

/// Sockets that keep sending something slowly, each reopened when the server closes it,
/// until dropped. `start` is what each sends first, then one byte of `trickle` a tick.
struct Attack {
    stop: Arc<AtomicBool>,
    reopened: Arc<AtomicUsize>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Attack {
    fn start(addr: &str, sockets: usize, start: String, trickle: &'static [u8], tick: Duration) -> Attack {
        let (stop, reopened) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicUsize::new(0)));
        let (s, r, addr) = (stop.clone(), reopened.clone(), addr.to_string());
        let open = move || -> Option<(TcpStream, usize)> {
            let mut c = TcpStream::connect_timeout(&addr.parse().ok()?, Duration::from_secs(5)).ok()?;
            c.set_write_timeout(Some(Duration::from_secs(1))).ok()?;
            c.write_all(start.as_bytes()).ok()?;
            Some((c, 0))
        };
        let thread = std::thread::spawn(move || {
            let mut conns: Vec<Option<(TcpStream, usize)>> = (0..sockets).map(|_| open()).collect();
            while !s.load(Ordering::Relaxed) {
                for c in conns.iter_mut() {
                    let alive = match c {
                        Some((stream, at)) => {
                            let b = trickle[*at % trickle.len()];
                            *at += 1;
                            stream.write_all(&[b]).is_ok()
                        }
                        None => false,
                    };
                    if !alive {
                        *c = open();
                        r.fetch_add(1, Ordering::Relaxed);
                    }
                }
                std::thread::sleep(tick);
            }
        });
        Attack { stop, reopened, thread: Some(thread) }
    }
}

impl Drop for Attack {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One health request on a new connection: its status and how long it took.
fn health(addr: &str) -> (String, Duration) {
    let t0 = Instant::now();
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    c.write_all(format!("GET /api/v1/health HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes())
        .unwrap();
    let mut answer = Vec::new();
    let _ = c.read_to_end(&mut answer);
    let status = String::from_utf8_lossy(&answer).chars().skip(9).take(3).collect();
    (status, t0.elapsed())
}

/// `n` health requests one after another; every one must be answered 200. Returns the
/// latencies, sorted.
fn probe(addr: &str, n: usize) -> Vec<Duration> {
    let mut times: Vec<Duration> = (0..n)
        .map(|_| {
            let (status, t) = health(addr);
            assert_eq!(status, "200", "a health request was not answered");
            std::thread::sleep(Duration::from_millis(50));
            t
        })
        .collect();
    times.sort();
    times
}

/// Once the attack's sockets fill the slots (50 of them closed and reopened), 40 health
/// requests are each answered, well within the bound; prints their latencies.
fn health_holds_under(addr: &str, attack: &Attack, what: &str) {
    let t0 = Instant::now();
    while attack.reopened.load(Ordering::Relaxed) < 50 && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(attack.reopened.load(Ordering::Relaxed) >= 50, "the attack's sockets were never closed");
    let times = probe(addr, 40);
    report(what, &times, attack.reopened.load(Ordering::Relaxed));
    assert!(times[times.len() - 1] < Duration::from_secs(10), "health waited {:?}", times[times.len() - 1]);
}

fn report(what: &str, times: &[Duration], reopened: usize) {
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    eprintln!(
        "{what}: health over {} requests: p50 {:?}, p99 {:?}, max {:?} ({reopened} attacking sockets reopened)",
        times.len(),
        at(0.5),
        at(0.99),
        times[times.len() - 1]
    );
}

#[test]
fn slowloris_sockets_cannot_keep_a_prompt_client_out() {
    let tmp = tempfile::tempdir().unwrap();
    // A long header timeout, so that only closing the slowest sockets for new ones can
    // let health in: without it, every probe would wait for a slot (up to 30 s).
    let server =
        Server::start(&tmp.path().join("data"), 0, &["--max-connections", "64", "--header-timeout-secs", "30"]);
    let addr = server.url.trim_start_matches("http://").to_string();
    // 200 sockets for 64 slots, each sending a header byte every 200 ms and reopened
    // when closed: they keep every slot full.
    let attack = Attack::start(
        &addr,
        200,
        format!("GET /api/v1/health HTTP/1.1\r\nHost: {addr}\r\n"),
        b"X-Padding: aaaaaaaa\r\n",
        Duration::from_millis(200),
    );
    health_holds_under(&addr, &attack, "200 slowloris sockets, 64 slots");
}

#[test]
fn unauthenticated_bodies_are_refused_before_they_are_read() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(
        &tmp.path().join("data"),
        0,
        &["--token", CLIENT, "--admin-token", ADMIN, "--worker-token", WORKERS, "--max-connections", "64"],
    );
    let addr = server.url.trim_start_matches("http://").to_string();
    // One such request: answered 401 at once, with the body still owed.
    let t0 = Instant::now();
    let mut c = TcpStream::connect(&addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    c.write_all(
        format!("POST /api/v1/workers HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{{")
            .as_bytes(),
    )
    .unwrap();
    let mut head = [0u8; 12];
    c.read_exact(&mut head).unwrap();
    assert_eq!(&head[9..12], b"401", "{}", String::from_utf8_lossy(&head));
    assert!(t0.elapsed() < Duration::from_secs(5), "the refusal took {:?}", t0.elapsed());
    // 200 of them on 64 slots, each sending a byte a second and reopened when refused:
    // a prompt client is still answered.
    let start = format!(
        "POST /api/v1/workers HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n"
    );
    let attack = Attack::start(&addr, 200, start, b"{\"a\": 1}", Duration::from_secs(1));
    health_holds_under(&addr, &attack, "200 unauthenticated trickling bodies, 64 slots");
}

#[test]
fn a_body_that_falls_behind_the_minimum_rate_fails_with_408() {
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(
        &tmp.path().join("data"),
        0,
        &["--worker-token", WORKERS, "--body-grace-secs", "1", "--min-body-rate", "1000"],
    );
    let addr = server.url.trim_start_matches("http://").to_string();
    // With the worker token, a byte every 100 ms: far below 1000 bytes/s, but never
    // silent long enough for the idle timeout (60 s).
    let mut c = TcpStream::connect(&addr).unwrap();
    c.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    c.write_all(
        format!(
            "POST /api/v1/workers HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {WORKERS}\r\n\
             Content-Type: application/json\r\nContent-Length: 4000\r\n\r\n"
        )
        .as_bytes(),
    )
    .unwrap();
    let t0 = Instant::now();
    let mut answer = Vec::new();
    while t0.elapsed() < Duration::from_secs(30) {
        if c.write_all(b" ").is_err() {
            break;
        }
        let mut buf = [0u8; 4096];
        match c.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => answer.extend_from_slice(&buf[..n]),
            Err(_) => {}
        }
        if answer.windows(9).any(|w| w == b"too_slow\"") {
            break;
        }
    }
    let text = String::from_utf8_lossy(&answer).to_string();
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("--min-body-rate"), "{text}");
    // The grace, then the 1 s the few bytes sent are worth at 1000 bytes/s: about 1 s.
    eprintln!("a trickling body (1000 bytes/s after 1 s) was refused after {:?}", t0.elapsed());
    assert!(t0.elapsed() < Duration::from_secs(15), "{:?}", t0.elapsed());
}
