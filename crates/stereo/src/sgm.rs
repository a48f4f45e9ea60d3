//! Semi-global aggregation over 8 paths (Hirschmüller 2008, §3.3).
//!
//! `L_r(p, d) = C(p, d) + min(L_r(p−r, d), L_r(p−r, d±1) + P1, min_k L_r(p−r, k) + P2) − min_k L_r(p−r, k)`
//!
//! Two passes of four paths each: forward (rows top to bottom, left to right: paths from the
//! left, top-left, top and top-right) and backward (the mirror image). Each pass keeps one row
//! of path costs per direction, so memory is the cost volume plus one u16 volume per pass; the
//! two passes run on two threads. A path cost never exceeds `MAX_COST + P2` = 62 + P2, so with
//! P2 ≤ 190 path costs fit in u8 — 32 disparities per AVX2 instruction — and the sum of a
//! pass's four paths in u16.

use multiversion::multiversion;

/// Largest P2 for which path costs fit in u8: 62 + 190 < 255.
pub const MAX_P2: u16 = 190;

/// Sentinel beyond the disparity range (additions saturate at it).
const BIG: u8 = u8::MAX;

/// One path step for one pixel: `prev` and `out` hold `d_count + 2` values with sentinels at
/// both ends; returns `min_d out`. `best - prev_min <= P2` and `c <= 62`, so `v` fits in u8.
#[inline(always)]
fn step(c: &[u8], prev: &[u8], prev_min: u8, p1: u8, p2: u8, out: &mut [u8]) -> u8 {
    let n = c.len();
    let (lo, mid, hi) = (&prev[0..n], &prev[1..n + 1], &prev[2..n + 2]);
    let out = &mut out[1..n + 1];
    let jump = prev_min.saturating_add(p2);
    let mut m = u8::MAX;
    for d in 0..n {
        let near = lo[d].min(hi[d]).saturating_add(p1);
        let best = mid[d].min(near).min(jump);
        let v = c[d] + (best - prev_min);
        out[d] = v;
        m = m.min(v);
    }
    m
}

/// One row of `o = h + v + a + b` (path rows padded to `dc + 2` per pixel), widened to u16.
/// A function of its own so that the compiler knows the slices do not overlap, and so that it
/// vectorises.
#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn sum_row(o: &mut [u16], h: &[u8], v: &[u8], a: &[u8], b: &[u8], dc: usize) {
    let dp = dc + 2;
    for ((((o, h), v), a), b) in o
        .chunks_exact_mut(dc)
        .zip(h.chunks_exact(dp))
        .zip(v.chunks_exact(dp))
        .zip(a.chunks_exact(dp))
        .zip(b.chunks_exact(dp))
    {
        let (h, v, a, b) = (&h[1..dc + 1], &v[1..dc + 1], &a[1..dc + 1], &b[1..dc + 1]);
        for d in 0..dc {
            o[d] = h[d] as u16 + v[d] as u16 + a[d] as u16 + b[d] as u16;
        }
    }
}

/// Width, height and number of disparities of a cost volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub w: usize,
    pub h: usize,
    pub d: usize,
}

/// Smoothness penalties P1 (±1 px) and P2 (larger jumps). With `p2_gamma > 0`, P2 follows
/// the image (Hirschmüller 2008, §3.3): across an intensity step |ΔI| the penalty is
/// `max(P1, P2 · γ / (γ + |ΔI|))`, so depth may jump where the image has an edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Penalties {
    pub p1: u16,
    pub p2: u16,
    pub p2_gamma: u16,
}

impl Penalties {
    /// P2 between pixels of intensities `a` and `b` (P1 and P2 are at most [`MAX_P2`]).
    #[inline(always)]
    pub(crate) fn p2_between(&self, a: u8, b: u8) -> u8 {
        if self.p2_gamma == 0 {
            return self.p2 as u8;
        }
        let g = self.p2_gamma as u32;
        ((self.p2 as u32 * g / (g + a.abs_diff(b) as u32)) as u16).max(self.p1) as u8
    }
}

/// Aggregates one pass (4 paths) and writes their sum to `out` (`[y][x][d]`, u16).
///
/// Row by row: the vertical and both diagonal paths of a row depend only on the previous row,
/// so they run over the row in one sweep each; only the horizontal path runs pixel after
/// pixel (right to left in the backward pass).
#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
pub fn pass(cost: &[u8], guide: &[u8], dims: Dims, pen: Penalties, forward: bool, out: &mut [u16]) {
    // Common disparity counts get a version whose sizes the compiler knows, so every step is
    // a few vector instructions without bounds checks; others take the general loop.
    match dims.d {
        16 => pass_fixed::<16, 18>(cost, guide, dims, pen, forward, out),
        32 => pass_fixed::<32, 34>(cost, guide, dims, pen, forward, out),
        48 => pass_fixed::<48, 50>(cost, guide, dims, pen, forward, out),
        64 => pass_fixed::<64, 66>(cost, guide, dims, pen, forward, out),
        80 => pass_fixed::<80, 82>(cost, guide, dims, pen, forward, out),
        96 => pass_fixed::<96, 98>(cost, guide, dims, pen, forward, out),
        128 => pass_fixed::<128, 130>(cost, guide, dims, pen, forward, out),
        _ => pass_any(cost, guide, dims, pen, forward, out),
    }
}

/// The path step with AVX2 intrinsics, 32 disparities per instruction and a scalar tail (the
/// compiler's own code for `step_fixed` spends more on bookkeeping than on the arithmetic).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn step_avx2<const D: usize, const P: usize>(
    c: &[u8; D],
    prev: &[u8; P],
    prev_min: u8,
    p1: u8,
    p2: u8,
    out: &mut [u8; P],
) -> u8 {
    use std::arch::x86_64::*;
    const { assert!(P == D + 2) };
    // SAFETY (whole block): loads at prev + k .. + k + 34 and stores at out + 1 + k .. + k + 33
    // for k + 32 <= D stay inside arrays of D + 2; AVX2 is enabled here and checked by the
    // caller.
    unsafe {
        let jump = _mm256_set1_epi8(prev_min.saturating_add(p2) as i8);
        let pm = _mm256_set1_epi8(prev_min as i8);
        let p1v = _mm256_set1_epi8(p1 as i8);
        let mut m = _mm256_set1_epi8(-1);
        let mut k = 0;
        while k + 32 <= D {
            let pp = prev.as_ptr().add(k);
            let lo = _mm256_loadu_si256(pp as *const __m256i);
            let mid = _mm256_loadu_si256(pp.add(1) as *const __m256i);
            let hi = _mm256_loadu_si256(pp.add(2) as *const __m256i);
            let near = _mm256_adds_epu8(_mm256_min_epu8(lo, hi), p1v);
            let best = _mm256_min_epu8(_mm256_min_epu8(mid, near), jump);
            let cv = _mm256_loadu_si256(c.as_ptr().add(k) as *const __m256i);
            let v = _mm256_add_epi8(cv, _mm256_sub_epi8(best, pm));
            _mm256_storeu_si256(out.as_mut_ptr().add(k + 1) as *mut __m256i, v);
            m = _mm256_min_epu8(m, v);
            k += 32;
        }
        let mut r = _mm_min_epu8(_mm256_castsi256_si128(m), _mm256_extracti128_si256(m, 1));
        r = _mm_min_epu8(r, _mm_srli_si128(r, 8));
        r = _mm_min_epu8(r, _mm_srli_si128(r, 4));
        r = _mm_min_epu8(r, _mm_srli_si128(r, 2));
        r = _mm_min_epu8(r, _mm_srli_si128(r, 1));
        let mm = _mm_cvtsi128_si32(r) as u8;
        // Tail (D = 16, 48, 80): the portable step on what is left.
        if k < D {
            return mm.min(step(&c[k..], &prev[k..], prev_min, p1, p2, &mut out[k..]));
        }
        mm
    }
}

/// [`step_avx2`] where the CPU has it and `D` allows, else [`step_fixed`].
#[inline(always)]
fn step_any<const D: usize, const P: usize>(
    avx2: bool,
    c: &[u8; D],
    prev: &[u8; P],
    prev_min: u8,
    p1: u8,
    p2: u8,
    out: &mut [u8; P],
) -> u8 {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is true only when the CPU reports AVX2.
        return unsafe { step_avx2::<D, P>(c, prev, prev_min, p1, p2, out) };
    }
    let _ = avx2;
    step_fixed(c, prev, prev_min, p1, p2, out)
}

/// One step with compile-time sizes: `P = D + 2` (sentinels at both ends of `prev`, `out`).
#[inline(always)]
fn step_fixed<const D: usize, const P: usize>(
    c: &[u8; D],
    prev: &[u8; P],
    prev_min: u8,
    p1: u8,
    p2: u8,
    out: &mut [u8; P],
) -> u8 {
    const { assert!(P == D + 2) };
    let jump = prev_min.saturating_add(p2);
    let mut m = u8::MAX;
    for d in 0..D {
        let near = prev[d].min(prev[d + 2]).saturating_add(p1);
        let best = prev[d + 1].min(near).min(jump);
        let v = c[d] + (best - prev_min);
        out[d + 1] = v;
        m = m.min(v);
    }
    m
}

/// [`pass`] for `D` disparities known at compile time (`P = D + 2`).
#[inline(always)]
fn pass_fixed<const D: usize, const P: usize>(
    cost: &[u8],
    guide: &[u8],
    dims: Dims,
    pen: Penalties,
    forward: bool,
    out: &mut [u16],
) {
    let Dims { w, h, .. } = dims;
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = false;
    let p1 = pen.p1 as u8;
    let lut: [u8; 256] = std::array::from_fn(|d| pen.p2_between(0, d as u8));
    let p2_of = |a: u8, b: u8| lut[a.abs_diff(b) as usize];
    let mut empty = [0u8; P];
    empty[0] = BIG;
    empty[P - 1] = BIG;
    let fresh = || vec![empty; w];
    let (mut pv, mut pa, mut pb) = (fresh(), fresh(), fresh());
    let (mut cv, mut ca, mut cb) = (fresh(), fresh(), fresh());
    let (mut pv_min, mut pa_min, mut pb_min) = (vec![0u8; w], vec![0u8; w], vec![0u8; w]);
    let (mut cv_min, mut ca_min, mut cb_min) = (vec![0u8; w], vec![0u8; w], vec![0u8; w]);
    let mut hz = fresh();
    for ys in 0..h {
        let y = if forward { ys } else { h - 1 - ys };
        let (crow, _) = cost[y * w * D..(y + 1) * w * D].as_chunks::<D>();
        let g = &guide[y * w..(y + 1) * w];
        let yp = if ys == 0 {
            y
        } else if forward {
            y - 1
        } else {
            y + 1
        };
        let gp = &guide[yp * w..(yp + 1) * w];
        for x in 0..w {
            let c = &crow[x];
            cv_min[x] = step_any(
                avx2,
                c,
                &pv[x],
                pv_min[x],
                p1,
                p2_of(g[x], gp[x]),
                &mut cv[x],
            );
            let (pa_x, pam) = if x > 0 {
                (&pa[x - 1], pa_min[x - 1])
            } else {
                (&empty, 0)
            };
            ca_min[x] = step_any(
                avx2,
                c,
                pa_x,
                pam,
                p1,
                p2_of(g[x], gp[x.saturating_sub(1)]),
                &mut ca[x],
            );
            let (pb_x, pbm) = if x + 1 < w {
                (&pb[x + 1], pb_min[x + 1])
            } else {
                (&empty, 0)
            };
            cb_min[x] = step_any(
                avx2,
                c,
                pb_x,
                pbm,
                p1,
                p2_of(g[x], gp[(x + 1).min(w - 1)]),
                &mut cb[x],
            );
        }
        let mut prev_min = 0u8;
        for xs in 0..w {
            let x = if forward { xs } else { w - 1 - xs };
            let pm = if xs == 0 { 0 } else { prev_min };
            let xp = if xs == 0 {
                x
            } else if forward {
                x - 1
            } else {
                x + 1
            };
            let before = if xs == 0 { empty } else { hz[xp] };
            prev_min = step_any(
                avx2,
                &crow[x],
                &before,
                pm,
                p1,
                p2_of(g[x], g[xp]),
                &mut hz[x],
            );
        }
        sum_row(
            &mut out[y * w * D..(y + 1) * w * D],
            hz.as_flattened(),
            cv.as_flattened(),
            ca.as_flattened(),
            cb.as_flattened(),
            D,
        );
        std::mem::swap(&mut pv, &mut cv);
        std::mem::swap(&mut pa, &mut ca);
        std::mem::swap(&mut pb, &mut cb);
        std::mem::swap(&mut pv_min, &mut cv_min);
        std::mem::swap(&mut pa_min, &mut ca_min);
        std::mem::swap(&mut pb_min, &mut cb_min);
    }
}

/// [`pass`] for any number of disparities.
#[inline(always)]
fn pass_any(cost: &[u8], guide: &[u8], dims: Dims, pen: Penalties, forward: bool, out: &mut [u16]) {
    let Dims { w, h, d: dc } = dims;
    let p1 = pen.p1 as u8;
    // P2 by intensity step, looked up: a division per pixel and path costs more than the step.
    let lut: [u8; 256] = std::array::from_fn(|d| pen.p2_between(0, d as u8));
    let p2_of = |a: u8, b: u8| lut[a.abs_diff(b) as usize];
    let dp = dc + 2;
    let fresh = || {
        let mut v = vec![0u8; w * dp];
        for cell in v.chunks_exact_mut(dp) {
            cell[0] = BIG;
            cell[dp - 1] = BIG;
        }
        v
    };
    // Path costs of the previous row (in scan order) and of this row, per direction:
    // vertical, diagonal from x - 1, diagonal from x + 1. The row "before the first" is all
    // zeros, which makes the first pixel of every path L = C.
    let (mut pv, mut pa, mut pb) = (fresh(), fresh(), fresh());
    let (mut cv, mut ca, mut cb) = (fresh(), fresh(), fresh());
    let (mut pv_min, mut pa_min, mut pb_min) = (vec![0u8; w], vec![0u8; w], vec![0u8; w]);
    let (mut cv_min, mut ca_min, mut cb_min) = (vec![0u8; w], vec![0u8; w], vec![0u8; w]);
    let mut zero = vec![0u8; dp];
    zero[0] = BIG;
    zero[dp - 1] = BIG;
    let mut hz = fresh();
    for ys in 0..h {
        let y = if forward { ys } else { h - 1 - ys };
        let crow = &cost[y * w * dc..(y + 1) * w * dc];
        let g = &guide[y * w..(y + 1) * w];
        // The previous row in scan order (this row itself before the first).
        let yp = if ys == 0 {
            y
        } else if forward {
            y - 1
        } else {
            y + 1
        };
        let gp = &guide[yp * w..(yp + 1) * w];
        // Vertical.
        for (x, (((c, p), o), (pm, om))) in crow
            .chunks_exact(dc)
            .zip(pv.chunks_exact(dp))
            .zip(cv.chunks_exact_mut(dp))
            .zip(pv_min.iter().zip(cv_min.iter_mut()))
            .enumerate()
        {
            *om = step(c, p, *pm, p1, p2_of(g[x], gp[x]), o);
        }
        // Diagonal from x - 1 (zero before the first column).
        for (x, ((c, o), om)) in crow
            .chunks_exact(dc)
            .zip(ca.chunks_exact_mut(dp))
            .zip(ca_min.iter_mut())
            .enumerate()
        {
            let (p, pm) = if x > 0 {
                (&pa[(x - 1) * dp..x * dp], pa_min[x - 1])
            } else {
                (&zero[..], 0)
            };
            *om = step(c, p, pm, p1, p2_of(g[x], gp[x.saturating_sub(1)]), o);
        }
        // Diagonal from x + 1 (zero after the last column).
        for (x, ((c, o), om)) in crow
            .chunks_exact(dc)
            .zip(cb.chunks_exact_mut(dp))
            .zip(cb_min.iter_mut())
            .enumerate()
        {
            let (p, pm) = if x + 1 < w {
                (&pb[(x + 1) * dp..(x + 2) * dp], pb_min[x + 1])
            } else {
                (&zero[..], 0)
            };
            *om = step(c, p, pm, p1, p2_of(g[x], gp[(x + 1).min(w - 1)]), o);
        }
        // Horizontal, in scan order.
        let mut prev_min = 0u8;
        for xs in 0..w {
            let x = if forward { xs } else { w - 1 - xs };
            let c = &crow[x * dc..(x + 1) * dc];
            let (before, here) = if forward {
                let (a, b) = hz.split_at_mut(x * dp);
                (
                    if x > 0 { &a[(x - 1) * dp..] } else { &zero[..] },
                    &mut b[..dp],
                )
            } else {
                let (a, b) = hz.split_at_mut((x + 1) * dp);
                (
                    if x + 1 < w { &b[..dp] } else { &zero[..] },
                    &mut a[x * dp..],
                )
            };
            let pm = if xs == 0 { 0 } else { prev_min };
            let xp = if xs == 0 {
                x
            } else if forward {
                x - 1
            } else {
                x + 1
            };
            prev_min = step(c, before, pm, p1, p2_of(g[x], g[xp]), here);
        }
        // Sum of the four paths.
        sum_row(
            &mut out[y * w * dc..(y + 1) * w * dc],
            &hz,
            &cv,
            &ca,
            &cb,
            dc,
        );
        std::mem::swap(&mut pv, &mut cv);
        std::mem::swap(&mut pa, &mut ca);
        std::mem::swap(&mut pb, &mut cb);
        std::mem::swap(&mut pv_min, &mut cv_min);
        std::mem::swap(&mut pa_min, &mut ca_min);
        std::mem::swap(&mut pb_min, &mut cb_min);
    }
}

/// Both passes, on two threads: `(forward, backward)` sums of four paths each.
pub fn aggregate(cost: &[u8], guide: &[u8], dims: Dims, pen: Penalties) -> (Vec<u16>, Vec<u16>) {
    let (mut f, mut b) = (Vec::new(), Vec::new());
    aggregate_into(cost, guide, dims, pen, &mut f, &mut b);
    (f, b)
}

/// [`aggregate`] into reused buffers (every element is overwritten). Reuse matters: a fresh
/// 30 MB volume costs more in page faults than the aggregation itself.
pub fn aggregate_into(
    cost: &[u8],
    guide: &[u8],
    dims: Dims,
    pen: Penalties,
    f: &mut Vec<u16>,
    b: &mut Vec<u16>,
) {
    crate::mem::resize(f, cost.len(), 0);
    crate::mem::resize(b, cost.len(), 0);
    rayon::join(
        || pass(cost, guide, dims, pen, true, f),
        || pass(cost, guide, dims, pen, false, b),
    );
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
        // (BIG saturates: BIG + P1 stays BIG.)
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
            &[0],
            Dims { w: 1, h: 1, d: 3 },
            Penalties {
                p1: 10,
                p2: 120,
                p2_gamma: 0,
            },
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
            &[0, 0],
            Dims { w: 2, h: 1, d: 2 },
            Penalties {
                p1: 1,
                p2: 10,
                p2_gamma: 0,
            },
        );
        assert_eq!(&f[2..4], &[20, 1]);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_step_equals_the_portable_one() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            // Without AVX2 both sides would be the portable step: nothing to compare.
            eprintln!("skipped: this CPU has no AVX2");
            return;
        }
        let mut rng = 11u32;
        let mut byte = |hi: u32| {
            rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            ((rng >> 16) % hi) as u8
        };
        for _ in 0..200 {
            let c: [u8; 80] = std::array::from_fn(|_| byte(63));
            let mut prev: [u8; 82] = std::array::from_fn(|_| byte(180));
            prev[0] = BIG;
            prev[81] = BIG;
            let pm = *prev[1..81].iter().min().unwrap();
            let (p1, p2) = (byte(12) + 1, byte(170) + 12);
            let (mut a, mut b) = ([BIG; 82], [BIG; 82]);
            let ma = step_fixed(&c, &prev, pm, p1, p2, &mut a);
            let mb = step_any(true, &c, &prev, pm, p1, p2, &mut b);
            assert_eq!((ma, a), (mb, b));
        }
    }

    #[test]
    fn edge_aware_p2_by_hand() {
        let pen = Penalties {
            p1: 10,
            p2: 120,
            p2_gamma: 16,
        };
        // No step: full P2. A step of 16: 120 * 16 / 32 = 60. A huge step: floored at P1.
        assert_eq!(pen.p2_between(100, 100), 120);
        assert_eq!(pen.p2_between(100, 116), 60);
        assert_eq!(pen.p2_between(0, 255), 10);
        assert_eq!(Penalties { p2_gamma: 0, ..pen }.p2_between(0, 255), 120);
    }
}
