//! Rectification of a translation pair (paper §3.1): the drone slides sideways between two
//! frames, but never exactly — the baseline drifts forward/back and up/down and the body
//! rotates a little. The relative motion is estimated from the images themselves and both
//! frames are warped so that epipolar lines become rows.
//!
//! 1. FAST-9 corners (module `features`), the strongest per grid cell so they cover the frame;
//! 2. BRIEF-256 descriptors (module `features`) with fixed, seeded test pairs, matched by Hamming
//!    distance within a window around the same row, with a ratio test and a cross-check;
//! 3. the essential matrix by the normalised 8-point algorithm inside RANSAC (Sampson error in
//!    pixels), re-fitted on the inliers; decomposed into rotation and translation direction,
//!    the one of four that puts the points in front of both cameras;
//! 4. rectifying rotations (Fusiello, Trucco & Verri 2000): new x axis along the baseline, y
//!    perpendicular to it and the mean optical axis; each frame is warped by `K R_rect R_i K⁻¹`.
//!
//! The estimate (baseline direction, rotation, inliers, errors) is reported so that the caller
//! can reject a failed manoeuvre — what the paper needed ORB-SLAM for. Pairs that cannot be
//! rectified give a typed error, never a map.

use crate::features;
use deepfly_core::FrameSize;
use deepfly_core::waypoint::Intrinsics;
use features::Feature;
use image::GrayImage;
use multiversion::multiversion;
use nalgebra::{Matrix3, SMatrix, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Rectification settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RectifyConfig {
    /// FAST-9 threshold (grey levels).
    pub fast_threshold: u8,
    /// Cells with no corner at `fast_threshold` take their strongest corner at this lower
    /// threshold (ORB-SLAM's iniThFAST/minThFAST, 20/7): dim and backlit frames have little
    /// contrast where the obstacles are.
    pub fast_min_threshold: u8,
    /// One corner (the strongest) per cell of this many pixels.
    pub grid_cell: u32,
    /// Largest Hamming distance (of 256 bits) for a match.
    pub max_hamming: u32,
    /// Best match must be closer than this fraction of the second best.
    pub ratio: f32,
    /// Search window for matches: rows, as a fraction of the height.
    pub max_row_shift: f32,
    /// Search window for matches: columns, as a fraction of the width.
    pub max_col_shift: f32,
    /// Most RANSAC iterations.
    pub ransac_iterations: usize,
    /// RANSAC stops once an all-inlier sample has been drawn with this probability, given the
    /// best inlier share so far (Hartley & Zisserman, §4.7.1).
    pub ransac_confidence: f64,
    /// RANSAC inlier threshold: Sampson distance, pixels.
    pub inlier_px: f64,
    /// Fewest inliers accepted.
    pub min_inliers: usize,
    /// Smallest inlier fraction of the matches accepted.
    pub min_inlier_ratio: f64,
    /// Smallest median parallax (pixels, rotation removed): below it nothing moved.
    pub min_parallax_px: f64,
    /// Largest rotation between the frames, degrees.
    pub max_rotation_deg: f64,
    /// Largest forward/back or up/down component of the unit baseline (0.5 = 30°).
    pub max_off_axis: f64,
    /// Seed of RANSAC and of the BRIEF test pairs.
    pub seed: u64,
}

impl Default for RectifyConfig {
    fn default() -> Self {
        Self {
            fast_threshold: 20,
            fast_min_threshold: 7,
            grid_cell: 10,
            max_hamming: 70,
            ratio: 0.85,
            max_row_shift: 0.12,
            max_col_shift: 0.4,
            ransac_iterations: 1000,
            ransac_confidence: 0.999,
            inlier_px: 1.0,
            min_inliers: 30,
            min_inlier_ratio: 0.3,
            min_parallax_px: 1.0,
            max_rotation_deg: 8.0,
            max_off_axis: 0.5,
            seed: 0,
        }
    }
}

/// Why a pair cannot be rectified.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RectifyError {
    #[error("first frame is {first}, second frame is {second}: a pair must have one size")]
    SizeMismatch { first: FrameSize, second: FrameSize },
    #[error("frame is {size}; rectification needs at least 64x64 pixels")]
    TooSmall { size: FrameSize },
    #[error("intrinsics are for {intrinsics}, frames are {frames}, and the aspect ratios differ")]
    Intrinsics {
        intrinsics: FrameSize,
        frames: FrameSize,
    },
    #[error("too little texture: {found} features matched, {needed} needed")]
    TooFewMatches { found: usize, needed: usize },
    #[error("the camera did not move: median parallax {parallax_px:.2} px (rotation removed)")]
    NoMotion { parallax_px: f64 },
    #[error("the motion is not consistent: {inliers} of {matches} matches fit one geometry")]
    Inconsistent { inliers: usize, matches: usize },
    #[error("the motion is not sideways: unit baseline ({:.2}, {:.2}, {:.2}), off-axis limit {limit}", direction[0], direction[1], direction[2])]
    NotSideways { direction: [f64; 3], limit: f64 },
    #[error("the camera rotated {degrees:.1} degrees between the frames (limit {limit})")]
    RotationTooLarge { degrees: f64, limit: f64 },
}

/// The estimated motion between the frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotionEstimate {
    /// Unit vector from the first camera's centre to the second's, in the first camera's frame
    /// (x right, y down, z forward).
    pub direction: [f64; 3],
    /// Rotation of the second camera relative to the first, degrees.
    pub rotation_deg: f64,
    /// The same as an axis × angle vector, radians (first camera's frame).
    pub rotation_vector: [f64; 3],
    /// Cross-checked feature matches.
    pub matches: usize,
    /// Matches that fit the estimated geometry.
    pub inliers: usize,
    /// Median Sampson error of the inliers, pixels.
    pub median_error_px: f64,
    /// Median parallax of the inliers with the rotation removed, pixels.
    pub median_parallax_px: f64,
    /// The second frame is the left view (the camera moved left, as the paper's drone does).
    pub second_is_left: bool,
}

/// A rectified pair: `left` and `right` views with epipolar lines along rows.
#[derive(Debug, Clone)]
pub struct Rectified {
    pub left: GrayImage,
    pub right: GrayImage,
    pub estimate: MotionEstimate,
    /// Maps pixels of the original left-view frame to the rectified left image.
    pub h_left: [[f64; 3]; 3],
    /// Maps pixels of the original right-view frame to the rectified right image.
    pub h_right: [[f64; 3]; 3],
}

struct Match {
    a: (f64, f64),
    b: (f64, f64),
}

/// Smallest distance of a feature from the border: the BRIEF patch (31x31, its test points
/// up to 16 px from the keypoint) stays inside.
const MARGIN: usize = 17;

/// BRIEF test pairs from a seeded Gaussian (sigma 6.6 px in the 31x31 patch, as imageproc's
/// own generator), so descriptors are the same on every run; as offsets from the keypoint,
/// in imageproc's convention (patch coordinate − 14).
fn test_pairs(seed: u64) -> [[(i32, i32); 2]; 256] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xB41E_F000);
    let mut gauss = || loop {
        // Box-Muller.
        let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
        let v = 16.0 + 6.6 * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
        if (0.0..31.0).contains(&v) {
            return v as i32 - 14;
        }
    };
    std::array::from_fn(|_| {
        let p0 = (gauss(), gauss());
        [p0, (gauss(), gauss())]
    })
}

/// The strongest FAST-9 corner per grid cell, away from the BRIEF patch border; a cell with no
/// corner at `fast_threshold` takes its strongest at `fast_min_threshold`. Ties go to the
/// first in raster order. Rows of cells run in parallel.
fn corners(img: &GrayImage, cfg: &RectifyConfig) -> Vec<(u32, u32)> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let cell = cfg.grid_cell.max(4) as usize;
    let gw = w.div_ceil(cell);
    // A corner's FAST score is the largest threshold at which it is still a corner, so the
    // strongest corner of a cell at the lower threshold is its strongest at `fast_threshold`
    // whenever it has one there: one pass serves both.
    let threshold = cfg.fast_min_threshold.min(cfg.fast_threshold);
    let px = img.as_raw();
    let (x0, x1) = (MARGIN, w.saturating_sub(MARGIN));
    if x1 <= x0 || h <= 2 * MARGIN {
        return Vec::new();
    }
    (0..h.div_ceil(cell))
        .into_par_iter()
        .flat_map_iter(|gy| {
            let mut best: Vec<Option<(u8, u32, u32)>> = vec![None; gw];
            let mut m = vec![0u8; w];
            for y in (gy * cell).max(MARGIN)..((gy + 1) * cell).min(h - MARGIN) {
                features::row_arc_minima(px, w, y, x0, x1, &mut m);
                for x in x0..x1 {
                    // Arc minimum m: a corner at thresholds below m, score m − 1.
                    if m[x] > threshold {
                        let (s, b) = (m[x] - 1, &mut best[x / cell]);
                        if b.is_none_or(|(bs, _, _)| s > bs) {
                            *b = Some((s, x as u32, y as u32));
                        }
                    }
                }
            }
            best.into_iter().flatten().map(|(_, x, y)| (x, y))
        })
        .collect()
}

/// Corners and their BRIEF descriptors.
fn detect(img: &GrayImage, cfg: &RectifyConfig, tests: &[[(i32, i32); 2]; 256]) -> Vec<Feature> {
    let (pts, means) = rayon::join(|| corners(img, cfg), || features::box5_means(img));
    features::describe(&means, img.width() as usize, &pts, tests)
}

/// One side's descriptors in row order (ties by index), as separate arrays, so that a search
/// reads the rows within reach contiguously.
struct ByRow {
    idx: Vec<u32>,
    x: Vec<f32>,
    y: Vec<f32>,
    bits: Vec<[u64; 4]>,
}

impl ByRow {
    fn new(d: &[Feature]) -> Self {
        let mut order: Vec<usize> = (0..d.len()).collect();
        order.sort_by_key(|&i| (d[i].y, i));
        Self {
            idx: order.iter().map(|&i| i as u32).collect(),
            x: order.iter().map(|&i| d[i].x as f32).collect(),
            y: order.iter().map(|&i| d[i].y as f32).collect(),
            bits: order.iter().map(|&i| d[i].bits).collect(),
        }
    }

    /// The nearest descriptor to `from` within `max_dx` columns and `max_dy` rows (lowest
    /// index on ties) and the second-nearest distance (`u32::MAX` if none), as
    /// `(index, distance, second)`; `None` when nothing is within reach.
    fn nearest(&self, from: &Feature, max_dx: f32, max_dy: f32) -> Option<(usize, u32, u32)> {
        let fy = from.y as f32;
        let first = self.y.partition_point(|&y| y < fy - max_dy);
        let last = first + self.y[first..].partition_point(|&y| y - fy <= max_dy);
        let r = first..last;
        let (k1, k2) = two_smallest(
            &from.bits,
            from.x as f32,
            max_dx,
            &self.x[r.clone()],
            &self.bits[r.clone()],
            &self.idx[r],
        );
        let (d1, d2) = ((k1 >> 32) as u32, (k2 >> 32) as u32);
        (d1 != u32::MAX).then_some(((k1 & 0xffff_ffff) as usize, d1, d2))
    }
}

/// The two smallest keys `distance << 32 | index` over the candidates, a candidate more than
/// `max_dx` columns away counting as distance `u32::MAX`: the smallest is the nearest
/// descriptor (lowest index on ties), the second holds the smallest distance among the
/// others — whatever order the candidates come in. With the popcount instruction where the
/// CPU has one (without it, `count_ones` is a dozen instructions a word). Independent lanes
/// that the compiler could vectorise measured slower: it kept them in memory.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512vpopcntdq+popcnt",
    "x86_64+avx2+popcnt",
    "x86_64+popcnt",
    "aarch64+neon"
))]
fn two_smallest(
    bits: &[u64; 4],
    fx: f32,
    max_dx: f32,
    xs: &[f32],
    cand: &[[u64; 4]],
    idx: &[u32],
) -> (u64, u64) {
    let (mut k1, mut k2) = (u64::MAX, u64::MAX);
    for ((&x, c), &j) in xs.iter().zip(cand).zip(idx) {
        let h = features::hamming_bits(bits, c);
        let h = if (x - fx).abs() > max_dx { u32::MAX } else { h };
        let key = (h as u64) << 32 | j as u64;
        let (lo, hi) = (k1.min(key), k1.max(key));
        (k1, k2) = (lo, k2.min(hi));
    }
    (k1, k2)
}

/// Cross-checked ratio-test matches within the search window.
fn match_features(
    da: &[Feature],
    db: &[Feature],
    size: FrameSize,
    cfg: &RectifyConfig,
) -> Vec<Match> {
    let (max_dy, max_dx) = (cfg.max_row_shift * size.h(), cfg.max_col_shift * size.w());
    let (ra, rb) = rayon::join(|| ByRow::new(da), || ByRow::new(db));
    da.par_iter()
        .enumerate()
        .filter_map(|(i, a)| {
            let (j, d1, d2) = rb.nearest(a, max_dx, max_dy)?;
            if d1 > cfg.max_hamming || (d1 as f32) >= cfg.ratio * d2 as f32 {
                return None;
            }
            let (back, _, _) = ra.nearest(&db[j], max_dx, max_dy)?;
            (back == i).then(|| Match {
                a: (a.x as f64, a.y as f64),
                b: (db[j].x as f64, db[j].y as f64),
            })
        })
        .collect()
}

/// Refines match positions to sub-pixel precision: the 11x11 patch around each corner of `a`
/// is compared (zero-mean normalised cross-correlation) with `b` at offsets of ±2 px around
/// the match, and a parabola through the best score and its neighbours gives the fraction in
/// x and y. Matches whose best ZNCC is below 0.8 are dropped. The correlation comes from exact
/// integer sums, `(n Σab − Σa Σb) / √((n Σa² − (Σa)²)(n Σb² − (Σb)²))`.
fn refine(a: &GrayImage, b: &GrayImage, matches: Vec<Match>) -> Vec<Match> {
    const R: i64 = 5;
    const S: i64 = 2;
    const D: usize = (2 * R + 1) as usize;
    const N: i64 = (D * D) as i64;
    let (w, h) = (a.width() as i64, a.height() as i64);
    let (pa, pb) = (a.as_raw(), b.as_raw());
    let inside = |cx: i64, cy: i64| cx - R >= 0 && cy - R >= 0 && cx + R < w && cy + R < h;
    matches
        .into_par_iter()
        .filter_map(|m| {
            let (ax, ay) = (m.a.0 as i64, m.a.1 as i64);
            let (bx, by) = (m.b.0 as i64, m.b.1 as i64);
            if !inside(ax, ay) {
                return None;
            }
            let mut ta = [[0u8; D]; D];
            for (k, row) in ta.iter_mut().enumerate() {
                let at = ((ay - R + k as i64) * w + ax - R) as usize;
                row.copy_from_slice(&pa[at..at + D]);
            }
            let (sa, saa) = ta.iter().flatten().fold((0i64, 0i64), |(s, q), &v| {
                let v = v as i64;
                (s + v, q + v * v)
            });
            let va = N * saa - sa * sa;
            if va == 0 {
                // A flat patch: nothing to correlate.
                return None;
            }
            let mut scores = [[f64::NEG_INFINITY; (2 * S + 1) as usize]; (2 * S + 1) as usize];
            for dy in -S..=S {
                for dx in -S..=S {
                    let (cx, cy) = (bx + dx, by + dy);
                    if !inside(cx, cy) {
                        continue;
                    }
                    let (mut sb, mut sbb, mut sab) = (0u32, 0u32, 0u32);
                    for (k, ra) in ta.iter().enumerate() {
                        let at = ((cy - R + k as i64) * w + cx - R) as usize;
                        for (&p, &q) in ra.iter().zip(&pb[at..at + D]) {
                            let (p, q) = (p as u32, q as u32);
                            sb += q;
                            sbb += q * q;
                            sab += p * q;
                        }
                    }
                    let (sb, sbb, sab) = (sb as i64, sbb as i64, sab as i64);
                    let vb = N * sbb - sb * sb;
                    if vb > 0 {
                        scores[(dy + S) as usize][(dx + S) as usize] =
                            (N * sab - sa * sb) as f64 / ((va as f64) * (vb as f64)).sqrt();
                    }
                }
            }
            let (mut best, mut bi, mut bj) = (f64::NEG_INFINITY, 0usize, 0usize);
            for (i, row) in scores.iter().enumerate() {
                for (j, &v) in row.iter().enumerate() {
                    if v > best {
                        (best, bi, bj) = (v, i, j);
                    }
                }
            }
            let n = (2 * S) as usize;
            if best < 0.8 || bi == 0 || bj == 0 || bi == n || bj == n {
                return None;
            }
            let frac = |l: f64, c: f64, r: f64| {
                let den = l - 2.0 * c + r;
                if den < 0.0 {
                    (0.5 * (l - r) / den).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            };
            let fx = frac(scores[bi][bj - 1], best, scores[bi][bj + 1]);
            let fy = frac(scores[bi - 1][bj], best, scores[bi + 1][bj]);
            Some(Match {
                a: m.a,
                b: (
                    (bx + bj as i64 - S) as f64 + fx,
                    (by + bi as i64 - S) as f64 + fy,
                ),
            })
        })
        .collect()
}

fn normalised(k: &Intrinsics, p: (f64, f64)) -> Vector3<f64> {
    Vector3::new((p.0 - k.cx) / k.fx, (p.1 - k.cy) / k.fy, 1.0)
}

/// Least-squares essential matrix from ≥ 8 normalised correspondences (x_bᵀ E x_a = 0),
/// projected onto the essential manifold (singular values s, s, 0).
fn eight_point(pairs: &[(Vector3<f64>, Vector3<f64>)]) -> Option<Matrix3<f64>> {
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (a, b) in pairs {
        let row = SMatrix::<f64, 1, 9>::from_row_slice(&[
            b.x * a.x,
            b.x * a.y,
            b.x,
            b.y * a.x,
            b.y * a.y,
            b.y,
            a.x,
            a.y,
            1.0,
        ]);
        ata += row.transpose() * row;
    }
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let e = eig.eigenvectors.column(imin);
    let m = Matrix3::new(e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7], e[8]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = 0.5 * (svd.singular_values[0] + svd.singular_values[1]);
    Some(u * Matrix3::from_diagonal(&Vector3::new(s, s, 0.0)) * vt)
}

/// Signed Sampson residual in pixels (normalised distance times the mean focal length); its
/// absolute value is the Sampson distance. Least squares needs the sign: with |r| the
/// Gauss-Newton step points the wrong way near zero.
fn sampson_signed_px(e: &Matrix3<f64>, a: &Vector3<f64>, b: &Vector3<f64>, f: f64) -> f64 {
    let ea = e * a;
    let etb = e.transpose() * b;
    let num = b.dot(&ea);
    let den = ea.x * ea.x + ea.y * ea.y + etb.x * etb.x + etb.y * etb.y;
    if den <= 0.0 {
        f64::INFINITY
    } else {
        num / den.sqrt() * f
    }
}

/// Sampson distance in pixels.
fn sampson_px(e: &Matrix3<f64>, a: &Vector3<f64>, b: &Vector3<f64>, f: f64) -> f64 {
    sampson_signed_px(e, a, b, f).abs()
}

/// Rotation and translation (X_b = R X_a + t, |t| = 1) from E: the candidate that puts most
/// points in front of both cameras.
fn decompose(
    e: &Matrix3<f64>,
    pairs: &[(Vector3<f64>, Vector3<f64>)],
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let svd = e.svd(true, true);
    let (mut u, mut vt) = (svd.u?, svd.v_t?);
    if u.determinant() < 0.0 {
        u.column_mut(2).neg_mut();
    }
    if vt.determinant() < 0.0 {
        vt.row_mut(2).neg_mut();
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let t = u.column(2).into_owned();
    let cands = [
        (u * w * vt, t),
        (u * w * vt, -t),
        (u * w.transpose() * vt, t),
        (u * w.transpose() * vt, -t),
    ];
    // Each rotation has a "twisted pair" partner turned 180° about the baseline, with the same
    // E; with mostly far points cheirality barely tells them apart, and a sideways manoeuvre
    // never turns by 90°, so only the small rotations compete.
    let small = |r: &Matrix3<f64>| r.trace() > 1.0; // rotation angle below 90°
    let any_small = cands.iter().any(|(r, _)| small(r));
    cands
        .into_iter()
        .filter(|(r, _)| !any_small || small(r))
        .max_by_key(|(r, t)| {
            pairs
                .iter()
                .filter(|(a, b)| {
                    // Depths s_a, s_b with s_b b = s_a R a + t, least squares.
                    let ra = r * a;
                    let m = nalgebra::Matrix3x2::from_columns(&[ra, -b]);
                    let Some(inv) = (m.transpose() * m).try_inverse() else {
                        return false;
                    };
                    let s = inv * m.transpose() * (-t);
                    s[0] > 0.0 && s[1] > 0.0
                })
                .count()
        })
}

fn skew(t: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
}

/// Levenberg–Marquardt on the (Cauchy-robustified) Sampson errors of the inliers over the 5 degrees of freedom of
/// the motion (rotation increment ω, translation direction on the sphere); the linear 8-point
/// fit minimises an algebraic error, which is biased when the parallax is a few pixels.
fn refine_motion(
    r0: Matrix3<f64>,
    t0: Vector3<f64>,
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    f: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    let model =
        |r: &Matrix3<f64>, t: &Vector3<f64>, p: &[f64; 5]| -> (Matrix3<f64>, Vector3<f64>) {
            let rr = nalgebra::Rotation3::from_scaled_axis(Vector3::new(p[0], p[1], p[2]))
                .into_inner()
                * r;
            // Tangent basis of the sphere at t.
            let helper = if t.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            let b1 = t.cross(&helper).normalize();
            let b2 = t.cross(&b1);
            ((rr), (t + b1 * p[3] + b2 * p[4]).normalize())
        };
    let residuals = |r: &Matrix3<f64>, t: &Vector3<f64>| -> Vec<f64> {
        let e = skew(t) * r;
        // Cauchy loss as a residual transform, so a few wrong matches cannot drag the motion:
        // cost = sum c^2 ln(1 + (r / c)^2), c = 0.5 px.
        const C: f64 = 0.5;
        pairs
            .iter()
            .map(|(a, b)| {
                let r = sampson_signed_px(&e, a, b, f);
                r.signum() * C * (1.0 + (r / C).powi(2)).ln().sqrt()
            })
            .collect()
    };
    let cost = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>();
    let (mut r, mut t) = (r0, t0);
    let mut lambda = 1e-3;
    let mut cur = residuals(&r, &t);
    let mut cur_cost = cost(&cur);
    // JᵀJ and Jᵀr at the current point: a rejected step leaves the point, and so these, as
    // they were, and only the damping changes (most iterations near convergence are
    // rejected steps; recomputing took five residual passes each).
    let mut normal_eq: Option<(nalgebra::Matrix5<f64>, nalgebra::Vector5<f64>)> = None;
    for _ in 0..200 {
        let (jtj, g) = *normal_eq.get_or_insert_with(|| {
            // Forward-difference Jacobian, accumulated straight into JᵀJ and Jᵀr (5x5, 5).
            let h = 1e-7;
            let cols: Vec<Vec<f64>> = (0..5)
                .map(|k| {
                    let mut p = [0.0; 5];
                    p[k] = h;
                    let (rk, tk) = model(&r, &t, &p);
                    residuals(&rk, &tk)
                        .iter()
                        .zip(&cur)
                        .map(|(a, b)| (a - b) / h)
                        .collect()
                })
                .collect();
            let mut jtj = nalgebra::Matrix5::<f64>::zeros();
            let mut g = nalgebra::Vector5::<f64>::zeros();
            for a in 0..5 {
                g[a] = cols[a].iter().zip(&cur).map(|(j, e)| j * e).sum();
                for b in a..5 {
                    let v: f64 = cols[a].iter().zip(&cols[b]).map(|(x, y)| x * y).sum();
                    jtj[(a, b)] = v;
                    jtj[(b, a)] = v;
                }
            }
            (jtj, g)
        });
        let mut hm = jtj;
        for k in 0..5 {
            hm[(k, k)] *= 1.0 + lambda;
        }
        let Some(step) = hm.lu().solve(&(-g)) else {
            break;
        };
        let p = [step[0], step[1], step[2], step[3], step[4]];
        let (rn, tn) = model(&r, &t, &p);
        let next = residuals(&rn, &tn);
        let next_cost = cost(&next);
        if next_cost < cur_cost {
            let gain = (cur_cost - next_cost) / cur_cost.max(f64::MIN_POSITIVE);
            (r, t, cur, cur_cost) = (rn, tn, next, next_cost);
            normal_eq = None;
            lambda = (lambda * 0.3).max(1e-9);
            // Converged: a step of 1e-10 rad (or on the unit sphere) moves nothing by a
            // pixel's billionth; a relative gain under 1e-12 is rounding.
            if step.norm() < 1e-10 || gain < 1e-12 {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e6 {
                break;
            }
        }
    }
    (r, t)
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The sub-pixel feature matches between frames `a` and `b`, as ((xa, ya), (xb, yb)) pixels,
/// for diagnostics and pictures.
pub fn feature_matches(
    a: &GrayImage,
    b: &GrayImage,
    cfg: &RectifyConfig,
) -> Vec<((f64, f64), (f64, f64))> {
    let pairs_t = test_pairs(cfg.seed);
    let size = FrameSize::new(a.width(), a.height());
    let (da, db) = rayon::join(|| detect(a, cfg, &pairs_t), || detect(b, cfg, &pairs_t));
    refine(a, b, match_features(&da, &db, size, cfg))
        .into_iter()
        .map(|m| (m.a, m.b))
        .collect()
}

/// Estimates the motion between frame `a` and frame `b` (same camera `k`), without warping.
/// Returns the estimate and `(R, t)` with `X_b = R X_a + t`.
pub fn estimate(
    a: &GrayImage,
    b: &GrayImage,
    k: &Intrinsics,
    cfg: &RectifyConfig,
) -> Result<(MotionEstimate, Matrix3<f64>, Vector3<f64>), RectifyError> {
    let (sa, sb) = (
        FrameSize::new(a.width(), a.height()),
        FrameSize::new(b.width(), b.height()),
    );
    if sa != sb {
        return Err(RectifyError::SizeMismatch {
            first: sa,
            second: sb,
        });
    }
    if sa.width < 64 || sa.height < 64 {
        return Err(RectifyError::TooSmall { size: sa });
    }
    if (k.size.w() / k.size.h() - sa.w() / sa.h()).abs() > 0.01 {
        return Err(RectifyError::Intrinsics {
            intrinsics: k.size,
            frames: sa,
        });
    }
    let k = k.scaled_to(sa);
    let pairs_t = test_pairs(cfg.seed);
    let (da, db) = rayon::join(|| detect(a, cfg, &pairs_t), || detect(b, cfg, &pairs_t));
    let matches = refine(a, b, match_features(&da, &db, sa, cfg));
    if matches.len() < cfg.min_inliers.max(8) {
        return Err(RectifyError::TooFewMatches {
            found: matches.len(),
            needed: cfg.min_inliers.max(8),
        });
    }
    // Nothing moved: the matches do not move either (checked before fitting, because an
    // essential matrix fitted to no parallax is noise).
    let raw_parallax = median(
        matches
            .iter()
            .map(|m| ((m.a.0 - m.b.0).powi(2) + (m.a.1 - m.b.1).powi(2)).sqrt())
            .collect(),
    );
    if raw_parallax < cfg.min_parallax_px {
        return Err(RectifyError::NoMotion {
            parallax_px: raw_parallax,
        });
    }
    let norm: Vec<(Vector3<f64>, Vector3<f64>)> = matches
        .iter()
        .map(|m| (normalised(&k, m.a), normalised(&k, m.b)))
        .collect();
    let f = 0.5 * (k.fx + k.fy);
    let inliers_of = |e: &Matrix3<f64>| -> Vec<usize> {
        (0..norm.len())
            .filter(|&i| sampson_px(e, &norm[i].0, &norm[i].1, f) < cfg.inlier_px)
            .collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Vec<usize> = Vec::new();
    let mut needed = cfg.ransac_iterations;
    let mut iteration = 0;
    while iteration < needed {
        iteration += 1;
        let mut idx = [0usize; 8];
        for i in 0..8 {
            loop {
                let c = rng.random_range(0..norm.len());
                if !idx[..i].contains(&c) {
                    idx[i] = c;
                    break;
                }
            }
        }
        let sample: Vec<_> = idx.iter().map(|&i| norm[i]).collect();
        let Some(e) = eight_point(&sample) else {
            continue;
        };
        let inl = inliers_of(&e);
        if inl.len() > best.len() {
            best = inl;
            let all_in = (best.len() as f64 / norm.len() as f64).powi(8);
            let n = (1.0 - cfg.ransac_confidence).ln() / (1.0 - all_in).ln();
            if n.is_finite() && n >= 0.0 {
                needed = needed.min(n.ceil() as usize);
            }
        }
    }
    // Re-fit on all inliers, then take the inliers of the re-fit.
    let refit = |ids: &[usize]| eight_point(&ids.iter().map(|&i| norm[i]).collect::<Vec<_>>());
    // Two starting points, each refined with a shrinking inlier threshold: the RANSAC model,
    // and the manoeuvre's own prior (no rotation, a sideways slide). Far points fit any
    // translation, so RANSAC alone can settle on a model that explains only the background;
    // the prior start finds the one that explains the near points too.
    let sampson_all = |r: &Matrix3<f64>, t: &Vector3<f64>| -> Vec<f64> {
        let e = skew(t) * r;
        norm.iter().map(|(a, b)| sampson_px(&e, a, b, f)).collect()
    };
    let anneal =
        |mut r: Matrix3<f64>, mut t: Vector3<f64>| -> (Matrix3<f64>, Vector3<f64>, Vec<usize>) {
            for th in [
                8.0 * cfg.inlier_px,
                4.0 * cfg.inlier_px,
                2.0 * cfg.inlier_px,
                cfg.inlier_px,
                cfg.inlier_px,
            ] {
                let ids: Vec<usize> = sampson_all(&r, &t)
                    .iter()
                    .enumerate()
                    .filter(|(_, e)| **e < th)
                    .map(|(i, _)| i)
                    .collect();
                if ids.len() < 8 {
                    break;
                }
                let sub: Vec<_> = ids.iter().map(|&i| norm[i]).collect();
                (r, t) = refine_motion(r, t, &sub, f);
            }
            let ids = sampson_all(&r, &t)
                .iter()
                .enumerate()
                .filter(|(_, e)| **e < cfg.inlier_px)
                .map(|(i, _)| i)
                .collect();
            (r, t, ids)
        };
    let mut starts = vec![(Matrix3::identity(), Vector3::x())];
    if let Some(e) = refit(&best) {
        let in_pairs: Vec<_> = inliers_of(&e).iter().map(|&i| norm[i]).collect();
        if let Some(rt) = decompose(&e, &in_pairs) {
            starts.push(rt);
        }
    }
    // The two starts on two threads (collected in order, so ties go as before: to the last).
    let (r, t, inl) = starts
        .into_par_iter()
        .map(|(r, t)| anneal(r, t))
        .collect::<Vec<_>>()
        .into_iter()
        .max_by_key(|(_, _, ids)| ids.len())
        .expect("at least the prior");
    if inl.len() < cfg.min_inliers || (inl.len() as f64) < cfg.min_inlier_ratio * norm.len() as f64
    {
        return Err(RectifyError::Inconsistent {
            inliers: inl.len(),
            matches: norm.len(),
        });
    }
    // E fixes t only up to sign: keep the sign that puts the points in front of both cameras.
    let in_pairs: Vec<_> = inl.iter().map(|&i| norm[i]).collect();
    let e = skew(&t) * r;
    let t = match decompose(&e, &in_pairs) {
        Some((_, td)) if td.dot(&t) < 0.0 => -t,
        _ => t,
    };
    let angle = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let rot = nalgebra::Rotation3::from_matrix_unchecked(r);
    let rv = rot.scaled_axis();
    // Centre of camera b in a's frame: C = -Rᵀ t.
    let c = -(r.transpose() * t);
    let dir = c.normalize();
    // Parallax with the rotation removed: b's points rotated back into a's orientation.
    let kx = |v: &Vector3<f64>| (k.fx * v.x / v.z + k.cx, k.fy * v.y / v.z + k.cy);
    let parallax = median(
        inl.iter()
            .map(|&i| {
                let (a, b) = &norm[i];
                let back = r.transpose() * b;
                let (pa, pb) = (kx(a), kx(&back));
                ((pa.0 - pb.0).powi(2) + (pa.1 - pb.1).powi(2)).sqrt()
            })
            .collect(),
    );
    let errors = median(
        inl.iter()
            .map(|&i| sampson_px(&e, &norm[i].0, &norm[i].1, f))
            .collect(),
    );
    let est = MotionEstimate {
        direction: [dir.x, dir.y, dir.z],
        rotation_deg: angle.to_degrees(),
        rotation_vector: [rv.x, rv.y, rv.z],
        matches: norm.len(),
        inliers: inl.len(),
        median_error_px: errors,
        median_parallax_px: parallax,
        second_is_left: dir.x < 0.0,
    };
    if parallax < cfg.min_parallax_px {
        return Err(RectifyError::NoMotion {
            parallax_px: parallax,
        });
    }
    if dir.y.abs() > cfg.max_off_axis || dir.z.abs() > cfg.max_off_axis {
        return Err(RectifyError::NotSideways {
            direction: est.direction,
            limit: cfg.max_off_axis,
        });
    }
    if est.rotation_deg > cfg.max_rotation_deg {
        return Err(RectifyError::RotationTooLarge {
            degrees: est.rotation_deg,
            limit: cfg.max_rotation_deg,
        });
    }
    Ok((est, r, t))
}

/// Warps `img` by the homography `h` (source pixel → output pixel), bilinear, edges clamped.
pub fn warp(img: &GrayImage, h: &Matrix3<f64>) -> GrayImage {
    let (w, hh) = img.dimensions();
    let inv = h.try_inverse().unwrap_or_else(Matrix3::identity);
    let src = img.as_raw();
    let mut out = vec![0u8; (w * hh) as usize];
    // Bands of 16 rows: a task per row costs more than the row.
    out.par_chunks_mut(16 * w as usize)
        .enumerate()
        .for_each(|(band, rows)| {
            for (k, row) in rows.chunks_mut(w as usize).enumerate() {
                warp_row(src, w as usize, hh as usize, &inv, 16 * band + k, row);
            }
        });
    GrayImage::from_raw(w, hh, out).expect("w*h pixels")
}

/// One output row of [`warp`]: the source positions first, in a loop that vectorises (the
/// projective division, the floor, the weights), then the four taps and the blend.
#[multiversion(targets("x86_64+avx2+fma", "x86_64+sse4.1", "aarch64+neon"))]
fn warp_row(src: &[u8], w: usize, h: usize, inv: &Matrix3<f64>, y: usize, row: &mut [u8]) {
    const CHUNK: usize = 64;
    let base = inv * Vector3::new(0.0, y as f64, 1.0);
    let step = inv.column(0).into_owned();
    let (mut ix, mut iy) = ([0i32; CHUNK], [0i32; CHUNK]);
    let (mut fx, mut fy) = ([0f32; CHUNK], [0f32; CHUNK]);
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2");
    for (c, out) in row.chunks_mut(CHUNK).enumerate() {
        let x0 = c * CHUNK;
        for k in 0..out.len() {
            let x = (x0 + k) as f64;
            let (px, py, pz) = (
                base.x + x * step.x,
                base.y + x * step.y,
                base.z + x * step.z,
            );
            let (sx, sy) = (px / pz, py / pz);
            // Far outside the image (or behind the camera) every tap clamps to the edge; the
            // cap keeps the conversion in range.
            let (sx, sy) = (
                sx.clamp(-2.0, w as f64 + 1.0),
                sy.clamp(-2.0, h as f64 + 1.0),
            );
            // floor without a libm call: truncation, one down for negatives.
            let (tx, ty) = (sx as i32, sy as i32);
            let (tx, ty) = (
                tx - ((tx as f64) > sx) as i32,
                ty - ((ty as f64) > sy) as i32,
            );
            (ix[k], iy[k]) = (tx, ty);
            (fx[k], fy[k]) = ((sx - tx as f64) as f32, (sy - ty as f64) as f32);
        }
        let n = out.len();
        #[allow(unused_mut)]
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: only with AVX2, which the CPU reports.
            done = unsafe { taps_avx2(src, w, h, &ix[..n], &iy[..n], &fx[..n], &fy[..n], out) };
        }
        taps(
            src,
            w,
            h,
            &ix[done..n],
            &iy[done..n],
            &fx[done..n],
            &fy[done..n],
            &mut out[done..],
        );
    }
}

/// The bilinear blend of [`warp_row`] for the pixels of `out`: source pixel `(ix, iy)` and
/// its right and lower neighbours (clamped to the image), weights `fx`, `fy`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn taps(
    src: &[u8],
    w: usize,
    h: usize,
    ix: &[i32],
    iy: &[i32],
    fx: &[f32],
    fy: &[f32],
    out: &mut [u8],
) {
    let (wm, hm) = (w as i32 - 1, h as i32 - 1);
    for (k, o) in out.iter_mut().enumerate() {
        let (xa, xb) = (
            ix[k].clamp(0, wm) as usize,
            (ix[k] + 1).clamp(0, wm) as usize,
        );
        let (ya, yb) = (
            iy[k].clamp(0, hm) as usize,
            (iy[k] + 1).clamp(0, hm) as usize,
        );
        let at = |x: usize, y: usize| src[y * w + x] as f32;
        let top = at(xa, ya) + fx[k] * (at(xb, ya) - at(xa, ya));
        let bottom = at(xa, yb) + fx[k] * (at(xb, yb) - at(xa, yb));
        let v = top + fy[k] * (bottom - top);
        // v is in [0, 255]: round half up without a libm call.
        *o = (v + 0.5) as u8;
    }
}

/// [`taps`] eight pixels at a time with AVX2 gathers, to the same bits; returns how many
/// pixels of `out` it did (a multiple of 8; [`taps`] does the rest). One 32-bit gather per
/// row reads both horizontal taps. A column clamp is folded into the weight: left of the
/// image both taps are column 0 (weight 0 on column 1 gives exactly that value), right of it
/// both are column w − 1 (weight 1 on it, from column w − 2: exact, the taps are integers);
/// rows are clamped as they are. A group whose gather would read past the end of `src` (the
/// last row's last columns) is left to [`taps`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn taps_avx2(
    src: &[u8],
    w: usize,
    h: usize,
    ix: &[i32],
    iy: &[i32],
    fx: &[f32],
    fy: &[f32],
    out: &mut [u8],
) -> usize {
    use std::arch::x86_64::*;
    let n = out.len();
    assert!(ix.len() == n && iy.len() == n && fx.len() == n && fy.len() == n);
    if w < 2 || h < 1 || src.len() != w * h || src.len() > i32::MAX as usize {
        return 0;
    }
    let mut done = 0;
    // SAFETY (whole block): loads of 8 values at `done` < n − 7 from slices of length n; the
    // gathers read 4 bytes at offsets checked to be <= src.len() − 4; stores of 8 bytes into
    // `out` at `done`; AVX2 is enabled here and checked by the caller.
    unsafe {
        let zero = _mm256_setzero_si256();
        let (one, half) = (_mm256_set1_ps(1.0), _mm256_set1_ps(0.5));
        let (wv, last_col, last_row) = (
            _mm256_set1_epi32(w as i32),
            _mm256_set1_epi32(w as i32 - 2),
            _mm256_set1_epi32(h as i32 - 1),
        );
        let limit = _mm256_set1_epi32(src.len() as i32 - 4);
        let byte = _mm256_set1_epi32(0xff);
        let base = src.as_ptr() as *const i32;
        while done + 8 <= n {
            let x = _mm256_loadu_si256(ix.as_ptr().add(done) as *const __m256i);
            let y = _mm256_loadu_si256(iy.as_ptr().add(done) as *const __m256i);
            let mut wx = _mm256_loadu_ps(fx.as_ptr().add(done));
            let wy = _mm256_loadu_ps(fy.as_ptr().add(done));
            let left = _mm256_cmpgt_epi32(zero, x);
            let right = _mm256_cmpgt_epi32(x, last_col);
            wx = _mm256_blendv_ps(wx, _mm256_setzero_ps(), _mm256_castsi256_ps(left));
            wx = _mm256_blendv_ps(wx, one, _mm256_castsi256_ps(right));
            let xc = _mm256_min_epi32(_mm256_max_epi32(x, zero), last_col);
            let clamp_row = |r: __m256i| _mm256_min_epi32(_mm256_max_epi32(r, zero), last_row);
            let ya = clamp_row(y);
            let yb = clamp_row(_mm256_add_epi32(y, _mm256_set1_epi32(1)));
            let oa = _mm256_add_epi32(_mm256_mullo_epi32(ya, wv), xc);
            let ob = _mm256_add_epi32(_mm256_mullo_epi32(yb, wv), xc);
            let past =
                _mm256_or_si256(_mm256_cmpgt_epi32(oa, limit), _mm256_cmpgt_epi32(ob, limit));
            if _mm256_movemask_epi8(past) != 0 {
                break;
            }
            let ga = _mm256_i32gather_epi32::<1>(base, oa);
            let gb = _mm256_i32gather_epi32::<1>(base, ob);
            let tap = |g: __m256i, s: i32| {
                _mm256_cvtepi32_ps(_mm256_and_si256(
                    _mm256_srlv_epi32(g, _mm256_set1_epi32(s)),
                    byte,
                ))
            };
            let lerp = |a: __m256i| {
                let (a0, a1) = (tap(a, 0), tap(a, 8));
                _mm256_add_ps(a0, _mm256_mul_ps(wx, _mm256_sub_ps(a1, a0)))
            };
            let (top, bottom) = (lerp(ga), lerp(gb));
            let v = _mm256_add_ps(top, _mm256_mul_ps(wy, _mm256_sub_ps(bottom, top)));
            let r = _mm256_cvttps_epi32(_mm256_add_ps(v, half));
            // 8 x i32 in 0..=255 → 8 bytes.
            let p16 = _mm_packus_epi32(_mm256_castsi256_si128(r), _mm256_extracti128_si256::<1>(r));
            let p8 = _mm_packus_epi16(p16, p16);
            _mm_storel_epi64(out.as_mut_ptr().add(done) as *mut __m128i, p8);
            done += 8;
        }
    }
    done
}

fn to_array(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

/// Estimates the motion from frame `a` to frame `b` and rectifies the pair; the output is
/// ordered as left and right views whichever way the camera moved.
pub fn rectify(
    a: &GrayImage,
    b: &GrayImage,
    k: &Intrinsics,
    cfg: &RectifyConfig,
) -> Result<Rectified, RectifyError> {
    let (est, r, _t) = estimate(a, b, k, cfg)?;
    let k = k.scaled_to(FrameSize::new(a.width(), a.height()));
    let kk = Matrix3::new(k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0);
    let kinv = kk.try_inverse().expect("fx, fy > 0");
    let d = Vector3::from(est.direction);
    // New x axis: from the left camera to the right one.
    let r1 = if d.x >= 0.0 { d } else { -d };
    // Mean optical axis of the two cameras, in a's frame (b's z axis is Rᵀ ẑ).
    let zb = r.transpose() * Vector3::z();
    let zm = (Vector3::z() + zb).normalize();
    let r2 = zm.cross(&r1).normalize();
    let r3 = r1.cross(&r2);
    let rrect = Matrix3::from_rows(&[r1.transpose(), r2.transpose(), r3.transpose()]);
    let ha = kk * rrect * kinv;
    let hb = kk * rrect * r.transpose() * kinv;
    let (wa, wb) = rayon::join(|| warp(a, &ha), || warp(b, &hb));
    Ok(if est.second_is_left {
        Rectified {
            left: wb,
            right: wa,
            estimate: est,
            h_left: to_array(&hb),
            h_right: to_array(&ha),
        }
    } else {
        Rectified {
            left: wa,
            right: wb,
            estimate: est,
            h_left: to_array(&ha),
            h_right: to_array(&hb),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The window search equals the plain definition — over every feature, those within
    /// `max_dy` rows and `max_dx` columns, the lowest (distance, index) and the smallest
    /// distance among the others — on features with many tied distances.
    #[test]
    fn nearest_equals_a_plain_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Descriptors from a pool of 8 with a bit or two flipped: ties and near ties.
        let pool: Vec<[u64; 4]> = (0..8)
            .map(|_| std::array::from_fn(|_| rng.random()))
            .collect();
        let feature = |rng: &mut ChaCha8Rng| {
            let mut bits = pool[rng.random_range(0..8)];
            for _ in 0..rng.random_range(0..3) {
                bits[rng.random_range(0..4)] ^= 1 << rng.random_range(0..64);
            }
            Feature {
                x: rng.random_range(0..640),
                y: rng.random_range(0..368),
                bits,
            }
        };
        let to: Vec<Feature> = (0..500).map(|_| feature(&mut rng)).collect();
        let by = ByRow::new(&to);
        let (max_dx, max_dy) = (0.4 * 640.0, 0.12 * 368.0);
        let mut found = 0;
        for _ in 0..300 {
            let q = feature(&mut rng);
            let (fx, fy) = (q.x as f32, q.y as f32);
            let mut near: Vec<(u32, usize)> = to
                .iter()
                .enumerate()
                .filter(|(_, d)| {
                    let (x, y) = (d.x as f32, d.y as f32);
                    y >= fy - max_dy && y - fy <= max_dy && (x - fx).abs() <= max_dx
                })
                .map(|(j, d)| (q.hamming(d), j))
                .collect();
            near.sort();
            let want = near.first().map(|&(d1, j)| {
                let d2 = near.get(1).map_or(u32::MAX, |&(d, _)| d);
                (j, d1, d2)
            });
            found += want.is_some() as usize;
            assert_eq!(by.nearest(&q, max_dx, max_dy), want);
        }
        assert!(found > 250, "most queries have candidates ({found})");
    }

    /// The corners and descriptors imageproc 0.25 gives (what the rectifier used before
    /// module `features`): the strongest `corners_fast9` corner per cell and `brief` with the
    /// same test pairs.
    fn imageproc_features(img: &GrayImage, cfg: &RectifyConfig) -> Vec<BriefLike> {
        use imageproc::binary_descriptors::BinaryDescriptor;
        use imageproc::binary_descriptors::brief::{TestPair, brief};
        use imageproc::point::Point;
        let (w, h) = img.dimensions();
        let (cell, m) = (cfg.grid_cell, MARGIN as u32);
        let gw = w.div_ceil(cell) as usize;
        let mut best: Vec<Option<(f32, u32, u32)>> = vec![None; gw * h.div_ceil(cell) as usize];
        for c in imageproc::corners::corners_fast9(img, cfg.fast_min_threshold) {
            if c.x < m || c.y < m || c.x + m >= w || c.y + m >= h {
                continue;
            }
            let k = (c.y / cell) as usize * gw + (c.x / cell) as usize;
            if best[k].is_none_or(|(s, _, _)| c.score > s) {
                best[k] = Some((c.score, c.x, c.y));
            }
        }
        let pts: Vec<Point<u32>> = best
            .into_iter()
            .flatten()
            .map(|(_, x, y)| Point::new(x, y))
            .collect();
        let tp = |(x, y): (i32, i32)| Point::new((x + 14) as u32, (y + 14) as u32);
        let pairs: Vec<TestPair> = test_pairs(cfg.seed)
            .iter()
            .map(|[a, b]| TestPair {
                p0: tp(*a),
                p1: tp(*b),
            })
            .collect();
        let (d, _) = brief(img, &pts, 256, Some(&pairs)).expect("inside the margin");
        d.iter()
            .map(|x| BriefLike {
                at: (x.corner.x, x.corner.y),
                dist: d.iter().map(|y| x.hamming_distance(y)).collect(),
            })
            .collect()
    }

    /// A corner and its Hamming distance to every corner of the image.
    #[derive(Debug, PartialEq)]
    struct BriefLike {
        at: (u32, u32),
        dist: Vec<u32>,
    }

    /// The AVX2 blend gives the portable one's bits, on positions inside, across and far
    /// outside every edge (the clamps), on an image whose last row ends the buffer.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_taps_equal_the_portable_ones() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("no AVX2 here: nothing to compare");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (w, h) = (37, 23);
        let src: Vec<u8> = (0..w * h).map(|_| rng.random()).collect();
        let n = 4000;
        let ix: Vec<i32> = (0..n)
            .map(|_| rng.random_range(-2..=w as i32 + 1))
            .collect();
        let iy: Vec<i32> = (0..n)
            .map(|_| rng.random_range(-2..=h as i32 + 1))
            .collect();
        let fx: Vec<f32> = (0..n).map(|_| rng.random()).collect();
        let fy: Vec<f32> = (0..n).map(|_| rng.random()).collect();
        let mut want = vec![0u8; n];
        taps(&src, w, h, &ix, &iy, &fx, &fy, &mut want);
        let mut got = vec![0u8; n];
        // Positions `r`, as warp_row hands them over.
        let at =
            |r: std::ops::Range<usize>| (&ix[r.clone()], &iy[r.clone()], &fx[r.clone()], &fy[r]);
        let mut vector = 0;
        // In groups as warp_row calls it: the vector part, then the rest.
        for start in (0..n).step_by(64) {
            let end = (start + 64).min(n);
            let (x, y, wx, wy) = at(start..end);
            // SAFETY: AVX2 is present (checked above).
            let done = unsafe { taps_avx2(&src, w, h, x, y, wx, wy, &mut got[start..end]) };
            vector += done;
            let (x, y, wx, wy) = at(start + done..end);
            taps(&src, w, h, x, y, wx, wy, &mut got[start + done..end]);
        }
        assert_eq!(got, want);
        assert!(vector > n / 4, "the vector part did {vector} of {n} pixels");
    }

    #[test]
    fn warp_by_hand() {
        // A ramp of 3 grey levels per column and 10 per row (repeating every 10 rows), 40x30.
        let img = GrayImage::from_fn(40, 30, |x, y| image::Luma([(3 * x + 10 * (y % 10)) as u8]));
        // Identity: the same image.
        assert_eq!(warp(&img, &Matrix3::identity()), img);
        // Output (x, y) reads source (x + 0.5, y − 1): the mean of columns x and x + 1 of row
        // y − 1, 3x + 1.5 → rounded half up to 3x + 2; row 0 reads row −1, clamped to row 0;
        // the last column reads columns 39 and 40, clamped to 39.
        let h = Matrix3::new(1.0, 0.0, -0.5, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0);
        let out = warp(&img, &h);
        let src_row = |y: u32| 10 * (y.saturating_sub(1) % 10);
        for (x, y) in [(0, 0), (5, 3), (20, 11), (38, 29)] {
            assert_eq!(
                out.get_pixel(x, y)[0] as u32,
                3 * x + 2 + src_row(y),
                "({x}, {y})"
            );
        }
        assert_eq!(out.get_pixel(39, 5)[0] as u32, 3 * 39 + src_row(5));
        // A projective map (a plane seen at an angle): against the definition in f64 at a
        // few pixels, to within the rounding of the blend.
        let h = Matrix3::new(1.02, 0.01, -1.0, -0.01, 0.99, 2.0, 2e-4, -1e-4, 1.0);
        let out = warp(&img, &h);
        let inv = h.try_inverse().unwrap();
        for (x, y) in [(3u32, 4u32), (17, 9), (30, 25), (1, 28)] {
            let p = inv * Vector3::new(x as f64, y as f64, 1.0);
            let (sx, sy) = (p.x / p.z, p.y / p.z);
            let (x0, y0) = (sx.floor(), sy.floor());
            let at = |i: f64, j: f64| {
                img.get_pixel(i.clamp(0.0, 39.0) as u32, j.clamp(0.0, 29.0) as u32)[0] as f64
            };
            let (fx, fy) = (sx - x0, sy - y0);
            let v = (at(x0, y0) * (1.0 - fx) + at(x0 + 1.0, y0) * fx) * (1.0 - fy)
                + (at(x0, y0 + 1.0) * (1.0 - fx) + at(x0 + 1.0, y0 + 1.0) * fx) * fy;
            let got = out.get_pixel(x, y)[0] as f64;
            assert!((got - v).abs() <= 0.5 + 1e-3, "({x}, {y}): {got} vs {v}");
        }
    }

    #[test]
    fn features_equal_imageprocs_corners_and_descriptors() {
        // Rendered-like frames: smooth value noise with edges and flat patches, and the two
        // contrasts below (the lower threshold's cells).
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let coarse: Vec<u8> = (0..41 * 25).map(|_| rng.random()).collect();
        let smooth = GrayImage::from_fn(320, 190, |x, y| {
            let (cx, cy) = (x / 8, y / 8);
            let (fx, fy) = ((x % 8) as f32 / 8.0, (y % 8) as f32 / 8.0);
            let at = |i: u32, j: u32| coarse[(j * 41 + i) as usize] as f32;
            let top = at(cx, cy) * (1.0 - fx) + at(cx + 1, cy) * fx;
            let bottom = at(cx, cy + 1) * (1.0 - fx) + at(cx + 1, cy + 1) * fx;
            let v = top * (1.0 - fy) + bottom * fy;
            image::Luma([if x > 250 && y < 60 { 128 } else { v as u8 }])
        });
        let cfg = RectifyConfig::default();
        for img in [smooth, two_contrast_image(200, 120)] {
            let ours = detect(&img, &cfg, &test_pairs(cfg.seed));
            let want = imageproc_features(&img, &cfg);
            assert!(want.len() > 100, "{} corners to compare", want.len());
            let got: Vec<BriefLike> = ours
                .iter()
                .map(|x| BriefLike {
                    at: (x.x, x.y),
                    dist: ours.iter().map(|y| x.hamming(y)).collect(),
                })
                .collect();
            assert_eq!(got, want);
        }
    }

    /// Blocky random texture: high contrast (0..255) on the left half, ±8 grey levels around
    /// mid-grey on the right half, as a dim or backlit obstacle would look.
    fn two_contrast_image(w: u32, h: u32) -> GrayImage {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let blocks: Vec<u8> = (0..(w / 3 + 1) * (h / 3 + 1))
            .map(|_| rng.random())
            .collect();
        GrayImage::from_fn(w, h, |x, y| {
            let v = blocks[((y / 3) * (w / 3 + 1) + x / 3) as usize];
            image::Luma([if x < w / 2 { v } else { 120 + v / 16 }])
        })
    }

    #[test]
    fn empty_cells_take_weaker_corners_and_the_others_keep_theirs() {
        let img = two_contrast_image(200, 120);
        let cfg = RectifyConfig::default();
        let both = corners(&img, &cfg);
        let strict = corners(
            &img,
            &RectifyConfig {
                fast_min_threshold: 20,
                ..cfg
            },
        );
        // The ±8 half has no corner at threshold 20; at 7, most of its cells (10 px cells
        // inside the 17 px margin: columns 100..183, rows 17..103, 81 cells) have one.
        let right = |v: &[(u32, u32)]| v.iter().filter(|p| p.0 >= 103).count();
        assert_eq!(right(&strict), 0);
        assert!(
            right(&both) >= 50,
            "{} corners on the dim half",
            right(&both)
        );
        // A cell that has a corner at 20 keeps the same one.
        let cell = |p: &(u32, u32)| (p.0 / cfg.grid_cell, p.1 / cfg.grid_cell);
        assert!(
            strict.len() >= 50,
            "{} corners on the bright half",
            strict.len()
        );
        for p in &strict {
            let q = both.iter().find(|q| cell(q) == cell(p)).expect("cell kept");
            assert_eq!(q, p);
        }
    }
}
