//! How the rectifier fares in each lighting: for rendered manoeuvres, the share of pairs it
//! accepts, why it rejects the others, and how far the accepted direction is from the true
//! motion (a wrong accepted estimate is worse than a rejection).
//!
//! `cargo run --release -p deepfly-sim --example rectify_light -- [COUNT] [SEED] [JSON overrides]`
//! (`WRONG=1` prints every accepted estimate more than 10° off the true motion).

use deepfly_sim::Lighting;
use deepfly_sim::synth::{LightingMix, SynthConfig, scene};
use deepfly_stereo::rectify::{RectifyConfig, estimate};
use std::collections::BTreeMap;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(24);
    let seed: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let rcfg: RectifyConfig = match args.get(3) {
        Some(j) => serde_json::from_str(j).expect("RectifyConfig JSON"),
        None => RectifyConfig::default(),
    };
    for light in Lighting::ALL {
        let mix = LightingMix {
            normal: (light == Lighting::Normal) as u8 as f32,
            dark: (light == Lighting::Dark) as u8 as f32,
            overexposed: (light == Lighting::Overexposed) as u8 as f32,
            backlit: (light == Lighting::Backlit) as u8 as f32,
        };
        let cfg = SynthConfig {
            lighting: mix,
            ..SynthConfig::default()
        };
        let k = cfg.intrinsics;
        let mut why: BTreeMap<String, usize> = BTreeMap::new();
        let (mut ok, mut wrong, mut errs) = (0, 0, Vec::new());
        let mut spent = std::time::Duration::ZERO;
        for i in 0..count {
            let s = scene(&cfg, seed, i, 0).expect("scene");
            // The fastest of three: the machine is shared.
            let mut fastest = std::time::Duration::MAX;
            let mut r = None;
            for _ in 0..3 {
                let t = std::time::Instant::now();
                r = Some(estimate(&s.a.image, &s.b.image, &k, &rcfg));
                fastest = fastest.min(t.elapsed());
            }
            spent += fastest;
            let r = r.expect("ran");
            match r {
                Err(e) => {
                    let d = format!("{e:?}");
                    *why.entry(d.split([' ', '{']).next().unwrap().to_string())
                        .or_default() += 1;
                }
                Ok((est, _, _)) => {
                    let t = s.motion.translation_cam;
                    let n = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
                    let d = est.direction;
                    let cos = (d[0] * t[0] + d[1] * t[1] + d[2] * t[2]) / n;
                    let deg = cos.clamp(-1.0, 1.0).acos().to_degrees();
                    errs.push(deg);
                    if deg > 10.0 {
                        wrong += 1;
                        if std::env::var_os("WRONG").is_some() {
                            eprintln!(
                                "{} #{i}: {deg:.1} deg off, true {t:?}, {est:?}",
                                light.name()
                            );
                        }
                    }
                    ok += 1;
                }
            }
        }
        errs.sort_by(|a, b| a.total_cmp(b));
        let med = errs.get(errs.len() / 2).copied().unwrap_or(f64::NAN);
        println!(
            "{:11} accepted {ok:2}/{count} (direction off > 10 deg: {wrong}; median {med:.1} deg) rejected {why:?} [estimate {:.1} ms/pair]",
            light.name(),
            spent.as_secs_f64() * 1e3 / count as f64
        );
    }
}
