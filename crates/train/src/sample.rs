//! `dftrain data sample`: a small procedural dataset of disparity maps with labels, for tests
//! and `make demo` until deepfly-sim's worlds replace it.
//!
//! Each scene is built in metres in front of a Bebop-like camera (deepfly-core's
//! `Intrinsics::BEBOP1`): flat ground, a far background, and near obstacles of one of five
//! kinds — trees (vertical trunks), poles, a fence (a wide low wall with free space above, the
//! paper's Fig. 6 case), a corridor (two side walls and an end wall), or a wall across the
//! whole view (no navigable space). Disparity is `d = fx·B / Z` for a baseline drawn in
//! 20–30 cm (the manoeuvre is never exact), a few speckle holes have no estimate, and the map is
//! deepfly-core's normalisation of it.
//!
//! Labels follow the paper's annotation rule (§4.3) in a simple, exact form: pixels nearer than
//! `near_m` are obstacles; obstacles are grown by a safety margin (avoid spaces "close to
//! immediate obstacles"); then up to three times the largest-area rectangle free of obstacles
//! is taken (and grown out of the remaining free space), keeping those of at least 3 % of the
//! map. Boxes are stored left to right.

use deepfly_core::FrameSize;
use deepfly_core::boxes::{NavBox, sort_left_to_right};
use deepfly_core::dataset::{Label, LabelState};
use deepfly_core::disparity::{DisparityMap, NormaliseConfig, normalise};
use deepfly_core::waypoint::Intrinsics;
use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Settings of the generator.
#[derive(Debug, Clone, Copy)]
pub struct SampleSpec {
    pub size: FrameSize,
    /// Nearer than this is an obstacle, metres.
    pub near_m: f32,
    /// Safety margin around obstacles, pixels.
    pub margin_px: usize,
    /// Smallest box kept, as a fraction of the map area.
    pub min_area_frac: f32,
}

impl Default for SampleSpec {
    fn default() -> Self {
        Self {
            size: FrameSize::PAPER,
            near_m: 9.0,
            margin_px: 8,
            min_area_frac: 0.03,
        }
    }
}

/// Kinds of scene, cycled so every sample set has all of them.
pub const KINDS: [&str; 5] = ["trees", "poles", "fence", "corridor", "wall"];

/// One generated scene.
pub struct Scene {
    pub kind: &'static str,
    pub baseline_m: f32,
    pub disparity: DisparityMap,
    pub map: GrayImage,
    pub boxes: Vec<NavBox>,
}

struct Depth {
    w: usize,
    h: usize,
    z: Vec<f32>,
}

impl Depth {
    /// Paints a rectangle of columns [u0, u1) and rows [v0, v1) at depth z (z-buffered).
    fn rect(&mut self, u0: f32, u1: f32, v0: f32, v1: f32, z: f32) {
        let clamp = |v: f32, hi: usize| (v.round().max(0.0) as usize).min(hi);
        let (u0, u1) = (clamp(u0, self.w), clamp(u1, self.w));
        let (v0, v1) = (clamp(v0, self.h), clamp(v1, self.h));
        for v in v0..v1 {
            for u in u0..u1 {
                let p = &mut self.z[v * self.w + u];
                *p = p.min(z);
            }
        }
    }
}

/// Generates scene `index` of a set seeded with `seed`.
pub fn scene(spec: &SampleSpec, seed: u64, index: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index);
    let k = Intrinsics::BEBOP1.scaled_to(spec.size);
    let (w, h) = (spec.size.width as usize, spec.size.height as usize);
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
    let kind = KINDS[(index as usize) % KINDS.len()];
    let cam_h: f32 = rng.random_range(1.2..2.0);
    let far: f32 = rng.random_range(25.0..60.0);
    let mut d = Depth {
        w,
        h,
        z: vec![far; w * h],
    };
    // Ground plane: a row v below the horizon sees the ground at Z = cam_h·fy / (v - cy).
    for v in 0..h {
        let dv = v as f32 - cy;
        if dv > 0.0 {
            let z = (cam_h * fy / dv).min(far);
            d.rect(0.0, w as f32, v as f32, v as f32 + 1.0, z);
        }
    }
    // Column u at metric x and depth z: u = cx + fx·x/z; row of height y above the ground:
    // v = cy + fy·(cam_h - y)/z.
    let u_of = |x: f32, z: f32| cx + 0.5 + fx * x / z;
    let v_of = |y: f32, z: f32| cy + 0.5 + fy * (cam_h - y) / z;
    match kind {
        "trees" | "poles" => {
            let n = if kind == "trees" {
                rng.random_range(3..7)
            } else {
                rng.random_range(2..5)
            };
            for _ in 0..n {
                let z: f32 = rng.random_range(2.5..12.0);
                let x: f32 = rng.random_range(-1.1..1.1) * z * cx / fx;
                let wm: f32 = if kind == "trees" {
                    rng.random_range(0.25..0.8)
                } else {
                    rng.random_range(0.08..0.2)
                };
                d.rect(
                    u_of(x - wm / 2.0, z),
                    u_of(x + wm / 2.0, z),
                    0.0,
                    v_of(0.0, z),
                    z,
                );
                if kind == "trees" && rng.random_bool(0.5) {
                    // Canopy: a wide blob high up.
                    let cw: f32 = rng.random_range(1.5..4.0);
                    let y0: f32 = rng.random_range(2.5..4.0);
                    d.rect(
                        u_of(x - cw / 2.0, z),
                        u_of(x + cw / 2.0, z),
                        0.0,
                        v_of(y0, z),
                        z,
                    );
                }
            }
        }
        "fence" => {
            let z: f32 = rng.random_range(3.0..6.0);
            let top: f32 = rng.random_range(cam_h - 0.6..cam_h + 0.3);
            d.rect(0.0, w as f32, v_of(top, z), v_of(0.0, z), z);
            // Posts.
            let mut x = -3.0 * z * cx / fx;
            while x < 3.0 * z * cx / fx {
                d.rect(
                    u_of(x, z),
                    u_of(x + 0.1, z),
                    v_of(top + 0.2, z),
                    v_of(0.0, z),
                    z,
                );
                x += rng.random_range(1.5..3.0);
            }
        }
        "corridor" => {
            let half: f32 = rng.random_range(0.8..1.6);
            let end: f32 = rng.random_range(14.0..30.0);
            let ceil: f32 = rng.random_range(2.4..3.2);
            for u in 0..w {
                let x_over_z = (u as f32 - cx) / fx;
                if x_over_z.abs() > 1e-6 {
                    // Side wall at lateral distance `half`: Z = half / |x/z|.
                    let z = (half / x_over_z.abs()).min(end);
                    d.rect(u as f32, u as f32 + 1.0, 0.0, h as f32, z);
                }
            }
            // Ceiling at height `ceil`: row v above the horizon sees Z = (ceil - cam_h)·fy/(cy - v).
            for v in 0..h {
                let dv = cy - (v as f32);
                if dv > 0.0 {
                    let z = ((ceil - cam_h) * fy / dv).min(end);
                    d.rect(0.0, w as f32, v as f32, v as f32 + 1.0, z);
                }
            }
            d.rect(0.0, w as f32, 0.0, h as f32, end);
        }
        _ => {
            // "wall": across the whole view, 1.5–4 m away: no navigable space.
            let z: f32 = rng.random_range(1.5..4.0);
            d.rect(0.0, w as f32, 0.0, h as f32, z);
        }
    }
    // Disparity at a baseline of 20–30 cm, with a few speckle holes (no estimate).
    let baseline_m: f32 = rng.random_range(0.20..0.30);
    let mut disp: Vec<f32> = d.z.iter().map(|&z| fx * baseline_m / z).collect();
    for _ in 0..rng.random_range(0..6) {
        let (u, v) = (rng.random_range(0..w), rng.random_range(0..h));
        let r = rng.random_range(1..4usize);
        for y in v.saturating_sub(r)..(v + r).min(h) {
            for x in u.saturating_sub(r)..(u + r).min(w) {
                disp[y * w + x] = f32::INFINITY;
            }
        }
    }
    let disparity = DisparityMap::new(spec.size, disp).expect("w*h values");
    let map = normalise(&disparity, &NormaliseConfig::default());
    let obstacle: Vec<bool> = d.z.iter().map(|&z| z < spec.near_m).collect();
    let boxes = label_free_space(&obstacle, w, h, spec);
    Scene {
        kind,
        baseline_m,
        disparity,
        map,
        boxes,
    }
}

/// The boxes of a scene from its obstacle mask (see the module documentation).
pub fn label_free_space(obstacle: &[bool], w: usize, h: usize, spec: &SampleSpec) -> Vec<NavBox> {
    // Grow obstacles by the margin (a square dilation, done as a box filter on a sum table).
    let m = spec.margin_px;
    let mut sum = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        for x in 0..w {
            sum[(y + 1) * (w + 1) + x + 1] =
                obstacle[y * w + x] as u32 + sum[y * (w + 1) + x + 1] + sum[(y + 1) * (w + 1) + x]
                    - sum[y * (w + 1) + x];
        }
    }
    let mut blocked = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(m), (x + m + 1).min(w));
            let (y0, y1) = (y.saturating_sub(m), (y + m + 1).min(h));
            let s = sum[y1 * (w + 1) + x1] + sum[y0 * (w + 1) + x0]
                - sum[y0 * (w + 1) + x1]
                - sum[y1 * (w + 1) + x0];
            blocked[y * w + x] = s > 0;
        }
    }
    let frame = FrameSize::new(w as u32, h as u32);
    let min_area = spec.min_area_frac * (w * h) as f32;
    let mut boxes = Vec::new();
    for _ in 0..deepfly_core::MAX_BOXES {
        let Some((x0, y0, x1, y1)) = largest_free_rect(&blocked, w, h) else {
            break;
        };
        if (((x1 - x0) * (y1 - y0)) as f32) < min_area {
            break;
        }
        boxes.push(
            NavBox::new(x0 as f32, y0 as f32, x1 as f32, y1 as f32, frame)
                .expect("inside the frame"),
        );
        // Later boxes must not overlap this one, nor touch it within the margin.
        for y in y0.saturating_sub(m)..(y1 + m).min(h) {
            for x in x0.saturating_sub(m)..(x1 + m).min(w) {
                blocked[y * w + x] = true;
            }
        }
    }
    sort_left_to_right(&mut boxes);
    boxes
}

/// Largest-area axis-aligned rectangle of free cells, `(x0, y0, x1, y1)` exclusive ends,
/// by the histogram-and-stack method, O(w·h). Ties keep the first found (top-most, left-most).
pub fn largest_free_rect(
    blocked: &[bool],
    w: usize,
    h: usize,
) -> Option<(usize, usize, usize, usize)> {
    let mut heights = vec![0usize; w];
    let mut best: Option<(usize, (usize, usize, usize, usize))> = None;
    let mut stack: Vec<usize> = Vec::with_capacity(w + 1);
    for y in 0..h {
        for x in 0..w {
            heights[x] = if blocked[y * w + x] {
                0
            } else {
                heights[x] + 1
            };
        }
        stack.clear();
        for x in 0..=w {
            let cur = if x < w { heights[x] } else { 0 };
            while let Some(&top) = stack.last() {
                if heights[top] <= cur {
                    break;
                }
                stack.pop();
                let height = heights[top];
                let left = stack.last().map_or(0, |&s| s + 1);
                let area = height * (x - left);
                if best.is_none_or(|(a, _)| area > a) {
                    best = Some((area, (left, y + 1 - height, x, y + 1)));
                }
            }
            stack.push(x);
        }
    }
    best.filter(|(a, _)| *a > 0).map(|(_, r)| r)
}

/// The label of a generated scene: labelled by the generator, except the ones left for people.
pub fn scene_label(scene: &Scene, unlabelled: bool) -> Label {
    if unlabelled {
        Label::default()
    } else {
        Label {
            state: LabelState::Labelled,
            boxes: scene.boxes.clone(),
            ..Label::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn largest_rect_by_hand() {
        // 6x4 grid, '#' blocked:
        //   . . # . . .
        //   . . # . . .
        //   . . . . . .
        //   # . . . . #
        // Largest free rectangle: columns 3..6, rows 0..3 (3x3 = 9); rows 2..4 x cols 1..5 is 8.
        let g = "..#.....#.........#....#";
        let blocked: Vec<bool> = g.chars().map(|c| c == '#').collect();
        assert_eq!(largest_free_rect(&blocked, 6, 4), Some((3, 0, 6, 3)));
        assert_eq!(largest_free_rect(&[true; 4], 2, 2), None);
    }

    #[test]
    fn wall_gives_no_boxes_and_trees_give_ordered_ones() {
        let spec = SampleSpec::default();
        // Index 4 is a "wall" scene: everything within 4 m.
        let wall = scene(&spec, 7, 4);
        assert_eq!(wall.kind, "wall");
        assert!(wall.boxes.is_empty());
        let trees = scene(&spec, 7, 0);
        assert_eq!(trees.kind, "trees");
        assert!(deepfly_core::boxes::is_strictly_left_to_right(&trees.boxes));
        // No box touches an obstacle pixel (bright: nearer than near_m).
        for b in &trees.boxes {
            for y in b.y0 as u32..b.y1 as u32 {
                for x in b.x0 as u32..b.x1 as u32 {
                    let d = trees.disparity.get(x, y);
                    let z = 396.17782 * trees.baseline_m / d;
                    assert!(
                        !d.is_finite() || z >= spec.near_m - 1e-3,
                        "obstacle at ({x},{y})"
                    );
                }
            }
        }
    }
}
