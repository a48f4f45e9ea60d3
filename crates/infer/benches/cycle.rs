//! `make bench`: the navigation cycle's compute and a flight's memory (issue 6 targets).
//!
//! 1. One cycle (rectify + stereo + normalise + network + decode) on simulated 640x368
//!    manoeuvres in six environments, with the shipped model (models/demo.safetensors); stage
//!    medians over BENCH_RUNS passes (default 3) over the pairs. Target: ≤ 50 ms median on
//!    this 2-core machine. The same with four paths at full size (`fine_paths = 4`), by
//!    turns. The paper's full-size network is timed by deepfly-train's `model` bench (lean
//!    runtime against PyTorch); its number from target/bench/model.json is added here when
//!    that file exists.
//! 2. Peak resident memory of `dfinfer fly` (release) over simulated flights. Target: ≤ 200 MB.
//!
//! Writes target/bench/cycle.json and target/bench/cycle.md.

use deepfly_core::waypoint::Intrinsics;
use deepfly_infer::net::Network;
use deepfly_infer::pipeline::{Pipeline, Planner};
use deepfly_sim::Env;
use deepfly_sim::synth::{LightingMix, SynthConfig, scene};
use deepfly_stereo::SgmConfig;
use serde::Serialize;
use std::path::Path;

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[derive(Serialize, Default)]
struct Stages {
    rectify_ms: f64,
    stereo_ms: f64,
    normalise_ms: f64,
    network_ms: f64,
    decode_ms: f64,
    total_ms: f64,
}

#[derive(Serialize)]
struct Report {
    machine_threads: usize,
    runs: usize,
    pairs: usize,
    rejected_pairs: usize,
    model: String,
    cycle: Stages,
    /// The paper's network alone, lean runtime (from target/bench/model.json), if measured.
    paper_network_ms: Option<f64>,
    /// The cycle with the paper's network in place of the shipped one.
    paper_cycle_ms: Option<f64>,
    /// The cycle and its matching with four paths at full size (`fine_paths = 4`), run by
    /// turns with the default's.
    four_paths_cycle_ms: f64,
    four_paths_stereo_ms: f64,
    flight_peak_rss_mb: Option<f64>,
    flights: usize,
}

fn main() {
    let runs: usize = std::env::var("BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let model = root.join("models/demo.safetensors");
    let cfg = SynthConfig {
        envs: vec![
            Env::Forest,
            Env::Road,
            Env::Open,
            Env::Corridor,
            Env::Hall,
            Env::Stairs,
        ],
        lighting: LightingMix {
            normal: 1.0,
            dark: 0.0,
            overexposed: 0.0,
            backlit: 0.0,
        },
        ..SynthConfig::default()
    };
    let pairs: Vec<_> = (0..12)
        .map(|i| {
            let s = scene(&cfg, 5, i, 0).expect("scene");
            (s.a.image, s.b.image)
        })
        .collect();
    let pipeline = |sgm: SgmConfig| {
        let net = Network::load(&model).expect("the shipped model loads");
        Pipeline::new(Some(net), Planner::Network, Intrinsics::BEBOP1, sgm).expect("pipeline")
    };
    let mut p = pipeline(SgmConfig::default());
    let mut p4 = pipeline(SgmConfig {
        fine_paths: 4,
        ..SgmConfig::default()
    });
    // Warm-up: working memory, thread pools.
    let _ = p.run(&pairs[0].0, &pairs[0].1, false);
    let _ = p4.run(&pairs[0].0, &pairs[0].1, false);
    let mut t: [Vec<f64>; 6] = Default::default();
    let (mut t4, mut s4) = (Vec::new(), Vec::new());
    let mut rejected = 0;
    for _ in 0..runs {
        for (a, b) in &pairs {
            if let Ok(o) = p4.run(a, b, false) {
                t4.push(o.times.total);
                s4.push(o.times.stereo);
            }
            match p.run(a, b, false) {
                Ok(o) => {
                    let s = o.times;
                    for (v, x) in t.iter_mut().zip([
                        s.rectify,
                        s.stereo,
                        s.normalise,
                        s.network,
                        s.decode,
                        s.total,
                    ]) {
                        v.push(x);
                    }
                }
                Err(_) => rejected += 1,
            }
        }
    }
    let [r, st, n, net_ms, d, total] = t.map(median);
    let cycle = Stages {
        rectify_ms: r,
        stereo_ms: st,
        normalise_ms: n,
        network_ms: net_ms,
        decode_ms: d,
        total_ms: total,
    };
    let paper_network_ms = std::fs::read(root.join("target/bench/model.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|j| j["lean"]["forward_batch1_ms"].as_f64());
    let paper_cycle_ms = paper_network_ms.map(|m| total - net_ms + m);

    // Memory of a flight: the release binary in the simulator.
    let tmp = tempfile::tempdir().expect("a temp folder");
    let out = tmp.path().join("fly");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_dfinfer"))
        .current_dir(&root)
        .args([
            "fly",
            "--source",
            "sim:forest,hall:2",
            "--legs",
            "4",
            "--out",
            out.to_str().expect("utf-8 temp path"),
        ])
        .stderr(std::process::Stdio::null())
        .status()
        .expect("dfinfer runs");
    let (rss, flights) = if status.success() {
        let all: Vec<serde_json::Value> =
            serde_json::from_slice(&std::fs::read(out.join("summary.json")).expect("summary"))
                .expect("summary JSON");
        let rss = all
            .iter()
            .filter_map(|f| f["peak_rss_mb"].as_f64())
            .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
        (rss, all.len())
    } else {
        (None, 0)
    };
    let report = Report {
        machine_threads: rayon::current_num_threads(),
        runs,
        pairs: pairs.len(),
        rejected_pairs: rejected,
        model: "models/demo.safetensors".into(),
        cycle,
        paper_network_ms,
        paper_cycle_ms,
        four_paths_cycle_ms: median(t4),
        four_paths_stereo_ms: median(s4),
        flight_peak_rss_mb: rss,
        flights,
    };
    let dir = root.join("target/bench");
    std::fs::create_dir_all(&dir).expect("target/bench");
    std::fs::write(
        dir.join("cycle.json"),
        serde_json::to_string_pretty(&report).expect("report") + "\n",
    )
    .expect("cycle.json");
    let c = &report.cycle;
    let opt =
        |v: Option<f64>, unit: &str| v.map_or("not measured".into(), |v| format!("{v:.1} {unit}"));
    let md = format!(
        "# dfinfer cycle benchmark\n\n{} threads; medians over {} passes of {} simulated 640x368 \
         manoeuvres ({} rejected by the rectifier), shipped model {}.\n\n\
         | stage | ms |\n|---|---|\n\
         | rectify (features, motion, warps) | {:.1} |\n| stereo | {:.1} |\n\
         | normalise | {:.1} |\n| network | {:.1} |\n| decode + waypoint | {:.1} |\n\
         | **cycle** (target ≤ 50 ms) | **{:.1}** |\n\n\
         With four paths at full size (`fine_paths = 4`, by turns with the above): stereo {:.1} ms, \
         cycle {:.1} ms.\n\n\
         With the paper's ResNet-51 at 640x368 (lean runtime, target/bench/model.md): network {}, \
         cycle {}.\n\n\
         Peak resident memory of `dfinfer fly` over {} simulated flights: {} (target ≤ 200 MB).\n",
        report.machine_threads,
        runs,
        report.pairs,
        rejected,
        report.model,
        c.rectify_ms,
        c.stereo_ms,
        c.normalise_ms,
        c.network_ms,
        c.decode_ms,
        c.total_ms,
        report.four_paths_stereo_ms,
        report.four_paths_cycle_ms,
        opt(report.paper_network_ms, "ms"),
        opt(report.paper_cycle_ms, "ms"),
        report.flights,
        opt(report.flight_peak_rss_mb, "MB"),
    );
    std::fs::write(dir.join("cycle.md"), &md).expect("cycle.md");
    print!("{md}");
}
