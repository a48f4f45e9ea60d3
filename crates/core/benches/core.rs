//! `make bench`: deepfly-core's hot paths, medians of repeated runs, with NumPy as the peer
//! for normalisation (the same formula, `bench/normalise_numpy.py`, timed in the same run).
//! Writes `target/bench/core.json` and `target/bench/core.md`.

use deepfly_core::boxes::{FrameSize, NavBox};
use deepfly_core::dataset::{CheckLevel, Dataset};
use deepfly_core::disparity::{DisparityMap, NormaliseConfig, normalise};
use deepfly_core::target::{TargetConfig, TargetUnits, decode, encode};
use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

fn median_ms<F: FnMut()>(runs: usize, mut f: F) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out_dir = root.join("target/bench");
    std::fs::create_dir_all(&out_dir).unwrap();
    let size = FrameSize::PAPER;
    // A 640x368 map like the sample's: ramp ground, poles, holes.
    let data: Vec<f32> = (0..size.width * size.height)
        .map(|i| {
            let (x, y) = (i % size.width, i / size.width);
            if (x * 7 + y * 13) % 997 == 0 {
                f32::INFINITY
            } else if x % 97 < 12 {
                40.0
            } else {
                2.0 + 0.1 * y as f32
            }
        })
        .collect();
    let map = DisparityMap::new(size, data.clone()).unwrap();
    let cfg = NormaliseConfig::default();
    let ours_ms = median_ms(51, || {
        black_box(normalise(black_box(&map), &cfg));
    });
    let ours_sum: u64 = normalise(&map, &cfg)
        .as_raw()
        .iter()
        .map(|&v| v as u64)
        .sum();

    // The peer, in the same run.
    let raw = out_dir.join("disparity.f32");
    std::fs::write(
        &raw,
        data.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    let peer = std::process::Command::new("python3")
        .arg(root.join("bench/normalise_numpy.py"))
        .args([
            raw.to_str().unwrap(),
            &size.height.to_string(),
            &size.width.to_string(),
            "51",
        ])
        .output();
    let (numpy_ms, numpy_sum) = match peer {
        Ok(o) if o.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            (v["median_ms"].as_f64(), v["sum"].as_u64())
        }
        Ok(o) => {
            eprintln!("numpy peer failed: {}", String::from_utf8_lossy(&o.stderr));
            (None, None)
        }
        Err(e) => {
            eprintln!("numpy peer not run: {e}");
            (None, None)
        }
    };

    let boxes = [
        NavBox::new(10.0, 20.0, 110.0, 120.0, size).unwrap(),
        NavBox::new(400.0, 40.0, 600.0, 140.0, size).unwrap(),
    ];
    let tcfg = TargetConfig::default();
    let codec_ms = median_ms(21, || {
        for _ in 0..10_000 {
            let t = encode(black_box(&boxes), size, TargetUnits::Pixels).unwrap();
            black_box(decode(&t, size, &tcfg).unwrap().check_order().is_ok());
        }
    });
    let sample = root.join("datasets/sample");
    let open_ms = median_ms(11, || {
        black_box(Dataset::open(&sample).unwrap());
    });
    let full_ms = median_ms(5, || {
        black_box(Dataset::check(&sample, CheckLevel::Full));
    });
    let n = Dataset::open(&sample).unwrap().samples().len();

    let report = serde_json::json!({
        "machine": { "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) },
        "normalise_640x368": {
            "deepfly_ms": ours_ms, "numpy_ms": numpy_ms,
            "ratio_numpy_over_deepfly": numpy_ms.map(|p| p / ours_ms),
            "same_output": numpy_sum.map(|s| s == ours_sum),
        },
        "encode_decode_check_us": codec_ms * 1e3 / 10_000.0,
        "dataset_open_ms_per_map": open_ms / n as f64,
        "dataset_full_check_ms_per_map": full_ms / n as f64,
        "sample_maps": n,
    });
    std::fs::write(
        out_dir.join("core.json"),
        serde_json::to_string_pretty(&report).unwrap(),
    )
    .unwrap();
    let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
    let md = format!(
        "# deepfly-core bench\n\nMedians of repeated runs; the peer ran in the same process run.\n\n\
         | what | deepfly | peer | peer / deepfly |\n|---|---|---|---|\n\
         | normalise 640x368 (ms) | {ours_ms:.3} | NumPy {} | {} |\n\
         | encode + decode + order check (µs) | {:.3} | | |\n\
         | Dataset::open, per map (ms) | {:.3} | | |\n\
         | full check (decode every PNG), per map (ms) | {:.3} | | |\n\n\
         NumPy output identical: {}\n",
        fmt(numpy_ms),
        fmt(numpy_ms.map(|p| p / ours_ms)),
        codec_ms * 1e3 / 10_000.0,
        open_ms / n as f64,
        full_ms / n as f64,
        numpy_sum.map_or("not run".to_string(), |s| (s == ours_sum).to_string()),
    );
    std::fs::write(out_dir.join("core.md"), &md).unwrap();
    print!("{md}");
}
