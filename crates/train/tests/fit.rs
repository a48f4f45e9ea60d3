//! dftrain fit end to end on the small config: learning is real (overfitting a dozen maps;
//! with mirroring, their mirror images too),
//! a resumed run continues where it stopped, bad input is a clear error.

use deepfly_core::dataset::{Dataset, DatasetWriter, Provenance};
use deepfly_train::fit::{FitArgs, fit, latest_checkpoint};
use std::fs;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

/// The first `n` labelled maps of datasets/sample as a dataset of their own (all "train",
/// the last two also "val").
fn subset(root: &Path, n: usize) -> PathBuf {
    let src = Dataset::open(repo().join("datasets/sample")).unwrap();
    let out = root.join("ds");
    let mut w = DatasetWriter::create(
        &out,
        "subset",
        src.size(),
        false,
        Provenance::source("test"),
    )
    .unwrap();
    for (i, s) in src.answered(None).iter().take(n).enumerate() {
        let map = src.load_map(&s.id).unwrap();
        let split = if i + 2 >= n { "val" } else { "train" };
        w.add(&s.id, split, &map, None, &s.label).unwrap();
    }
    w.finish().unwrap();
    out
}

/// configs/small.toml pointed at `ds`, with changes.
fn config(root: &Path, ds: &Path, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = fs::read_to_string(repo().join("configs/small.toml")).unwrap();
    text = text.replace(
        "dataset = \"datasets/sample\"",
        &format!("dataset = \"{}\"", ds.display()),
    );
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    let p = root.join("cfg.toml");
    fs::write(&p, text).unwrap();
    p
}

/// The small config fitted to the dozen training maps of a 14-map subset: one batch holds
/// them all, no smoothing, no weight decay, no rate step; mirrored at random with
/// probability `mirror`. Returns the run folder, the fit's report, and `dftrain eval` of its
/// last checkpoint on those maps with the best constant's loss for them.
fn fit_a_dozen(
    dir: &Path,
    mirror: &str,
    iterations: usize,
) -> (
    PathBuf,
    deepfly_train::fit::FitReport,
    deepfly_train::eval::EvalStats,
    f64,
) {
    let ds = subset(dir, 14);
    let iterations = format!("iterations = {iterations}");
    let mirror = format!("mirror_probability = {mirror}");
    let cfg = config(
        dir,
        &ds,
        &[
            ("iterations = 300", &iterations),
            ("batch = 6", "batch = 12"),
            ("base_lr = 0.01", "base_lr = 0.003"),
            ("mirror_probability = 0.5", &mirror),
            ("smooth_probability = 0.5", "smooth_probability = 0.0"),
            ("step = 200", "step = 1000"),
            ("weight_decay = 0.0001", "weight_decay = 0.0"),
        ],
    );
    let run = dir.join("run");
    let r = fit(&FitArgs {
        config: Some(&cfg),
        run: &run,
        resume: false,
        stop_at: None,
    })
    .unwrap();
    let e = deepfly_train::export::eval(
        &run,
        None,
        Some("train"),
        deepfly_train::export::Which::Last,
        None,
    )
    .unwrap();
    let constant = e.best_constant_loss.unwrap();
    (run, r, e.model, constant)
}

/// Overfitting 12 maps without augmentation (and without weight decay or a rate step) drives
/// the training loss near zero: the network, the loss and the optimiser really learn.
#[test]
fn overfits_a_dozen_maps() {
    let dir = tempfile::tempdir().unwrap();
    let (run, r, m, constant) = fit_a_dozen(dir.path(), "0.0", 400);
    let (first, last) = (r.first_loss.unwrap(), r.last_loss.unwrap());
    // The last loss within 2 % of the first (5.5 from the He-initialised network). One batch
    // holds the dozen maps, so batch norm's statistics are the same at every step and this is
    // plain gradient descent; with batches of 6 at rate 0.01 the loss levelled off at 0.14
    // (2.4 % of the first) on an AMD Zen 3 and below 2 % on an AVX-512 machine, whose
    // kernels round differently. Here: 0.031 after 400 steps (0.6 %), still falling.
    assert!(last < 0.02 * first, "loss {first} → {last}");
    let csv = fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert!(csv.starts_with("iteration,phase,lr,loss"));
    assert_eq!(latest_checkpoint(&run).unwrap().unwrap().1.iterations, 400);
    assert!(run.join("best/model.bin").exists());
    // The curves are redrawn at each checkpoint: a PNG of the plot's size.
    let png = image::open(run.join("curves.png")).unwrap();
    assert_eq!(
        (png.width(), png.height()),
        deepfly_train::plot::SIZE,
        "curves.png"
    );
    // Never shown a mirrored map, the network has learnt these maps as they are, and the
    // mirrored ones worse than a constant would: the control for
    // `mirroring_teaches_mirrored_maps` (measured: 0.014 on the maps and 0.54 on their mirror
    // images, 0.031 and 1.01 in another run; best constant 0.24).
    eprintln!(
        "without mirroring: loss {:.4} on the maps, {:.4} on their mirror images (best constant {constant:.4})",
        m.loss, m.mirror_loss
    );
    assert!(
        m.mirror_loss > constant && m.mirror_loss > 10.0 * m.loss,
        "loss {} on the maps, {} on their mirror images, best constant {constant}",
        m.loss,
        m.mirror_loss
    );
}

/// Training with mirroring (§4.3) teaches the network mirrored maps: fitted to a dozen maps,
/// each drawn mirrored or not at random, it predicts the mirrored labels of the mirrored maps
/// as well as the labels of the maps (`mirror_loss` of `dftrain eval` against `loss`, both far
/// below the best constant), where the same run without mirroring does worse on them than a
/// constant (`overfits_a_dozen_maps`). With both errors small, the prediction on a mirrored
/// map is the mirror of the prediction on the map (each is close to the same mirrored labels).
#[test]
fn mirroring_teaches_mirrored_maps() {
    let dir = tempfile::tempdir().unwrap();
    let (_, _, m, constant) = fit_a_dozen(dir.path(), "0.5", 600);
    eprintln!(
        "loss {:.4} on the maps, {:.4} on their mirror images (best constant {constant:.4}); \
         mirror IoU {:.3} (unmirrored {:.3})",
        m.loss, m.mirror_loss, m.mirror_iou, m.mirror_iou_unmirrored
    );
    // Measured in four runs (600-700 steps; two fits at once in one process change the
    // kernels' summation order, and so the path): 0.040 and 0.035, 0.0098 and 0.015, 0.038
    // and 0.034, 0.045 and 0.037, against a best constant of 0.24 (the control: 0.54–1.01 on
    // the mirror images, 2.3–4.2 times the constant); on an AMD Zen 5 (AVX-512 kernels) 0.061
    // and 0.088. Near zero the ratio of the two is noisy, so each is also held against half
    // the constant, which the control misses by a factor of 4 or more. The decoded-box check
    // does not tell this network from a blind one here (mirror IoU 0.34–0.40 against
    // 0.33–0.47 unmirrored at this config's 4 px threshold): one slot decoded in one
    // prediction and not in the other scores 0 whatever the rest, so it measures the decoding
    // as much as the network.
    assert!(m.loss < 0.5 * constant, "loss {} vs {constant}", m.loss);
    assert!(
        m.mirror_loss < 0.5 * constant && m.mirror_loss < 3.0 * m.loss,
        "loss {} on the maps, {} on their mirror images, best constant {constant}",
        m.loss,
        m.mirror_loss
    );
}

/// A run stopped after 6 iterations and resumed to 12 logs the same losses for iterations
/// 7-12 as a run that went straight through (same batches, same augmentation, same state).
#[test]
fn resume_continues_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let ds = subset(dir.path(), 10);
    let cfg = config(
        dir.path(),
        &ds,
        &[
            ("iterations = 300", "iterations = 12"),
            ("log_every = 10", "log_every = 1"),
            ("checkpoint_every = 100", "checkpoint_every = 3"),
        ],
    );
    let straight = dir.path().join("straight");
    fit(&FitArgs {
        config: Some(&cfg),
        run: &straight,
        resume: false,
        stop_at: None,
    })
    .unwrap();
    let cut = dir.path().join("cut");
    fit(&FitArgs {
        config: Some(&cfg),
        run: &cut,
        resume: false,
        stop_at: Some(6),
    })
    .unwrap();
    let r = fit(&FitArgs {
        config: None,
        run: &cut,
        resume: true,
        stop_at: None,
    })
    .unwrap();
    assert_eq!(r.iterations, 12);
    let losses = |run: &Path| -> Vec<(u64, f64)> {
        fs::read_to_string(run.join("metrics.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (f[0].parse().unwrap(), f[3].parse().unwrap())
            })
            .collect()
    };
    let (a, b) = (losses(&straight), losses(&cut));
    assert_eq!(
        a.iter().map(|x| x.0).collect::<Vec<_>>(),
        (1..=12).collect::<Vec<_>>()
    );
    assert_eq!(a.len(), b.len(), "{b:?}");
    for ((ia, la), (ib, lb)) in a.iter().zip(&b) {
        assert_eq!(ia, ib);
        assert!(
            (la - lb).abs() <= 1e-4 * la.abs().max(1e-6),
            "iteration {ia}: {la} vs {lb}"
        );
    }
    // keep_last = 2: only the two newest checkpoints remain.
    let names: Vec<String> = fs::read_dir(cut.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

/// `train.device = "flex,flex"`: the data-parallel path (the batch split between two device
/// handles, gradients summed; equality with one device is a unit test in fit.rs) runs end to
/// end, lowers the loss and checkpoints.
#[test]
fn trains_on_two_devices() {
    let dir = tempfile::tempdir().unwrap();
    let ds = subset(dir.path(), 8);
    let cfg = config(
        dir.path(),
        &ds,
        &[
            ("iterations = 300", "iterations = 40"),
            ("device = \"flex\"", "device = \"flex,flex\""),
            ("mirror_probability = 0.5", "mirror_probability = 0.0"),
            ("smooth_probability = 0.5", "smooth_probability = 0.0"),
        ],
    );
    let run = dir.path().join("run");
    let r = fit(&FitArgs {
        config: Some(&cfg),
        run: &run,
        resume: false,
        stop_at: None,
    })
    .unwrap();
    assert_eq!(r.iterations, 40);
    let (first, last) = (r.first_loss.unwrap(), r.last_loss.unwrap());
    assert!(last < 0.5 * first, "loss {first} → {last}");
    assert_eq!(latest_checkpoint(&run).unwrap().unwrap().1.iterations, 40);
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let ds = subset(dir.path(), 4);
    let run = dir.path().join("run");
    let fit_cfg = |cfg: &Path| {
        fit(&FitArgs {
            config: Some(cfg),
            run: &run,
            resume: false,
            stop_at: Some(1),
        })
        .err()
        .map(|e| format!("{e:#}"))
        .unwrap_or_default()
    };
    let cfg = config(
        dir.path(),
        &ds,
        &[("hidden = 32", "hidden = 32\nwings = 2")],
    );
    let e = fit_cfg(&cfg);
    assert!(e.contains("wings"), "{e}");
    let cfg = config(dir.path(), &ds, &[("batch = 6", "batch = 0")]);
    assert!(fit_cfg(&cfg).contains("train.batch"));
    // A checkpoint of another architecture does not load into this one.
    let cfg = config(dir.path(), &ds, &[]);
    fit(&FitArgs {
        config: Some(&cfg),
        run: &run,
        resume: false,
        stop_at: Some(1),
    })
    .unwrap();
    let text = fs::read_to_string(run.join("config.toml")).unwrap();
    fs::write(
        run.join("config.toml"),
        text.replace("hidden = 32", "hidden = 48"),
    )
    .unwrap();
    let e = fit(&FitArgs {
        config: None,
        run: &run,
        resume: true,
        stop_at: None,
    })
    .err()
    .map(|e| format!("{e:#}"))
    .unwrap_or_default();
    assert!(e.contains("does not fit this model"), "{e}");
    // A new run into an existing run folder is refused.
    let e = fit_cfg(&cfg);
    assert!(e.contains("--resume"), "{e}");
}

/// The exported file is plain safetensors: Python's `safetensors` package (a third-party
/// reader) finds every tensor the sidecar lists, with its shape, as float32, and the same
/// numbers Burn holds (compared by their sum, computed here from the checkpoint).
#[test]
fn export_is_read_by_python_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    let ds = subset(dir.path(), 4);
    let cfg = config(dir.path(), &ds, &[]);
    let run = dir.path().join("run");
    fit(&FitArgs {
        config: Some(&cfg),
        run: &run,
        resume: false,
        stop_at: Some(2),
    })
    .unwrap();
    let out = dir.path().join("model.safetensors");
    let side =
        deepfly_train::export::export(&run, &out, deepfly_train::export::Which::Last).unwrap();
    assert_eq!(side.parameters, 20_412);
    assert!(
        side.tensors
            .iter()
            .any(|(n, s)| n == "fc2.weight" && s == &[32, 12])
    );
    // Baselines: on the training split itself the training mean is the best constant; on
    // other maps the maps' own mean can only do better (it minimises the squared error).
    let ev = |split| {
        deepfly_train::export::eval(
            &run,
            None,
            Some(split),
            deepfly_train::export::Which::Last,
            None,
        )
        .unwrap()
    };
    let (tr, va) = (ev("train"), ev("val"));
    let (a, b) = (
        tr.mean_baseline_loss.unwrap(),
        tr.best_constant_loss.unwrap(),
    );
    assert!((a - b).abs() <= 1e-9 * a, "{a} vs {b}");
    let (a, b) = (
        va.mean_baseline_loss.unwrap(),
        va.best_constant_loss.unwrap(),
    );
    assert!(b < a && b > 0.0, "{a} vs {b}");
    let (_, net, _, _) =
        deepfly_train::export::open_run(&run, deepfly_train::export::Which::Last).unwrap();
    // Read back into Burn (the inverse of export): the same outputs on the same input.
    {
        use burn::prelude::*;
        let dev = Device::flex();
        let (side2, back) = deepfly_train::export::import(&out, &dev).unwrap();
        assert_eq!(side2, side);
        let x = Tensor::<4>::from_data(
            TensorData::new(
                (0..92 * 160)
                    .map(|i| (i % 251) as f32 / 255.0)
                    .collect::<Vec<f32>>(),
                [1, 1, 92, 160],
            ),
            &dev,
        );
        let a: Vec<f32> = net.forward(x.clone()).into_data().try_to_vec().unwrap();
        let b: Vec<f32> = back.forward(x).into_data().try_to_vec().unwrap();
        assert_eq!(a, b);
        // Bad files: a clear error naming the file and the problem.
        let bytes = fs::read(&out).unwrap();
        let cut = dir.path().join("cut.safetensors");
        fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        fs::copy(out.with_extension("json"), cut.with_extension("json")).unwrap();
        let e = format!(
            "{:#}",
            deepfly_train::export::import(&cut, &dev).unwrap_err()
        );
        assert!(
            e.contains("cut.safetensors") && e.contains("not a safetensors file"),
            "{e}"
        );
        // A NaN as the second number of fc2.bias.
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let start =
            st.tensor("fc2.bias").unwrap().data().as_ptr() as usize - bytes.as_ptr() as usize;
        let mut nan = bytes.clone();
        nan[start + 4..start + 8].copy_from_slice(&f32::NAN.to_le_bytes());
        let bad = dir.path().join("nan.safetensors");
        fs::write(&bad, &nan).unwrap();
        fs::copy(out.with_extension("json"), bad.with_extension("json")).unwrap();
        let e = format!(
            "{:#}",
            deepfly_train::export::import(&bad, &dev).unwrap_err()
        );
        assert!(e.contains("fc2.bias has a non-finite value at 1"), "{e}");
        fs::remove_file(bad.with_extension("json")).unwrap();
        let e = format!(
            "{:#}",
            deepfly_train::export::import(&bad, &dev).unwrap_err()
        );
        assert!(e.contains("nan.json"), "{e}");
    }
    let total: f64 = {
        use burn::store::ModuleSnapshot;
        net.collect(None, None, true)
            .iter()
            .map(|t| {
                // Little-endian f32 bytes.
                let b = t.to_bytes().unwrap();
                b.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                    .sum::<f64>()
            })
            .sum()
    };
    let script = r#"
import json, sys
from safetensors.numpy import load_file
t = load_file(sys.argv[1])
side = json.load(open(sys.argv[2]))
want = {n: s for n, s in side["tensors"]}
assert set(t) == set(want), (sorted(set(t) ^ set(want)))[:5]
for n, a in t.items():
    assert list(a.shape) == want[n], (n, a.shape, want[n])
    assert str(a.dtype) == "float32", (n, a.dtype)
print(sum(float(a.astype("float64").sum()) for a in t.values()))
"#;
    let o = std::process::Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&out)
        .arg(out.with_extension("json"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    if stderr.contains("No module named 'safetensors'") {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have Python's safetensors (make test installs it)"
        );
        eprintln!("skipping: Python's safetensors is not installed (make test installs it)");
        return;
    }
    assert!(o.status.success(), "{stderr}");
    let py: f64 = String::from_utf8_lossy(&o.stdout).trim().parse().unwrap();
    assert!(
        (py - total).abs() <= 1e-6 * total.abs().max(1.0),
        "{py} vs {total}"
    );
}
