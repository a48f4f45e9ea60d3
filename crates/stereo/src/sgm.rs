//! Semi-global aggregation over 8 paths (Hirschmüller 2008, §3.3).
//!
//! `L_r(p, d) = C(p, d) + min(L_r(p−r, d), L_r(p−r, d±1) + P1, min_k L_r(p−r, k) + P2) − min_k L_r(p−r, k)`
//!
//! Two passes of four paths each: forward (rows top to bottom, left to right: paths from the
//! left, top-left, top and top-right) and backward (the mirror image). Each pass keeps one row
//! of path costs per direction, so memory is the cost volume plus one u16 volume per pass; the
//! two passes run on two threads. Path costs stay below `MAX_COST + P2`, so u16 never
//! overflows: the sum of 8 paths is at most 8 × (62 + P2).

use multiversion::multiversion;

/// Sentinel beyond the disparity range: large, but `+ P1` must not overflow.
const BIG: u16 = 0x3FFF;

/// One path step for one pixel: `prev` and `out` hold `d_count + 2` values with sentinels at
/// both ends; returns `min_d out`.
#[inline(always)]
fn step(c: &[u8], prev: &[u16], prev_min: u16, p1: u16, p2: u16, out: &mut [u16]) -> u16 {
    let n = c.len();
    let (lo, mid, hi) = (&prev[0..n], &prev[1..n + 1], &prev[2..n + 2]);
    let out = &mut out[1..n + 1];
    let jump = prev_min + p2;
    let mut m = u16::MAX;
    for d in 0..n {
        let near = lo[d].min(hi[d]) + p1;
        let v = c[d] as u16 + mid[d].min(near).min(jump) - prev_min;
        out[d] = v;
        m = m.min(v);
    }
    m
}

/// Width, height and number of disparities of a cost volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub w: usize,
    pub h: usize,
    pub d: usize,
}

/// Smoothness penalties P1 (±1 px) and P2 (larger jumps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Penalties {
    pub p1: u16,
    pub p2: u16,
}

/// Aggregates one pass (4 paths) and writes their sum to `out` (`[y][x][d]`, u16).
#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
pub fn pass(cost: &[u8], dims: Dims, pen: Penalties, forward: bool, out: &mut [u16]) {
    let Dims { w, h, d: d_count } = dims;
    let Penalties { p1, p2 } = pen;
    let dp = d_count + 2;
    let fresh = || {
        let mut v = vec![0u16; w * dp];
        for x in 0..w {
            v[x * dp] = BIG;
            v[x * dp + dp - 1] = BIG;
        }
        v
    };
    // Path costs of the previous row (in scan order) and this row, per direction:
    // vertical, diagonal from x-1, diagonal from x+1. Row "before the first" is all zeros,
    // which makes the first pixel of every path L = C.
    let (mut pv, mut pa, mut pb) = (fresh(), fresh(), fresh());
    let (mut cv, mut ca, mut cb) = (fresh(), fresh(), fresh());
    let (mut pv_min, mut pa_min, mut pb_min) = (vec![0u16; w], vec![0u16; w], vec![0u16; w]);
    let (mut cv_min, mut ca_min, mut cb_min) = (vec![0u16; w], vec![0u16; w], vec![0u16; w]);
    let mut zero = vec![0u16; dp];
    zero[0] = BIG;
    zero[dp - 1] = BIG;
    let mut hz = zero.clone();
    let mut hz_next = zero.clone();
    for ys in 0..h {
        let y = if forward { ys } else { h - 1 - ys };
        hz.copy_from_slice(&zero);
        let mut hz_min = 0u16;
        for xs in 0..w {
            let x = if forward { xs } else { w - 1 - xs };
            let c = &cost[(y * w + x) * d_count..(y * w + x + 1) * d_count];
            // Horizontal path: the previous pixel in scan order.
            let mh = step(c, &hz, hz_min, p1, p2, &mut hz_next);
            std::mem::swap(&mut hz, &mut hz_next);
            hz_min = mh;
            // Vertical: same x, previous row.
            cv_min[x] = step(
                c,
                &pv[x * dp..(x + 1) * dp],
                pv_min[x],
                p1,
                p2,
                &mut cv[x * dp..(x + 1) * dp],
            );
            // Diagonals: x - 1 and x + 1 of the previous row (zero outside the image).
            let (a, am) = if x > 0 {
                (&pa[(x - 1) * dp..x * dp], pa_min[x - 1])
            } else {
                (&zero[..], 0)
            };
            ca_min[x] = step(c, a, am, p1, p2, &mut ca[x * dp..(x + 1) * dp]);
            let (b, bm) = if x + 1 < w {
                (&pb[(x + 1) * dp..(x + 2) * dp], pb_min[x + 1])
            } else {
                (&zero[..], 0)
            };
            cb_min[x] = step(c, b, bm, p1, p2, &mut cb[x * dp..(x + 1) * dp]);
            let o = &mut out[(y * w + x) * d_count..(y * w + x + 1) * d_count];
            let (h1, v1, a1, b1) = (
                &hz[1..d_count + 1],
                &cv[x * dp + 1..x * dp + 1 + d_count],
                &ca[x * dp + 1..x * dp + 1 + d_count],
                &cb[x * dp + 1..x * dp + 1 + d_count],
            );
            for d in 0..d_count {
                o[d] = h1[d] + v1[d] + a1[d] + b1[d];
            }
        }
        std::mem::swap(&mut pv, &mut cv);
        std::mem::swap(&mut pa, &mut ca);
        std::mem::swap(&mut pb, &mut cb);
        std::mem::swap(&mut pv_min, &mut cv_min);
        std::mem::swap(&mut pa_min, &mut ca_min);
        std::mem::swap(&mut pb_min, &mut cb_min);
    }
}

/// Both passes, on two threads: `(forward, backward)` sums of four paths each.
pub fn aggregate(cost: &[u8], dims: Dims, pen: Penalties) -> (Vec<u16>, Vec<u16>) {
    let mut f = vec![0u16; cost.len()];
    let mut b = vec![0u16; cost.len()];
    rayon::join(
        || pass(cost, dims, pen, true, &mut f),
        || pass(cost, dims, pen, false, &mut b),
    );
    (f, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_by_hand() {
        // prev = [BIG | 10, 0, 30 | BIG], min 0, P1 = 5, P2 = 20, cost = [1, 2, 3]:
        // d0: min(10, min(BIG, 0) + 5, 0 + 20) = 5  -> 1 + 5 - 0 = 6
        // d1: min(0, min(10, 30) + 5, 20) = 0         -> 2 + 0 = 2
        // d2: min(30, min(0, BIG) + 5, 20) = 5       -> 3 + 5 = 8
        let prev = [BIG, 10, 0, 30, BIG];
        let mut out = [BIG, 0, 0, 0, BIG];
        let m = step(&[1, 2, 3], &prev, 0, 5, 20, &mut out);
        assert_eq!(out, [BIG, 6, 2, 8, BIG]);
        assert_eq!(m, 2);
    }

    #[test]
    fn single_pixel_paths_are_the_cost() {
        // A 1x1 image: every path starts and ends at the pixel, so each of the 4 paths of a
        // pass is C and the pass sum is 4 C.
        let cost = [3u8, 1, 4];
        let (f, b) = aggregate(
            &cost,
            Dims { w: 1, h: 1, d: 3 },
            Penalties { p1: 10, p2: 120 },
        );
        assert_eq!(f, vec![12, 4, 16]);
        assert_eq!(b, f);
    }

    #[test]
    fn smoothing_along_a_row_by_hand() {
        // 2x1 image, 2 disparities, P1 = 1, P2 = 10. Pixel 0 costs [0, 5], pixel 1 [5, 0].
        // Forward horizontal at pixel 1: prev = [0, 5], min 0:
        //   d0: 5 + min(0, 5+1, 10) - 0 = 5; d1: 0 + min(5, 0+1, 10) = 1.
        // Other forward paths at pixel 1 start there: C = [5, 0] each (diagonal from x-1 in
        // the row above does not exist). Sum: [5+5+5+5, 1+0+0+0] = [20, 1].
        let cost = [0u8, 5, 5, 0];
        let (f, _) = aggregate(
            &cost,
            Dims { w: 2, h: 1, d: 2 },
            Penalties { p1: 1, p2: 10 },
        );
        assert_eq!(&f[2..4], &[20, 1]);
    }
}
