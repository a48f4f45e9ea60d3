//! `dftrain eval` and `dftrain export`: a run's trained network, scored or written out for
//! the lean runtime.
//!
//! Export: `model.safetensors` with the tensors under stable names (the module paths:
//! `stem.conv.weight`, `blocks.3.reduce.bn.running_mean`, `fc1.weight`, ...; batch norm as
//! `gamma`, `beta`, `running_mean`, `running_var`; Burn stores Linear weights `[in, out]`,
//! transposed against PyTorch) and `model.json` beside it: the architecture, input size and
//! scale, the normalisation that makes maps, target units and decode threshold — everything
//! deepfly-infer needs besides the numbers.

use crate::eval::{EvalStats, Prediction, evaluate};
use crate::fit::latest_checkpoint;
use crate::model::{Net, trainable_parameter_count};
use crate::train::{BuildNet, TrainConfig, device};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use deepfly_core::atomic::write_atomic;
use deepfly_core::dataset::Dataset;
use deepfly_core::disparity::NormaliseConfig;
use deepfly_core::target::TARGET_LEN;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Which checkpoint of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Which {
    /// The lowest validation loss (the last checkpoint when there was no validation).
    Best,
    /// The newest.
    Last,
}

/// A run's config and network (validation mode, on the run's device).
pub fn open_run(run: &Path, which: Which) -> Result<(TrainConfig, Net, PathBuf, Device)> {
    let cfg: TrainConfig = deepfly_core::config::load_toml(&run.join("config.toml"))
        .with_context(|| format!("{} is not a run folder", run.display()))?;
    let dev = device(&cfg.train.device)?;
    let best = run.join("best");
    let dir = match which {
        Which::Best if best.join("model.bin").exists() => best,
        _ => match latest_checkpoint(run)? {
            Some((d, _)) => d,
            None => bail!("{}: no checkpoint yet", run.display()),
        },
    };
    let p = dir.join("model.bin");
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("{}: not a model checkpoint: {e:?}", p.display()))?;
    let net = cfg
        .model
        .init(&dev)?
        .try_load_record(record)
        .map_err(|e| anyhow::anyhow!("{}: does not fit the run's model: {e:?}", p.display()))?;
    Ok((cfg, net.valid(), dir, dev))
}

pub use deepfly_core::model::Sidecar;

pub fn export(run: &Path, out: &Path, which: Which) -> Result<Sidecar> {
    let (cfg, net, dir, _) = open_run(run, which)?;
    // The run's folder name and the checkpoint, not machine paths.
    let name = |p: &Path| {
        p.file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    };
    let source = format!("{}/{}", name(run), name(&dir));
    let normalise = crate::synth::dataset_normalise(&cfg.data.dataset)?;
    export_net(&net, &cfg.model, cfg.target, normalise, out, &source)
}

/// Writes `net` (built from `model`) as `out` + its sidecar; `normalise` is how the maps it
/// was trained on were made, so that dfinfer makes its maps the same way.
pub fn export_net(
    net: &Net,
    model: &deepfly_core::model::ModelSpec,
    target: deepfly_core::target::TargetConfig,
    normalise: NormaliseConfig,
    out: &Path,
    source: &str,
) -> Result<Sidecar> {
    let mut store = SafetensorsStore::from_bytes(None)
        .skip_enum_variants(true)
        .metadata("deepfly", "model");
    net.save_into(&mut store)
        .map_err(|e| anyhow::anyhow!("collecting tensors: {e}"))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| anyhow::anyhow!("encoding safetensors: {e}"))?;
    let mut tensors: Vec<(String, Vec<usize>)> = net
        .collect(None, None, true)
        .into_iter()
        .map(|t| (t.name.clone(), t.shape.to_vec()))
        .collect();
    tensors.sort();
    let side = Sidecar {
        format: deepfly_core::model::FORMAT.into(),
        version: deepfly_core::model::VERSION,
        model: model.clone(),
        normalise,
        target,
        parameters: net.num_params(),
        trainable_parameters: trainable_parameter_count(net),
        tensors,
        source: source.into(),
    };
    write_atomic(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    let json = deepfly_core::model::sidecar_path(out);
    let mut j = serde_json::to_vec_pretty(&side).expect("sidecars serialise");
    j.push(b'\n');
    write_atomic(&json, &j).with_context(|| format!("writing {}", json.display()))?;
    Ok(side)
}

/// Reads an exported model (`model.safetensors` and the `model.json` beside it) back into a
/// Burn network (validation mode, on `dev`): the inverse of [`export`]. Every tensor the
/// sidecar's architecture needs must be there, with its shape, and finite.
pub fn import(path: &Path, dev: &Device) -> Result<(Sidecar, Net)> {
    let side = deepfly_core::model::read_sidecar(path)?;
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a safetensors file: {e}", path.display()))?;
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            bail!(
                "{}: tensor {name} is {:?}, not F32",
                path.display(),
                view.dtype()
            );
        }
        let bad = view
            .data()
            .chunks_exact(4)
            .position(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite());
        if let Some(i) = bad {
            bail!(
                "{}: tensor {name} has a non-finite value at {i}",
                path.display()
            );
        }
    }
    let mut net = side.model.init(dev)?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).skip_enum_variants(true);
    let applied = net
        .load_from(&mut store)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    if !applied.missing.is_empty() || !applied.errors.is_empty() {
        let missing: Vec<&str> = applied.missing.iter().map(|(p, _)| p.as_str()).collect();
        bail!(
            "{}: does not fit the sidecar's network (missing {missing:?}, errors {:?})",
            path.display(),
            applied.errors
        );
    }
    Ok((side, net.valid()))
}

/// Scores of a run on a dataset split, next to the predict-the-mean baseline.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub run: String,
    pub checkpoint: String,
    pub dataset: String,
    pub split: Option<String>,
    pub model: EvalStats,
    /// The loss of always predicting the mean target of the run's training split.
    pub mean_baseline_loss: Option<f64>,
    /// The loss of the best constant prediction for these very maps (their own mean target):
    /// a bound no input-blind network can beat, even one fitted to this set.
    pub best_constant_loss: Option<f64>,
}

pub fn eval(
    run: &Path,
    data: Option<&Path>,
    split: Option<&str>,
    which: Which,
    gallery: Option<&Path>,
) -> Result<EvalReport> {
    let (cfg, net, dir, dev) = open_run(run, which)?;
    let ds_path = data.map_or(cfg.data.dataset.clone(), Path::to_path_buf);
    let ds = Dataset::open(&ds_path)
        .with_context(|| format!("opening dataset {}", ds_path.display()))?;
    let ids: Vec<String> = ds.answered(split).iter().map(|s| s.id.clone()).collect();
    if ids.is_empty() {
        bail!(
            "{}: no labelled maps{}",
            ds_path.display(),
            split.map_or(String::new(), |s| format!(" in split `{s}`"))
        );
    }
    let (stats, preds) = evaluate(&net, &ds, &cfg, &ids, &dev)?;
    let (baseline, best_constant) = mean_baseline(&cfg, &ids, &ds)?;
    if let Some(g) = gallery {
        write_gallery(&ds, &preds, g)?;
    }
    Ok(EvalReport {
        run: run.display().to_string(),
        checkpoint: dir.display().to_string(),
        dataset: ds_path.display().to_string(),
        split: split.map(str::to_string),
        model: stats,
        mean_baseline_loss: baseline,
        best_constant_loss: best_constant,
    })
}

/// Euclidean loss on `ids` of two constant predictions: the mean target of the run's
/// training split, and the mean target of `ids` themselves (boxes head only).
fn mean_baseline(
    cfg: &TrainConfig,
    ids: &[String],
    ds: &Dataset,
) -> Result<(Option<f64>, Option<f64>)> {
    if cfg.model.head != crate::train::Head::Boxes {
        return Ok((None, None));
    }
    let train = Dataset::open(&cfg.data.dataset)?;
    let aug = deepfly_core::augment::Augmentation::default();
    let target = |d: &Dataset, id: &str| d.example(id, &cfg.target, &aug).map(|e| e.target);
    let train_ids: Vec<String> = train
        .answered(Some(&cfg.data.train_split))
        .iter()
        .map(|s| s.id.clone())
        .collect();
    let mean_of = |d: &Dataset, ids: &[String]| -> Result<[f64; TARGET_LEN]> {
        let mut mean = [0f64; TARGET_LEN];
        for id in ids {
            for (m, v) in mean.iter_mut().zip(target(d, id)?) {
                *m += v as f64 / ids.len() as f64;
            }
        }
        Ok(mean)
    };
    let targets: Vec<deepfly_core::target::Target> = ids
        .iter()
        .map(|id| target(ds, id))
        .collect::<Result<_, _>>()?;
    let loss_of = |mean: &[f64; TARGET_LEN]| {
        targets
            .iter()
            .map(|t| {
                mean.iter()
                    .zip(t)
                    .map(|(m, &v)| (m - v as f64).powi(2))
                    .sum::<f64>()
                    / 2.0
            })
            .sum::<f64>()
            / ids.len() as f64
    };
    let own = loss_of(&mean_of(ds, ids)?);
    if train_ids.is_empty() {
        return Ok((None, Some(own)));
    }
    Ok((Some(loss_of(&mean_of(&train, &train_ids)?)), Some(own)))
}

fn write_gallery(ds: &Dataset, preds: &[Prediction], out: &Path) -> Result<()> {
    let items: Vec<_> = preds
        .iter()
        .take(60)
        .map(|p| -> Result<_> {
            let map = ds.load_map(&p.id)?;
            let caption = if p.order_ok {
                p.id.clone()
            } else {
                format!("{} ORDER", p.id)
            };
            Ok((
                caption,
                map,
                deepfly_core::dataset::Label::labelled(p.boxes.clone()),
            ))
        })
        .collect::<Result<_>>()?;
    let sheet = deepfly_core::draw::contact_sheet(&items, ds.size(), 6, 0.375);
    crate::data::write_png_rgb(out, &sheet)
}
