//! `make bench`: the paper's 51-layer ResNet (§4.1, ResNetConfig defaults) at 640x368 —
//! forward latency at batch 1 and the training step at batch 6 (Euclidean loss, SGD with
//! momentum and weight decay, §4.3) — on Burn's backend `BENCH_DEVICE` (default `flex`, the
//! fast CPU one), against PyTorch CPU with 2 threads (bench/model_torch.py, same network; on
//! the device BENCH_TORCH_DEVICE names, `cuda` in bench/gpu.sh's GPU run) in the same run,
//! rounds interleaved so that both see the same load on this shared machine.
//! Medians over every timed pass; BENCH_ROUNDS rounds (default 2) of BENCH_FORWARDS forward
//! passes (default 5) and BENCH_STEPS steps (default 3) each, after one warm-up of each.
//! dfinfer's lean runtime runs the same exported weights in a child process, like PyTorch.
//! Writes target/bench/model.json and target/bench/model.md.

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use deepfly_train::model::{Net, ResNetConfig, trainable_parameter_count};
use deepfly_train::train::{TrainSpec, device, optimiser};
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The repository: the working directory when it is a checkout's root (a bench binary carried
/// to another machine, as bench/gpu.sh runs it), else where this bench was built (`cargo
/// bench` runs it in crates/train).
fn repo_root() -> std::path::PathBuf {
    let here = std::env::current_dir().unwrap_or_default();
    if here.join("bench/model_torch.py").is_file() {
        here
    } else {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// Set in the child process that times the lean runtime (see [`lean_child`]).
const LEAN_CHILD: &str = "DEEPFLY_BENCH_LEAN_CHILD";

/// The lean runtime timed in a process of its own, as PyTorch is: in the bench's own process
/// it would run after Burn's training steps, among Burn's worker threads and its heap (there
/// it measured 21–22 ms against 14–16 ms alone on an AVX-512 machine). Arguments: weights,
/// input (little-endian f32), forward passes; prints one JSON line `{"forward_ms": [..]}`
/// after one untimed pass, as the others had their warm-up.
fn lean_child(spec: &str) {
    let mut it = spec.split('\n');
    let (weights, input, n) = (
        it.next().expect("weights"),
        it.next().expect("input"),
        it.next()
            .and_then(|v| v.parse::<usize>().ok())
            .expect("passes"),
    );
    let bytes = std::fs::read(input).expect("reading the input");
    let x: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let mut lean =
        deepfly_infer::net::Network::load(std::path::Path::new(weights)).expect("lean load");
    let _ = lean.forward(&x).expect("lean forward");
    let ms: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            let _ = lean.forward(&x).expect("lean forward");
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    println!("{}", serde_json::json!({ "forward_ms": ms }));
}

fn main() {
    if let Ok(spec) = std::env::var(LEAN_CHILD) {
        lean_child(&spec);
        return;
    }
    let (rounds, forwards, steps) = (
        env("BENCH_ROUNDS", 2),
        env("BENCH_FORWARDS", 5),
        env("BENCH_STEPS", 3),
    );
    let backend = std::env::var("BENCH_DEVICE").unwrap_or_else(|_| "flex".into());
    let dev = device(&backend).expect("BENCH_DEVICE names a backend built in");
    let ad = dev.clone().autodiff();
    let cfg = ResNetConfig::new();
    let (h, w) = (cfg.height, cfg.width);
    dev.seed(0);
    let model_spec = deepfly_core::model::ModelSpec::default();
    let net_enum = Net::ResNet(cfg.init(&dev).expect("the paper's network"));
    let params = trainable_parameter_count(&net_enum);
    let Net::ResNet(net) = net_enum.clone() else {
        unreachable!()
    };
    let x1 = Tensor::<4>::random([1, 1, h, w], burn::tensor::Distribution::Default, &dev);

    let mut train_net = cfg.init(&ad).expect("the paper's network");
    let spec = TrainSpec::default();
    let mut optim = optimiser(&spec);
    let x6 = Tensor::<4>::random([6, 1, h, w], burn::tensor::Distribution::Default, &ad);
    let t6 = Tensor::<2>::random([6, 12], burn::tensor::Distribution::Default, &ad);
    let mut step = |net: deepfly_train::model::ResNet| {
        let l = (net.forward(x6.clone()) - t6.clone())
            .powi_scalar(2)
            .sum()
            .div_scalar(12.0);
        let grads = GradientsParams::from_grads(l.backward(), &net);
        optim.step(1e-6, net, grads)
    };
    let sync = |t: Tensor<2>| {
        // Reading the result back waits for the backend (asynchronous on GPUs).
        let _ = t.into_data();
    };

    // Warm-up (allocations, kernels, GPU shader compilation).
    sync(net.forward(x1.clone()));
    train_net = step(train_net);
    sync(train_net.valid().forward(x1.clone()));

    // dfinfer's lean runtime (no Burn) on the same weights.
    let tmp = tempfile::tempdir().expect("a temp folder");
    let weights = tmp.path().join("paper.safetensors");
    deepfly_train::export::export_net(
        &net_enum,
        &model_spec,
        Default::default(),
        Default::default(),
        &weights,
        "bench",
    )
    .expect("export");
    let mut lean = deepfly_infer::net::Network::load(&weights).expect("lean load");
    let x1_values: Vec<f32> = x1
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 input");
    let burn_out: Vec<f32> = net
        .forward(x1.clone())
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32");
    let lean_out = lean.forward(&x1_values).expect("lean forward");
    let parity = burn_out
        .iter()
        .zip(&lean_out)
        .map(|(a, b)| (a - b).abs() / (1.0 + a.abs()))
        .fold(0f32, f32::max);
    let mut lf = vec![];
    // The same input for PyTorch (little-endian f32), which runs the same exported weights.
    let input_file = tmp.path().join("input.f32");
    let bytes: Vec<u8> = x1_values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&input_file, bytes).expect("writing the input");

    let script = repo_root().join("bench/model_torch.py");
    let (mut bf, mut bs, mut tf, mut ts) = (vec![], vec![], vec![], vec![]);
    let mut torch: Option<serde_json::Value> = None;
    for round in 0..rounds {
        eprintln!("round {}/{rounds}: burn {backend}", round + 1);
        for _ in 0..forwards {
            let t = Instant::now();
            sync(net.forward(x1.clone()));
            bf.push(t.elapsed().as_secs_f64() * 1e3);
        }
        for _ in 0..steps {
            let t = Instant::now();
            train_net = step(train_net);
            // The step is done once its new weights exist; fetch one to wait on GPUs.
            let _ = train_net.fc2.bias.as_ref().map(|b| b.val().into_data());
            bs.push(t.elapsed().as_secs_f64() * 1e3);
        }
        eprintln!("round {}/{rounds}: pytorch", round + 1);
        let out = std::process::Command::new("python3")
            .arg(&script)
            .args([forwards.to_string(), steps.to_string(), "2".into()])
            .arg(&weights)
            .arg(&input_file)
            .output();
        match out {
            Ok(o) if o.status.success() => {
                if let Some(v) = String::from_utf8_lossy(&o.stdout)
                    .lines()
                    .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                {
                    let nums = |k: &str| -> Vec<f64> {
                        v[k].as_array()
                            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                            .unwrap_or_default()
                    };
                    tf.extend(nums("forward_ms"));
                    ts.extend(nums("step_ms"));
                    torch = Some(v);
                }
            }
            Ok(o) => eprintln!(
                "PyTorch peer failed: {}",
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => eprintln!("PyTorch peer not run: {e}"),
        }
        // dfinfer's lean runtime last in the round, in a process of its own (`lean_child`).
        eprintln!("round {}/{rounds}: lean", round + 1);
        let child = std::env::current_exe().and_then(|exe| {
            std::process::Command::new(exe)
                .env(
                    LEAN_CHILD,
                    format!(
                        "{}\n{}\n{forwards}",
                        weights.display(),
                        input_file.display()
                    ),
                )
                .output()
        });
        match child {
            Ok(o) if o.status.success() => lf.extend(
                String::from_utf8_lossy(&o.stdout)
                    .lines()
                    .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                    .and_then(|v| {
                        v["forward_ms"]
                            .as_array()
                            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect::<Vec<_>>())
                    })
                    .unwrap_or_default(),
            ),
            Ok(o) => eprintln!(
                "lean runtime child failed: {}",
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => eprintln!("lean runtime child not run: {e}"),
        }
    }
    let (bf, bs, tf, ts, lf) = (median(bf), median(bs), median(tf), median(ts), median(lf));
    // PyTorch on the exported weights against the lean runtime (relative to 1 + |PyTorch's|).
    let torch_parity = torch.as_ref().and_then(|v| {
        let t: Vec<f64> = v["outputs"]
            .as_array()?
            .iter()
            .filter_map(|x| x.as_f64())
            .collect();
        (t.len() == lean_out.len()).then(|| {
            t.iter()
                .zip(&lean_out)
                .map(|(t, l)| (t - *l as f64).abs() / (1.0 + t.abs()))
                .fold(0f64, f64::max)
        })
    });
    // The peer on a GPU (BENCH_TORCH_DEVICE=cuda, bench/gpu.sh).
    let on_gpu = torch
        .as_ref()
        .and_then(|v| v["device"].as_str())
        .is_some_and(|d| d.starts_with("cuda"));
    if let Some(d) = torch_parity {
        // On a GPU, cuDNN's convolution algorithms may sum in other orders than the CPU
        // kernels (not yet measured there): a looser bound, still far below what another
        // architecture or misplaced weights would give.
        let bound = if on_gpu { 1e-3 } else { 1e-4 };
        assert!(
            d < bound,
            "PyTorch on the exported weights differs from the lean runtime by {d:e}"
        );
    }
    let torch_params = torch.as_ref().and_then(|v| v["parameters"].as_u64());
    if let Some(p) = torch_params {
        assert_eq!(
            p as usize, params,
            "PyTorch's network has another parameter count: not the same architecture"
        );
    }
    let ratio = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| a / b);
    let ips = |ms: Option<f64>| ms.map(|m| 6.0 / (m / 1e3));
    let report = serde_json::json!({
        "network": "ResNet-51 (paper §4.1), 640x368, ResNetConfig defaults",
        "trainable_parameters": params,
        "burn": {
            "backend": backend,
            "forward_batch1_ms": bf,
            "step_batch6_ms": bs,
            "train_images_per_s": ips(bs),
        },
        "pytorch": torch.as_ref().map(|v| serde_json::json!({
            "version": v["torch"],
            "device": v["device"],
            "threads": v["threads"],
            "forward_batch1_ms": tf,
            "step_batch6_ms": ts,
            "train_images_per_s": ips(ts),
        })),
        "lean": {
            "forward_batch1_ms": lf,
            "convolutions": deepfly_infer::net::Network::convolutions(),
            "max_relative_difference_to_burn": parity,
            "max_relative_difference_to_pytorch": torch_parity,
        },
        "ratio_forward": ratio(bf, tf),
        "ratio_lean_forward": ratio(lf, tf),
        "target_ratio_lean_forward": 0.3,
        "ratio_step": ratio(bs, ts),
        "target_ratio_step": 1.5,
        "rounds": rounds,
        "forwards_per_round": forwards,
        "steps_per_round": steps,
    });
    let dir = repo_root().join("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("model.json"),
        serde_json::to_string_pretty(&report).unwrap(),
    )
    .unwrap();
    let f = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.1}"));
    let r = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.2}x"));
    let conv = deepfly_infer::net::Network::convolutions();
    let md = format!(
        "# ResNet-51 at 640x368 ({params} trainable parameters)\n\n\
         Medians of {n_f} forward passes and {n_s} training steps per side, {rounds} interleaved \
         rounds. Burn 0.22.1 backend `{backend}`; PyTorch {tv} {td}.\n\n\
         | | Burn | PyTorch | Burn / PyTorch |\n|---|---|---|---|\n\
         | forward, batch 1 (ms) | {} | {} | {} |\n\
         | training step, batch 6 (ms) | {} | {} | {} |\n\
         | training images/s | {} | {} | |\n\n\
         dfinfer's lean runtime (no Burn; batch norm folded, {conv}; in a process of its own, \
         as PyTorch), same weights: forward, batch 1 {} ms, {} of PyTorch's (largest difference to Burn's outputs, relative to 1 + |Burn's|, {parity:.1e}; \
         to PyTorch's on the same exported weights, {tp}).\n\n\
         {targets}\n",
        f(bf),
        f(tf),
        r(ratio(bf, tf)),
        f(bs),
        f(ts),
        r(ratio(bs, ts)),
        f(ips(bs)),
        f(ips(ts)),
        f(lf),
        r(ratio(lf, tf)),
        n_f = forwards * rounds,
        n_s = steps * rounds,
        tp = torch_parity.map_or("not run".to_string(), |d| format!("{d:.1e}")),
        tv = torch.as_ref().map_or("(not run)".to_string(), |v| {
            v["torch"].as_str().unwrap_or("(unnamed)").to_string()
        }),
        // The CPU run's targets; beside a GPU peer the lean runtime (CPU) ratio means little.
        targets = if on_gpu {
            "PyTorch ran on the GPU and the lean runtime on the CPU: the targets (training \
             step within 1.5x of PyTorch, lean forward at most 0.3x) are the CPU run's."
        } else {
            "Targets: training step within 1.5x of PyTorch; lean forward at most 0.3x PyTorch's."
        },
        // The peer's device as it reported it (BENCH_TORCH_DEVICE; cpu before it said).
        td = match torch.as_ref().and_then(|v| v["device"].as_str()) {
            Some(d) if d.starts_with("cuda") => format!("on `{d}` (float32, no TF32)"),
            _ => "CPU, 2 threads".to_string(),
        },
    );
    std::fs::write(dir.join("model.md"), &md).unwrap();
    println!("{md}");
}
