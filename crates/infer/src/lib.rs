//! dfinfer: the lean deepfly runtime (no Burn): dense disparity from a pair of files, the
//! network's forward pass ([`net`]), one navigation cycle ([`pipeline`]) and the flight loop
//! ([`fly`]) with its frame sources and vehicle links ([`sources`], the simulator in
//! [`simfly`]), and what a flight leaves behind ([`report`]).

pub mod clock;
pub mod deptheval;
mod direct;
pub mod feeds;
pub mod flight;
pub mod fly;
pub mod mav;
pub mod net;
pub mod pipeline;
pub mod report;
pub mod rtp;
pub mod simfly;
pub mod sources;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use deepfly_core::atomic::write_atomic;
use deepfly_core::disparity::{NormaliseConfig, write_pfm};
use deepfly_core::waypoint::Intrinsics;
use deepfly_stereo::eval::load_grey;
use deepfly_stereo::rectify::RectifyConfig;
use deepfly_stereo::{SgmConfig, match_rectified, translation_pair};
use pipeline::{Decision, Pipeline, Planner};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// deepfly runtime: disparity, the network, one cycle, and the flight loop.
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
        #[command(flatten)]
        pair: Pair,
        /// 8-bit normalised disparity PNG.
        #[arg(short, long)]
        output: PathBuf,
        /// Also write float32 disparity as PFM (rows bottom-to-top, inf = no estimate).
        #[arg(long)]
        raw: Option<PathBuf>,
        /// Print stage timings and match statistics as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// One navigation cycle from files (§3): the sideways pair → motion estimate and
    /// rectification → dense disparity → the 0–255 map → network → boxes, order check,
    /// waypoint and bearing; every stage timed.
    Cycle {
        #[command(flatten)]
        pair: Pair,
        /// Exported model (`dftrain export`), its .json sidecar beside it.
        #[arg(long, default_value = "models/demo.safetensors")]
        model: PathBuf,
        /// Write the map with the boxes and the waypoint here (PNG).
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Fly (§3, §5): frame A, the sideways move, frame B, the cycle, a leg towards the
    /// waypoint, and again — in the simulator (`--source sim:forest`), on recorded frames or
    /// image files; commands to the simulated vehicle or as JSON lines on stdout. Writes a
    /// JSON line per cycle, an overlay per cycle, the trajectory (simulator) and a summary
    /// in the layout of the paper's Table 1 to --out.
    Fly(flight::FlyArgs),
    /// The paper's Table 2 in the simulator: mean depth error of the translation stereo for
    /// true depths < 2 m, 2–5 m and 5–10 m, each pair rectified from its own motion estimate,
    /// the baseline from odometry (and, for comparison, the commanded slide).
    DepthEval(deptheval::DepthArgs),
    /// One network step on a disparity map (the 0–255 map `disparity` writes): the boxes
    /// (left to right, §4.2), the order check (§6.1), the waypoint — the centre of the
    /// biggest box (§3.2) — and its bearing, with timings.
    Predict {
        /// Disparity map (8-bit grey PNG; colour is converted to grey).
        map: PathBuf,
        /// Exported model (`dftrain export`), its .json sidecar beside it.
        #[arg(long, default_value = "models/demo.safetensors")]
        model: PathBuf,
        /// Camera calibration for the bearing (ROS camera_info YAML); default: the Bebop 1's.
        #[arg(long)]
        intrinsics: Option<PathBuf>,
        /// Write the map with the boxes and the waypoint here (PNG).
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// Two frames of the sideways move and how to turn them into a map.
#[derive(Debug, clap::Args)]
pub struct Pair {
    /// First frame (with --rectified: the left view). Colour images are converted to grey.
    pub left: PathBuf,
    /// Second frame (with --rectified: the right view).
    pub right: PathBuf,
    /// Camera calibration (ROS camera_info YAML); default: the Bebop 1's.
    #[arg(long)]
    pub intrinsics: Option<PathBuf>,
    /// The pair is already rectified (epipolar lines are rows): skip rectification.
    #[arg(long)]
    pub rectified: bool,
    /// Disparities searched (0 .. N-1).
    #[arg(long, default_value_t = 64)]
    pub max_disparity: usize,
    /// Aggregation paths at full size (coarse to fine, 64+ disparities): 8, or 4 (rows and
    /// columns only; faster, slightly less accurate).
    #[arg(long, default_value_t = 8)]
    pub fine_paths: usize,
}

pub fn run() -> Result<ExitCode> {
    match Cli::parse().command {
        Command::Disparity {
            pair,
            output,
            raw,
            json,
        } => {
            disparity(&pair, &output, raw.as_deref(), json)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Cycle {
            pair,
            model,
            overlay,
            json,
        } => {
            cycle(&pair, &model, overlay.as_deref(), json)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Fly(args) => flight::run(&args),
        Command::DepthEval(args) => {
            deptheval::run(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Predict {
            map,
            model,
            intrinsics,
            overlay,
            json,
        } => {
            predict(
                &map,
                &model,
                intrinsics.as_deref(),
                overlay.as_deref(),
                json,
            )?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn predict(
    map_path: &Path,
    model: &Path,
    intrinsics: Option<&Path>,
    overlay: Option<&Path>,
    json: bool,
) -> Result<()> {
    use deepfly_core::model::{Head, network_input};
    use std::time::Instant;
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let mut net =
        net::Network::load(model).with_context(|| format!("loading {}", model.display()))?;
    let load_ms = ms(t);
    let map = load_grey(map_path)?;
    if net.sidecar.model.head == Head::Count {
        let t = Instant::now();
        let input = network_input(&map, &net.sidecar.model);
        let out = net.forward(&input)?;
        let forward_ms = ms(t);
        let count = out
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(i, _)| i);
        if json {
            println!(
                "{}",
                serde_json::json!({"map": map_path, "count": count, "logits": out,
                    "timings_ms": {"load": load_ms, "forward": forward_ms}})
            );
        } else {
            println!(
                "{}: {count} navigable regions ({forward_ms:.1} ms)",
                map_path.display()
            );
        }
        return Ok(());
    }
    let camera = camera(intrinsics)?;
    let mut p = Pipeline::new(Some(net), Planner::Network, camera, SgmConfig::default())?;
    let mut times = pipeline::StageTimes::default();
    let step = p
        .decide(&map, &mut times)
        .with_context(|| format!("the network on {}", map_path.display()))?;
    let k = camera.scaled_to(step.frame);
    if let Some(o) = overlay {
        write_overlay(o, &map, &step, &camera)?;
    }
    if json {
        let mut j = step.json(&k);
        j["map"] = serde_json::json!(map_path);
        j["model"] = serde_json::json!(model);
        j["timings_ms"] =
            serde_json::json!({"load": load_ms, "forward": times.network, "decode": times.decode});
        println!("{j}");
    } else {
        println!("{}: {} boxes", map_path.display(), step.boxes.len());
        step.print(&k);
        println!(
            "  network {:.1} ms (model load {load_ms:.1} ms)",
            times.network
        );
    }
    Ok(())
}

/// The calibration file's intrinsics, or the Bebop 1's.
pub(crate) fn camera(path: Option<&Path>) -> Result<Intrinsics> {
    Ok(match path {
        Some(p) => Intrinsics::load_camera_info(p)?,
        None => Intrinsics::BEBOP1,
    })
}

fn write_overlay(out: &Path, map: &image::GrayImage, d: &Decision, k: &Intrinsics) -> Result<()> {
    let img = report::overlay(map, d, k);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    write_atomic(out, &png).with_context(|| format!("writing {}", out.display()))
}

/// The frames → dense disparity of the left view (rectified first unless `rectified`).
fn pair_to_disparity(
    pair: &Pair,
    k: &Intrinsics,
) -> Result<(
    deepfly_stereo::StereoOutput,
    Option<deepfly_stereo::rectify::MotionEstimate>,
)> {
    let (left, right) = (&pair.left, &pair.right);
    let l = load_grey(left)?;
    let r = load_grey(right)?;
    let cfg = SgmConfig {
        max_disparity: pair.max_disparity,
        fine_paths: pair.fine_paths,
        ..SgmConfig::default()
    };
    if pair.rectified {
        let out = match_rectified(&l, &r, &cfg)
            .with_context(|| format!("matching {} and {}", left.display(), right.display()))?;
        Ok((out, None))
    } else {
        let p =
            translation_pair(&l, &r, k, &RectifyConfig::default(), &cfg).with_context(|| {
                format!(
                    "turning {} and {} into a map",
                    left.display(),
                    right.display()
                )
            })?;
        Ok((p.stereo, Some(p.rectified.estimate)))
    }
}

fn cycle(pair: &Pair, model: &Path, overlay: Option<&Path>, json: bool) -> Result<()> {
    use std::time::Instant;
    let (left, right) = (&pair.left, &pair.right);
    let net = net::Network::load(model).with_context(|| format!("loading {}", model.display()))?;
    let camera = camera(pair.intrinsics.as_deref())?;
    let sgm = SgmConfig {
        max_disparity: pair.max_disparity,
        fine_paths: pair.fine_paths,
        ..SgmConfig::default()
    };
    let mut p = Pipeline::new(Some(net), Planner::Network, camera, sgm)?;
    let t = Instant::now();
    let (a, b) = (load_grey(left)?, load_grey(right)?);
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let out = p
        .run(&a, &b, pair.rectified)
        .with_context(|| format!("one cycle on {} and {}", left.display(), right.display()))?;
    let step = &out.decision;
    let k = camera.scaled_to(step.frame);
    if let Some(o) = overlay {
        write_overlay(o, &out.map, step, &camera)?;
    }
    let t = out.times;
    let total = load_ms + t.total;
    if json {
        let mut j = step.json(&k);
        j["motion"] = serde_json::json!(out.estimate);
        j["timings_ms"] = serde_json::json!({
            "load_rectify": load_ms + t.rectify,
            "stereo": t.stereo,
            "normalise": t.normalise,
            "network": t.network,
            "decode": t.decode,
            "total": total,
        });
        println!("{j}");
    } else {
        println!(
            "{} + {}: {} boxes",
            left.display(),
            right.display(),
            step.boxes.len()
        );
        step.print(&k);
        println!(
            "  frames + rectify {:.1} ms, stereo {:.1} ms, network {:.1} ms; cycle {total:.1} ms",
            load_ms + t.rectify,
            t.stereo,
            t.network
        );
    }
    Ok(())
}

fn disparity(pair: &Pair, output: &Path, raw: Option<&Path>, json: bool) -> Result<()> {
    let k = camera(pair.intrinsics.as_deref())?;
    let (out, estimate) = pair_to_disparity(pair, &k)?;
    let size = (out.disparity.size.width, out.disparity.size.height);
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
                "size": [size.0, size.1],
                "max_disparity": pair.max_disparity,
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
            size.0,
            size.1,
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
