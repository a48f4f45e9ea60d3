//! The command line of dftrain.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// deepfly training tool: datasets now, the network soon.
#[derive(Debug, Parser)]
#[command(name = "dftrain", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Make, check, summarise, preview, convert and augment datasets.
    #[command(subcommand)]
    Data(DataCommand),
    /// Train a network (paper §4.3): `dftrain fit configs/resnet51.toml --run runs/NAME`;
    /// Ctrl-C writes a checkpoint, `--resume RUN` continues from the last one.
    Fit {
        /// Training config (TOML, see configs/); not given with --resume.
        #[arg(required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Run folder (default: runs/ and the config's name).
        #[arg(long, conflicts_with = "resume")]
        run: Option<PathBuf>,
        /// Continue the run in this folder from its last checkpoint.
        #[arg(long, conflicts_with = "config")]
        resume: Option<PathBuf>,
        /// Stop once this many iterations are done (the schedule still follows the config).
        #[arg(long)]
        iterations: Option<u64>,
    },
    /// Score a run's network on labelled maps: loss (with the predict-the-mean baseline),
    /// count accuracy, slot IoU, order failures, waypoint success; optionally a gallery PNG.
    Eval {
        /// Run folder.
        run: PathBuf,
        /// Dataset (default: the run's).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Only this split (default: all labelled maps).
        #[arg(long)]
        split: Option<String>,
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: crate::export::Which,
        /// Write predicted boxes over the maps here.
        #[arg(long)]
        gallery: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write a run's network as safetensors plus a JSON sidecar (`-o model.safetensors`
    /// writes model.json beside it): what dfinfer's lean runtime loads.
    Export {
        run: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: crate::export::Which,
    },
    /// Redraw a run's curves.png (loss, learning rate, validation metrics) from its
    /// metrics.csv; `fit` redraws it at every checkpoint.
    Plot { run: PathBuf },
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// List every problem of a dataset; exit code 1 if there is an error.
    Check {
        /// Dataset folder (with manifest.json).
        dataset: PathBuf,
        /// Read only image headers instead of decoding every image.
        #[arg(long)]
        quick: bool,
    },
    /// Counts, label states, box-count histogram and box sizes.
    Stats {
        dataset: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Contact sheet PNG of maps with their boxes, slot numbers and waypoints.
    Preview {
        dataset: PathBuf,
        /// Output PNG.
        #[arg(short, long)]
        output: PathBuf,
        /// Tiles per row.
        #[arg(long, default_value_t = 6)]
        cols: u32,
        /// Tile scale relative to the map.
        #[arg(long, default_value_t = 0.375)]
        scale: f32,
        /// At most this many maps (in manifest order).
        #[arg(long, default_value_t = 60)]
        limit: usize,
        /// Only this split.
        #[arg(long)]
        split: Option<String>,
    },
    /// Export labels to COCO / YOLO / VOC, or import them from there into the dataset.
    Convert {
        dataset: PathBuf,
        /// Export to this format (coco, yolo, voc) into --output.
        #[arg(long, conflicts_with = "from", required_unless_present = "from")]
        to: Option<deepfly_core::convert::LabelFormat>,
        /// Output folder of an export.
        #[arg(short, long, requires = "to")]
        output: Option<PathBuf>,
        /// Import from this format (coco, yolo, voc), reading --input.
        #[arg(long)]
        from: Option<deepfly_core::convert::LabelFormat>,
        /// COCO JSON file, YOLO folder or VOC folder to import.
        #[arg(short, long, requires = "from")]
        input: Option<PathBuf>,
    },
    /// Write augmented copies (mirrored / smoothed, §4.3) as a new dataset, for inspection.
    Augment {
        dataset: PathBuf,
        /// New dataset folder.
        #[arg(short, long)]
        output: PathBuf,
        /// Data config with the [augment] table.
        #[arg(long, default_value = "configs/data.toml")]
        config: PathBuf,
        /// Seed of the draws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Augmented copies per labelled map.
        #[arg(long, default_value_t = 1)]
        copies: u64,
    },
    /// Turn a folder of captured pairs into an unlabelled dataset: each subfolder holds the
    /// two frames of one manoeuvre (`a.*` and `b.*`, rectified here) or a rectified stereo
    /// pair (`left.*` and `right.*`). Pairs that fail are listed and skipped.
    FromPairs {
        /// Folder of pair folders.
        dir: PathBuf,
        /// New dataset folder.
        #[arg(short, long)]
        output: PathBuf,
        /// Camera calibration (ROS camera_info YAML); default: the Bebop 1's.
        #[arg(long)]
        intrinsics: Option<PathBuf>,
        /// Disparities searched.
        #[arg(long, default_value_t = 64)]
        max_disparity: usize,
    },
    /// Generate a synthetic dataset: deepfly-sim renders manoeuvres in procedural worlds,
    /// deepfly-stereo turns each pair into a map (or --truth: the true disparity), and the
    /// automatic labeller boxes the navigable space. Resumable: run the same command again
    /// after an interruption. (datasets/sample is `make sample`.)
    Synth {
        /// Environments, comma-separated: forest, road, open, corridor, hall, stairs, fence, or all.
        #[arg(long, default_value = "all")]
        env: String,
        /// Samples to make.
        #[arg(long)]
        count: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output dataset folder.
        #[arg(short, long, visible_alias = "out")]
        output: PathBuf,
        /// Simulation settings (TOML: [sim], [normalise]); see configs/synth.toml.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Camera calibration (ROS camera_info YAML); default: the Bebop 1's.
        #[arg(long)]
        intrinsics: Option<PathBuf>,
        /// Maps from the true disparity instead of stereo.
        #[arg(long)]
        truth: bool,
        /// Every n-th sample goes to the "val" split (0: none).
        #[arg(long, default_value_t = 10)]
        val_every: u64,
        /// Leave the last n samples unlabelled (work for people).
        #[arg(long, default_value_t = 0)]
        unlabelled: u64,
        /// Also store float disparity (16-bit PNG) per sample.
        #[arg(long)]
        raw: bool,
        /// Disparities searched by stereo.
        #[arg(long, default_value_t = 64)]
        max_disparity: usize,
        /// Replace an existing dataset at --output.
        #[arg(long)]
        force: bool,
    },
}

/// Parses the command line and runs it.
pub fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Data(d) => crate::data::run(d),
        Command::Fit {
            config,
            run,
            resume,
            iterations,
        } => {
            let folder = match (&resume, &run, &config) {
                (Some(r), _, _) => r.clone(),
                (None, Some(r), _) => r.clone(),
                (None, None, Some(c)) => PathBuf::from("runs").join(
                    c.file_stem()
                        .map_or("run".into(), |s| s.to_string_lossy().into_owned()),
                ),
                (None, None, None) => unreachable!("clap requires a config or --resume"),
            };
            let r = crate::fit::fit(&crate::fit::FitArgs {
                config: config.as_deref(),
                run: &folder,
                resume: resume.is_some(),
                stop_at: iterations,
            })?;
            println!(
                "{}: {} iterations, loss {} → {}{}",
                folder.display(),
                r.iterations,
                r.first_loss.map_or("-".into(), |v| format!("{v:.4}")),
                r.last_loss.map_or("-".into(), |v| format!("{v:.4}")),
                r.val.map_or(String::new(), |v| format!(
                    "; validation loss {:.4}, count accuracy {:.3}, waypoint success {:.3}",
                    v.loss, v.count_accuracy, v.waypoint_success
                ))
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval {
            run,
            data,
            split,
            checkpoint,
            gallery,
            json,
        } => {
            let r = crate::export::eval(
                &run,
                data.as_deref(),
                split.as_deref(),
                checkpoint,
                gallery.as_deref(),
            )?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                let m = &r.model;
                println!(
                    "{} ({}) on {} maps of {}",
                    r.run, r.checkpoint, m.maps, r.dataset
                );
                let f = |v: Option<f64>| v.map_or("-".into(), |b| format!("{b:.4}"));
                println!(
                    "loss {:.4} (predict-the-mean baseline {}, best constant for these maps {}; \
                     on the mirrored maps {:.4})",
                    m.loss,
                    f(r.mean_baseline_loss),
                    f(r.best_constant_loss),
                    m.mirror_loss
                );
                println!(
                    "count accuracy {:.3}  slot IoU {:.3}  order failures {:.3}  waypoint success {:.3}  mirror IoU {:.3} (unmirrored {:.3})",
                    m.count_accuracy,
                    m.slot_iou,
                    m.order_failure_rate,
                    m.waypoint_success,
                    m.mirror_iou,
                    m.mirror_iou_unmirrored
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Plot { run } => {
            let out = crate::plot::plot_run(&run)?;
            println!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Export {
            run,
            output,
            checkpoint,
        } => {
            let s = crate::export::export(&run, &output, checkpoint)?;
            println!(
                "wrote {} ({} tensors, {} parameters) and {}",
                output.display(),
                s.tensors.len(),
                s.parameters,
                output.with_extension("json").display()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
