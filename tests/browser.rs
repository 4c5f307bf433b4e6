//! The dashboard in a real browser: Debian's `chromium`, headless, driven over the
//! DevTools protocol (CDP) on loopback. Screenshots go to `target/test-output/browser/`:
//! the job list with its thumbnails, a job page mid-render with its tiles drawn over the
//! preview, and the workers page.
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
            if t0.elapsed() > timeout {
                self.screenshot("timed-out.png");
                panic!("the page did not reach `{condition}` in {timeout:?} (see timed-out.png)");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Puts files into an `<input type=file>` as if the user had picked them (its
    /// `change` event fires).
    fn set_files(&mut self, input_id: &str, files: &[PathBuf]) {
        let r =
            self.call("Runtime.evaluate", json!({ "expression": format!("document.getElementById('{input_id}')") }));
        let object = r["result"]["objectId"].as_str().unwrap_or_else(|| panic!("no #{input_id}: {r}")).to_string();
        let files: Vec<String> = files.iter().map(|p| p.display().to_string()).collect();
        self.call("DOM.setFileInputFiles", json!({ "files": files, "objectId": object }));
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
        None => {
            skip(&current_test(), "chromium is not installed (apt-get install chromium)");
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
    let job = submit_as(&server.url, TOKEN, &repo().join("scenes/demo/showcase.xml"), &[]);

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

const ADMIN: &str = "dashboard-admin-0123456789";

#[test]
fn the_dashboard_submits_follows_and_cancels_jobs() {
    let Some(mut b) = browser() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(&tmp.path().join("data"), 1, &["--admin-token", ADMIN]);
    b.goto(&format!("{}/", server.url));
    b.wait_for("!document.getElementById('login').hidden", Duration::from_secs(10));
    b.eval(&format!(
        "document.querySelector('#login input').value = '{ADMIN}'; document.querySelector('#login button').click(); true"
    ));
    b.wait_for("document.getElementById('login').hidden && document.getElementById('pick')", Duration::from_secs(10));

    // The scene XML alone: the page lists the files it needs and will not submit.
    let demo = repo().join("scenes/demo");
    b.set_files("pick", &[demo.join("showcase.xml")]);
    b.wait_for("document.querySelectorAll('#plan .files .missing').length > 0", Duration::from_secs(10));
    assert_eq!(b.eval("document.getElementById('send').disabled"), json!(true));
    let missing = b.eval("[...document.querySelectorAll('#plan .files .missing')].map(l => l.textContent).join(' ')");
    assert!(missing.as_str().unwrap().contains("ply/box.ply"), "{missing}");
    // With its files (picked without their folder: matched by name) it goes.
    b.set_files("pick", &[demo.join("showcase.xml"), demo.join("ply/box.ply"), demo.join("ply/icosahedron.ply")]);
    b.wait_for(
        "document.querySelectorAll('#plan .files .have').length > 0 && \
         document.querySelectorAll('#plan .files .missing').length === 0 && !document.getElementById('send').disabled",
        Duration::from_secs(10),
    );
    // Rendered to a target error, with the normal pass: the job's row shows each image's
    // estimate against it.
    b.eval(
        "document.getElementById('target_error').value = '2e-2'; \
         document.querySelector('input.pass[value=\"normal\"]').checked = true; \
         document.getElementById('send').click(); true",
    );
    b.wait_for("document.getElementById('msg').textContent.includes('accepted')", Duration::from_secs(30));
    let job = b.eval("document.querySelector('#msg a').textContent").as_str().unwrap().to_string();
    // It renders to the end and every thumbnail loads.
    b.wait_for(
        &format!(
            "(() => {{ const r = document.querySelector('tr[data-job=\"{job}\"]'); if (!r) return false; \
               const imgs = [...r.querySelectorAll('img.thumb')]; \
               return r.textContent.includes('done') && imgs.length === 2 && \
                      imgs.every(i => i.complete && i.naturalWidth > 0); }})()"
        ),
        Duration::from_secs(120),
    );
    let row = b.eval(&format!("document.querySelector('tr[data-job=\"{job}\"]').textContent"));
    assert!(row.as_str().unwrap().contains("(target 2.0e-2)"), "{row}");
    let image = &server.json(&format!("/api/v1/jobs/{job}"))["images"][0];
    assert!(image["estimated_error"].as_f64().is_some_and(|e| e <= 2e-2), "{image}");

    // A slow job, followed on its page: the preview over the tiles done so far, the
    // tiles being rendered outlined.
    // Slower than `slow_scene`: long enough to look at its page, its workers and cancel it.
    let slow = slow_scene(&tmp.path().join("slow"));
    let xml =
        std::fs::read_to_string(&slow).unwrap().replace("<NumSamples>96</NumSamples>", "<NumSamples>2048</NumSamples>");
    std::fs::write(&slow, xml).unwrap();
    let slow_job = submit_as(&server.url, ADMIN, &slow, &["--tile-size", "32"]);
    b.wait_for(&format!("document.querySelector('tr[data-job=\"{slow_job}\"]')"), Duration::from_secs(10));
    b.screenshot("jobs.png");
    b.goto(&format!("{}/#/jobs/{slow_job}", server.url));
    b.wait_for(
        "(() => { const c = document.getElementById('tiles-0'), i = document.getElementById('img-0'); \
           return c && +c.dataset.done > 2 && +c.dataset.rendering > 0 && i.complete && i.naturalWidth > 0; })()",
        Duration::from_secs(120),
    );
    b.screenshot("job-page.png");
    // One worker renders one tile at a time: one outlined, however many it fetched ahead.
    let outlined = b.eval("+document.getElementById('tiles-0').dataset.rendering");
    assert_eq!(outlined, json!(1), "only the tile being rendered is outlined");
    assert_eq!(server.json(&format!("/api/v1/jobs/{slow_job}"))["state"], "running");

    // The workers page: the local worker, the slow job's tile in its hands.
    b.goto(&format!("{}/#/workers", server.url));
    b.wait_for(
        &format!("document.getElementById('workers').textContent.includes('{slow_job}')"),
        Duration::from_secs(30),
    );
    // Drained from the page with a reason, then made active again.
    b.eval("document.getElementById('wreason').value = 'new disk'; document.querySelector('#workers button[data-act=\"draining\"]').click(); true");
    b.wait_for(
        "(() => { const t = document.getElementById('workers').textContent; return /drain/.test(t) && t.includes('new disk'); })()",
        Duration::from_secs(10),
    );
    let ws = server.json("/api/v1/workers");
    assert_eq!((ws[0]["state"].as_str(), ws[0]["reason"].as_str()), (Some("draining"), Some("new disk")), "{ws}");
    b.screenshot("workers.png");
    b.eval("document.getElementById('wreason').value = ''; document.querySelector('#workers button[data-act=\"active\"]').click(); true");
    b.wait_for("document.querySelector('#workers .badge.s-active') !== null", Duration::from_secs(10));
    // Held tiles read one line a job, as ranges, not one line a tile.
    let held = b.eval(
        "heldTiles([{job_id:'j',tile:9},{job_id:'j',tile:3},{job_id:'j',tile:4},{job_id:'j',tile:5},{job_id:'k',tile:1}])",
    );
    assert_eq!(held, json!("<a href=\"#/jobs/j\">j</a>: 4 tiles (3–5, 9)<br><a href=\"#/jobs/k\">k</a>: 1 tile (1)"));
    // The overlay keeps the preview's brightness: a tile with some of its samples in is
    // not veiled (only a bar along its bottom edge), one with none is; the one rendering
    // is outlined, its inside clear. Drawn on a canvas of the test's own, 96×32 pixels.
    let alphas = b.eval(
        "(() => { const c = document.createElement('canvas'); c.id = 'tiles-0'; \
           c.style.width = '96px'; c.style.height = '32px'; document.body.appendChild(c); \
           const t = (x, s0, s1, state) => ({ index: 0, x, y: 0, width: 32, height: 32, samples_start: s0, samples_end: s1, state }); \
           drawTiles({ images: [{ width: 96, height: 32, tiles: [ \
             t(0, 0, 8, 'queued'), t(0, 8, 16, 'queued'), \
             t(32, 0, 8, 'done'), t(32, 8, 16, 'queued'), \
             t(64, 0, 8, 'done'), t(64, 8, 16, 'rendering') ] }] }); \
           const g = c.getContext('2d'), s = c.width / 96; \
           const a = (x, y) => g.getImageData(Math.floor(x * s), Math.floor(y * s), 1, 1).data[3]; \
           const r = { queued: a(16, 12), partly: a(48, 12), rendering_inside: a(80, 12), rendering_edge: a(64.5, 12), \
                       bar: a(40, 31.5), veiled: +c.dataset.veiled }; c.remove(); return r; })()",
    );
    assert!(alphas["queued"].as_u64().unwrap() > 150, "nothing in: veiled {alphas}");
    assert_eq!(alphas["partly"], json!(0), "half its samples in: the preview shows as it is {alphas}");
    assert_eq!(alphas["rendering_inside"], json!(0), "{alphas}");
    assert!(alphas["rendering_edge"].as_u64().unwrap() > 200, "the rendering tile is outlined {alphas}");
    assert!(alphas["bar"].as_u64().unwrap() > 200, "the share of samples in is a bar {alphas}");
    assert_eq!(alphas["veiled"], json!(1), "{alphas}");

    // A running job's priority changes from its page.
    b.goto(&format!("{}/#/jobs/{slow_job}", server.url));
    b.wait_for("document.getElementById('setprio')", Duration::from_secs(10));
    b.eval("document.getElementById('prio').value = '7'; document.getElementById('setprio').click(); true");
    b.wait_for("document.getElementById('priomsg').textContent === 'priority 7'", Duration::from_secs(10));
    assert_eq!(server.json(&format!("/api/v1/jobs/{slow_job}"))["priority"], 7);
    // Paused from its page, it says so; resumed, it goes on.
    b.eval("document.getElementById('pause').click(); true");
    b.wait_for(
        "document.querySelector('#job .badge.s-paused') && document.getElementById('pause').textContent === 'Resume'",
        Duration::from_secs(10),
    );
    assert_eq!(server.json(&format!("/api/v1/jobs/{slow_job}"))["paused"], true);
    b.eval("document.getElementById('pause').click(); true");
    b.wait_for(
        "!document.querySelector('#job .badge.s-paused') && document.getElementById('pause').textContent === 'Pause'",
        Duration::from_secs(10),
    );
    assert_eq!(server.json(&format!("/api/v1/jobs/{slow_job}"))["paused"], false);

    // Cancel asks first: declined, the job goes on; accepted, it is cancelled.
    b.wait_for("document.getElementById('cancel')", Duration::from_secs(10));
    // Every request the page makes that is not a GET is recorded. The click handler runs
    // synchronously up to its request, so once `click()` has returned, a declined confirm
    // that sent nothing has sent nothing for good.
    b.eval(
        "window.sent = []; window.fetch = (f => (u, o) => { \
           if (o && o.method && o.method !== 'GET') sent.push(o.method + ' ' + u); return f(u, o); })(window.fetch); \
         window.asked = []; window.confirm = m => { asked.push(m); return false; }; \
         document.getElementById('cancel').click(); true",
    );
    assert_eq!(b.eval("asked.length"), json!(1));
    assert!(b.eval("asked[0]").as_str().unwrap().contains(&format!("Cancel job {slow_job}")));
    assert_eq!(b.eval("sent"), json!([]), "a declined cancel sent a request");
    assert_eq!(server.json(&format!("/api/v1/jobs/{slow_job}"))["state"], "running");
    b.eval("window.confirm = m => { asked.push(m); return true; }; document.getElementById('cancel').click(); true");
    assert_eq!(b.eval("sent.length"), json!(1), "an accepted cancel sends one request");
    b.wait_for(
        "document.querySelector('#job .badge.s-cancelled') && document.getElementById('delete')",
        Duration::from_secs(10),
    );
    assert_eq!(server.json(&format!("/api/v1/jobs/{slow_job}"))["state"], "cancelled");
    // A cancelled job shows no preview (and asks for none).
    assert_eq!(b.eval("document.getElementById('img-0').classList.contains('hidden')"), json!(true));
    // Requeued, it runs again from what it had; its event log tells each step.
    b.eval("document.getElementById('requeue').click(); true");
    b.wait_for(
        "document.querySelector('#job .badge.s-running') && document.getElementById('cancel')",
        Duration::from_secs(10),
    );
    b.wait_for(
        "['submitted', 'started', 'priority', 'paused', 'resumed', 'cancelled', 'requeued']\
           .every(k => document.querySelector(`#events tr[data-kind=\"${k}\"]`))",
        Duration::from_secs(10),
    );
    b.screenshot("job-events.png");
    server.tessera(&["cancel", &slow_job, "--server", &server.url]);

    // The list filters by state and searches ids and scene files, on the server.
    let all = server.json("/api/v1/jobs")["jobs"].as_array().unwrap().len();
    assert!(all >= 2, "{all} jobs");
    b.goto(&format!("{}/#/", server.url));
    let rows = "document.querySelectorAll('#jobs tr').length";
    b.wait_for(&format!("{rows} === {all}"), Duration::from_secs(10));
    b.eval("{ const f = document.getElementById('fstate'); f.value = 'cancelled'; f.dispatchEvent(new Event('change')); } true");
    b.wait_for(
        &format!(
            "{rows} === 1 && document.querySelector('#jobs tr').dataset.job === '{slow_job}' && \
             document.querySelector('#jobs tr .badge.s-cancelled') !== null"
        ),
        Duration::from_secs(10),
    );
    b.eval("{ const s = document.getElementById('fsearch'); s.value = 'no such scene'; s.dispatchEvent(new Event('input')); } true");
    b.wait_for(
        &format!("{rows} === 0 && !document.getElementById('empty').hidden && document.getElementById('empty').textContent === 'No jobs match.'"),
        Duration::from_secs(10),
    );
    b.eval(&format!(
        "{{ const f = document.getElementById('fstate'); f.value = ''; f.dispatchEvent(new Event('change')); \
         const s = document.getElementById('fsearch'); s.value = '{}'; s.dispatchEvent(new Event('input')); }} true",
        slow_job.to_uppercase()
    ));
    b.wait_for(
        &format!("{rows} === 1 && document.querySelector('#jobs tr').dataset.job === '{slow_job}'"),
        Duration::from_secs(10),
    );
    b.screenshot("jobs-filtered.png");

    // A finished job's page: no tile grid; its images at full size in the viewer, the
    // scene's tone mapping first, then the EXR at an exposure.
    b.goto(&format!("{}/#/jobs/{job}", server.url));
    b.wait_for(
        "document.getElementById('rerun') && document.querySelector('button[data-view=\"0\"]')",
        Duration::from_secs(10),
    );
    assert_eq!(
        b.eval("document.getElementById('tiles-0') === null && !document.querySelector('.legend')"),
        json!(true)
    );
    assert_eq!(b.eval("!!document.getElementById('alltar')"), json!(true), "no download of every image");
    b.eval("document.querySelector('button[data-view=\"0\"]').click(); true");
    let shown = |look: &str| {
        format!("(() => {{ const i = document.getElementById('vimg'); return i.dataset.look === '{look}' && i.complete && i.naturalWidth > 0; }})()")
    };
    b.wait_for(&shown("scene"), Duration::from_secs(10));
    b.eval("{ const e = document.getElementById('vexp'); e.value = '2'; e.dispatchEvent(new Event('input')); } true");
    b.wait_for(&shown("2/srgb/raw"), Duration::from_secs(10));
    let width = server.json(&format!("/api/v1/jobs/{job}"))["images"][0]["width"].clone();
    assert_eq!(b.eval("document.getElementById('vimg').naturalWidth"), width, "the viewer is not full size");
    b.screenshot("viewer.png");
    // The normal pass the job asked for, picked in the viewer.
    let sources = b.eval("[...document.getElementById('vsource').options].map(o => o.value).join(',')");
    assert_eq!(sources, json!("raw,normal"));
    b.eval("{ const s = document.getElementById('vsource'); s.value = 'normal'; s.dispatchEvent(new Event('change')); } true");
    b.wait_for(&shown("2/srgb/normal"), Duration::from_secs(10));
    let said = b.eval("document.getElementById('vmsg').textContent");
    assert!(said.as_str().unwrap().contains("the normal pass"), "{said}");

    // Re-run from a finished job's page: a new job, the same images to the byte.
    b.eval("document.getElementById('rerun').click(); true");
    b.wait_for(
        &format!("location.hash.startsWith('#/jobs/') && location.hash !== '#/jobs/{job}'"),
        Duration::from_secs(10),
    );
    let again = b.eval("location.hash.slice('#/jobs/'.length)").as_str().unwrap().to_string();
    let v = server.wait_state(&again, "done", Duration::from_secs(120));
    let exr =
        |id: &str| server.get(&format!("/api/v1/jobs/{id}/images/{}.exr", v["images"][0]["name"].as_str().unwrap()));
    let (first, second) = (exr(&job), exr(&again));
    assert!(first.0 == 200 && first.1.len() > 1000 && first == second, "a re-run made other bytes");
}
