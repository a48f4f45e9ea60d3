//! The automatic labeller: up to three navigable-space boxes from a disparity map, the way
//! the paper's annotators drew them (§4.3): "Each box was annotated such that it covers
//! maximal navigable (dark) area without hitting any bright regions (obstacles)", "regions in
//! the center should be given more preference than regions near edges", "we maintained to
//! avoid navigable spaces that are close to immediate obstacles", "from left to right up to
//! three boxes per image".
//!
//! The rule, exactly:
//! 1. A pixel is an obstacle when its grey level (0–255 map: bright = near) is at least
//!    `obstacle_grey`; obstacles are grown by `margin_px` in every direction (a square
//!    window), the "close to immediate obstacles" rule. What is left is free.
//! 2. Every free pixel has a weight: darker counts more (`(1 - (1 - grey_weight)·g/T)`, so a
//!    black pixel counts 1 and one just below the obstacle level `grey_weight`) and central
//!    counts more (`1 - (1 - edge_weight)·r²/2`, `r` the distance from the centre in half
//!    widths and half heights, so a corner counts `edge_weight`).
//! 3. Candidates are the maximal free rectangles (for each row as bottom edge and each
//!    column, the widest free rectangle as tall as the free run above that pixel — the set
//!    that contains every maximal empty rectangle). A box's score is the sum of its weights.
//! 4. Boxes are taken best score first, at least `min_area` of the map each; a later box
//!    must not share a column with an earlier one (boxes go left to right) and must be a
//!    separate region: where their rows overlap, an obstacle lies between them on every
//!    shared row (else it would be the same gap cut in two).
//! 5. At most `max_boxes` (3), sorted left to right. No free rectangle of `min_area` (a wall
//!    in front) gives no boxes: "no navigable space".
//!
//! Deterministic: ties break by position (top-left first).

use deepfly_core::FrameSize;
use deepfly_core::boxes::{MAX_BOXES, NavBox, sort_left_to_right};
use image::GrayImage;
use serde::{Deserialize, Serialize};

/// Thresholds of the automatic labeller (see the module documentation for the rule).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LabelConfig {
    /// Grey level from which a pixel is a near obstacle ("bright"), 1–255.
    pub obstacle_grey: u8,
    /// Safety margin grown around obstacles, pixels.
    pub margin_px: u32,
    /// Smallest box kept, as a fraction of the map area.
    pub min_area: f32,
    /// Weight of a corner pixel relative to the centre (1 = no centre preference).
    pub edge_weight: f32,
    /// Weight of a free pixel just below `obstacle_grey` relative to a black one.
    pub grey_weight: f32,
    /// At most this many boxes (≤ 3).
    pub max_boxes: usize,
    /// For metric labelling ([`auto_label_depth`]): nearer than this is an obstacle, metres.
    pub near_m: f32,
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            obstacle_grey: 110,
            margin_px: 8,
            min_area: 0.03,
            edge_weight: 0.5,
            grey_weight: 0.5,
            max_boxes: MAX_BOXES,
            near_m: 6.0,
        }
    }
}

impl LabelConfig {
    /// Checks the values a config file may have got wrong; names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.obstacle_grey == 0 {
            return Err(
                "label.obstacle_grey must be 1–255 (0 makes everything an obstacle)".into(),
            );
        }
        if !(self.min_area > 0.0 && self.min_area <= 1.0) {
            return Err(format!(
                "label.min_area must be in (0, 1], got {}",
                self.min_area
            ));
        }
        for (k, v) in [
            ("edge_weight", self.edge_weight),
            ("grey_weight", self.grey_weight),
        ] {
            if !(v > 0.0 && v <= 1.0) {
                return Err(format!("label.{k} must be in (0, 1], got {v}"));
            }
        }
        if self.max_boxes == 0 || self.max_boxes > MAX_BOXES {
            return Err(format!(
                "label.max_boxes must be 1–{MAX_BOXES}, got {}",
                self.max_boxes
            ));
        }
        if !(self.near_m.is_finite() && self.near_m > 0.0) {
            return Err(format!(
                "label.near_m must be > 0 metres, got {}",
                self.near_m
            ));
        }
        Ok(())
    }
}

/// Labels a 0–255 map (bright = near): the boxes, left to right.
pub fn auto_label(map: &GrayImage, cfg: &LabelConfig) -> Vec<NavBox> {
    let (w, h) = (map.width() as usize, map.height() as usize);
    label_grey(map.as_raw(), w, h, cfg)
}

/// Labels from metric depth (metres along the optical axis, row-major; `inf` = sky): depth
/// is turned into the grey a 0–255 map would show if 255 were `near_m·obstacle_grey/255`
/// metres, so "obstacle" means exactly "nearer than `near_m`", then [`auto_label`]'s rule.
pub fn auto_label_depth(depth: &[f32], size: FrameSize, cfg: &LabelConfig) -> Vec<NavBox> {
    let (w, h) = (size.width as usize, size.height as usize);
    assert_eq!(depth.len(), w * h, "one depth per pixel");
    let mut grey = vec![0u8; w * h];
    depth_grey(depth, cfg, &mut grey);
    label_grey(&grey, w, h, cfg)
}

/// [`auto_label_depth`]'s grey per pixel. Multiversioned so that `ceil` and `floor` are the
/// SSE4.1 rounding instruction, not a libm call per pixel (baseline x86-64 has none).
#[multiversion::multiversion(targets("x86_64+avx2+fma", "x86_64+sse4.1"))]
fn depth_grey(depth: &[f32], cfg: &LabelConfig, grey: &mut [u8]) {
    let z255 = cfg.near_m * cfg.obstacle_grey as f32 / 255.0;
    for (g, &z) in grey.iter_mut().zip(depth) {
        *g = if z.is_nan() || z <= 0.0 {
            // No estimate: treat as an obstacle, as the normalisation does.
            255
        } else {
            // Round down so that z = near_m maps just below the obstacle level only when it
            // is farther.
            let g = (255.0 * z255 / z).min(255.0);
            if z < cfg.near_m {
                g.ceil().max(cfg.obstacle_grey as f32) as u8
            } else {
                g.floor().min(cfg.obstacle_grey as f32 - 1.0) as u8
            }
        };
    }
}

#[derive(Debug, Clone, Copy)]
struct Cand {
    score: f64,
    x0: usize,
    x1: usize,
    y0: usize,
    y1: usize,
}

/// The labeller's per-map working memory, kept per thread: fresh, its 3.5 MB at 640x368
/// were page-faulted in on every map (a third of the labelling time).
#[derive(Default)]
struct Scratch {
    raw: Vec<bool>,
    across: Vec<bool>,
    blocked: Vec<bool>,
    weights: Vec<f64>,
    row: Vec<f64>,
    blocked_rows: Vec<u32>,
}

fn label_grey(grey: &[u8], w: usize, h: usize, cfg: &LabelConfig) -> Vec<NavBox> {
    thread_local! {
        static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
    }
    deepfly_core::scratch::with_scratch(&SCRATCH, |s| label_with(s, grey, w, h, cfg))
}

fn label_with(
    scratch: &mut Scratch,
    grey: &[u8],
    w: usize,
    h: usize,
    cfg: &LabelConfig,
) -> Vec<NavBox> {
    if w == 0 || h == 0 {
        return Vec::new();
    }
    let Scratch {
        raw,
        across,
        blocked,
        weights,
        row,
        blocked_rows,
    } = scratch;
    let t = cfg.obstacle_grey.max(1);
    // 1. Obstacles, grown by the margin (a square window): across each row, then down each
    // column — O(1) per pixel whatever the margin.
    let m = cfg.margin_px as usize;
    raw.clear();
    raw.extend(grey.iter().map(|&g| g >= t));
    grow(raw, w, h, m, true, across);
    grow(across, w, h, m, false, blocked);
    let blocked: &[bool] = blocked;
    // 2. Weights: darkness times centrality, the centre term split into x and y parts.
    let (hw, hh) = (w as f64 / 2.0, h as f64 / 2.0);
    let k = (1.0 - cfg.edge_weight as f64) / 2.0;
    let col_term: Vec<f64> = (0..w)
        .map(|x| {
            let rx = (x as f64 + 0.5 - hw) / hw;
            k * rx * rx
        })
        .collect();
    let row_term: Vec<f64> = (0..h)
        .map(|y| {
            let ry = (y as f64 + 0.5 - hh) / hh;
            k * ry * ry
        })
        .collect();
    let dark: Vec<f64> = (0..256)
        .map(|g| 1.0 - (1.0 - cfg.grey_weight as f64) * g as f64 / t as f64)
        .collect();
    sat(w, h, weights, row, |y, out| {
        let (b, g) = (&blocked[y * w..(y + 1) * w], &grey[y * w..(y + 1) * w]);
        let rt = row_term[y];
        for (((o, &b), &g), &ct) in out.iter_mut().zip(b).zip(g).zip(&col_term) {
            *o = if b {
                0.0
            } else {
                dark[g as usize] * (1.0 - ct - rt)
            };
        }
    });
    row_prefix(blocked, w, h, blocked_rows);
    let (weights, blocked_rows): (&[f64], &[u32]) = (weights, blocked_rows);
    // 3. Candidates: maximal free rectangles by the histogram method.
    let min_area = (cfg.min_area as f64 * (w * h) as f64).ceil() as usize;
    let mut heights = vec![0usize; w];
    let mut left = vec![0usize; w];
    let mut right = vec![0usize; w];
    // (height, column): the heights on the stack without a lookup each.
    let mut stack: Vec<(usize, usize)> = Vec::with_capacity(w);
    let mut cands: Vec<Cand> = Vec::new();
    for y in 0..h {
        for (hx, &b) in heights.iter_mut().zip(&blocked[y * w..(y + 1) * w]) {
            *hx = if b { 0 } else { *hx + 1 };
        }
        stack.clear();
        for (x, (&hx, l)) in heights.iter().zip(left.iter_mut()).enumerate() {
            while stack.last().is_some_and(|&(hs, _)| hs >= hx) {
                stack.pop();
            }
            *l = stack.last().map_or(0, |&(_, s)| s + 1);
            stack.push((hx, x));
        }
        stack.clear();
        for (x, (&hx, r)) in heights.iter().zip(right.iter_mut()).enumerate().rev() {
            while stack.last().is_some_and(|&(hs, _)| hs >= hx) {
                stack.pop();
            }
            *r = stack.last().map_or(w, |&(_, s)| s);
            stack.push((hx, x));
        }
        for x in 0..w {
            let hgt = heights[x];
            if hgt == 0 {
                continue;
            }
            // Each rectangle once: from the leftmost column of its run of equal heights.
            if x > left[x] && heights[x - 1] == hgt {
                continue;
            }
            let (x0, x1, y0, y1) = (left[x], right[x], y + 1 - hgt, y + 1);
            // Maximal downwards too: the row below must block it (or be the bottom).
            if y1 < h {
                let below = &blocked_rows[y1 * (w + 1)..(y1 + 1) * (w + 1)];
                if below[x1] == below[x0] {
                    continue;
                }
            }
            if (x1 - x0) * (y1 - y0) < min_area {
                continue;
            }
            cands.push(Cand {
                score: rect_sum(weights, w, x0, x1, y0, y1),
                x0,
                x1,
                y0,
                y1,
            });
        }
    }
    // 4. Best first, deterministic ties.
    cands.sort_unstable_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(a.y0.cmp(&b.y0))
            .then(a.x0.cmp(&b.x0))
            .then(a.y1.cmp(&b.y1))
            .then(a.x1.cmp(&b.x1))
    });
    let mut chosen: Vec<Cand> = Vec::new();
    for c in &cands {
        if chosen.len() >= cfg.max_boxes.min(MAX_BOXES) {
            break;
        }
        let ok = chosen.iter().all(|p| {
            let disjoint = c.x1 <= p.x0 || p.x1 <= c.x0;
            if !disjoint {
                return false;
            }
            let (ra, rb) = (c.y0.max(p.y0), c.y1.min(p.y1));
            let (ca, cb) = if c.x1 <= p.x0 {
                (c.x1, p.x0)
            } else {
                (p.x1, c.x0)
            };
            (ra..rb).all(|y| {
                let row = &blocked_rows[y * (w + 1)..(y + 1) * (w + 1)];
                row[cb] - row[ca] > 0
            })
        });
        if ok {
            chosen.push(*c);
        }
    }
    let frame = FrameSize::new(w as u32, h as u32);
    let mut boxes: Vec<NavBox> = chosen
        .iter()
        .map(|c| {
            NavBox::new(c.x0 as f32, c.y0 as f32, c.x1 as f32, c.y1 as f32, frame)
                .expect("candidate rectangles lie inside the map")
        })
        .collect();
    sort_left_to_right(&mut boxes);
    boxes
}

/// A mask grown by `m` pixels along rows (`across`) or columns: a pixel is set when any
/// pixel within `m` of it on its row (column) is; into `out`. Along rows from each row's
/// prefix counts, down columns by running counts of the window that a whole row advances at
/// once (the image is read row by row): O(1) per pixel whatever the margin.
fn grow(mask: &[bool], w: usize, h: usize, m: usize, across: bool, out: &mut Vec<bool>) {
    out.clear();
    out.resize(w * h, false);
    if across {
        // Along a row, from the row's prefix counts: set pixels in [i − m, i + m].
        let mut prefix = vec![0u32; w + 1];
        for (src, dst) in mask.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
            let mut run = 0;
            for (p, &v) in prefix[1..].iter_mut().zip(src) {
                run += v as u32;
                *p = run;
            }
            for (i, d) in dst.iter_mut().enumerate() {
                *d = prefix[(i + m + 1).min(w)] > prefix[i.saturating_sub(m)];
            }
        }
    } else {
        let row = |i: usize| &mask[i * w..(i + 1) * w];
        let mut count = vec![0u32; w];
        for i in 0..m.min(h) {
            for (c, &v) in count.iter_mut().zip(row(i)) {
                *c += v as u32;
            }
        }
        for (i, dst) in out.chunks_exact_mut(w).enumerate() {
            if i + m < h {
                for (c, &v) in count.iter_mut().zip(row(i + m)) {
                    *c += v as u32;
                }
            }
            if i > m {
                for (c, &v) in count.iter_mut().zip(row(i - m - 1)) {
                    *c -= v as u32;
                }
            }
            for (d, &c) in dst.iter_mut().zip(&count) {
                *d = c > 0;
            }
        }
    }
}

/// Summed-area table into `s`, with a zero first row and column: `(w+1)·(h+1)` values of
/// which `row(y, out)` gives row `y`'s `w` (`f` holds them). Each entry is the one above plus
/// the running sum of its row, the order of a pixel-by-pixel table, so the same bits.
fn sat(w: usize, h: usize, s: &mut Vec<f64>, f: &mut Vec<f64>, row: impl Fn(usize, &mut [f64])) {
    s.clear();
    s.resize((w + 1) * (h + 1), 0.0);
    f.resize(w, 0.0);
    for y in 0..h {
        row(y, f);
        let (above, below) = s.split_at_mut((y + 1) * (w + 1));
        let (above, cur) = (&above[y * (w + 1) + 1..], &mut below[1..w + 1]);
        let mut run = 0.0;
        for ((c, &a), &v) in cur.iter_mut().zip(above).zip(f.iter()) {
            run += v;
            *c = a + run;
        }
    }
}

/// Sum over columns `[x0, x1)` and rows `[y0, y1)`.
fn rect_sum(s: &[f64], w: usize, x0: usize, x1: usize, y0: usize, y1: usize) -> f64 {
    let at = |x: usize, y: usize| s[y * (w + 1) + x];
    at(x1, y1) - at(x0, y1) - at(x1, y0) + at(x0, y0)
}

/// Per-row prefix counts of blocked pixels: row `y` holds `w + 1` counts. Into `p`.
fn row_prefix(blocked: &[bool], w: usize, h: usize, p: &mut Vec<u32>) {
    p.resize((w + 1) * h, 0);
    for (row, b) in p
        .chunks_exact_mut(w + 1)
        .zip(blocked.chunks_exact(w))
        .take(h)
    {
        row[0] = 0;
        let mut run = 0;
        for (o, &v) in row[1..].iter_mut().zip(b) {
            run += v as u32;
            *o = run;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: u32 = 640;
    const H: u32 = 368;

    /// A map of `bright` everywhere with the given rectangles (x0, y0, x1, y1) painted `dark`.
    fn map(bright: u8, dark: u8, rects: &[(u32, u32, u32, u32)]) -> GrayImage {
        GrayImage::from_fn(W, H, |x, y| {
            let inside = rects
                .iter()
                .any(|&(x0, y0, x1, y1)| x >= x0 && x < x1 && y >= y0 && y < y1);
            image::Luma([if inside { dark } else { bright }])
        })
    }

    fn corners(b: &[NavBox]) -> Vec<[f32; 4]> {
        b.iter().map(|b| [b.x0, b.y0, b.x1, b.y1]).collect()
    }

    // Expected boxes below are the dark rectangles shrunk by the 8 px margin on every side
    // that borders an obstacle (not on the map's own edges), worked out by hand.

    #[test]
    fn one_central_gap() {
        let m = map(255, 0, &[(200, 80, 440, 280)]);
        let b = auto_label(&m, &LabelConfig::default());
        assert_eq!(corners(&b), vec![[208.0, 88.0, 432.0, 272.0]]);
    }

    #[test]
    fn two_gaps_left_to_right() {
        // A near trunk between two far gaps; the right gap is the bigger one but slot 0 is
        // still the left one.
        let m = map(230, 10, &[(40, 60, 200, 300), (400, 40, 610, 330)]);
        let b = auto_label(&m, &LabelConfig::default());
        assert_eq!(
            corners(&b),
            vec![[48.0, 68.0, 192.0, 292.0], [408.0, 48.0, 602.0, 322.0]]
        );
    }

    #[test]
    fn wide_fence_with_gap_above() {
        // Paper Fig. 6: far space over the whole top, a near fence and ground below row 150.
        // The box spans the full width (no obstacle at the map's sides) down to 150 - 8.
        let m = map(200, 20, &[(0, 0, 640, 150)]);
        let b = auto_label(&m, &LabelConfig::default());
        assert_eq!(corners(&b), vec![[0.0, 0.0, 640.0, 142.0]]);
    }

    #[test]
    fn wall_everywhere_gives_no_boxes() {
        let m = map(180, 180, &[]);
        assert!(auto_label(&m, &LabelConfig::default()).is_empty());
        // A gap smaller than min_area (3 % of the map = 7066 px) after the margin: none.
        let m = map(255, 0, &[(300, 150, 380, 230)]); // 64 x 64 = 4096 px after the margin
        assert!(auto_label(&m, &LabelConfig::default()).is_empty());
    }

    #[test]
    fn at_most_three_and_the_biggest_three() {
        // Four gaps of different widths separated by near columns; the narrowest (x 560..620)
        // is dropped.
        let rects = [
            (10, 50, 150, 320),
            (170, 50, 330, 320),
            (350, 50, 540, 320),
            (560, 50, 630, 320),
        ];
        let m = map(255, 0, &rects);
        let b = auto_label(&m, &LabelConfig::default());
        assert_eq!(
            corners(&b),
            vec![
                [18.0, 58.0, 142.0, 312.0],
                [178.0, 58.0, 322.0, 312.0],
                [358.0, 58.0, 532.0, 312.0]
            ]
        );
    }

    #[test]
    fn one_gap_is_not_cut_in_two() {
        // An L-shaped free region: a wide band on top and a tall leg on the left. Its two
        // best rectangles overlap in columns, and a column-disjoint piece of the band shares
        // rows with the leg with nothing between: one box only.
        let m = map(255, 0, &[(0, 0, 640, 120), (0, 0, 200, 368)]);
        let b = auto_label(&m, &LabelConfig::default());
        assert_eq!(b.len(), 1, "{:?}", corners(&b));
    }

    #[test]
    fn metric_depth_threshold() {
        // Depth 10 m in a central rectangle, 3 m elsewhere; near_m 6: the same box as the
        // grey map with the gap painted dark.
        let size = FrameSize::new(W, H);
        let depth: Vec<f32> = (0..W * H)
            .map(|i| {
                let (x, y) = (i % W, i / W);
                if (200..440).contains(&x) && (80..280).contains(&y) {
                    10.0
                } else {
                    3.0
                }
            })
            .collect();
        let b = auto_label_depth(&depth, size, &LabelConfig::default());
        assert_eq!(corners(&b), vec![[208.0, 88.0, 432.0, 272.0]]);
        // Exactly near_m counts as free; just nearer is an obstacle.
        let cfg = LabelConfig::default();
        let all = |z: f32| auto_label_depth(&vec![z; (W * H) as usize], size, &cfg);
        assert_eq!(all(6.0).len(), 1);
        assert!(all(5.99).is_empty());
        assert_eq!(corners(&all(f32::INFINITY)), vec![[0.0, 0.0, 640.0, 368.0]]);
    }

    /// The dilation (prefix counts along rows, running counts down columns) equals the
    /// definition: set when any pixel within the square window of radius m is.
    #[test]
    fn grown_mask_equals_brute_force() {
        let (w, h) = (37, 23);
        let mut state = 12345u32;
        let mask: Vec<bool> = (0..w * h)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                state >> 28 == 0
            })
            .collect();
        // The buffers are reused from one margin to the next, as the labeller reuses them.
        let (mut a, mut g) = (vec![true; 3], Vec::new());
        for m in [0, 1, 3, 8, 40] {
            grow(&mask, w, h, m, true, &mut a);
            grow(&a, w, h, m, false, &mut g);
            for y in 0..h {
                for x in 0..w {
                    let any = (y.saturating_sub(m)..(y + m + 1).min(h)).any(|yy| {
                        (x.saturating_sub(m)..(x + m + 1).min(w)).any(|xx| mask[yy * w + xx])
                    });
                    assert_eq!(g[y * w + x], any, "m {m} at ({x}, {y})");
                }
            }
        }
    }

    /// The working memory kept between calls (per thread) leaves no trace: the map of
    /// `two_gaps_left_to_right`, labelled after maps of other sizes and shapes, still gets
    /// the boxes worked out there by hand.
    #[test]
    fn reused_working_memory_gives_the_same_boxes() {
        let a = map(230, 10, &[(40, 60, 200, 300), (400, 40, 610, 330)]);
        let want = vec![[48.0, 68.0, 192.0, 292.0], [408.0, 48.0, 602.0, 322.0]];
        assert_eq!(corners(&auto_label(&a, &LabelConfig::default())), want);
        for (w, h) in [(90, 400), (700, 20)] {
            let other =
                GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 7 + y * 3) % 256) as u8]));
            auto_label(&other, &LabelConfig::default());
            assert_eq!(corners(&auto_label(&a, &LabelConfig::default())), want);
        }
    }

    #[test]
    fn config_errors_name_the_key() {
        let bad = LabelConfig {
            min_area: 0.0,
            ..LabelConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("min_area"));
        let bad = LabelConfig {
            max_boxes: 4,
            ..LabelConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("max_boxes"));
    }
}
