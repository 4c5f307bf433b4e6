//! No cluster runs here, so `deploy/k8s` is checked offline: `kubectl kustomize` builds
//! it, `kubernetes-validate --strict` checks every built-in kind against the API's
//! schemas, and this test checks what the schemas cannot: the servers and workers run
//! our binaries with flags they accept, take the store and tokens from the Secret, probe
//! the health route a standby fails, and the autoscaler targets the workers from zero.
//! Under `CI=true` the tools must be there (`.ci/run` installs kubernetes-validate).

mod support;

use std::process::Command;
use yaml_rust2::{Yaml, YamlLoader};

fn tool(name: &str) -> bool {
    let found = Command::new(name).arg("--help").output().is_ok_and(|o| o.status.success());
    if !found {
        support::skip(&support::current_test(), &format!("{name} is missing"));
    }
    found
}

fn strings(v: &Yaml) -> Vec<String> {
    v.as_vec().expect("a list").iter().map(|s| s.as_str().expect("a string").to_string()).collect()
}

fn find<'a>(docs: &'a [Yaml], kind: &str, name: &str) -> &'a Yaml {
    docs.iter()
        .find(|d| d["kind"].as_str() == Some(kind) && d["metadata"]["name"].as_str() == Some(name))
        .unwrap_or_else(|| panic!("no {kind} {name}"))
}

fn env<'a>(container: &'a Yaml, var: &str) -> &'a Yaml {
    container["env"]
        .as_vec()
        .expect("an env list")
        .iter()
        .find(|e| e["name"].as_str() == Some(var))
        .unwrap_or_else(|| panic!("no {var}"))
}

fn from_secret(container: &Yaml, var: &str) -> String {
    let r = &env(container, var)["valueFrom"]["secretKeyRef"];
    assert_eq!(r["name"].as_str(), Some("tessera"), "{var} is not from the Secret");
    r["key"].as_str().unwrap().to_string()
}

#[test]
fn the_kubernetes_manifests_build_validate_and_run_our_binaries() {
    if !tool("kubectl") || !tool("kubernetes-validate") {
        return;
    }
    let dir = support::repo().join("deploy/k8s");
    let out = Command::new("kubectl").arg("kustomize").arg(&dir).output().unwrap();
    assert!(out.status.success(), "kubectl kustomize: {}", String::from_utf8_lossy(&out.stderr));
    let built = support::out_dir("k8s").join("tessera.yaml");
    std::fs::write(&built, &out.stdout).unwrap();
    let check = Command::new("kubernetes-validate").args(["--strict", "--quiet"]).arg(&built).output().unwrap();
    assert!(
        check.status.success(),
        "kubernetes-validate: {}{}",
        String::from_utf8_lossy(&check.stdout),
        String::from_utf8_lossy(&check.stderr)
    );
    let docs = YamlLoader::load_from_str(&String::from_utf8(out.stdout).unwrap()).unwrap();
    use clap::CommandFactory;

    // Two servers on one store: Ready only when owning it, alive as a standby.
    let server = find(&docs, "Deployment", "tessera-server");
    assert_eq!(server["spec"]["replicas"].as_i64(), Some(2));
    let pod = &server["spec"]["template"]["spec"];
    let c = &pod["containers"][0];
    let cmd = strings(&c["command"]);
    assert_eq!(cmd[0], "tessera-server");
    let m = tessera_server::Config::command().try_get_matches_from(&cmd).expect("server flags parse");
    assert_eq!(m.get_one::<usize>("workers"), Some(&0));
    assert_eq!(c["readinessProbe"]["httpGet"]["path"].as_str(), Some("/api/v1/health"));
    assert_eq!(c["livenessProbe"]["httpGet"]["path"].as_str(), Some("/api/v1/health?live"));
    assert_eq!(from_secret(c, "TESSERA_STORE"), "store-url");
    for var in ["TESSERA_TOKEN", "TESSERA_ADMIN_TOKEN", "TESSERA_WORKER_TOKEN"] {
        from_secret(c, var);
    }
    let data = c["volumeMounts"].as_vec().unwrap().iter().find(|v| v["mountPath"].as_str() == Some("/data")).unwrap();
    let volume = pod["volumes"].as_vec().unwrap().iter().find(|v| v["name"] == data["name"]).unwrap();
    let claim = volume["persistentVolumeClaim"]["claimName"].as_str().unwrap();
    let pvc = find(&docs, "PersistentVolumeClaim", claim);
    assert_eq!(strings(&pvc["spec"]["accessModes"]), ["ReadWriteMany"]);
    let service = find(&docs, "Service", "tessera");
    assert_eq!(service["spec"]["selector"], server["spec"]["selector"]["matchLabels"]);
    find(&docs, "PodDisruptionBudget", "tessera-server");

    // Workers: through the Service, threads from the CPU limit, time to hand tiles back.
    let worker = find(&docs, "Deployment", "tessera-worker");
    let pod = &worker["spec"]["template"]["spec"];
    let c = &pod["containers"][0];
    let cmd = strings(&c["command"]);
    assert_eq!(cmd[0], "tessera-worker");
    let m = tessera_worker::Config::command().try_get_matches_from(&cmd).expect("worker flags parse");
    let port = service["spec"]["ports"][0]["port"].as_i64().unwrap();
    assert_eq!(m.get_one::<String>("server").map(String::as_str), Some(format!("http://tessera:{port}").as_str()));
    let threads = &env(c, "TESSERA_THREADS")["valueFrom"]["resourceFieldRef"];
    assert_eq!(threads["resource"].as_str(), Some("limits.cpu"));
    assert!(c["resources"]["limits"]["cpu"].as_str().is_some(), "no CPU limit to take the threads from");
    assert!(pod["terminationGracePeriodSeconds"].as_i64().unwrap() >= 60);
    from_secret(c, "TESSERA_WORKER_TOKEN");
    find(&docs, "PodDisruptionBudget", "tessera-worker");

    // KEDA scales them from zero on the queued tiles.
    let scaled = find(&docs, "ScaledObject", "tessera-worker");
    assert_eq!(scaled["apiVersion"].as_str(), Some("keda.sh/v1alpha1"));
    assert_eq!(scaled["spec"]["scaleTargetRef"]["name"], worker["metadata"]["name"]);
    assert_eq!(scaled["spec"]["minReplicaCount"].as_i64(), Some(0));
    let trigger = &scaled["spec"]["triggers"][0];
    assert_eq!(trigger["type"].as_str(), Some("prometheus"));
    let query = trigger["metadata"]["query"].as_str().unwrap();
    assert!(query.contains("tessera_tiles{state=~\"queued"), "{query}");
    assert!(trigger["metadata"]["threshold"].as_str().unwrap().parse::<f64>().unwrap() > 0.0);
}
