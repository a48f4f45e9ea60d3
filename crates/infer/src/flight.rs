//! `dfinfer fly`: sources and links from the command line, one flight per environment ×
//! lighting × seed × planner, and the summary over all of them.

use crate::fly::{FlyConfig, FrameSource, Observer, Oracle, VehicleLink, fly};
use crate::mav::{MavlinkConfig, MavlinkLink};
use crate::pipeline::{Pipeline, Planner};
use crate::report::{FlightLog, FlightSummary, markdown, trajectory_png};
use crate::simfly::{Sim, SimHandle};
use crate::sources::{FilesSource, PrintLink};
use anyhow::{Context, Result, bail};
use deepfly_core::atomic::write_atomic;
use deepfly_sim::manoeuvre::ManoeuvreConfig;
use deepfly_sim::{Env, Lighting};
use deepfly_stereo::SgmConfig;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct FlyArgs {
    /// Where frames come from: `sim:ENV[,ENV...][:SEED]` (the simulator, which then also
    /// plays the vehicle), `rtp:HOST:PORT` (a live RTP/H.264 stream, as the Bebop sends to
    /// port 55004), `mjpeg:http://HOST/PATH` (an MJPEG camera), `folder:DIR` (a folder a
    /// camera writes frames named by their Unix time into), `replay:DIR` (a folder written by
    /// --record) or `files:A.png,B.png,...` (frames in order, two per cycle).
    #[arg(long)]
    pub source: String,
    /// Where commands go: `sim` (the simulated vehicle; the default with a sim source),
    /// `stdout` (JSON lines; the default otherwise) or `mavlink:ADDRESS` (a PX4 or ArduPilot
    /// vehicle: `mavlink:udpout:127.0.0.1:14540`, `mavlink:udpin:0.0.0.0:14550`,
    /// `mavlink:tcpout:HOST:5760`, `mavlink:serial:/dev/ttyUSB0:921600`; [mavlink] in --config).
    #[arg(long)]
    pub link: Option<String>,
    /// Who picks the waypoint; several (comma-separated) fly the same seeds each.
    #[arg(long, value_delimiter = ',', default_value = "network")]
    pub planner: Vec<Planner>,
    /// Exported model (`dftrain export`), its .json sidecar beside it.
    #[arg(long, default_value = "models/demo.safetensors")]
    pub model: PathBuf,
    /// Loop, manoeuvre, MAVLink and matching settings (TOML: [fly], [manoeuvre], [mavlink],
    /// [stereo]); see configs/fly.toml.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Legs per flight (overrides fly.legs).
    #[arg(long)]
    pub legs: Option<usize>,
    /// Simulator: flights per environment and lighting (seeds SEED, SEED+1, ...).
    #[arg(long, default_value_t = 1)]
    pub flights: u64,
    /// Simulator: the first world's seed (overrides the one in --source sim:ENV:SEED).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Simulator lighting, comma-separated: normal, dark, overexposed, backlit.
    #[arg(long, value_delimiter = ',', default_value = "normal")]
    pub lighting: Vec<String>,
    /// Camera calibration (ROS camera_info YAML); default: the Bebop 1's.
    #[arg(long)]
    pub intrinsics: Option<PathBuf>,
    /// Output folder: a folder per flight and summary.{json,md}.
    #[arg(short, long, default_value = "out/fly")]
    pub out: PathBuf,
    /// Also keep every cycle's frames, map and overlay here (replay with --source replay:DIR,
    /// label with dfannotate); a sub-folder per flight.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// A `--config` file.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlyFile {
    pub fly: FlyConfig,
    /// The simulated vehicle's sideways move (deepfly-sim's manoeuvre model).
    pub manoeuvre: ManoeuvreConfig,
    /// The MAVLink link (`--link mavlink:...`).
    pub mavlink: MavlinkConfig,
    /// Dense matching in every cycle (deepfly-stereo).
    pub stereo: SgmConfig,
}

enum Source {
    Sim { envs: Vec<Env>, seed: u64 },
    Replay(PathBuf),
    Files(Vec<PathBuf>),
    Rtp(String),
    Mjpeg(String),
    Folder(PathBuf),
}

/// `sim:ENV[,ENV...][:SEED]` (seed 1 when not given): the environments and the seed; `None`
/// when `s` is not a simulator source.
pub fn parse_sim(s: &str) -> Option<Result<(Vec<Env>, u64)>> {
    let rest = s.strip_prefix("sim:")?;
    let parse = || -> Result<(Vec<Env>, u64)> {
        let (envs, seed) = match rest.rsplit_once(':') {
            Some((e, seed)) => (
                e,
                seed.parse::<u64>()
                    .with_context(|| format!("--source {s}: seed {seed:?} is not a number"))?,
            ),
            None => (rest, 1),
        };
        Ok((
            Env::parse_list(envs).with_context(|| format!("--source {s}"))?,
            seed,
        ))
    };
    Some(parse())
}

fn parse_source(s: &str) -> Result<Source> {
    if let Some(sim) = parse_sim(s) {
        let (envs, seed) = sim?;
        return Ok(Source::Sim { envs, seed });
    }
    if let Some(a) = s.strip_prefix("rtp:") {
        if a.parse::<std::net::SocketAddr>().is_err() {
            bail!("--source {s}: expected rtp:HOST:PORT, for example rtp:0.0.0.0:55004");
        }
        return Ok(Source::Rtp(a.to_string()));
    }
    if let Some(u) = s.strip_prefix("mjpeg:") {
        return Ok(Source::Mjpeg(u.to_string()));
    }
    if let Some(d) = s.strip_prefix("folder:") {
        return Ok(Source::Folder(PathBuf::from(d)));
    }
    if let Some(d) = s.strip_prefix("replay:") {
        return Ok(Source::Replay(PathBuf::from(d)));
    }
    if let Some(f) = s.strip_prefix("files:") {
        let v: Vec<PathBuf> = f
            .split(',')
            .filter(|p| !p.is_empty())
            .map(PathBuf::from)
            .collect();
        if v.len() < 2 {
            bail!("--source {s}: give at least two frames (files:A.png,B.png)");
        }
        return Ok(Source::Files(v));
    }
    bail!(
        "--source {s}: expected sim:ENV[:SEED], rtp:HOST:PORT, mjpeg:http://..., folder:DIR, \
         replay:DIR or files:A.png,B.png"
    )
}

pub fn run(a: &FlyArgs) -> Result<ExitCode> {
    let file: FlyFile = match &a.config {
        Some(p) => deepfly_core::config::load_toml(p)?,
        None => FlyFile::default(),
    };
    let mut cfg = file.fly;
    if let Some(l) = a.legs {
        cfg.legs = l;
    }
    cfg.validate().map_err(anyhow::Error::msg)?;
    file.manoeuvre.validate().map_err(anyhow::Error::msg)?;
    // A bad [stereo] setting is an error before the first flight, not in it.
    deepfly_stereo::Matcher::new(file.stereo).context("[stereo] of --config")?;
    let source = parse_source(&a.source)?;
    let is_sim = matches!(source, Source::Sim { .. });
    let link = a
        .link
        .as_deref()
        .unwrap_or(if is_sim { "sim" } else { "stdout" });
    let mavlink = link.strip_prefix("mavlink:");
    match link {
        "sim" if !is_sim => bail!("--link sim needs --source sim:ENV"),
        "sim" | "stdout" => {}
        _ if mavlink.is_some() && is_sim => bail!(
            "--link {link}: the simulator's frames are not that vehicle's camera; fly a real \
             vehicle with a real source (files:, replay:)"
        ),
        _ if mavlink.is_some() => file.mavlink.validate().map_err(anyhow::Error::msg)?,
        other => bail!("--link {other}: expected sim, stdout or mavlink:ADDRESS"),
    }
    let lightings = a
        .lighting
        .iter()
        .map(|l| {
            l.parse::<Lighting>()
                .with_context(|| format!("--lighting {l}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let camera = crate::camera(a.intrinsics.as_deref())?;
    let needs_net = a.planner.contains(&Planner::Network);
    // Loaded once; each flight gets a pipeline of its own (fresh planner state).
    let load_net = || -> Result<Option<crate::net::Network>> {
        Ok(if needs_net {
            Some(
                crate::net::Network::load(&a.model)
                    .with_context(|| format!("loading {}", a.model.display()))?,
            )
        } else {
            None
        })
    };
    load_net()?;
    let _ =
        ctrlc::set_handler(|| crate::fly::STOP.store(true, std::sync::atomic::Ordering::SeqCst));
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let total = match &source {
        Source::Sim { envs, .. } => envs.len() * lightings.len() * a.flights as usize,
        _ => 1,
    } * a.planner.len();
    let progress = std::sync::Arc::new(deepfly_core::progress::Progress::new(
        total as u64,
        "flights",
    ));
    let mut flights = Vec::new();
    let mut run_one = |name: String,
                       planner: Planner,
                       src: &mut dyn FrameSource,
                       link: &mut dyn VehicleLink,
                       oracle: Option<&mut dyn Oracle>,
                       sim: Option<&SimHandle>|
     -> Result<()> {
        let net = if planner == Planner::Network {
            load_net()?
        } else {
            None
        };
        let mut p = Pipeline::new(net, planner, camera, file.stereo)?;
        let dir = a.out.join(&name);
        let record = a.record.as_ref().map(|r| r.join(&name));
        let mut log = FlightLog::create(
            &dir,
            record.as_deref(),
            &format!("[{name}] "),
            camera,
            progress.clone(),
        )?;
        progress.set_message(&name);
        log.event(&format!(
            "flying: source {}, link {}, planner {}",
            src.describe(),
            link.describe(),
            planner.name()
        ));
        let end = fly(&cfg, &mut p, src, link, oracle, &mut log);
        let s = sim.map(|h| h.0.borrow());
        let summary = FlightSummary::new(
            src.describe(),
            planner.name(),
            &end,
            &log.records,
            s.as_deref(),
        );
        if let Some(s) = &s {
            let title = format!(
                "{name}: {} legs, {:.1} m{}",
                end.legs,
                s.distance_m,
                if end.collided { ", collision" } else { "" }
            );
            trajectory_png(s, &title, &dir.join("trajectory.png"))?;
        }
        let j = serde_json::to_vec_pretty(
            &serde_json::json!({"summary": summary, "end": end, "events": log.events}),
        )
        .expect("summaries serialise");
        let p = dir.join("summary.json");
        write_atomic(&p, &j).with_context(|| format!("writing {}", p.display()))?;
        progress.line(&format!(
            "[{name}] {} legs, {} cycles, {}; {} of {} decisions right",
            end.legs, end.cycles, end.reason, summary.successes, summary.decisions
        ));
        progress.inc();
        flights.push(summary);
        Ok(())
    };
    match &source {
        Source::Sim { envs, seed } => {
            let seed = a.seed.unwrap_or(*seed);
            for env in envs {
                for &lighting in &lightings {
                    for i in 0..a.flights {
                        for &planner in &a.planner {
                            // After Ctrl-C: no more flights (the summary keeps the ones flown).
                            if crate::fly::STOP.load(std::sync::atomic::Ordering::SeqCst) {
                                break;
                            }
                            let s = seed + i;
                            let mut sim = Sim::new(*env, s, lighting, camera);
                            sim.manoeuvre = file.manoeuvre;
                            let h = SimHandle::new(sim);
                            let (mut src, mut veh, mut judge) = (h.clone(), h.clone(), h.clone());
                            let name = if a.planner.len() > 1 {
                                format!("{env}-{lighting}-{s}-{}", planner.name())
                            } else {
                                format!("{env}-{lighting}-{s}")
                            };
                            let mut print = PrintLink::stdout();
                            let link: &mut dyn VehicleLink =
                                if link == "sim" { &mut veh } else { &mut print };
                            run_one(name, planner, &mut src, link, Some(&mut judge), Some(&h))?;
                        }
                    }
                }
            }
        }
        Source::Replay(_)
        | Source::Files(_)
        | Source::Rtp(_)
        | Source::Mjpeg(_)
        | Source::Folder(_) => {
            for &planner in &a.planner {
                if crate::fly::STOP.load(std::sync::atomic::Ordering::SeqCst) {
                    break;
                }
                let (kind, mut src): (&str, Box<dyn FrameSource>) = match &source {
                    Source::Replay(dir) => ("replay", Box::new(FilesSource::recording(dir)?)),
                    Source::Files(paths) => ("files", Box::new(FilesSource::new(paths.clone()))),
                    Source::Rtp(addr) => (
                        "rtp",
                        Box::new(
                            crate::rtp::RtpSource::bind(addr)
                                .with_context(|| format!("--source {}", a.source))?,
                        ),
                    ),
                    Source::Mjpeg(url) => (
                        "mjpeg",
                        Box::new(
                            crate::feeds::MjpegSource::open(url)
                                .with_context(|| format!("--source {}", a.source))?,
                        ),
                    ),
                    Source::Folder(dir) => (
                        "folder",
                        Box::new(
                            crate::feeds::FolderSource::new(dir)
                                .with_context(|| format!("--source {}", a.source))?,
                        ),
                    ),
                    Source::Sim { .. } => unreachable!("matched above"),
                };
                let name = format!("{kind}-{}", planner.name());
                match mavlink {
                    Some(addr) => {
                        let mut link = MavlinkLink::connect(addr, file.mavlink)
                            .with_context(|| format!("--link {link}"))?;
                        run_one(name, planner, src.as_mut(), &mut link, None, None)?;
                    }
                    None => {
                        let mut link = PrintLink::stdout();
                        run_one(name, planner, src.as_mut(), &mut link, None, None)?;
                    }
                }
            }
        }
    }
    let j = serde_json::to_vec_pretty(&flights).expect("summaries serialise");
    let p = a.out.join("summary.json");
    write_atomic(&p, &j).with_context(|| format!("writing {}", p.display()))?;
    let p = a.out.join("summary.md");
    write_atomic(&p, markdown(&flights).as_bytes())
        .with_context(|| format!("writing {}", p.display()))?;
    progress.finish();
    eprintln!("summary: {}", p.display());
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// configs/fly.toml documents every key with its default.
    #[test]
    fn the_shipped_config_is_the_default() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/fly.toml");
        let f: FlyFile = deepfly_core::config::load_toml(&p).unwrap();
        assert_eq!(f, FlyFile::default());
    }

    #[test]
    fn sources_parse() {
        match parse_source("sim:forest,road:7").unwrap() {
            Source::Sim { envs, seed } => {
                assert_eq!(envs, vec![Env::Forest, Env::Road]);
                assert_eq!(seed, 7);
            }
            _ => panic!(),
        }
        assert!(matches!(
            parse_source("sim:hall").unwrap(),
            Source::Sim { seed: 1, .. }
        ));
        assert!(matches!(
            parse_source("replay:r").unwrap(),
            Source::Replay(_)
        ));
        let e = parse_source("files:a.png").err().unwrap().to_string();
        assert!(e.contains("at least two frames"), "{e}");
        let e = parse_source("sim:forest:x").err().unwrap().to_string();
        assert!(e.contains("\"x\" is not a number"), "{e}");
        let e = parse_source("camera:0").err().unwrap().to_string();
        assert!(e.contains("expected sim:ENV"), "{e}");
    }
}
