//! Waypoint selection (paper §3.2: "We find the box with biggest area from all available boxes
//! and choose its center as waypoint") and the bearing of that pixel.

use crate::boxes::{FrameSize, NavBox};
use serde::{Deserialize, Serialize};

/// The outcome of waypoint selection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Waypoint {
    /// No box: the vehicle must not fly forward (hover, re-acquire or turn).
    NoNavigableSpace,
    /// The centre of the largest box.
    Target {
        /// Index of the chosen box in the slice given (its slot, for ordered boxes).
        slot: usize,
        /// The chosen box.
        nav_box: NavBox,
        /// Its centre, continuous map pixel coordinates.
        pixel: (f32, f32),
    },
}

/// Picks the centre of the largest-area box. Ties (equal area) go to the box whose centre is
/// nearer the frame's vertical centre line — the paper's preference for central regions
/// (§4.3) — and then to the lower slot.
pub fn choose_waypoint(boxes: &[NavBox], frame: FrameSize) -> Waypoint {
    let mid = 0.5 * frame.w();
    let best = boxes.iter().enumerate().min_by(|(i, a), (j, b)| {
        b.area()
            .total_cmp(&a.area())
            .then(
                (a.centre().0 - mid)
                    .abs()
                    .total_cmp(&(b.centre().0 - mid).abs()),
            )
            .then(i.cmp(j))
    });
    match best {
        None => Waypoint::NoNavigableSpace,
        Some((slot, b)) => Waypoint::Target {
            slot,
            nav_box: *b,
            pixel: b.centre(),
        },
    }
}

/// Pinhole intrinsics of the camera that produced the map.
///
/// `cx, cy` follow the camera_info / OpenCV convention, where the centre of pixel column `i`
/// is at `i`; boxes use continuous coordinates (column `i` spans `[i, i + 1)`), so a box
/// coordinate `u` is pixel-index coordinate `u - 0.5`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// The image size these numbers belong to.
    pub size: FrameSize,
}

impl Intrinsics {
    /// The Parrot Bebop 1 front camera at 640x368: `camera_matrix` of
    /// `../shared/camera/bebop1_640x368.yaml` (bebop_autonomy's calibration).
    pub const BEBOP1: Intrinsics = Intrinsics {
        fx: 396.17782,
        fy: 399.798333,
        cx: 322.453185,
        cy: 174.243174,
        size: FrameSize::PAPER,
    };

    /// The same camera at another resolution (a map scaled from the image).
    pub fn scaled_to(&self, size: FrameSize) -> Intrinsics {
        let sx = size.width as f64 / self.size.width as f64;
        let sy = size.height as f64 / self.size.height as f64;
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            // Scale about pixel edges, not pixel centres.
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            size,
        }
    }

    /// Bearing of a map point in continuous pixel coordinates (as box centres are).
    ///
    /// Camera frame: x right, y down, z forward. Yaw is the angle right of the optical axis
    /// (positive = turn right, as in NED/FRD body frames); pitch is the elevation above the
    /// camera's horizontal plane (positive = up). Lens distortion is ignored: the Bebop 1's
    /// coefficients move a point by well under a pixel at the map's scale.
    pub fn bearing(&self, pixel: (f32, f32)) -> Bearing {
        let xn = (pixel.0 as f64 - 0.5 - self.cx) / self.fx;
        let yn = (pixel.1 as f64 - 0.5 - self.cy) / self.fy;
        Bearing {
            yaw_rad: xn.atan2(1.0),
            pitch_rad: (-yn).atan2((xn * xn + 1.0).sqrt()),
        }
    }
}

/// Why a camera calibration file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CameraInfoError {
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a ROS camera_info YAML: {reason}", path.display())]
    Format {
        path: std::path::PathBuf,
        reason: String,
    },
}

#[derive(Deserialize)]
struct CameraInfoYaml {
    image_width: u32,
    image_height: u32,
    camera_matrix: MatrixYaml,
}

#[derive(Deserialize)]
struct MatrixYaml {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

impl Intrinsics {
    /// Parses a ROS camera_info YAML (as `../shared/camera/bebop1_640x368.yaml`): image size
    /// and `camera_matrix` [fx 0 cx; 0 fy cy; 0 0 1]. Other keys are ignored.
    pub fn from_camera_info_yaml(text: &str) -> Result<Intrinsics, String> {
        let c: CameraInfoYaml = serde_yaml_ng::from_str(text).map_err(|e| e.to_string())?;
        let m = &c.camera_matrix;
        if m.rows != 3 || m.cols != 3 || m.data.len() != 9 {
            return Err(format!(
                "camera_matrix must be 3x3 with 9 values, got {}x{} with {}",
                m.rows,
                m.cols,
                m.data.len()
            ));
        }
        let k = &m.data;
        let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
        if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite())
            || c.image_width == 0
            || c.image_height == 0
        {
            return Err(format!(
                "unusable values: fx {fx}, fy {fy}, cx {cx}, cy {cy}, size {}x{}",
                c.image_width, c.image_height
            ));
        }
        Ok(Intrinsics {
            fx,
            fy,
            cx,
            cy,
            size: FrameSize::new(c.image_width, c.image_height),
        })
    }

    /// Reads a ROS camera_info YAML file.
    pub fn load_camera_info(path: &std::path::Path) -> Result<Intrinsics, CameraInfoError> {
        let text = std::fs::read_to_string(path).map_err(|source| CameraInfoError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Intrinsics::from_camera_info_yaml(&text).map_err(|reason| CameraInfoError::Format {
            path: path.to_path_buf(),
            reason,
        })
    }
}

impl Default for Intrinsics {
    fn default() -> Self {
        Self::BEBOP1
    }
}

/// A direction from the camera, radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bearing {
    /// Positive = right of the optical axis.
    pub yaw_rad: f64,
    /// Positive = above the camera's horizontal plane.
    pub pitch_rad: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    const F: FrameSize = FrameSize::PAPER;

    fn b(x0: f32, y0: f32, x1: f32, y1: f32) -> NavBox {
        NavBox::new(x0, y0, x1, y1, F).unwrap()
    }

    #[test]
    fn picks_largest_box_centre() {
        // Areas by hand: 100*100 = 10000, 150*100 = 15000, 50*50 = 2500.
        let boxes = [
            b(0.0, 0.0, 100.0, 100.0),
            b(200.0, 50.0, 350.0, 150.0),
            b(500.0, 0.0, 550.0, 50.0),
        ];
        match choose_waypoint(&boxes, F) {
            Waypoint::Target { slot, pixel, .. } => {
                assert_eq!(slot, 1);
                assert_eq!(pixel, (275.0, 100.0));
            }
            w => panic!("expected a target, got {w:?}"),
        }
        assert_eq!(choose_waypoint(&[], F), Waypoint::NoNavigableSpace);
    }

    #[test]
    fn equal_areas_prefer_the_centre() {
        // Both 100x100; centres at x = 50 (270 px from 320) and x = 350 (30 px from 320).
        let boxes = [b(0.0, 0.0, 100.0, 100.0), b(300.0, 0.0, 400.0, 100.0)];
        let Waypoint::Target { slot, .. } = choose_waypoint(&boxes, F) else {
            panic!("expected a target")
        };
        assert_eq!(slot, 1);
    }

    #[test]
    fn bearing_by_hand() {
        let k = Intrinsics {
            fx: 400.0,
            fy: 400.0,
            cx: 319.5,
            cy: 183.5,
            size: F,
        };
        // The principal point (pixel-index 319.5 = continuous 320) looks straight ahead.
        let c = k.bearing((320.0, 184.0));
        assert!(c.yaw_rad.abs() < 1e-12 && c.pitch_rad.abs() < 1e-12);
        // 400 px right of it: tan(yaw) = 1, yaw = 45 degrees.
        let r = k.bearing((720.0, 184.0));
        assert!((r.yaw_rad.to_degrees() - 45.0).abs() < 1e-9);
        assert!(r.pitch_rad.abs() < 1e-12);
        // 400 px right and 400 px up: direction (1, -1, 1); elevation atan(1/sqrt 2) = 35.2644.
        let ru = k.bearing((720.0, -216.0));
        assert!((ru.yaw_rad.to_degrees() - 45.0).abs() < 1e-9);
        assert!((ru.pitch_rad.to_degrees() - 35.264_389_682_754_654).abs() < 1e-9);
        // Left and down are negative.
        let ld = k.bearing((0.0, 368.0));
        assert!(ld.yaw_rad < 0.0 && ld.pitch_rad < 0.0);
    }

    #[test]
    fn bebop_half_field_of_view() {
        // The YAML's comment: horizontal FOV = 2 atan(320 / 396.18) = 77.8 degrees. The
        // image's left and right edges are 322.95 and 317.05 px from the principal point.
        let k = Intrinsics::BEBOP1;
        let left = k.bearing((0.0, 184.0)).yaw_rad.to_degrees();
        let right = k.bearing((640.0, 184.0)).yaw_rad.to_degrees();
        let expect_left = -(322.953_185f64 / 396.17782).atan().to_degrees();
        let expect_right = (317.046_815f64 / 396.17782).atan().to_degrees();
        assert!((left - expect_left).abs() < 1e-9);
        assert!((right - expect_right).abs() < 1e-9);
        assert!((right - left - 77.8).abs() < 0.2);
    }

    #[test]
    fn camera_info_yaml() {
        let text = "image_width: 320\nimage_height: 240\ncamera_name: x\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [200.5, 0, 160, 0, 201, 120, 0, 0, 1]\ndistortion_model: plumb_bob\n";
        let k = Intrinsics::from_camera_info_yaml(text).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (200.5, 201.0, 160.0, 120.0));
        assert_eq!(k.size, FrameSize::new(320, 240));
        assert!(Intrinsics::from_camera_info_yaml("image_width: 1\n").is_err());
        let bad = text.replace("rows: 3", "rows: 2");
        assert!(
            Intrinsics::from_camera_info_yaml(&bad)
                .unwrap_err()
                .contains("3x3")
        );
    }

    #[test]
    fn scaling_keeps_the_field_of_view() {
        let k = Intrinsics::BEBOP1;
        let half = k.scaled_to(FrameSize::new(320, 184));
        assert!((half.fx - 396.17782 / 2.0).abs() < 1e-12);
        // Pixel edges map to pixel edges: bearing of the right edge is unchanged.
        let a = k.bearing((640.0, 0.0));
        let b = half.bearing((320.0, 0.0));
        assert!((a.yaw_rad - b.yaw_rad).abs() < 1e-12);
        assert!((a.pitch_rad - b.pitch_rad).abs() < 1e-12);
    }
}
