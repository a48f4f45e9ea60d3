//! `dftrain data ...`.

use crate::cli::DataCommand;
use anyhow::{Context, Result, bail};
use deepfly_core::atomic::write_atomic;
use deepfly_core::augment::Augmentation;
use deepfly_core::config::DataConfig;
use deepfly_core::convert::{self, LabelFormat};
use deepfly_core::dataset::{
    CheckLevel, Dataset, DatasetWriter, Label, Manifest, Provenance, Severity,
};
use deepfly_core::disparity::percentile;
use deepfly_core::progress::Progress;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

pub fn run(cmd: DataCommand) -> Result<ExitCode> {
    match cmd {
        DataCommand::Check { dataset, quick } => check(&dataset, quick),
        DataCommand::Stats { dataset, json } => stats(&dataset, json).map(|_| ExitCode::SUCCESS),
        DataCommand::Preview {
            dataset,
            output,
            cols,
            scale,
            limit,
            split,
        } => preview(&dataset, &output, cols, scale, limit, split.as_deref())
            .map(|_| ExitCode::SUCCESS),
        DataCommand::Convert {
            dataset,
            to,
            output,
            from,
            input,
        } => match (to, output, from, input) {
            (Some(f), Some(o), None, None) => export(&dataset, f, &o),
            (None, None, Some(f), Some(i)) => import(&dataset, f, &i),
            (Some(_), None, ..) => bail!("--to needs --output DIR"),
            (None, _, Some(_), None) => bail!("--from needs --input PATH"),
            _ => bail!("give either --to FORMAT --output DIR or --from FORMAT --input PATH"),
        }
        .map(|_| ExitCode::SUCCESS),
        DataCommand::Augment {
            dataset,
            output,
            config,
            seed,
            copies,
        } => augment(&dataset, &output, &config, seed, copies).map(|_| ExitCode::SUCCESS),
        DataCommand::FromPairs {
            dir,
            output,
            intrinsics,
            max_disparity,
        } => from_pairs(&dir, &output, intrinsics.as_deref(), max_disparity),
        DataCommand::Synth {
            env,
            count,
            seed,
            output,
            config,
            intrinsics,
            truth,
            val_every,
            unlabelled,
            raw,
            max_disparity,
            force,
        } => crate::synth::synth(&crate::synth::SynthArgs {
            envs: Some(&env),
            count,
            seed,
            output: &output,
            config: config.as_deref(),
            intrinsics: intrinsics.as_deref(),
            truth,
            val_every,
            unlabelled,
            raw,
            max_disparity,
            force,
        })
        .map(|_| ExitCode::SUCCESS),
    }
}

fn open(dataset: &Path) -> Result<Dataset> {
    Dataset::open(dataset).with_context(|| format!("opening dataset {}", dataset.display()))
}

/// `data check`: every problem, then a summary line; exit code 1 on errors.
pub fn check(dataset: &Path, quick: bool) -> Result<ExitCode> {
    let level = if quick {
        CheckLevel::Headers
    } else {
        CheckLevel::Full
    };
    let n = Manifest::read(dataset).map_or(0, |m| m.sample_count()) as u64;
    let progress = Progress::new(n, "checking");
    let (_, report) = Dataset::check_with_progress(dataset, level, &|| progress.inc());
    progress.finish();
    for p in &report.problems {
        println!("{p}");
    }
    println!(
        "{}: {} samples, {} error(s), {} warning(s)",
        dataset.display(),
        report.samples,
        report.errors(),
        report.warnings()
    );
    Ok(
        if report
            .problems
            .iter()
            .any(|p| p.severity() == Severity::Error)
        {
            ExitCode::from(1)
        } else {
            ExitCode::SUCCESS
        },
    )
}

/// Five-number summary (nearest-rank percentiles).
#[derive(Debug, Serialize, PartialEq)]
pub struct Summary {
    pub min: f32,
    pub p25: f32,
    pub median: f32,
    pub p75: f32,
    pub max: f32,
}

fn summary(values: &[f32]) -> Option<Summary> {
    let mut v = values.to_vec();
    Some(Summary {
        min: percentile(&mut v, 0.0)?,
        p25: percentile(&mut v, 25.0)?,
        median: percentile(&mut v, 50.0)?,
        p75: percentile(&mut v, 75.0)?,
        max: percentile(&mut v, 100.0)?,
    })
}

/// What `data stats` reports.
#[derive(Debug, Serialize)]
pub struct Stats {
    pub name: String,
    pub map_size: String,
    pub samples: usize,
    pub splits: BTreeMap<String, usize>,
    pub states: BTreeMap<String, usize>,
    pub flagged: usize,
    /// Labelled/verified maps by number of boxes: [0, 1, 2, 3].
    pub box_count_histogram: [usize; 4],
    pub boxes: usize,
    pub box_width_px: Option<Summary>,
    pub box_height_px: Option<Summary>,
    /// Box area as a fraction of the map.
    pub box_area_frac: Option<Summary>,
    /// Boxes whose centre is in the left / middle / right third of the map.
    pub centre_thirds: [usize; 3],
}

pub fn compute_stats(ds: &Dataset) -> Stats {
    let size = ds.size();
    let mut splits = BTreeMap::new();
    let mut states: BTreeMap<String, usize> = ["unlabelled", "labelled", "verified"]
        .iter()
        .map(|s| (s.to_string(), 0))
        .collect();
    let mut hist = [0usize; 4];
    let (mut ws, mut hs, mut areas) = (vec![], vec![], vec![]);
    let mut thirds = [0usize; 3];
    let mut flagged = 0;
    for s in ds.samples() {
        *splits.entry(s.split.clone()).or_insert(0) += 1;
        *states
            .entry(s.label.state.as_str().to_string())
            .or_insert(0) += 1;
        flagged += s.label.flagged as usize;
        if !s.label.state.has_answer() {
            continue;
        }
        hist[s.label.boxes.len().min(3)] += 1;
        for b in &s.label.boxes {
            ws.push(b.width());
            hs.push(b.height());
            areas.push(b.area() / (size.w() * size.h()));
            let third = ((b.centre().0 / size.w()) * 3.0).floor().clamp(0.0, 2.0) as usize;
            thirds[third] += 1;
        }
    }
    Stats {
        name: ds.manifest.name.clone(),
        map_size: size.to_string(),
        samples: ds.samples().len(),
        splits,
        states,
        flagged,
        box_count_histogram: hist,
        boxes: ws.len(),
        box_width_px: summary(&ws),
        box_height_px: summary(&hs),
        box_area_frac: summary(&areas),
        centre_thirds: thirds,
    }
}

fn stats(dataset: &Path, json: bool) -> Result<()> {
    let ds = open(dataset)?;
    let s = compute_stats(&ds);
    if json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    println!(
        "dataset {} ({}), maps {}",
        s.name,
        dataset.display(),
        s.map_size
    );
    println!("samples {}  splits {}", s.samples, fmt_map(&s.splits));
    println!("states  {}  flagged {}", fmt_map(&s.states), s.flagged);
    let labelled: usize = s.box_count_histogram.iter().sum();
    println!("boxes per labelled map ({labelled} maps):");
    for (k, n) in s.box_count_histogram.iter().enumerate() {
        let bar = "#".repeat((40 * n).checked_div(labelled).unwrap_or(0));
        let what = if k == 0 { " (no navigable space)" } else { "" };
        println!("  {k}: {n:5} {bar}{what}");
    }
    println!(
        "boxes {}  centres in left/middle/right third {:?}",
        s.boxes, s.centre_thirds
    );
    for (name, v, unit) in [
        ("width", &s.box_width_px, "px"),
        ("height", &s.box_height_px, "px"),
        ("area", &s.box_area_frac, "of map"),
    ] {
        if let Some(v) = v {
            println!(
                "  {name:6} min {:.3}  p25 {:.3}  median {:.3}  p75 {:.3}  max {:.3} {unit}",
                v.min, v.p25, v.median, v.p75, v.max
            );
        }
    }
    Ok(())
}

fn fmt_map(m: &BTreeMap<String, usize>) -> String {
    m.iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn preview(
    dataset: &Path,
    output: &Path,
    cols: u32,
    scale: f32,
    limit: usize,
    split: Option<&str>,
) -> Result<()> {
    if !(scale.is_finite() && scale > 0.0 && scale <= 4.0) {
        bail!("--scale must be in (0, 4], got {scale}");
    }
    let ds = open(dataset)?;
    let chosen: Vec<_> = ds
        .samples()
        .iter()
        .filter(|s| split.is_none_or(|sp| s.split == sp))
        .take(limit)
        .collect();
    if chosen.is_empty() {
        bail!(
            "{}: no samples to preview{}",
            dataset.display(),
            split
                .map(|s| format!(" in split `{s}`"))
                .unwrap_or_default()
        );
    }
    let items: Vec<(String, image::GrayImage, Label)> = chosen
        .par_iter()
        .map(|s| Ok((s.id.clone(), ds.load_map(&s.id)?, s.label.clone())))
        .collect::<Result<_, deepfly_core::dataset::DatasetError>>()?;
    let sheet = deepfly_core::draw::contact_sheet(&items, ds.size(), cols, scale);
    write_png_rgb(output, &sheet)?;
    println!(
        "wrote {} ({} maps, {}x{})",
        output.display(),
        items.len(),
        sheet.width(),
        sheet.height()
    );
    Ok(())
}

/// Writes an RGB PNG atomically, creating the folder.
pub fn write_png_rgb(path: &Path, img: &image::RgbImage) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)?;
    write_atomic(path, &buf).with_context(|| format!("writing {}", path.display()))
}

fn export(dataset: &Path, format: LabelFormat, out: &Path) -> Result<()> {
    let ds = open(dataset)?;
    let s = convert::export(&ds, format, out)
        .with_context(|| format!("exporting {format} to {}", out.display()))?;
    println!("{}", s.message(format, out));
    Ok(())
}

fn import(dataset: &Path, format: LabelFormat, input: &Path) -> Result<()> {
    let mut ds = open(dataset)?;
    let s = convert::import(&mut ds, format, input)
        .with_context(|| format!("importing {format} labels from {}", input.display()))?;
    println!("{}", s.message(format, dataset));
    Ok(())
}

fn augment(dataset: &Path, output: &Path, config: &Path, seed: u64, copies: u64) -> Result<()> {
    let cfg = DataConfig::load(config)?;
    let ds = open(dataset)?;
    let labelled: Vec<_> = ds
        .samples()
        .iter()
        .filter(|s| s.label.state.has_answer())
        .collect();
    if labelled.is_empty() {
        bail!("{}: no labelled maps to augment", dataset.display());
    }
    let mut w = DatasetWriter::create(
        output,
        &format!("{}-augmented", ds.manifest.name),
        ds.size(),
        false,
        Provenance {
            source: format!("augment:{}", ds.manifest.name),
            command: Some(format!(
                "dftrain data augment {} -o {} --config {} --seed {seed} --copies {copies}",
                dataset.display(),
                output.display(),
                config.display()
            )),
            description: Some(
                "mirrored / Gaussian-smoothed copies (paper §4.3), for inspection".into(),
            ),
        },
    )?;
    let progress = Progress::new(labelled.len() as u64 * copies, "augmenting");
    for (index, s) in labelled.iter().enumerate() {
        let map = ds.load_map(&s.id)?;
        for copy in 0..copies {
            let a = Augmentation::draw(&cfg.augment, seed, copy, index as u64);
            let (m, boxes) = a.apply(&map, &s.label.boxes);
            let what = match (a.mirror, a.sigma) {
                (false, None) => "unchanged".to_string(),
                (true, None) => "mirrored".to_string(),
                (false, Some(sg)) => format!("smoothed sigma {sg:.2}"),
                (true, Some(sg)) => format!("mirrored, smoothed sigma {sg:.2}"),
            };
            let label = Label {
                state: s.label.state,
                boxes,
                note: format!("{}: {what}", s.id),
                ..Label::default()
            };
            w.add(&format!("{}_a{copy}", s.id), &s.split, &m, None, &label)?;
            progress.inc();
        }
    }
    progress.finish();
    let out = w.finish()?;
    println!(
        "wrote {} augmented maps to {}",
        out.samples().len(),
        output.display()
    );
    Ok(())
}

/// One pair folder: its frames and whether they are already rectified.
fn pair_files(dir: &Path) -> Option<(PathBuf, PathBuf, bool)> {
    let find = |stem: &str| {
        ["png", "jpg", "jpeg", "pgm", "ppm"]
            .iter()
            .map(|e| dir.join(format!("{stem}.{e}")))
            .find(|p| p.exists())
    };
    match (find("a"), find("b"), find("left"), find("right")) {
        (Some(a), Some(b), _, _) => Some((a, b, false)),
        (_, _, Some(l), Some(r)) => Some((l, r, true)),
        _ => None,
    }
}

/// `data from-pairs`: captured pairs → an unlabelled dataset of normalised maps with raw
/// disparity beside them. Exit code 1 when any pair was rejected.
pub fn from_pairs(
    dir: &Path,
    output: &Path,
    intrinsics: Option<&Path>,
    max_disparity: usize,
) -> Result<ExitCode> {
    use deepfly_core::disparity::NormaliseConfig;
    use deepfly_core::waypoint::Intrinsics;
    use deepfly_stereo::{SgmConfig, match_rectified, rectify::RectifyConfig, translation_pair};
    let k = match intrinsics {
        Some(p) => Intrinsics::load_camera_info(p)?,
        None => Intrinsics::BEBOP1,
    };
    let mut folders: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    folders.sort();
    let pairs: Vec<(String, PathBuf, PathBuf, bool)> = folders
        .iter()
        .filter_map(|f| {
            let (a, b, rect) = pair_files(f)?;
            Some((f.file_name()?.to_string_lossy().into_owned(), a, b, rect))
        })
        .collect();
    if pairs.is_empty() {
        bail!(
            "{}: no pair folders (each needs a.* and b.*, or left.* and right.*)",
            dir.display()
        );
    }
    let sgm = SgmConfig {
        max_disparity,
        ..SgmConfig::default()
    };
    let progress = Progress::new(pairs.len() as u64, "pairs");
    let mut writer: Option<DatasetWriter> = None;
    let mut rejected = Vec::new();
    let mut used: std::collections::HashSet<String> = std::collections::HashSet::new();
    for (name, a, b, rect) in &pairs {
        progress.inc();
        let result = (|| -> Result<(image::GrayImage, deepfly_core::disparity::DisparityMap)> {
            let (fa, fb) = (
                deepfly_stereo::eval::load_grey(a)?,
                deepfly_stereo::eval::load_grey(b)?,
            );
            let out = if *rect {
                match_rectified(&fa, &fb, &sgm)?
            } else {
                translation_pair(&fa, &fb, &k, &RectifyConfig::default(), &sgm)?.stereo
            };
            Ok((out.grey(&NormaliseConfig::default()), out.disparity))
        })();
        let (map, disp) = match result {
            Ok(v) => v,
            Err(e) => {
                rejected.push(format!("{name}: {e:#}"));
                continue;
            }
        };
        let size = disp.size;
        if writer.is_none() {
            writer = Some(DatasetWriter::create(
                output,
                &output
                    .file_name()
                    .map_or("pairs".into(), |n| n.to_string_lossy().into_owned()),
                size,
                true,
                Provenance {
                    source: format!("pairs:{}", dir.display()),
                    command: Some(format!(
                        "dftrain data from-pairs {} -o {} --max-disparity {max_disparity}",
                        dir.display(),
                        output.display()
                    )),
                    description: Some("normalised disparity of captured pairs, unlabelled".into()),
                },
            )?);
        }
        let w = writer.as_mut().expect("created above");
        // Folder names become ids; anything unsafe is replaced.
        let mut id: String = name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || "._-".contains(c) {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        if !deepfly_core::dataset::valid_id(&id) || used.contains(&id) {
            id = format!("pair{:06}", used.len());
        }
        match w.add(&id, "train", &map, Some(&disp), &Label::default()) {
            Ok(()) => {
                used.insert(id);
            }
            Err(e) => rejected.push(format!("{name}: {e}")),
        }
    }
    progress.finish();
    for r in &rejected {
        println!("rejected {r}");
    }
    let Some(w) = writer else {
        bail!(
            "{}: every pair was rejected; no dataset written",
            dir.display()
        );
    };
    let ds = w.finish()?;
    println!(
        "wrote {} maps to {} ({} rejected)",
        ds.samples().len(),
        output.display(),
        rejected.len()
    );
    Ok(if rejected.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
