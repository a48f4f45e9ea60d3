//! `dftrain fit`: the paper's training (§4.3) — SGD with momentum 0.9, weight decay 1e-4,
//! batch 6, Euclidean loss, an iteration-based step schedule in phases — written with Burn's
//! optimiser and autodiff (burn-train's Learner is epoch-based; the schedule is not).
//!
//! Run folder:
//!
//! ```text
//! RUN/config.toml                the resolved config (every key, defaults filled in)
//! RUN/metrics.csv                iteration, phase, lr, loss, images/s, validation columns
//! RUN/checkpoints/iter-NNNNNNN/  model.bin, optim.bin, state.json (atomic: written beside, renamed)
//! RUN/best/                      the checkpoint with the lowest validation loss
//! ```
//!
//! Everything a step depends on — which samples, which augmentation — is a function of the
//! seed and the iteration, so `--resume RUN` continues exactly where the run stopped.

use crate::model::{Net, ResNetConfig, VggConfig, trainable_parameter_count};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{ModuleOptimizer, SgdConfig};
use burn::prelude::*;
use burn::tensor::TensorData;
use deepfly_core::augment::{AugmentConfig, Augmentation};
use deepfly_core::dataset::Dataset;
use deepfly_core::target::{TARGET_LEN, TargetConfig};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

pub use deepfly_core::model::{Arch, Head, ModelSpec};

/// Building deepfly-core's [`ModelSpec`] as Burn modules.
pub trait BuildNet {
    /// The ResNet configuration of this spec.
    fn resnet(&self) -> ResNetConfig;
    /// A freshly initialised network on `device`.
    fn init(&self, device: &Device) -> Result<Net>;
}

impl BuildNet for ModelSpec {
    fn resnet(&self) -> ResNetConfig {
        ResNetConfig::new()
            .with_width(self.width)
            .with_height(self.height)
            .with_stem(self.stem)
            .with_layout(self.layout.clone())
            .with_widths(self.widths.clone())
            .with_channels(self.channels.clone())
            .with_avg_pool(self.avg_pool)
            .with_hidden(self.hidden)
            .with_outputs(self.outputs())
    }

    fn init(&self, device: &Device) -> Result<Net> {
        Ok(match self.arch {
            Arch::Resnet51 => Net::ResNet(self.resnet().init(device)?),
            Arch::Vgg16 => Net::Vgg(VggConfig::new().with_outputs(self.outputs()).init(device)?),
        })
    }
}

/// One phase of the learning-rate schedule: from iteration `start`, the rate is
/// `base_lr · factor^floor((i − start) / step)` (Caffe's "step" policy), until the next phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase {
    pub start: u64,
    pub base_lr: f64,
    pub step: u64,
    pub factor: f64,
}

/// `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSpec {
    pub iterations: u64,
    pub batch: usize,
    pub momentum: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// A checkpoint every this many iterations (and at the end, and on Ctrl-C).
    pub checkpoint_every: u64,
    /// Checkpoints kept besides the best.
    pub keep_last: usize,
    /// Validation every this many iterations (0: only at the end).
    pub val_every: u64,
    /// A metrics line every this many iterations.
    pub log_every: u64,
    /// "flex" (CPU), or "wgpu" / "cuda" (or "cuda:1"…) in builds with those features;
    /// several separated by commas train data-parallel (the batch split between them).
    pub device: String,
    pub schedule: Vec<Phase>,
}

impl Default for TrainSpec {
    fn default() -> Self {
        Self {
            iterations: 150_000,
            batch: 6,
            momentum: 0.9,
            weight_decay: 1e-4,
            seed: 0,
            checkpoint_every: 5000,
            keep_last: 3,
            val_every: 5000,
            log_every: 100,
            device: "flex".into(),
            schedule: vec![
                Phase {
                    start: 0,
                    base_lr: 1e-6,
                    step: 25_000,
                    factor: 0.1,
                },
                Phase {
                    start: 50_000,
                    base_lr: 1e-6,
                    step: 25_000,
                    factor: 0.1,
                },
            ],
        }
    }
}

impl TrainSpec {
    /// The learning rate at iteration `i` (0-based).
    pub fn lr(&self, i: u64) -> f64 {
        let Some(p) = self.schedule.iter().rev().find(|p| p.start <= i) else {
            return 0.0;
        };
        p.base_lr * p.factor.powi(((i - p.start) / p.step.max(1)) as i32)
    }

    /// The phase index at iteration `i`.
    pub fn phase(&self, i: u64) -> usize {
        self.schedule
            .iter()
            .rposition(|p| p.start <= i)
            .unwrap_or(0)
    }
}

/// `[data]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataSpec {
    pub dataset: PathBuf,
    pub train_split: String,
    pub val_split: String,
}

impl Default for DataSpec {
    fn default() -> Self {
        Self {
            dataset: PathBuf::from("datasets/sample"),
            train_split: "train".into(),
            val_split: "val".into(),
        }
    }
}

/// A training config file (see configs/resnet51.toml).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub model: ModelSpec,
    pub train: TrainSpec,
    pub data: DataSpec,
    pub target: TargetConfig,
    pub augment: AugmentConfig,
}

impl TrainConfig {
    /// Checks what a config file may have got wrong; the message names the key.
    pub fn validate(&self) -> Result<()> {
        let t = &self.train;
        if t.batch == 0 {
            bail!("train.batch must be at least 1");
        }
        if t.iterations == 0 {
            bail!("train.iterations must be at least 1");
        }
        if t.schedule.is_empty() || t.schedule[0].start != 0 {
            bail!("train.schedule needs a phase starting at iteration 0");
        }
        for (i, p) in t.schedule.iter().enumerate() {
            if !(p.base_lr.is_finite() && p.base_lr > 0.0 && p.factor.is_finite() && p.factor > 0.0)
                || p.step == 0
            {
                bail!("train.schedule[{i}]: base_lr and factor must be > 0 and step >= 1");
            }
            if i > 0 && p.start <= t.schedule[i - 1].start {
                bail!("train.schedule[{i}]: phases must start at increasing iterations");
            }
        }
        let momentum_ok = (0.0..1.0).contains(&t.momentum);
        let decay_ok = t.weight_decay.is_finite() && t.weight_decay >= 0.0;
        if !(momentum_ok && decay_ok) {
            bail!("train.momentum must be in [0, 1) and train.weight_decay >= 0");
        }
        if !(self.model.input_scale.is_finite() && self.model.input_scale > 0.0) {
            bail!("model.input_scale must be > 0");
        }
        self.target.validate().map_err(anyhow::Error::msg)?;
        self.augment.validate().map_err(anyhow::Error::msg)?;
        if self.model.arch == Arch::Resnet51 {
            self.model.resnet().shapes()?;
        }
        let n = t.device.split(',').count();
        if n > t.batch {
            bail!(
                "train.device names {n} devices for a batch of {}: each needs at least one map",
                t.batch
            );
        }
        Ok(())
    }
}

/// One device: `flex` (or `cpu`), `wgpu` / `wgpu:N` (the N-th discrete GPU), `cuda` /
/// `cuda:N`; GPU names only in builds with those features.
pub fn device(name: &str) -> Result<Device> {
    let (kind, index) = match name.trim().split_once(':') {
        Some((k, i)) => {
            let i: usize = i
                .parse()
                .map_err(|_| anyhow::anyhow!("device `{name}`: `{i}` is not a device index"))?;
            (k, Some(i))
        }
        None => (name.trim(), None),
    };
    #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
    let _ = index;
    match kind {
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(match index {
            Some(i) => Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i)),
            None => Device::wgpu(Default::default()),
        }),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(index.unwrap_or(0))),
        other => bail!(
            "train.device `{other}` is not available in this build (flex{}{})",
            if cfg!(feature = "wgpu") { ", wgpu" } else { "" },
            if cfg!(feature = "cuda") { ", cuda" } else { "" }
        ),
    }
}

/// The devices of `train.device`: one name, or several separated by commas
/// (`"cuda:0,cuda:1"`) for data-parallel training, the first being the main one.
pub fn devices(spec: &str) -> Result<Vec<Device>> {
    let d: Vec<Device> = spec.split(',').map(device).collect::<Result<_>>()?;
    if d.is_empty() {
        bail!("train.device is empty");
    }
    Ok(d)
}

/// One batch, ready for the device.
pub struct Batch {
    /// `[N, 1, H, W]` values, row-major.
    pub input: Vec<f32>,
    /// `[N, 12]` regression targets.
    pub targets: Vec<f32>,
    /// `[N]` count classes.
    pub counts: Vec<i64>,
    pub n: usize,
}

/// The ids of iteration `i`'s batch: position `i·B .. (i+1)·B` in the endless sequence of
/// epochs, each epoch a permutation drawn from `(seed, epoch)`; returns (epoch, index in
/// epoch, id) per example.
pub fn batch_ids(ids: &[String], seed: u64, batch: usize, i: u64) -> Vec<(u64, u64, &str)> {
    let n = ids.len() as u64;
    let mut out = Vec::with_capacity(batch);
    let mut cached: Option<(u64, Vec<usize>)> = None;
    for k in 0..batch as u64 {
        let pos = i * batch as u64 + k;
        let (epoch, idx) = (pos / n, pos % n);
        if cached.as_ref().is_none_or(|c| c.0 != epoch) {
            let mut order: Vec<usize> = (0..ids.len()).collect();
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(
                seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            ));
            cached = Some((epoch, order));
        }
        let order = &cached.as_ref().expect("just set").1;
        out.push((epoch, idx, ids[order[idx as usize]].as_str()));
    }
    out
}

/// Loads, augments and encodes the examples of one batch, in parallel.
pub fn load_batch(
    ds: &Dataset,
    cfg: &TrainConfig,
    picks: &[(u64, u64, &str)],
    augment: bool,
) -> Result<Batch> {
    let examples: Vec<_> = picks
        .par_iter()
        .map(|&(epoch, idx, id)| {
            let aug = if augment {
                Augmentation::draw(&cfg.augment, cfg.train.seed, epoch, idx)
            } else {
                Augmentation::default()
            };
            ds.example(id, &cfg.target, &aug)
                .with_context(|| format!("sample {id}"))
        })
        .collect::<Result<_>>()?;
    let mut b = Batch {
        input: Vec::with_capacity(picks.len() * cfg.model.width * cfg.model.height),
        targets: Vec::with_capacity(picks.len() * TARGET_LEN),
        counts: Vec::with_capacity(picks.len()),
        n: picks.len(),
    };
    for e in &examples {
        // The network may take a smaller input than the map (a fast config); targets stay
        // in map coordinates, so only the pixels are resampled.
        b.input
            .extend(deepfly_core::model::network_input(&e.map, &cfg.model));
        b.targets.extend_from_slice(&e.target);
        b.counts.push(e.count as i64);
    }
    Ok(b)
}

impl Batch {
    /// `parts` consecutive sub-batches, sizes differing by at most one, none empty (fewer
    /// when the batch is smaller than `parts`).
    pub fn split(&self, parts: usize) -> Vec<Batch> {
        let (n, parts) = (self.n, parts.clamp(1, self.n.max(1)));
        let per = |k: usize| n / parts + usize::from(k < n % parts);
        let px = self.input.len().checked_div(n).unwrap_or(0);
        let mut out = Vec::with_capacity(parts);
        let mut at = 0;
        for k in 0..parts {
            let m = per(k);
            out.push(Batch {
                input: self.input[at * px..(at + m) * px].to_vec(),
                targets: self.targets[at * TARGET_LEN..(at + m) * TARGET_LEN].to_vec(),
                counts: self.counts[at..at + m].to_vec(),
                n: m,
            });
            at += m;
        }
        out
    }

    pub fn input_tensor(&self, h: usize, w: usize, device: &Device) -> Tensor<4> {
        Tensor::from_data(
            TensorData::new(self.input.clone(), [self.n, 1, h, w]),
            device,
        )
    }
}

/// The loss of a batch: Caffe's EuclideanLoss `Σ(y − t)² / (2N)` for boxes, mean softmax
/// cross-entropy for counts.
pub fn loss(head: Head, out: Tensor<2>, b: &Batch, device: &Device) -> Tensor<1> {
    match head {
        Head::Boxes => {
            let t = Tensor::<2>::from_data(
                TensorData::new(b.targets.clone(), [b.n, TARGET_LEN]),
                device,
            );
            (out - t).powi_scalar(2).sum().div_scalar(2.0 * b.n as f64)
        }
        Head::Count => {
            let t = Tensor::<1, Int>::from_data(TensorData::new(b.counts.clone(), [b.n]), device);
            burn::nn::loss::CrossEntropyLossConfig::new()
                .init(device)
                .forward(out, t)
        }
    }
}

/// The optimiser the config asks for.
pub fn optimiser(t: &TrainSpec) -> ModuleOptimizer {
    SgdConfig::new()
        .with_momentum(Some(MomentumConfig::new().with_momentum(t.momentum)))
        .with_weight_decay(Some(WeightDecayConfig::new(t.weight_decay as f32)))
        .init()
}

/// Parameter counts for the start-of-run line.
pub fn describe(net: &Net) -> String {
    format!(
        "{} parameters as the paper counts them (batch-norm running statistics included), {} trainable",
        net.num_params(),
        trainable_parameter_count(net)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's schedule as configs/resnet51.toml interprets it (values by hand).
    /// Sub-batches for data-parallel training: contiguous, sizes differing by at most one.
    #[test]
    fn batches_split_contiguously() {
        let b = Batch {
            input: (0..6 * 2).map(|v| v as f32).collect(),
            targets: (0..6 * TARGET_LEN).map(|v| v as f32).collect(),
            counts: (0..6).collect(),
            n: 6,
        };
        let sizes = |p: usize| b.split(p).iter().map(|s| s.n).collect::<Vec<_>>();
        assert_eq!(sizes(1), [6]);
        assert_eq!(sizes(2), [3, 3]);
        assert_eq!(sizes(4), [2, 2, 1, 1]);
        assert_eq!(sizes(9), [1; 6]);
        let parts = b.split(4);
        assert_eq!(parts[1].counts, [2, 3]);
        assert_eq!(parts[1].input, [4.0, 5.0, 6.0, 7.0]);
        assert_eq!(parts[3].targets[0], (5 * TARGET_LEN) as f32);
    }

    /// deepfly-core's default spec (the contract) is the network model.rs defaults to.
    #[test]
    fn core_default_spec_is_the_paper_network() {
        let (a, b) = (ModelSpec::default().resnet(), ResNetConfig::new());
        assert_eq!(
            (a.width, a.height, a.stem, a.avg_pool, a.hidden, a.outputs),
            (b.width, b.height, b.stem, b.avg_pool, b.hidden, b.outputs)
        );
        assert_eq!(
            (a.layout, a.widths, a.channels),
            (b.layout, b.widths, b.channels)
        );
    }

    #[test]
    fn device_names() {
        assert_eq!(devices("flex").unwrap().len(), 1);
        assert_eq!(devices("flex, flex").unwrap().len(), 2);
        let e = devices("flex:x").unwrap_err().to_string();
        assert!(e.contains("`x` is not a device index"), "{e}");
        if !cfg!(feature = "cuda") {
            let e = devices("flex,cuda:1").unwrap_err().to_string();
            assert!(e.contains("`cuda` is not available"), "{e}");
        }
        let mut c = TrainConfig::default();
        c.train.device = ["flex"; 7].join(",");
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("7 devices for a batch of 6"), "{e}");
    }

    #[test]
    fn paper_schedule() {
        let t = TrainSpec::default();
        let cases = [
            (0, 1e-6),
            (24_999, 1e-6),
            (25_000, 1e-7),
            (49_999, 1e-7),
            (50_000, 1e-6),
            (74_999, 1e-6),
            (75_000, 1e-7),
            (100_000, 1e-8),
            (149_999, 1e-9),
        ];
        for (i, want) in cases {
            let got = t.lr(i);
            assert!(
                (got - want).abs() < want * 1e-12,
                "lr({i}) = {got}, want {want}"
            );
        }
        assert_eq!((t.phase(49_999), t.phase(50_000)), (0, 1));
    }

    /// Caffe's EuclideanLoss by hand: outputs 0, targets 1..=12 and 0 for two maps:
    /// Σ t² = 650 over the first map, 0 over the second: 650 / (2 · 2) = 162.5.
    #[test]
    fn euclidean_loss_by_hand() {
        let device = Device::flex();
        let mut targets: Vec<f32> = (1..=12).map(|v| v as f32).collect();
        targets.extend([0.0; 12]);
        let b = Batch {
            input: vec![],
            targets,
            counts: vec![3, 0],
            n: 2,
        };
        let out = Tensor::<2>::zeros([2, 12], &device);
        let l = loss(Head::Boxes, out, &b, &device).into_scalar::<f32>();
        assert!((l - 162.5).abs() < 1e-4, "{l}");
        // Cross-entropy of uniform logits over 4 classes is ln 4 whatever the class.
        let out = Tensor::<2>::zeros([2, 4], &device);
        let l = loss(Head::Count, out, &b, &device).into_scalar::<f32>();
        assert!((l - 4f32.ln()).abs() < 1e-5, "{l}");
    }

    #[test]
    fn batches_cover_each_epoch_once_and_depend_only_on_the_iteration() {
        let ids: Vec<String> = (0..10).map(|i| format!("m{i}")).collect();
        // Batch 4 over 10 maps: iterations 0, 1 and half of 2 are epoch 0.
        let mut seen: Vec<&str> = (0..2)
            .flat_map(|i| batch_ids(&ids, 3, 4, i))
            .map(|p| p.2)
            .collect();
        seen.extend(
            batch_ids(&ids, 3, 4, 2)
                .iter()
                .filter(|p| p.0 == 0)
                .map(|p| p.2),
        );
        seen.sort();
        let mut all: Vec<&str> = ids.iter().map(String::as_str).collect();
        all.sort();
        assert_eq!(seen, all);
        assert_eq!(batch_ids(&ids, 3, 4, 7), batch_ids(&ids, 3, 4, 7));
        assert_ne!(
            batch_ids(&ids, 3, 4, 0)
                .iter()
                .map(|p| p.2)
                .collect::<Vec<_>>(),
            batch_ids(&ids, 4, 4, 0)
                .iter()
                .map(|p| p.2)
                .collect::<Vec<_>>()
        );
    }

    /// configs/resnet51.toml is the paper's setup and the defaults; every shipped config
    /// parses and validates.
    #[test]
    fn shipped_configs() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let paper: TrainConfig =
            deepfly_core::config::load_toml(&root.join("resnet51.toml")).unwrap();
        assert_eq!(paper, TrainConfig::default());
        for f in ["resnet51.toml", "small.toml", "vgg16.toml", "count.toml"] {
            let c: TrainConfig = deepfly_core::config::load_toml(&root.join(f)).unwrap();
            c.validate().unwrap();
        }
        let vgg: TrainConfig = deepfly_core::config::load_toml(&root.join("vgg16.toml")).unwrap();
        assert_eq!(
            (vgg.model.arch, vgg.train.clone()),
            (Arch::Vgg16, paper.train.clone())
        );
        let count: TrainConfig = deepfly_core::config::load_toml(&root.join("count.toml")).unwrap();
        assert_eq!((count.model.head, count.model.outputs()), (Head::Count, 4));
    }
}
