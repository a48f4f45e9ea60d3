//! `dfinfer depth-eval`: the paper's Table 2 — mean depth error of the translation stereo
//! for true depths under 2 m, 2–5 m and 5–10 m (paper: 0.18, 0.38, 0.74 m) — on simulated
//! manoeuvres. Each pair is rectified from its own motion estimate and matched; depth is
//! `Z = fx · B / d` with the baseline `B` as a flight has it: measured by odometry (the paper
//! used the IMU) or, without odometry, the commanded slide. The truth is the renderer's depth
//! seen through the same rectification.

use anyhow::{Context, Result};
use deepfly_core::atomic::write_atomic;
use deepfly_sim::synth::{LightingMix, SynthConfig, rectified_depth, scene};
use deepfly_sim::{Env, Lighting};
use deepfly_stereo::rectify::{RectifyConfig, rectify};
use deepfly_stereo::{Matcher, SgmConfig};
use serde::Serialize;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct DepthArgs {
    /// `sim:ENV[,ENV...][:SEED]`: the environments (taken in turn) and the seed.
    #[arg(long, default_value = "sim:forest,road,open,corridor,hall,stairs")]
    pub source: String,
    /// Manoeuvres rendered and measured.
    #[arg(long, default_value_t = 24)]
    pub count: u64,
    /// Lighting of every scene: normal, dark, overexposed, backlit.
    #[arg(long, default_value = "normal")]
    pub lighting: String,
    /// Disparities searched (0 .. N-1).
    #[arg(long, default_value_t = 64)]
    pub max_disparity: usize,
    /// Write the numbers as JSON here (and a markdown table beside it, .md).
    #[arg(short, long)]
    pub out: Option<PathBuf>,
}

/// Table 2's depth ranges, metres.
pub const BINS: [(f32, f32); 3] = [(0.0, 2.0), (2.0, 5.0), (5.0, 10.0)];

/// The errors of one depth range.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct BinError {
    pub range_m: (f32, f32),
    /// Pixels with a true depth in the range and a match (not filled in).
    pub pixels: u64,
    /// Mean |Z_est − Z_true| with the odometry baseline, metres.
    pub mean_error_m: f64,
    /// The same with the commanded slide as the baseline.
    pub mean_error_commanded_m: f64,
    /// Median |Z_est − Z_true| (matched pixels, odometry baseline), metres: the mean is
    /// ruled by the few gross mismatches.
    pub median_error_m: f64,
    /// Over every pixel of the dense map (filled ones included), odometry baseline.
    pub mean_error_dense_m: f64,
    pub dense_pixels: u64,
}

/// Depth from disparity: `Z = fx · B / d`; no depth without disparity.
pub fn depth(fx: f64, baseline_m: f64, d: f32) -> Option<f64> {
    (d > 0.0 && d.is_finite()).then(|| fx * baseline_m / d as f64)
}

#[derive(Debug, Clone, Serialize)]
pub struct DepthReport {
    pub envs: Vec<Env>,
    pub seed: u64,
    pub lighting: Lighting,
    pub scenes: u64,
    /// Scenes whose pair could not be rectified (no estimate, skipped).
    pub rejected: u64,
    pub bins: Vec<BinError>,
    /// Paper Table 2, for comparison.
    pub paper_m: [f64; 3],
}

pub fn run(a: &DepthArgs) -> Result<()> {
    let (envs, seed) = crate::flight::parse_sim(&a.source)
        .with_context(|| format!("--source {}: expected sim:ENV[:SEED]", a.source))??;
    let lighting: Lighting = a
        .lighting
        .parse()
        .with_context(|| format!("--lighting {}", a.lighting))?;
    if a.count == 0 {
        anyhow::bail!("--count must be at least 1");
    }
    let mix = LightingMix {
        normal: (lighting == Lighting::Normal) as u8 as f32,
        dark: (lighting == Lighting::Dark) as u8 as f32,
        overexposed: (lighting == Lighting::Overexposed) as u8 as f32,
        backlit: (lighting == Lighting::Backlit) as u8 as f32,
    };
    let cfg = SynthConfig {
        envs: envs.clone(),
        lighting: mix,
        ..SynthConfig::default()
    };
    let k = cfg.intrinsics;
    let mut matcher = Matcher::new(SgmConfig {
        max_disparity: a.max_disparity,
        ..SgmConfig::default()
    })
    .context("--max-disparity")?;
    let commanded = cfg.manoeuvre.baseline_m;
    // Per bin: sums of errors (odometry, commanded, dense) and counts (matched, dense).
    let mut sums = [[0f64; 3]; 3];
    let mut counts = [[0u64; 2]; 3];
    let mut rejected = 0;
    // Matched errors per bin, in centimetres, for the medians.
    let mut hist = vec![vec![0u64; 100_000]; 3];
    let progress = deepfly_core::progress::Progress::new(a.count, "manoeuvres");
    for i in 0..a.count {
        let s = scene(&cfg, seed, i, 0)?;
        progress.inc();
        let r = match rectify(&s.a.image, &s.b.image, &k, &RectifyConfig::default()) {
            Ok(r) => r,
            Err(e) => {
                progress.line(&format!("manoeuvre {} ({}): rejected: {e}", i + 1, s.env));
                rejected += 1;
                continue;
            }
        };
        let st = matcher.run(&r.left, &r.right)?;
        let left = if r.estimate.second_is_left {
            &s.b
        } else {
            &s.a
        };
        let truth = rectified_depth(&left.depth, &k, &r.h_left);
        let t = s.motion.translation_cam;
        let odometry = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
        for ((&d, &c), &z) in st.disparity.data.iter().zip(&st.confidence).zip(&truth) {
            let Some(bin) = BINS.iter().position(|&(lo, hi)| z >= lo && z < hi) else {
                continue;
            };
            let z = z as f64;
            let (Some(zo), Some(zc)) = (depth(k.fx, odometry, d), depth(k.fx, commanded, d)) else {
                continue;
            };
            sums[bin][2] += (zo - z).abs();
            counts[bin][1] += 1;
            if c > 0.0 {
                sums[bin][0] += (zo - z).abs();
                sums[bin][1] += (zc - z).abs();
                counts[bin][0] += 1;
                hist[bin][((zo - z).abs() * 100.0).min(99_999.0) as usize] += 1;
            }
        }
    }
    progress.finish();
    let bins: Vec<BinError> = (0..3)
        .map(|b| {
            // No pixels (every pair rejected, say): no number rather than a zero.
            let n = if counts[b][0] == 0 {
                f64::NAN
            } else {
                counts[b][0] as f64
            };
            BinError {
                range_m: BINS[b],
                pixels: counts[b][0],
                mean_error_m: sums[b][0] / n,
                mean_error_commanded_m: sums[b][1] / n,
                median_error_m: median_cm(&hist[b]) / 100.0,
                mean_error_dense_m: if counts[b][1] == 0 {
                    f64::NAN
                } else {
                    sums[b][2] / counts[b][1] as f64
                },
                dense_pixels: counts[b][1],
            }
        })
        .collect();
    let report = DepthReport {
        envs,
        seed,
        lighting,
        scenes: a.count,
        rejected,
        bins,
        paper_m: [0.1765, 0.3823, 0.7392],
    };
    let md = markdown(&report);
    println!("{md}");
    if let Some(p) = &a.out {
        let j = serde_json::to_vec_pretty(&report).expect("reports serialise");
        write_atomic(p, &j).with_context(|| format!("writing {}", p.display()))?;
        let m = p.with_extension("md");
        write_atomic(&m, md.as_bytes()).with_context(|| format!("writing {}", m.display()))?;
    }
    Ok(())
}

/// The median of a histogram of whole centimetres (the bin's centre).
fn median_cm(h: &[u64]) -> f64 {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return f64::NAN;
    }
    let mut acc = 0;
    for (cm, &c) in h.iter().enumerate() {
        acc += c;
        if 2 * acc >= n {
            return cm as f64 + 0.5;
        }
    }
    f64::NAN
}

pub fn markdown(r: &DepthReport) -> String {
    let mut s = format!(
        "Depth accuracy (paper Table 2) on {} simulated manoeuvres ({} rejected), {} light, \
         environments {}:\n\n| depth range | < 2 m | 2 - 5 m | 5 - 10 m |\n|---|---|---|---|\n",
        r.scenes,
        r.rejected,
        r.lighting,
        r.envs
            .iter()
            .map(|e| e.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let row = |name: &str, f: &dyn Fn(&BinError) -> String| {
        format!(
            "| {name} | {} |\n",
            r.bins.iter().map(f).collect::<Vec<_>>().join(" | ")
        )
    };
    let m = |v: f64| {
        if v.is_finite() {
            format!("{v:.3}")
        } else {
            "–".into()
        }
    };
    s += &row("mean error, m (odometry baseline)", &|b| m(b.mean_error_m));
    s += &row("median error, m (odometry baseline)", &|b| {
        m(b.median_error_m)
    });
    s += &row("mean error, m (commanded 25 cm)", &|b| {
        m(b.mean_error_commanded_m)
    });
    s += &row("mean error, m (dense map, filled pixels too)", &|b| {
        m(b.mean_error_dense_m)
    });
    s += &row("matched pixels", &|b| b.pixels.to_string());
    s += &format!(
        "| paper (SPS-Stereo, Bebop, IMU baseline) | {} |\n",
        r.paper_m
            .iter()
            .map(|v| format!("{v:.3}"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_by_hand() {
        // The Bebop's fx 396.17782 px, 25 cm: 39.617782 px of disparity is 2.5 m.
        let z = depth(396.17782, 0.25, 39.617782).unwrap();
        assert!((z - 2.5).abs() < 1e-6, "{z}");
        assert_eq!(depth(396.0, 0.25, 0.0), None);
        assert_eq!(depth(396.0, 0.25, f32::NAN), None);
        // Errors 3, 7, 7, 50 cm: the median is in the 7 cm bin.
        let mut h = vec![0u64; 100];
        h[3] += 1;
        h[7] += 2;
        h[50] += 1;
        assert_eq!(median_cm(&h), 7.5);
    }
}
