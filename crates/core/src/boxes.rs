//! Navigable-space boxes and their left-to-right order (paper §4.2, §6.1).
//!
//! Coordinates are continuous pixel coordinates of the disparity map: pixel column `i` covers
//! `[i, i + 1)`. A box spans `x0 <= x < x1`, `y0 <= y < y1` — `x0, y0` inclusive, `x1, y1`
//! exclusive — so a box covering the whole 640x368 map is `(0, 0, 640, 368)`, its width is
//! `x1 - x0`, and mirroring is exact: `x0' = W - x1`, `x1' = W - x0`.

use serde::{Deserialize, Serialize};
use std::cmp::Ordering;

/// The most boxes a map can carry (paper §4.2: "we chose three regions as maximum").
pub const MAX_BOXES: usize = 3;

/// Width and height of a disparity map in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameSize {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl FrameSize {
    /// The paper's map size, 640x368 (§4.3).
    pub const PAPER: FrameSize = FrameSize {
        width: 640,
        height: 368,
    };

    pub const fn new(width: u32, height: u32) -> Self {
        Self { width, height }
    }

    pub fn w(&self) -> f32 {
        self.width as f32
    }

    pub fn h(&self) -> f32 {
        self.height as f32
    }
}

impl std::fmt::Display for FrameSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// Why a box is not valid for a frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoxError {
    #[error("box coordinate is not a finite number: ({x0}, {y0}, {x1}, {y1})")]
    NotFinite { x0: f32, y0: f32, x1: f32, y1: f32 },
    #[error("box ({x0}, {y0}, {x1}, {y1}) has no positive width and height (x1 > x0, y1 > y0)")]
    Empty { x0: f32, y0: f32, x1: f32, y1: f32 },
    #[error("box ({x0}, {y0}, {x1}, {y1}) is outside the {frame} frame")]
    OutsideFrame {
        x0: f32,
        y0: f32,
        x1: f32,
        y1: f32,
        frame: FrameSize,
    },
    #[error("{count} boxes, at most {MAX_BOXES} are allowed")]
    TooMany { count: usize },
}

/// A navigable-space box in map pixels; `x0,y0` inclusive, `x1,y1` exclusive.
///
/// Construct with [`NavBox::new`], which validates it against a frame. The fields are public
/// for reading; code that builds a box from untrusted numbers must go through `new`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavBox {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
}

impl NavBox {
    /// A box validated against `frame`: finite, positive width and height, inside the frame.
    pub fn new(x0: f32, y0: f32, x1: f32, y1: f32, frame: FrameSize) -> Result<Self, BoxError> {
        let b = NavBox { x0, y0, x1, y1 };
        b.validate(frame)?;
        Ok(b)
    }

    /// Checks this box against `frame` (the rules of [`NavBox::new`]).
    pub fn validate(&self, frame: FrameSize) -> Result<(), BoxError> {
        let NavBox { x0, y0, x1, y1 } = *self;
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return Err(BoxError::NotFinite { x0, y0, x1, y1 });
        }
        if x1 <= x0 || y1 <= y0 {
            return Err(BoxError::Empty { x0, y0, x1, y1 });
        }
        if x0 < 0.0 || y0 < 0.0 || x1 > frame.w() || y1 > frame.h() {
            return Err(BoxError::OutsideFrame {
                x0,
                y0,
                x1,
                y1,
                frame,
            });
        }
        Ok(())
    }

    pub fn width(&self) -> f32 {
        self.x1 - self.x0
    }

    pub fn height(&self) -> f32 {
        self.y1 - self.y0
    }

    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }

    /// Centre in continuous pixel coordinates.
    pub fn centre(&self) -> (f32, f32) {
        (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))
    }

    /// The box seen in a horizontally mirrored map of width `width` (exact, see module doc).
    pub fn mirrored(&self, width: u32) -> NavBox {
        let w = width as f32;
        NavBox {
            x0: w - self.x1,
            y0: self.y0,
            x1: w - self.x0,
            y1: self.y1,
        }
    }

    /// The left-to-right order: by centre x, ties broken by `x0`, then by the rest so the
    /// order is total and sorting is deterministic.
    pub fn left_to_right(&self, other: &NavBox) -> Ordering {
        let key = |b: &NavBox| [b.x0 + b.x1, b.x0, b.y0, b.x1, b.y1];
        let (a, b) = (key(self), key(other));
        a.iter()
            .zip(b.iter())
            .map(|(p, q)| p.total_cmp(q))
            .find(|o| o.is_ne())
            .unwrap_or(Ordering::Equal)
    }
}

/// Sorts boxes left to right (slot 0 = leftmost), the order of the 12-number target (§6.1).
pub fn sort_left_to_right(boxes: &mut [NavBox]) {
    boxes.sort_by(|a, b| a.left_to_right(b));
}

/// Whether boxes are in strictly left-to-right order: each box's centre x is greater than the
/// previous one's (ties broken by `x0`, as in [`sort_left_to_right`]). Equal boxes are not.
pub fn is_strictly_left_to_right(boxes: &[NavBox]) -> bool {
    boxes.windows(2).all(|w| {
        let (a, b) = (&w[0], &w[1]);
        let (ca, cb) = (a.x0 + a.x1, b.x0 + b.x1);
        ca < cb || (ca == cb && a.x0 < b.x0)
    })
}

/// Validates a set of boxes for one map: at most [`MAX_BOXES`], each valid for `frame`.
pub fn validate_boxes(boxes: &[NavBox], frame: FrameSize) -> Result<(), BoxError> {
    if boxes.len() > MAX_BOXES {
        return Err(BoxError::TooMany { count: boxes.len() });
    }
    boxes.iter().try_for_each(|b| b.validate(frame))
}

/// The class index of the counting head (§6.1): the number of boxes, 0..=3.
///
/// The paper's classes start at one region ("class 0 indicates one region"); deepfly also
/// labels maps with no navigable space (a wall ahead), so class `k` means `k` boxes and there
/// are [`COUNT_CLASSES`] classes.
pub fn count_class(boxes: &[NavBox]) -> Result<usize, BoxError> {
    if boxes.len() > MAX_BOXES {
        return Err(BoxError::TooMany { count: boxes.len() });
    }
    Ok(boxes.len())
}

/// Number of classes of the counting head: 0, 1, 2 or 3 boxes.
pub const COUNT_CLASSES: usize = MAX_BOXES + 1;

#[cfg(test)]
mod tests {
    use super::*;

    const F: FrameSize = FrameSize::PAPER;

    fn b(x0: f32, y0: f32, x1: f32, y1: f32) -> NavBox {
        NavBox::new(x0, y0, x1, y1, F).unwrap()
    }

    #[test]
    fn validation_rejects_bad_boxes() {
        assert!(matches!(
            NavBox::new(10.0, 10.0, 10.0, 20.0, F),
            Err(BoxError::Empty { .. })
        ));
        assert!(matches!(
            NavBox::new(10.0, 30.0, 20.0, 20.0, F),
            Err(BoxError::Empty { .. })
        ));
        assert!(matches!(
            NavBox::new(-0.5, 0.0, 20.0, 20.0, F),
            Err(BoxError::OutsideFrame { .. })
        ));
        assert!(matches!(
            NavBox::new(0.0, 0.0, 640.5, 20.0, F),
            Err(BoxError::OutsideFrame { .. })
        ));
        assert!(matches!(
            NavBox::new(0.0, f32::NAN, 20.0, 20.0, F),
            Err(BoxError::NotFinite { .. })
        ));
        // The whole frame is a valid box: x1, y1 are exclusive.
        assert!(NavBox::new(0.0, 0.0, 640.0, 368.0, F).is_ok());
    }

    #[test]
    fn sorts_by_centre_then_x0() {
        // Centres by hand: A (100+200)/2 = 150, B (20+400)/2 = 210, C (300+340)/2 = 320.
        let a = b(100.0, 0.0, 200.0, 50.0);
        let wide = b(20.0, 0.0, 400.0, 50.0);
        let c = b(300.0, 0.0, 340.0, 50.0);
        let mut v = vec![c, wide, a];
        sort_left_to_right(&mut v);
        assert_eq!(v, vec![a, wide, c]);
        // Same centre 150 as A: the tie goes to the smaller x0, so A (x0 = 100) comes first.
        let narrow = b(140.0, 10.0, 160.0, 20.0);
        let mut v = vec![narrow, a];
        sort_left_to_right(&mut v);
        assert_eq!(v, vec![a, narrow]);
        assert!(is_strictly_left_to_right(&v));
    }

    #[test]
    fn strict_order_check() {
        let l = b(0.0, 0.0, 100.0, 100.0);
        let m = b(200.0, 0.0, 300.0, 100.0);
        let r = b(500.0, 0.0, 600.0, 100.0);
        assert!(is_strictly_left_to_right(&[]));
        assert!(is_strictly_left_to_right(&[m]));
        assert!(is_strictly_left_to_right(&[l, m, r]));
        assert!(!is_strictly_left_to_right(&[l, r, m]));
        assert!(!is_strictly_left_to_right(&[m, l]));
        // Identical boxes are not strictly ordered.
        assert!(!is_strictly_left_to_right(&[m, m]));
    }

    #[test]
    fn mirror_is_exact_and_involutive() {
        let a = b(10.0, 5.0, 110.0, 50.0);
        let m = a.mirrored(640);
        assert_eq!(
            m,
            NavBox {
                x0: 530.0,
                y0: 5.0,
                x1: 630.0,
                y1: 50.0
            }
        );
        assert_eq!(m.mirrored(640), a);
        assert!(m.validate(F).is_ok());
    }

    #[test]
    fn count_classes() {
        let a = b(0.0, 0.0, 10.0, 10.0);
        assert_eq!(count_class(&[]).unwrap(), 0);
        assert_eq!(count_class(&[a, a, a]).unwrap(), 3);
        assert!(count_class(&[a, a, a, a]).is_err());
    }
}
