//! Coarse-to-fine matching: semi-global matching at half resolution, then 8-path semi-global
//! matching at full resolution over a band of [`K`] disparities around the coarse estimate
//! (the hierarchical scheme of tSGM, Rothermel et al. 2012).
//!
//! At 640x368x64 the full volume is 15 M cells per path; the half-resolution volume is 1/8 of
//! that and the 32-disparity band 1/2, so 5/8 of the cells — and a path step costs per
//! register, one 32-byte register per band against two for 64 disparities. The band also
//! keeps the fine level from jumping to far-off false minima in weak texture (bad-2 on the
//! shared scenes 3.28 % against 3.30 % for full-range SGM, before the weighted median).
//!
//! Each pixel's band starts at its own offset `o(p)`, so a path step from `q` to `p` reads
//! `q`'s costs shifted by `o(p) − o(q)`. Path states are stored with [`BIG`] padding on both
//! sides, so the shifted read is a plain (unaligned) slice, and disparities outside `q`'s band
//! are reachable only through the P2 jump, as in full-range SGM.

use crate::post::NONE;
use crate::sgm::{Dims, Penalties};
use image::GrayImage;
use multiversion::multiversion;
use rayon::prelude::*;

/// Disparities per band.
pub const K: usize = 32;
/// Pixels ahead that a pass row fetches its costs for (see `row_kernel`).
const COST_AHEAD: isize = 32;
/// Bytes of one path state, `[BIG; MID] L[0..K] [BIG; ..] [min L; 4]`: one cache line
/// ([`State`]).
const STATE: usize = 64;
/// Index of `L[0]` in a state. A window of the state shifted by `s` (band indices s − 1 ..
/// s + K) lies in its bytes 4 .. 60 for |s| <= [`NEAR`]; larger shifts (rare: depth edges)
/// are read from a padded copy.
const MID: usize = 16;
/// Largest band shift read straight from a state.
const NEAR: i32 = (MID - 5) as i32;
/// Index of `min_k L[k]` in a state, four times over (beyond every window read from it): the
/// row kernels read it as one dword, whose broadcast is a plain load (a byte's broadcast
/// needs a shuffle too, and its scalar load and moves cost four instructions a step).
const MIN4: usize = STATE - 4;
// The windows read bytes MID − NEAR − 1 ..= MID + NEAR + K, before the minimum.
const _: () = assert!((MID as i32 + NEAR + K as i32) < MIN4 as i32 && (MID as i32) > NEAR);
/// Bytes of a pixel's [`Paths`], and the offsets of its diagonal states.
const PATHS: usize = std::mem::size_of::<Paths>();
const A: usize = std::mem::offset_of!(Paths, a);
const B: usize = std::mem::offset_of!(Paths, b);
/// Sentinel outside a band.
const BIG: u8 = u8::MAX;

/// Half-size image, each pixel the rounded mean of a 2x2 block, `(a + b + c + d + 2) / 4`:
/// what `image`'s area-averaging thumbnail of the even-sized part gives (tested equal), in a
/// loop that vectorises — the thumbnail's per-pixel windows took a millisecond per pair. An
/// odd last row or column is dropped, so coarse pixel i covers full-size pixels 2i and 2i + 1
/// exactly, as [`offsets`] assumes.
pub fn downsample2(img: &GrayImage) -> GrayImage {
    let (w, h) = (img.width() as usize / 2, img.height() as usize / 2);
    let (src, sw) = (img.as_raw(), img.width() as usize);
    let mut out = vec![0u8; w * h];
    for (y, row) in out.chunks_exact_mut(w.max(1)).enumerate().take(h) {
        let (a, b) = (
            &src[2 * y * sw..][..2 * w],
            &src[(2 * y + 1) * sw..][..2 * w],
        );
        downsample_row(a, b, row);
    }
    GrayImage::from_raw(w as u32, h as u32, out).expect("w*h pixels")
}

/// One row of [`downsample2`] from the two full-size rows `a` and `b` (multiversioned: the
/// portable build's loop ran at SSE2 width).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn downsample_row(a: &[u8], b: &[u8], out: &mut [u8]) {
    let (a, _) = a.as_chunks::<2>();
    let (b, _) = b.as_chunks::<2>();
    for ((o, a), b) in out.iter_mut().zip(a).zip(b) {
        let s = a[0] as u16 + a[1] as u16 + b[0] as u16 + b[1] as u16;
        *o = ((s + 2) / 4) as u8;
    }
}

/// Band offsets at full resolution from a dense half-resolution map `coarse` of the
/// half-size image `small`: the band is centred on twice the coarse disparity. Where the 3x3
/// coarse neighbourhood agrees to within the band's slack the band is centred on the middle of
/// its range; across a depth edge it takes the neighbour whose intensity is closest to the
/// pixel's own (joint bilateral upsampling, Kopf et al. 2007), so a pixel on the background
/// side of an edge searches around the background.
pub fn offsets(coarse: &[f32], small: &GrayImage, full: &GrayImage, d_count: usize) -> Vec<u16> {
    let mut out = Vec::new();
    offsets_into(coarse, small, full, d_count, &mut out);
    out
}

/// [`offsets`] into a reused buffer. `small` is the half-size image of `full` (as
/// [`downsample2`] makes it) and `coarse` a dense map of it.
pub fn offsets_into(
    coarse: &[f32],
    small: &GrayImage,
    full: &GrayImage,
    d_count: usize,
    out: &mut Vec<u16>,
) {
    let mut range = Extremes::default();
    range.compute(coarse, small.width() as usize);
    offsets_from(coarse, &range, small, full, d_count, out)
}

/// The minimum and the maximum over each pixel's 3x3 neighbourhood of a coarse map, which
/// both the band offsets ([`offsets_from`]) and the coarse fill ([`fill_from_coarse_with`])
/// read: made once a match.
#[derive(Debug, Clone, Default)]
pub struct Extremes {
    lo: Vec<f32>,
    hi: Vec<f32>,
}

impl Extremes {
    /// The extremes of the dense map `c` with rows of `cw`, keeping the memory.
    pub fn compute(&mut self, c: &[f32], cw: usize) {
        extremes3x3(c, cw, &mut self.lo, &mut self.hi);
    }
}

/// [`offsets_into`] with the coarse map's [`Extremes`] (`range`) made already.
pub fn offsets_from(
    coarse: &[f32],
    range: &Extremes,
    small: &GrayImage,
    full: &GrayImage,
    d_count: usize,
    out: &mut Vec<u16>,
) {
    // Working memory kept per thread (fresh memory would be page-faulted in every call).
    thread_local! {
        static SCRATCH: std::cell::RefCell<Vec<i16>> =
            const { std::cell::RefCell::new(Vec::new()) };
    }
    let (cw, ch) = (small.width() as usize, small.height() as usize);
    let (w, h) = (full.width() as usize, full.height() as usize);
    assert!(
        cw == w / 2 && ch == h / 2 && cw > 0 && ch > 0,
        "a half-size image"
    );
    assert_eq!(coarse.len(), cw * ch, "a map of the half-size image");
    let (si, fi) = (small.as_raw(), full.as_raw());
    let top = d_count.saturating_sub(K) as i32;
    let slack = (K - 6) as f32 / 2.0;
    assert!(range.lo.len() == coarse.len() && range.hi.len() == coarse.len());
    crate::with_scratch(&SCRATCH, |smooth| {
        smooth.resize(cw * ch, 0);
        // Per coarse pixel: the band start when its 3x3 neighbourhood is smooth, else −1.
        let (rlo, rhi): (&[f32], &[f32]) = (&range.lo, &range.hi);
        smooth
            .par_chunks_mut(cw)
            .zip(rlo.par_chunks(cw).zip(rhi.par_chunks(cw)))
            .for_each(|(s, (lo, hi))| smooth_starts(lo, hi, slack, top, s));
        let smooth: &[i16] = smooth;
        out.resize(w * h, 0);
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let cy = (y / 2).min(ch - 1);
            let srow = &smooth[cy * cw..(cy + 1) * cw];
            // Every pixel takes its coarse pixel's start (an odd last column the last coarse
            // column's) ...
            for (pair, &s) in row.chunks_exact_mut(2).zip(srow) {
                pair.fill(s as u16);
            }
            row[w - 1] = srow[cw - 1] as u16;
            // ... and the pixels of a rough coarse pixel the start of the coarse neighbour
            // closest in intensity.
            let (y0, y1) = (cy.saturating_sub(1), (cy + 1).min(ch - 1));
            for (cx, _) in srow.iter().enumerate().filter(|&(_, &s)| s < 0) {
                let (x0, x1) = (cx.saturating_sub(1), (cx + 1).min(cw - 1));
                let xs = if cx + 1 == cw {
                    2 * cx..w
                } else {
                    2 * cx..2 * cx + 2
                };
                for x in xs {
                    let g = fi[y * w + x];
                    // Closest intensity, then the nearest position (the centre comes first).
                    let mut best = (g.abs_diff(si[cy * cw + cx]), coarse[cy * cw + cx]);
                    for yy in y0..=y1 {
                        for xx in x0..=x1 {
                            let dg = g.abs_diff(si[yy * cw + xx]);
                            if dg < best.0 {
                                best = (dg, coarse[yy * cw + xx]);
                            }
                        }
                    }
                    row[x] = band_start(2.0 * best.1, top) as u16;
                }
            }
        });
    });
}

/// One row of [`offsets_into`]'s smooth band starts: the start of a band centred on the
/// neighbourhood's range where that range (`lo` ..= `hi`, coarse disparities) is at most
/// `slack`, else −1 (a multiversioned row: the portable build's loop ran scalar).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn smooth_starts(lo: &[f32], hi: &[f32], slack: f32, top: i32, out: &mut [i16]) {
    for ((s, &lo), &hi) in out.iter_mut().zip(lo).zip(hi) {
        let start = band_start(lo + hi, top) as i16;
        *s = if hi - lo <= slack { start } else { -1 };
    }
}

/// Per pixel of a dense map `c` (rows of `cw`): the minimum and the maximum over its 3x3
/// neighbourhood (clamped at the edges), into `lo` and `hi`. Separable: along the rows, then
/// down the columns (the same extremes as over each window: no NaN).
fn extremes3x3(c: &[f32], cw: usize, lo: &mut Vec<f32>, hi: &mut Vec<f32>) {
    let ch = c.len() / cw;
    thread_local! {
        static ROWS: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
            const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
    }
    crate::with_scratch(&ROWS, |(rlo, rhi)| {
        for v in [&mut *rlo, &mut *rhi, &mut *lo, &mut *hi] {
            v.resize(cw * ch, 0.0);
        }
        rlo.par_chunks_mut(cw)
            .zip(rhi.par_chunks_mut(cw))
            .zip(c.par_chunks(cw))
            .for_each(|((lo, hi), c)| extremes3(c, lo, hi));
        let (rlo, rhi): (&[f32], &[f32]) = (rlo, rhi);
        lo.par_chunks_mut(cw)
            .zip(hi.par_chunks_mut(cw))
            .enumerate()
            .for_each(|(cy, (lrow, hrow))| {
                let rows = [cy.saturating_sub(1), cy, (cy + 1).min(ch - 1)];
                let l = rows.map(|r| &rlo[r * cw..(r + 1) * cw]);
                let h = rows.map(|r| &rhi[r * cw..(r + 1) * cw]);
                extremes_down(l, h, lrow, hrow);
            });
    });
}

/// `lo` = the minimum of the three rows `l`, `hi` the maximum of the three rows `h`, lane by
/// lane. (Zipped slices, so that it vectorises: indexed, it ran scalar at 5 ns a pixel.)
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn extremes_down(l: [&[f32]; 3], h: [&[f32]; 3], lo: &mut [f32], hi: &mut [f32]) {
    for (((o, &a), &b), &c) in lo.iter_mut().zip(l[0]).zip(l[1]).zip(l[2]) {
        *o = a.min(b).min(c);
    }
    for (((o, &a), &b), &c) in hi.iter_mut().zip(h[0]).zip(h[1]).zip(h[2]) {
        *o = a.max(b).max(c);
    }
}

/// `lo[x]` and `hi[x]`: the minimum and the maximum of `c[x − 1 ..= x + 1]` (clamped to the
/// row).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn extremes3(c: &[f32], lo: &mut [f32], hi: &mut [f32]) {
    let n = c.len();
    if n == 1 {
        (lo[0], hi[0]) = (c[0], c[0]);
        return;
    }
    (lo[0], hi[0]) = (c[0].min(c[1]), c[0].max(c[1]));
    (lo[n - 1], hi[n - 1]) = (c[n - 2].min(c[n - 1]), c[n - 2].max(c[n - 1]));
    for ((l, h), t) in lo[1..n - 1]
        .iter_mut()
        .zip(&mut hi[1..n - 1])
        .zip(c.windows(3))
    {
        *l = t[0].min(t[1]).min(t[2]);
        *h = t[0].max(t[1]).max(t[2]);
    }
}

/// The band start for a band centred on `centre` (full-resolution disparity), in 0 ..= top.
#[inline]
fn band_start(centre: f32, top: i32) -> i32 {
    // Truncation, not `floor` (a library call on baseline x86-64, once a pixel): the two
    // differ only below 0, where both starts clamp to 0.
    ((centre + 0.5) as i32 - (K / 2) as i32).clamp(0, top)
}

/// Band costs of one row: `out[x * K + k] = popcount(left[x] ^ right[x − o(x) − k])`,
/// `max_cost` where that falls outside the image. `padded`: the right row with K entries in
/// front (made by [`cost_volume_with`]), so that a band cut by the image's left edge is read as
/// a whole window too and its outside part replaced in vector lanes (a scalar loop there took
/// 45 % of the row: up to 63 of 640 columns).
// With AVX-512's vector popcount (VPOPCNTQ), eight costs an instruction.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512vpopcntdq+popcnt",
    "x86_64+avx2+popcnt",
    "x86_64+sse4.2+popcnt",
    "aarch64+neon"
))]
fn cost_row(left: &[u64], padded: &[u64], off: &[u16], max_cost: u8, out: &mut [u8]) {
    let right = &padded[K..];
    for (x, (cell, &o)) in out.chunks_exact_mut(K).zip(off).enumerate() {
        let l = left[x];
        let o = o as usize;
        if x + 1 >= o + K {
            let win: &[u64; K] = right[x + 1 - o - K..=x - o].try_into().expect("K values");
            for k in 0..K {
                cell[k] = (l ^ win[K - 1 - k]).count_ones() as u8;
            }
        } else if x + 1 > o {
            // Band indices below `valid` keep x − o − k inside the image; the window's slot
            // j is column x − o − (K − 1 − j), at j + x + 1 − o in `padded`.
            let valid = x + 1 - o;
            let win: &[u64; K] = padded[x + 1 - o..x + 1 - o + K]
                .try_into()
                .expect("K values");
            for k in 0..K {
                let c = (l ^ win[K - 1 - k]).count_ones() as u8;
                cell[k] = if k < valid { c } else { max_cost };
            }
        } else {
            cell.fill(max_cost);
        }
    }
}

/// [`cost_row`] with AVX-512 (F, BW, VBMI, VPOPCNTDQ): a cell's 32 distances are four
/// registers of XORs and vector popcounts, and their low bytes go into the cell, in reverse
/// order, by three byte permutes (the compiler's narrowing of the loop took nine shuffles).
/// Every window is read from the padded row; the band's part outside the image (the first
/// `x + 1 − o` lanes are inside) is masked to `max_cost`. The same bytes as [`cost_row`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vbmi,avx512vpopcntdq")]
fn cost_row_vbmi(left: &[u64], padded: &[u64], off: &[u16], max_cost: u8, out: &mut [u8]) {
    use std::arch::x86_64::*;
    const { assert!(K == 32) };
    let w = left.len();
    assert!(padded.len() == K + w && off.len() == w && out.len() == w * K);
    // Byte j of the first permute's result: the distance of band index j, i.e. of window
    // slot 31 − j — qword 7 − j of the fourth register (slots 24..32, first operand) for
    // j < 8, qword 15 − j of the third (second operand) for j < 16; the second permute the
    // same from the second and first registers; the third puts the two halves together.
    static PICK: [u8; 64] = {
        let mut t = [0u8; 64];
        let mut j = 0;
        while j < 16 {
            t[j] = if j < 8 {
                8 * (7 - j) as u8
            } else {
                64 + 8 * (15 - j) as u8
            };
            j += 1;
        }
        t
    };
    static JOIN: [u8; 64] = {
        let mut t = [0u8; 64];
        let mut j = 0;
        while j < 32 {
            t[j] = if j < 16 { j as u8 } else { 64 + (j - 16) as u8 };
            j += 1;
        }
        t
    };
    // SAFETY: window loads of 32 u64 at x + 1 − o .. + K of `padded` (K + w long), with
    // 1 <= x + 1 − o <= x + 1 <= w; the cell's 32-byte store at x · K of `out` (w · K long);
    // the 64-byte tables; the features are enabled here and checked by the caller.
    unsafe {
        let (pick, join) = (
            _mm512_loadu_si512(PICK.as_ptr() as *const _),
            _mm512_loadu_si512(JOIN.as_ptr() as *const _),
        );
        let outside = _mm256_set1_epi8(max_cost as i8);
        for x in 0..w {
            let o = *off.get_unchecked(x) as usize;
            let cell = out.as_mut_ptr().add(x * K) as *mut __m256i;
            if x < o {
                _mm256_storeu_si256(cell, outside);
                continue;
            }
            let at = padded.as_ptr().add(x + 1 - o);
            let l = _mm512_set1_epi64(*left.get_unchecked(x) as i64);
            let d = |i: usize| {
                _mm512_popcnt_epi64(_mm512_xor_si512(
                    l,
                    _mm512_loadu_si512(at.add(8 * i) as *const _),
                ))
            };
            let hi = _mm512_permutex2var_epi8(d(3), pick, d(2));
            let lo = _mm512_permutex2var_epi8(d(1), pick, d(0));
            let c = _mm512_castsi512_si256(_mm512_permutex2var_epi8(hi, join, lo));
            let valid = x + 1 - o;
            let c = if valid < K {
                _mm256_mask_blend_epi8((1u32 << valid) - 1, outside, c)
            } else {
                c
            };
            _mm256_storeu_si256(cell, c);
        }
    }
}

/// Whether [`cost_row_vbmi`] runs here.
fn has_cost_vbmi() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        has!("avx512f")
            && has!("avx512bw")
            && has!("avx512vl")
            && has!("avx512vbmi")
            && has!("avx512vpopcntdq")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The band cost volume `[y][x][K]`, rows in parallel.
pub fn cost_volume_into(
    left: &[u64],
    right: &[u64],
    off: &[u16],
    w: usize,
    max_cost: u8,
    out: &mut Vec<u8>,
) {
    cost_volume_with(has_cost_vbmi(), left, right, off, w, max_cost, out)
}

/// [`cost_volume_into`] with [`cost_row_vbmi`] where `vbmi` (the CPU must have it), else
/// [`cost_row`].
fn cost_volume_with(
    vbmi: bool,
    left: &[u64],
    right: &[u64],
    off: &[u16],
    w: usize,
    max_cost: u8,
    out: &mut Vec<u8>,
) {
    crate::mem::resize(out, left.len() * K, 0);
    out.par_chunks_mut(w * K)
        .zip(left.par_chunks(w).zip(right.par_chunks(w)))
        .zip(off.par_chunks(w))
        .for_each_init(Vec::new, |padded, ((o, (l, r)), off)| {
            // The right row with K entries in front (see `cost_row`).
            padded.clear();
            padded.resize(K, 0);
            padded.extend_from_slice(r);
            #[cfg(target_arch = "x86_64")]
            if vbmi {
                // SAFETY: only where the CPU has the kernel's features (`has_cost_vbmi`).
                unsafe { cost_row_vbmi(l, padded, off, max_cost, o) };
                return;
            }
            let _ = vbmi;
            cost_row(l, padded, off, max_cost, o)
        });
}

/// One path step in band coordinates: `prev` is the state of the previous pixel on the path,
/// whose band starts `shift` disparities below this one's; returns `min_k out`.
#[inline(always)]
fn step(
    c: &[u8; K],
    prev: &[u8; STATE],
    shift: i32,
    prev_min: u8,
    p1: u8,
    p2: u8,
    out: &mut [u8; STATE],
) -> u8 {
    let win = window(prev, shift);
    let jump = prev_min.saturating_add(p2);
    let o: &mut [u8; K] = (&mut out[MID..MID + K]).try_into().expect("K values");
    let mut m = u8::MAX;
    for k in 0..K {
        let near = win[k].min(win[k + 2]).saturating_add(p1);
        let best = win[k + 1].min(near).min(jump);
        let v = c[k] + (best - prev_min);
        o[k] = v;
        m = m.min(v);
    }
    m
}

/// The previous state seen from a pixel whose band starts `shift` above its own: `win[j]` is
/// its value at band index j − 1 + shift, [`BIG`] outside its band. At ±(K + 1) and beyond
/// every value is a sentinel; at ±K one end still sees the neighbour's last (first) value.
#[inline(always)]
fn window(prev: &[u8; STATE], shift: i32) -> [u8; K + 2] {
    let mut win = [BIG; K + 2];
    // Band indices lo .. hi of the window fall inside the previous band.
    let (lo, hi) = ((shift - 1).max(0), (shift + K as i32 + 1).min(K as i32));
    if lo < hi {
        let (lo, hi) = (lo as usize, hi as usize);
        let at = (lo as i32 - (shift - 1)) as usize;
        win[at..at + hi - lo].copy_from_slice(&prev[MID + lo..MID + hi]);
    }
    win
}

/// A path state: one aligned cache line, so that each state load and store touches one line
/// and the rows of states (3 paths, two rows) take half the cache they did at 128 bytes.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct State([u8; STATE]);

/// A pixel's vertical and two diagonal path states in one pass (`a` continues to the next
/// row's pixel x + 1 in scan order, `b` to x − 1): one pointer reaches all three, with their
/// minima, which keeps the AVX2 row loop's addresses in registers.
#[derive(Clone, Copy)]
#[repr(C)]
struct Paths {
    v: State,
    a: State,
    b: State,
}

impl std::ops::Deref for State {
    type Target = [u8; STATE];
    fn deref(&self) -> &[u8; STATE] {
        &self.0
    }
}

impl std::ops::DerefMut for State {
    fn deref_mut(&mut self) -> &mut [u8; STATE] {
        &mut self.0
    }
}

/// `out = a + b` over the band, widened to u16 (the horizontal and vertical paths only).
#[inline(always)]
fn sum2(a: &[u8; STATE], b: &[u8; STATE], out: &mut [u16]) {
    for k in 0..K {
        out[k] = a[MID + k] as u16 + b[MID + k] as u16;
    }
}

/// `out = a + b + c + d` over the band, widened to u16.
#[inline(always)]
fn sum4(a: &[u8; STATE], b: &[u8; STATE], c: &[u8; STATE], d: &[u8; STATE], out: &mut [u16]) {
    for k in 0..K {
        out[k] = a[MID + k] as u16 + b[MID + k] as u16 + c[MID + k] as u16 + d[MID + k] as u16;
    }
}

/// Makes a row kernel (`row_avx2`, `row_avx512`: the same code under two sets of target
/// features, the second with the sums in AVX-512 registers; a shared `#[inline(always)]`
/// body left its intrinsics uninlined, 25x slower).
///
/// One whole row of a pass with AVX2: per pixel, in scan order, the vertical and both
/// diagonal steps (from the previous row), the horizontal step (from the previous pixel) and
/// the sum of the four paths. One loop for all four lets the out-of-order core run the
/// vertical steps of the next pixels while the horizontal path waits on its chain (each step
/// needs the minimum of the one before); the three vertical results are summed from registers.
/// Each pixel's costs are loaded once, and the row's bounds are checked once up front. On
/// the first row (`first`) every path starts at its costs: L = C. Without `DIAG` the
/// diagonal steps are skipped and the sum holds the horizontal and vertical paths only.
///
/// The horizontal path keeps the previous pixel's costs in a register: reloading them from
/// memory right after storing them, one byte off, would stall on every pixel (the store
/// cannot be forwarded to a load it only partly covers). Band shifts of up to ±2 between
/// neighbours are register shuffles: with VBMI one two-source byte permute a window, from a
/// table of indices, where a lane swap and a byte align each were picked by a jump table
/// (with the two-instruction byte pairs below, the aggregation 5-8 % faster, by turns).
///
/// Each step's P2 comes from the image's [`P2Maps`] (`p2`: the vertical, two diagonal and
/// horizontal rows for this row and pass, indexed by column) and the jump `min L(q) + P2` is
/// formed in vector registers from broadcast loads: no per-pixel intensity differences, table
/// lookups or scalar saturation (about 15 % fewer instructions a pixel; the portable path
/// still looks P2 up from the image, and the tests hold the two equal).
macro_rules! row_kernel {
    ($(#[$attr:meta])* $name:ident, $wide:expr, $vbmi:expr) => {
        $(#[$attr])*
        #[cfg(target_arch = "x86_64")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name<const FORWARD: bool, const DIAG: bool, const FIRST: bool>(
            crow: &[[u8; K]],
            (o, op): (&[u16], &[u16]),
            p2: [&[u8]; 4],
            p1: u8,
            prev: &[Paths],
            cur: &mut [Paths],
            shifts: &mut [u32],
            orow: &mut [u16],
            stream: bool,
            next: *const u16,
        ) {
            /// The sums widened and added in AVX-512 registers.
            const WIDE: bool = $wide;
            /// The horizontal path's shifted windows as byte permutes (AVX-512 VBMI).
            const VBMI: bool = $vbmi;
    use std::arch::x86_64::*;
    const { assert!(K == 32) };
    let w = crow.len();
    assert!(shifts.len() == w);
    if !FIRST {
        pack_shifts::<DIAG>(o, op, shifts);
    }
    let [p2v, p2a, p2b, p2h] = p2;
    assert!(o.len() == w && op.len() == w);
    assert!(p2v.len() >= w && p2a.len() >= w && p2b.len() >= w && p2h.len() >= w);
    assert!(prev.len() == w && cur.len() == w);
    assert!(orow.len() == w * K);
    // Streaming (non-temporal) stores need the sums' rows aligned to their 64 bytes.
    let stream = stream && (orow.as_ptr() as usize).is_multiple_of(64);
    let empty = FRESH;
    // Padded copies for large shifts: `far` takes a state's K values at 2K (the rest stays
    // BIG), `big_row` is all BIG.
    let mut far = [BIG; 5 * K];
    let big_row = [BIG; 5 * K];
    let (far, big_row) = (far.as_mut_ptr(), big_row.as_ptr());
    // SAFETY (whole block): every index below is < w, the length of every slice (asserted);
    // state loads stay inside STATE bytes (shifts up to NEAR; larger ones read `far` at
    // 2K + s − 1 ..= 2K + s + K + 1 for |s| <= K, inside 5K, or `big_row`), cost loads are
    // the K bytes of a cell, the sums are 32 u16 at x · K of `orow` (w · K long), permute
    // indices are rows t + 3 of `SHIFT_INDEX` for |t| <= 3; AVX2 (and what the kernel's
    // name says) is enabled here and checked by the caller.
    unsafe {
        let big = _mm256_set1_epi8(-1);
        let p1v = _mm256_set1_epi8(p1 as i8);
        // The 16 byte minima of v's halves as 8 words, each the lesser of a pair of them,
        // for PHMINPOSUW: two steps deep where a half-register shift and a widening were
        // three (the horizontal path waits on this minimum every pixel: a pass about 5 %
        // faster, by turns). The byte minimum of r and r shifted down a byte per word holds
        // the pair's minimum in the low byte and min(high, 0) = 0 in the high one: the word
        // itself, in two instructions where a mask, a shift and a word minimum were three.
        let byte_pairs = |v: __m256i| -> __m128i {
            let r = _mm_min_epu8(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
            _mm_min_epu8(r, _mm_srli_epi16::<8>(r))
        };
        // The minimum of `v` in the low byte (the state keeps the low four bytes); in every
        // byte without AVX-512, whose state reads broadcast a dword (see `splat4`).
        let hmin4 = |v: __m256i| -> __m128i {
            let m = _mm_minpos_epu16(byte_pairs(v));
            if WIDE { m } else { _mm_broadcastb_epi8(m) }
        };
        // The step from the three windows of the previous state (band index k − 1, k, k + 1)
        // with cost `c`, the previous minimum `mq` and P2 `p2` (both in every lane):
        // C + min(L, L± + P1, mq + P2) − mq as C + min(min(L, L± + P1) − mq, P2). The same
        // values: every L (and BIG) is at least mq, and where mq + P2 saturates the jump never
        // wins either way; L stays below C + P2 <= 252, so nothing wraps. One instruction
        // fewer, and mq two steps from the result instead of three (the horizontal path waits
        // on it every pixel).
        let core =
            |c: __m256i, lo: __m256i, mid: __m256i, hi: __m256i, mq: __m256i, p2: __m256i| {
                let near = _mm256_adds_epu8(_mm256_min_epu8(lo, hi), p1v);
                let local = _mm256_sub_epi8(_mm256_min_epu8(mid, near), mq);
                _mm256_add_epi8(c, _mm256_min_epu8(local, p2))
            };
        // The minimum of `v` in every lane (PHMINPOSUW leaves it in the low byte).
        let hmin_all = |v: __m256i| -> __m256i {
            _mm256_broadcastb_epi8(_mm_minpos_epu16(byte_pairs(v)))
        };
        let splat = |b: *const u8| _mm256_set1_epi8(*b as i8);
        // A state's minimum (the byte at `m`; without AVX-512 four equal bytes there) in every
        // lane. With AVX-512 enabled the compiler broadcasts the byte straight from memory,
        // which saves each state's store a broadcast (three a pixel); without, a byte's
        // broadcast took a scalar load, two moves and a shuffle.
        let splat4 = |m: *const u8| {
            if WIDE {
                _mm256_set1_epi8(*m as i8)
            } else {
                _mm256_set1_epi32((m as *const i32).read_unaligned())
            }
        };
        // The window of state `q` seen from a pixel whose band starts `s` above q's (band
        // indices s − 1 ..= s + K): in the state itself, or for larger shifts in `big_row`
        // (no overlap) or a copy in `far`, which the next window may overwrite.
        let window_at = |q: *const u8, s: i32| -> *const u8 {
            if (-NEAR..=NEAR).contains(&s) {
                q.offset((MID as i32 + s - 1) as isize)
            } else if s.abs() > K as i32 {
                big_row.add(K)
            } else {
                // Rare large shifts (this one stalls).
                let at = far.add(2 * K);
                let v = _mm256_loadu_si256(q.add(MID) as *const __m256i);
                _mm256_storeu_si256(at as *mut __m256i, v);
                at.offset(s as isize - 1) as *const u8
            }
        };
        // A vertical or diagonal step from the window at `pp` (see `window_at`) and the
        // previous minimum at `mq`; writes the new costs and their minimum to `out` and
        // returns the costs.
        let step = |c: __m256i, pp: *const u8, mq: *const u8, p2: *const u8, out: *mut u8| {
            let v = if FIRST {
                c
            } else {
                let lo = _mm256_loadu_si256(pp as *const __m256i);
                let mid = _mm256_loadu_si256(pp.add(1) as *const __m256i);
                let hi = _mm256_loadu_si256(pp.add(2) as *const __m256i);
                core(c, lo, mid, hi, splat4(mq), splat(p2))
            };
            _mm256_storeu_si256(out.add(MID) as *mut __m256i, v);
            _mm_storeu_si32(out.add(MIN4), hmin4(v));
            v
        };
        // shifted(v, t)[k] = v[k + t], BIG outside 0..K.
        let shifted = |v: __m256i, t: i32| -> __m256i {
            let up = _mm256_permute2x128_si256::<0x21>(v, big);
            let dn = _mm256_permute2x128_si256::<0x02>(v, big);
            match t {
                0 => v,
                1 => _mm256_alignr_epi8::<1>(up, v),
                2 => _mm256_alignr_epi8::<2>(up, v),
                3 => _mm256_alignr_epi8::<3>(up, v),
                -1 => _mm256_alignr_epi8::<15>(v, dn),
                -2 => _mm256_alignr_epi8::<14>(v, dn),
                -3 => _mm256_alignr_epi8::<13>(v, dn),
                _ => unreachable!("shifts beyond 3 take the memory path"),
            }
        };
        let mut prev_h = _mm256_setzero_si256();
        let mut prev_min = _mm256_setzero_si256();
        // The previous costs at 2K of BIG padding: windows at shifts −(K + 1) ..= K + 1 read
        // 2K + s − 1 .. 2K + s + 1 + K, inside 5K.
        let mut spill = [BIG; 5 * K];
        for xs in 0..w {
            let x = if FORWARD { xs } else { w - 1 - xs };
            let c = _mm256_loadu_si256(crow.get_unchecked(x).as_ptr() as *const __m256i);
            // The costs come from memory (the volume is 7.5 MB at 640x368): fetched 32 pixels
            // ahead, the aggregation is 7-10 % faster on two threads (the load stalled a tenth
            // of the kernel's samples; 16 ahead was too late). A prefetch past the row's ends
            // is harmless: it never faults.
            let ahead = crow.as_ptr().wrapping_offset(if FORWARD {
                x as isize + COST_AHEAD
            } else {
                x as isize - COST_AHEAD
            });
            _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
            if !next.is_null() {
                // The caller's next read (see `PassState::row_before`), a line a pixel.
                _mm_prefetch::<_MM_HINT_T1>(next.wrapping_add(x * K) as *const i8);
            }
            let ox = *o.get_unchecked(x) as i32;
            let out = cur.as_mut_ptr().add(x);
            let (pv2, pa2, pb2) = (
                p2v.as_ptr().add(x),
                p2a.as_ptr().add(x),
                p2b.as_ptr().add(x),
            );
            let (ov, oa, ob) = (
                (*out).v.as_mut_ptr(),
                (*out).a.as_mut_ptr(),
                (*out).b.as_mut_ptr(),
            );
            let zero = _mm256_setzero_si256();
            // Vertical and diagonals (both diagonals skipped without `DIAG`).
            let sh = if FIRST { 0 } else { *shifts.get_unchecked(x) };
            let (vv, va, vb) = if FIRST {
                // Every path starts here (no previous state is read).
                let n = std::ptr::null();
                let vv = step(c, n, n, pv2, ov);
                if DIAG {
                    (vv, step(c, n, n, pa2, oa), step(c, n, n, pb2, ob))
                } else {
                    (vv, zero, zero)
                }
            } else if sh >> 24 == 0 {
                // The common case: shifts within NEAR, prepared by `pack_shifts`, and the
                // states at fixed distances from this column's.
                let q = prev.as_ptr().add(x) as *const u8;
                let shift = |i: u32| ((sh >> (8 * i)) as u8 as i8) as isize;
                let at = |q: *const u8, i: u32| q.offset(MID as isize - 1 + shift(i));
                let vv = step(c, at(q, 0), q.add(MIN4), pv2, ov);
                if DIAG {
                    let qa = q.sub(PATHS).add(A);
                    let qb = q.add(PATHS).add(B);
                    let va = step(c, at(qa, 1), qa.add(MIN4), pa2, oa);
                    let vb = step(c, at(qb, 2), qb.add(MIN4), pb2, ob);
                    (vv, va, vb)
                } else {
                    (vv, zero, zero)
                }
            } else {
                // Large shifts, and the row's ends, where a diagonal starts afresh (`empty`,
                // minimum 0: the step is the cost itself, whatever P2).
                let q = prev.get_unchecked(x).v.as_ptr();
                let s = ox - *op.get_unchecked(x) as i32;
                let vv = step(c, window_at(q, s), q.add(MIN4), pv2, ov);
                if DIAG {
                    let (q, s) = if x == 0 {
                        (empty.as_ptr(), 0)
                    } else {
                        let q = prev.get_unchecked(x - 1).a.as_ptr();
                        (q, ox - *op.get_unchecked(x - 1) as i32)
                    };
                    let va = step(c, window_at(q, s), q.add(MIN4), pa2, oa);
                    let (q, s) = if x + 1 == w {
                        (empty.as_ptr(), 0)
                    } else {
                        let q = prev.get_unchecked(x + 1).b.as_ptr();
                        (q, ox - *op.get_unchecked(x + 1) as i32)
                    };
                    let vb = step(c, window_at(q, s), q.add(MIN4), pb2, ob);
                    (vv, va, vb)
                } else {
                    (vv, zero, zero)
                }
            };
            // Horizontal, from the previous pixel in scan order.
            let v = if xs == 0 {
                c
            } else {
                let xp = if FORWARD { x - 1 } else { x + 1 };
                let s = ox - *o.get_unchecked(xp) as i32;
                let (lo, mid, hi) = if VBMI && (-2..=2).contains(&s) {
                    let by = |t: i32| {
                        let ix = SHIFT_INDEX.as_ptr().add((t + 3) as usize) as *const __m256i;
                        _mm256_permutex2var_epi8(prev_h, _mm256_loadu_si256(ix), big)
                    };
                    if s == 0 {
                        (by(-1), prev_h, by(1))
                    } else {
                        (by(s - 1), by(s), by(s + 1))
                    }
                } else if (-2..=2).contains(&s) {
                    (
                        shifted(prev_h, s - 1),
                        shifted(prev_h, s),
                        shifted(prev_h, s + 1),
                    )
                } else if s.abs() > K as i32 + 1 {
                    (big, big, big)
                } else {
                    // Rare large shifts: through memory (this one stalls).
                    _mm256_storeu_si256(spill.as_mut_ptr().add(2 * K) as *mut __m256i, prev_h);
                    let at = |t: i32| {
                        _mm256_loadu_si256(
                            spill.as_ptr().offset(2 * K as isize + t as isize) as *const __m256i
                        )
                    };
                    (at(s - 1), at(s), at(s + 1))
                };
                core(c, lo, mid, hi, prev_min, splat(p2h.as_ptr().add(x)))
            };
            prev_min = hmin_all(v);
            prev_h = v;
            // Sum of the four paths (two without `DIAG`), widened to u16.
            let wide = |v: __m256i, h: usize| {
                _mm256_cvtepu8_epi16(if h == 0 {
                    _mm256_castsi256_si128(v)
                } else {
                    _mm256_extracti128_si256::<1>(v)
                })
            };
            if WIDE {
                let z = |v: __m256i| _mm512_cvtepu8_epi16(v);
                let hv = _mm512_add_epi16(z(v), z(vv));
                let sum = if DIAG {
                    _mm512_add_epi16(hv, _mm512_add_epi16(z(va), z(vb)))
                } else {
                    hv
                };
                let at = orow.as_mut_ptr().add(x * K);
                if stream {
                    _mm512_stream_si512(at as *mut _, sum);
                } else {
                    _mm512_storeu_si512(at as *mut _, sum);
                }
                continue;
            }
            for h in 0..2 {
                let hv = _mm256_add_epi16(wide(v, h), wide(vv, h));
                let sum = if DIAG {
                    _mm256_add_epi16(hv, _mm256_add_epi16(wide(va, h), wide(vb, h)))
                } else {
                    hv
                };
                let at = orow.as_mut_ptr().add(x * K + 16 * h) as *mut __m256i;
                if stream {
                    _mm256_stream_si256(at, sum);
                } else {
                    _mm256_storeu_si256(at, sum);
                }
            }
        }
        if stream {
            // Streaming stores are weakly ordered: make them visible before the row is
            // handed on.
            _mm_sfence();
        }
    }
        }
    };
}

row_kernel!(
    /// The row kernel with AVX2 (see [`row_kernel`]).
    #[target_feature(enable = "avx2")]
    row_avx2,
    false,
    false
);
row_kernel!(
    /// [`row_avx2`] with the four paths' sum widened and added in AVX-512 registers (one
    /// widening of 32 lanes per path, not two halves and an extract: the pass 7 % faster).
    #[target_feature(enable = "avx2,avx512f,avx512bw")]
    row_avx512,
    true,
    false
);
row_kernel!(
    /// [`row_avx512`] with the horizontal path's shifted windows made by byte permutes.
    #[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vbmi")]
    row_vbmi,
    true,
    true
);

/// Byte permute indices for `row_vbmi`: entry t + 3 takes byte k + t of the first source
/// for 0 <= k + t < K, else byte 0 of the second (BIG).
const SHIFT_INDEX: [[u8; K]; 7] = {
    let mut t = [[0u8; K]; 7];
    let mut i = 0;
    while i < 7 {
        let mut k = 0;
        while k < K {
            let j = k as i32 + i as i32 - 3;
            t[i][k] = if j >= 0 && j < K as i32 {
                j as u8
            } else {
                K as u8
            };
            k += 1;
        }
        i += 1;
    }
    t
};

/// Per column x of a row: the band shifts of the vertical step and of the diagonal steps
/// from x − 1 and x + 1 (`o(x) − o'(x)`, `o(x) − o'(x − 1)`, `o(x) − o'(x + 1)`, `o'` the
/// previous row's band starts) as bytes 0, 1 and 2, and byte 3 set where the pixel takes
/// the general path in `row_avx2`: a shift beyond [`NEAR`], or (with diagonals) a row end.
/// Branch-free over the row, so that it vectorises.
#[inline(always)]
fn pack_shifts<const DIAG: bool>(o: &[u16], op: &[u16], out: &mut [u32]) {
    let w = o.len();
    assert!(op.len() == w && out.len() == w && w > 0);
    let far = |s: i32| ((s + NEAR) as u32 > 2 * NEAR as u32) as u32;
    let pack = |sv: i32, sa: i32, sb: i32, edge: bool| {
        let slow = far(sv) | (DIAG as u32 & (far(sa) | far(sb) | edge as u32));
        (sv as u8 as u32) | (sa as u8 as u32) << 8 | (sb as u8 as u32) << 16 | slow << 24
    };
    // The first column: its own shifts, and (with diagonals) the general path.
    let o0 = o[0] as i32;
    out[0] = pack(o0 - op[0] as i32, 0, o0 - op[1.min(w - 1)] as i32, true);
    if w > 2 {
        for ((((out, &ox), &left), &above), &right) in out[1..w - 1]
            .iter_mut()
            .zip(&o[1..w - 1])
            .zip(&op[..w - 2])
            .zip(&op[1..w - 1])
            .zip(&op[2..])
        {
            let ox = ox as i32;
            *out = pack(
                ox - above as i32,
                ox - left as i32,
                ox - right as i32,
                false,
            );
        }
    }
    if w > 1 {
        // The last column: its own shifts, and (with diagonals) the general path.
        let ox = o[w - 1] as i32;
        let s = ox - op[w - 1] as i32;
        out[w - 1] = pack(s, ox - op[w - 2] as i32, s, true);
    }
}

/// A path's fresh start: every cost 0, minimum 0, sentinels around. A constant: built per
/// call, its overlapping stores (the sentinels, then the zeros) and the copy's load were a
/// store-forwarding stall every row (1.5 % of a frame).
const FRESH: State = {
    let mut s = [BIG; STATE];
    let mut i = 0;
    while i < STATE {
        if (i >= MID && i < MID + K) || i >= MIN4 {
            s[i] = 0;
        }
        i += 1;
    }
    State(s)
};

/// The edge-aware P2 of every path step of an image (P2 lowered across intensity edges,
/// `Penalties::p2_between`), made once per image for both passes: a step between two pixels
/// has the same P2 either way. Rows of `w + 2`, column x's value at x + 1; the two ends are
/// read only by steps whose previous state is a fresh start, where P2 cannot matter.
#[derive(Debug, Clone, Default)]
pub struct P2Maps {
    w: usize,
    h: usize,
    /// Between (y − 1, x) and (y, x).
    v: Vec<u8>,
    /// Between (y − 1, x − 1) and (y, x) (at x = 0: (y − 1, 0)).
    d1: Vec<u8>,
    /// Between (y − 1, x + 1) and (y, x) (at x = w − 1: (y − 1, w − 1)).
    d2: Vec<u8>,
    /// Between (y, x − 1) and (y, x).
    hz: Vec<u8>,
}

impl P2Maps {
    /// The maps of `input`'s image and penalties.
    pub fn of(input: &PassInput) -> Self {
        let mut m = Self::default();
        m.compute(input);
        m
    }

    /// Fills the maps for `input`, keeping the memory.
    pub fn compute(&mut self, input: &PassInput) {
        let Dims { w, h, .. } = input.dims;
        let (g, pen) = (input.guide, input.pen);
        assert_eq!(g.len(), w * h, "the guide is the image");
        let lut: [u8; 256] = std::array::from_fn(|d| pen.p2_between(0, d as u8));
        let row = w + 2;
        for m in [&mut self.v, &mut self.d1, &mut self.d2, &mut self.hz] {
            m.resize(row * h, 0);
        }
        (self.w, self.h) = (w, h);
        let p2 = |a: u8, b: u8| lut[a.abs_diff(b) as usize];
        self.v
            .par_chunks_mut(row)
            .zip(self.d1.par_chunks_mut(row))
            .zip(self.d2.par_chunks_mut(row).zip(self.hz.par_chunks_mut(row)))
            .enumerate()
            .for_each(|(y, ((v, d1), (d2, hz)))| {
                let gr = &g[y * w..(y + 1) * w];
                for m in [&mut *v, &mut *d1, &mut *d2, &mut *hz] {
                    (m[0], m[row - 1]) = (lut[0], lut[0]);
                }
                hz[1] = p2(gr[0], gr[0]);
                p2_row(&gr[1..], &gr[..w - 1], pen, &mut hz[2..w + 1]);
                if y == 0 {
                    // No row above: never read (a pass's first row has no steps).
                    for m in [v, d1, d2] {
                        m.fill(lut[0]);
                    }
                    return;
                }
                let gu = &g[(y - 1) * w..y * w];
                p2_row(gr, gu, pen, &mut v[1..w + 1]);
                d1[1] = p2(gr[0], gu[0]);
                p2_row(&gr[1..], &gu[..w - 1], pen, &mut d1[2..w + 1]);
                p2_row(&gr[..w - 1], &gu[1..], pen, &mut d2[1..w]);
                d2[w] = p2(gr[w - 1], gu[w - 1]);
            });
    }

    /// P2 for the vertical, the two diagonal (`a` from column x − 1, `b` from x + 1 of the
    /// previous row) and the horizontal step into row `y` of a pass, each indexed by column.
    fn rows(&self, y: usize, forward: bool) -> [&[u8]; 4] {
        let (w, row) = (self.w, self.w + 2);
        // Row `y` of a map from column `from` − 1 on.
        let at = |y: usize, from: usize| y * row + from..y * row + from + w;
        if forward {
            [
                &self.v[at(y, 1)],
                &self.d1[at(y, 1)],
                &self.d2[at(y, 1)],
                &self.hz[at(y, 1)],
            ]
        } else {
            // From row y + 1: the vertical edge below, `a` from (y + 1, x − 1) — d2 of that
            // pixel — and `b` from (y + 1, x + 1) — its d1; the horizontal from x + 1.
            let yb = (y + 1).min(self.h - 1);
            [
                &self.v[at(yb, 1)],
                &self.d2[at(yb, 0)],
                &self.d1[at(yb, 2)],
                &self.hz[at(y, 2)],
            ]
        }
    }
}

/// `out[i]` = P2 between `a[i]` and `b[i]` (`Penalties::p2_between`), in f32 lanes so that
/// it vectorises. Exact: P2·γ and γ + |ΔI| are integers below 2^24 and their quotient q is at
/// most P2 <= 190, so the rounded quotient is off by under 190 · 2^−24 ≈ 1.1e−5, while a q
/// that is not an integer lies at least 1 / (γ + |ΔI|) >= 1.5e−5 from the integers: the
/// truncation of the rounded quotient is the integer division's result.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn p2_row(a: &[u8], b: &[u8], pen: Penalties, out: &mut [u8]) {
    if pen.p2_gamma == 0 {
        out.fill(pen.p2 as u8);
        return;
    }
    let num = (pen.p2 as u32 * pen.p2_gamma as u32) as f32;
    let g = pen.p2_gamma as f32;
    for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
        let q = num / (g + a.abs_diff(b) as f32);
        // SAFETY: 0 < q <= P2 <= 190, in range of i32 (and `as` would stop vectorising).
        let q = unsafe { q.to_int_unchecked::<i32>() };
        *o = q.max(pen.p1 as i32) as u8;
    }
}

/// Inputs shared by every row of a pass.
#[derive(Clone, Copy)]
pub struct PassInput<'a> {
    /// Band costs `[y][x][K]`.
    pub cost: &'a [u8],
    /// Band starts `[y][x]`.
    pub off: &'a [u16],
    /// The left image (edge-aware P2).
    pub guide: &'a [u8],
    pub dims: Dims,
    pub pen: Penalties,
    /// All eight paths (Hirschmüller 2008); false: the horizontal and vertical four only
    /// (`SgmConfig::fine_paths`).
    pub diagonals: bool,
}

/// The running state of one pass (4 paths, or 2 without diagonals), advanced one row at a
/// time in scan order so that a caller can decide per row where its sums go (see
/// [`aggregate_wta`]).
#[derive(Clone)]
pub struct PassState {
    forward: bool,
    kernel: Kernel,
    next: usize,
    lut: [u8; 256],
    /// The previous row's and this row's vertical and diagonal states.
    prev: Vec<Paths>,
    cur: Vec<Paths>,
    /// The horizontal path's states (portable kernels only: AVX2 keeps them in registers).
    hz: Vec<State>,
    /// The AVX2 row's packed band shifts (`pack_shifts`).
    shifts: Vec<u32>,
}

impl std::fmt::Debug for PassState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PassState")
            .field("forward", &self.forward)
            .field("width", &self.prev.len())
            .field("next", &self.next)
            .finish_non_exhaustive()
    }
}

impl PassState {
    /// A pass over `w` columns, top to bottom and left to right when `forward`, else the
    /// mirror image.
    pub fn new(w: usize, pen: Penalties, forward: bool) -> Self {
        Self::with_kernels(w, pen, forward, Kernel::detect())
    }

    fn with_kernels(w: usize, pen: Penalties, forward: bool, kernel: Kernel) -> Self {
        let empty = FRESH;
        let paths = Paths {
            v: empty,
            a: empty,
            b: empty,
        };
        Self {
            forward,
            kernel,
            next: 0,
            lut: std::array::from_fn(|d| pen.p2_between(0, d as u8)),
            prev: vec![paths; w],
            cur: vec![paths; w],
            hz: vec![empty; w],
            shifts: vec![0; w],
        }
    }

    /// Makes the state ready for a new pass, keeping its memory when the width is the same
    /// (the sentinel padding is never written after creation).
    pub fn reset(&mut self, w: usize, pen: Penalties, forward: bool) {
        if self.prev.len() != w {
            *self = Self::with_kernels(w, pen, forward, self.kernel);
            return;
        }
        self.forward = forward;
        self.next = 0;
        self.lut = std::array::from_fn(|d| pen.p2_between(0, d as u8));
    }

    /// The image row the next call of [`PassState::row`] computes.
    pub fn next_row(&self, h: usize) -> usize {
        if self.forward {
            self.next
        } else {
            h - 1 - self.next
        }
    }

    /// Computes the next row in scan order and writes the sum of its four paths (two without
    /// diagonals) to `out` (`[x][K]`, u16); `p2` holds the maps of `input` ([`P2Maps::of`]).
    pub fn row(&mut self, input: &PassInput, p2: &P2Maps, out: &mut [u16]) {
        pass_row(self, input, p2, out, false, None)
    }

    /// [`PassState::row`], fetching `next` (`[x][K]` sums, at least a row's, that the caller
    /// reads right after) into L2 along the way, a cache line a pixel: the pass row is
    /// compute-bound and has load slots to spare, while the WTA that reads the other pass's
    /// sums from memory after it waited on them. In [`aggregate_wta`]'s second phase: the
    /// aggregation 6 % faster on one thread and on two (medians of 12 rounds by turns, a
    /// quiet hour), 7-11 % in a busy one (same bits).
    fn row_before(&mut self, input: &PassInput, p2: &P2Maps, out: &mut [u16], next: &[u16]) {
        assert!(next.len() >= input.dims.w * K);
        pass_row(self, input, p2, out, false, Some(next))
    }

    /// [`PassState::row`] for sums that are read much later (the other half's, in
    /// [`aggregate_wta`]): the SIMD kernels write them with streaming stores where `out` is
    /// aligned to 64 bytes, which keep them from displacing what the cache holds and save
    /// reading their lines in first (about 8 % of a 640x368 match on two threads, measured).
    fn row_for_later(&mut self, input: &PassInput, p2: &P2Maps, out: &mut [u16]) {
        pass_row(self, input, p2, out, true, None)
    }
}

#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn pass_row(
    st: &mut PassState,
    input: &PassInput,
    p2: &P2Maps,
    out: &mut [u16],
    stream: bool,
    next: Option<&[u16]>,
) {
    pass_row_body(st, input, p2, out, stream, next)
}

#[inline(always)]
fn pass_row_body(
    st: &mut PassState,
    input: &PassInput,
    maps: &P2Maps,
    out: &mut [u16],
    stream: bool,
    next: Option<&[u16]>,
) {
    let PassInput {
        cost,
        off,
        guide,
        dims,
        pen,
        diagonals,
    } = *input;
    let Dims { w, h, .. } = dims;
    let (forward, kernel, ys) = (st.forward, st.kernel, st.next);
    let avx2 = kernel != Kernel::Portable;
    st.next += 1;
    let p1 = pen.p1 as u8;
    let lut = st.lut;
    let p2_of = |a: u8, b: u8| lut[a.abs_diff(b) as usize];
    let empty = FRESH;
    let (prev, cur, hz) = (&mut st.prev, &mut st.cur, &mut st.hz);
    let y = if forward { ys } else { h - 1 - ys };
    let yp = match (ys, forward) {
        (0, _) => y,
        (_, true) => y - 1,
        (_, false) => y + 1,
    };
    let (crow, _) = cost[y * w * K..(y + 1) * w * K].as_chunks::<K>();
    let (g, gp) = (&guide[y * w..(y + 1) * w], &guide[yp * w..(yp + 1) * w]);
    let (o, op) = (&off[y * w..(y + 1) * w], &off[yp * w..(yp + 1) * w]);
    let orow = &mut out[..w * K];
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        type Row = unsafe fn(
            &[[u8; K]],
            (&[u16], &[u16]),
            [&[u8]; 4],
            u8,
            &[Paths],
            &mut [Paths],
            &mut [u32],
            &mut [u16],
            bool,
            *const u16,
        );
        macro_rules! pick {
            ($f:ident) => {
                match (forward, diagonals, ys == 0) {
                    (true, true, false) => $f::<true, true, false> as Row,
                    (true, true, true) => $f::<true, true, true>,
                    (true, false, false) => $f::<true, false, false>,
                    (true, false, true) => $f::<true, false, true>,
                    (false, true, false) => $f::<false, true, false>,
                    (false, true, true) => $f::<false, true, true>,
                    (false, false, false) => $f::<false, false, false>,
                    (false, false, true) => $f::<false, false, true>,
                }
            };
        }
        let row = match kernel {
            Kernel::Vbmi => pick!(row_vbmi),
            Kernel::Avx512 => pick!(row_avx512),
            _ => pick!(row_avx2),
        };
        // SAFETY: only with the features of the kernel, which the CPU reports.
        let shifts = &mut st.shifts[..w];
        unsafe {
            row(
                crow,
                (o, op),
                maps.rows(y, forward),
                p1,
                prev,
                cur,
                shifts,
                orow,
                stream,
                next.map_or(std::ptr::null(), |n| n.as_ptr()),
            )
        };
    }
    // (The portable rows prefetch nothing.)
    let _ = next;
    if !avx2 {
        if ys == 0 {
            // Every path starts here: L = C.
            for x in 0..w {
                let m = crow[x].iter().copied().fold(u8::MAX, u8::min);
                let p = &mut cur[x];
                for st in [&mut p.v, &mut p.a, &mut p.b] {
                    // (The diagonal states are written without `diagonals` too: unused.)
                    st[MID..MID + K].copy_from_slice(&crow[x]);
                    st[MIN4..].fill(m);
                }
            }
        } else {
            for x in 0..w {
                let c = &crow[x];
                let ox = o[x] as i32;
                let q = &prev[x].v;
                let shift = ox - op[x] as i32;
                let m = step(c, q, shift, q[MIN4], p1, p2_of(g[x], gp[x]), &mut cur[x].v);
                cur[x].v[MIN4..].fill(m);
                if !diagonals {
                    continue;
                }
                let (q, shift) = if x == 0 {
                    (&empty, 0)
                } else {
                    (&prev[x - 1].a, ox - op[x - 1] as i32)
                };
                let p2 = p2_of(g[x], gp[x.saturating_sub(1)]);
                let m = step(c, q, shift, q[MIN4], p1, p2, &mut cur[x].a);
                cur[x].a[MIN4..].fill(m);
                let (q, shift) = if x + 1 == w {
                    (&empty, 0)
                } else {
                    (&prev[x + 1].b, ox - op[x + 1] as i32)
                };
                let p2 = p2_of(g[x], gp[(x + 1).min(w - 1)]);
                let m = step(c, q, shift, q[MIN4], p1, p2, &mut cur[x].b);
                cur[x].b[MIN4..].fill(m);
            }
        }
        // Horizontal, in scan order, with the four paths summed as each pixel completes.
        let mut prev_min = 0u8;
        for xs in 0..w {
            let x = if forward { xs } else { w - 1 - xs };
            let xp = match (xs, forward) {
                (0, _) => x,
                (_, true) => x - 1,
                (_, false) => x + 1,
            };
            let (before, pm, s) = if xs == 0 {
                (empty, 0, 0)
            } else {
                (hz[xp], prev_min, o[x] as i32 - o[xp] as i32)
            };
            prev_min = step(&crow[x], &before, s, pm, p1, p2_of(g[x], g[xp]), &mut hz[x]);
            let o = &mut orow[x * K..(x + 1) * K];
            let p = &cur[x];
            if diagonals {
                sum4(&hz[x], &p.v, &p.a, &p.b, o);
            } else {
                sum2(&hz[x], &p.v, o);
            }
        }
    }
    std::mem::swap(prev, cur);
}

/// One whole pass, its path sums in `out` (`[y][x][K]`).
pub fn pass(input: &PassInput, forward: bool, out: &mut [u16]) {
    let Dims { w, h, .. } = input.dims;
    let mut st = PassState::new(w, input.pen, forward);
    let p2 = P2Maps::of(input);
    for _ in 0..h {
        let y = st.next_row(h);
        st.row(input, &p2, &mut out[y * w * K..(y + 1) * w * K]);
    }
}

/// Both passes and winner-take-all in one go, in two phases of two independent halves. The
/// forward pass stores its sums for the top half of the image and the backward pass for the
/// bottom half (phase 1); each then continues into the other half, where the other pass has
/// already been, and finishes every row there on the spot (phase 2; its own sums are still in
/// cache). Against two full sum volumes and a separate WTA this halves the memory traffic and
/// needs one volume (`vol`) instead of two. Each phase is one `rayon::join`, so the two
/// halves run at once when a thread is free and one after the other when the pool is busy
/// (matching many pairs in parallel), with no waiting either way.
pub fn aggregate_wta(
    input: &PassInput,
    uniqueness: f32,
    vol: &mut Vec<u16>,
    out: &mut crate::post::Wta,
) {
    aggregate_wta_with(input, uniqueness, vol, out, &mut PassMemory::default());
}

/// What [`aggregate_wta_with`] keeps between calls: the two pass states (their rows are about
/// 0.3 MB each at 640 columns) and the P2 maps.
#[derive(Debug, Clone, Default)]
pub struct PassMemory {
    states: Option<Box<[PassState; 2]>>,
    p2: P2Maps,
}

/// [`aggregate_wta`] with its working memory kept in `mem` between calls.
pub fn aggregate_wta_with(
    input: &PassInput,
    uniqueness: f32,
    vol: &mut Vec<u16>,
    out: &mut crate::post::Wta,
    mem: &mut PassMemory,
) {
    let Dims { w, h, .. } = input.dims;
    let row = w * K;
    // The sums' rows start at 64-byte boundaries (each is w cache lines), for the streaming
    // stores: the volume starts at the first boundary of a buffer 32 values longer.
    crate::mem::resize(vol, h * row + 32, 0);
    let skip = vol.as_ptr().align_offset(64).min(32);
    let vol = &mut vol[skip..skip + h * row];
    mem.p2.compute(input);
    let p2 = &mem.p2;
    let st = mem.states.get_or_insert_with(|| {
        Box::new([
            PassState::new(w, input.pen, true),
            PassState::new(w, input.pen, false),
        ])
    });
    st[0].reset(w, input.pen, true);
    st[1].reset(w, input.pen, false);
    let [st_f, st_b] = &mut **st;
    for v in [&mut out.left, &mut out.right, &mut out.margin] {
        v.resize(w * h, NONE);
    }
    let mid = h / 2;
    let (v_top, v_bottom) = vol.split_at_mut(mid * row);
    let (l_top, l_bottom) = out.left.split_at_mut(mid * w);
    let (r_top, r_bottom) = out.right.split_at_mut(mid * w);
    let (m_top, m_bottom) = out.margin.split_at_mut(mid * w);
    // Phase 1: rows 0 .. mid forward, h − 1 down to mid backward, sums stored.
    rayon::join(
        || store_rows(st_f, input, p2, v_top, 0, mid),
        || store_rows(st_b, input, p2, v_bottom, mid, h - mid),
    );
    // Phase 2: each pass through the other half, adding the other's sums.
    let finish = |st: &mut PassState, other: &[u16], base: usize, n, outs| {
        finish_rows(st, input, p2, uniqueness, (other, base), n, outs)
    };
    rayon::join(
        || finish(st_f, v_bottom, mid, h - mid, (l_bottom, r_bottom, m_bottom)),
        || finish(st_b, v_top, 0, mid, (l_top, r_top, m_top)),
    );
}

/// The next `n` rows of `st`'s pass, their sums into `vol`, which holds rows `base ..`.
fn store_rows(
    st: &mut PassState,
    input: &PassInput,
    p2: &P2Maps,
    vol: &mut [u16],
    base: usize,
    n: usize,
) {
    let Dims { w, h, .. } = input.dims;
    let row = w * K;
    for _ in 0..n {
        let y = st.next_row(h) - base;
        st.row_for_later(input, p2, &mut vol[y * row..(y + 1) * row]);
    }
}

/// The next `n` rows of `st`'s pass, each added to the other pass's sums for it (`other`,
/// rows from `base`) and decided on the spot; the outputs `(left, right, margin)` hold the
/// rows from `base` as well.
fn finish_rows(
    st: &mut PassState,
    input: &PassInput,
    p2: &P2Maps,
    uniqueness: f32,
    (other, base): (&[u16], usize),
    n: usize,
    (lo, ro, mo): (&mut [f32], &mut [f32], &mut [f32]),
) {
    let Dims { w, h, d: d_count } = input.dims;
    let row = w * K;
    let mut local = vec![0u16; row];
    for _ in 0..n {
        let y = st.next_row(h);
        let (r, o) = ((y - base) * w..(y - base + 1) * w, (y - base) * row);
        st.row_before(input, p2, &mut local, &other[o..o + row]);
        wta_row(
            &local,
            &other[o..o + row],
            &input.off[y * w..(y + 1) * w],
            d_count,
            uniqueness,
            &mut lo[r.clone()],
            &mut ro[r.clone()],
            &mut mo[r],
        );
    }
}

/// Winner-take-all over the band sums, as [`crate::post::winner_take_all_into`]: sub-pixel
/// disparity of the left view (NaN where not unique, or where the minimum sits on an inner
/// edge of the band — the true one may lie outside), the right view's integer disparity from
/// the same costs, and the uniqueness margin.
pub fn winner_take_all_into(
    f: &[u16],
    b: &[u16],
    off: &[u16],
    dims: Dims,
    uniqueness: f32,
    out: &mut crate::post::Wta,
) {
    let Dims { w, h, d: d_count } = dims;
    for v in [&mut out.left, &mut out.right, &mut out.margin] {
        v.resize(w * h, NONE);
    }
    out.left
        .par_chunks_mut(w)
        .zip(out.right.par_chunks_mut(w))
        .zip(out.margin.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((lrow, rrow), mrow))| {
            let r = y * w * K..(y + 1) * w * K;
            wta_row(
                &f[r.clone()],
                &b[r],
                &off[y * w..(y + 1) * w],
                d_count,
                uniqueness,
                lrow,
                rrow,
                mrow,
            );
        });
}

/// Best sum, its band index and the best sum away from it (|k − best| > 1) over the first
/// `valid` band indices; `s` receives the sums.
#[inline(always)]
fn wta_pixel(f: &[u16], b: &[u16], valid: usize, s: &mut [u16; K]) -> (u16, usize, u16) {
    for k in 0..K {
        s[k] = if k < valid { f[k] + b[k] } else { u16::MAX };
    }
    let best = s.iter().copied().fold(u16::MAX, u16::min);
    let bk = s.iter().position(|&v| v == best).unwrap_or(0);
    let second = s
        .iter()
        .enumerate()
        .filter(|&(k, _)| k + 1 < bk || k > bk + 1)
        .map(|(_, &v)| v)
        .fold(u16::MAX, u16::min);
    (best, bk, second)
}

/// Per band index b: all ones at b − 1, b and b + 1 (the best and its neighbours), else 0.
#[cfg(target_arch = "x86_64")]
static WTA_NEAR: [[u16; K]; K] = {
    let mut t = [[0u16; K]; K];
    let mut b = 0;
    while b < K {
        let mut k = b.saturating_sub(1);
        while k <= b + 1 && k < K {
            t[b][k] = u16::MAX;
            k += 1;
        }
        b += 1;
    }
    t
};

/// [`wta_pixel`] with AVX2 (the band is two registers of u16).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn wta_pixel_avx2(
    f: &[u16],
    b: &[u16],
    valid: usize,
    s: &mut [u16; K],
) -> (u16, usize, u16) {
    use std::arch::x86_64::*;
    const { assert!(K == 32) };
    assert!(f.len() >= K && b.len() >= K);
    // SAFETY: loads of 16 u16 at 0 and 16 of `f` and `b` (>= 32 values each) and stores into
    // `s` (32 values); AVX2 is enabled here and checked by the caller.
    unsafe {
        let lane = _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let ones = _mm256_set1_epi16(-1);
        let limit = _mm256_set1_epi16(valid as i16);
        let sum = |h: usize| {
            let v = _mm256_add_epi16(
                _mm256_loadu_si256(f.as_ptr().add(16 * h) as *const __m256i),
                _mm256_loadu_si256(b.as_ptr().add(16 * h) as *const __m256i),
            );
            let k = _mm256_add_epi16(lane, _mm256_set1_epi16(16 * h as i16));
            // Lanes at k >= valid look outside the image: no candidate.
            _mm256_blendv_epi8(
                v,
                ones,
                _mm256_cmpgt_epi16(_mm256_add_epi16(k, _mm256_set1_epi16(1)), limit),
            )
        };
        let (s0, s1) = (sum(0), sum(1));
        _mm256_storeu_si256(s.as_mut_ptr() as *mut __m256i, s0);
        _mm256_storeu_si256(s.as_mut_ptr().add(16) as *mut __m256i, s1);
        let hmin = |v: __m256i| -> u16 {
            let m = _mm_min_epu16(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
            _mm_extract_epi16(_mm_minpos_epu16(m), 0) as u16
        };
        // The best sum and its first band index at once, from keys `(sum << 5) | k`: a sum of
        // eight paths is below 2^11, so the keys order by sum, then by index, and the
        // out-of-image lanes (all ones, shifted) stay above every real key.
        const { assert!(8 * (crate::census::MAX_COST as usize + crate::sgm::MAX_P2 as usize) < 1 << 11) };
        let key = |v: __m256i, h: usize| {
            let k = _mm256_add_epi16(lane, _mm256_set1_epi16(16 * h as i16));
            _mm256_or_si256(_mm256_slli_epi16::<5>(v), k)
        };
        let kmin = hmin(_mm256_min_epu16(key(s0, 0), key(s1, 1)));
        let (best, bk) = (kmin >> 5, (kmin & 31) as usize);
        // The best away from it: its index and both neighbours masked out (all ones).
        let mask = WTA_NEAR[bk].as_ptr();
        let second = hmin(_mm256_min_epu16(
            _mm256_or_si256(s0, _mm256_loadu_si256(mask as *const __m256i)),
            _mm256_or_si256(s1, _mm256_loadu_si256(mask.add(16) as *const __m256i)),
        ));
        (best, bk, second)
    }
}

/// Right view: window slot `j` is column `x − o − (K − 1 − j)`, i.e. band index `K − 1 − j`.
#[inline(always)]
fn right_window(s: &[u16; K], o: usize, best_r: &mut [u16], d_r: &mut [u16]) {
    for j in 0..K {
        let v = s[K - 1 - j];
        if v < best_r[j] {
            best_r[j] = v;
            d_r[j] = (o + K - 1 - j) as u16;
        }
    }
}

/// The right view's best costs and disparities for the 32 columns a pixel's band reaches,
/// kept in registers while the row is scanned: consecutive pixels reach windows one column
/// apart, and updating them in memory would reload each store one element off (a stall per
/// pixel). Columns that leave the window are final and go to memory; a jump in the band start
/// writes the window back and reloads it at the new place.
#[cfg(target_arch = "x86_64")]
struct RightWindow {
    c: [std::arch::x86_64::__m256i; 2],
    d: [std::arch::x86_64::__m256i; 2],
    at: usize,
    open: bool,
}

#[cfg(target_arch = "x86_64")]
impl RightWindow {
    fn new() -> Self {
        // SAFETY: all-zero bits are a valid __m256i (a plain 32-byte vector).
        let z: std::arch::x86_64::__m256i = unsafe { std::mem::zeroed() };
        Self {
            c: [z; 2],
            d: [z; 2],
            at: 0,
            open: false,
        }
    }

    /// Moves the window to start at column `at`.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn place(&mut self, at: usize, best_r: &mut [u16], d_r: &mut [u16]) {
        use std::arch::x86_64::*;
        if self.open && at == self.at {
            return;
        }
        if self.open && at == self.at + 1 {
            // Column `self.at` is final; everything moves down one slot.
            best_r[self.at] = _mm256_extract_epi16::<0>(self.c[0]) as u16;
            d_r[self.at] = _mm256_extract_epi16::<0>(self.d[0]) as u16;
            // The column entering at the top may hold a value from an earlier window.
            let down = |v: [__m256i; 2], top: u16| {
                let t0 = _mm256_permute2x128_si256::<0x21>(v[0], v[1]);
                let t1 = _mm256_permute2x128_si256::<0x21>(v[1], v[1]);
                let hi = _mm256_alignr_epi8::<2>(t1, v[1]);
                [
                    _mm256_alignr_epi8::<2>(t0, v[0]),
                    _mm256_insert_epi16::<15>(hi, top as i16),
                ]
            };
            let top = at + K - 1;
            (self.c, self.d) = (down(self.c, best_r[top]), down(self.d, d_r[top]));
            self.at = at;
            return;
        }
        self.reload(at, best_r, d_r);
    }

    /// The rare move: write the window back and load it at `at` (kept out of line so that
    /// [`RightWindow::place`] stays small enough to inline).
    #[target_feature(enable = "avx2")]
    #[inline(never)]
    fn reload(&mut self, at: usize, best_r: &mut [u16], d_r: &mut [u16]) {
        use std::arch::x86_64::*;
        self.flush(best_r, d_r);
        assert!(at + K <= best_r.len() && at + K <= d_r.len());
        // SAFETY: 2 x 16 u16 at `at` .. `at` + 32, inside both slices (checked).
        unsafe {
            let (bp, dp) = (best_r.as_ptr().add(at), d_r.as_ptr().add(at));
            self.c = [
                _mm256_loadu_si256(bp as *const __m256i),
                _mm256_loadu_si256(bp.add(16) as *const __m256i),
            ];
            self.d = [
                _mm256_loadu_si256(dp as *const __m256i),
                _mm256_loadu_si256(dp.add(16) as *const __m256i),
            ];
        }
        self.at = at;
        self.open = true;
    }

    /// Writes the window back to memory.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn flush(&mut self, best_r: &mut [u16], d_r: &mut [u16]) {
        use std::arch::x86_64::*;
        if !self.open {
            return;
        }
        let at = self.at;
        assert!(at + K <= best_r.len() && at + K <= d_r.len());
        // SAFETY: 2 x 16 u16 at `at` .. `at` + 32, inside both slices (checked).
        unsafe {
            let (bp, dp) = (best_r.as_mut_ptr().add(at), d_r.as_mut_ptr().add(at));
            _mm256_storeu_si256(bp as *mut __m256i, self.c[0]);
            _mm256_storeu_si256(bp.add(16) as *mut __m256i, self.c[1]);
            _mm256_storeu_si256(dp as *mut __m256i, self.d[0]);
            _mm256_storeu_si256(dp.add(16) as *mut __m256i, self.d[1]);
        }
        self.open = false;
    }

    /// [`right_window`] on the window: slot `j` takes band index `K − 1 − j`.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn update(&mut self, s: &[u16; K], o: usize) {
        use std::arch::x86_64::*;
        let lane = _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        for c in 0..2 {
            // SAFETY: 16 u16 at 0 or 16 of the 32 in `s`.
            let v = unsafe { _mm256_loadu_si256(s.as_ptr().add(16 * (1 - c)) as *const __m256i) };
            let q = _mm256_permute4x64_epi64::<0x1B>(v);
            let rev = _mm256_shufflehi_epi16::<0x1B>(_mm256_shufflelo_epi16::<0x1B>(q));
            let nb = _mm256_min_epu16(rev, self.c[c]);
            // Ties keep the old value, as the portable loop.
            let keep = _mm256_cmpeq_epi16(nb, self.c[c]);
            let dvec = _mm256_sub_epi16(_mm256_set1_epi16((o + K - 1 - 16 * c) as i16), lane);
            self.c[c] = nb;
            self.d[c] = _mm256_blendv_epi8(dvec, self.d[c], keep);
        }
    }
}

/// Band index per u16 lane (0 .. K), for the AVX-512 WTA.
#[cfg(target_arch = "x86_64")]
static LANES: [u16; K] = {
    let mut t = [0u16; K];
    let mut k = 0;
    while k < K {
        t[k] = k as u16;
        k += 1;
    }
    t
};

/// Lane permutations of the AVX-512 WTA: `REVERSED[j] = K − 1 − j`, and `DOWN[j] = j + 1`
/// (lane K takes the first lane of the second operand).
#[cfg(target_arch = "x86_64")]
static REVERSED: [u16; K] = {
    let mut t = [0u16; K];
    let mut k = 0;
    while k < K {
        t[k] = (K - 1 - k) as u16;
        k += 1;
    }
    t
};
#[cfg(target_arch = "x86_64")]
static DOWN: [u16; K] = {
    let mut t = [0u16; K];
    let mut k = 0;
    while k < K {
        t[k] = (k + 1) as u16;
        k += 1;
    }
    t
};

/// Per pixel of a block of 16, the minimum of its 32 u16 lanes, in 16 u32 lanes (pixel i in
/// lane i): a reduction of all sixteen at once, halving every vector's lanes at each level
/// and packing two pixels' halves into one vector, so that the 16 minima take 50
/// instructions, not 16 chains of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
#[inline]
fn min16_of_32(v: &[std::arch::x86_64::__m512i; 16]) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    // The levels leave pixel j's minimum in dword 4 (j % 4) + j / 4; reading the input in
    // that (self-inverse) order puts pixel i in dword i.
    let at = |j: usize| v[4 * (j % 4) + j / 4];
    // 256-bit halves of pixel pairs (each half: one pixel, 16 lanes).
    let c: [__m512i; 8] = std::array::from_fn(|j| {
        let (a, b) = (at(2 * j), at(2 * j + 1));
        _mm512_min_epu16(
            _mm512_shuffle_i64x2::<0x44>(a, b),
            _mm512_shuffle_i64x2::<0xEE>(a, b),
        )
    });
    // 128-bit lanes, one pixel each (8 lanes).
    let d: [__m512i; 4] = std::array::from_fn(|j| {
        let (a, b) = (c[2 * j], c[2 * j + 1]);
        _mm512_min_epu16(
            _mm512_shuffle_i64x2::<0x88>(a, b),
            _mm512_shuffle_i64x2::<0xDD>(a, b),
        )
    });
    // Quadwords, one pixel each (4 lanes).
    let e: [__m512i; 2] = std::array::from_fn(|j| {
        let (a, b) = (d[2 * j], d[2 * j + 1]);
        _mm512_min_epu16(_mm512_unpacklo_epi64(a, b), _mm512_unpackhi_epi64(a, b))
    });
    // Dwords, one pixel each (2 lanes).
    let (a, b) = (_mm512_castsi512_ps(e[0]), _mm512_castsi512_ps(e[1]));
    let f = _mm512_min_epu16(
        _mm512_castps_si512(_mm512_shuffle_ps::<0x88>(a, b)),
        _mm512_castps_si512(_mm512_shuffle_ps::<0xDD>(a, b)),
    );
    _mm512_and_si512(
        _mm512_min_epu16(f, _mm512_srli_epi32::<16>(f)),
        _mm512_set1_epi32(0xFFFF),
    )
}

/// [`wta_row_with`] with AVX-512, 16 pixels at a time: each pixel's 32 sums are one
/// register (out-of-image lanes masked to all ones), the best keys and the best away from
/// the best's neighbours of all 16 come from [`min16_of_32`] with the block's 16 keys held in
/// registers (the per-pixel part is written out 16 times by a macro: as a loop it kept them
/// in memory, and the kernel was 1.3x slower), and the margin, the edge tests
/// and the sub-pixel fit run in 16 f32 lanes — the same operations in the same order as the
/// portable code, so the same bits. The right view's window ([`RightWindow512`]) is updated
/// pixel by pixel, in order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
#[allow(clippy::too_many_arguments)]
unsafe fn wta_row_avx512(
    f: &[u16],
    b: &[u16],
    off: &[u16],
    d_count: usize,
    uniqueness: f32,
    lrow: &mut [f32],
    rrow: &mut [f32],
    mrow: &mut [f32],
) {
    use std::arch::x86_64::*;
    const { assert!(K == 32) };
    const N: usize = 16;
    // Pixels ahead of the one in hand that the other pass's sums are fetched for.
    const PREFETCH: usize = 16;
    let w = lrow.len();
    assert!(f.len() >= w * K && b.len() >= w * K && off.len() >= w);
    assert!(rrow.len() == w && mrow.len() == w && d_count < 1 << 15);
    // The right view's rows, kept per thread (a fresh pair a row was ~1 % of a frame in
    // malloc and free).
    thread_local! {
        static RIGHT: std::cell::RefCell<(Vec<u16>, Vec<u16>)> =
            const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
    }
    let (mut best_r, mut d_r) = RIGHT.with_borrow_mut(std::mem::take);
    for v in [&mut best_r, &mut d_r] {
        v.clear();
        // Columns −K .. w at 0 .., and K more that only the window's whole-register loads
        // of an entering column reach (see `RightWindow512::place`).
        v.resize(w + 2 * K, u16::MAX);
    }
    let mut win = RightWindow512::new();
    // SAFETY (whole block): loads of 32 u16 at x · K of `f` and `b` for x < w (asserted
    // lengths) and of the 32-lane tables; stores of at most 16 lanes
    // at x0 of the rows (masked to the n pixels left); AVX-512 F/BW/VL is enabled here and
    // checked by the caller.
    unsafe {
        let ones = _mm512_set1_epi16(-1);
        let lane = _mm512_loadu_si512(LANES.as_ptr() as *const _);
        let lane1 = _mm512_add_epi16(lane, _mm512_set1_epi16(1));
        let lane32 = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let mut x0 = 0;
        while x0 < w {
            let n = (w - x0).min(N);
            let todo: __mmask16 = (u32::MAX >> (32 - n)) as __mmask16;
            let mut live: __mmask16 = 0;
            // One pixel of the block: its keys `(sum << 5) | k` (as in `wta_pixel_avx2`; all
            // ones at k >= valid, where the band looks outside the image, and for a pixel past
            // the row's end or with no band inside the image), kept in a register: the block's
            // 16 stay in registers up to both reductions, with no round trip through memory.
            // The pixels go in order, as the right view's window needs.
            // A block of 16 pixels whose bands all lie inside the image (x + 1 − o >= K for
            // each: every block but the first few of a row) skips the edge cases: no lane
            // masks, no counts of valid lanes, no tests for the row's end (the aggregation
            // 3-6 % faster by turns; the WTA rows microbenchmark 2-30 %, by how busy the host).
            // (With the condition mutated to admit edge blocks, the WTA rows test fails.)
            let full = n == N && x0 + 1 >= K && {
                let o = _mm256_loadu_si256(off.as_ptr().add(x0) as *const __m256i);
                let lanes16 = _mm256_loadu_si256(LANES.as_ptr() as *const __m256i);
                // o − i <= x0 + 1 − K for every lane i (o < 2^15, so signed compares hold; a
                // bound clamped to i16 only makes the test stricter).
                let lhs = _mm256_sub_epi16(o, lanes16);
                let rhs = _mm256_set1_epi16((x0 + 1 - K).min(i16::MAX as usize) as i16);
                _mm256_cmpgt_epi16_mask(lhs, rhs) == 0
            };
            macro_rules! pixel {
                ($i:expr, true) => {{
                    let x = x0 + $i;
                    let o = *off.get_unchecked(x) as usize;
                    let ahead = b.as_ptr().wrapping_add((x + PREFETCH) * K) as *const i8;
                    _mm_prefetch::<_MM_HINT_T0>(ahead);
                    let v = _mm512_add_epi16(
                        _mm512_loadu_si512(f.as_ptr().add(x * K) as *const _),
                        _mm512_loadu_si512(b.as_ptr().add(x * K) as *const _),
                    );
                    // (x + 1 − o + 2K <= w + 2K: both rows' length.)
                    win.place(x + 1 - o, &mut best_r, &mut d_r);
                    win.update(v, o);
                    _mm512_or_si512(_mm512_slli_epi16::<5>(v), lane)
                }};
                ($i:expr, false) => {{
                    let i: usize = $i;
                    let x = x0 + i;
                    let o = if i < n {
                        *off.get_unchecked(x) as usize
                    } else {
                        0
                    };
                    let v_n = K.min((x + 1).saturating_sub(o));
                    if i >= n || v_n == 0 {
                        ones
                    } else {
                        // The other pass's row comes from memory: fetch ahead (a prefetch
                        // past the row's end is harmless: it never faults).
                        let ahead = b.as_ptr().wrapping_add((x + PREFETCH) * K) as *const i8;
                        _mm_prefetch::<_MM_HINT_T0>(ahead);
                        live |= 1 << i;
                        let inside: __mmask32 = (u32::MAX >> (K - v_n)) as __mmask32;
                        let v = _mm512_add_epi16(
                            _mm512_loadu_si512(f.as_ptr().add(x * K) as *const _),
                            _mm512_loadu_si512(b.as_ptr().add(x * K) as *const _),
                        );
                        let key = _mm512_mask_mov_epi16(
                            ones,
                            inside,
                            _mm512_or_si512(_mm512_slli_epi16::<5>(v), lane),
                        );
                        // The window sees the sums with the outside lanes all ones.
                        // (x + 1 − o + 2K <= w + 2K: both rows' length.)
                        win.place(x + 1 - o, &mut best_r, &mut d_r);
                        win.update(_mm512_mask_mov_epi16(ones, inside, v), o);
                        key
                    }
                }};
            }
            macro_rules! block {
                ($full:tt) => {
                    [
                        pixel!(0, $full),
                        pixel!(1, $full),
                        pixel!(2, $full),
                        pixel!(3, $full),
                        pixel!(4, $full),
                        pixel!(5, $full),
                        pixel!(6, $full),
                        pixel!(7, $full),
                        pixel!(8, $full),
                        pixel!(9, $full),
                        pixel!(10, $full),
                        pixel!(11, $full),
                        pixel!(12, $full),
                        pixel!(13, $full),
                        pixel!(14, $full),
                        pixel!(15, $full),
                    ]
                };
            }
            let keys: [__m512i; N] = if full {
                live = u16::MAX;
                block!(true)
            } else {
                block!(false)
            };
            let kmin = min16_of_32(&keys);
            let best = _mm512_srli_epi32::<5>(kmin);
            let bk = _mm512_and_si512(kmin, _mm512_set1_epi32(31));
            // The best away from the best and its neighbours: lanes k with k + 1 − bk in
            // 0 ..= 2 masked to all ones; pixel i's bk comes from u16 lane 2i of `bk`.
            let away: [__m512i; N] = std::array::from_fn(|i| {
                let bki = _mm512_permutexvar_epi16(_mm512_set1_epi16(2 * i as i16), bk);
                let near =
                    _mm512_cmple_epu16_mask(_mm512_sub_epi16(lane1, bki), _mm512_set1_epi16(2));
                _mm512_mask_mov_epi16(keys[i], near, ones)
            });
            // Keys order by sum first: the least key away holds the least sum away; all ones
            // where nothing is left (what the sums themselves gave: all ones outside).
            let skey = min16_of_32(&away);
            let second = _mm512_mask_mov_epi32(
                _mm512_srli_epi32::<5>(skey),
                _mm512_cmpeq_epi32_mask(skey, _mm512_set1_epi32(0xFFFF)),
                _mm512_set1_epi32(0xFFFF),
            );
            // m = (second − best, saturating) / max(best, 1).
            let diff = _mm512_sub_epi32(_mm512_max_epu32(second, best), best);
            let m = _mm512_div_ps(
                _mm512_cvtepi32_ps(diff),
                _mm512_cvtepi32_ps(_mm512_max_epu32(best, _mm512_set1_epi32(1))),
            );
            _mm512_mask_storeu_ps(
                mrow.as_mut_ptr().add(x0),
                todo,
                _mm512_maskz_mov_ps(live, m),
            );
            // A minimum on the band's edge is the edge of the search, not of the costs,
            // unless the edge is the end of the disparity range.
            let o = _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(
                todo,
                off.as_ptr().add(x0) as *const i16,
            ));
            let zero = _mm512_setzero_si512();
            let k_last = _mm512_set1_epi32(K as i32 - 1);
            let at_edge = (_mm512_cmpeq_epi32_mask(bk, zero) & _mm512_cmpgt_epi32_mask(o, zero))
                | (_mm512_cmpeq_epi32_mask(bk, k_last)
                    & _mm512_cmplt_epi32_mask(
                        _mm512_add_epi32(o, _mm512_set1_epi32(K as i32)),
                        _mm512_set1_epi32(d_count as i32),
                    ));
            let unique = _mm512_cmp_ps_mask::<_CMP_NLT_UQ>(m, _mm512_set1_ps(uniqueness));
            let keep = live & unique & !at_edge;
            // Sub-pixel: the equiangular fit through s[bk − 1], s[bk] = best, s[bk + 1],
            // where bk > 0 and bk + 1 < valid.
            // valid = min(K, max(0, x + 1 − o)), as per pixel above.
            let valid = _mm512_min_epi32(
                _mm512_max_epi32(
                    _mm512_sub_epi32(
                        _mm512_add_epi32(_mm512_set1_epi32(x0 as i32 + 1), lane32),
                        o,
                    ),
                    zero,
                ),
                _mm512_set1_epi32(K as i32),
            );
            let fit = keep
                & _mm512_cmpgt_epi32_mask(bk, zero)
                & _mm512_cmplt_epi32_mask(_mm512_add_epi32(bk, _mm512_set1_epi32(1)), valid);
            // The keys at bk − 1 and bk + 1, straight from the block's key registers: per
            // pixel and side one masked lane permute puts key[bk ∓ 1] into u16 lane 2i, the
            // low half of u32 lane i (u16 lane 2i of bk ∓ 1 is its low half). Gathers from the
            // keys stored to memory waited on those stores. Lanes outside `fit` get other
            // keys, never used.
            let (below, above) = (
                _mm512_sub_epi32(bk, _mm512_set1_epi32(1)),
                _mm512_add_epi32(bk, _mm512_set1_epi32(1)),
            );
            let (mut ka, mut kc) = (zero, zero);
            for (i, &key) in keys.iter().enumerate() {
                let lane: __mmask32 = 1 << (2 * i);
                ka = _mm512_mask_permutexvar_epi16(ka, lane, below, key);
                kc = _mm512_mask_permutexvar_epi16(kc, lane, above, key);
            }
            // Sums from keys (inside lanes only: `fit` keeps bk + 1 < valid).
            let a = _mm512_srli_epi32::<5>(ka);
            let c = _mm512_srli_epi32::<5>(kc);
            let (a, c0, c) = (
                _mm512_cvtepi32_ps(a),
                _mm512_cvtepi32_ps(best),
                _mm512_cvtepi32_ps(c),
            );
            let den = _mm512_mul_ps(_mm512_set1_ps(2.0), _mm512_sub_ps(_mm512_max_ps(a, c), c0));
            let fit = fit & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(den, _mm512_setzero_ps());
            let q = _mm512_min_ps(
                _mm512_max_ps(
                    _mm512_div_ps(_mm512_sub_ps(a, c), den),
                    _mm512_set1_ps(-0.5),
                ),
                _mm512_set1_ps(0.5),
            );
            let d0 = _mm512_cvtepi32_ps(_mm512_add_epi32(o, bk));
            let dsub = _mm512_mask_add_ps(d0, fit, d0, q);
            _mm512_mask_storeu_ps(
                lrow.as_mut_ptr().add(x0),
                todo,
                _mm512_mask_mov_ps(_mm512_set1_ps(NONE), keep, dsub),
            );
            x0 += n;
        }
        win.flush(&mut best_r, &mut d_r);
    }
    for (r, &d) in rrow.iter_mut().zip(&d_r[K..]) {
        *r = if d == u16::MAX { NONE } else { d as f32 };
    }
    RIGHT.with_borrow_mut(|kept| *kept = (best_r, d_r));
}

/// [`RightWindow`] in one AVX-512 register each for the sums and the disparities.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct RightWindow512 {
    c: std::arch::x86_64::__m512i,
    d: std::arch::x86_64::__m512i,
    at: usize,
    open: bool,
}

#[cfg(target_arch = "x86_64")]
impl RightWindow512 {
    fn new() -> Self {
        // SAFETY: all-zero bits are a valid __m512i (a plain 64-byte vector).
        let z: std::arch::x86_64::__m512i = unsafe { std::mem::zeroed() };
        Self {
            c: z,
            d: z,
            at: 0,
            open: false,
        }
    }

    /// Moves the window to start at column `at` ([`RightWindow::place`]).
    ///
    /// # Safety
    /// `at + 2K <= best_r.len()` and `d_r.len() == best_r.len()`: the slide's loads and
    /// stores go unchecked (four bounds checks a pixel, with the slices' lengths reloaded
    /// from the stack; without them the WTA rows 2-3 % faster in a microbenchmark), and the
    /// column entering a slide by one comes in a whole register's load from it.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    unsafe fn place(&mut self, at: usize, best_r: &mut [u16], d_r: &mut [u16]) {
        use std::arch::x86_64::*;
        debug_assert!(at + 2 * K <= best_r.len() && d_r.len() == best_r.len());
        if self.open && at == self.at {
            return;
        }
        if self.open && at == self.at + 1 {
            // Column `self.at` is final; everything moves down one slot and the column
            // entering at the top brings what memory holds for it.
            let top = at + K - 1;
            // SAFETY: self.at < top and top + K < at + 2K <= both lengths (the caller's
            // promise); a load of the 32-lane table.
            unsafe {
                *best_r.get_unchecked_mut(self.at) =
                    _mm_extract_epi16::<0>(_mm512_castsi512_si128(self.c)) as u16;
                *d_r.get_unchecked_mut(self.at) =
                    _mm_extract_epi16::<0>(_mm512_castsi512_si128(self.d)) as u16;
                let down = _mm512_loadu_si512(DOWN.as_ptr() as *const _);
                // The entering column is lane 0 of a load from it (lane K of the permute's
                // operands): a load the permute takes from memory, where a scalar load and a
                // move into a vector were two instructions. (The slides' own stores lie below
                // `top`.)
                let entering = |v: *const u16| _mm512_loadu_si512(v as *const _);
                self.c =
                    _mm512_permutex2var_epi16(self.c, down, entering(best_r.as_ptr().add(top)));
                self.d = _mm512_permutex2var_epi16(self.d, down, entering(d_r.as_ptr().add(top)));
            }
            self.at = at;
            return;
        }
        let s = at as isize - self.at as isize;
        if self.open && s.unsigned_abs() < K {
            // A move by fewer than K slots stays in the registers: the leaving columns are
            // written back by a masked store, and each slot that stays takes its value by a
            // masked lane permute over what memory holds for the new window (right for the
            // entering columns). A flush and a reload instead made the reload wait on the
            // flush's stores, which overlap it and cannot be forwarded (7 % of the kernel's
            // samples sat right after it; the aggregation 1.5-2 % faster without, by turns).
            let s = s as i32;
            let (keep, leave) = if s > 0 {
                (u32::MAX >> s, u32::MAX >> (K as i32 - s))
            } else {
                (u32::MAX << -s, u32::MAX << (K as i32 + s))
            };
            // SAFETY: the window's old and new places, self.at and at, each + K <= both
            // lengths (the caller's promise, at every call); a load of the lane table.
            unsafe {
                let lane = _mm512_loadu_si512(LANES.as_ptr() as *const _);
                // (The permute reads the index's low five bits: j + s modulo K.)
                let idx = _mm512_add_epi16(lane, _mm512_set1_epi16(s as i16));
                let (bo, dp) = (best_r.as_mut_ptr(), d_r.as_mut_ptr());
                _mm512_mask_storeu_epi16(bo.add(self.at) as *mut i16, leave, self.c);
                _mm512_mask_storeu_epi16(dp.add(self.at) as *mut i16, leave, self.d);
                let (mc, md) = (
                    _mm512_loadu_si512(bo.add(at) as *const _),
                    _mm512_loadu_si512(dp.add(at) as *const _),
                );
                self.c = _mm512_mask_permutexvar_epi16(mc, keep, idx, self.c);
                self.d = _mm512_mask_permutexvar_epi16(md, keep, idx, self.d);
            }
            self.at = at;
            return;
        }
        // By value: a window whose address escaped would live in memory, and its masked
        // updates would then be masked stores, which the next pixel's loads cannot forward
        // from (a stall per pixel).
        let mut moved = RightWindow512 { ..*self };
        moved.reload(at, best_r, d_r);
        *self = moved;
    }

    /// The rare move: write the window back and load it at `at`. Inlined: as a call it
    /// made the block's keys, live in registers across it, spill (the kernel 10 % slower).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    fn reload(&mut self, at: usize, best_r: &mut [u16], d_r: &mut [u16]) {
        use std::arch::x86_64::*;
        self.flush(best_r, d_r);
        assert!(at + K <= best_r.len() && at + K <= d_r.len());
        // SAFETY: 32 u16 at `at` .. `at` + 32, inside both slices (checked).
        unsafe {
            self.c = _mm512_loadu_si512(best_r.as_ptr().add(at) as *const _);
            self.d = _mm512_loadu_si512(d_r.as_ptr().add(at) as *const _);
        }
        self.at = at;
        self.open = true;
    }

    /// Writes the window back to memory.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    fn flush(&mut self, best_r: &mut [u16], d_r: &mut [u16]) {
        use std::arch::x86_64::*;
        if !self.open {
            return;
        }
        let at = self.at;
        assert!(at + K <= best_r.len() && at + K <= d_r.len());
        // SAFETY: 32 u16 at `at` .. `at` + 32, inside both slices (checked).
        unsafe {
            _mm512_storeu_si512(best_r.as_mut_ptr().add(at) as *mut _, self.c);
            _mm512_storeu_si512(d_r.as_mut_ptr().add(at) as *mut _, self.d);
        }
        self.open = false;
    }

    /// [`right_window`] on the window, from the pixel's sums `s`: slot `j` takes band index
    /// `K − 1 − j`; ties keep the old value.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    #[inline]
    fn update(&mut self, s: std::arch::x86_64::__m512i, o: usize) {
        use std::arch::x86_64::*;
        // SAFETY: loads of the 32-lane tables.
        let (rev, lane) = unsafe {
            (
                _mm512_loadu_si512(REVERSED.as_ptr() as *const _),
                _mm512_loadu_si512(LANES.as_ptr() as *const _),
            )
        };
        let nb = _mm512_min_epu16(_mm512_permutexvar_epi16(rev, s), self.c);
        let keep = _mm512_cmpeq_epu16_mask(nb, self.c);
        let dvec = _mm512_sub_epi16(_mm512_set1_epi16((o + K - 1) as i16), lane);
        self.c = nb;
        self.d = _mm512_mask_blend_epi16(keep, dvec, self.d);
    }
}

/// The SIMD level of the pass rows and the WTA: portable code; AVX2 ([`row_avx2`], the WTA's
/// band as 32 u16 lanes in two registers); AVX-512 F/BW/VL on top of AVX2 ([`row_avx512`]
/// with its sums in AVX-512 registers, [`wta_row_avx512`] with the band in one register); or
/// that with VBMI as well ([`row_vbmi`]: the horizontal path's windows by byte permutes; the
/// same WTA).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Vbmi,
}

impl Kernel {
    /// The widest kernel this CPU runs.
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("avx512f") && has!("avx512bw") && has!("avx512vl") {
                if has!("avx512vbmi") {
                    return Kernel::Vbmi;
                }
                return Kernel::Avx512;
            }
            if has!("avx2") {
                return Kernel::Avx2;
            }
        }
        Kernel::Portable
    }

    /// Every kernel this CPU runs (the tests hold them equal).
    #[cfg(test)]
    fn available() -> Vec<Self> {
        #[allow(unused_mut)]
        let mut v = vec![Kernel::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                v.push(Kernel::Avx2);
            }
            if matches!(Kernel::detect(), Kernel::Avx512 | Kernel::Vbmi) {
                v.push(Kernel::Avx512);
            }
            if Kernel::detect() == Kernel::Vbmi {
                v.push(Kernel::Vbmi);
            }
        }
        v
    }
}

// (No AVX-512 clone: that kernel is its own function, `wta_row_avx512`, called once a row.)
#[allow(clippy::too_many_arguments)]
#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn wta_row(
    f: &[u16],
    b: &[u16],
    off: &[u16],
    d_count: usize,
    uniqueness: f32,
    lrow: &mut [f32],
    rrow: &mut [f32],
    mrow: &mut [f32],
) {
    let kernel = Kernel::detect();
    wta_row_with(kernel, f, b, off, d_count, uniqueness, lrow, rrow, mrow)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn wta_row_with(
    kernel: Kernel,
    f: &[u16],
    b: &[u16],
    off: &[u16],
    d_count: usize,
    uniqueness: f32,
    lrow: &mut [f32],
    rrow: &mut [f32],
    mrow: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if matches!(kernel, Kernel::Avx512 | Kernel::Vbmi) {
        // SAFETY: only with AVX-512 F/BW/VL, which the CPU reports.
        unsafe { wta_row_avx512(f, b, off, d_count, uniqueness, lrow, rrow, mrow) };
        return;
    }
    let w = lrow.len();
    // The right view's best sums and disparities, column c at c + K: a band cut by the
    // image's left edge reaches "columns" down to 1 − K, whose sums are u16::MAX (see
    // `wta_pixel`) and never win, so every pixel updates a whole window of K.
    let mut best_r = vec![u16::MAX; w + K];
    let mut d_r = vec![u16::MAX; w + K];
    let mut s = [0u16; K];
    #[cfg(target_arch = "x86_64")]
    let mut win = RightWindow::new();
    for x in 0..w {
        let (fo, bo) = (&f[x * K..(x + 1) * K], &b[x * K..(x + 1) * K]);
        // The other pass's row comes from memory (it was written long before): fetch ahead.
        #[cfg(target_arch = "x86_64")]
        if let Some(ahead) = b.get((x + 8) * K..(x + 8) * K + K) {
            use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
            // SAFETY: a prefetch of an address inside `b`; it has no effect on memory.
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(ahead.as_ptr() as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(ahead.as_ptr().add(K / 2) as *const i8);
            }
        }
        let o = off[x] as usize;
        // Band indices that keep x − d inside the image.
        let valid = K.min((x + 1).saturating_sub(o));
        lrow[x] = NONE;
        mrow[x] = 0.0;
        if valid == 0 {
            continue;
        }
        // The window's first slot, column x − o − (K − 1), sits at x + 1 − o.
        let at = x + 1 - o;
        let (best, bk, second) = match kernel {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 | Kernel::Vbmi => {
                unreachable!("wta_row_avx512 does the whole row (above)")
            }
            // SAFETY (all three calls): only with AVX2, which the CPU reports.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe {
                let r = wta_pixel_avx2(fo, bo, valid, &mut s);
                win.place(at, &mut best_r, &mut d_r);
                win.update(&s, o);
                r
            },
            Kernel::Portable => {
                let r = wta_pixel(fo, bo, valid, &mut s);
                right_window(&s, o, &mut best_r[at..at + K], &mut d_r[at..at + K]);
                r
            }
        };
        let m = second.saturating_sub(best) as f32 / best.max(1) as f32;
        mrow[x] = m;
        // A minimum on the band's edge is the edge of the search, not of the costs, unless the
        // edge is the end of the disparity range.
        let at_edge = (bk == 0 && o > 0) || (bk + 1 == K && o + K < d_count);
        if m < uniqueness || at_edge {
            continue;
        }
        let mut dsub = (o + bk) as f32;
        if bk > 0 && bk + 1 < valid {
            let (a, c0, c) = (s[bk - 1] as f32, s[bk] as f32, s[bk + 1] as f32);
            let den = 2.0 * (a.max(c) - c0);
            if den > 0.0 {
                dsub += ((a - c) / den).clamp(-0.5, 0.5);
            }
        }
        lrow[x] = dsub;
    }
    // SAFETY (both): only with the instructions the CPU reports.
    #[cfg(target_arch = "x86_64")]
    match kernel {
        Kernel::Avx2 => unsafe { win.flush(&mut best_r, &mut d_r) },
        Kernel::Avx512 | Kernel::Vbmi | Kernel::Portable => {}
    }
    for (r, &d) in rrow.iter_mut().zip(&d_r[K..]) {
        *r = if d == u16::MAX { NONE } else { d as f32 };
    }
}

/// Fills mismatched pixels (no estimate, not occluded) from the coarse level where it can be
/// trusted: twice the coarse disparity (bilinear) where the nearest coarse pixel was itself
/// matched and its 3x3 neighbourhood is smooth (range at most `smooth` coarse pixels). The
/// coarse match had twice the support and settles weak texture that the fine level leaves
/// ambiguous; near depth edges it is blurred, so those holes are left to [`crate::post::fill`].
pub fn fill_from_coarse(
    disp: &mut [f32],
    occluded: &[bool],
    w: usize,
    coarse: &[f32],
    coarse_conf: &[f32],
    cw: usize,
    smooth: f32,
) {
    let mut range = Extremes::default();
    range.compute(coarse, cw);
    fill_from_coarse_with(disp, occluded, w, coarse, &range, coarse_conf, cw, smooth)
}

/// [`fill_from_coarse`] with the coarse map's [`Extremes`] (`range`) made already.
#[allow(clippy::too_many_arguments)]
pub fn fill_from_coarse_with(
    disp: &mut [f32],
    occluded: &[bool],
    w: usize,
    coarse: &[f32],
    range: &Extremes,
    coarse_conf: &[f32],
    cw: usize,
    smooth: f32,
) {
    // Working memory kept per thread (fresh memory would be page-faulted in every call).
    thread_local! {
        static SCRATCH: std::cell::RefCell<Vec<bool>> =
            const { std::cell::RefCell::new(Vec::new()) };
    }
    let ch = coarse.len() / cw;
    assert_eq!(
        coarse_conf.len(),
        coarse.len(),
        "a confidence per coarse pixel"
    );
    assert!(range.lo.len() == coarse.len() && range.hi.len() == coarse.len());
    let (lo, hi) = (&range.lo, &range.hi);
    crate::with_scratch(&SCRATCH, |trusted| {
        // Per coarse pixel, once: matched, with a smooth 3x3 neighbourhood.
        trusted.resize(coarse.len(), false);
        trusted
            .par_chunks_mut(cw)
            .zip(coarse_conf.par_chunks(cw))
            .zip(lo.par_chunks(cw).zip(hi.par_chunks(cw)))
            .for_each(|((t, c), (lo, hi))| trusted_row(c, lo, hi, smooth, t));
        let trusted: &[bool] = trusted;
        fill_from_trusted(disp, occluded, w, coarse, cw, ch, trusted);
    });
}

/// `flags[i]` = 1 where pixel `x0 + i` of a row (`d`, `occ`: its part from `x0`, at most 64
/// pixels) is a hole that is not occluded and whose coarse pixel is trusted (`trow`, a
/// coarse row; an odd last column takes the last coarse one); 0 after the part's end.
/// In vector lanes: the full-size flags, and the coarse ones repeated in pairs, are each one
/// loop (the portable build's single loop with the coarse lookup in it ran scalar).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn fill_flags(d: &[f32], occ: &[bool], trow: &[bool], x0: usize, flags: &mut [u8; 64]) {
    let n = d.len();
    assert!(n <= 64 && occ.len() == n && x0.is_multiple_of(2));
    let cw = trow.len();
    let mut t = [0u8; 64];
    // The coarse flags of x0 .. x0 + n, two pixels each.
    let c0 = x0 / 2;
    let pairs = n.div_ceil(2).min(cw.saturating_sub(c0));
    for (p, &v) in t.chunks_exact_mut(2).zip(&trow[c0..c0 + pairs]) {
        p.fill(v as u8);
    }
    // Past the last coarse column (an odd width's last pixel): the last coarse column.
    let last = trow[cw - 1] as u8;
    t[2 * pairs..n.max(2 * pairs)].fill(last);
    for (((f, &d), &o), &t) in flags.iter_mut().zip(d).zip(occ).zip(&t) {
        *f = (d.is_nan() & !o) as u8 & t;
    }
    flags[n..].fill(0);
}

/// One coarse row of [`fill_from_coarse`]'s trust: matched (confidence `c` above 0) with a
/// neighbourhood range `hi − lo` of at most `smooth` (a multiversioned row: the portable
/// build's loop ran scalar).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn trusted_row(c: &[f32], lo: &[f32], hi: &[f32], smooth: f32, t: &mut [bool]) {
    for (((t, &c), &lo), &hi) in t.iter_mut().zip(c).zip(lo).zip(hi) {
        *t = (c > 0.0) & (hi - lo <= smooth);
    }
}

/// [`fill_from_coarse`]'s holes, given which coarse pixels are trusted.
fn fill_from_trusted(
    disp: &mut [f32],
    occluded: &[bool],
    w: usize,
    coarse: &[f32],
    cw: usize,
    ch: usize,
    trusted: &[bool],
) {
    // Per column: the two coarse columns and the weight of the right one (positions are
    // >= 0, so truncation is the floor, without a libm call).
    let cols: Vec<(u32, u32, f32)> = (0..w)
        .map(|x| {
            let fx = ((x as f32 - 0.5) / 2.0).clamp(0.0, (cw - 1) as f32);
            let x0 = fx as usize;
            (x0 as u32, (x0 + 1).min(cw - 1) as u32, fx - x0 as f32)
        })
        .collect();
    disp.par_chunks_mut(w)
        .zip(occluded.par_chunks(w))
        .enumerate()
        .for_each(|(y, (row, occ))| {
            let fy = ((y as f32 - 0.5) / 2.0).clamp(0.0, (ch - 1) as f32);
            let y0 = fy as usize;
            let (y1, ty) = ((y0 + 1).min(ch - 1), fy - y0 as f32);
            let cy = (y / 2).min(ch - 1);
            let trow = &trusted[cy * cw..(cy + 1) * cw];
            // The pixels to fill, 64 at a time: flagged branch-free (a branch per pixel was
            // mispredicted at the scattered holes), packed into bits, visited bit by bit.
            let mut flags = [0u8; 64];
            for (k, chunk) in row.chunks_mut(64).enumerate() {
                let x0 = 64 * k;
                fill_flags(chunk, &occ[x0..x0 + chunk.len()], trow, x0, &mut flags);
                let mut bits = crate::post::pack_bits(&flags);
                while bits != 0 {
                    let i = bits.trailing_zeros() as usize;
                    bits &= bits - 1;
                    let (c0, c1, tx) = cols[x0 + i];
                    let (c0, c1) = (c0 as usize, c1 as usize);
                    let top = coarse[y0 * cw + c0] * (1.0 - tx) + coarse[y0 * cw + c1] * tx;
                    let bot = coarse[y1 * cw + c0] * (1.0 - tx) + coarse[y1 * cw + c1] * tx;
                    chunk[i] = 2.0 * (top * (1.0 - ty) + bot * ty);
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> u32 {
        *seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (*seed >> 33) as u32
    }

    /// A random band cost volume (costs 0..=62) and guide image.
    fn random_volume(w: usize, h: usize, seed: &mut u64) -> (Vec<u8>, Vec<u8>) {
        let cost = (0..w * h * K).map(|_| (lcg(seed) % 63) as u8).collect();
        let guide = (0..w * h).map(|_| lcg(seed) as u8).collect();
        (cost, guide)
    }

    /// The default penalties (SgmConfig: P1 10, P2 120, edge-aware γ 16).
    fn penalties() -> Penalties {
        Penalties {
            p1: 10,
            p2: 120,
            p2_gamma: 16,
        }
    }

    fn state_of(l: &[u8; K]) -> [u8; STATE] {
        let mut s = [BIG; STATE];
        s[MID..MID + K].copy_from_slice(l);
        s
    }

    /// The band cost volume (compiled with the vector popcount where the CPU has it) equals
    /// its definition, `popcount(left[x] ^ right[x − o(x) − k])` or `max_cost` off the image,
    /// on random descriptors and offsets, near the left edge included.
    #[test]
    fn band_costs_are_hamming_distances() {
        let mut seed = 17u64;
        let (w, h, max_cost) = (97, 3, 62u8);
        let word = |s: &mut u64| (lcg(s) as u64) << 32 | lcg(s) as u64;
        let left: Vec<u64> = (0..w * h).map(|_| word(&mut seed)).collect();
        let right: Vec<u64> = (0..w * h).map(|_| word(&mut seed)).collect();
        let off: Vec<u16> = (0..w * h).map(|_| (lcg(&mut seed) % 40) as u16).collect();
        // Every kernel the CPU runs: the portable one, and AVX-512 VBMI where it has that.
        for vbmi in [false, true] {
            if vbmi && !has_cost_vbmi() {
                continue;
            }
            let mut out = Vec::new();
            cost_volume_with(vbmi, &left, &right, &off, w, max_cost, &mut out);
            assert_eq!(out.len(), w * h * K);
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    for k in 0..K {
                        let d = off[i] as usize + k;
                        let want = if d <= x {
                            (left[i] ^ right[y * w + x - d]).count_ones() as u8
                        } else {
                            max_cost
                        };
                        assert_eq!(out[i * K + k], want, "x {x} y {y} k {k} vbmi {vbmi}");
                    }
                }
            }
        }
    }

    /// The vectorised P2 equals the integer formula for every pair of intensities, with the
    /// default penalties and at the limits (P2 190, γ 65535, γ 1, constant P2).
    #[test]
    fn p2_rows_equal_the_integer_formula() {
        let a: Vec<u8> = (0..=255u8).flat_map(|a| [a; 256]).collect();
        let b: Vec<u8> = (0..256 * 256).map(|i| i as u8).collect();
        for (p1, p2, p2_gamma) in [(10, 120, 16), (1, 190, 65535), (7, 190, 1), (3, 150, 0)] {
            let pen = Penalties { p1, p2, p2_gamma };
            let mut out = vec![0u8; a.len()];
            p2_row(&a, &b, pen, &mut out);
            for i in 0..a.len() {
                assert_eq!(
                    out[i],
                    pen.p2_between(a[i], b[i]),
                    "{pen:?} {} {}",
                    a[i],
                    b[i]
                );
            }
        }
    }

    #[test]
    fn shifted_step_by_hand() {
        // The previous pixel's band starts 2 disparities lower (shift 2): its index j is this
        // pixel's j - 2. L_q = 50 everywhere but L_q[5] = 0 (min 0), P1 = 5, P2 = 20, C = 1:
        // this band's index 3 sees 0 -> 1; indices 2 and 4 see it ±1 away -> 1 + 5; all others
        // the jump, 1 + min(50, 20) = 21 (indices 30, 31 fall outside q's band: the jump too).
        let mut lq = [50u8; K];
        lq[5] = 0;
        let prev = state_of(&lq);
        let c = [1u8; K];
        let mut out = FRESH;
        let m = step(&c, &prev, 2, 0, 5, 20, &mut out);
        let mut want = [21u8; K];
        (want[2], want[3], want[4]) = (6, 1, 6);
        assert_eq!(&out[MID..MID + K], &want);
        assert_eq!(m, 1);
        // Bands that do not overlap: only the jump, C + P2.
        let m = step(&c, &prev, K as i32 + 3, 0, 5, 20, &mut out);
        assert_eq!(&out[MID..MID + K], &[21u8; K]);
        assert_eq!(m, 21);
        // At a shift of exactly K the bands touch: band index 0 is one above the neighbour's
        // last, so it sees that value at ±1 (P1); one further and nothing is seen.
        let mut lq = [50u8; K];
        lq[K - 1] = 0;
        let prev = state_of(&lq);
        step(&c, &prev, K as i32, 0, 5, 20, &mut out);
        let mut want = [21u8; K];
        want[0] = 6;
        assert_eq!(&out[MID..MID + K], &want);
        step(&c, &prev, K as i32 + 1, 0, 5, 20, &mut out);
        assert_eq!(&out[MID..MID + K], &[21u8; K]);
        // And mirrored: the neighbour's band starts K above; its first value is index K − 1's
        // neighbour.
        let mut lq = [50u8; K];
        lq[0] = 0;
        let prev = state_of(&lq);
        step(&c, &prev, -(K as i32), 0, 5, 20, &mut out);
        let mut want = [21u8; K];
        want[K - 1] = 6;
        assert_eq!(&out[MID..MID + K], &want);
        // The padding stays sentinels (the minimum's byte is the caller's).
        assert!(
            out[..MID]
                .iter()
                .chain(&out[MID + K..MIN4])
                .all(|&v| v == BIG)
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_wta_pixels_equal_the_portable_one() {
        let kernels = Kernel::available();
        if kernels.len() == 1 {
            eprintln!("skipped: this CPU has neither AVX2 nor AVX-512");
            return;
        }
        let mut seed = 5u64;
        for i in 0..2000 {
            let mut f: Vec<u16> = (0..K).map(|_| (lcg(&mut seed) % 900) as u16).collect();
            let mut g: Vec<u16> = (0..K).map(|_| (lcg(&mut seed) % 900) as u16).collect();
            if i % 4 == 0 {
                // Ties: the first index must win, and the second best may equal the best.
                let (t, u) = (lcg(&mut seed) as usize % K, lcg(&mut seed) as usize % K);
                (f[t], g[t]) = (f[u], g[u]);
            }
            // Every count of valid indices, the whole band included.
            let valid = i % K + 1;
            let (mut sa, mut sb) = ([0u16; K], [0u16; K]);
            let ra = wta_pixel(&f, &g, valid, &mut sa);
            for &k in &kernels[1..] {
                sb.fill(0);
                // SAFETY: each kernel is one the CPU reports.
                let rb = unsafe {
                    match k {
                        Kernel::Avx2 => wta_pixel_avx2(&f, &g, valid, &mut sb),
                        // (Whole rows only: `simd_wta_rows_equal_the_portable_ones`.)
                        Kernel::Avx512 | Kernel::Vbmi => continue,
                        Kernel::Portable => unreachable!(),
                    }
                };
                assert_eq!((ra, sa), (rb, sb), "{k:?}, valid {valid}");
            }
        }
    }

    #[test]
    fn the_avx2_pass_equals_the_portable_one() {
        // Whole passes (the AVX2 vertical/diagonal steps, the register-kept horizontal path
        // and its shuffles) over a random volume with offsets that jump by 0, ±1, ±2, more, and
        // beyond a band (no overlap); with all eight paths and with four; at the default
        // penalties and at the largest P2 (190, constant), where path costs reach 62 + 190
        // and mq + P2 passes 255 (in several hundred steps of these passes, counted once).
        let most = Penalties {
            p1: 40,
            p2: crate::sgm::MAX_P2,
            p2_gamma: 0,
        };
        for diagonals in [true, false] {
            for pen in [penalties(), most] {
                avx2_pass_equals_the_portable_one(diagonals, pen);
            }
        }
    }

    fn avx2_pass_equals_the_portable_one(diagonals: bool, pen: Penalties) {
        let (w, h) = (37, 9);
        let mut seed = 9u64;
        let (cost, guide) = random_volume(w, h, &mut seed);
        let mut o = 20i32;
        let off: Vec<u16> = (0..w * h)
            .map(|_| {
                // Shifts of every kind: none, register shuffles, straight from a state (up to
                // ±NEAR), from the padded copy, the band's edges.
                let jumps = [
                    0, 0, 1, -1, 2, -2, 7, -9, 11, -11, 12, -12, 14, -14, 15, -15, 40, -40, 31,
                    -32, 33, -33, 34,
                ];
                o = (o + jumps[lcg(&mut seed) as usize % jumps.len()]).clamp(0, 40);
                o as u16
            })
            .collect();
        let dims = Dims { w, h, d: 72 };
        let input = PassInput {
            cost: &cost,
            off: &off,
            guide: &guide,
            dims,
            pen,
            diagonals,
        };
        let mut sums = Vec::new();
        let p2 = P2Maps::of(&input);
        for forward in [true, false] {
            let run = |kernel| {
                let mut a = vec![0u16; w * h * K];
                let mut st = PassState::with_kernels(w, pen, forward, kernel);
                for _ in 0..h {
                    let y = st.next_row(h);
                    st.row(&input, &p2, &mut a[y * w * K..(y + 1) * w * K]);
                }
                a
            };
            let a = run(Kernel::Portable);
            for kernel in Kernel::available() {
                if kernel != Kernel::Portable {
                    assert_eq!(a, run(kernel), "{kernel:?}");
                }
            }
            let mut b = vec![0u16; w * h * K];
            pass(&input, forward, &mut b);
            assert_eq!(a, b);
            sums.push(a);
        }
        // The fused version gives what separate passes and a separate WTA give, with its
        // halves in parallel and on a pool of one thread (one after the other).
        let mut want = crate::post::Wta::default();
        winner_take_all_into(&sums[0], &sums[1], &off, dims, 0.05, &mut want);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        for pool in [None, Some(&one)] {
            let (mut vol, mut got) = (Vec::new(), crate::post::Wta::default());
            match pool {
                Some(p) => p.install(|| aggregate_wta(&input, 0.05, &mut vol, &mut got)),
                None => aggregate_wta(&input, 0.05, &mut vol, &mut got),
            }
            let same =
                |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same(&want.left, &got.left));
            assert!(same(&want.margin, &got.margin));
            assert!(same(&want.right, &got.right));
            if pen == penalties() {
                // (Not vacuous: at the default penalties most pixels are unique.)
                assert!(got.left.iter().filter(|v| !v.is_nan()).count() > w * h / 4);
            }
        }
    }

    #[test]
    fn four_paths_are_the_row_and_column_recurrences() {
        // Without diagonals a pass is Hirschmüller's recurrence along the row and the column
        // only, written out here on plain disparities (every band at 0): L(p, d) = C(p, d) +
        // min(L(q, d), L(q, d ± 1) + P1, min L(q) + P2(p, q)) − min L(q), q the previous pixel
        // on the path, L = C where a path starts; the pass's sum is L_row + L_column.
        let (w, h) = (29, 7);
        let mut seed = 17u64;
        let (cost, guide) = random_volume(w, h, &mut seed);
        let off = vec![0u16; w * h];
        let pen = penalties();
        let dims = Dims { w, h, d: K };
        let input = PassInput {
            cost: &cost,
            off: &off,
            guide: &guide,
            dims,
            pen,
            diagonals: false,
        };
        let c = |x: usize, y: usize| -> [i32; K] {
            std::array::from_fn(|d| cost[(y * w + x) * K + d] as i32)
        };
        let step = |q: &[i32; K], x: usize, y: usize, gq: u8| -> [i32; K] {
            let m = *q.iter().min().unwrap();
            let p2 = pen.p2_between(guide[y * w + x], gq) as i32;
            let cp = c(x, y);
            std::array::from_fn(|d| {
                let mut best = q[d].min(m + p2);
                if d > 0 {
                    best = best.min(q[d - 1] + pen.p1 as i32);
                }
                if d + 1 < K {
                    best = best.min(q[d + 1] + pen.p1 as i32);
                }
                cp[d] + best - m
            })
        };
        for forward in [true, false] {
            let mut want = vec![0u16; w * h * K];
            let mut column: Vec<[i32; K]> = vec![[0; K]; w];
            for ys in 0..h {
                let y = if forward { ys } else { h - 1 - ys };
                let yq = if forward { y.wrapping_sub(1) } else { y + 1 };
                let mut row = [0i32; K];
                for xs in 0..w {
                    let x = if forward { xs } else { w - 1 - xs };
                    let xq = if forward { x.wrapping_sub(1) } else { x + 1 };
                    column[x] = if ys == 0 {
                        c(x, y)
                    } else {
                        step(&column[x], x, y, guide[yq * w + x])
                    };
                    row = if xs == 0 {
                        c(x, y)
                    } else {
                        step(&row, x, y, guide[y * w + xq])
                    };
                    for d in 0..K {
                        want[(y * w + x) * K + d] = (row[d] + column[x][d]) as u16;
                    }
                }
            }
            let p2 = P2Maps::of(&input);
            for kernel in Kernel::available() {
                let mut got = vec![0u16; w * h * K];
                let mut st = PassState::with_kernels(w, pen, forward, kernel);
                for _ in 0..h {
                    let y = st.next_row(h);
                    st.row(&input, &p2, &mut got[y * w * K..(y + 1) * w * K]);
                }
                assert_eq!(got, want, "forward {forward}, {kernel:?}");
            }
        }
    }

    #[test]
    fn simd_wta_rows_equal_the_portable_ones() {
        // Rows with band starts that stay, step by one or two, and jump both ways, so the
        // right view's register window slides, reloads and meets the left edge; widths
        // under, at and between whole AVX-512 blocks of 16; with and without a uniqueness
        // test.
        let mut seed = 21u64;
        for (i, w) in [300, 300, 7, 16, 33, 300]
            .into_iter()
            .cycle()
            .take(24)
            .enumerate()
        {
            let uniqueness = if i % 2 == 0 { 0.05 } else { 0.0 };
            let f: Vec<u16> = (0..w * K).map(|_| (lcg(&mut seed) % 900) as u16).collect();
            let b: Vec<u16> = (0..w * K).map(|_| (lcg(&mut seed) % 900) as u16).collect();
            let mut o = 10i32;
            let off: Vec<u16> = (0..w)
                .map(|_| {
                    // (±40: beyond the right view's register window.)
                    let jumps = [0, 0, 0, 1, -1, 2, 9, -12, 40, -40];
                    o = (o + jumps[lcg(&mut seed) as usize % jumps.len()]).clamp(0, 60);
                    o as u16
                })
                .collect();
            let mut outs = Vec::new();
            for kernel in Kernel::available() {
                let (mut l, mut r, mut m) = (vec![0.0; w], vec![0.0; w], vec![0.0; w]);
                wta_row_with(kernel, &f, &b, &off, 92, uniqueness, &mut l, &mut r, &mut m);
                outs.push([l, r, m].map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()));
            }
            for o in &outs[1..] {
                assert_eq!(&outs[0], o);
            }
            // Not vacuous: the right view has estimates, and the left view sub-pixel ones
            // beside rejected pixels.
            let est = |v: &[u32]| v.iter().filter(|&&v| !f32::from_bits(v).is_nan()).count();
            if w == 300 {
                assert!(est(&outs[0][1]) > w / 2);
                let l = &outs[0][0];
                assert!(est(l) > 0 && est(l) < w);
                assert!(l.iter().any(|&v| f32::from_bits(v).fract() != 0.0));
            }
        }
    }

    #[test]
    fn one_band_from_zero_is_full_range_sgm() {
        // With K disparities and every band at 0 the band code is full-range SGM: the same
        // WTA outputs as crate::sgm + crate::post on the same cost volume.
        let (w, h) = (45, 11);
        let mut seed = 13u64;
        let (cost, guide) = random_volume(w, h, &mut seed);
        let off = vec![0u16; w * h];
        let dims = Dims { w, h, d: K };
        let pen = penalties();
        let (f, b) = crate::sgm::aggregate(&cost, &guide, dims, pen);
        let want = crate::post::winner_take_all(&f, &b, w, h, K, 0.05);
        let input = PassInput {
            cost: &cost,
            off: &off,
            guide: &guide,
            dims,
            pen,
            diagonals: true,
        };
        let (mut vol, mut got) = (Vec::new(), crate::post::Wta::default());
        aggregate_wta(&input, 0.05, &mut vol, &mut got);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&want.left), bits(&got.left));
        assert_eq!(bits(&want.right), bits(&got.right));
        assert_eq!(bits(&want.margin), bits(&got.margin));
    }

    #[test]
    fn downsample_by_hand() {
        // 2x2 blocks [10, 20; 30, 41] -> 25.25 -> 25 and [0, 0; 0, 2] -> 0.5 -> 1 (half up);
        // the odd last column (99) is dropped.
        let img = GrayImage::from_raw(5, 2, vec![10, 20, 0, 0, 99, 30, 41, 0, 2, 99]).unwrap();
        let s = downsample2(&img);
        assert_eq!(
            (s.width(), s.height(), s.as_raw().clone()),
            (2, 1, vec![25, 1])
        );
    }

    #[test]
    fn downsample_equals_images_thumbnail() {
        let mut seed = 1u32;
        for (w, h) in [(2, 2), (5, 3), (64, 37), (641, 369)] {
            let img = GrayImage::from_fn(w, h, |_, _| {
                seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
                image::Luma([(seed >> 24) as u8])
            });
            let even = image::imageops::crop_imm(&img, 0, 0, w / 2 * 2, h / 2 * 2);
            let want = image::imageops::thumbnail(&*even, w / 2, h / 2);
            assert_eq!(downsample2(&img), want, "{w}x{h}");
        }
    }

    /// The band starts as first written (per coarse pixel its 3x3 window, then per pixel): the
    /// reference for `offsets_into`.
    fn offsets_reference(
        coarse: &[f32],
        small: &GrayImage,
        full: &GrayImage,
        d_count: usize,
        out: &mut Vec<u16>,
    ) {
        let (cw, ch) = (small.width() as usize, small.height() as usize);
        let (w, h) = (full.width() as usize, full.height() as usize);
        let (si, fi) = (small.as_raw(), full.as_raw());
        let top = d_count.saturating_sub(K) as i32;
        let slack = (K - 6) as f32 / 2.0;
        // Per coarse pixel: the band start when its neighbourhood is smooth, else -1 (i16: small
        // enough to come from the heap rather than fresh pages).
        let smooth: Vec<i16> = (0..cw * ch)
            .into_par_iter()
            .map(|p| {
                let (cx, cy) = (p % cw, p / cw);
                let (mut lo, mut hi) = (f32::MAX, f32::MIN);
                for yy in cy.saturating_sub(1)..=(cy + 1).min(ch - 1) {
                    for v in
                        &coarse[yy * cw + cx.saturating_sub(1)..=yy * cw + (cx + 1).min(cw - 1)]
                    {
                        lo = lo.min(*v);
                        hi = hi.max(*v);
                    }
                }
                if hi - lo <= slack {
                    band_start(lo + hi, top) as i16
                } else {
                    -1
                }
            })
            .collect();
        out.resize(w * h, 0);
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let cy = (y / 2).min(ch - 1);
            let (y0, y1) = (cy.saturating_sub(1), (cy + 1).min(ch - 1));
            for (x, o) in row.iter_mut().enumerate() {
                let cx = (x / 2).min(cw - 1);
                let start = match smooth[cy * cw + cx] {
                    s if s >= 0 => s as i32,
                    _ => {
                        let (x0, x1) = (cx.saturating_sub(1), (cx + 1).min(cw - 1));
                        let g = fi[y * w + x];
                        // Closest intensity, then the nearest position (the centre comes first).
                        let mut best = (g.abs_diff(si[cy * cw + cx]), coarse[cy * cw + cx]);
                        for yy in y0..=y1 {
                            for xx in x0..=x1 {
                                let dg = g.abs_diff(si[yy * cw + xx]);
                                if dg < best.0 {
                                    best = (dg, coarse[yy * cw + xx]);
                                }
                            }
                        }
                        band_start(2.0 * best.1, top)
                    }
                };
                *o = start as u16;
            }
        });
    }

    #[test]
    fn offsets_equal_their_first_definition() {
        // Random images and coarse maps with smooth patches and edges, even and odd sizes.
        let mut seed = 31u64;
        for (w, h) in [(8, 8), (9, 7), (33, 20), (64, 5), (3, 3)] {
            let full = GrayImage::from_fn(w, h, |_, _| image::Luma([(lcg(&mut seed) % 256) as u8]));
            let small = downsample2(&full);
            let n = (small.width() * small.height()) as usize;
            let coarse: Vec<f32> = (0..n)
                .map(|p| {
                    let r = lcg(&mut seed) % 100;
                    if (p / 3) % 2 == 0 {
                        12.0 + (r % 3) as f32 * 0.5
                    } else {
                        r as f32 * 0.37
                    }
                })
                .collect();
            for d in [64, 96] {
                let (mut a, mut b) = (Vec::new(), Vec::new());
                offsets_into(&coarse, &small, &full, d, &mut a);
                offsets_reference(&coarse, &small, &full, d, &mut b);
                assert_eq!(a, b, "{w}x{h}, {d} disparities");
            }
        }
    }

    #[test]
    fn offsets_centre_the_band() {
        // A flat coarse map of 10: fine disparity 20, band 20 - 16 = 4 .. 35.
        let small = GrayImage::from_pixel(4, 4, image::Luma([100]));
        let full = GrayImage::from_pixel(8, 8, image::Luma([100]));
        assert!(
            offsets(&[10.0; 16], &small, &full, 64)
                .iter()
                .all(|&o| o == 4)
        );
        // Near the range ends the band is clamped into 0 .. 64 - 32.
        assert!(
            offsets(&[1.0; 16], &small, &full, 64)
                .iter()
                .all(|&o| o == 0)
        );
        assert!(
            offsets(&[31.0; 16], &small, &full, 64)
                .iter()
                .all(|&o| o == 32)
        );
        // Across an edge (left half 4, right half 20, coarse) the band follows the coarse
        // neighbour of the closest intensity: fine column 3 (dark, like the left) takes 2·4.
        let small = GrayImage::from_fn(4, 4, |x, _| image::Luma([if x < 2 { 10 } else { 200 }]));
        let full = GrayImage::from_fn(8, 8, |x, _| image::Luma([if x < 4 { 10 } else { 200 }]));
        let coarse: Vec<f32> = (0..16)
            .map(|p| if p % 4 < 2 { 4.0 } else { 20.0 })
            .collect();
        let o = offsets(&coarse, &small, &full, 64);
        assert_eq!(o[3], 0); // 8 - 16 clamped
        assert_eq!(o[4], 40 - 16);
    }

    #[test]
    fn coarse_fill_only_where_it_is_trusted() {
        // Fine 4x2 map with three holes; coarse 2x1 map [5, 5] (smooth, matched).
        let mut d = vec![1.0, NONE, 1.0, NONE, 1.0, 1.0, NONE, 1.0];
        let occluded = vec![false, false, false, true, false, false, false, false];
        fill_from_coarse(&mut d, &occluded, 4, &[5.0, 5.0], &[0.5, 0.5], 2, 1.0);
        // Mismatches take 2·5; the occluded pixel is left for the background fill.
        assert_eq!(d[1], 10.0);
        assert_eq!(d[6], 10.0);
        assert!(d[3].is_nan());
        // A coarse pixel that was itself filled (confidence 0), or a coarse edge, is not used.
        let mut d = vec![NONE; 4];
        fill_from_coarse(&mut d, &[false; 4], 4, &[5.0, 5.0], &[0.0, 0.5], 2, 1.0);
        assert!(d[0].is_nan() && d[1].is_nan());
        let mut d = vec![NONE; 4];
        fill_from_coarse(&mut d, &[false; 4], 4, &[5.0, 9.0], &[0.5, 0.5], 2, 1.0);
        assert!(d.iter().all(|v| v.is_nan()));
    }

    /// The vector flags against their definition — a hole, not occluded, under a trusted
    /// coarse pixel `min(x / 2, cw − 1)` — over whole rows of even and odd widths, in the
    /// 64-pixel parts that `fill_from_trusted` hands over.
    #[test]
    fn fill_flags_are_the_definition() {
        let mut seed = 5u64;
        for w in [2usize, 3, 63, 64, 65, 127, 128, 129, 200, 641] {
            let cw = w / 2;
            let d: Vec<f32> = (0..w)
                .map(|_| {
                    if lcg(&mut seed).is_multiple_of(3) {
                        NONE
                    } else {
                        1.0
                    }
                })
                .collect();
            let occ: Vec<bool> = (0..w).map(|_| lcg(&mut seed).is_multiple_of(4)).collect();
            let trow: Vec<bool> = (0..cw).map(|_| lcg(&mut seed).is_multiple_of(2)).collect();
            for x0 in (0..w).step_by(64) {
                let n = (w - x0).min(64);
                let mut flags = [7u8; 64];
                fill_flags(&d[x0..x0 + n], &occ[x0..x0 + n], &trow, x0, &mut flags);
                for (i, &f) in flags.iter().enumerate() {
                    let x = x0 + i;
                    let want = x < w && d[x].is_nan() && !occ[x] && trow[(x / 2).min(cw - 1)];
                    assert_eq!(f, want as u8, "width {w}, pixel {x}");
                }
            }
        }
    }
}
