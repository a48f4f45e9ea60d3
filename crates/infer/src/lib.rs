//! dfinfer: the lean deepfly runtime. Today: dense disparity from a pair of files, and the
//! network's forward pass without Burn ([`net`]).

pub mod net;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use deepfly_core::atomic::write_atomic;
use deepfly_core::disparity::{NormaliseConfig, write_pfm};
use deepfly_core::waypoint::Intrinsics;
use deepfly_stereo::eval::load_grey;
use deepfly_stereo::rectify::RectifyConfig;
use deepfly_stereo::{SgmConfig, match_rectified, translation_pair};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// deepfly runtime: disparity, and soon the network and the flight loop.
#[derive(Debug, Parser)]
#[command(name = "dfinfer", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Dense disparity from a sideways pair: the motion is estimated from the frames, both are
    /// rectified, and the map of the left view (whichever frame that is) is written as the
    /// 0–255 map the network sees.
    Disparity {
        /// First frame (with --rectified: the left view). Colour images are converted to grey.
        left: PathBuf,
        /// Second frame (with --rectified: the right view).
        right: PathBuf,
        /// 8-bit normalised disparity PNG.
        #[arg(short, long)]
        output: PathBuf,
        /// Also write float32 disparity as PFM (rows bottom-to-top, inf = no estimate).
        #[arg(long)]
        raw: Option<PathBuf>,
        /// Camera calibration (ROS camera_info YAML); default: the Bebop 1's.
        #[arg(long)]
        intrinsics: Option<PathBuf>,
        /// The pair is already rectified (epipolar lines are rows): skip rectification.
        #[arg(long)]
        rectified: bool,
        /// Disparities searched (0 .. N-1).
        #[arg(long, default_value_t = 64)]
        max_disparity: usize,
        /// Print stage timings and match statistics as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

pub fn run() -> Result<ExitCode> {
    match Cli::parse().command {
        Command::Disparity {
            left,
            right,
            output,
            raw,
            intrinsics,
            rectified,
            max_disparity,
            json,
        } => {
            disparity(
                &left,
                &right,
                &output,
                raw.as_deref(),
                intrinsics.as_deref(),
                rectified,
                max_disparity,
                json,
            )?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn disparity(
    left: &Path,
    right: &Path,
    output: &Path,
    raw: Option<&Path>,
    intrinsics: Option<&Path>,
    rectified: bool,
    max_disparity: usize,
    json: bool,
) -> Result<()> {
    let k = match intrinsics {
        Some(p) => Intrinsics::load_camera_info(p)?,
        None => Intrinsics::BEBOP1,
    };
    let l = load_grey(left)?;
    let r = load_grey(right)?;
    let cfg = SgmConfig {
        max_disparity,
        ..SgmConfig::default()
    };
    let (out, estimate) = if rectified {
        let out = match_rectified(&l, &r, &cfg)
            .with_context(|| format!("matching {} and {}", left.display(), right.display()))?;
        (out, None)
    } else {
        let p =
            translation_pair(&l, &r, &k, &RectifyConfig::default(), &cfg).with_context(|| {
                format!(
                    "turning {} and {} into a map",
                    left.display(),
                    right.display()
                )
            })?;
        (p.stereo, Some(p.rectified.estimate))
    };
    let grey = out.grey(&NormaliseConfig::default());
    let mut png = Vec::new();
    grey.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    write_atomic(output, &png).with_context(|| format!("writing {}", output.display()))?;
    if let Some(p) = raw {
        write_pfm(p, &out.disparity).with_context(|| format!("writing {}", p.display()))?;
    }
    if json {
        println!(
            "{}",
            serde_json::json!({
                "size": [l.width(), l.height()],
                "max_disparity": max_disparity,
                "matched_fraction": out.matched_fraction,
                "motion": estimate,
                "peak_rss_mb": peak_rss_mb(),
                "timings_ms": out.timings,
            })
        );
    } else {
        eprintln!(
            "{}: {}x{}, {:.1} % matched before filling, {:.1} ms",
            output.display(),
            l.width(),
            l.height(),
            100.0 * out.matched_fraction,
            out.timings.total_ms
        );
    }
    Ok(())
}

/// Peak resident memory of this process in MiB (Linux `VmHWM`), for the memory budget.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
