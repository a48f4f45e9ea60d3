//! Scores dense matching on every scene of ../shared/stereo (bad-1, bad-2, MAE, density, time)
//! without the OpenCV peer, for parameter studies:
//! `cargo run --release -p deepfly-stereo --example score -- '{"p2": 100}'` (JSON overrides of
//! `SgmConfig`; `make bench` is the full report). Each line ends with a hash of the map's
//! bits (FNV-1a), so that a change meant to keep the output can be checked to the bit.
use deepfly_stereo::eval::{Scene, scenes_in, score};
use deepfly_stereo::{Matcher, SgmConfig};
use std::path::Path;

fn main() {
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/stereo");
    let overrides = std::env::args().nth(1).unwrap_or_else(|| "{}".into());
    let (mut sum2, mut n) = (0.0, 0.0);
    for dir in scenes_in(&shared) {
        let scene = Scene::load(&dir).unwrap();
        let cfg = SgmConfig {
            max_disparity: scene.disparities(),
            ..SgmConfig::default()
        }
        .with_overrides(&overrides)
        .unwrap();
        let mut m = Matcher::new(cfg).unwrap();
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..3 {
            let o = m.run(&scene.left, &scene.right).unwrap();
            times.push(o.timings.total_ms);
            last = Some(o);
        }
        times.sort_by(f64::total_cmp);
        let o = last.unwrap();
        let s = score(&o.disparity.data, &scene.gt, &scene.mask);
        let hash = o
            .disparity
            .data
            .iter()
            .fold(0xcbf2_9ce4_8422_2325u64, |h, v| {
                (h ^ v.to_bits() as u64).wrapping_mul(0x0100_0000_01b3)
            });
        println!(
            "{:24} bad-1 {:5.2} bad-2 {:5.2} MAE {:.2} density {:5.1} {:6.1} ms  bits {hash:016x}",
            scene.name, s.bad1, s.bad2, s.mae, s.density, times[1]
        );
        sum2 += s.bad2;
        n += 1.0;
    }
    println!("average bad-2 {:.3}", sum2 / n);
}
