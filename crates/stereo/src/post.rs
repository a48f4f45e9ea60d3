//! From aggregated costs to a dense map: winner-take-all with sub-pixel refinement and a
//! uniqueness test, left-right consistency, speckle removal, hole filling and a median.

use multiversion::multiversion;
use rayon::prelude::*;

/// Marks a pixel without an estimate.
pub const NONE: f32 = f32::NAN;

/// Result of winner-take-all.
#[derive(Debug, Clone, Default)]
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
    let mut out = Wta {
        left: Vec::new(),
        right: Vec::new(),
        margin: Vec::new(),
    };
    winner_take_all_into(f, b, w, h, dc, uniqueness, &mut out);
    out
}

/// [`winner_take_all`] into reused buffers.
pub fn winner_take_all_into(
    f: &[u16],
    b: &[u16],
    w: usize,
    h: usize,
    dc: usize,
    uniqueness: f32,
    out: &mut Wta,
) {
    for v in [&mut out.left, &mut out.right, &mut out.margin] {
        v.resize(w * h, NONE);
    }
    out.left
        .par_chunks_mut(w)
        .zip(out.right.par_chunks_mut(w))
        .zip(out.margin.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((lrow, rrow), mrow))| {
            let row = &f[y * w * dc..(y + 1) * w * dc];
            let brow = &b[y * w * dc..(y + 1) * w * dc];
            wta_row(row, brow, dc, uniqueness, (lrow, rrow, mrow));
        });
}

#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn wta_row(
    f: &[u16],
    b: &[u16],
    dc: usize,
    uniqueness: f32,
    out: (&mut [f32], &mut [f32], &mut [f32]),
) {
    // Common disparity counts get a version with compile-time sizes (see sgm::pass).
    match dc {
        16 => wta_row_impl::<16>(f, b, dc, uniqueness, out),
        32 => wta_row_impl::<32>(f, b, dc, uniqueness, out),
        48 => wta_row_impl::<48>(f, b, dc, uniqueness, out),
        64 => wta_row_impl::<64>(f, b, dc, uniqueness, out),
        80 => wta_row_impl::<80>(f, b, dc, uniqueness, out),
        96 => wta_row_impl::<96>(f, b, dc, uniqueness, out),
        128 => wta_row_impl::<128>(f, b, dc, uniqueness, out),
        _ => wta_row_impl::<0>(f, b, dc, uniqueness, out),
    }
}

/// Best cost, its disparity, and the best cost away from it (|d - best| > 1) over `D`
/// disparities, updating the right view's window; all branch-free so it vectorises. The
/// argmin packs cost and disparity into one key (cost < 2^11, d < 2^8): the lowest key is the
/// lowest cost at the lowest disparity, as a first-minimum scan.
#[inline(always)]
fn wta_fixed_body<const D: usize>(
    f: &[u16; D],
    b: &[u16; D],
    best_r: &mut [u16; D],
    d_r: &mut [u16; D],
    s: &mut [u16; D],
) -> (u16, usize, u16) {
    // Everything in blocks of 16 lanes (one AVX2 register of u16): loops over whole arrays of
    // D get unrolled completely and then stay scalar; 16-lane blocks vectorise.
    const L: usize = 16;
    let (fc, _) = f.as_chunks::<L>();
    let (bc, _) = b.as_chunks::<L>();
    let lane: [u32; L] = std::array::from_fn(|i| i as u32);
    let mut kmin = [u32::MAX; L];
    {
        let (sc, _) = s.as_chunks_mut::<L>();
        for (c, ((sv, fv), bv)) in sc.iter_mut().zip(fc).zip(bc).enumerate() {
            let base = (c * L) as u32;
            for i in 0..L {
                let v = fv[i].wrapping_add(bv[i]);
                sv[i] = v;
                kmin[i] = kmin[i].min(((v as u32) << 8) | (base + lane[i]));
            }
        }
    }
    let key = kmin.iter().copied().fold(u32::MAX, u32::min);
    let (best, bd) = ((key >> 8) as u16, (key & 0xFF) as usize);
    // Right view: window slot j is column x - (D - 1 - j), i.e. disparity d = D - 1 - j:
    // block c of the window pairs with block (n - 1 - c) of s, reversed.
    let n = D / L;
    let (sc, _) = s.as_chunks::<L>();
    let (brc, _) = best_r.as_chunks_mut::<L>();
    let (drc, _) = d_r.as_chunks_mut::<L>();
    for (c, (bv, dv)) in brc.iter_mut().zip(drc.iter_mut()).enumerate() {
        let src = &sc[n - 1 - c];
        let dbase = (D - 1 - c * L) as u16;
        for i in 0..L {
            let v = src[L - 1 - i];
            let better = v < bv[i];
            bv[i] = if better { v } else { bv[i] };
            dv[i] = if better { dbase - i as u16 } else { dv[i] };
        }
    }
    // Second best away from the best (|d - bd| > 1).
    let mut smin = [u16::MAX; L];
    for (c, sv) in sc.iter().enumerate() {
        let base = (c * L) as u32;
        for i in 0..L {
            let d = base + lane[i];
            let far = d + 1 < bd as u32 || d > bd as u32 + 1;
            smin[i] = smin[i].min(if far { sv[i] } else { u16::MAX });
        }
    }
    let second = smin.iter().copied().fold(u16::MAX, u16::min);
    (best, bd, second)
}

type WtaOut = (u16, usize, u16);

// With AVX2 the kernel is written with intrinsics: the compiler leaves these loops scalar
// (whole-array loops are unrolled first, and 16-lane blocks are not re-vectorised), and this
// stage then costs more than the aggregation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline(never)]
unsafe fn wta_fixed_avx2<const D: usize>(
    f: &[u16; D],
    b: &[u16; D],
    best_r: &mut [u16; D],
    d_r: &mut [u16; D],
    s: &mut [u16; D],
) -> WtaOut {
    use std::arch::x86_64::*;
    const L: usize = 16;
    let n = D / L;
    debug_assert!(D.is_multiple_of(L) && D <= 256);
    // SAFETY (whole block): every load and store below is of 16 u16 at offset c * 16 < D of
    // arrays of exactly D elements; AVX2 is enabled for this function and checked by the caller.
    unsafe {
        let hmin = |v: __m256i| -> u16 {
            let m = _mm_min_epu16(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
            _mm_extract_epi16(_mm_minpos_epu16(m), 0) as u16
        };
        // Sums, and their minimum.
        let mut vmin = _mm256_set1_epi16(-1);
        for c in 0..n {
            let v = _mm256_add_epi16(
                _mm256_loadu_si256(f.as_ptr().add(c * L) as *const __m256i),
                _mm256_loadu_si256(b.as_ptr().add(c * L) as *const __m256i),
            );
            _mm256_storeu_si256(s.as_mut_ptr().add(c * L) as *mut __m256i, v);
            vmin = _mm256_min_epu16(vmin, v);
        }
        let best = hmin(vmin);
        // First disparity with the best cost.
        let bvec = _mm256_set1_epi16(best as i16);
        let mut bd = 0usize;
        for c in 0..n {
            let v = _mm256_loadu_si256(s.as_ptr().add(c * L) as *const __m256i);
            let mask = _mm256_movemask_epi8(_mm256_cmpeq_epi16(v, bvec)) as u32;
            if mask != 0 {
                bd = c * L + (mask.trailing_zeros() / 2) as usize;
                break;
            }
        }
        // Right view: window block c pairs with block n-1-c of s, reversed in its lanes.
        let lane = _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        for c in 0..n {
            let v = _mm256_loadu_si256(s.as_ptr().add((n - 1 - c) * L) as *const __m256i);
            let q = _mm256_permute4x64_epi64(v, 0x1B);
            let rev = _mm256_shufflehi_epi16(_mm256_shufflelo_epi16(q, 0x1B), 0x1B);
            let bp = best_r.as_mut_ptr().add(c * L) as *mut __m256i;
            let dp = d_r.as_mut_ptr().add(c * L) as *mut __m256i;
            let (br, dr) = (_mm256_loadu_si256(bp), _mm256_loadu_si256(dp));
            let nb = _mm256_min_epu16(rev, br);
            // Not better where the minimum is still the old value (ties keep the old one).
            let keep = _mm256_cmpeq_epi16(nb, br);
            let dvec = _mm256_sub_epi16(_mm256_set1_epi16((D - 1 - c * L) as i16), lane);
            _mm256_storeu_si256(bp, nb);
            _mm256_storeu_si256(dp, _mm256_blendv_epi8(dvec, dr, keep));
        }
        // Second best away from the best: lanes with d < bd - 1 or d > bd + 1.
        let lo = _mm256_set1_epi16(bd as i16 - 1);
        let hi = _mm256_set1_epi16(bd as i16 + 1);
        let mut smin = _mm256_set1_epi16(-1);
        for c in 0..n {
            let v = _mm256_loadu_si256(s.as_ptr().add(c * L) as *const __m256i);
            let d = _mm256_add_epi16(_mm256_set1_epi16((c * L) as i16), lane);
            let far = _mm256_or_si256(_mm256_cmpgt_epi16(lo, d), _mm256_cmpgt_epi16(d, hi));
            smin = _mm256_min_epu16(smin, _mm256_blendv_epi8(_mm256_set1_epi16(-1), v, far));
        }
        (best, bd, hmin(smin))
    }
}

#[inline(never)]
fn wta_fixed_plain<const D: usize>(
    f: &[u16; D],
    b: &[u16; D],
    best_r: &mut [u16; D],
    d_r: &mut [u16; D],
    s: &mut [u16; D],
) -> WtaOut {
    wta_fixed_body::<D>(f, b, best_r, d_r, s)
}

fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[inline(always)]
fn wta_fixed<const D: usize>(
    avx2: bool,
    f: &[u16; D],
    b: &[u16; D],
    best_r: &mut [u16; D],
    d_r: &mut [u16; D],
    s: &mut [u16; D],
) -> WtaOut {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: only called when the CPU reports AVX2.
        return unsafe { wta_fixed_avx2::<D>(f, b, best_r, d_r, s) };
    }
    let _ = avx2;
    wta_fixed_plain::<D>(f, b, best_r, d_r, s)
}

#[inline(always)]
fn wta_row_impl<const D: usize>(
    f: &[u16],
    b: &[u16],
    dc: usize,
    uniqueness: f32,
    out: (&mut [f32], &mut [f32], &mut [f32]),
) {
    let (lrow, rrow, mrow) = out;
    let w = lrow.len();
    lrow.fill(NONE);
    // Right view: best cost and disparity per column.
    let mut best_r = vec![u16::MAX; w];
    let mut d_r = vec![u16::MAX; w];
    let mut s = vec![0u16; dc];
    let mut sf = [0u16; D];
    let avx2 = has_avx2();
    for x in 0..w {
        let (fo, bo) = (&f[x * dc..(x + 1) * dc], &b[x * dc..(x + 1) * dc]);
        // Only disparities that keep x - d inside the image.
        let valid = dc.min(x + 1);
        let (best, bd, second, sv): (u16, usize, u16, &[u16]) = if D > 0 && valid == D {
            let lo = x + 1 - D;
            let (best, bd, second) = wta_fixed::<D>(
                avx2,
                fo.try_into().expect("D values"),
                bo.try_into().expect("D values"),
                (&mut best_r[lo..=x]).try_into().expect("D values"),
                (&mut d_r[lo..=x]).try_into().expect("D values"),
                &mut sf,
            );
            (best, bd, second, &sf[..])
        } else {
            // A path cost is at most 62 + P2 <= 252, so 8 paths stay below 2016.
            for d in 0..dc {
                s[d] = fo[d].wrapping_add(bo[d]);
            }
            let sv = &s[..valid];
            let best = sv.iter().copied().fold(u16::MAX, u16::min);
            let bd = sv.iter().position(|&v| v == best).unwrap_or(0);
            // Right view: pixel xr = x - d sees cost s(x, d).
            let lo = x + 1 - valid;
            let pairs = best_r[lo..=x]
                .iter_mut()
                .rev()
                .zip(d_r[lo..=x].iter_mut().rev());
            for ((bv, dv), (d, &v)) in pairs.zip(sv.iter().enumerate()) {
                let better = v < *bv;
                *bv = if better { v } else { *bv };
                *dv = if better { d as u16 } else { *dv };
            }
            let lo_min = sv[..bd.saturating_sub(1)]
                .iter()
                .copied()
                .fold(u16::MAX, u16::min);
            let hi_min = sv
                .get(bd + 2..)
                .map_or(u16::MAX, |r| r.iter().copied().fold(u16::MAX, u16::min));
            (best, bd, lo_min.min(hi_min), sv)
        };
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
    for (r, &d) in rrow.iter_mut().zip(&d_r) {
        *r = if d == u16::MAX { NONE } else { d as f32 };
    }
}

/// Left-right check: keeps `left[x]` when the right view's disparity at `x − d` agrees within
/// `tol`. Returns the occlusion mask: rejected pixels whose partner in the right view has a
/// larger disparity (a nearer surface covers them there), the case to fill from the background.
pub fn left_right_check(left: &mut [f32], right: &[f32], w: usize, tol: f32) -> Vec<bool> {
    let mut occluded = Vec::new();
    left_right_check_into(left, right, w, tol, &mut occluded);
    occluded
}

/// [`left_right_check`] with the occlusion mask in a reused buffer.
pub fn left_right_check_into(
    left: &mut [f32],
    right: &[f32],
    w: usize,
    tol: f32,
    occluded: &mut Vec<bool>,
) {
    // Every value is written below: no need to clear what the last call left.
    occluded.resize(left.len(), false);
    left.par_chunks_mut(w)
        .zip(right.par_chunks(w))
        .zip(occluded.par_chunks_mut(w))
        .for_each(|((l, r), occ)| {
            #[cfg(target_arch = "x86_64")]
            if has_avx2() {
                // SAFETY: only with AVX2, which the CPU reports.
                unsafe { lr_row_avx2(l, r, tol, occ) };
                return;
            }
            lr_row(l, r, tol, occ, 0);
        });
}

/// One row of [`left_right_check_into`] from column `from` on, branch-free.
#[inline(always)]
fn lr_row(l: &mut [f32], r: &[f32], tol: f32, occ: &mut [bool], from: usize) {
    let w = l.len();
    assert!(r.len() == w && occ.len() == w && w > 0);
    for x in from..w {
        let d = l[x];
        // Nearest column, without `round` (a library call on baseline x86-64); false for a
        // pixel without an estimate (NaN).
        let xr = x as f32 - d + 0.5;
        let inside = xr >= 0.0 && xr < w as f32;
        // SAFETY: 0 <= xr < w, so the truncation is exact and in range (0 elsewhere).
        let xi = unsafe { if inside { xr } else { 0.0 }.to_int_unchecked::<i32>() } as usize;
        let dr = r[xi.min(w - 1)];
        let keep = inside && (dr - d).abs() <= tol;
        // Rejected: off the right image, or the right view sees a nearer surface there.
        occ[x] = !d.is_nan() && !keep && (!inside || dr > d);
        l[x] = if keep { d } else { NONE };
    }
}

/// [`lr_row`] eight pixels at a time, the right view read by a gather.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn lr_row_avx2(l: &mut [f32], r: &[f32], tol: f32, occ: &mut [bool]) {
    use std::arch::x86_64::*;
    let w = l.len();
    assert!(r.len() == w && occ.len() == w && w > 0 && w < i32::MAX as usize);
    let mut x = 0;
    let (wf, tolv, half) = (
        _mm256_set1_ps(w as f32),
        _mm256_set1_ps(tol),
        _mm256_set1_ps(0.5),
    );
    let (zero, abs) = (
        _mm256_setzero_ps(),
        _mm256_castsi256_ps(_mm256_set1_epi32(i32::MAX)),
    );
    let lane = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
    while x + 8 <= w {
        // SAFETY: 8 values at x .. x + 8 < w of `l` and `occ`; the gather's indices are
        // truncations of 0 <= xr < w, or 0 (masked), all inside `r`.
        unsafe {
            let d = _mm256_loadu_ps(l.as_ptr().add(x));
            let xr = _mm256_add_ps(
                _mm256_sub_ps(_mm256_add_ps(lane, _mm256_set1_ps(x as f32)), d),
                half,
            );
            // Ordered compares: false for NaN (no estimate).
            let inside = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(xr, zero),
                _mm256_cmp_ps::<_CMP_LT_OQ>(xr, wf),
            );
            let xi = _mm256_cvttps_epi32(_mm256_and_ps(xr, inside));
            let dr = _mm256_i32gather_ps::<4>(r.as_ptr(), xi);
            let diff = _mm256_and_ps(_mm256_sub_ps(dr, d), abs);
            let keep = _mm256_and_ps(inside, _mm256_cmp_ps::<_CMP_LE_OQ>(diff, tolv));
            let valid = _mm256_cmp_ps::<_CMP_ORD_Q>(d, d);
            let reject = _mm256_or_ps(
                _mm256_andnot_ps(inside, valid),
                _mm256_cmp_ps::<_CMP_GT_OQ>(dr, d),
            );
            let o = _mm256_andnot_ps(keep, _mm256_and_ps(valid, reject));
            _mm256_storeu_ps(
                l.as_mut_ptr().add(x),
                _mm256_blendv_ps(_mm256_set1_ps(NONE), d, keep),
            );
            let bits = _mm256_movemask_ps(o) as usize;
            // Eight bools (0 or 1) from the mask's bits (a fold over the bits took 1 % of a
            // frame): the multiply copies the 8 bits into every byte, the mask keeps bit i
            // in byte i, and adding 0x7F carries a set bit to bit 7 (never out of the byte).
            let t = (bits as u64).wrapping_mul(0x0101_0101_0101_0101) & 0x8040_2010_0804_0201;
            let bytes = ((t + 0x7F7F_7F7F_7F7F_7F7F) >> 7) & 0x0101_0101_0101_0101;
            std::ptr::write_unaligned(occ.as_mut_ptr().add(x) as *mut u64, bytes);
        }
        x += 8;
    }
    lr_row(l, r, tol, occ, x);
}

/// Removes connected regions (4-neighbours whose disparities differ by at most `max_diff`)
/// smaller than `max_size` pixels: isolated blobs are usually wrong matches.
///
/// Connected components by union-find over row runs (a run: consecutive estimates of a row,
/// each within `max_diff` of the last), the same regions a flood fill finds. Each row becomes
/// three bit masks (estimates, run starts, and pixels within `max_diff` of the one above),
/// built in vector lanes; a row's runs are read off its masks a run at a time, not a pixel at
/// a time, so smooth rows of a few long runs cost little. Runs of consecutive rows are joined
/// where they overlap and a pixel of the overlap is close to the one above it. Rows are
/// masked, listed and cleared in parallel, and the joins run in two halves at once.
pub fn remove_speckles(disp: &mut [f32], w: usize, h: usize, max_size: usize, max_diff: f32) {
    if max_size == 0 || w == 0 || h == 0 {
        return;
    }
    assert!(disp.len() == w * h && w * h < u32::MAX as usize);
    // Kept per thread: fresh memory would be page-faulted in every call.
    thread_local! {
        static SPECKLES: std::cell::RefCell<Speckles> = std::cell::RefCell::default();
    }
    crate::with_scratch(&SPECKLES, |sp| sp.run(disp, w, h, max_size, max_diff));
}

/// The working memory of [`remove_speckles`]: per row, `words` u64 of each mask, and room
/// for `cap` = w runs (each pixel may start one); runs are numbered `y · cap + i`, so that
/// the halves of the image own separate ranges.
#[derive(Debug, Default)]
struct Speckles {
    valid: Vec<u64>,
    starts: Vec<u64>,
    close: Vec<u64>,
    count: Vec<u32>,
    start: Vec<u32>,
    end: Vec<u32>,
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl Speckles {
    fn run(&mut self, disp: &mut [f32], w: usize, h: usize, max_size: usize, max_diff: f32) {
        let words = w.div_ceil(64);
        let cap = w;
        // Every value read below is written first: the buffers only grow (the two levels of
        // the pyramid alternate on one thread, and a shrink and regrow would zero them).
        fn at_least<T: Copy + Default>(v: &mut Vec<T>, n: usize) -> &mut [T] {
            if v.len() < n {
                v.resize(n, T::default());
            }
            &mut v[..n]
        }
        let (valid, starts, close) = (
            at_least(&mut self.valid, h * words),
            at_least(&mut self.starts, h * words),
            at_least(&mut self.close, h * words),
        );
        let count = at_least(&mut self.count, h);
        let (start, end) = (
            at_least(&mut self.start, h * cap),
            at_least(&mut self.end, h * cap),
        );
        let (parent, size) = (
            at_least(&mut self.parent, h * cap),
            at_least(&mut self.size, h * cap),
        );
        // 1. Masks and runs, rows in parallel.
        let d: &[f32] = disp;
        valid
            .par_chunks_mut(words)
            .zip(starts.par_chunks_mut(words))
            .zip(close.par_chunks_mut(words))
            .zip(count.par_iter_mut())
            .zip(start.par_chunks_mut(cap).zip(end.par_chunks_mut(cap)))
            .zip(parent.par_chunks_mut(cap).zip(size.par_chunks_mut(cap)))
            .enumerate()
            .for_each(
                |(y, (((((valid, starts), close), count), (start, end)), (parent, size)))| {
                    let row = &d[y * w..(y + 1) * w];
                    let above = (y > 0).then(|| &d[(y - 1) * w..y * w]);
                    row_masks(row, above, max_diff, valid, starts, close);
                    let n = list_runs(valid, starts, start, end);
                    *count = n as u32;
                    for i in 0..n {
                        parent[i] = (y * cap + i) as u32;
                        size[i] = end[i] - start[i];
                    }
                },
            );
        // 2. Joins of rows y − 1 and y: the two halves of the map in parallel (each only
        //    touches the runs of its rows), then the rows where they meet.
        let (start, end, close, count): (&[u32], &[u32], &[u64], &[u32]) =
            (start, end, close, count);
        let join = |parent: &mut [u32], size: &mut [u32], base: usize, y: usize| {
            let (a0, b0) = ((y - 1) * cap, y * cap);
            let (na, nb) = (count[y - 1] as usize, count[y] as usize);
            let close = &close[y * words..(y + 1) * words];
            let (mut i, mut j) = (0, 0);
            while i < na && j < nb {
                let (sa, ea) = (start[a0 + i] as usize, end[a0 + i] as usize);
                let (sb, eb) = (start[b0 + j] as usize, end[b0 + j] as usize);
                let (lo, hi) = (sa.max(sb), ea.min(eb));
                if lo < hi && any_in(close, lo, hi) {
                    union(parent, size, base, (a0 + i) as u32, (b0 + j) as u32);
                }
                // The run that ends first meets no later run of the other row.
                if ea <= eb {
                    i += 1;
                }
                if eb <= ea {
                    j += 1;
                }
            }
        };
        let m = h / 2;
        {
            let (p_top, p_bottom) = parent.split_at_mut(m * cap);
            let (s_top, s_bottom) = size.split_at_mut(m * cap);
            rayon::join(
                || (1..m).for_each(|y| join(p_top, s_top, 0, y)),
                || (m + 1..h).for_each(|y| join(p_bottom, s_bottom, m * cap, y)),
            );
        }
        if m >= 1 {
            join(parent, size, 0, m);
        }
        // 3. Clear the runs whose component is small (roots read only, so rows in parallel).
        let (parent, size): (&[u32], &[u32]) = (parent, size);
        let root = |mut r: u32| {
            while parent[r as usize] != r {
                r = parent[r as usize];
            }
            r as usize
        };
        disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for i in 0..count[y] as usize {
                let r = y * cap + i;
                if (size[root(r as u32)] as usize) < max_size {
                    row[start[r] as usize..end[r] as usize].fill(NONE);
                }
            }
        });
    }
}

/// One row's masks ([`remove_speckles`]), bit x of word x / 64: `valid`, an estimate at x;
/// `starts`, a run starts at x (an estimate not within `max_diff` of an estimate at x − 1);
/// `close`, estimates at x here and above within `max_diff` (none on the first row). Bits
/// past the row's end are clear.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn row_masks(
    row: &[f32],
    above: Option<&[f32]>,
    max_diff: f32,
    valid: &mut [u64],
    starts: &mut [u64],
    close: &mut [u64],
) {
    // Flags a byte a pixel (zipped slices, so that the loops vectorise), then packed eight
    // to a byte.
    let w = row.len();
    debug_assert!(w.div_ceil(64) == valid.len());
    let near = |a: f32, b: f32| ((a - b).abs() <= max_diff) as u8;
    for (k, chunk) in row.chunks(64).enumerate() {
        let (x0, n) = (64 * k, chunk.len());
        let mut f = [[0u8; 64]; 3];
        for (v, &d) in f[0].iter_mut().zip(chunk) {
            *v = !d.is_nan() as u8;
        }
        // The previous pixel of each: x0 − 1 .. (none before the row's first).
        let (from, prev) = if x0 == 0 {
            f[1][0] = f[0][0];
            (1, &row[..n - 1])
        } else {
            (0, &row[x0 - 1..x0 - 1 + n])
        };
        let [fv, fs, fc] = &mut f;
        for ((s, &v), (&d, &p)) in fs[from..n]
            .iter_mut()
            .zip(&fv[from..n])
            .zip(chunk[from..].iter().zip(prev))
        {
            *s = v & (1 - near(d, p));
        }
        if let Some(a) = above {
            for ((c, &d), &u) in fc.iter_mut().zip(chunk).zip(&a[x0..x0 + n]) {
                *c = near(d, u);
            }
        }
        valid[k] = pack_bits(fv);
        starts[k] = pack_bits(fs);
        close[k] = pack_bits(fc);
    }
}

/// 64 flags (0 or 1) as the bits of a u64, flag i at bit i: eight at a time by a multiply
/// (byte i of x times 0x0102040810204080 lands on bit 56 + i, with no carries).
#[inline(always)]
pub(crate) fn pack_bits(f: &[u8; 64]) -> u64 {
    let mut bits = 0u64;
    for (j, c) in f.chunks_exact(8).enumerate() {
        let x = u64::from_le_bytes(c.try_into().expect("8 bytes"));
        bits |= (x.wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * j);
    }
    bits
}

/// The runs of a row from its masks: run i covers `start[i] .. end[i]`; returns their count.
/// A run starts at a start bit and ends before the next start or the next pixel without an
/// estimate (the bits past the row's end count as such).
fn list_runs(valid: &[u64], starts: &[u64], start: &mut [u32], end: &mut [u32]) -> usize {
    let words = valid.len();
    // Stops: where a run cannot continue. Ends: the last pixel of a run, where the next one
    // is a stop.
    let stop = |k: usize| {
        if k < words {
            starts[k] | !valid[k]
        } else {
            u64::MAX
        }
    };
    let (mut n, mut m) = (0, 0);
    for k in 0..words {
        let mut s = starts[k];
        while s != 0 {
            start[n] = (64 * k + s.trailing_zeros() as usize) as u32;
            n += 1;
            s &= s - 1;
        }
        let mut e = valid[k] & (stop(k) >> 1 | stop(k + 1) << 63);
        while e != 0 {
            end[m] = (64 * k + e.trailing_zeros() as usize + 1) as u32;
            m += 1;
            e &= e - 1;
        }
    }
    debug_assert_eq!(n, m);
    n
}

/// Whether any bit in `lo .. hi` of the mask is set.
#[inline]
fn any_in(bits: &[u64], lo: usize, hi: usize) -> bool {
    let (wl, wh) = (lo / 64, (hi - 1) / 64);
    let low = u64::MAX << (lo % 64);
    let high = u64::MAX >> (63 - (hi - 1) % 64);
    if wl == wh {
        return bits[wl] & low & high != 0;
    }
    bits[wl] & low != 0 || bits[wl + 1..wh].iter().any(|&b| b != 0) || bits[wh] & high != 0
}

/// Union by size with path halving over runs ([`remove_speckles`]); `parent` and
/// `size` hold the entries from index `base` on.
fn union(parent: &mut [u32], size: &mut [u32], base: usize, a: u32, b: u32) {
    let mut find = |x: u32| {
        let mut x = x as usize - base;
        while parent[x] as usize != x + base {
            let up = parent[parent[x] as usize - base];
            parent[x] = up;
            x = up as usize - base;
        }
        x
    };
    let (mut ra, mut rb) = (find(a), find(b));
    if ra == rb {
        return;
    }
    if size[ra] < size[rb] {
        std::mem::swap(&mut ra, &mut rb);
    }
    parent[rb] = (ra + base) as u32;
    size[ra] += size[rb];
}

/// Fills every pixel without an estimate (Hirschmüller 2008, §3.5): the nearest estimates in 8
/// directions are collected; occluded pixels take the second-lowest (background, but not a
/// single outlier), other mismatches the median. Pixels whose match would fall off the left
/// edge of the right image continue the estimate to their right. A map with no estimate at
/// all is filled with 0.
pub fn fill(disp: &mut [f32], occluded: &[bool], w: usize, h: usize) {
    fill_with(disp, occluded, w, h, has_avx2());
}

/// [`fill`], choosing the holes' values eight at a time with AVX2 where `avx2` (the CPU
/// must have it) and with the portable lanes otherwise (same results).
fn fill_with(disp: &mut [f32], occluded: &[bool], w: usize, h: usize, avx2: bool) {
    // The holes' columns row by row (the candidate tables are in this order), rows in
    // parallel: counted, then written into their rows' parts of one list.
    let counts: Vec<usize> = disp.par_chunks(w.max(1)).map(holes_in).collect();
    let total: usize = counts.iter().sum();
    if total == disp.len() {
        // No estimate at all.
        disp.fill(0.0);
        return;
    }
    if total == 0 {
        return;
    }
    let mut row_start = Vec::with_capacity(h + 1);
    row_start.push(0);
    for c in &counts {
        row_start.push(row_start.last().expect("one start") + c);
    }
    let mut hole_x = vec![0u32; total];
    let mut parts = Vec::with_capacity(h);
    let mut rest = hole_x.as_mut_slice();
    for &c in &counts {
        let (part, tail) = rest.split_at_mut(c);
        parts.push(part);
        rest = tail;
    }
    parts
        .into_par_iter()
        .zip(disp.par_chunks(w))
        .for_each(|(part, row)| hole_columns(row, part));
    // The six sweeps that cross rows, in parallel; `carry[x]` is the last estimate met on the
    // line through x. A row of carries is computed branch-free (holes are NaN, so they keep
    // the carried value), then read at the row's holes into the sweep's candidates. (The two
    // along a row are read from the row itself in `fill_row`.)
    let src: &[f32] = disp;
    // Down the rows and up, each with its three directions in one sweep (the map read twice,
    // not six times), the two at once; then in the order of `CROSS_DIRS`.
    let ([d0, d1, d2], [u0, u1, u2]) = rayon::join(
        || sweeps3(src, w, h, &hole_x, &row_start, 1, DOWN_DX),
        || sweeps3(src, w, h, &hole_x, &row_start, -1, UP_DX),
    );
    let sweeps = [d0, u0, d1, u1, u2, d2];
    // Every hole of a row from its eight candidates, rows in parallel (the sweeps read the
    // map before any hole was written).
    disp.par_chunks_mut(w)
        .zip(occluded.par_chunks(w))
        .enumerate()
        .for_each_init(Vec::new, |along, (y, (row, occ))| {
            let r = row_start[y]..row_start[y + 1];
            if !r.is_empty() {
                let cross = std::array::from_fn(|k| &sweeps[k][r.clone()]);
                fill_row(row, occ, &hole_x[r.clone()], cross, along, avx2);
            }
        });
}

/// The columns of `row`'s holes, ascending, into `part` (as long as their count): 64 pixels
/// at a time flagged in vector lanes and packed into bits, then visited bit by bit (the
/// portable build's per-pixel compaction ran scalar over every pixel).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn hole_columns(row: &[f32], part: &mut [u32]) {
    let mut k = 0;
    let mut flags = [0u8; 64];
    for (j, chunk) in row.chunks(64).enumerate() {
        for (f, d) in flags.iter_mut().zip(chunk) {
            *f = d.is_nan() as u8;
        }
        flags[chunk.len()..].fill(0);
        let mut bits = pack_bits(&flags);
        while bits != 0 {
            part[k] = (64 * j) as u32 + bits.trailing_zeros();
            bits &= bits - 1;
            k += 1;
        }
    }
    debug_assert_eq!(k, part.len(), "one place per hole");
}

/// The pixels without an estimate in `row` (in vector lanes: the portable build's count ran
/// scalar).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn holes_in(row: &[f32]) -> usize {
    row.iter().map(|d| d.is_nan() as u32).sum::<u32>() as usize
}

/// Three of [`fill`]'s sweeps across rows, in directions `(dxs[k], dy)`, in one pass over the
/// rows: for each hole (`hole_x`, rows starting at `row_start`), the last estimate met on
/// the line through it, per direction.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn sweeps3(
    src: &[f32],
    w: usize,
    h: usize,
    hole_x: &[u32],
    row_start: &[usize],
    dy: isize,
    dxs: [isize; 3],
) -> [Vec<f32>; 3] {
    assert!(dxs.iter().all(|dx| dx.abs() <= 1));
    let mut cols: [Vec<f32>; 3] = std::array::from_fn(|_| vec![NONE; hole_x.len()]);
    let mut carry: [Vec<f32>; 3] = std::array::from_fn(|_| vec![NONE; w + 2]);
    let mut next: [Vec<f32>; 3] = std::array::from_fn(|_| vec![NONE; w + 2]);
    for yi in 0..h {
        let y = if dy >= 0 { yi } else { h - 1 - yi };
        let row = &src[y * w..(y + 1) * w];
        let row_holes = &hole_x[row_start[y]..row_start[y + 1]];
        for (((col, carry), next), &dx) in cols.iter_mut().zip(&carry).zip(&mut next).zip(&dxs) {
            // From the previous row (in sweep order), shifted by dx: carry is padded by one
            // NONE on each side, so position x reads carry[1 + x - dx].
            let from = &carry[(1 - dx) as usize..(1 - dx) as usize + w];
            for (c, &x) in col[row_start[y]..].iter_mut().zip(row_holes) {
                *c = from[x as usize];
            }
            for ((n, &c), &d) in next[1..w + 1].iter_mut().zip(from).zip(row) {
                *n = if d.is_nan() { c } else { d };
            }
        }
        std::mem::swap(&mut carry, &mut next);
    }
    cols
}

/// The directions of [`fill`]'s sweeps that cross rows, (dx, dy) per row step; with the two
/// along the row (from the left, from the right) first, they give the candidate order
/// (which the sorting network's result does not depend on, but keeping one order keeps
/// ties of 0.0 and −0.0 where they were).
const CROSS_DIRS: [(isize, isize); 6] = [(0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)];
/// The directions of `CROSS_DIRS` down the rows (its 0th, 2nd and 5th) and up (1st, 3rd and
/// 4th), the order in which [`fill_with`] puts its two sweeps' results back.
const DOWN_DX: [isize; 3] = [CROSS_DIRS[0].0, CROSS_DIRS[2].0, CROSS_DIRS[5].0];
const UP_DX: [isize; 3] = [CROSS_DIRS[1].0, CROSS_DIRS[3].0, CROSS_DIRS[4].0];
const _: () = assert!(
    CROSS_DIRS[0].1 == 1
        && CROSS_DIRS[2].1 == 1
        && CROSS_DIRS[5].1 == 1
        && CROSS_DIRS[1].1 == -1
        && CROSS_DIRS[3].1 == -1
        && CROSS_DIRS[4].1 == -1
);

/// The holes `xs` (ascending columns) of one row: the nearest estimates on the left and on
/// the right are read from the row (a hole's neighbour is either an estimate or a hole with
/// the same candidate), then with the six `cross` candidates each hole's value is chosen
/// eight holes at a time ([`fill_lanes_avx2`] where `avx2`, else [`fill_lanes`]). `along`:
/// scratch.
fn fill_row(
    row: &mut [f32],
    occ: &[bool],
    xs: &[u32],
    cross: [&[f32]; 6],
    along: &mut Vec<f32>,
    avx2: bool,
) {
    let (n, w) = (xs.len(), row.len());
    along.clear();
    along.resize(2 * n, NONE);
    let (left, right) = along.split_at_mut(n);
    // Branch-free (selects on the bits): branches on the neighbours were mispredicted at
    // scattered holes. The neighbour past either end of the row is NONE.
    let pick = |v: f32, carried: f32| {
        let m = (v.is_nan() as u32).wrapping_neg();
        f32::from_bits((carried.to_bits() & m) | (v.to_bits() & !m))
    };
    let mut carried = NONE;
    for (l, &x) in left.iter_mut().zip(xs) {
        let x = x as usize;
        let v = if x == 0 { NONE } else { row[x - 1] };
        carried = pick(v, carried);
        *l = carried;
    }
    let mut carried = NONE;
    for (r, &x) in right.iter_mut().zip(xs).rev() {
        let x = x as usize + 1;
        let v = if x == w { NONE } else { row[x] };
        carried = pick(v, carried);
        *r = carried;
    }
    const L: usize = 8;
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        let (left, right) = (&*left, &*right);
        while done + L <= n {
            let i = done..done + L;
            let c: [&[f32]; 8] = std::array::from_fn(|k| match k {
                0 => &left[i.clone()],
                1 => &right[i.clone()],
                k => &cross[k - 2][i.clone()],
            });
            let xs = &xs[i];
            let o = std::array::from_fn(|l| occ[xs[l] as usize]);
            // SAFETY: only called when the CPU reports AVX2; every slice holds 8 values.
            let v = unsafe { fill_lanes_avx2(c, o, xs) };
            for (&x, v) in xs.iter().zip(v) {
                row[x as usize] = v;
            }
            done += L;
        }
    }
    let _ = avx2;
    for i0 in (done..n).step_by(L) {
        let m = (n - i0).min(L);
        let mut c = [[NONE; L]; 8];
        c[0][..m].copy_from_slice(&left[i0..i0 + m]);
        c[1][..m].copy_from_slice(&right[i0..i0 + m]);
        for (lane, s) in c[2..].iter_mut().zip(&cross) {
            lane[..m].copy_from_slice(&s[i0..i0 + m]);
        }
        let mut o = [false; L];
        let mut xf = [0f32; L];
        for l in 0..m {
            o[l] = occ[xs[i0 + l] as usize];
            xf[l] = xs[i0 + l] as f32;
        }
        let v = fill_lanes(c, o, xf);
        for l in 0..m {
            row[xs[i0 + l] as usize] = v[l];
        }
    }
}

/// Batcher's 19-comparator network sorting 8 values (the compare-exchanges in order), the
/// one list: `with_sort8!(m!(args))` expands to `m!(args; (i, j) …)`.
macro_rules! with_sort8 {
    ($m:ident!($($args:tt)*)) => {
        $m!($($args)*; (0, 1) (2, 3) (4, 5) (6, 7) (0, 2) (1, 3) (4, 6) (5, 7) (1, 2) (5, 6)
            (0, 4) (1, 5) (2, 6) (3, 7) (2, 4) (3, 5) (1, 2) (3, 4) (5, 6))
    };
}

/// The network's pairs as an array (for the tests).
#[cfg(test)]
macro_rules! pairs_array {
    (; $(($i:literal, $j:literal))*) => { [$(($i, $j)),*] };
}

/// The network written out on `v` (an array indexed by constants, so that it lives in
/// registers: a loop over the pairs kept it in memory, each compare-exchange waiting on the
/// one before through a store and a load), `cx(a, b)` returning `(min, max)`.
macro_rules! sort8_unrolled {
    ($v:ident, $cx:expr; $(($i:literal, $j:literal))*) => {
        $({
            let (a, b) = $cx($v[$i], $v[$j]);
            ($v[$i], $v[$j]) = (a, b);
        })*
    };
}

/// The pairs as an array, for the tests' reference sort.
#[cfg(test)]
const SORT8: [(usize, usize); 19] = with_sort8!(pairs_array!());

/// [`fill_lanes`] on 8 holes with AVX2 intrinsics (the compiler leaves the portable lanes
/// scalar): `c` the eight candidate slices (8 values each), `occ` and `xs` the holes' flags
/// and columns. Bit-identical: `min_ps(a, b)` is `a < b ? a : b` and `max_ps(b, a)` is
/// `b > a ? b : a`, the portable compare-exchange.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fill_lanes_avx2(c: [&[f32]; 8], occ: [bool; 8], xs: &[u32]) -> [f32; 8] {
    use std::arch::x86_64::*;
    assert!(c.iter().all(|s| s.len() == 8) && xs.len() == 8);
    let inf = _mm256_set1_ps(f32::INFINITY);
    let mut v = [inf; 8];
    let mut n = _mm256_setzero_si256();
    for (v, s) in v.iter_mut().zip(c) {
        // SAFETY: 8 values, checked above.
        let a = unsafe { _mm256_loadu_ps(s.as_ptr()) };
        let found = _mm256_cmp_ps::<_CMP_ORD_Q>(a, a);
        // The mask is -1 per lane found.
        n = _mm256_sub_epi32(n, _mm256_castps_si256(found));
        *v = _mm256_blendv_ps(inf, a, found);
    }
    with_sort8!(sort8_unrolled!(v, |a, b| (
        _mm256_min_ps(a, b),
        _mm256_max_ps(b, a)
    )));
    let one = _mm256_set1_epi32(1);
    let occ = _mm256_setr_epi32(
        -(occ[0] as i32),
        -(occ[1] as i32),
        -(occ[2] as i32),
        -(occ[3] as i32),
        -(occ[4] as i32),
        -(occ[5] as i32),
        -(occ[6] as i32),
        -(occ[7] as i32),
    );
    let idx = _mm256_blendv_epi8(
        _mm256_srli_epi32::<1>(n),
        _mm256_and_si256(_mm256_cmpgt_epi32(n, one), one),
        occ,
    );
    let mut s = v[0];
    for (j, &lane) in v.iter().enumerate().skip(1) {
        let pick = _mm256_cmpeq_epi32(idx, _mm256_set1_epi32(j as i32));
        s = _mm256_blendv_ps(s, lane, _mm256_castsi256_ps(pick));
    }
    let none = _mm256_cmpeq_epi32(n, _mm256_setzero_si256());
    s = _mm256_andnot_ps(_mm256_castsi256_ps(none), s);
    // SAFETY: 8 values each, checked above.
    let (right, x) = unsafe {
        (
            _mm256_loadu_ps(c[1].as_ptr()),
            _mm256_cvtepi32_ps(_mm256_loadu_si256(xs.as_ptr().cast())),
        )
    };
    // False where there is no estimate on the right (NaN).
    let edge = _mm256_cmp_ps::<_CMP_GE_OQ>(right, x);
    s = _mm256_blendv_ps(s, right, edge);
    let mut out = [0f32; 8];
    // SAFETY: 8 values.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out
}

/// A compare-exchange on `L` lanes at once: min to `a`, max to `b` (`x < y`, so it compiles
/// to the vector min and max instructions, whose choice on ties it shares).
#[inline(always)]
fn cx<const L: usize>(a: &mut [f32; L], b: &mut [f32; L]) {
    for k in 0..L {
        let (x, y) = (a[k], b[k]);
        a[k] = if x < y { x } else { y };
        b[k] = if x < y { y } else { x };
    }
}

/// [`fill`]'s choice for `L` holes at once (lane i of every input is one hole): `c` the eight
/// candidates (NaN = none; 0 from the left, 1 from the right), `occ` whether the hole is
/// occluded, `x` its column. Missing candidates sort last (the network of [`with_sort8`] on
/// lanes).
#[inline(always)]
fn fill_lanes<const L: usize>(c: [[f32; L]; 8], occ: [bool; L], x: [f32; L]) -> [f32; L] {
    let right = c[1];
    let mut n = [0u32; L];
    let mut v = c;
    for lane in v.iter_mut() {
        for (k, d) in lane.iter_mut().enumerate() {
            n[k] += !d.is_nan() as u32;
            if d.is_nan() {
                *d = f32::INFINITY;
            }
        }
    }
    with_sort8!(sort8_unrolled!(v, |mut a, mut b| {
        cx(&mut a, &mut b);
        (a, b)
    }));
    let mut out = [0f32; L];
    for k in 0..L {
        // Occluded: the second lowest (background, but not a single outlier); else the
        // median.
        let idx = if occ[k] { (n[k] > 1) as u32 } else { n[k] / 2 };
        let mut s = v[0][k];
        for (j, lane) in v.iter().enumerate().skip(1) {
            if idx == j as u32 {
                s = lane[k];
            }
        }
        if n[k] == 0 {
            s = 0.0;
        }
        // Near the left edge a surface whose disparity exceeds the column leaves the right
        // image, so it could not be matched: continue the nearest estimate on its right
        // rather than guess from the background.
        if !right[k].is_nan() && right[k] >= x[k] {
            s = right[k];
        }
        out[k] = s;
    }
    out
}

/// Median of 9 by the classic 19 compare-exchange network (Paeth), branch-free.
#[inline(always)]
fn median9(mut p: [f32; 9]) -> f32 {
    let mut s = |i: usize, j: usize| {
        let (a, b) = (p[i], p[j]);
        p[i] = a.min(b);
        p[j] = a.max(b);
    };
    s(1, 2);
    s(4, 5);
    s(7, 8);
    s(0, 1);
    s(3, 4);
    s(6, 7);
    s(1, 2);
    s(4, 5);
    s(7, 8);
    s(0, 3);
    s(5, 8);
    s(4, 7);
    s(3, 6);
    s(1, 4);
    s(2, 5);
    s(4, 7);
    s(4, 2);
    s(6, 4);
    s(4, 2);
    p[4]
}

/// 3x3 median of a dense map (edges replicated).
pub fn median3(disp: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; w * h];
    median3_into(disp, w, h, &mut out);
    out
}

/// [`median3`] into `out` (w * h values). Interior pixels go 8 at a time through the network
/// with plain comparisons (no NaN in a dense map), which vectorises.
pub fn median3_into(disp: &[f32], w: usize, h: usize, out: &mut [f32]) {
    out.par_chunks_mut(w)
        .enumerate()
        .for_each(|(y, row)| median_row(disp, w, h, y, row));
}

#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn median_row(disp: &[f32], w: usize, h: usize, y: usize, row: &mut [f32]) {
    let rows = [y.saturating_sub(1), y, (y + 1).min(h - 1)].map(|r| &disp[r * w..(r + 1) * w]);
    let at = |x: usize| {
        let (l, r) = (x.saturating_sub(1), (x + 1).min(w - 1));
        median9([
            rows[0][l], rows[0][x], rows[0][r], rows[1][l], rows[1][x], rows[1][r], rows[2][l],
            rows[2][x], rows[2][r],
        ])
    };
    const L: usize = 8;
    let mut x = 1;
    while x + L < w {
        let mut p = [[0.0f32; L]; 9];
        for (k, lane) in p.iter_mut().enumerate() {
            let (r, dx) = (k / 3, k % 3);
            lane.copy_from_slice(&rows[r][x + dx - 1..x + dx - 1 + L]);
        }
        row[x..x + L].copy_from_slice(&median9_lanes(p));
        x += L;
    }
    row[0] = at(0);
    for (x, o) in row.iter_mut().enumerate().skip(x) {
        *o = at(x);
    }
}

/// [`median9`] on `L` pixels at once (lane i of every input is one pixel's neighbourhood);
/// the nine rows are separate borrows so the compiler sees they do not alias and vectorises
/// each compare-exchange.
#[inline(always)]
fn median9_lanes<const L: usize>(mut p: [[f32; L]; 9]) -> [f32; L] {
    let [p0, p1, p2, p3, p4, p5, p6, p7, p8] = &mut p;
    cx(p1, p2);
    cx(p4, p5);
    cx(p7, p8);
    cx(p0, p1);
    cx(p3, p4);
    cx(p6, p7);
    cx(p1, p2);
    cx(p4, p5);
    cx(p7, p8);
    cx(p0, p3);
    cx(p5, p8);
    cx(p4, p7);
    cx(p3, p6);
    cx(p1, p4);
    cx(p2, p5);
    cx(p4, p7);
    cx(p4, p2);
    cx(p6, p4);
    cx(p4, p2);
    *p4
}

/// Separable image-guided weighted median (radius 4): a horizontal 9-tap pass, then a
/// vertical one. Each pixel takes the weighted median of the 9 disparities on its row (then
/// column) segment, a neighbour weighing `1 / (1 + (ΔI / sigma)²)` by its intensity difference
/// to the pixel — the edge-preserving filter of Ma et al. 2013 ("Constant time weighted median
/// filtering for stereo matching and beyond"), split into two 1-D passes so that it costs a
/// sorting network per pixel. A matching window that straddles an edge spreads the nearer
/// surface over the farther one ("fattening"); the pixels it wrongly claimed look like the far
/// side, so their weights side with it.
///
/// Each tap is one u32 key, disparity (fixed point, `scale` steps per pixel) in the high half
/// and weight (16 bits) in the low half, so sorting by key sorts by disparity and a
/// compare-exchange is a min and a max. The fixed point costs under 1/2000 px at 64
/// disparities.
pub fn weighted_median(disp: &[f32], img: &[u8], w: usize, h: usize, sigma: f32, out: &mut [f32]) {
    // Working memory kept per thread (fresh memory would be page-faulted in every call).
    thread_local! {
        static KEYS: std::cell::RefCell<(Vec<u16>, Vec<u16>, Vec<u16>)> =
            const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
    }
    if w == 0 || h == 0 {
        return;
    }
    let top = max_from_zero(disp);
    let scale = (65535.0 / (top + 1.0)).floor().max(1.0);
    // A tap's weight depends only on the two pixels, either way round, so each pair's is
    // computed once for the two pixels that see each other (four offsets, not eight, per
    // pass); the centre tap's is the same everywhere.
    let centre = vec![wm_weight(0, 0, sigma); w];
    // Every weight by its intensity difference, once a call.
    let lut = WeightLut::new(sigma);
    let lut = &lut;
    crate::with_scratch(&KEYS, |(dq, tmp, vw)| {
        // Fixed-point disparity (the keys' high half).
        // (Every value is written: a map of the same size keeps the buffer as it is.)
        dq.resize(w * h, 0);
        dq.par_chunks_mut(w)
            .zip(disp.par_chunks(w))
            .for_each(|(q, d)| quantise(d, scale, q));
        // Every value is written by the horizontal pass: no need to clear what the last call
        // left, nor (taking a prefix) to zero what a smaller map left.
        if tmp.len() < w * h {
            tmp.resize(w * h, 0);
        }
        let tmp = &mut tmp[..w * h];
        // Horizontal: rows are padded by edge replication so every pixel has 9 taps.
        // (Each task's row buffers are reused across its rows: the pair weights' tails, past
        // what `pair_weights` writes, stay zero.)
        let n = w + 8;
        let fresh = || (Vec::new(), Vec::new(), vec![0u16; 4 * n]);
        tmp.par_chunks_mut(w)
            .enumerate()
            .for_each_init(fresh, |(d, g, pairs), (y, orow)| {
                d.clear();
                g.clear();
                let (dr, gr) = (&dq[y * w..(y + 1) * w], &img[y * w..(y + 1) * w]);
                d.extend(std::iter::repeat_n(dr[0], 4));
                d.extend_from_slice(dr);
                d.extend(std::iter::repeat_n(dr[w - 1], 4));
                g.extend(std::iter::repeat_n(gr[0], 4));
                g.extend_from_slice(gr);
                g.extend(std::iter::repeat_n(gr[w - 1], 4));
                // pairs[o − 1][j]: the weight between padded columns j and j + o.
                for (o, p) in (1..=4).zip(pairs.chunks_exact_mut(n)) {
                    pair_weights(&g[..n - o], &g[o..], lut, &mut p[..n - o]);
                }
                let dt: [&[u16]; 9] = std::array::from_fn(|k| &d[k..k + w]);
                let wt = tap_weights(&centre, 0, |o, j| &pairs[(o - 1) * n + j..][..w]);
                wm_row(dt, wt, orow);
            });
        // Vertical, on the horizontal result (rows clamped at the image edges). The weights
        // between padded rows j and j + o (row j standing for image row j − 4, clamped), for
        // o = 1 ..= 4: `vw[(o − 1) · (h + 8) · w + j · w ..]`.
        let tmp: &[u16] = tmp;
        let n = h + 8;
        let row = |j: usize| {
            let r = j.saturating_sub(4).min(h - 1);
            &img[r * w..(r + 1) * w]
        };
        if vw.len() < 4 * n * w {
            vw.resize(4 * n * w, 0);
        }
        let vw = &mut vw[..4 * n * w];
        vw.par_chunks_mut(w).enumerate().for_each(|(i, out)| {
            let (o, j) = (i / n + 1, i % n);
            if j + o < n {
                pair_weights(row(j), row(j + o), lut, out);
            }
        });
        let vw: &[u16] = vw;
        out.par_chunks_mut(w)
            .enumerate()
            .for_each_init(Vec::new, |keys, (y, orow)| {
                let rows: [usize; 9] =
                    std::array::from_fn(|k| (y + k).saturating_sub(4).min(h - 1));
                let dt: [&[u16]; 9] = std::array::from_fn(|k| &tmp[rows[k] * w..(rows[k] + 1) * w]);
                let wt = tap_weights(&centre, y, |o, j| &vw[((o - 1) * n + j) * w..][..w]);
                // (Every value is written by `wm_row`.)
                keys.resize(w, 0);
                wm_row(dt, wt, keys);
                dequantise(keys, scale, orow);
            });
    });
}

/// [`weighted_median`]'s fixed-point disparities, in vector lanes (the portable build's loop
/// ran scalar).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn quantise(d: &[f32], scale: f32, out: &mut [u16]) {
    for (o, &d) in out.iter_mut().zip(d) {
        // Clamped in f32, so that the conversion is a plain vector one (a saturating `as u32`
        // is not); the same values as clamping after it.
        let q = (d.max(0.0) * scale + 0.5).min(65535.0);
        // SAFETY: 0 <= q <= 65535 (max and min also map NaN into range).
        *o = unsafe { q.to_int_unchecked::<i32>() } as u16;
    }
}

/// The disparities of [`weighted_median`]'s fixed-point results, in vector lanes (the
/// portable build's loop, a division a pixel, ran scalar).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn dequantise(q: &[u16], scale: f32, out: &mut [f32]) {
    for (o, &q) in out.iter_mut().zip(q) {
        *o = q as f32 / scale;
    }
}

/// The largest value of `v` and 0.0, NaN ignored (`fold(0.0, f32::max)`), in 16 lanes: the
/// one-value fold is a chain of dependent maxima, 0.45 ms over a 640x368 map (serial, on
/// both levels of a match), the lanes 0.035 ms. The same value: the maximum of the numbers
/// is one of them whatever the order (only the sign of a zero maximum could differ). Parts of
/// 64 K values in parallel (as one serial loop it left the other thread idle), each
/// multiversioned.
fn max_from_zero(v: &[f32]) -> f32 {
    v.par_chunks(1 << 16)
        .map(max_from_zero_part)
        .reduce(|| 0.0, f32::max)
}

/// [`max_from_zero`] of one part.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn max_from_zero_part(v: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 16];
    let (blocks, rest) = v.as_chunks::<16>();
    for b in blocks {
        for (m, &x) in lanes.iter_mut().zip(b) {
            *m = m.max(x);
        }
    }
    lanes
        .into_iter()
        .chain(rest.iter().copied())
        .fold(0.0f32, f32::max)
}

/// The nine taps' weights along a pass, in both passes: `pair(o, j)` is the weights between
/// padded positions j and j + o (o = 1 ..= 4; positions padded by 4 at each end), and the
/// pixels weighed sit at padded position `base + 4` (a row's columns: `pair` is indexed by
/// column; the vertical pass: output row `base`). Tap k looks `k − 4` away, so it is the pair
/// (base + k, base + 4) before the centre and (base + 4, base + k) after it.
fn tap_weights<'a>(
    centre: &'a [u16],
    base: usize,
    pair: impl Fn(usize, usize) -> &'a [u16],
) -> [&'a [u16]; 9] {
    std::array::from_fn(|k| match k.cmp(&4) {
        std::cmp::Ordering::Less => pair(4 - k, base + k),
        std::cmp::Ordering::Equal => centre,
        std::cmp::Ordering::Greater => pair(k - 4, base + 4),
    })
}

/// A tap's weight, 65535 / (1 + (ΔI/σ)²) truncated (a NaN from σ = 0 gives 0).
#[inline(always)]
fn wm_weight(a: u8, b: u8, sigma: f32) -> u16 {
    let t = a.abs_diff(b) as f32 / sigma;
    let v = 65535.0 / (1.0 + t * t);
    // SAFETY: after max/min (which also map NaN to 0) v is in [0, 65535], so the conversion
    // is an exact truncation. `as` would saturate lane by lane and stop the loop vectorising.
    #[allow(clippy::manual_clamp)] // clamp would keep a NaN (from sigma 0), max maps it to 0
    unsafe {
        v.max(0.0).min(65535.0).to_int_unchecked::<i32>() as u16
    }
}

/// [`wm_weight`] for each intensity difference 0 ..= 255 (it depends on nothing else), in
/// 64-byte rows for the AVX-512 lookup.
#[repr(C, align(64))]
struct WeightLut([u16; 256]);

impl WeightLut {
    fn new(sigma: f32) -> Self {
        Self(std::array::from_fn(|d| wm_weight(0, d as u8, sigma)))
    }
}

/// `out[i]` = the weight between `a[i]` and `b[i]`, looked up by their difference: with
/// AVX-512 BW, 32 at a time by word permutes of the table (the f32 formula, two divisions a
/// weight, took twice as long), else one by one.
fn pair_weights(a: &[u8], b: &[u8], lut: &WeightLut, out: &mut [u16]) {
    let n = out.len();
    assert!(a.len() >= n && b.len() >= n);
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if crate::census::has_avx512bw() {
        // SAFETY: only with AVX-512 F/BW, which the CPU reports.
        done = unsafe { pair_weights_avx512(a, b, lut, out) };
    }
    for ((o, &a), &b) in out[done..].iter_mut().zip(&a[done..]).zip(&b[done..]) {
        *o = lut.0[a.abs_diff(b) as usize];
    }
}

/// [`pair_weights`] with AVX-512 BW, 32 at a time: each difference indexes the 256-entry
/// table as four 64-entry quarters (two-register word permutes), bits 6 and 7 choosing the
/// quarter. Returns how many it did (a multiple of 32; the rest is the caller's).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
fn pair_weights_avx512(a: &[u8], b: &[u8], lut: &WeightLut, out: &mut [u16]) -> usize {
    use std::arch::x86_64::*;
    let n = out.len() / 32 * 32;
    assert!(a.len() >= n && b.len() >= n);
    // SAFETY: 64-byte loads of the table's eight rows; 32-byte loads of `a` and `b` and
    // 64-byte stores of `out` at i + 32 <= n, inside all three (asserted).
    unsafe {
        let t: [__m512i; 8] =
            std::array::from_fn(|k| _mm512_load_si512(lut.0.as_ptr().add(32 * k) as *const _));
        let (bit6, bit7) = (_mm512_set1_epi16(64), _mm512_set1_epi16(128));
        let mut i = 0;
        while i < n {
            let va = _mm256_loadu_si256(a.as_ptr().add(i) as *const __m256i);
            let vb = _mm256_loadu_si256(b.as_ptr().add(i) as *const __m256i);
            let d = _mm256_sub_epi8(_mm256_max_epu8(va, vb), _mm256_min_epu8(va, vb));
            let d = _mm512_cvtepu8_epi16(d);
            // Each quarter's entry at the low six bits (the permute reads those only).
            let q: [__m512i; 4] = [
                _mm512_permutex2var_epi16(t[0], d, t[1]),
                _mm512_permutex2var_epi16(t[2], d, t[3]),
                _mm512_permutex2var_epi16(t[4], d, t[5]),
                _mm512_permutex2var_epi16(t[6], d, t[7]),
            ];
            let hi6 = _mm512_test_epi16_mask(d, bit6);
            let lo = _mm512_mask_blend_epi16(hi6, q[0], q[1]);
            let hi = _mm512_mask_blend_epi16(hi6, q[2], q[3]);
            let w = _mm512_mask_blend_epi16(_mm512_test_epi16_mask(d, bit7), lo, hi);
            _mm512_storeu_si512(out.as_mut_ptr().add(i) as *mut _, w);
            i += 32;
        }
    }
    n
}

/// The 25-comparator sorting network for 9 inputs (Floyd; optimal size), written out:
/// `sort9!(cx; k0, …, k8)` calls `cx(ki, kj)` for each comparator in order, with `ki`, `kj`
/// separate `&mut` borrows (so the compiler sees no aliasing and vectorises each step). The
/// one list for every kernel and for the test that checks it sorts.
macro_rules! sort9 {
    ($cx:ident; $k0:ident, $k1:ident, $k2:ident, $k3:ident, $k4:ident, $k5:ident, $k6:ident,
     $k7:ident, $k8:ident) => {{
        $cx($k0, $k1);
        $cx($k3, $k4);
        $cx($k6, $k7);
        $cx($k1, $k2);
        $cx($k4, $k5);
        $cx($k7, $k8);
        $cx($k0, $k1);
        $cx($k3, $k4);
        $cx($k6, $k7);
        $cx($k0, $k3);
        $cx($k3, $k6);
        $cx($k0, $k3);
        $cx($k1, $k4);
        $cx($k4, $k7);
        $cx($k1, $k4);
        $cx($k2, $k5);
        $cx($k5, $k8);
        $cx($k2, $k5);
        $cx($k1, $k3);
        $cx($k5, $k7);
        $cx($k2, $k6);
        $cx($k4, $k6);
        $cx($k2, $k4);
        $cx($k2, $k3);
        $cx($k5, $k6);
    }};
}

/// One row of the 9-tap weighted median: `dt[k][x]` is tap k's disparity key (high half) for
/// pixel x and `wt[k][x]` its weight; writes the median's key. Sixteen pixels at a time with
/// AVX-512 (written out: the compiler's own 16-lane version of the loop below came out
/// scalar), else the loop below, vectorised by the compiler.
fn wm_row(dt: [&[u16]; 9], wt: [&[u16]; 9], orow: &mut [u16]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") && orow.len() >= 16 {
        // SAFETY: only with AVX-512 F, which the CPU reports.
        unsafe { wm_row_avx512(dt, wt, orow) };
        return;
    }
    wm_row_auto(dt, wt, orow)
}

/// [`wm_row`] with AVX-512, for rows of at least 16 pixels: [`weighted_median9_keys`] on
/// 16 u32 lanes; the last block overlaps the one before (each pixel's median depends on its
/// own taps only, so pixels done twice get the same value twice).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn wm_row_avx512(dt: [&[u16]; 9], wt: [&[u16]; 9], orow: &mut [u16]) {
    use std::arch::x86_64::*;
    const L: usize = 16;
    let w = orow.len();
    assert!(w >= L && dt.iter().all(|t| t.len() == w) && wt.iter().all(|t| t.len() == w));
    let low = _mm512_set1_epi32(0xFFFF);
    let mut x = 0;
    loop {
        let x0 = x.min(w - L);
        // SAFETY: 16 u32 at x0 <= w − 16 of slices w long (asserted).
        let mut k: [__m512i; 9] = std::array::from_fn(|i| unsafe {
            let load = |v: &[u16]| {
                _mm512_cvtepu16_epi32(_mm256_loadu_si256(v.as_ptr().add(x0) as *const _))
            };
            _mm512_or_si512(_mm512_slli_epi32::<16>(load(dt[i])), load(wt[i]))
        });
        let cx = |a: &mut __m512i, b: &mut __m512i| {
            let (p, q) = (*a, *b);
            *a = _mm512_min_epu32(p, q);
            *b = _mm512_max_epu32(p, q);
        };
        {
            let [k0, k1, k2, k3, k4, k5, k6, k7, k8] = &mut k;
            sort9!(cx; k0, k1, k2, k3, k4, k5, k6, k7, k8);
        }
        let total = k.iter().fold(_mm512_setzero_si512(), |t, &v| {
            _mm512_add_epi32(t, _mm512_and_si512(v, low))
        });
        // The first key whose cumulative weight reaches half the total.
        let (mut acc, mut out, mut found) = (_mm512_setzero_si512(), k[8], 0 as __mmask16);
        for &v in &k {
            acc = _mm512_add_epi32(acc, _mm512_and_si512(v, low));
            let hit = _mm512_cmpge_epu32_mask(_mm512_slli_epi32::<1>(acc), total) & !found;
            out = _mm512_mask_mov_epi32(out, hit, v);
            found |= hit;
        }
        // SAFETY: as the loads.
        // The median's disparity, the key's high half.
        unsafe {
            _mm256_storeu_si256(
                orow.as_mut_ptr().add(x0) as *mut _,
                _mm512_cvtepi32_epi16(_mm512_srli_epi32::<16>(out)),
            )
        };
        if x0 + L == w {
            break;
        }
        x += L;
    }
}

#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn wm_row_auto(dt: [&[u16]; 9], wt: [&[u16]; 9], orow: &mut [u16]) {
    const L: usize = 8;
    let w = orow.len();
    assert!(dt.iter().all(|t| t.len() == w) && wt.iter().all(|t| t.len() == w));
    let mut x = 0;
    while x + L <= w {
        let mut keys = [[0u32; L]; 9];
        for k in 0..9 {
            let dk: &[u16; L] = dt[k][x..x + L].try_into().expect("L values");
            let wk: &[u16; L] = wt[k][x..x + L].try_into().expect("L values");
            for l in 0..L {
                keys[k][l] = (dk[l] as u32) << 16 | wk[l] as u32;
            }
        }
        for (o, k) in orow[x..x + L].iter_mut().zip(weighted_median9_keys(keys)) {
            *o = (k >> 16) as u16;
        }
        x += L;
    }
    for x in x..w {
        let keys: [[u32; 1]; 9] =
            std::array::from_fn(|k| [(dt[k][x] as u32) << 16 | wt[k][x] as u32]);
        orow[x] = (weighted_median9_keys(keys)[0] >> 16) as u16;
    }
}

/// Weighted median of 9 keys per lane (disparity high, weight low): sort, then the first key
/// whose cumulative weight reaches half the total.
#[inline(always)]
fn weighted_median9_keys<const L: usize>(mut k: [[u32; L]; 9]) -> [u32; L] {
    // Separate borrows per row, so the compiler sees no aliasing and vectorises each step.
    #[inline(always)]
    fn cx<const L: usize>(a: &mut [u32; L], b: &mut [u32; L]) {
        for i in 0..L {
            let (x, y) = (a[i], b[i]);
            a[i] = x.min(y);
            b[i] = x.max(y);
        }
    }
    {
        let [k0, k1, k2, k3, k4, k5, k6, k7, k8] = &mut k;
        sort9!(cx; k0, k1, k2, k3, k4, k5, k6, k7, k8);
    }
    let mut total = [0u32; L];
    for row in &k {
        for i in 0..L {
            total[i] += row[i] & 0xFFFF;
        }
    }
    let mut acc = [0u32; L];
    let mut out = k[8];
    let mut found = [false; L];
    for row in &k {
        for i in 0..L {
            acc[i] += row[i] & 0xFFFF;
            let hit = !found[i] && 2 * acc[i] >= total[i];
            out[i] = if hit { row[i] } else { out[i] };
            found[i] |= hit;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sorts 8 values (no NaN) with Batcher's 19-comparator network, branch-free.
    #[inline(always)]
    fn sort8(mut v: [f32; 8]) -> [f32; 8] {
        for (i, j) in SORT8 {
            let (a, b) = (v[i], v[j]);
            v[i] = if a < b { a } else { b };
            v[j] = if a < b { b } else { a };
        }
        v
    }

    /// The first implementation of [`fill`], one sweep of the whole map per direction and
    /// one hole at a time: the reference for the row-wise vector version.
    fn fill_reference(disp: &mut [f32], occluded: &[bool], w: usize, h: usize) {
        if disp.iter().all(|d| d.is_nan()) {
            disp.fill(0.0);
            return;
        }
        // Holes row by row (the candidate table is in this order).
        let mut holes = Vec::new();
        let mut row_start = Vec::with_capacity(h + 1);
        // Columns of the holes too (no division per hole later).
        let mut hole_x = Vec::new();
        for (y, row) in disp.chunks_exact(w).enumerate() {
            row_start.push(holes.len());
            for (x, d) in row.iter().enumerate() {
                if d.is_nan() {
                    holes.push((y * w + x) as u32);
                    hole_x.push(x as u32);
                }
            }
        }
        row_start.push(holes.len());
        if holes.is_empty() {
            return;
        }
        // One sweep per direction, the eight in parallel; `carry[x]` is the last estimate met on
        // the line through x. A row of carries is computed branch-free (holes are NaN, so they
        // keep the carried value), then read at the row's holes into the sweep's candidates.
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
        let src: &[f32] = disp;
        let sweeps: Vec<Vec<f32>> = dirs
            .par_iter()
            .map(|&(dx, dy)| {
                let mut col = vec![NONE; holes.len()];
                let mut carry = vec![NONE; w + 2];
                let mut next = vec![NONE; w + 2];
                for yi in 0..h {
                    let y = if dy >= 0 { yi } else { h - 1 - yi };
                    let row = &src[y * w..(y + 1) * w];
                    let row_holes = &holes[row_start[y]..row_start[y + 1]];
                    if dy == 0 {
                        // Along the row itself.
                        let mut last = NONE;
                        let n = &mut next[1..w + 1];
                        if dx > 0 {
                            for x in 0..w {
                                n[x] = last;
                                last = if row[x].is_nan() { last } else { row[x] };
                            }
                        } else {
                            for x in (0..w).rev() {
                                n[x] = last;
                                last = if row[x].is_nan() { last } else { row[x] };
                            }
                        }
                        for (i, &p) in row_holes.iter().enumerate() {
                            col[row_start[y] + i] = n[p as usize - y * w];
                        }
                        continue;
                    }
                    // From the previous row (in sweep order), shifted by dx: carry is padded by
                    // one NONE on each side, so position x reads carry[1 + x - dx].
                    let from = &carry[(1 - dx) as usize..(1 - dx) as usize + w];
                    for (i, &p) in row_holes.iter().enumerate() {
                        col[row_start[y] + i] = from[p as usize - y * w];
                    }
                    for ((n, &c), &d) in next[1..w + 1].iter_mut().zip(from).zip(row) {
                        *n = if d.is_nan() { c } else { d };
                    }
                    std::mem::swap(&mut carry, &mut next);
                }
                col
            })
            .collect();
        let values: Vec<f32> = holes
            .par_iter()
            .zip(&hole_x)
            .enumerate()
            .map(|(i, (&p, &x))| {
                let p = p as usize;
                let c: [f32; 8] = std::array::from_fn(|k| sweeps[k][i]);
                // Near the left edge a surface whose disparity exceeds the column leaves the right
                // image, so it could not be matched: continue the nearest estimate on its right
                // (direction 1 sweeps right to left) rather than guess from the background.
                let right = c[1];
                if !right.is_nan() && right >= x as f32 {
                    return right;
                }
                let n = c.iter().filter(|d| !d.is_nan()).count();
                if n == 0 {
                    return 0.0;
                }
                // Missing candidates sort last.
                let v = sort8(c.map(|d| if d.is_nan() { f32::INFINITY } else { d }));
                if occluded[p] {
                    v[1.min(n - 1)]
                } else {
                    v[n / 2]
                }
            })
            .collect();
        for (&p, v) in holes.iter().zip(values) {
            disp[p as usize] = v;
        }
    }

    #[test]
    fn fill_equals_the_per_direction_reference() {
        // Random maps with holes alone, in runs and in wide blocks (rows and columns wholly
        // unmatched), some occluded, values with ties; sizes off the 8-lane grid.
        let mut rng = 11u32;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 17;
            rng ^= rng << 5;
            rng
        };
        for &(w, h) in &[(37usize, 23usize), (64, 9), (1, 5), (9, 1), (200, 41)] {
            for density in [0.05f32, 0.4, 0.9, 1.0] {
                let mut d: Vec<f32> = (0..w * h).map(|_| (next() % 24) as f32 * 0.5).collect();
                for (p, v) in d.iter_mut().enumerate() {
                    let (x, y) = (p % w, p / w);
                    let block = x % 17 < 6 && y % 11 < 4;
                    if block || (next() % 1000) as f32 / 1000.0 < density {
                        *v = NONE;
                    }
                }
                // Keep at least one estimate (a map without any is the early return).
                d[(next() as usize) % (w * h)] = 3.0;
                let occ: Vec<bool> = (0..w * h).map(|_| next() % 3 == 0).collect();
                let mut want = d.clone();
                fill_reference(&mut want, &occ, w, h);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                for avx2 in [false, has_avx2()] {
                    let mut got = d.clone();
                    fill_with(&mut got, &occ, w, h, avx2);
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{w}x{h}, density {density}, {avx2}"
                    );
                }
            }
        }
    }

    /// Calls `visit(q, qx, qy)` for the 4-neighbours inside the image of pixel `p` = (x, y).
    #[inline(always)]
    fn neighbours4(
        p: usize,
        x: usize,
        y: usize,
        w: usize,
        h: usize,
        visit: &mut impl FnMut(usize, usize, usize),
    ) {
        if x > 0 {
            visit(p - 1, x - 1, y);
        }
        if x + 1 < w {
            visit(p + 1, x + 1, y);
        }
        if y > 0 {
            visit(p - w, x, y - 1);
        }
        if y + 1 < h {
            visit(p + w, x, y + 1);
        }
    }

    /// The first implementation: flood fills over a `w` x `h` map, removing regions smaller than
    /// `max_size` (the reference for the union-find version).
    #[allow(clippy::too_many_arguments)]
    fn speckles_with(
        disp: &mut [f32],
        w: usize,
        h: usize,
        max_size: usize,
        max_diff: f32,
        seen: &mut [bool],
        stack: &mut Vec<(u32, u32)>,
        members: &mut Vec<usize>,
    ) {
        for y0 in 0..h {
            for x0 in 0..w {
                let start = y0 * w + x0;
                if seen[start] || disp[start].is_nan() {
                    continue;
                }
                seen[start] = true;
                stack.push((x0 as u32, y0 as u32));
                members.clear();
                let mut size = 0usize;
                while let Some((x, y)) = stack.pop() {
                    let (x, y) = (x as usize, y as usize);
                    let p = y * w + x;
                    size += 1;
                    if size < max_size {
                        members.push(p);
                    }
                    let dp = disp[p];
                    let mut visit = |q: usize, qx: usize, qy: usize| {
                        if !seen[q] && !disp[q].is_nan() && (disp[q] - dp).abs() <= max_diff {
                            seen[q] = true;
                            stack.push((qx as u32, qy as u32));
                        }
                    };
                    neighbours4(p, x, y, w, h, &mut visit);
                }
                if size < max_size {
                    for &p in members.iter() {
                        disp[p] = NONE;
                    }
                }
            }
        }
    }

    fn speckles_reference(disp: &mut [f32], w: usize, h: usize, max_size: usize, max_diff: f32) {
        let mut seen = vec![false; w * h];
        let (mut stack, mut members) = (Vec::new(), Vec::new());
        speckles_with(
            disp,
            w,
            h,
            max_size,
            max_diff,
            &mut seen,
            &mut stack,
            &mut members,
        );
    }

    #[test]
    fn union_find_equals_the_flood_fill() {
        // Random blobs of a few values, with holes, and smooth ramps with sub-pixel noise (so
        // that many neighbours differ by about the threshold): regions of every shape.
        let mut rng = 9u32;
        let mut next = move || {
            rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            rng >> 16
        };
        // (Widths of one, two and four mask words, on and off a word's end.)
        for (w, h) in [
            (37, 24),
            (50, 7),
            (13, 2),
            (8, 1),
            (1, 9),
            (120, 90),
            (64, 5),
            (65, 6),
            (128, 4),
            (200, 9),
        ] {
            let blobs: Vec<f32> = (0..w * h)
                .map(|_| {
                    let v = next() % 7;
                    if v == 6 { NONE } else { (v / 2) as f32 * 3.0 }
                })
                .collect();
            let ramps: Vec<f32> = (0..w * h)
                .map(|p| {
                    let (x, y) = (p % w, p / w);
                    let noise = (next() % 1000) as f32 / 1000.0;
                    if next() % 13 == 0 {
                        NONE
                    } else {
                        ((x / 5 + y / 3) % 4) as f32 * 0.7 + noise
                    }
                })
                .collect();
            // Rows alternately 0.4 x and 0.25 x + 3 (one run each): rows meet only where
            // 13.3 <= x <= 26.7, after pixels of the same two runs that did not meet.
            let slopes: Vec<f32> = (0..w * h)
                .map(|p| {
                    let (x, y) = ((p % w) as f32, p / w);
                    let noise = (next() % 100) as f32 / 2000.0;
                    if next() % 97 == 0 {
                        NONE
                    } else if y % 2 == 0 {
                        0.4 * x + noise
                    } else {
                        0.25 * x + 3.0 + noise
                    }
                })
                .collect();
            for (d, max_size) in [2, 5, 30, 50, 200]
                .into_iter()
                .flat_map(|m| [(&blobs, m), (&ramps, m), (&slopes, m)])
            {
                let (mut a, mut b) = (d.clone(), d.clone());
                remove_speckles(&mut a, w, h, max_size, 1.0);
                speckles_reference(&mut b, w, h, max_size, 1.0);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "{w}x{h} max {max_size}");
            }
        }
    }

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
    fn left_border_continues_from_the_right() {
        // One row: columns 0-2 unmatched, then 6.0. Column 1 with disparity 6 would match
        // column -5 of the right image: the hole takes 6, not a guess.
        let mut d = vec![NONE, NONE, NONE, 6.0, 6.0, 6.0];
        fill(&mut d, &[true; 6], 6, 1);
        assert_eq!(d, vec![6.0; 6]);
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
    fn fixed_size_wta_equals_the_general_one() {
        // Random aggregated costs for a 100-pixel row, 64 disparities, with ties.
        let (w, dc) = (100usize, 64usize);
        let mut rng = 7u32;
        let mut vol = || {
            (0..w * dc)
                .map(|_| {
                    rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                    ((rng >> 16) % 300) as u16
                })
                .collect::<Vec<u16>>()
        };
        let (f, b) = (vol(), vol());
        let run = |fixed: bool| {
            let (mut l, mut r, mut m) = (vec![0.0f32; w], vec![0.0f32; w], vec![0.0f32; w]);
            if fixed {
                wta_row_impl::<64>(&f, &b, dc, 0.05, (&mut l, &mut r, &mut m));
            } else {
                wta_row_impl::<0>(&f, &b, dc, 0.05, (&mut l, &mut r, &mut m));
            }
            (l, r, m)
        };
        let (a, g) = (run(true), run(false));
        let same = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .all(|(p, q)| p == q || (p.is_nan() && q.is_nan()))
        };
        assert!(same(&a.0, &g.0) && same(&a.1, &g.1) && same(&a.2, &g.2));
    }

    #[test]
    fn vector_median_equals_the_scalar_one() {
        // A 37x5 map with repeated values: the 8-lane interior and the scalar borders agree
        // with the per-pixel network everywhere.
        let (w, h) = (37, 5);
        let mut rng = 3u32;
        let d: Vec<f32> = (0..w * h)
            .map(|_| {
                rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                ((rng >> 24) % 9) as f32 * 0.5
            })
            .collect();
        let got = median3(&d, w, h);
        for y in 0..h {
            for x in 0..w {
                let at = |dx: isize, dy: isize| {
                    let xx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                    let yy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                    d[yy * w + xx]
                };
                let want = median9(std::array::from_fn(|k| {
                    at(k as isize % 3 - 1, k as isize / 3 - 1)
                }));
                assert_eq!(got[y * w + x], want, "({x}, {y})");
            }
        }
    }

    /// The looked-up weights (AVX-512 where the CPU has it, and the scalar tail) against the
    /// formula, for every pair of intensities, in rows whose length is not a multiple of 32;
    /// and the formula itself, 65535 / (1 + (ΔI/σ)²) truncated, at values worked by hand.
    #[test]
    fn pair_weights_are_the_formula() {
        // σ 20: ΔI 0 → 65535; 20 → 65535/2 = 32767.5; 40 → 65535/5 = 13107; 255 → t = 12.75,
        // 65535 / 163.5625 = 400.67. σ 3.5: ΔI 7 → t = 2, 13107.
        for (a, b, sigma, want) in [
            (9, 9, 20.0, 65535),
            (30, 10, 20.0, 32767),
            (0, 40, 20.0, 13107),
            (255, 0, 20.0, 400),
            (100, 107, 3.5, 13107),
        ] {
            assert_eq!(wm_weight(a, b, sigma), want, "{a}, {b}, σ {sigma}");
        }
        for sigma in [20.0f32, 3.5, 0.0] {
            let lut = WeightLut::new(sigma);
            for a in 0..=255u8 {
                let b: Vec<u8> = (0..=255u8).collect();
                let a_row = vec![a; 256];
                let mut out = vec![0u16; 250];
                pair_weights(&a_row, &b, &lut, &mut out);
                for (i, &o) in out.iter().enumerate() {
                    assert_eq!(o, wm_weight(a, b[i], sigma), "σ {sigma}, {a} and {}", b[i]);
                }
            }
        }
    }

    #[test]
    fn lane_maximum_is_the_fold() {
        // Lengths under, at and over a block of 16, NaN holes, negative values, a map with
        // no value above 0 and one with no value at all; over 64 K values, several parts.
        let mut rng = 5u32;
        for n in [0, 1, 15, 16, 17, 100, 1000, 200_003] {
            let v: Vec<f32> = (0..n)
                .map(|_| {
                    rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                    match (rng >> 16) % 5 {
                        0 => NONE,
                        1 => -(((rng >> 8) % 100) as f32),
                        _ => ((rng >> 8) % 6400) as f32 / 100.0,
                    }
                })
                .collect();
            let want = v.iter().copied().fold(0.0f32, f32::max);
            assert_eq!(max_from_zero(&v).to_bits(), want.to_bits(), "{n}");
        }
        assert_eq!(max_from_zero(&[NONE; 40]), 0.0);
        assert_eq!(max_from_zero(&[-3.0; 20]), 0.0);
    }

    #[test]
    fn nine_input_network_sorts_every_binary_input() {
        // The 0-1 principle: a comparator network that sorts all 2^9 binary inputs sorts
        // every input.
        for bits in 0u32..512 {
            let mut v: [u8; 9] = std::array::from_fn(|i| ((bits >> i) & 1) as u8);
            let cx = |a: &mut u8, b: &mut u8| {
                if *a > *b {
                    std::mem::swap(a, b);
                }
            };
            {
                let [k0, k1, k2, k3, k4, k5, k6, k7, k8] = &mut v;
                sort9!(cx; k0, k1, k2, k3, k4, k5, k6, k7, k8);
            }
            assert!(v.windows(2).all(|p| p[0] <= p[1]), "{bits:09b}");
        }
    }

    /// The separable weighted median written out per pixel, as its doc defines it: each
    /// pass takes, at every pixel, the 9 taps along its axis (edge pixels repeated), weighs
    /// each by 65535 / (1 + (ΔI/σ)²) against the centre pixel's intensity, and keeps the
    /// first value, in disparity order, whose cumulative weight reaches half the total.
    fn weighted_median_by_definition(disp: &[f32], img: &[u8], w: usize, h: usize) -> Vec<f32> {
        let sigma = 20.0;
        let top = disp.iter().copied().fold(0.0f32, f32::max);
        let scale = (65535.0 / (top + 1.0)).floor().max(1.0);
        let q: Vec<u32> = disp
            .iter()
            .map(|&d| ((d.max(0.0) * scale + 0.5) as u32).min(65535))
            .collect();
        let pass = |q: &[u32], across: bool| -> Vec<u32> {
            let mut out = vec![0; w * h];
            for y in 0..h {
                for x in 0..w {
                    let at = |o: i32| {
                        let (tx, ty) = if across {
                            ((x as i32 + o).clamp(0, w as i32 - 1) as usize, y)
                        } else {
                            (x, (y as i32 + o).clamp(0, h as i32 - 1) as usize)
                        };
                        ty * w + tx
                    };
                    // 65535 / (1 + (ΔI/σ)²), truncated, as the doc defines it.
                    let weight = |a: u8, b: u8| {
                        let t = a.abs_diff(b) as f32 / sigma;
                        (65535.0 / (1.0 + t * t)) as u32
                    };
                    let mut taps: Vec<(u32, u32)> = (-4..=4)
                        .map(|o| (q[at(o)], weight(img[y * w + x], img[at(o)])))
                        .collect();
                    taps.sort();
                    let total: u32 = taps.iter().map(|t| t.1).sum();
                    let mut acc = 0;
                    out[y * w + x] = taps[8].0;
                    for t in &taps {
                        acc += t.1;
                        if 2 * acc >= total {
                            out[y * w + x] = t.0;
                            break;
                        }
                    }
                }
            }
            out
        };
        let v = pass(&pass(&q, true), false);
        v.iter().map(|&k| k as f32 / scale).collect()
    }

    #[test]
    fn weighted_median_is_its_definition() {
        // Random disparities and intensities on a map small enough that every pixel is near
        // an edge of it, and one wider than a vector row.
        let mut rng = 7u32;
        let mut next = || {
            rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            rng >> 16
        };
        // (Rows of 9, 16, 23 and 70: under one AVX-512 block, one, one and a part, several.)
        for (w, h) in [(23, 17), (70, 9), (9, 6), (16, 5)] {
            let img: Vec<u8> = (0..w * h).map(|_| (next() % 256) as u8).collect();
            let disp: Vec<f32> = (0..w * h).map(|_| (next() % 4000) as f32 / 64.0).collect();
            let mut got = vec![0.0; w * h];
            weighted_median(&disp, &img, w, h, 20.0, &mut got);
            let want = weighted_median_by_definition(&disp, &img, w, h);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{w}x{h}"
            );
        }
    }

    #[test]
    fn weighted_median_moves_a_fattened_edge_to_the_image_edge() {
        // Image: dark (50) left of column 20, bright (200) from it. Disparity: 30 (near) from
        // column 18 — two pixels of the dark side claimed by the near surface, as a matching
        // window straddling the edge does — and 10 left of it. Column 19's 9 taps (15..=23):
        // 10 at 15, 16, 17 (dark, weight 1 each: 3), 30 at 18, 19 (dark: 2) and 20..=23
        // (bright, 1 / (1 + (150/20)²) = 0.0174 each: 0.07); 3 of 5.07 is more than half, so 10.
        // Column 18 likewise (4 against 2.05). Columns 20 on keep 30 (their dark taps are
        // outweighed by at least five bright ones). Every row is the same, so the vertical pass
        // changes nothing.
        let (w, h) = (40, 12);
        let img: Vec<u8> = (0..w * h)
            .map(|p| if p % w < 20 { 50 } else { 200 })
            .collect();
        let disp: Vec<f32> = (0..w * h)
            .map(|p| if p % w < 18 { 10.0 } else { 30.0 })
            .collect();
        let mut out = vec![0.0; w * h];
        weighted_median(&disp, &img, w, h, 20.0, &mut out);
        for y in 0..h {
            for x in 0..w {
                let want = if x < 20 { 10.0 } else { 30.0 };
                assert_eq!(out[y * w + x], want, "({x}, {y})");
            }
        }
        // Without an intensity edge all weights are 1 and the filter is a plain 9-tap median
        // per pass: a 5-pixel strip is the majority of its own pixels' windows and stays.
        let flat = vec![100u8; w * h];
        let wide: Vec<f32> = (0..w * h)
            .map(|p| {
                if (10..15).contains(&(p % w)) {
                    30.0
                } else {
                    10.0
                }
            })
            .collect();
        weighted_median(&wide, &flat, w, h, 20.0, &mut out);
        assert_eq!(out[5 * w + 12], 30.0);
        assert_eq!(out[5 * w + 5], 10.0);
    }

    #[test]
    fn weighted_median_by_hand() {
        // Values 1..9 with weight 1 except value 9, which weighs 10: total 18, half 9; the
        // cumulative weight reaches 9 first at value 9 (8 + 10 = 18 >= 9 at the ninth value;
        // 8 < 9 before it).
        let key = |d: u32, w: u32| [(d << 16) | w];
        let mut k: [[u32; 1]; 9] = std::array::from_fn(|i| key(9 - i as u32, 1));
        k[0] = key(9, 10);
        assert_eq!(weighted_median9_keys(k)[0] >> 16, 9);
        // Equal weights: the plain median, 5.
        let k: [[u32; 1]; 9] = std::array::from_fn(|i| key(9 - i as u32, 1));
        assert_eq!(weighted_median9_keys(k)[0] >> 16, 5);
    }

    #[test]
    fn sorting_network_sorts() {
        let mut rng = 5u32;
        for _ in 0..2000 {
            let v: [f32; 8] = std::array::from_fn(|_| {
                rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                ((rng >> 20) % 50) as f32
            });
            let mut want = v;
            want.sort_by(f32::total_cmp);
            assert_eq!(sort8(v), want);
        }
    }

    #[test]
    fn median_network_matches_sorting() {
        let mut rng = 1u32;
        for _ in 0..2000 {
            let mut v = [0.0f32; 9];
            for x in v.iter_mut() {
                rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                *x = (rng >> 20) as f32 / 16.0;
            }
            let mut sorted = v;
            sorted.sort_by(f32::total_cmp);
            assert_eq!(median9(v), sorted[4], "{v:?}");
        }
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

    /// The check as first written, pixel by pixel with early exits: the reference for the
    /// branch-free and AVX2 rows.
    fn left_right_reference(l: &mut [f32], r: &[f32], tol: f32, occ: &mut [bool]) {
        let w = l.len();
        for x in 0..w {
            let d = l[x];
            if d.is_nan() {
                continue;
            }
            let xr = x as f32 - d + 0.5;
            let xi = if xr < 0.0 { -1 } else { xr as isize };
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
    }

    #[test]
    fn left_right_rows_equal_the_reference() {
        // Random rows (odd width: a partial block of eight) with holes, disparities beyond
        // both image edges, negative ones, and right values at exactly the tolerance.
        let mut seed = 3u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 40) as f32 / (1u64 << 24) as f32
        };
        let w = 77;
        for _ in 0..200 {
            let mut l: Vec<f32> = (0..w)
                .map(|_| match (rnd() * 10.0) as u32 {
                    0 => NONE,
                    1 => -1.5,
                    2 => 90.0,
                    _ => (rnd() * 40.0 * 4.0).round() / 4.0,
                })
                .collect();
            let r: Vec<f32> = (0..w)
                .map(|_| match (rnd() * 8.0) as u32 {
                    0 => NONE,
                    _ => (rnd() * 40.0 * 4.0).round() / 4.0,
                })
                .collect();
            let (mut want, mut want_occ) = (l.clone(), vec![false; w]);
            left_right_reference(&mut want, &r, 1.0, &mut want_occ);
            // The portable row, and the check (AVX2 where the CPU has it).
            let (mut p, mut p_occ) = (l.clone(), vec![false; w]);
            lr_row(&mut p, &r, 1.0, &mut p_occ, 0);
            let occ = left_right_check(&mut l, &r, w, 1.0);
            let bits = |v: &[f32]| {
                let nan = |d: &f32| if d.is_nan() { u32::MAX } else { d.to_bits() };
                v.iter().map(nan).collect::<Vec<_>>()
            };
            assert_eq!(bits(&l), bits(&want));
            assert_eq!(occ, want_occ);
            assert_eq!(bits(&p), bits(&want));
            assert_eq!(p_occ, want_occ);
        }
    }
}
