//! The farm through a TLS proxy with a path prefix, as DEPLOY.md sets it up: nginx runs
//! DEPLOY.md's own site block (with a CA and certificate this test makes), and the
//! command line and a `tessera-worker` complete a job through it, the upload, the
//! bundle and the downloads included; the images are byte-identical to `tessera
//! render`. A client without the CA is refused in words that name `--ca-file`.

mod support;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use support::*;

const SCENE: &str = "scenes/demo/textures.xml";

/// DEPLOY.md's nginx site: the indented block that starts with `server {` under
/// "Behind a TLS proxy".
fn deploy_site_block() -> String {
    let doc = std::fs::read_to_string(repo().join("DEPLOY.md")).unwrap();
    let section = doc.split("## Behind a TLS proxy").nth(1).expect("DEPLOY.md has a section \"Behind a TLS proxy\"");
    let mut lines = section.lines().skip_while(|l| l.trim_end() != "    server {");
    let mut block = String::new();
    for line in lines.by_ref() {
        block.push_str(line.strip_prefix("    ").unwrap_or(line));
        block.push('\n');
        if line == "    }" {
            return block;
        }
    }
    panic!("DEPLOY.md's nginx block does not close");
}

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl").args(args).current_dir(dir).output().expect("run openssl");
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// A CA, and a certificate it signs for `localhost` and 127.0.0.1.
fn make_certificates(dir: &Path) {
    openssl(dir, &["ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "ca.key"]);
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-new",
            "-key",
            "ca.key",
            "-days",
            "2",
            "-subj",
            "/CN=tessera test CA",
            "-out",
            "ca.crt",
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
        ],
    );
    openssl(dir, &["ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "site.key"]);
    openssl(dir, &["req", "-new", "-key", "site.key", "-subj", "/CN=localhost", "-out", "site.csr"]);
    std::fs::write(
        dir.join("site.ext"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n",
    )
    .unwrap();
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            "site.csr",
            "-CA",
            "ca.crt",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "site.ext",
            "-out",
            "site.crt",
        ],
    );
}

/// nginx in the foreground with DEPLOY.md's site, pointed at `backend`, on `port`.
fn start_nginx(dir: &Path, port: u16, backend: &str) -> Nginx {
    let nginx = ["/usr/sbin/nginx", "/usr/bin/nginx"].into_iter().find(|p| Path::new(p).exists());
    let Some(nginx) = nginx else {
        panic!("this test needs nginx (apt-get install nginx; .ci/run installs it)");
    };
    let site = deploy_site_block()
        .replace("listen 443 ssl;", &format!("listen 127.0.0.1:{port} ssl;"))
        .replace("server_name lab.example;", "server_name localhost;")
        .replace("/etc/ssl/tessera.crt", &dir.join("site.crt").display().to_string())
        .replace("/etc/ssl/tessera.key", &dir.join("site.key").display().to_string())
        .replace("http://127.0.0.1:8080/", &format!("{backend}/"));
    assert!(
        site.contains(&format!("127.0.0.1:{port}")) && site.contains(backend),
        "DEPLOY.md's block changed:\n{site}"
    );
    let d = dir.display();
    // Everything nginx writes stays in the test's folder (it runs as whoever runs the test).
    let conf = format!(
        "daemon off;\nworker_processes 1;\npid {d}/nginx.pid;\nerror_log {d}/nginx-error.log warn;\n\
         events {{ worker_connections 256; }}\n\
         http {{\n access_log off;\n client_body_temp_path {d}/body;\n proxy_temp_path {d}/proxy;\n\
         fastcgi_temp_path {d}/fastcgi;\n uwsgi_temp_path {d}/uwsgi;\n scgi_temp_path {d}/scgi;\n{site}}}\n"
    );
    std::fs::write(dir.join("nginx.conf"), conf).unwrap();
    let log = std::fs::File::create(dir.join("nginx-stderr.log")).unwrap();
    let child = Command::new(nginx)
        .args(["-p", &d.to_string(), "-c"])
        .arg(dir.join("nginx.conf"))
        .stdout(Stdio::null())
        .stderr(Stdio::from(log))
        .spawn()
        .expect("start nginx");
    Nginx(child)
}

/// nginx, stopped with SIGTERM when dropped: its master then stops its workers (killed
/// outright, it would leave them holding the port).
struct Nginx(std::process::Child);

impl Drop for Nginx {
    fn drop(&mut self) {
        signal(&self.0, "-TERM");
        let _ = self.0.wait();
    }
}

/// `tessera ARGS`, its status and everything it printed.
fn run_tessera(args: &[&str]) -> (bool, String) {
    let out = Command::new(bin("tessera")).args(args).env_remove("TESSERA_CA_FILE").output().expect("run tessera");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn a_job_completes_through_a_tls_proxy_under_a_path_prefix() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    make_certificates(dir);
    let ca = dir.join("ca.crt").display().to_string();
    let scene = repo().join(SCENE);
    let direct = dir.join("direct");
    tessera(&["render", scene.to_str().unwrap(), "--out", direct.to_str().unwrap(), "--exr"]);

    // No local workers: the only worker comes in through the proxy.
    let server = Server::start(&dir.join("data"), 0, &[]);
    let port = free_port();
    let _nginx = start_nginx(dir, port, &server.url);
    let farm = format!("https://localhost:{port}/tessera");

    // The proxy is up once the server's health answers through it.
    let t0 = Instant::now();
    loop {
        let (ok, out) = run_tessera(&["status", "--server", &farm, "--ca-file", &ca]);
        if ok {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the proxy does not pass calls through: {out}");
        std::thread::sleep(Duration::from_millis(100));
    }

    // Without the CA, the system's roots do not vouch for the proxy: refused, in words.
    let (ok, out) = run_tessera(&["status", "--server", &farm]);
    assert!(!ok && out.contains("--ca-file"), "{out}");

    let worker = KillOnDrop(
        Command::new(bin("tessera-worker"))
            .args(["--server", &farm, "--ca-file", &ca, "--threads", "1", "--exit-with-parent", "--cache"])
            .arg(dir.join("cache"))
            .env("RUST_LOG", "error")
            .spawn()
            .expect("start tessera-worker"),
    );
    let out = dir.join("farm");
    let (ok, text) = run_tessera(&[
        "submit",
        scene.to_str().unwrap(),
        "--server",
        &farm,
        "--ca-file",
        &ca,
        "--wait",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "submit through the proxy: {text}");
    drop(worker);

    let mut names: Vec<_> = std::fs::read_dir(&direct).unwrap().map(|e| e.unwrap().file_name()).collect();
    names.sort();
    assert!(names.iter().any(|n| n.to_string_lossy().ends_with(".exr")), "{names:?}");
    for name in names {
        let a = std::fs::read(direct.join(&name)).unwrap();
        let b = std::fs::read(out.join(&name)).unwrap_or_else(|e| panic!("{name:?} not downloaded: {e}"));
        assert!(a == b, "{name:?} differs between tessera render and the farm through the proxy");
    }

    // The dashboard and the API viewer load under the prefix: their calls are relative
    // to their pages, so none of them leaves it.
    let roots = tessera_client::trust_roots(Some(Path::new(&ca))).unwrap();
    let agent = tessera_client::agent(Duration::from_secs(5), Duration::from_secs(30), roots);
    for page in ["/", "/api/docs/"] {
        let (status, body) = tessera_client::answer_bytes(agent.get(&format!("{farm}{page}")).call())
            .unwrap_or_else(|e| panic!("{page} through the proxy: {e}"));
        assert_eq!(status, 200, "{page}");
        let body = String::from_utf8_lossy(&body);
        for absolute in ["'/api/", "\"/api/", "`/api/"] {
            assert!(!body.contains(absolute), "{page} calls {absolute}…, outside the proxy's prefix");
        }
    }
    let (_, config) =
        tessera_client::answer_bytes(agent.get(&format!("{farm}/api/docs/swagger-initializer.js")).call()).unwrap();
    assert!(String::from_utf8_lossy(&config).contains("../v1/openapi.json"));
    let (status, _) = tessera_client::answer_bytes(agent.get(&format!("{farm}/api/v1/openapi.json")).call()).unwrap();
    assert_eq!(status, 200);
}
