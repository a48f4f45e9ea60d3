//! One navigation cycle (§3): the sideways pair → motion estimate and rectification → dense
//! disparity → the 0–255 map → a planner (the network, by default) → boxes, order check,
//! waypoint and bearing. The working memory (the matcher's volumes, the network's buffers) is
//! kept across cycles, as a flight loop runs this every few seconds.

use crate::net::{NetError, Network};
use deepfly_core::disparity::NormaliseConfig;
use deepfly_core::model::{Head, network_input};
use deepfly_core::target::OrderFailure;
use deepfly_core::waypoint::{Bearing, Intrinsics, Waypoint, choose_waypoint};
use deepfly_core::{FrameSize, NavBox};
use deepfly_sim::LabelConfig;
use deepfly_stereo::rectify::{MotionEstimate, RectifyConfig, RectifyError};
use deepfly_stereo::{Matcher, SgmConfig, StereoError, StereoOutput};
use image::GrayImage;
use serde::Serialize;
use std::time::Instant;

/// Who picks the waypoint from the map (`--planner`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Planner {
    /// The network's biggest box (§3.2): the paper's method.
    Network,
    /// deepfly-sim's automatic labeller on the estimated map: the analytic baseline.
    Labeller,
    /// The farthest point on the map's centre row (Alvarez et al., the fixed-altitude rule the
    /// paper argues against, §2).
    Scanline,
}

impl Planner {
    pub fn name(&self) -> &'static str {
        match self {
            Planner::Network => "network",
            Planner::Labeller => "labeller",
            Planner::Scanline => "scanline",
        }
    }
}

/// What a map means for the vehicle: the boxes, the order check and the point to fly to.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub frame: FrameSize,
    /// Left to right as the planner gave them (the scan line gives none).
    pub boxes: Vec<NavBox>,
    /// The network's boxes must come strictly left to right (§6.1); a failure means hover.
    pub order: Result<(), OrderFailure>,
    /// The map point to fly towards (continuous pixel coordinates), and the box it is the
    /// centre of; `None`: no navigable space.
    pub aim: Option<Aim>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aim {
    pub pixel: (f32, f32),
    pub slot: Option<usize>,
}

impl Decision {
    /// From ordered boxes (network or labeller): the centre of the biggest (§3.2).
    pub fn from_boxes(
        boxes: Vec<NavBox>,
        order: Result<(), OrderFailure>,
        frame: FrameSize,
    ) -> Self {
        let aim = match choose_waypoint(&boxes, frame) {
            Waypoint::NoNavigableSpace => None,
            Waypoint::Target { slot, pixel, .. } => Some(Aim {
                pixel,
                slot: Some(slot),
            }),
        };
        Decision {
            frame,
            boxes,
            order,
            aim,
        }
    }

    /// Where to fly: there is an aim and the order check passed.
    pub fn go(&self) -> Option<Aim> {
        self.order.is_ok().then_some(self.aim).flatten()
    }

    pub fn json(&self, k: &Intrinsics) -> serde_json::Value {
        let wp = match self.aim {
            None => serde_json::Value::Null,
            Some(Aim { pixel, slot }) => {
                let b = k.bearing(pixel);
                serde_json::json!({
                    "slot": slot,
                    "pixel": [pixel.0, pixel.1],
                    "yaw_deg": b.yaw_rad.to_degrees(),
                    "pitch_deg": b.pitch_rad.to_degrees(),
                })
            }
        };
        serde_json::json!({
            "size": [self.frame.width, self.frame.height],
            "boxes": self.boxes.iter().map(|b| [b.x0, b.y0, b.x1, b.y1]).collect::<Vec<_>>(),
            "order_ok": self.order.is_ok(),
            "order_failure": self.order.err().map(|e| e.to_string()),
            "waypoint": wp,
        })
    }

    pub fn print(&self, k: &Intrinsics) {
        for (i, b) in self.boxes.iter().enumerate() {
            println!(
                "  slot {i}: x {:.0}–{:.0}, y {:.0}–{:.0}",
                b.x0, b.x1, b.y0, b.y1
            );
        }
        if let Err(e) = self.order {
            println!("  network failure (§6.1): {e}; a vehicle would hover");
        }
        match self.aim {
            None => println!("  no navigable space: hover"),
            Some(Aim { pixel, slot }) => {
                let b = k.bearing(pixel);
                let what = slot.map_or("scan-line point".to_string(), |s| {
                    format!("slot {s} centre")
                });
                println!(
                    "  waypoint: {what} ({:.1}, {:.1}), yaw {:+.1}°, pitch {:+.1}°",
                    pixel.0,
                    pixel.1,
                    b.yaw_rad.to_degrees(),
                    b.pitch_rad.to_degrees()
                );
            }
        }
    }
}

/// The scan-line rule: the farthest (darkest) pixel of the centre row; ties go to the column
/// nearest the centre. A row that is all obstacle (every grey at or above `obstacle_grey`) is
/// no navigable space.
pub fn scanline(map: &GrayImage, obstacle_grey: u8) -> Option<(f32, f32)> {
    let (w, h) = (map.width(), map.height());
    if w == 0 || h == 0 {
        return None;
    }
    let row = h / 2;
    let centre = (w as f32 - 1.0) / 2.0;
    let (x, v) = (0..w)
        .map(|x| (x, map.get_pixel(x, row)[0]))
        .min_by(|a, b| {
            a.1.cmp(&b.1).then(
                (a.0 as f32 - centre)
                    .abs()
                    .total_cmp(&(b.0 as f32 - centre).abs()),
            )
        })?;
    (v < obstacle_grey).then_some((x as f32 + 0.5, row as f32 + 0.5))
}

/// Why a cycle gives no decision.
#[derive(Debug, thiserror::Error)]
pub enum CycleError {
    /// The move failed or the frames cannot be rectified: paper Table 1, failure (1).
    #[error("translation failed: {0}")]
    Translation(#[from] RectifyError),
    #[error("stereo: {0}")]
    Stereo(#[from] StereoError),
    #[error("network: {0}")]
    Network(#[from] NetError),
    #[error("the network's output: {0}")]
    Decode(#[from] deepfly_core::target::DecodeError),
    #[error("{0}")]
    Setup(String),
}

/// Milliseconds per stage of one cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimes {
    pub rectify: f64,
    pub stereo: f64,
    pub normalise: f64,
    pub network: f64,
    pub decode: f64,
    /// The compute of the cycle: the sum of the above.
    pub total: f64,
}

/// What one cycle saw and decided.
#[derive(Debug, Clone)]
pub struct CycleOutput {
    /// `None` when the pair was given rectified.
    pub estimate: Option<MotionEstimate>,
    /// The rectifying homography of the left view (identity when given rectified), and
    /// whether the second frame was the left view.
    pub h_left: [[f64; 3]; 3],
    pub second_is_left: bool,
    pub stereo: StereoOutput,
    pub map: GrayImage,
    pub decision: Decision,
    pub times: StageTimes,
}

/// The cycle's settings and kept working memory.
pub struct Pipeline {
    /// Needed by the network planner (and loaded for it only).
    pub net: Option<Network>,
    pub planner: Planner,
    pub intrinsics: Intrinsics,
    pub rectify: RectifyConfig,
    pub normalise: NormaliseConfig,
    pub label: LabelConfig,
    matcher: Matcher,
}

const IDENTITY: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

impl Pipeline {
    /// `net` is required for [`Planner::Network`]; the maps are normalised as the model's
    /// sidecar says (as its training data were), else by the default.
    pub fn new(
        net: Option<Network>,
        planner: Planner,
        intrinsics: Intrinsics,
        sgm: SgmConfig,
    ) -> Result<Self, CycleError> {
        if planner == Planner::Network {
            match &net {
                None => {
                    return Err(CycleError::Setup(
                        "the network planner needs a model".into(),
                    ));
                }
                Some(n) if n.sidecar.model.head != Head::Boxes => {
                    return Err(CycleError::Setup(
                        "the model predicts counts, not boxes: no waypoint from it".into(),
                    ));
                }
                _ => {}
            }
        }
        let normalise = net
            .as_ref()
            .map_or_else(NormaliseConfig::default, |n| n.sidecar.normalise);
        Ok(Self {
            net,
            planner,
            intrinsics,
            rectify: RectifyConfig::default(),
            normalise,
            label: LabelConfig::default(),
            matcher: Matcher::new(sgm)?,
        })
    }

    /// One cycle on frames `a` (first) and `b` (after the move); `rectified`: the pair is
    /// already the left and right view.
    pub fn run(
        &mut self,
        a: &GrayImage,
        b: &GrayImage,
        rectified: bool,
    ) -> Result<CycleOutput, CycleError> {
        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
        let mut times = StageTimes::default();
        let t = Instant::now();
        let (estimate, h_left, second_is_left, stereo) = if rectified {
            (None, IDENTITY, false, self.matcher.run(a, b)?)
        } else {
            let r = deepfly_stereo::rectify::rectify(a, b, &self.intrinsics, &self.rectify)?;
            times.rectify = ms(t);
            let s = self.matcher.run(&r.left, &r.right)?;
            (Some(r.estimate), r.h_left, r.estimate.second_is_left, s)
        };
        times.stereo = stereo.timings.total_ms;
        let t = Instant::now();
        let map = stereo.grey(&self.normalise);
        times.normalise = ms(t);
        let decision = self.decide(&map, &mut times)?;
        times.total = times.rectify + times.stereo + times.normalise + times.network + times.decode;
        Ok(CycleOutput {
            estimate,
            h_left,
            second_is_left,
            stereo,
            map,
            decision,
            times,
        })
    }

    /// The planner on a 0–255 map.
    pub fn decide(
        &mut self,
        map: &GrayImage,
        times: &mut StageTimes,
    ) -> Result<Decision, CycleError> {
        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
        let frame = FrameSize::new(map.width(), map.height());
        match self.planner {
            Planner::Network => {
                let net = self.net.as_mut().expect("checked in new");
                let t = Instant::now();
                let input = network_input(map, &net.sidecar.model);
                let out = net.forward(&input)?;
                times.network = ms(t);
                let t = Instant::now();
                let decoded = deepfly_core::target::decode(&out, frame, &net.sidecar.target)?;
                let d = Decision::from_boxes(decoded.boxes(), decoded.check_order(), frame);
                times.decode = ms(t);
                Ok(d)
            }
            Planner::Labeller => {
                let t = Instant::now();
                let boxes = deepfly_sim::auto_label(map, &self.label);
                times.decode = ms(t);
                Ok(Decision::from_boxes(boxes, Ok(()), frame))
            }
            Planner::Scanline => {
                let t = Instant::now();
                let aim =
                    scanline(map, self.label.obstacle_grey).map(|pixel| Aim { pixel, slot: None });
                times.decode = ms(t);
                Ok(Decision {
                    frame,
                    boxes: Vec::new(),
                    order: Ok(()),
                    aim,
                })
            }
        }
    }

    /// The bearing of a map point (intrinsics scaled to the map).
    pub fn bearing(&self, d: &Decision, aim: Aim) -> Bearing {
        self.intrinsics.scaled_to(d.frame).bearing(aim.pixel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scanline_takes_the_darkest_centre_row_pixel() {
        // 9x5 map, all near (200) but for the centre row (row 2): dark at columns 1 and 6
        // (both 10); the tie goes to column 6, nearer the centre column 4.
        let mut m = GrayImage::from_pixel(9, 5, image::Luma([200]));
        m.put_pixel(1, 2, image::Luma([10]));
        m.put_pixel(6, 2, image::Luma([10]));
        m.put_pixel(4, 0, image::Luma([0])); // not the centre row: ignored
        assert_eq!(scanline(&m, 110), Some((6.5, 2.5)));
        // All obstacle on the centre row: no navigable space.
        let wall = GrayImage::from_pixel(9, 5, image::Luma([110]));
        assert_eq!(scanline(&wall, 110), None);
    }

    #[test]
    fn decision_goes_only_with_order_and_aim() {
        let f = FrameSize::new(100, 50);
        let a = NavBox::new(0.0, 0.0, 20.0, 50.0, f).unwrap();
        let b = NavBox::new(40.0, 10.0, 100.0, 40.0, f).unwrap();
        // Areas 1000 and 1800: the second box's centre (70, 25).
        let d = Decision::from_boxes(vec![a, b], Ok(()), f);
        assert_eq!(
            d.go(),
            Some(Aim {
                pixel: (70.0, 25.0),
                slot: Some(1)
            })
        );
        let bad = Decision::from_boxes(
            vec![b, a],
            Err(OrderFailure::NotLeftToRight {
                previous: 0,
                slot: 1,
            }),
            f,
        );
        assert_eq!(bad.go(), None);
        assert_eq!(Decision::from_boxes(vec![], Ok(()), f).go(), None);
    }
}
