//! Shared helpers of the end-to-end tests: where the course scenes are, running the
//! `tessera` binaries, and a server on loopback started (and killed) by the test.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// What a test needs is missing (`what`, and how to get it): under CI=true the test
/// fails; elsewhere it says so on the terminal, past the test harness's capture (which
/// would hide a skip inside a pass), and the caller returns without testing.
pub fn skip(test: &str, what: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true but {what}");
    }
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "\nSKIPPED {test}: {what}\n");
}

/// `../shared/scenes/ceng795`, or `None` (the test skipped, loudly) outside CI when it is
/// missing. Under CI=true a missing folder fails the test.
pub fn course_scenes() -> Option<PathBuf> {
    let p = repo().join("../shared/scenes/ceng795");
    if p.join("INDEX.md").exists() {
        return Some(p);
    }
    skip(&current_test(), &format!("the course scenes are missing at {}", p.display()));
    None
}

/// The name of the test running on this thread (the harness names its threads so).
pub fn current_test() -> String {
    std::thread::current().name().unwrap_or("a test").to_string()
}

/// A binary of the workspace, built for this test run. `tessera` is this package's own;
/// the server and the worker live in their crates, and cargo builds another package's
/// binaries only when asked, so the first call builds them (a no-op when they are fresh).
pub fn bin(name: &str) -> PathBuf {
    static BUILT: std::sync::Once = std::sync::Once::new();
    let tessera = PathBuf::from(env!("CARGO_BIN_EXE_tessera"));
    match name {
        "tessera" => tessera,
        "tessera-server" | "tessera-worker" => {
            BUILT.call_once(|| {
                let mut cmd = Command::new(env!("CARGO"));
                cmd.current_dir(repo()).args(["build", "-p", "tessera-server", "-p", "tessera-worker", "--bins"]);
                // The features this test run built the server with (the tests' dependency
                // turns on the simulator), so that this build is the same one, not another.
                cmd.args(["--features", "tessera-server/sim"]);
                // The same profile as this run's `tessera` (target/release or target/debug).
                if tessera.parent().is_some_and(|d| d.ends_with("release")) {
                    cmd.arg("--release");
                }
                let out = cmd.output().expect("run cargo build");
                assert!(
                    out.status.success(),
                    "cannot build the server and worker:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            });
            tessera.with_file_name(name)
        }
        _ => panic!("unknown binary {name}"),
    }
}

/// The job book's store of a test server's data folder: the embedded SQLite file, or,
/// when `TESSERA_TEST_STORE=postgres`, a PostgreSQL database of its own (one per data
/// folder, made on first use under `TESSERA_TEST_POSTGRES`, `postgres://USER@HOST:PORT`)
/// so that the farm tests run unchanged against either engine.
pub enum TestStore {
    Sqlite(PathBuf),
    Postgres(String),
}

impl TestStore {
    pub fn for_data(data: &Path) -> TestStore {
        if std::env::var("TESSERA_TEST_STORE").as_deref() != Ok("postgres") {
            return TestStore::Sqlite(data.join("tessera.sqlite"));
        }
        Self::postgres_for(data)
    }

    /// A PostgreSQL database of the data folder's own, whatever `TESSERA_TEST_STORE` says.
    pub fn postgres_for(data: &Path) -> TestStore {
        let base = std::env::var("TESSERA_TEST_POSTGRES")
            .expect("a PostgreSQL store needs TESSERA_TEST_POSTGRES (scripts/throwaway-postgres.sh starts one)");
        let base = base.trim_end_matches('/');
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        data.hash(&mut h);
        let name = format!("t_{:016x}", h.finish());
        let mut admin =
            postgres::Client::connect(&format!("{base}/postgres"), postgres::NoTls).expect("reach the test PostgreSQL");
        let exists = !admin.query("SELECT 1 FROM pg_database WHERE datname = $1", &[&name]).unwrap().is_empty();
        if !exists {
            admin.batch_execute(&format!("CREATE DATABASE {name}")).unwrap();
        }
        TestStore::Postgres(format!("{base}/{name}"))
    }

    /// The server's `--store` argument.
    pub fn arg(&self) -> String {
        match self {
            TestStore::Sqlite(p) => format!("sqlite:{}", p.display()),
            TestStore::Postgres(url) => url.clone(),
        }
    }

    /// Tiles the store holds as finished.
    pub fn tiles_done(&self) -> u64 {
        match self {
            TestStore::Sqlite(p) => rusqlite::Connection::open(p)
                .unwrap()
                .query_row("SELECT COUNT(*) FROM tiles WHERE done = 1", [], |r| r.get::<_, i64>(0))
                .unwrap() as u64,
            TestStore::Postgres(url) => {
                let mut c = postgres::Client::connect(url, postgres::NoTls).unwrap();
                c.query_one("SELECT COUNT(*) FROM tiles WHERE done", &[]).unwrap().get::<_, i64>(0) as u64
            }
        }
    }

    /// The engine's consistency check: SQLite's `integrity_check`; on PostgreSQL, that
    /// no image, file or tile row outlives its job.
    pub fn integrity(&self) -> String {
        match self {
            TestStore::Sqlite(p) => {
                rusqlite::Connection::open(p).unwrap().query_row("PRAGMA integrity_check", [], |r| r.get(0)).unwrap()
            }
            TestStore::Postgres(url) => {
                let mut c = postgres::Client::connect(url, postgres::NoTls).unwrap();
                let mut found = Vec::new();
                for table in ["images", "job_files", "tiles"] {
                    let sql = format!(
                        "SELECT COUNT(*) FROM {table} t WHERE NOT EXISTS (SELECT 1 FROM jobs j WHERE j.id = t.job_id)"
                    );
                    let n: i64 = c.query_one(&sql, &[]).unwrap().get(0);
                    if n > 0 {
                        found.push(format!("{n} {table} rows of no job"));
                    }
                }
                if found.is_empty() {
                    "ok".into()
                } else {
                    found.join("; ")
                }
            }
        }
    }
}

/// Runs `tessera ARGS`, panicking with its output if it fails.
pub fn tessera(args: &[&str]) -> String {
    let out = Command::new(bin("tessera")).args(args).output().expect("run tessera");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "tessera {args:?} failed:\n{text}");
    text
}

pub struct Server {
    pub child: Child,
    pub url: String,
    pub data: PathBuf,
    /// The admin token the server was started with (`--admin-token`), which `get`,
    /// `json` and `wait_state` send.
    pub token: Option<String>,
}

impl Server {
    /// Starts `tessera-server` on a free loopback port with `workers` local workers.
    pub fn start(data: &Path, workers: usize, extra: &[&str]) -> Server {
        Self::start_at(data, "127.0.0.1:0", workers, extra)
    }

    /// Starts `tessera-server` on `listen`; returns once it is accepting connections.
    pub fn start_at(data: &Path, listen: &str, workers: usize, extra: &[&str]) -> Server {
        // The store of `TESSERA_TEST_STORE`, unless the test names one.
        let store = TestStore::for_data(data).arg();
        let store: &[&str] = if extra.contains(&"--store") { &[] } else { &["--store", &store] };
        let mut child = Command::new(bin("tessera-server"))
            .args(["--listen", listen, "--data"])
            .arg(data)
            .args(store)
            .args(["--workers", &workers.to_string(), "--threads", "1"])
            .args(extra)
            .env("TESSERA_WORKER_BIN", bin("tessera-worker"))
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start tessera-server");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("read the banner");
        let url = line
            .split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap_or_else(|| panic!("no address in the server's banner: {line}"))
            .to_string();
        let token =
            extra.iter().position(|a| *a == "--admin-token").and_then(|i| extra.get(i + 1)).map(|t| t.to_string());
        Server { child, url, data: data.to_path_buf(), token }
    }

    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn get(&self, path: &str) -> (u16, Vec<u8>) {
        let mut r = agent().get(&format!("{}{path}", self.url));
        if let Some(t) = &self.token {
            r = r.header("Authorization", format!("Bearer {t}"));
        }
        http(r.call())
    }

    /// `tessera` with `args`, its --token this server's.
    pub fn tessera(&self, args: &[&str]) -> String {
        let mut cmd = Command::new(bin("tessera"));
        cmd.args(args);
        if let Some(t) = &self.token {
            cmd.env("TESSERA_TOKEN", t);
        }
        let out = cmd.output().expect("run tessera");
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "tessera {args:?} failed:\n{text}");
        text
    }

    pub fn json(&self, path: &str) -> serde_json::Value {
        let (code, body) = self.get(path);
        assert_eq!(code, 200, "GET {path}: {}", String::from_utf8_lossy(&body));
        serde_json::from_slice(&body).expect("json")
    }

    /// Polls a job until it reaches `state`, failing after `timeout`.
    pub fn wait_state(&self, job: &str, state: &str, timeout: Duration) -> serde_json::Value {
        let start = Instant::now();
        loop {
            let v = self.json(&format!("/api/v1/jobs/{job}"));
            if v["state"] == state {
                return v;
            }
            assert!(
                !matches!(v["state"].as_str(), Some("failed") | Some("cancelled")) || state == v["state"],
                "job {job} ended as {}: {v}",
                v["state"]
            );
            assert!(start.elapsed() < timeout, "job {job} did not reach {state} in {timeout:?}: {v}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A child process killed (and reaped) when dropped: a test that fails part-way does not
/// leave its servers running.
pub struct KillOnDrop(pub Child);

impl std::ops::Deref for KillOnDrop {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for KillOnDrop {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Status and body of a request, whatever the status.
pub fn http(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> (u16, Vec<u8>) {
    match r {
        Ok(mut resp) => {
            let code = resp.status().as_u16();
            (code, resp.body_mut().with_config().limit(u64::MAX).read_to_vec().unwrap_or_default())
        }
        Err(ureq::Error::StatusCode(code)) => (code, Vec::new()),
        Err(e) => panic!("request failed: {e}"),
    }
}

/// The client crate's connection pool, as the command line and workers use it; every
/// status comes back as an answer.
pub fn agent() -> ureq::Agent {
    tessera_client::agent(Duration::from_secs(10), Duration::from_secs(900), Vec::new())
}

/// A folder under target/test-output for a test's images (kept for inspection).
pub fn out_dir(name: &str) -> PathBuf {
    let d = repo().join("target/test-output").join(name);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Renders a scene at a quarter of its resolution with at most 4 samples, with its EXR.
pub fn render_quick(scene: &Path, out: &Path) {
    let args = ["--scale", "0.25", "--max-samples", "4", "--exr"];
    let mut all = vec!["render", scene.to_str().unwrap(), "--out", out.to_str().unwrap()];
    all.extend(args);
    tessera(&all);
}

/// Every EXR in `dir` is free of NaN and inf; returns the EXRs checked.
pub fn assert_exrs_finite(dir: &Path) -> Vec<PathBuf> {
    let mut checked = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "exr") {
            let img = tessera_tracer::HdrImage::read_exr(&p).unwrap();
            assert!(img.data.iter().all(|v| v.is_finite()), "{} has NaN or inf", p.display());
            checked.push(p);
        }
    }
    checked
}

/// A loopback port free at the time of asking (for a server that must come back on it).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Sends `sig` (`-TERM`, `-STOP`, …) to a child process.
pub fn signal(child: &Child, sig: &str) {
    assert!(Command::new("kill").args([sig, &child.id().to_string()]).status().unwrap().success());
}

/// Waits for a child to exit, failing the test (naming `what`) if it still runs after
/// `limit`. Returns its status and how long it took.
pub fn exit_within(child: &mut Child, limit: Duration, what: &str) -> (std::process::ExitStatus, Duration) {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return (status, t0.elapsed());
        }
        assert!(t0.elapsed() < limit, "{what} still runs {} s after the signal", limit.as_secs());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A `tessera-worker` of one thread on `url`, caching bundles in `cache`. With `log`, it
/// logs each rendered tile there (the reliability tests count them); otherwise errors
/// only.
pub fn start_worker(url: &str, cache: &Path, log: Option<&Path>) -> Child {
    start_worker_with(url, cache, log, None)
}

/// `start_worker` registering with a worker token.
pub fn start_worker_with(url: &str, cache: &Path, log: Option<&Path>, token: Option<&str>) -> Child {
    let mut cmd = Command::new(bin("tessera-worker"));
    // A test that fails before it kills its workers must not leave them running (they
    // would hold the test run's output open, and retry their gone server for ever).
    cmd.args(["--server", url, "--threads", "1", "--exit-with-parent", "--cache"]).arg(cache);
    if let Some(t) = token {
        cmd.env("TESSERA_WORKER_TOKEN", t);
    }
    match log {
        Some(log) => {
            let f = std::fs::OpenOptions::new().create(true).append(true).open(log).unwrap();
            cmd.env("RUST_LOG", "tessera_worker=debug").env("NO_COLOR", "1").stderr(Stdio::from(f));
        }
        None => {
            cmd.env("RUST_LOG", "error");
        }
    }
    cmd.spawn().expect("start tessera-worker")
}

/// CPU seconds (user + system) a process has used so far: `/proc/{pid}/stat`, with
/// Linux's clock tick of 100 Hz.
pub fn cpu_seconds(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The command name may hold spaces; the fields after it do not.
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) / 100.0
}

/// A process's peak resident memory (`VmHWM`), in bytes.
pub fn vm_hwm(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 =
        s.lines().find(|l| l.starts_with("VmHWM:")).unwrap().split_whitespace().nth(1).unwrap().parse().unwrap();
    kb * 1024
}

/// A worker played by the test: registered (with `token` when the server needs one), it
/// sends its secret on every call, as `tessera-worker` does.
#[derive(Clone)]
pub struct FakeWorker {
    pub id: String,
    pub secret: String,
    /// The server's base URL.
    pub url: String,
    /// The client crate's API of that server; each call carries `secret` (a test may
    /// forge one).
    pub api: tessera_client::Api,
}

impl FakeWorker {
    pub fn register(url: &str, token: Option<&str>) -> FakeWorker {
        let api = tessera_client::Api::new(url, token.map(str::to_string), agent()).unwrap();
        let (code, b) = http(api.post("/workers").send_json(
            serde_json::json!({ "hostname": "test", "threads": 1, "protocol": tessera_proto::wire::PROTOCOL }),
        ));
        assert_eq!(code, 200, "registering: {}", String::from_utf8_lossy(&b));
        let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
        let secret = v["secret"].as_str().unwrap().to_string();
        FakeWorker {
            id: v["worker_id"].as_str().unwrap().to_string(),
            api: api.with_bearer(None),
            secret,
            url: url.to_string(),
        }
    }

    /// The URL of a path under this worker's routes (`/work`, `/jobs/J/tiles/T`, ...).
    pub fn url(&self, path: &str) -> String {
        format!("{}/api/v1/workers/{}{path}", self.url, self.id)
    }

    fn path(&self, path: &str) -> String {
        format!("/workers/{}{path}", self.id)
    }

    fn answer(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> (u16, serde_json::Value) {
        let (code, b) = http(r);
        (code, serde_json::from_slice(&b).unwrap_or(serde_json::Value::Null))
    }

    pub fn post(&self, path: &str, body: serde_json::Value) -> (u16, serde_json::Value) {
        Self::answer(self.api.post(&self.path(path)).header("Authorization", self.bearer()).send_json(body))
    }

    pub fn post_bytes(&self, path: &str, bytes: &[u8]) -> (u16, serde_json::Value) {
        Self::answer(
            self.api
                .post(&self.path(path))
                .header("Authorization", self.bearer())
                .header("Content-Type", "application/octet-stream")
                .send(bytes),
        )
    }

    pub fn put(&self, path: &str, bytes: &[u8]) -> (u16, serde_json::Value) {
        Self::answer(self.api.put(&self.path(path)).header("Authorization", self.bearer()).send(bytes))
    }

    pub fn bearer(&self) -> String {
        format!("Bearer {}", self.secret)
    }

    /// Asks for work; the answer (a tile or idle).
    pub fn ask(&self) -> serde_json::Value {
        let (code, v) = self.post("/work", serde_json::Value::Null);
        assert_eq!(code, 200, "{v}");
        v
    }

    /// Asks for work and expects a tile.
    pub fn lease(&self) -> serde_json::Value {
        let v = self.ask();
        assert_eq!(v["kind"], "tile", "{v}");
        v
    }

    /// Hands in a tile's result.
    pub fn hand_in(&self, job: &str, tile: u64, bytes: &[u8]) -> (u16, serde_json::Value) {
        self.put(&format!("/jobs/{job}/tiles/{tile}"), bytes)
    }
}

/// The demo at 96 samples and small sizes: some seconds of tiles on one thread.
/// `tessera submit SCENE --server URL [EXTRA…]` with `token` as TESSERA_TOKEN; the job's id.
pub fn submit_as(url: &str, token: &str, scene: &Path, extra: &[&str]) -> String {
    let out = Command::new(bin("tessera"))
        .arg("submit")
        .arg(scene)
        .args(["--server", url])
        .args(extra)
        .env("TESSERA_TOKEN", token)
        .output()
        .expect("run tessera submit");
    assert!(out.status.success(), "tessera submit failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().next().expect("a job id").trim().to_string()
}

pub fn slow_scene(dir: &Path) -> PathBuf {
    let src = repo().join("scenes/demo");
    std::fs::create_dir_all(dir.join("ply")).unwrap();
    for f in ["ply/icosahedron.ply", "ply/box.ply"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let xml = std::fs::read_to_string(src.join("showcase.xml"))
        .unwrap()
        .replace("<NumSamples>4</NumSamples>", "<NumSamples>96</NumSamples>")
        .replace("<ImageResolution>640 360</ImageResolution>", "<ImageResolution>256 144</ImageResolution>")
        .replace("<ImageResolution>360 360</ImageResolution>", "<ImageResolution>96 96</ImageResolution>");
    let p = dir.join("slow.xml");
    std::fs::write(&p, xml).unwrap();
    p
}

/// Waits until the server's metrics hold `line` (a gauge reaching a value, or a count
/// the book's events bring a moment after the call that caused them answered).
pub fn wait_for_metric(server: &Server, line: &str) {
    let start = Instant::now();
    loop {
        let (code, body) = server.get("/metrics");
        assert_eq!(code, 200);
        if String::from_utf8_lossy(&body).lines().any(|l| l == line) {
            return;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "the metrics never said `{line}`");
        std::thread::sleep(Duration::from_millis(20));
    }
}
