//! The training loop of `dftrain fit` (see [`crate::train`] for the run folder).

use crate::eval::{EvalStats, evaluate};
use crate::model::Net;
use crate::progress::Progress;
use crate::train::{TrainConfig, batch_ids, describe, device, load_batch, loss, optimiser};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use deepfly_core::atomic::write_atomic;
use deepfly_core::dataset::Dataset;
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

    let plain = device(&cfg.train.device)?;
    let ad = plain.clone().autodiff();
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
            let out = model.forward(batch.input_tensor(h, w, &ad));
            let l = loss(cfg.model.head, out, &batch, &ad);
            let lv = l.clone().into_scalar::<f32>() as f64;
            if !lv.is_finite() {
                bail!("loss is {lv} at iteration {i} (lr {lr:e}): training diverged");
            }
            let grads = GradientsParams::from_grads(l.backward(), &model);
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
