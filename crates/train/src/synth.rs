//! `dftrain data synth`: a synthetic dataset from deepfly-sim's worlds.
//!
//! Per sample (all decided by the dataset seed and the sample's index, so any sample can be
//! remade alone): a world of the sample's environment, a pose in it, the sideways manoeuvre,
//! both frames rendered; then either deepfly-stereo on the unrectified pair (what the network
//! sees in flight; the default) or the true disparity (`--truth`); the 0–255 map by
//! deepfly-core's normalisation; boxes by deepfly-sim's automatic labeller on the true depth
//! (in the rectified view when stereo made the map), nearer than `label.near_m` being an
//! obstacle; and `meta/ID.json` with environment, lighting, world seed, poses and the true
//! motion. A pair the rectifier rejects (a failed translation, paper Table 1 case 1) is
//! drawn again (attempt 1, 2, ...), and the rejections are recorded in the metadata.
//!
//! Resumable: the resolved settings go to `OUT/synth.json` first, each sample's metadata is
//! written last, and a re-run with the same settings skips every sample that has it. The
//! manifest is written when all are done.

use anyhow::{Context, Result, bail};
use deepfly_core::FrameSize;
use deepfly_core::dataset::{DatasetWriter, Label, LabelState, Provenance};
use deepfly_core::disparity::{NormaliseConfig, normalise};
use deepfly_core::progress::Progress;
use deepfly_sim::synth::{SynthConfig, rectified_depth, scene};
use deepfly_sim::{Env, auto_label_depth};
use deepfly_stereo::rectify::RectifyConfig;
use deepfly_stereo::{SgmConfig, translation_pair};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Redraws of a sample whose pair the rectifier rejects, before it is left out.
pub const MAX_ATTEMPTS: u32 = 5;

/// Everything that decides the dataset's bytes (written to `synth.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthRun {
    pub seed: u64,
    pub count: u64,
    /// Maps from the true disparity instead of stereo.
    pub truth: bool,
    /// Every n-th sample goes to the "val" split (0: none).
    pub val_every: u64,
    /// The last n samples are left unlabelled (work for people).
    pub unlabelled: u64,
    /// Also write the float disparity (16-bit PNG) per sample.
    pub raw: bool,
    pub max_disparity: usize,
    pub normalise: NormaliseConfig,
    pub sim: SynthConfig,
}

/// Settings from the command line.
pub struct SynthArgs<'a> {
    pub envs: Option<&'a str>,
    pub count: u64,
    pub seed: u64,
    pub output: &'a Path,
    pub config: Option<&'a Path>,
    pub intrinsics: Option<&'a Path>,
    pub truth: bool,
    pub val_every: u64,
    pub unlabelled: u64,
    pub raw: bool,
    pub max_disparity: usize,
    pub force: bool,
}

/// A synth config file: the `[sim]` settings of deepfly-sim and `[normalise]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthFile {
    pub sim: SynthConfig,
    pub normalise: NormaliseConfig,
}

/// How the maps of the dataset in `dir` were normalised: the `normalise` settings its
/// `synth.json` records (`dftrain data synth`), else the default (`data from-pairs` and
/// hand-made datasets use it). The exported model carries this so that dfinfer makes its maps
/// as the network was trained on them.
pub fn dataset_normalise(dir: &Path) -> Result<NormaliseConfig> {
    let p = dir.join("synth.json");
    if !p.exists() {
        return Ok(NormaliseConfig::default());
    }
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let run: SynthRun = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a synth run's settings", p.display()))?;
    Ok(run.normalise)
}

/// Result of one sample.
enum Outcome {
    Written,
    /// Every attempt was rejected: the reasons.
    Failed(Vec<String>),
}

pub fn synth(a: &SynthArgs) -> Result<()> {
    if a.count == 0 {
        bail!("--count must be at least 1");
    }
    let file: SynthFile = match a.config {
        Some(p) => deepfly_core::config::load_toml(p)?,
        None => SynthFile::default(),
    };
    let mut sim = file.sim;
    if let Some(envs) = a.envs {
        sim.envs = Env::parse_list(envs)?;
    }
    if let Some(p) = a.intrinsics {
        sim.intrinsics = deepfly_core::waypoint::Intrinsics::load_camera_info(p)?;
    }
    sim.validate().with_context(|| {
        a.config
            .map_or("settings".into(), |p| p.display().to_string())
    })?;
    file.normalise.validate().map_err(anyhow::Error::msg)?;
    let run = SynthRun {
        seed: a.seed,
        count: a.count,
        truth: a.truth,
        val_every: a.val_every,
        unlabelled: a.unlabelled.min(a.count),
        raw: a.raw,
        max_disparity: a.max_disparity,
        normalise: file.normalise,
        sim,
    };
    let sgm = SgmConfig {
        max_disparity: run.max_disparity,
        ..SgmConfig::default()
    };
    deepfly_stereo::Matcher::new(sgm).context("--max-disparity")?;

    // Where to write: the output itself, or beside it when replacing a finished dataset.
    let finished = a.output.join(deepfly_core::dataset::MANIFEST).exists();
    if finished && !a.force {
        bail!(
            "{} already holds a dataset; pass --force to replace it",
            a.output.display()
        );
    }
    let work = if finished {
        sibling(a.output, ".new")
    } else {
        a.output.to_path_buf()
    };
    let settings = work.join("synth.json");
    if settings.exists() {
        let old: SynthRun = serde_json::from_slice(
            &std::fs::read(&settings).with_context(|| format!("reading {}", settings.display()))?,
        )
        .with_context(|| format!("{}: not a synth run's settings", settings.display()))?;
        if old != run {
            bail!(
                "{} holds an unfinished run with other settings ({}); finish it with the same \
                 settings, or use another folder",
                work.display(),
                settings.display()
            );
        }
    } else {
        std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
        let mut bytes = serde_json::to_vec_pretty(&run).expect("settings serialise");
        bytes.push(b'\n');
        deepfly_core::atomic::write_atomic(&settings, &bytes)
            .with_context(|| format!("writing {}", settings.display()))?;
    }
    remove_leftover_temps(&work)?;

    let k = run.sim.intrinsics;
    let size = k.size;
    let name = a
        .output
        .file_name()
        .map_or("synth".into(), |n| n.to_string_lossy().into_owned());
    let envs: Vec<&str> = run.sim.envs.iter().map(Env::name).collect();
    let mut command = format!(
        "dftrain data synth --env {} --count {} --seed {} -o {} --val-every {} --unlabelled {} --max-disparity {}",
        envs.join(","),
        run.count,
        run.seed,
        a.output.display(),
        run.val_every,
        run.unlabelled,
        run.max_disparity
    );
    if run.truth {
        command.push_str(" --truth");
    }
    if run.raw {
        command.push_str(" --raw");
    }
    if let Some(c) = a.config {
        command.push_str(&format!(" --config {}", c.display()));
    }
    if let Some(i) = a.intrinsics {
        command.push_str(&format!(" --intrinsics {}", i.display()));
    }
    let mut writer = DatasetWriter::create(
        &work,
        &name,
        size,
        run.raw,
        Provenance {
            source: "deepfly-sim".into(),
            command: Some(command),
            description: Some(format!(
                "rendered manoeuvres in {} ({}); maps from {}; boxes by deepfly-sim's automatic \
                 labeller on the true depth (obstacles nearer than {} m, margin {} px); per-sample \
                 provenance in meta/",
                envs.join(", "),
                size,
                if run.truth {
                    "the true disparity"
                } else {
                    "deepfly-stereo on the unrectified pair"
                },
                run.sim.label.near_m,
                run.sim.label.margin_px
            )),
        },
    )?;
    let id = |i: u64| format!("{i:06}");
    let done = |i: u64| work.join("meta").join(format!("{}.json", id(i))).exists();
    let todo: Vec<u64> = (0..run.count).filter(|&i| !done(i)).collect();
    if todo.len() < run.count as usize {
        eprintln!(
            "resuming {}: {} of {} samples already done",
            work.display(),
            run.count as usize - todo.len(),
            run.count
        );
    }
    let progress = Progress::new(todo.len() as u64, "samples");
    let outcomes: Vec<(u64, Result<Outcome>)> = todo
        .par_iter()
        .map(|&i| {
            let r = make_one(&run, &sgm, &writer, &id(i), i);
            progress.inc();
            (i, r)
        })
        .collect();
    progress.finish();
    let mut failed = Vec::new();
    for (i, r) in outcomes {
        match r.with_context(|| format!("sample {}", id(i)))? {
            Outcome::Written => {}
            Outcome::Failed(reasons) => failed.push(format!("{}: {}", id(i), reasons.join("; "))),
        }
    }
    // List every finished sample in index order, so the manifest does not depend on timing.
    for i in 0..run.count {
        if done(i) {
            let split = if run.val_every > 0 && i % run.val_every == run.val_every - 1 {
                "val"
            } else {
                "train"
            };
            writer.register(&id(i), split)?;
        }
    }
    for f in &failed {
        println!("left out {f}");
    }
    let ds = writer.finish()?;
    if work != a.output {
        let old = sibling(a.output, ".old");
        std::fs::rename(a.output, &old)
            .with_context(|| format!("moving {} aside", a.output.display()))?;
        std::fs::rename(&work, a.output)
            .with_context(|| format!("moving {} in place", work.display()))?;
        std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
    }
    let labelled = ds
        .samples()
        .iter()
        .filter(|s| s.label.state.has_answer())
        .count();
    println!(
        "wrote {} samples ({labelled} labelled, {} left out after {MAX_ATTEMPTS} rejected pairs) to {}",
        ds.samples().len(),
        failed.len(),
        a.output.display()
    );
    Ok(())
}

/// Renders, matches, labels and writes sample `i`; metadata last (it marks the sample done).
fn make_one(
    run: &SynthRun,
    sgm: &SgmConfig,
    writer: &DatasetWriter,
    id: &str,
    i: u64,
) -> Result<Outcome> {
    let k = run.sim.intrinsics;
    let mut rejected = Vec::new();
    for attempt in 0..MAX_ATTEMPTS {
        let s = scene(&run.sim, run.seed, i, attempt)?;
        let fb = (k.fx * norm(&s.motion.translation_cam)) as f32;
        let (disparity, depth, estimate) = if run.truth {
            let d = s.true_disparity(&k);
            (d, s.left().depth.clone(), None)
        } else {
            match translation_pair(&s.a.image, &s.b.image, &k, &RectifyConfig::default(), sgm) {
                Ok(out) => {
                    let z = rectified_depth(&s.left().depth, &k, &out.rectified.h_left);
                    (out.stereo.disparity, z, Some(out.rectified.estimate))
                }
                Err(e) => {
                    // anyhow's alternate form prints the whole chain of causes.
                    rejected.push(format!("attempt {attempt}: {:#}", anyhow::Error::from(e)));
                    continue;
                }
            }
        };
        let map = normalise(&disparity, &run.normalise);
        let boxes = auto_label_depth(
            &depth,
            FrameSize::new(map.width(), map.height()),
            &run.sim.label,
        );
        let label = if i + run.unlabelled >= run.count {
            Label::default()
        } else {
            Label {
                state: LabelState::Labelled,
                note: "automatic (deepfly-sim)".into(),
                ..Label::labelled(boxes.clone())
            }
        };
        writer.write_sample(id, &map, run.raw.then_some(&disparity), &label)?;
        let mut meta = serde_json::to_value(s.provenance(i)).expect("records serialise");
        let m = meta.as_object_mut().expect("a record is an object");
        m.insert("attempt".into(), attempt.into());
        m.insert(
            "rejected".into(),
            serde_json::to_value(&rejected).expect("strings"),
        );
        m.insert(
            "map_from".into(),
            if run.truth {
                "true disparity"
            } else {
                "stereo"
            }
            .into(),
        );
        m.insert("true_disparity_scale_px_m".into(), (fb as f64).into());
        m.insert(
            "auto_boxes".into(),
            serde_json::to_value(&boxes).expect("boxes serialise"),
        );
        if let Some(e) = estimate {
            m.insert(
                "estimate".into(),
                serde_json::to_value(e).expect("estimate serialises"),
            );
        }
        writer.write_meta(id, &meta)?;
        return Ok(Outcome::Written);
    }
    Ok(Outcome::Failed(rejected))
}

fn norm(t: &[f64; 3]) -> f64 {
    (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt()
}

/// Temporary files of writes a kill interrupted: ours to remove before resuming.
fn remove_leftover_temps(root: &Path) -> Result<()> {
    for dir in ["maps", "labels", "raw", "meta"] {
        let Ok(entries) = std::fs::read_dir(root.join(dir)) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.contains(".tmp.") {
                std::fs::remove_file(e.path())
                    .with_context(|| format!("removing {}", e.path().display()))?;
            }
        }
    }
    Ok(())
}

fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(suffix);
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_normalise_reads_synth_json() {
        let dir = tempfile::tempdir().unwrap();
        // No synth.json: the default.
        assert_eq!(
            dataset_normalise(dir.path()).unwrap(),
            NormaliseConfig::default()
        );
        let normalise = NormaliseConfig {
            high_percentile: 95.0,
            invalid_grey: 200,
        };
        let run = SynthRun {
            seed: 1,
            count: 2,
            truth: false,
            val_every: 0,
            unlabelled: 0,
            raw: false,
            max_disparity: 64,
            normalise,
            sim: SynthConfig::default(),
        };
        std::fs::write(
            dir.path().join("synth.json"),
            serde_json::to_vec(&run).unwrap(),
        )
        .unwrap();
        assert_eq!(dataset_normalise(dir.path()).unwrap(), normalise);
        std::fs::write(dir.path().join("synth.json"), b"{").unwrap();
        let e = dataset_normalise(dir.path()).unwrap_err();
        assert!(format!("{e:#}").contains("synth.json"), "{e:#}");
    }
}
