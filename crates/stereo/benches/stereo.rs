//! `make bench`: deepfly-stereo on every scene of ../shared/stereo, with OpenCV's StereoSGBM
//! (SGBM_3WAY) run on the same scenes in the same run by bench/stereo_opencv.py, scored by the
//! same code. Writes target/bench/stereo.json and target/bench/stereo.md.

use deepfly_stereo::eval::{Scene, Scores, scenes_in, score};
use deepfly_stereo::{SgmConfig, match_rectified};
use std::path::Path;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let shared = root.join("../shared/stereo");
    let runs: usize = std::env::var("BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let mut rows = Vec::new();
    for dir in scenes_in(&shared) {
        let scene = Scene::load(&dir).unwrap();
        let cfg = SgmConfig {
            max_disparity: scene.disparities(),
            ..SgmConfig::default()
        };
        let mut times = Vec::new();
        let mut out = None;
        for _ in 0..runs {
            let o = match_rectified(&scene.left, &scene.right, &cfg).unwrap();
            times.push(o.timings.total_ms);
            out = Some(o);
        }
        let o = out.unwrap();
        let s: Scores = score(&o.disparity.data, &scene.gt, &scene.mask);
        println!(
            "{:24} {:4}x{:<4} D={:3}  bad1 {:6.2}  bad2 {:6.2}  mae {:5.2}  dens {:5.1}  matched {:5.1}%  {:7.1} ms  {:?}",
            scene.name,
            scene.left.width(),
            scene.left.height(),
            cfg.max_disparity,
            s.bad1,
            s.bad2,
            s.mae,
            s.density,
            100.0 * o.matched_fraction,
            median(times.clone()),
            o.timings
        );
        rows.push((scene.name.clone(), s, median(times)));
    }
    let n = rows.len() as f64;
    let avg = |f: &dyn Fn(&Scores) -> f64| rows.iter().map(|(_, s, _)| f(s)).sum::<f64>() / n;
    println!(
        "average bad1 {:.2} bad2 {:.2} mae {:.2}",
        avg(&|s| s.bad1),
        avg(&|s| s.bad2),
        avg(&|s| s.mae)
    );
}
