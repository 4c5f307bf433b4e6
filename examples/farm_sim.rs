//! The 10-to-10,000-worker simulation (`tessera_server::sim`): the real scheduler
//! in virtual time, with and without batched leases; prints SCALING.md's table and,
//! with `--plot DIR`, draws its curves (`scaling-requests.png`, `scaling-latency.png`).
//!
//!     cargo run --release --example farm_sim -- [--workers 10,100,1000,10000] [--seconds 120] [--policy one|batched] [--plot DIR]

use std::time::Duration;
use tessera_server::sim::{simulate, SimConfig, BEATS, EXPIRE, LEASES, RESULTS};

// The command line's charts, shared by including the file (an example cannot use a
// binary's modules).
#[path = "../src/chart.rs"]
mod chart;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |f: &str| args.iter().position(|a| a == f).and_then(|i| args.get(i + 1).cloned());
    let counts: Vec<usize> = flag("--workers")
        .unwrap_or("10,100,1000,10000".into())
        .split(',')
        .map(|s| s.parse().expect("--workers N,N,…"))
        .collect();
    let only = flag("--policy").map(|p| match p.as_str() {
        "one" => 0,
        "batched" => 1,
        _ => panic!("--policy one|batched"),
    });
    let seconds: f64 = flag("--seconds").map_or(120.0, |s| s.parse().expect("--seconds S"));
    println!("| workers | cores | policy | requests/s | work / upload / heartbeat / register | utilisation | mean lease | tiles/s in | results MB/s | jobs done / arrived | latency p50 / p95 | deaths | scheduler's core share: all (leases / results / beats / expiry) | wall |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let names = ["one tile a request", "batched leases of 2 s"];
    let mut requests: Vec<(String, Vec<(f64, f64)>)> = names.iter().map(|n| (n.to_string(), Vec::new())).collect();
    let mut latency = requests.clone();
    for &n in &counts {
        for (k, policy) in [None, Some(Duration::from_secs(2))].into_iter().enumerate() {
            if only.is_some_and(|o| o != k) {
                continue;
            }
            let r = simulate(&SimConfig { workers: n, seconds, policy, ..SimConfig::default() });
            requests[k].1.push((n as f64, r.requests_per_s));
            latency[k].1.push((n as f64, r.latency_p50_s));
            let [w, u, b, g] = r.by_kind;
            println!(
                "| {} | {} | {} | {:.0} | {w} / {u} / {b} / {g} | {:.1}% | {:.3} s | {:.0} | {:.0} | {} / {} | {:.1} s / {:.1} s | {} | {:.3} ({:.3} / {:.3} / {:.3} / {:.3}) | {:.1} s |",
                n,
                r.cores,
                policy.map_or("one tile a request".to_string(), |d| format!("{} s batches", d.as_secs())),
                r.requests_per_s,
                100.0 * r.utilisation,
                r.mean_lease_s,
                r.tiles_per_s,
                r.result_bytes_per_s / 1e6,
                r.jobs_done,
                r.jobs_arrived,
                r.latency_p50_s,
                r.latency_p95_s,
                r.deaths,
                r.scheduler_share.iter().sum::<f64>(),
                r.scheduler_share[LEASES],
                r.scheduler_share[RESULTS],
                r.scheduler_share[BEATS],
                r.scheduler_share[EXPIRE],
                r.wall_s
            );
        }
    }
    if let Some(dir) = flag("--plot") {
        let dir = std::path::Path::new(&dir);
        std::fs::create_dir_all(dir).expect("create the plot folder");
        let charts = [
            ("scaling-requests.png", "coordinator requests a second", "requests/s", &requests),
            ("scaling-latency.png", "job latency, median (arrival to last tile)", "seconds", &latency),
        ];
        for (file, title, y, series) in charts {
            chart::log_log(title, "workers", y, series, &dir.join(file)).expect("draw the chart");
            eprintln!("wrote {}", dir.join(file).display());
        }
    }
}
