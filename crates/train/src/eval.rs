//! Evaluation of a network on labelled maps: loss, count accuracy, slot-wise IoU, the
//! order-failure rate (§6.1) and waypoint success — the centre of the biggest predicted box
//! lies inside a true navigable box (the paper's success criterion, §5), or both agree that
//! there is no navigable space.

use crate::model::Net;
use crate::train::{Batch, Head, TrainConfig, load_batch, loss};
use anyhow::Result;
use burn::prelude::*;
use deepfly_core::augment::mirror_boxes;
use deepfly_core::boxes::NavBox;
use deepfly_core::dataset::Dataset;
use deepfly_core::target::{TARGET_LEN, decode, encode};
use deepfly_core::waypoint::{Waypoint, choose_waypoint};
use serde::Serialize;

/// Scores over a set of maps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EvalStats {
    pub maps: usize,
    pub loss: f64,
    /// Predicted number of boxes equals the true number.
    pub count_accuracy: f64,
    /// Mean IoU of predicted and true boxes slot by slot, over true boxes (boxes head).
    pub slot_iou: f64,
    /// Predictions not in strictly left-to-right order (boxes head).
    pub order_failure_rate: f64,
    /// The waypoint of the prediction is a true navigable point (boxes head).
    pub waypoint_success: f64,
    /// Mirror equivariance (boxes head): mean slot-wise IoU between the prediction on the
    /// mirrored map and the mirrored prediction (both in left-to-right order; a slot filled in
    /// one and not the other scores 0, two empty predictions 1). Training mirrors maps
    /// (§4.3); an exactly equivariant network would score 1, but near-misses in the
    /// decoded count cost whole slots (see `mirror_iou_unmirrored`).
    pub mirror_iou: f64,
    /// The same against the prediction as it is, not mirrored back: a network blind to its
    /// input scores 1 here and an equivariant one scores below `mirror_iou` (scenes are not
    /// symmetric). Both depend on the decoding threshold: a slot decoded in one prediction
    /// and not in the other scores 0, so a network that did learn mirrored maps can still
    /// score `mirror_iou` below this (measured in `tests/fit.rs`); `mirror_loss` does not.
    pub mirror_iou_unmirrored: f64,
    /// The loss of the prediction on the mirrored map against the mirrored labels (boxes
    /// head): the same as `loss` for a network that learnt mirrored maps as well as the maps
    /// (what training with mirroring asks of it), higher for one that learnt a side. Unlike
    /// the IoUs it does not depend on the decoding threshold.
    pub mirror_loss: f64,
}

/// One map's prediction, for galleries.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub id: String,
    pub boxes: Vec<NavBox>,
    pub order_ok: bool,
    pub count: usize,
}

fn iou(a: &NavBox, b: &NavBox) -> f64 {
    let w = (a.x1.min(b.x1) - a.x0.max(b.x0)).max(0.0) as f64;
    let h = (a.y1.min(b.y1) - a.y0.max(b.y0)).max(0.0) as f64;
    let i = w * h;
    let u = a.area() as f64 + b.area() as f64 - i;
    if u > 0.0 { i / u } else { 0.0 }
}

/// Slot-wise IoU of `mirror(prediction)` and `prediction_of_mirror`, averaged over the
/// slots either fills; 1 when both are empty.
pub fn mirror_agreement(prediction: &[NavBox], of_mirror: &[NavBox], width: u32) -> f64 {
    slot_agreement(&mirror_boxes(prediction, width), of_mirror)
}

/// Slot-wise IoU of two box lists, averaged over the slots either fills; 1 when both are
/// empty.
fn slot_agreement(a: &[NavBox], b: &[NavBox]) -> f64 {
    let n = a.len().max(b.len());
    if n == 0 {
        return 1.0;
    }
    a.iter().zip(b).map(|(a, b)| iou(a, b)).sum::<f64>() / n as f64
}

/// Runs `net` (validation mode) over `ids` in batches and scores it.
pub fn evaluate(
    net: &Net,
    ds: &Dataset,
    cfg: &TrainConfig,
    ids: &[String],
    device: &Device,
) -> Result<(EvalStats, Vec<Prediction>)> {
    let (h, w) = (cfg.model.height, cfg.model.width);
    let frame = ds.size();
    let mut s = EvalStats::default();
    let (mut iou_sum, mut iou_n) = (0.0, 0usize);
    let mut preds = Vec::new();
    for chunk in ids.chunks(cfg.train.batch.max(1)) {
        let picks: Vec<(u64, u64, &str)> = chunk.iter().map(|id| (0, 0, id.as_str())).collect();
        let b: Batch = load_batch(ds, cfg, &picks, false)?;
        let input = b.input_tensor(h, w, device);
        let mirrored_out = match cfg.model.head {
            Head::Boxes => Some(net.forward(input.clone().flip([3]))),
            Head::Count => None,
        };
        let out = net.forward(input);
        let l = loss(cfg.model.head, out.clone(), &b, device).into_scalar::<f32>() as f64;
        s.loss += l * b.n as f64;
        if let Some(m) = &mirrored_out {
            // The mirrored labels as targets (deepfly-core's mirror and encoding).
            let mut targets = Vec::with_capacity(b.n * TARGET_LEN);
            for id in chunk {
                let boxes = &ds.sample(id).expect("listed").label.boxes;
                let t = encode(&mirror_boxes(boxes, frame.width), frame, cfg.target.units)
                    .map_err(|e| anyhow::anyhow!("sample {id}: {e}"))?;
                targets.extend_from_slice(&t);
            }
            let mb = Batch {
                input: Vec::new(),
                targets,
                counts: b.counts.clone(),
                n: b.n,
            };
            let l = loss(cfg.model.head, m.clone(), &mb, device).into_scalar::<f32>() as f64;
            s.mirror_loss += l * b.n as f64;
        }
        let values: Vec<f32> = out
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("network output: {e:?}"))?;
        let mirrored: Vec<f32> = match mirrored_out {
            Some(t) => t
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| anyhow::anyhow!("network output: {e:?}"))?,
            None => vec![],
        };
        let k = cfg.model.outputs();
        for (j, id) in chunk.iter().enumerate() {
            let row = &values[j * k..(j + 1) * k];
            let truth = &ds.sample(id).expect("listed").label.boxes;
            match cfg.model.head {
                Head::Count => {
                    let (best, _) =
                        row.iter()
                            .enumerate()
                            .fold(
                                (0, f32::NEG_INFINITY),
                                |a, (c, &v)| if v > a.1 { (c, v) } else { a },
                            );
                    s.count_accuracy += (best == truth.len()) as u8 as f64;
                    preds.push(Prediction {
                        id: id.clone(),
                        boxes: vec![],
                        order_ok: true,
                        count: best,
                    });
                }
                Head::Boxes => {
                    debug_assert_eq!(k, TARGET_LEN);
                    // Non-finite outputs are a failed prediction, not a crash.
                    let Ok(d) = decode(row, frame, &cfg.target) else {
                        s.order_failure_rate += 1.0;
                        continue;
                    };
                    let order_ok = d.check_order().is_ok();
                    s.order_failure_rate += (!order_ok) as u8 as f64;
                    let boxes = d.boxes();
                    if let Ok(m) = decode(&mirrored[j * k..(j + 1) * k], frame, &cfg.target) {
                        let m = m.boxes();
                        s.mirror_iou += mirror_agreement(&boxes, &m, frame.width);
                        s.mirror_iou_unmirrored += slot_agreement(&boxes, &m);
                    }
                    s.count_accuracy += (d.count() == truth.len()) as u8 as f64;
                    for (slot, t) in truth.iter().enumerate() {
                        iou_sum += d.slots[slot].map_or(0.0, |p| iou(&p, t));
                        iou_n += 1;
                    }
                    let ok = match choose_waypoint(&boxes, frame) {
                        Waypoint::NoNavigableSpace => truth.is_empty(),
                        Waypoint::Target { pixel, .. } => truth.iter().any(|t| {
                            pixel.0 >= t.x0 && pixel.0 < t.x1 && pixel.1 >= t.y0 && pixel.1 < t.y1
                        }),
                    };
                    s.waypoint_success += ok as u8 as f64;
                    preds.push(Prediction {
                        id: id.clone(),
                        count: boxes.len(),
                        boxes,
                        order_ok,
                    });
                }
            }
        }
        s.maps += b.n;
    }
    let n = s.maps.max(1) as f64;
    s.loss /= n;
    s.count_accuracy /= n;
    s.order_failure_rate /= n;
    s.waypoint_success /= n;
    s.mirror_iou /= n;
    s.mirror_iou_unmirrored /= n;
    s.mirror_loss /= n;
    s.slot_iou = if iou_n > 0 {
        iou_sum / iou_n as f64
    } else {
        0.0
    };
    Ok((s, preds))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x0: f32, y0: f32, x1: f32, y1: f32) -> NavBox {
        NavBox { x0, y0, x1, y1 }
    }

    /// Values by hand on a 100-pixel-wide map: x ↦ 100 − x.
    #[test]
    fn mirror_agreement_by_hand() {
        let p = [b(0., 0., 40., 50.)];
        assert_eq!(mirror_agreement(&p, &[b(60., 0., 100., 50.)], 100), 1.0);
        // Half the height: IoU 2000 / 4000.
        assert_eq!(mirror_agreement(&p, &[b(60., 0., 100., 25.)], 100), 0.5);
        assert_eq!(mirror_agreement(&p, &[], 100), 0.0);
        assert_eq!(mirror_agreement(&[], &[], 100), 1.0);
        // Two boxes mirror to [10–40, 70–90] (order reversed, then sorted left to right);
        // one matching box of two slots: 0.5.
        let two = [b(10., 0., 30., 10.), b(60., 0., 90., 10.)];
        assert_eq!(mirror_agreement(&two, &[b(10., 0., 40., 10.)], 100), 0.5);
        assert_eq!(
            mirror_agreement(&two, &[b(10., 0., 40., 10.), b(70., 0., 90., 10.)], 100),
            1.0
        );
    }
}
