//! The training loop of `dftrain fit` (see [`crate::train`] for the run folder).

use crate::eval::{EvalStats, evaluate};
use crate::model::Net;
use crate::train::{
    Batch, BuildNet, Head, TrainConfig, batch_ids, describe, devices, load_batch, loss, optimiser,
};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::Device;
use deepfly_core::atomic::write_atomic;
use deepfly_core::dataset::Dataset;
use deepfly_core::progress::Progress;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// `state.json` of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    /// Iterations done.
    pub iterations: u64,
    /// Best validation loss so far and the iteration it was seen at.
    pub best_val_loss: Option<f64>,
    pub best_iteration: Option<u64>,
}

/// What `fit` was asked.
pub struct FitArgs<'a> {
    /// A config file for a new run.
    pub config: Option<&'a Path>,
    /// The run folder: new with `config`, existing with `resume`.
    pub run: &'a Path,
    pub resume: bool,
    /// Stop after this many iterations in total (tests, demos); the config's otherwise.
    pub stop_at: Option<u64>,
}

/// The outcome of a run.
pub struct FitReport {
    pub iterations: u64,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    pub val: Option<EvalStats>,
}

const CSV_HEADER: &str = "iteration,phase,lr,loss,images_per_s,val_loss,val_count_accuracy,val_slot_iou,val_order_failure_rate,val_waypoint_success";

pub fn fit(a: &FitArgs) -> Result<FitReport> {
    let run = a.run;
    let cfg_path = run.join("config.toml");
    let (cfg, state) = if a.resume {
        let cfg: TrainConfig = deepfly_core::config::load_toml(&cfg_path)
            .with_context(|| format!("{} is not a run folder", run.display()))?;
        let state = latest_checkpoint(run)?;
        (cfg, state)
    } else {
        let Some(c) = a.config else {
            bail!("a new run needs a config file");
        };
        if cfg_path.exists() {
            bail!(
                "{} already holds a run; continue it with --resume, or choose another --run",
                run.display()
            );
        }
        let cfg: TrainConfig = deepfly_core::config::load_toml(c)?;
        (cfg, None)
    };
    cfg.validate().with_context(|| {
        format!(
            "config {}",
            a.config
                .map_or(cfg_path.clone(), Path::to_path_buf)
                .display()
        )
    })?;
    let ds = Dataset::open(&cfg.data.dataset)
        .with_context(|| format!("opening dataset {}", cfg.data.dataset.display()))?;
    let ids = |split: &str| -> Vec<String> {
        ds.answered(Some(split))
            .iter()
            .map(|s| s.id.clone())
            .collect()
    };
    let train_ids = ids(&cfg.data.train_split);
    let val_ids = ids(&cfg.data.val_split);
    if train_ids.is_empty() {
        bail!(
            "dataset {}: no labelled maps in split `{}`",
            cfg.data.dataset.display(),
            cfg.data.train_split
        );
    }
    std::fs::create_dir_all(run.join("checkpoints"))
        .with_context(|| format!("creating {}", run.display()))?;
    if !a.resume {
        let text = toml::to_string_pretty(&cfg).expect("configs serialise");
        write_atomic(&cfg_path, text.as_bytes())
            .with_context(|| format!("writing {}", cfg_path.display()))?;
    }
    remove_temp_dirs(run)?;

    let all = devices(&cfg.train.device)?;
    let plain = all[0].clone();
    let ad = plain.clone().autodiff();
    let workers: Vec<Device> = all.iter().map(|d| d.clone().autodiff()).collect();
    // He initialisation from the run's seed. Burn's generator is per device, shared by the
    // process: the lock keeps two runs in one process (tests) from drawing in between.
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let mut model = {
        let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
        ad.seed(cfg.train.seed);
        cfg.model.init(&ad)?
    };
    eprintln!("{}: {}", run.display(), describe(&model));
    let mut optim = optimiser(&cfg.train);
    let mut start = 0;
    let (mut best_loss, mut best_iter) = (None, None);
    if let Some((dir, st)) = &state {
        let (m, o) = load_checkpoint(dir, model, optim)?;
        (model, optim) = (m, o);
        start = st.iterations;
        (best_loss, best_iter) = (st.best_val_loss, st.best_iteration);
        eprintln!("resuming at iteration {start} from {}", dir.display());
    }
    let total = a
        .stop_at
        .unwrap_or(cfg.train.iterations)
        .min(cfg.train.iterations);
    let mut csv = open_csv(run, start)?;

    // Ctrl-C ends the current step, then checkpoints. One handler per process (a second
    // `set_handler` is refused), so the flag is process-wide and cleared for each run.
    static STOP: AtomicBool = AtomicBool::new(false);
    static HANDLER: std::sync::Once = std::sync::Once::new();
    HANDLER.call_once(|| {
        let _ = ctrlc::set_handler(|| STOP.store(true, Ordering::SeqCst));
    });
    STOP.store(false, Ordering::SeqCst);
    let stop = &STOP;
    let (h, w) = (cfg.model.height, cfg.model.width);
    let progress = Progress::new(total.saturating_sub(start), "iterations");
    let mut report = FitReport {
        iterations: start,
        first_loss: None,
        last_loss: None,
        val: None,
    };
    let mut window = (0.0f64, 0usize, Instant::now());
    std::thread::scope(|scope| -> Result<()> {
        // Batches are loaded one step ahead, in parallel with the step.
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        let (ds, cfg_ref, train_ids) = (&ds, &cfg, &train_ids);
        scope.spawn(move || {
            for i in start..total {
                let picks = batch_ids(train_ids, cfg_ref.train.seed, cfg_ref.train.batch, i);
                if tx.send((i, load_batch(ds, cfg_ref, &picks, true))).is_err() {
                    break;
                }
            }
        });
        for (i, batch) in rx {
            let batch = batch?;
            let lr = cfg.train.lr(i);
            let (lv, grads) = gradients(&model, &batch, cfg.model.head, &workers, (h, w))?;
            if !lv.is_finite() {
                bail!("loss is {lv} at iteration {i} (lr {lr:e}): training diverged");
            }
            model = optim.step(lr, model, grads);
            report.first_loss.get_or_insert(lv);
            report.last_loss = Some(lv);
            report.iterations = i + 1;
            window.0 += lv;
            window.1 += 1;
            progress.inc();
            let done = i + 1;
            let last = done == total || stop.load(Ordering::SeqCst);
            let mut val = None;
            if !val_ids.is_empty()
                && (last || (cfg.train.val_every > 0 && done % cfg.train.val_every == 0))
            {
                let (s, _) = evaluate(&model.valid(), ds, &cfg, &val_ids, &plain)?;
                if best_loss.is_none_or(|b| s.loss < b) {
                    (best_loss, best_iter) = (Some(s.loss), Some(done));
                }
                val = Some(s);
                report.val = Some(s);
            }
            if done % cfg.train.log_every.max(1) == 0 || last || val.is_some() {
                let secs = window.2.elapsed().as_secs_f64();
                let ips = (window.1 * cfg.train.batch) as f64 / secs.max(1e-9);
                let v = val.map_or(",,,,".to_string(), |s| {
                    format!(
                        "{},{},{},{},{}",
                        s.loss,
                        s.count_accuracy,
                        s.slot_iou,
                        s.order_failure_rate,
                        s.waypoint_success
                    )
                });
                writeln!(
                    csv,
                    "{done},{},{lr:e},{},{ips:.3},{v}",
                    cfg.train.phase(i),
                    window.0 / window.1 as f64
                )
                .and_then(|_| csv.flush())
                .context("writing metrics.csv")?;
                window = (0.0, 0, Instant::now());
            }
            if last || done % cfg.train.checkpoint_every.max(1) == 0 {
                let st = CheckpointState {
                    iterations: done,
                    best_val_loss: best_loss,
                    best_iteration: best_iter,
                };
                let dir = save_checkpoint(run, &model, &optim, &st, cfg.train.keep_last)?;
                if val.is_some() && best_iter == Some(done) {
                    copy_as_best(run, &dir)?;
                }
                // The curves are a view of metrics.csv: a drawing failure must not stop training.
                if let Err(e) = crate::plot::plot_run(run) {
                    eprintln!("warning: curves.png not drawn: {e:#}");
                }
            }
            if last {
                break;
            }
        }
        Ok(())
    })?;
    progress.finish();
    if stop.load(Ordering::SeqCst) {
        eprintln!(
            "stopped at iteration {} (checkpoint written); continue with --resume {}",
            report.iterations,
            run.display()
        );
    }
    Ok(report)
}

/// The loss of `batch` and its gradients on the main device (`devices[0]`). With several
/// devices the batch is split between them, each runs a copy of the model in its own thread
/// (as burn-train's multi-device step does), and the gradients are summed on the main one:
/// each part's loss is scaled by its share of the batch, so the sum is the whole batch's loss
/// and gradient. Batch norm normalises each part with that part's statistics (as PyTorch's
/// DistributedDataParallel without SyncBatchNorm).
fn gradients(
    model: &Net,
    batch: &Batch,
    head: Head,
    devices: &[Device],
    (h, w): (usize, usize),
) -> Result<(f64, GradientsParams)> {
    let part = |m: &Net, b: &Batch, dev: &Device| -> (f64, GradientsParams) {
        let l = loss(head, m.forward(b.input_tensor(h, w, dev)), b, dev)
            .mul_scalar(b.n as f64 / batch.n as f64);
        let lv = l.clone().into_scalar::<f32>() as f64;
        (lv, GradientsParams::from_grads(l.backward(), m))
    };
    if devices.len() == 1 {
        return Ok(part(model, batch, &devices[0]));
    }
    let parts = batch.split(devices.len());
    let results: Vec<(f64, GradientsParams)> = std::thread::scope(|scope| {
        let handles: Vec<_> = parts
            .iter()
            .zip(devices)
            .map(|(b, dev)| {
                let m = model.clone().fork(dev);
                scope.spawn(move || {
                    let (lv, g) = part(&m, b, dev);
                    (lv, g.to_device(&devices[0], &m))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| anyhow::anyhow!("a training worker panicked"))
            })
            .collect::<Result<_>>()
    })?;
    let mut acc = GradientsAccumulator::<Net>::new();
    let mut total = 0.0;
    for (lv, g) in results {
        total += lv;
        acc.accumulate(model, g);
    }
    Ok((total, acc.grads()))
}

/// metrics.csv, cut back to the rows up to `start` when resuming (later rows belong to
/// iterations that will run again).
fn open_csv(run: &Path, start: u64) -> Result<std::fs::File> {
    let path = run.join("metrics.csv");
    let mut keep = String::from(CSV_HEADER);
    keep.push('\n');
    if let Ok(old) = std::fs::read_to_string(&path) {
        for line in old.lines().skip(1) {
            let it: u64 = line
                .split(',')
                .next()
                .and_then(|v| v.parse().ok())
                .unwrap_or(u64::MAX);
            if it <= start {
                keep.push_str(line);
                keep.push('\n');
            }
        }
    }
    write_atomic(&path, keep.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))
}

fn checkpoint_name(iterations: u64) -> String {
    format!("iter-{iterations:09}")
}

/// Writes a checkpoint folder beside its final name and renames it in place, so a crash or a
/// full disk leaves either the whole checkpoint or none; then prunes all but the last
/// `keep` checkpoints.
pub fn save_checkpoint(
    run: &Path,
    model: &Net,
    optim: &ModuleOptimizer,
    st: &CheckpointState,
    keep: usize,
) -> Result<PathBuf> {
    let dir = run.join("checkpoints");
    let name = checkpoint_name(st.iterations);
    let tmp = dir.join(format!(".{name}.tmp"));
    let fin = dir.join(&name);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let model_bytes = model
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("serialising the model: {e:?}"))?;
    let optim_bytes = optim
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("serialising the optimiser: {e:?}"))?;
    let write = |file: &str, bytes: &[u8]| {
        let p = tmp.join(file);
        write_atomic(&p, bytes).with_context(|| format!("writing {}", p.display()))
    };
    write("model.bin", &model_bytes)?;
    write("optim.bin", &optim_bytes)?;
    write(
        "state.json",
        &serde_json::to_vec_pretty(st).expect("state serialises"),
    )?;
    if fin.exists() {
        std::fs::remove_dir_all(&fin).with_context(|| format!("replacing {}", fin.display()))?;
    }
    std::fs::rename(&tmp, &fin).with_context(|| format!("renaming to {}", fin.display()))?;
    let mut all = checkpoints(run)?;
    all.sort();
    while all.len() > keep.max(1) {
        let (_, old) = all.remove(0);
        std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
    }
    Ok(fin)
}

fn copy_as_best(run: &Path, from: &Path) -> Result<()> {
    let tmp = run.join(".best.tmp");
    let best = run.join("best");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    for f in ["model.bin", "optim.bin", "state.json"] {
        std::fs::copy(from.join(f), tmp.join(f))
            .with_context(|| format!("copying {} to {}", from.join(f).display(), tmp.display()))?;
    }
    if best.exists() {
        std::fs::remove_dir_all(&best)?;
    }
    std::fs::rename(&tmp, &best).with_context(|| format!("renaming to {}", best.display()))?;
    Ok(())
}

/// Finished checkpoints of a run, by iteration.
fn checkpoints(run: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let dir = run.join("checkpoints");
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(out);
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(n) = name.strip_prefix("iter-").and_then(|v| v.parse().ok()) {
            out.push((n, e.path()));
        }
    }
    Ok(out)
}

/// The newest checkpoint and its state, if there is one.
pub fn latest_checkpoint(run: &Path) -> Result<Option<(PathBuf, CheckpointState)>> {
    let mut all = checkpoints(run)?;
    all.sort();
    let Some((_, dir)) = all.pop() else {
        return Ok(None);
    };
    let p = dir.join("state.json");
    let st: CheckpointState = serde_json::from_slice(
        &std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?,
    )
    .with_context(|| format!("{}: not a checkpoint state", p.display()))?;
    Ok(Some((dir, st)))
}

/// Loads a checkpoint's model and optimiser state into freshly built ones (which fixes the
/// architecture: a checkpoint of another one is an error naming the tensor).
pub fn load_checkpoint(
    dir: &Path,
    model: Net,
    optim: ModuleOptimizer,
) -> Result<(Net, ModuleOptimizer)> {
    let read = |f: &str| {
        let p = dir.join(f);
        std::fs::read(&p).with_context(|| format!("reading {}", p.display()))
    };
    let record = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(read(
        "model.bin",
    )?))
    .map_err(|e| anyhow::anyhow!("{}: not a model checkpoint: {e:?}", dir.display()))?;
    let model = model.try_load_record(record).map_err(|e| {
        anyhow::anyhow!(
            "{}: checkpoint does not fit this model: {e:?}",
            dir.display()
        )
    })?;
    let optim = optim
        .from_bytes(burn::tensor::Bytes::from_bytes_vec(read("optim.bin")?))
        .map_err(|e| anyhow::anyhow!("{}: bad optimiser state: {e:?}", dir.display()))?;
    Ok((model, optim))
}

/// Temporary folders of checkpoint writes a crash interrupted.
fn remove_temp_dirs(run: &Path) -> Result<()> {
    for dir in [run.to_path_buf(), run.join("checkpoints")] {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.ends_with(".tmp") && e.path().is_dir() {
                std::fs::remove_dir_all(e.path())
                    .with_context(|| format!("removing {}", e.path().display()))?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::VggConfig;
    use deepfly_core::target::TARGET_LEN;

    /// Splitting a batch between two devices gives the whole batch's loss and gradient: the
    /// parts' losses are scaled by their share and their gradients summed. Checked on a tiny
    /// VGG (no batch norm, whose per-part statistics would differ by design) against one
    /// device, on two handles of the CPU device.
    #[test]
    fn data_parallel_gradients_equal_the_whole_batch() {
        let dev = Device::flex().autodiff();
        dev.seed(3);
        let net = Net::Vgg(
            VggConfig::new()
                .with_groups(vec![1, 1])
                .with_channels(vec![4, 4])
                .with_hidden(8)
                .init(&dev)
                .unwrap(),
        );
        let (h, w) = (16, 24);
        let n = 5;
        let batch = Batch {
            input: (0..n * h * w)
                .map(|i| ((i * 37) % 101) as f32 / 101.0)
                .collect(),
            targets: (0..n * TARGET_LEN)
                .map(|i| ((i * 13) % 7) as f32 / 7.0)
                .collect(),
            counts: vec![1; n],
            n,
        };
        let (l1, g1) = gradients(
            &net,
            &batch,
            Head::Boxes,
            std::slice::from_ref(&dev),
            (h, w),
        )
        .unwrap();
        let two = [dev.clone(), Device::flex().autodiff()];
        let (l2, g2) = gradients(&net, &batch, Head::Boxes, &two, (h, w)).unwrap();
        assert!((l1 - l2).abs() <= 1e-5 * l1.abs(), "loss {l1} vs {l2}");
        let Net::Vgg(v) = &net else { unreachable!() };
        fn flat<const D: usize>(g: &GradientsParams, id: burn::module::ParamId) -> Vec<f32> {
            g.get::<D>(id)
                .expect("a gradient")
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        }
        let pairs = [
            (
                flat::<2>(&g1, v.fc3.weight.id),
                flat::<2>(&g2, v.fc3.weight.id),
            ),
            (
                flat::<2>(&g1, v.fc1.weight.id),
                flat::<2>(&g2, v.fc1.weight.id),
            ),
            (
                flat::<4>(&g1, v.convs[0].weight.id),
                flat::<4>(&g2, v.convs[0].weight.id),
            ),
        ];
        for (a, b) in &pairs {
            assert_eq!(a.len(), b.len());
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
            // Not vacuous: the gradients are not all zero.
            assert!(scale > 1e-6, "zero gradient");
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-4 * scale, "gradient {x} vs {y}");
            }
        }
    }
}
