//! The shipped model (models/demo.safetensors + demo.json, made by `make model`; see
//! models/README.md) reads back into Burn and has learnt something real: on
//! datasets/sample — 26 labelled maps of worlds it never saw (synth seed 8; it was trained
//! on seed 11) — its loss is well below that of the best constant prediction for those very
//! maps (their own mean target, computed here from the labels) — and so it is on the mirror
//! images of those maps.

use burn::prelude::*;
use deepfly_core::augment::{Augmentation, mirror_boxes};
use deepfly_core::dataset::Dataset;
use deepfly_core::target::{TARGET_LEN, decode, encode};
use deepfly_core::waypoint::{Waypoint, choose_waypoint};
use deepfly_train::eval::evaluate;
use deepfly_train::export::import;
use deepfly_train::train::TrainConfig;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

/// The best constant prediction for `targets` (their mean) and its loss, Σ(t − mean)² / 2 per
/// map.
fn best_constant(targets: &[[f32; TARGET_LEN]]) -> ([f64; TARGET_LEN], f64) {
    let mut mean = [0f64; TARGET_LEN];
    for t in targets {
        for (m, &v) in mean.iter_mut().zip(t) {
            *m += v as f64 / targets.len() as f64;
        }
    }
    let loss = targets
        .iter()
        .map(|t| {
            t.iter()
                .zip(&mean)
                .map(|(&v, m)| (v as f64 - m).powi(2))
                .sum::<f64>()
                / 2.0
        })
        .sum::<f64>()
        / targets.len() as f64;
    (mean, loss)
}

#[test]
fn shipped_model_beats_every_constant_on_unseen_maps() {
    let dev = Device::flex();
    let (side, net) = import(&repo().join("models/demo.safetensors"), &dev).unwrap();
    assert!(
        std::fs::metadata(repo().join("models/demo.safetensors"))
            .unwrap()
            .len()
            < 5 << 20,
        "models/ must stay under 5 MB"
    );
    let cfg = TrainConfig {
        model: side.model.clone(),
        target: side.target,
        ..TrainConfig::default()
    };
    let ds = Dataset::open(repo().join("datasets/sample")).unwrap();
    let ids: Vec<String> = ds.answered(None).iter().map(|s| s.id.clone()).collect();
    assert_eq!(ids.len(), 26);
    let (stats, _) = evaluate(&net, &ds, &cfg, &ids, &dev).unwrap();

    // The best constant: the maps' own mean target; its loss Σ(t − mean)² / 2 per map.
    let targets: Vec<[f32; TARGET_LEN]> = ids
        .iter()
        .map(|id| {
            ds.example(id, &cfg.target, &Augmentation::default())
                .unwrap()
                .target
        })
        .collect();
    let (mean, constant_loss) = best_constant(&targets);
    // Measured: 0.202 against 0.370 (models/README.md).
    assert!(
        stats.loss < 0.8 * constant_loss,
        "loss {} vs best constant {constant_loss}",
        stats.loss
    );
    // The mirror images of the same maps, against their mirrored labels (training mirrored
    // half its maps, §4.3): as well predicted, and as far below their own best constant.
    let frame = ds.size();
    let mirrored: Vec<[f32; TARGET_LEN]> = ids
        .iter()
        .map(|id| {
            let boxes = &ds.sample(id).expect("listed").label.boxes;
            encode(&mirror_boxes(boxes, frame.width), frame, cfg.target.units).unwrap()
        })
        .collect();
    let (_, mirrored_constant) = best_constant(&mirrored);
    // Measured: 0.190 against 0.370.
    assert!(
        stats.mirror_loss < 0.8 * mirrored_constant && stats.mirror_loss < 1.2 * stats.loss,
        "on the mirror images: loss {} vs best constant {mirrored_constant} (maps: {})",
        stats.mirror_loss,
        stats.loss
    );

    // Not asserted, printed: the constant's waypoint (the centre of its biggest decoded box)
    // succeeds nearly as often as the model's (0.577 against 0.692; models/README.md).
    let constant: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
    let constant_ok = ids
        .iter()
        .filter(|id| {
            let s = ds.sample(id).expect("listed");
            let frame = ds.size();
            let boxes = decode(&constant, frame, &cfg.target).unwrap().boxes();
            let truth = &s.label.boxes;
            match choose_waypoint(&boxes, frame) {
                Waypoint::NoNavigableSpace => truth.is_empty(),
                Waypoint::Target { pixel, .. } => truth.iter().any(|t| {
                    pixel.0 >= t.x0 && pixel.0 < t.x1 && pixel.1 >= t.y0 && pixel.1 < t.y1
                }),
            }
        })
        .count();
    println!(
        "waypoint success: model {:.3}, best constant {:.3}",
        stats.waypoint_success,
        constant_ok as f64 / ids.len() as f64
    );
}
