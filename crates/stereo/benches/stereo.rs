//! `make bench`: deepfly-stereo on every scene of ../shared/stereo, with OpenCV's StereoSGBM
//! (SGBM_3WAY, bench/stereo_opencv.py) on the same scenes in the same run, both scored by the
//! same code (deepfly_stereo::eval). Per scene, BENCH_ROUNDS rounds (default 5) alternate
//! between the two: the peer, then deepfly and the peer again in each round; each side's time
//! is the fastest of its medians of BENCH_RUNS runs (default 5) — the peer's BENCH_ROUNDS + 1,
//! deepfly's BENCH_ROUNDS — each after untimed calls (the peer's ten in each of its processes,
//! deepfly's BENCH_WARMUP, default 2, per setting and round), and the paired ratio is the
//! median over rounds of deepfly's median against the faster of the peer's right before and
//! right after it. Writes target/bench/stereo.json and target/bench/stereo.md.

use deepfly_core::disparity::read_pfm;
use deepfly_stereo::eval::{Scene, Scores, scenes_in, score};
use deepfly_stereo::{Matcher, SgmConfig, StereoOutput, Timings};
use serde::Serialize;
use std::collections::HashMap;
use std::path::Path;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[derive(Serialize)]
struct Row {
    scene: String,
    size: String,
    disparities: usize,
    deepfly: Scores,
    deepfly_ms: f64,
    /// The default on a rayon pool of one thread (against OpenCV's one-thread time: the
    /// like-for-like ratio, which the host's second core coming and going does not move).
    deepfly_1thread_ms: f64,
    /// The first call, which also allocates (and page-faults) the working memory.
    deepfly_first_call_ms: f64,
    /// With the slanted-plane refinement (`refine = true`).
    refined: Scores,
    refined_ms: f64,
    /// With four paths at the full-size level (`fine_paths = 4`).
    four_paths: Scores,
    four_paths_ms: f64,
    deepfly_stages_ms: Timings,
    /// The median over rounds of deepfly's median in a round against the faster of the peer's
    /// medians right before and right after that round (default threads), so that each ratio
    /// compares runs a second or two apart: a busy spell of the host that falls on one side
    /// only moves one round's ratio, not the result.
    paired_ratio: Option<f64>,
    /// [`Row::paired_ratio`] on one thread each.
    paired_ratio_1thread: Option<f64>,
    opencv: Option<Scores>,
    opencv_filled: Option<Scores>,
    opencv_ms: Option<f64>,
    opencv_1thread_ms: Option<f64>,
    /// Every round's medians: the spread behind the fastest ones and the paired ratios.
    rounds: Vec<Round>,
}

/// One round of a scene: deepfly's medians on default threads and on one thread, and the
/// peer's (default threads, one thread) right before and right after them.
#[derive(Serialize)]
struct Round {
    deepfly_ms: f64,
    deepfly_1thread_ms: f64,
    opencv_before_ms: [Option<f64>; 2],
    opencv_after_ms: [Option<f64>; 2],
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let shared = root.join("../shared/stereo");
    let out_dir = root.join("target/bench");
    let peer_dir = out_dir.join("opencv");
    std::fs::create_dir_all(&peer_dir).unwrap();
    let runs: usize = std::env::var("BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    // Untimed calls of each setting before its timed runs in every round (the peer makes ten
    // before each of its timings).
    let warmup: usize = std::env::var("BENCH_WARMUP")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let rounds: usize = std::env::var("BENCH_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5)
        .max(1);
    let scenes: Vec<Scene> = scenes_in(&shared)
        .iter()
        .map(|d| Scene::load(d).unwrap())
        .collect();
    if scenes.is_empty() {
        eprintln!("no scenes under {}: nothing to bench", shared.display());
        return;
    }
    let args = vec![
        root.join("bench/stereo_opencv.py").display().to_string(),
        peer_dir.display().to_string(),
        runs.to_string(),
    ];
    // The peer runs per scene before and after each round of deepfly's runs on that scene, and
    // each side keeps its fastest median: on this shared machine the load drifts over seconds
    // (the host's second vCPU comes and goes), and alternating keeps both sides under the same
    // conditions; with one round each (the peer before and after), a side that met a busy
    // spell in its only window missed the quiet one the other side met (ratios 0.41-0.77 in
    // ten runs of the same code).
    let run_peer = |scene: &Scene| -> Option<serde_json::Value> {
        let mut a = args.clone();
        a.push(format!(
            "{}:{}",
            shared.join(&scene.name).display(),
            scene.disparities()
        ));
        match std::process::Command::new("python3").args(&a).output() {
            Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout)
                .lines()
                .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()),
            Ok(o) => {
                eprintln!("OpenCV peer failed: {}", String::from_utf8_lossy(&o.stderr));
                None
            }
            Err(e) => {
                eprintln!("OpenCV peer not run: {e}");
                None
            }
        }
    };
    let faster =
        |a: Option<serde_json::Value>, b: Option<serde_json::Value>| -> Option<serde_json::Value> {
            match (a, b) {
                (Some(a), Some(b)) => {
                    let mut m = a.clone();
                    for k in ["ms", "ms_1thread"] {
                        let (x, y) = (
                            a[k].as_f64().unwrap_or(f64::MAX),
                            b[k].as_f64().unwrap_or(f64::MAX),
                        );
                        m[k] = serde_json::json!(x.min(y));
                    }
                    Some(m)
                }
                (a, b) => a.or(b),
            }
        };
    let mut peer: HashMap<String, serde_json::Value> = HashMap::new();
    // The index of the setting timed on `one`, a pool of one thread.
    const ONE_THREAD: usize = 3;
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let mut rows = Vec::new();
    for scene in &scenes {
        let mut cfg = SgmConfig {
            max_disparity: scene.disparities(),
            ..SgmConfig::default()
        };
        // Parameter studies: BENCH_SGM='{"p2_gamma": 16}' overrides defaults.
        if let Ok(j) = std::env::var("BENCH_SGM") {
            cfg = cfg.with_overrides(&j).expect("BENCH_SGM");
        }
        let mut peer_prev = run_peer(scene);
        let mut peer_best = peer_prev.clone();
        // Per round, deepfly against the peer beside it (default threads, one thread).
        let mut paired: [Vec<f64>; 2] = Default::default();
        // One matcher per setting, as a flight loop keeps one: a warm-up call, then timed
        // runs. The default beside the options (the refinement stage, so that it can earn its
        // place; four paths at full size). Each setting's runs follow one another, as the
        // peer's do in its process: interleaved, each run found the caches filled by the other
        // settings' working memory (three matchers' ~90 MB against a 32 MB L3), which the
        // peer's runs never do. One group of runs a round, between two runs of the peer; the
        // fastest of the rounds' medians, the same statistic as the peer's, and the settings
        // still see the same load within a few hundred milliseconds.
        let settings = [
            cfg,
            SgmConfig {
                refine: true,
                ..cfg
            },
            SgmConfig {
                fine_paths: 4,
                ..cfg
            },
            // The default again, run on the one-thread pool.
            cfg,
        ];
        let mut matchers: Vec<Matcher> =
            settings.iter().map(|c| Matcher::new(*c).unwrap()).collect();
        let first_ms = matchers[0]
            .run(&scene.left, &scene.right)
            .unwrap()
            .timings
            .total_ms;
        for m in &mut matchers[1..ONE_THREAD] {
            m.run(&scene.left, &scene.right).unwrap();
        }
        one.install(|| matchers[ONE_THREAD].run(&scene.left, &scene.right))
            .unwrap();
        let mut best = [f64::MAX; 4];
        let mut last: Vec<Option<StereoOutput>> = vec![None, None, None, None];
        let mut round_log = Vec::with_capacity(rounds);
        let peer_ms = |p: &Option<serde_json::Value>| {
            ["ms", "ms_1thread"].map(|k| p.as_ref().and_then(|v| v[k].as_f64()))
        };
        for _ in 0..rounds {
            let mut times: [Vec<f64>; 4] = Default::default();
            for (i, m) in matchers.iter_mut().enumerate() {
                // Untimed calls first, as the peer's process makes before its timed runs: the
                // first one to four runs after the peer's process were 5-60 % slower than
                // the rest (per-run times of bench runs; cold caches and sleeping workers,
                // probably).
                for r in 0..warmup + runs {
                    let o = if i == ONE_THREAD {
                        one.install(|| m.run(&scene.left, &scene.right))
                    } else {
                        m.run(&scene.left, &scene.right)
                    }
                    .unwrap();
                    if r >= warmup {
                        times[i].push(o.timings.total_ms);
                    }
                    last[i] = Some(o);
                }
            }
            let med = times.map(median);
            for (b, m) in best.iter_mut().zip(med) {
                *b = b.min(m);
            }
            let peer_next = run_peer(scene);
            round_log.push(Round {
                deepfly_ms: med[0],
                deepfly_1thread_ms: med[ONE_THREAD],
                opencv_before_ms: peer_ms(&peer_prev),
                opencv_after_ms: peer_ms(&peer_next),
            });
            if let Some(p) = faster(peer_prev, peer_next.clone()) {
                for (r, (k, i)) in paired
                    .iter_mut()
                    .zip([("ms", 0), ("ms_1thread", ONE_THREAD)])
                {
                    if let Some(t) = p[k].as_f64() {
                        r.push(med[i] / t);
                    }
                }
            }
            peer_best = faster(peer_best, peer_next.clone());
            peer_prev = peer_next;
        }
        let [paired_ratio, paired_ratio_1thread] =
            paired.map(|r| (!r.is_empty()).then(|| median(r)));
        let [o, ro, fo, _] = [0, 1, 2, 3].map(|i| last[i].take().unwrap());
        if let Some(v) = peer_best {
            peer.insert(scene.name.clone(), v);
        }
        let scored = |o: &StereoOutput| score(&o.disparity.data, &scene.gt, &scene.mask);
        let p = peer.get(&scene.name);
        let peer_score = |suffix: &str| {
            p.and_then(|_| read_pfm(&peer_dir.join(format!("{}{suffix}.pfm", scene.name))).ok())
                .map(|m| score(&m.data, &scene.gt, &scene.mask))
        };
        rows.push(Row {
            scene: scene.name.clone(),
            size: format!("{}x{}", scene.left.width(), scene.left.height()),
            disparities: cfg.max_disparity,
            deepfly: scored(&o),
            deepfly_ms: best[0],
            deepfly_1thread_ms: best[ONE_THREAD],
            deepfly_first_call_ms: first_ms,
            refined: scored(&ro),
            refined_ms: best[1],
            four_paths: scored(&fo),
            four_paths_ms: best[2],
            deepfly_stages_ms: o.timings,
            paired_ratio,
            paired_ratio_1thread,
            opencv: peer_score(""),
            opencv_filled: peer_score("_filled"),
            opencv_ms: p.and_then(|v| v["ms"].as_f64()),
            opencv_1thread_ms: p.and_then(|v| v["ms_1thread"].as_f64()),
            rounds: round_log,
        });
    }
    let n = rows.len() as f64;
    // The peer's version, as its script reported it (its speed moves with it).
    let opencv_version = peer
        .values()
        .find_map(|v| v["version"].as_str())
        .map(str::to_string);
    let named = opencv_version
        .as_deref()
        .map_or("OpenCV".to_string(), |v| format!("OpenCV {v}"));
    let avg = |f: &dyn Fn(&Row) -> Option<f64>| -> Option<f64> {
        let v: Option<Vec<f64>> = rows.iter().map(f).collect();
        v.map(|v| v.iter().sum::<f64>() / n)
    };
    let fmt = |v: Option<f64>| v.map_or("n/a".into(), |v| format!("{v:.2}"));
    let mut md = format!(
        "# deepfly-stereo bench\n\nScenes of ../shared/stereo, scored over mask_nonocc (no estimate = bad). \
         {named} StereoSGBM SGBM_3WAY (blockSize 5, P1 200, P2 800, uniqueness 10, speckle 100/2) ran in the same run. \
         Times are medians of kept-matcher runs (each setting's runs back to back, as the peer's, after {warmup} untimed calls per round where the peer makes ten), the fastest of {rounds} such medians for deepfly and of {} for the peer, the two alternating; the ratio is deepfly / OpenCV (default threads), the 1-thread ratio deepfly on one thread / OpenCV on one thread; the paired ratios are the medians over the rounds of each round's deepfly median against the faster of the peer's right before and after it (runs a second or two apart). \
         +refine = the optional slanted-plane stage; 4 paths = `fine_paths = 4` (full-size level of the pyramid; \
         scenes under 64 disparities run one level and are unchanged).\n\n\
         | scene | size | D | deepfly bad-1 | bad-2 | MAE | density | +refine bad-2 | 4 paths bad-2 | OpenCV bad-2 | filled bad-2 | density | deepfly ms | +refine ms | 4 paths ms | OpenCV ms | ratio | deepfly 1-thread ms | OpenCV 1-thread ms | 1-thread ratio | paired ratio | 1-thread paired |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        rounds + 1
    );
    for r in &rows {
        md.push_str(&format!(
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.1} | {:.2} | {:.2} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {} | {} | {:.1} | {} | {} | {} | {} |\n",
            r.scene,
            r.size,
            r.disparities,
            r.deepfly.bad1,
            r.deepfly.bad2,
            r.deepfly.mae,
            r.deepfly.density,
            r.refined.bad2,
            r.four_paths.bad2,
            fmt(r.opencv.map(|s| s.bad2)),
            fmt(r.opencv_filled.map(|s| s.bad2)),
            fmt(r.opencv.map(|s| s.density)),
            r.deepfly_ms,
            r.refined_ms,
            r.four_paths_ms,
            fmt(r.opencv_ms),
            fmt(r.opencv_ms.map(|o| r.deepfly_ms / o)),
            r.deepfly_1thread_ms,
            fmt(r.opencv_1thread_ms),
            fmt(r.opencv_1thread_ms.map(|o| r.deepfly_1thread_ms / o)),
            fmt(r.paired_ratio),
            fmt(r.paired_ratio_1thread),
        ));
    }
    md.push_str(&format!(
        "| **average** | | | {} | {} | {} | {} | {} | {} | {} | {} | {} | | | | | | | | | | |\n\n",
        fmt(avg(&|r| Some(r.deepfly.bad1))),
        fmt(avg(&|r| Some(r.deepfly.bad2))),
        fmt(avg(&|r| Some(r.deepfly.mae))),
        fmt(avg(&|r| Some(r.deepfly.density))),
        fmt(avg(&|r| Some(r.refined.bad2))),
        fmt(avg(&|r| Some(r.four_paths.bad2))),
        fmt(avg(&|r| r.opencv.map(|s| s.bad2))),
        fmt(avg(&|r| r.opencv_filled.map(|s| s.bad2))),
        fmt(avg(&|r| r.opencv.map(|s| s.density))),
    ));
    if let Some(r) = rows.iter().find(|r| r.scene == "motorcycle_640x368") {
        let t = r.deepfly_stages_ms;
        md.push_str(&format!(
            "640x368, 64 disparities (motorcycle_640x368): deepfly {:.1} ms (coarse level {:.1}; full size: census {:.1}, band costs {:.1}, aggregation + WTA {:.1}, post {:.1} = LR + speckles {:.1}, fill {:.1}, weighted median {:.1}; first call {:.1}; one thread {:.1}); OpenCV {} ms, {} ms on one thread; ratios {} (default threads), {} (one thread each); paired ratios {} and {}.\n\n",
            r.deepfly_ms, t.coarse_ms, t.census_ms, t.cost_ms, t.aggregate_ms + t.wta_ms, t.post_ms, t.lr_speckle_ms, t.fill_ms, t.median_ms, r.deepfly_first_call_ms, r.deepfly_1thread_ms, fmt(r.opencv_ms), fmt(r.opencv_1thread_ms),
            fmt(r.opencv_ms.map(|o| r.deepfly_ms / o)), fmt(r.opencv_1thread_ms.map(|o| r.deepfly_1thread_ms / o)),
            fmt(r.paired_ratio), fmt(r.paired_ratio_1thread)
        ));
    }
    // Peak memory of one whole `dfinfer disparity` process at 640x368x64 (VmHWM), when the
    // release binary exists (make bench builds it first), in CARGO_TARGET_DIR when that is set.
    let dfinfer = std::env::var_os("CARGO_TARGET_DIR")
        .map_or_else(|| root.join("target"), std::path::PathBuf::from)
        .join("release/dfinfer");
    let scene = shared.join("motorcycle_640x368");
    let mem = std::process::Command::new(&dfinfer)
        .args([
            "disparity",
            "--rectified",
            "--json",
            "--max-disparity",
            "64",
            "-o",
        ])
        .arg(out_dir.join("motorcycle_640x368.png"))
        .arg(scene.join("left.png"))
        .arg(scene.join("right.png"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| serde_json::from_slice::<serde_json::Value>(&o.stdout).ok())
        .and_then(|v| v["peak_rss_mb"].as_f64());
    md.push_str(&format!(
        "Peak memory of `dfinfer disparity` at 640x368x64 (whole process, VmHWM): {} MiB.\n",
        mem.map_or(
            "not measured (build target/release/dfinfer)".into(),
            |m| format!("{m:.1}")
        )
    ));
    let report = serde_json::json!({
        "scenes": rows,
        "peak_rss_mb_640x368x64": mem,
        "opencv_version": opencv_version,
        "rounds_per_scene": rounds,
        "runs_per_round": runs,
        "warmup_calls_per_round": warmup,
    });
    std::fs::write(
        out_dir.join("stereo.json"),
        serde_json::to_string_pretty(&report).unwrap(),
    )
    .unwrap();
    std::fs::write(out_dir.join("stereo.md"), &md).unwrap();
    print!("{md}");
}
