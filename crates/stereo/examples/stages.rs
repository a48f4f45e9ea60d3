//! Times dense matching on one scene (default motorcycle_640x368) with a kept Matcher, for
//! optimisation work: `cargo run --release -p deepfly-stereo --example stages [SCENE_DIR] [RUNS]
//! [JSON overrides of SgmConfig]` (`-` for the default scene).
//! Prints, per stage, the fastest and the median of the runs (this machine is shared and noisy:
//! the fastest run is the one least disturbed).
use deepfly_stereo::eval::Scene;
use deepfly_stereo::{Matcher, SgmConfig, Timings};
use std::path::PathBuf;

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .filter(|d| d != "-")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../../shared/stereo/motorcycle_640x368")
        });
    let runs: usize = args
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or(30)
        .max(1);
    let overrides = args.next().unwrap_or_else(|| "{}".into());
    let scene = Scene::load(&dir).unwrap();
    let cfg = SgmConfig {
        max_disparity: scene.disparities(),
        ..SgmConfig::default()
    }
    .with_overrides(&overrides)
    .unwrap();
    let mut m = Matcher::new(cfg).unwrap();
    let t: Vec<Timings> = (0..runs)
        .map(|_| m.run(&scene.left, &scene.right).unwrap().timings)
        .collect();
    let stage = |name: &str, f: &dyn Fn(&Timings) -> f64| {
        let mut v: Vec<f64> = t.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        println!(
            "{name:>22}: fastest {:6.2} ms, median {:6.2} ms",
            v[0],
            v[runs / 2]
        );
    };
    println!("{} ({} runs)", scene.name, runs);
    stage("total", &|t| t.total_ms);
    stage("coarse level", &|t| t.coarse_ms);
    stage("census", &|t| t.census_ms);
    stage("costs", &|t| t.cost_ms);
    stage("aggregation + WTA", &|t| t.aggregate_ms + t.wta_ms);
    stage("LR check + speckles", &|t| t.lr_speckle_ms);
    stage("fill", &|t| t.fill_ms);
    stage("refinement", &|t| t.refine_ms);
    stage("(weighted) median", &|t| t.median_ms);
}
