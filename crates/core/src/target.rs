//! The 12-number regression target (paper §4.2) and its decoding.
//!
//! Up to three boxes, sorted left to right, fill slots 0, 1, 2 as `[x0, y0, x1, y1]`; missing
//! slots are zeros ("we have used 0 as the special number"). The numbers are either map pixels,
//! as the paper trained, or unit-normalised (`x / W`, `y / H`).

use crate::boxes::{BoxError, FrameSize, MAX_BOXES, NavBox, sort_left_to_right, validate_boxes};
use serde::{Deserialize, Serialize};

/// Length of the regression target: three boxes of four numbers.
pub const TARGET_LEN: usize = 4 * MAX_BOXES;

/// The regression target of one map.
pub type Target = [f32; TARGET_LEN];

/// Units of the 12 numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetUnits {
    /// Map pixels, as the paper trained (§4.2).
    #[default]
    Pixels,
    /// Unit-normalised: x / width, y / height, so every number is in [0, 1].
    Unit,
}

/// How targets are encoded and network outputs decoded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    /// Units of the 12 numbers: "pixels" (the paper's) or "unit" (x/W, y/H).
    pub units: TargetUnits,
    /// A decoded slot holds a box only when the box, clamped to the map, is wider and taller
    /// than this many pixels; the paper thresholds the "very small values close to zero" that
    /// the network predicts for empty slots (§4.2).
    pub min_box_px: f32,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            units: TargetUnits::Pixels,
            min_box_px: 4.0,
        }
    }
}

impl TargetConfig {
    /// Checks the values a config file may have got wrong; names the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.min_box_px.is_finite() && self.min_box_px >= 0.0) {
            return Err(format!(
                "target.min_box_px must be a number >= 0, got {}",
                self.min_box_px
            ));
        }
        Ok(())
    }
}

/// Why a network output cannot be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("expected {TARGET_LEN} numbers, got {0}")]
    WrongLength(usize),
    #[error("output {index} is not a finite number ({value})")]
    NotFinite { index: usize, value: f32 },
}

fn scale(frame: FrameSize, units: TargetUnits) -> (f32, f32) {
    match units {
        TargetUnits::Pixels => (1.0, 1.0),
        TargetUnits::Unit => (frame.w(), frame.h()),
    }
}

/// Encodes 0–3 valid boxes as the 12-number target: sorted left to right, zero-padded.
pub fn encode(boxes: &[NavBox], frame: FrameSize, units: TargetUnits) -> Result<Target, BoxError> {
    validate_boxes(boxes, frame)?;
    let mut sorted = boxes.to_vec();
    sort_left_to_right(&mut sorted);
    let (sx, sy) = scale(frame, units);
    let mut t = [0.0f32; TARGET_LEN];
    for (slot, b) in sorted.iter().enumerate() {
        t[4 * slot..4 * slot + 4].copy_from_slice(&[b.x0 / sx, b.y0 / sy, b.x1 / sx, b.y1 / sy]);
    }
    Ok(t)
}

/// A decoded network output: which slots hold a box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    /// Slot 0 is meant to be the leftmost box (§6.1).
    pub slots: [Option<NavBox>; MAX_BOXES],
}

/// Why a prediction is not a well-formed left-to-right set: the paper's sign that the network
/// failed (§6.1: "every time it fails ... bounding boxes which are not in strictly left to
/// right order").
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum OrderFailure {
    #[error("slot {empty} is empty but slot {present} after it holds a box")]
    Gap { empty: usize, present: usize },
    #[error("the box in slot {slot} is not right of the box in slot {previous}")]
    NotLeftToRight { previous: usize, slot: usize },
}

impl Decoded {
    /// Present boxes in slot order.
    pub fn boxes(&self) -> Vec<NavBox> {
        self.slots.iter().flatten().copied().collect()
    }

    /// Number of present slots.
    pub fn count(&self) -> usize {
        self.slots.iter().filter(|s| s.is_some()).count()
    }

    /// The failure check: present slots must come first (targets never have a gap) and their
    /// boxes must be strictly left to right.
    pub fn check_order(&self) -> Result<(), OrderFailure> {
        let mut last: Option<(usize, NavBox)> = None;
        let mut first_empty: Option<usize> = None;
        for (slot, b) in self.slots.iter().enumerate() {
            match (b, first_empty) {
                (None, None) => first_empty = Some(slot),
                (None, Some(_)) => {}
                (Some(_), Some(empty)) => {
                    return Err(OrderFailure::Gap {
                        empty,
                        present: slot,
                    });
                }
                (Some(b), None) => {
                    if let Some((previous, p)) = last
                        && !crate::boxes::is_strictly_left_to_right(&[p, *b])
                    {
                        return Err(OrderFailure::NotLeftToRight { previous, slot });
                    }
                    last = Some((slot, *b));
                }
            }
        }
        Ok(())
    }
}

/// Decodes 12 numbers (a target or a network output) into slots.
///
/// Per slot: scale to pixels, order the corners (a swapped pair still describes a region, so
/// it is kept and left to the order check rather than silently dropped), clamp to the frame,
/// and keep the box only if its width and height both exceed `cfg.min_box_px`. Zero-padded
/// slots decode to empty.
pub fn decode(
    values: &[f32],
    frame: FrameSize,
    cfg: &TargetConfig,
) -> Result<Decoded, DecodeError> {
    if values.len() != TARGET_LEN {
        return Err(DecodeError::WrongLength(values.len()));
    }
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(DecodeError::NotFinite { index, value });
    }
    let (sx, sy) = scale(frame, cfg.units);
    let mut slots = [None; MAX_BOXES];
    for (slot, out) in slots.iter_mut().enumerate() {
        let v = &values[4 * slot..4 * slot + 4];
        let (xa, ya, xb, yb) = (v[0] * sx, v[1] * sy, v[2] * sx, v[3] * sy);
        let b = NavBox {
            x0: xa.min(xb).clamp(0.0, frame.w()),
            y0: ya.min(yb).clamp(0.0, frame.h()),
            x1: xa.max(xb).clamp(0.0, frame.w()),
            y1: ya.max(yb).clamp(0.0, frame.h()),
        };
        if b.width() > cfg.min_box_px && b.height() > cfg.min_box_px {
            *out = Some(b);
        }
    }
    Ok(Decoded { slots })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const F: FrameSize = FrameSize::PAPER;
    const CFG: TargetConfig = TargetConfig {
        units: TargetUnits::Pixels,
        min_box_px: 4.0,
    };

    fn b(x0: f32, y0: f32, x1: f32, y1: f32) -> NavBox {
        NavBox::new(x0, y0, x1, y1, F).unwrap()
    }

    #[test]
    fn zero_padding_for_0_to_3_boxes() {
        let l = b(10.0, 20.0, 110.0, 120.0);
        let m = b(200.0, 30.0, 300.0, 130.0);
        let r = b(400.0, 40.0, 600.0, 140.0);
        assert_eq!(encode(&[], F, TargetUnits::Pixels).unwrap(), [0.0; 12]);
        assert_eq!(
            encode(&[m], F, TargetUnits::Pixels).unwrap(),
            [200., 30., 300., 130., 0., 0., 0., 0., 0., 0., 0., 0.]
        );
        // Given right-first, encoded left-first.
        assert_eq!(
            encode(&[r, l], F, TargetUnits::Pixels).unwrap(),
            [10., 20., 110., 120., 400., 40., 600., 140., 0., 0., 0., 0.]
        );
        assert_eq!(
            encode(&[m, r, l], F, TargetUnits::Pixels).unwrap(),
            [
                10., 20., 110., 120., 200., 30., 300., 130., 400., 40., 600., 140.
            ]
        );
        assert!(matches!(
            encode(&[l, m, r, l], F, TargetUnits::Pixels),
            Err(BoxError::TooMany { count: 4 })
        ));
    }

    #[test]
    fn unit_encoding_divides_by_frame() {
        // 160/640 = 0.25, 92/368 = 0.25, 480/640 = 0.75, 276/368 = 0.75.
        let t = encode(&[b(160.0, 92.0, 480.0, 276.0)], F, TargetUnits::Unit).unwrap();
        assert_eq!(&t[..4], &[0.25, 0.25, 0.75, 0.75]);
        assert_eq!(&t[4..], &[0.0; 8]);
    }

    #[test]
    fn decode_threshold() {
        // Near-zero outputs for slots 1 and 2, as the paper describes: boxes of 0.4 x 0.2 px
        // and 3.9 x 10 px, both under the 4 px threshold; slot 0 is 100 x 100 px.
        let out = [
            10., 20., 110., 120., 0.3, 0.1, 0.7, 0.3, 50.0, 2.0, 53.9, 12.0,
        ];
        let d = decode(&out, F, &CFG).unwrap();
        assert_eq!(d.count(), 1);
        assert_eq!(d.slots[0], Some(b(10.0, 20.0, 110.0, 120.0)));
        // 4.5 px wide passes a 4 px threshold; exactly 4 px does not ("larger than").
        let out = [10., 20., 14.5, 30., 10., 20., 14.0, 30., 0., 0., 0., 0.];
        let d = decode(&out, F, &CFG).unwrap();
        assert!(d.slots[0].is_some());
        assert!(d.slots[1].is_none());
        // A higher threshold drops slot 0 too.
        let strict = TargetConfig {
            min_box_px: 5.0,
            ..CFG
        };
        assert_eq!(decode(&out, F, &strict).unwrap().count(), 0);
    }

    #[test]
    fn decode_clamps_and_orders_corners() {
        // Overshoot (-12, 700, 380) clamps to (0, 640, 368); swapped x corners are ordered.
        let out = [-12., 10., 100., 380., 700., 5., 500., 50., 0., 0., 0., 0.];
        let d = decode(&out, F, &CFG).unwrap();
        assert_eq!(
            d.slots[0],
            Some(NavBox {
                x0: 0.0,
                y0: 10.0,
                x1: 100.0,
                y1: 368.0
            })
        );
        assert_eq!(
            d.slots[1],
            Some(NavBox {
                x0: 500.0,
                y0: 5.0,
                x1: 640.0,
                y1: 50.0
            })
        );
        assert!(decode(&out[..11], F, &CFG).is_err());
        let mut bad = out;
        bad[7] = f32::NAN;
        assert!(matches!(
            decode(&bad, F, &CFG),
            Err(DecodeError::NotFinite { index: 7, .. })
        ));
    }

    #[test]
    fn order_failure_check() {
        let cfg = CFG;
        // Left to right: ok.
        let ok = [
            0., 0., 100., 100., 200., 0., 300., 100., 400., 0., 500., 100.,
        ];
        assert_eq!(decode(&ok, F, &cfg).unwrap().check_order(), Ok(()));
        // Slot 1 left of slot 0: the paper's failure signal.
        let swapped = [200., 0., 300., 100., 0., 0., 100., 100., 0., 0., 0., 0.];
        assert_eq!(
            decode(&swapped, F, &cfg).unwrap().check_order(),
            Err(OrderFailure::NotLeftToRight {
                previous: 0,
                slot: 1
            })
        );
        // Slot 2 not right of slot 1 (same centre 250 and same x0).
        let tie = [
            0., 0., 100., 100., 200., 0., 300., 100., 200., 50., 300., 90.,
        ];
        assert_eq!(
            decode(&tie, F, &cfg).unwrap().check_order(),
            Err(OrderFailure::NotLeftToRight {
                previous: 1,
                slot: 2
            })
        );
        // Empty slot 0 followed by a box: targets never look like this.
        let gap = [0., 0., 0., 0., 200., 0., 300., 100., 0., 0., 0., 0.];
        assert_eq!(
            decode(&gap, F, &cfg).unwrap().check_order(),
            Err(OrderFailure::Gap {
                empty: 0,
                present: 1
            })
        );
        // No boxes at all is a valid answer ("no navigable space").
        assert_eq!(decode(&[0.0; 12], F, &cfg).unwrap().check_order(), Ok(()));
    }

    /// 0–3 random valid boxes, each wider and taller than the default 4 px threshold.
    fn box_sets() -> impl Strategy<Value = Vec<NavBox>> {
        let one = (0.0f32..600.0, 0.0f32..330.0, 4.5f32..640.0, 4.5f32..368.0)
            .prop_filter_map("box must fit", |(x0, y0, w, h)| {
                NavBox::new(x0, y0, x0 + w, y0 + h, F).ok()
            });
        proptest::collection::vec(one, 0..=3)
    }

    proptest! {
        #[test]
        fn encode_decode_round_trip_pixels(boxes in box_sets()) {
            let t = encode(&boxes, F, TargetUnits::Pixels).unwrap();
            let d = decode(&t, F, &CFG).unwrap();
            let mut sorted = boxes.clone();
            sort_left_to_right(&mut sorted);
            // Pixel units are exact: the same f32 values come back.
            prop_assert_eq!(d.boxes(), sorted);
        }

        #[test]
        fn encode_decode_round_trip_unit(boxes in box_sets()) {
            let cfg = TargetConfig { units: TargetUnits::Unit, ..CFG };
            let t = encode(&boxes, F, TargetUnits::Unit).unwrap();
            prop_assert!(t.iter().all(|v| (0.0..=1.0).contains(v)));
            let d = decode(&t, F, &cfg).unwrap();
            let mut sorted = boxes.clone();
            sort_left_to_right(&mut sorted);
            let got = d.boxes();
            prop_assert_eq!(got.len(), sorted.len());
            // x / 640 * 640 in f32 is within a few ulps of 640 (6.1e-5 each).
            for (g, s) in got.iter().zip(sorted.iter()) {
                for (a, e) in [(g.x0, s.x0), (g.y0, s.y0), (g.x1, s.x1), (g.y1, s.y1)] {
                    prop_assert!((a - e).abs() <= 2e-4, "{} vs {}", a, e);
                }
            }
        }
    }
}
