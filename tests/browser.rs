//! The dashboard in a real browser: Debian's `chromium`, headless, driven over the
//! DevTools protocol (CDP) on loopback. Screenshots go to `target/test-output/browser/`.
//! Under `CI=true` a missing chromium fails the test (`.ci/run` installs it); elsewhere
//! the test says so and passes.

mod support;

use serde_json::{json, Value};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use support::*;
use tungstenite::{Message, WebSocket};

/// A headless chromium with one page, spoken to over CDP.
struct Browser {
    child: Child,
    ws: WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
    next_id: u64,
    _profile: tempfile::TempDir,
}

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"].iter().find_map(|name| {
        let out = Command::new("sh").args(["-c", &format!("command -v {name}")]).output().ok()?;
        out.status.success().then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
    })
}

impl Browser {
    fn start(bin: &Path) -> Browser {
        let profile = tempfile::tempdir().unwrap();
        // Nothing but the page under test: no first-run, sync, updates or other traffic.
        let child = Command::new(bin)
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-default-apps",
                "--disable-extensions",
                "--metrics-recording-only",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
                "--window-size=1280,900",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromium");
        // Chromium writes the port it chose into the profile.
        let port_file = profile.path().join("DevToolsActivePort");
        let t0 = Instant::now();
        let port = loop {
            if let Some(p) =
                std::fs::read_to_string(&port_file).ok().and_then(|s| s.lines().next()?.parse::<u16>().ok())
            {
                break p;
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "chromium did not open its DevTools port");
            std::thread::sleep(Duration::from_millis(100));
        };
        let targets: Value = loop {
            let (code, body) = http(agent().get(&format!("http://127.0.0.1:{port}/json/list")).call());
            if code == 200 {
                let v: Value = serde_json::from_slice(&body).unwrap();
                if v.as_array().is_some_and(|a| a.iter().any(|t| t["type"] == "page")) {
                    break v;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "chromium has no page");
            std::thread::sleep(Duration::from_millis(100));
        };
        let page = targets.as_array().unwrap().iter().find(|t| t["type"] == "page").unwrap();
        let (ws, _) = tungstenite::connect(page["webSocketDebuggerUrl"].as_str().unwrap()).expect("CDP websocket");
        Browser { child, ws, next_id: 1, _profile: profile }
    }

    /// Sends a CDP command and returns its result (events in between are dropped).
    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        self.ws
            .send(Message::Text(json!({ "id": id, "method": method, "params": params }).to_string().into()))
            .unwrap();
        loop {
            let msg = self.ws.read().expect("CDP answer");
            let Message::Text(t) = msg else { continue };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["id"] == id {
                assert!(v["error"].is_null(), "{method}: {v}");
                return v["result"].clone();
            }
        }
    }

    /// Evaluates a JavaScript expression in the page (promises awaited); its value.
    fn eval(&mut self, js: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({ "expression": js, "awaitPromise": true, "returnByValue": true }));
        assert!(r["exceptionDetails"].is_null(), "{js}: {r}");
        r["result"]["value"].clone()
    }

    fn goto(&mut self, url: &str) {
        self.call("Page.navigate", json!({ "url": url }));
        self.wait_for("document.readyState === 'complete'", Duration::from_secs(30));
    }

    /// Polls a JavaScript condition until it is true.
    fn wait_for(&mut self, condition: &str, timeout: Duration) {
        let t0 = Instant::now();
        while self.eval(&format!("Boolean({condition})")) != json!(true) {
            assert!(t0.elapsed() < timeout, "the page did not reach `{condition}` in {timeout:?}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn screenshot(&mut self, name: &str) {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }));
        use base64::Engine;
        let png = base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().unwrap()).unwrap();
        let p = out_dir("browser").join(name);
        std::fs::write(&p, png).unwrap();
        eprintln!("screenshot: {}", p.display());
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn browser() -> Option<Browser> {
    match chromium() {
        Some(bin) => Some(Browser::start(&bin)),
        None if std::env::var("CI").as_deref() == Ok("true") => {
            panic!("chromium is not installed (CI=true): `apt-get install chromium`")
        }
        None => {
            eprintln!("skipping: chromium is not installed (apt-get install chromium)");
            None
        }
    }
}

const TOKEN: &str = "dashboard-token-0123456789";

#[test]
fn the_dashboard_asks_for_the_token_then_shows_the_jobs_with_their_images() {
    let Some(mut b) = browser() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 1, &["--token", TOKEN]);
    // A job submitted by the command line with the token, rendered to the end.
    let out = Command::new(bin("tessera"))
        .args(["submit"])
        .arg(repo().join("scenes/demo/showcase.xml"))
        .args(["--server", &server.url])
        .env("TESSERA_TOKEN", TOKEN)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let job = String::from_utf8_lossy(&out.stdout).lines().next().unwrap().trim().to_string();

    // Without a token the page lists nothing and asks for one.
    b.goto(&format!("{}/", server.url));
    b.wait_for("!document.getElementById('login').hidden", Duration::from_secs(10));
    assert_eq!(b.eval("document.querySelectorAll('#jobs tr').length"), json!(0));
    b.screenshot("token-asked.png");
    // A wrong token is refused and said so.
    b.eval(
        "document.querySelector('#login input').value = 'wrong-token-00000000000'; \
         document.querySelector('#login button').click(); true",
    );
    b.wait_for("document.getElementById('loginmsg').textContent.includes('refused')", Duration::from_secs(10));
    // The right one: the job appears, finishes, and its thumbnails load.
    b.eval(&format!(
        "document.querySelector('#login input').value = '{TOKEN}'; document.querySelector('#login button').click(); true"
    ));
    b.wait_for(&format!("document.getElementById('jobs').textContent.includes('{job}')"), Duration::from_secs(10));
    b.wait_for(
        "document.getElementById('jobs').textContent.includes('done') && \
         [...document.querySelectorAll('#jobs img')].length === 2 && \
         [...document.querySelectorAll('#jobs img')].every(i => i.complete && i.naturalWidth > 0)",
        Duration::from_secs(120),
    );
    assert!(b.eval("document.getElementById('login').hidden") == json!(true));
    b.screenshot("jobs-with-token.png");
    // The token lives in the tab's session storage, not in a cookie.
    assert_eq!(b.eval("document.cookie"), json!(""));
    assert_eq!(b.eval("sessionStorage.getItem('tessera-token')"), json!(TOKEN));
}
