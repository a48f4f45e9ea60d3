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
    let t = Instant::now();
    let input = network_input(&map, &net.sidecar.model);
    let input_ms = ms(t);
    let t = Instant::now();
    let out = net.forward(&input)?;
    let forward_ms = ms(t);
    if net.sidecar.model.head == Head::Count {
        let count = out
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(i, _)| i);
        if json {
            println!(
                "{}",
                serde_json::json!({"map": map_path, "count": count, "logits": out,
                    "timings_ms": {"load": load_ms, "input": input_ms, "forward": forward_ms}})
            );
        } else {
            println!(
                "{}: {count} navigable regions ({forward_ms:.1} ms)",
                map_path.display()
            );
        }
        return Ok(());
    }
    let t = Instant::now();
    let step = decide(&out, &map, &net, map_path)?;
    let decode_ms = ms(t);
    let k = camera(intrinsics)?.scaled_to(step.frame);
    if let Some(o) = overlay {
        write_overlay(o, &map, &step)?;
    }
    if json {
        let mut j = step.json(&k);
        j["map"] = serde_json::json!(map_path);
        j["model"] = serde_json::json!(model);
        j["timings_ms"] = serde_json::json!({"load": load_ms, "input": input_ms, "forward": forward_ms, "decode": decode_ms});
        println!("{j}");
    } else {
        println!("{}: {} boxes", map_path.display(), step.boxes.len());
        step.print(&k);
        println!("  network {forward_ms:.1} ms (model load {load_ms:.1} ms)");
    }
    Ok(())
}

/// What the network's output means for the vehicle: boxes, the order check, the waypoint.
struct Decision {
    frame: deepfly_core::FrameSize,
    boxes: Vec<deepfly_core::NavBox>,
    order: Result<(), deepfly_core::target::OrderFailure>,
    waypoint: deepfly_core::waypoint::Waypoint,
}

fn decide(
    out: &[f32],
    map: &image::GrayImage,
    net: &net::Network,
    what: &Path,
) -> Result<Decision> {
    use deepfly_core::model::Head;
    if net.sidecar.model.head != Head::Boxes {
        anyhow::bail!("the model predicts counts, not boxes: no waypoint from it");
    }
    let frame = deepfly_core::FrameSize::new(map.width(), map.height());
    let decoded = deepfly_core::target::decode(out, frame, &net.sidecar.target)
        .with_context(|| format!("decoding the network's output for {}", what.display()))?;
    let boxes = decoded.boxes();
    Ok(Decision {
        frame,
        order: decoded.check_order(),
        waypoint: deepfly_core::waypoint::choose_waypoint(&boxes, frame),
        boxes,
    })
}

impl Decision {
    fn json(&self, k: &Intrinsics) -> serde_json::Value {
        use deepfly_core::waypoint::Waypoint;
        let wp = match self.waypoint {
            Waypoint::NoNavigableSpace => serde_json::Value::Null,
            Waypoint::Target { slot, pixel, .. } => {
                let b = k.bearing(pixel);
                serde_json::json!({
                    "slot": slot,
                    "pixel": [pixel.0, pixel.1],
                    "yaw_deg": b.yaw_rad.to_degrees(),
                    "pitch_deg": b.pitch_rad.to_degrees(),
                })
            }
        };
        serde_json::json!({
            "size": [self.frame.width, self.frame.height],
            "boxes": self.boxes.iter().map(|b| [b.x0, b.y0, b.x1, b.y1]).collect::<Vec<_>>(),
            "order_ok": self.order.is_ok(),
            "order_failure": self.order.err().map(|e| e.to_string()),
            "waypoint": wp,
        })
    }

    fn print(&self, k: &Intrinsics) {
        use deepfly_core::waypoint::Waypoint;
        for (i, b) in self.boxes.iter().enumerate() {
            println!(
                "  slot {i}: x {:.0}–{:.0}, y {:.0}–{:.0}",
                b.x0, b.x1, b.y0, b.y1
            );
        }
        if let Err(e) = self.order {
            println!("  network failure (§6.1): {e}; a vehicle would hover");
        }
        match self.waypoint {
            Waypoint::NoNavigableSpace => println!("  no navigable space: hover"),
            Waypoint::Target { slot, pixel, .. } => {
                let b = k.bearing(pixel);
                println!(
                    "  waypoint: slot {slot} centre ({:.1}, {:.1}), yaw {:+.1}°, pitch {:+.1}°",
                    pixel.0,
                    pixel.1,
                    b.yaw_rad.to_degrees(),
                    b.pitch_rad.to_degrees()
                );
            }
        }
    }
}

/// The calibration file's intrinsics, or the Bebop 1's.
fn camera(path: Option<&Path>) -> Result<Intrinsics> {
    Ok(match path {
        Some(p) => Intrinsics::load_camera_info(p)?,
        None => Intrinsics::BEBOP1,
    })
}

fn write_overlay(out: &Path, map: &image::GrayImage, d: &Decision) -> Result<()> {
    let img = deepfly_core::draw::overlay(map, &d.boxes, d.frame, 1.0);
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
    let (left, right) = (&pair.left, &pair.right);
    use deepfly_core::model::network_input;
    use std::time::Instant;
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let mut net =
        net::Network::load(model).with_context(|| format!("loading {}", model.display()))?;
    let camera = camera(pair.intrinsics.as_deref())?;
    let t = Instant::now();
    let (stereo, estimate) = pair_to_disparity(pair, &camera)?;
    let pair_ms = ms(t);
    let t = Instant::now();
    let map = stereo.grey(&NormaliseConfig::default());
    let normalise_ms = ms(t);
    let t = Instant::now();
    let input = network_input(&map, &net.sidecar.model);
    let out = net.forward(&input)?;
    let network_ms = ms(t);
    let t = Instant::now();
    let step = decide(&out, &map, &net, left)?;
    let decode_ms = ms(t);
    let k = camera.scaled_to(step.frame);
    if let Some(o) = overlay {
        write_overlay(o, &map, &step)?;
    }
    let stereo_ms = stereo.timings.total_ms;
    let total = pair_ms + normalise_ms + network_ms + decode_ms;
    if json {
        let mut j = step.json(&k);
        j["motion"] = serde_json::json!(estimate);
        j["timings_ms"] = serde_json::json!({
            "load_rectify": pair_ms - stereo_ms,
            "stereo": stereo_ms,
            "normalise": normalise_ms,
            "network": network_ms,
            "decode": decode_ms,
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
            "  frames + rectify {:.1} ms, stereo {stereo_ms:.1} ms, network {network_ms:.1} ms; cycle {total:.1} ms",
            pair_ms - stereo_ms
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
