//! From aggregated costs to a dense map: winner-take-all with sub-pixel refinement and a
//! uniqueness test, left-right consistency, speckle removal, hole filling and a median.

use multiversion::multiversion;
use rayon::prelude::*;

/// Marks a pixel without an estimate.
pub const NONE: f32 = f32::NAN;

/// Result of winner-take-all on one row.
pub struct Wta {
    /// Left disparity (sub-pixel), NaN where rejected by uniqueness.
    pub left: Vec<f32>,
    /// Right-view integer disparity from the same volume, NaN outside.
    pub right: Vec<f32>,
    /// (second best − best) / best, for a confidence map.
    pub margin: Vec<f32>,
}

/// WTA over `s = f + b` for every pixel, rows in parallel.
pub fn winner_take_all(
    f: &[u16],
    b: &[u16],
    w: usize,
    h: usize,
    dc: usize,
    uniqueness: f32,
) -> Wta {
    let mut left = vec![NONE; w * h];
    let mut right = vec![NONE; w * h];
    let mut margin = vec![0.0f32; w * h];
    left.par_chunks_mut(w)
        .zip(right.par_chunks_mut(w))
        .zip(margin.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((lrow, rrow), mrow))| {
            let row = &f[y * w * dc..(y + 1) * w * dc];
            let brow = &b[y * w * dc..(y + 1) * w * dc];
            wta_row(row, brow, dc, uniqueness, (lrow, rrow, mrow));
        });
    Wta {
        left,
        right,
        margin,
    }
}

#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn wta_row(
    f: &[u16],
    b: &[u16],
    dc: usize,
    uniqueness: f32,
    out: (&mut [f32], &mut [f32], &mut [f32]),
) {
    let (lrow, rrow, mrow) = out;
    let w = lrow.len();
    let mut best_r = vec![u16::MAX; w];
    let mut s = vec![0u16; dc];
    for x in 0..w {
        let (fo, bo) = (&f[x * dc..(x + 1) * dc], &b[x * dc..(x + 1) * dc]);
        // A path cost is at most 62 + P2, so 8 paths stay below 8 * 4062 for P2 <= 4000.
        for d in 0..dc {
            s[d] = fo[d].saturating_add(bo[d]);
        }
        // Only disparities that keep x - d inside the image.
        let valid = dc.min(x + 1);
        let sv = &s[..valid];
        let (mut best, mut bd) = (u16::MAX, 0usize);
        for (d, &v) in sv.iter().enumerate() {
            if v < best {
                best = v;
                bd = d;
            }
        }
        // Right view: pixel xr = x - d sees cost s(x, d); keep the best d per xr.
        for (d, &v) in sv.iter().enumerate() {
            let xr = x - d;
            if v < best_r[xr] {
                best_r[xr] = v;
                rrow[xr] = d as f32;
            }
        }
        let lo = sv[..bd.saturating_sub(1)]
            .iter()
            .copied()
            .min()
            .unwrap_or(u16::MAX);
        let hi = sv
            .get(bd + 2..)
            .and_then(|r| r.iter().copied().min())
            .unwrap_or(u16::MAX);
        let second = lo.min(hi);
        let m = second.saturating_sub(best) as f32 / best.max(1) as f32;
        mrow[x] = m;
        if m < uniqueness {
            continue;
        }
        // Equiangular (V) fit through (d-1, d, d+1): census costs grow about linearly away
        // from the minimum, where a parabola pulls estimates towards whole pixels.
        let mut dsub = bd as f32;
        if bd > 0 && bd + 1 < valid {
            let (a, c0, c) = (sv[bd - 1] as f32, sv[bd] as f32, sv[bd + 1] as f32);
            let den = 2.0 * (a.max(c) - c0);
            if den > 0.0 {
                dsub += ((a - c) / den).clamp(-0.5, 0.5);
            }
        }
        lrow[x] = dsub;
    }
}

/// Left-right check: keeps `left[x]` when the right view's disparity at `x − d` agrees within
/// `tol`. Returns the occlusion mask: rejected pixels whose partner in the right view has a
/// larger disparity (a nearer surface covers them there), the case to fill from the background.
pub fn left_right_check(left: &mut [f32], right: &[f32], w: usize, tol: f32) -> Vec<bool> {
    let mut occluded = vec![false; left.len()];
    left.par_chunks_mut(w)
        .zip(right.par_chunks(w))
        .zip(occluded.par_chunks_mut(w))
        .for_each(|((l, r), occ)| {
            for x in 0..w {
                let d = l[x];
                if d.is_nan() {
                    continue;
                }
                let xr = x as f32 - d;
                let xi = xr.round() as isize;
                if xi < 0 || xi as usize >= w {
                    l[x] = NONE;
                    occ[x] = true;
                    continue;
                }
                let dr = r[xi as usize];
                if dr.is_nan() || (dr - d).abs() > tol {
                    occ[x] = !dr.is_nan() && dr > d;
                    l[x] = NONE;
                }
            }
        });
    occluded
}

/// Removes connected regions (4-neighbours whose disparities differ by at most `max_diff`)
/// smaller than `max_size` pixels: isolated blobs are usually wrong matches.
pub fn remove_speckles(disp: &mut [f32], w: usize, h: usize, max_size: usize, max_diff: f32) {
    if max_size == 0 {
        return;
    }
    let mut label = vec![0u32; w * h];
    let mut next = 1u32;
    let mut stack = Vec::new();
    let mut members = Vec::new();
    for start in 0..w * h {
        if label[start] != 0 || disp[start].is_nan() {
            continue;
        }
        label[start] = next;
        stack.push(start);
        members.clear();
        while let Some(p) = stack.pop() {
            members.push(p);
            let (x, y) = (p % w, p / w);
            let neighbours = [
                (x > 0).then(|| p - 1),
                (x + 1 < w).then(|| p + 1),
                (y > 0).then(|| p - w),
                (y + 1 < h).then(|| p + w),
            ];
            for q in neighbours.into_iter().flatten() {
                if label[q] == 0 && !disp[q].is_nan() && (disp[q] - disp[p]).abs() <= max_diff {
                    label[q] = next;
                    stack.push(q);
                }
            }
        }
        if members.len() < max_size {
            for &p in &members {
                disp[p] = NONE;
            }
        }
        next += 1;
    }
}

/// Fills every pixel without an estimate (Hirschmüller 2008, §3.5): the nearest estimates in 8
/// directions are collected; occluded pixels take the second-lowest (background, but not a
/// single outlier), other mismatches the median. A map with no estimate at all is filled with 0.
pub fn fill(disp: &mut [f32], occluded: &[bool], w: usize, h: usize) {
    if disp.iter().all(|d| d.is_nan()) {
        disp.fill(0.0);
        return;
    }
    let dirs: [(isize, isize); 8] = [
        (1, 0),
        (-1, 0),
        (0, 1),
        (0, -1),
        (1, 1),
        (-1, -1),
        (1, -1),
        (-1, 1),
    ];
    // For each direction, the nearest valid value seen walking towards the pixel: one sweep.
    let mut near = vec![[NONE; 8]; w * h];
    for (k, &(dx, dy)) in dirs.iter().enumerate() {
        // Visit pixels so that (x - dx, y - dy) comes before (x, y).
        let ys: Vec<usize> = if dy >= 0 {
            (0..h).collect()
        } else {
            (0..h).rev().collect()
        };
        let xs: Vec<usize> = if dx >= 0 {
            (0..w).collect()
        } else {
            (0..w).rev().collect()
        };
        for &y in &ys {
            for &x in &xs {
                let p = y * w + x;
                let (px, py) = (x as isize - dx, y as isize - dy);
                let carried = if px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h {
                    let q = py as usize * w + px as usize;
                    if disp[q].is_nan() {
                        near[q][k]
                    } else {
                        disp[q]
                    }
                } else {
                    NONE
                };
                near[p][k] = carried;
            }
        }
    }
    let filled: Vec<f32> = (0..w * h)
        .into_par_iter()
        .map(|p| {
            if !disp[p].is_nan() {
                return disp[p];
            }
            let mut v: Vec<f32> = near[p].iter().copied().filter(|d| !d.is_nan()).collect();
            if v.is_empty() {
                return 0.0;
            }
            v.sort_by(f32::total_cmp);
            if occluded[p] {
                v[1.min(v.len() - 1)]
            } else {
                v[v.len() / 2]
            }
        })
        .collect();
    disp.copy_from_slice(&filled);
}

/// 3x3 median of a dense map (edges replicated).
pub fn median3(disp: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut v = [0.0f32; 9];
            let mut k = 0;
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let yy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                    let xx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                    v[k] = disp[yy * w + xx];
                    k += 1;
                }
            }
            v.sort_by(f32::total_cmp);
            *o = v[4];
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speckles_go_large_regions_stay() {
        // 6x3: a big region of 5.0 and a 2-pixel island of 20.0.
        let mut d = vec![5.0f32; 18];
        d[7] = 20.0;
        d[8] = 20.0;
        remove_speckles(&mut d, 6, 3, 3, 1.0);
        assert!(d[7].is_nan() && d[8].is_nan());
        assert_eq!(d.iter().filter(|v| !v.is_nan()).count(), 16);
    }

    #[test]
    fn occlusions_fill_from_the_background() {
        // 5x3 map, foreground 20 on the left, background 5 on the right, a hole at (1, 1)
        // marked occluded.
        let w = 5;
        let mut d = vec![
            20.0, 20.0, 5.0, 5.0, 5.0, 20.0, NONE, 5.0, 5.0, 5.0, 20.0, 20.0, 5.0, 5.0, 5.0,
        ];
        let mut occ = vec![false; 15];
        occ[6] = true;
        fill(&mut d, &occ, w, 3);
        // Candidates of pixel (1,1): right 5, left 20, down 20, up 20, down-right 5,
        // up-left 20, up-right 5, down-left 20 -> sorted [5, 5, 5, 20, ...]; second lowest 5.
        assert_eq!(d[6], 5.0);
    }

    #[test]
    fn mismatches_fill_with_the_median() {
        let w = 3;
        let mut d = vec![1.0, 2.0, 3.0, 4.0, NONE, 6.0, 7.0, 8.0, 9.0];
        fill(&mut d, &[false; 9], w, 3);
        // Candidates: 6, 4, 8, 2, 9, 1, 3, 7 -> sorted 1 2 3 4 6 7 8 9; index 4 -> 6.
        assert_eq!(d[4], 6.0);
    }

    #[test]
    fn left_right_consistency() {
        // Left disparities 2 at x = 3, 4; the right view at x - 2 = 1, 2 says 2 and 0.
        let w = 5;
        let mut l = vec![NONE, NONE, NONE, 2.0, 2.0];
        let r = vec![NONE, 2.0, 0.0, NONE, NONE];
        let occ = left_right_check(&mut l, &r, w, 1.0);
        assert_eq!(l[3], 2.0);
        assert!(l[4].is_nan());
        assert!(
            !occ[4],
            "right view's partner is farther (0 < 2): a mismatch, not occlusion"
        );
    }
}
