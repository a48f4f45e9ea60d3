//! Direct convolution on AVX-512 (or AVX2 + FMA): the lean runtime's convolutions without
//! im2col and without repacking anything per call.
//!
//! The network's activations are channel planes (`[c][h][w]`), so for a run of output pixels
//! that are consecutive in memory, one tap of the kernel — input channel `c`, shift `(dy, dx)`
//! — reads a run of input pixels that are consecutive too: `plane c, position + dy·w + dx`.
//! A tile of [`TILE`] output pixels of [`MR`] output channels is then `MR · TILE/16`
//! vector accumulators, and each tap adds `weight × inputs` to all of them: three input loads
//! and eight weight broadcasts feed 24 fused multiply-adds. Tiles run along the flattened
//! pixel index, across row ends; lanes whose tap falls outside the map (the zero padding)
//! are masked off in the load, so the borders need neither padded buffers nor columns.
//! Weights are repacked into blocks of [`MR`] output channels once, at load.
//!
//! The sum over the taps runs in the weights' own order (`c_in, k, k`), from zero, one fused
//! multiply-add per tap, skipping padding taps (whose product is zero): the order of
//! matrixmultiply's AVX-512 kernel on im2col columns, so wherever its depth block (256)
//! holds the whole sum the results are the same bits.
//!
//! Strided convolutions with "same" padding (`2·pad = k − 1`: the ResNet's 7x7/2 stem and
//! its 1x1/2 reductions) read the input's four phases (even/odd rows × even/odd columns), each
//! a map of the output's size, so that their taps are stride-1 runs too.

/// Output channels per block.
pub(crate) const MR: usize = 8;
/// Vector registers per tile row (16 lanes each).
const NV: usize = 3;
/// Output pixels per tile.
pub(crate) const TILE: usize = 16 * NV;
/// Most distinct row (column) shifts a kernel may have: 8, so a 15x15 at most.
const MAX_SHIFTS: usize = 8;
/// How far ahead (values) the first block of a 1x1's tile prefetches each tap's inputs: two
/// tiles. A 1x1 reads one run from each of its 64–128 channel planes, too many streams for
/// the hardware prefetcher; kernels with spatial taps re-read rows that are in L1 already,
/// where the prefetches only cost (single-thread kernel timings, 1x1 64→16: 36 → 64 GFLOP/s
/// with them; 3x3 16→16: 112 without, 80 with).
const PF: usize = 2 * TILE;

/// Which direct kernel this CPU runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    /// 16-lane registers, 48-pixel tiles, mask registers for the padding.
    Avx512,
    /// 8-lane registers, 16-pixel tiles by half a block (8 accumulators), vector masks for
    /// the padding.
    Avx2,
}

/// The direct kernel of this CPU, if it has one (AVX-512F, or AVX2 with FMA).
pub(crate) fn isa() -> Option<Isa> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            Some(Isa::Avx512)
        } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            Some(Isa::Avx2)
        } else {
            None
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// Whether this CPU runs the direct kernels.
pub(crate) fn available() -> bool {
    isa().is_some()
}

/// Weights `[c_out, taps]` in blocks of [`MR`] output channels, each block `[taps][MR]`
/// (zeros past `c_out`), the layout the kernel broadcasts from.
#[derive(Debug, Clone, Default)]
pub(crate) struct Packed {
    pub c_out: usize,
    w: Vec<f32>,
}

impl Packed {
    pub(crate) fn new(w: &[f32], c_out: usize, taps: usize) -> Self {
        assert_eq!(w.len(), c_out * taps, "weights are [c_out, taps]");
        let blocks = c_out.div_ceil(MR);
        let mut p = vec![0.0; blocks * taps * MR];
        for co in 0..c_out {
            let (b, r) = (co / MR, co % MR);
            for t in 0..taps {
                p[(b * taps + t) * MR + r] = w[co * taps + t];
            }
        }
        Self { c_out, w: p }
    }
}

/// The geometry of a convolution the direct kernel runs: a `k`x`k` kernel, stride 1 or 2,
/// "same" padding. Strided ones read phase planes ([`phases`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Shape {
    pub c_in: usize,
    pub k: usize,
    pub stride: usize,
}

impl Shape {
    /// Whether the direct kernel can run this convolution (else im2col + GEMM).
    pub(crate) fn supported(c_in: usize, k: usize, stride: usize, pad: usize) -> bool {
        // Distinct row (column) shifts: k, or ⌈k/2⌉ over the phases.
        let shifts = if stride == 1 { k } else { k.div_ceil(2) };
        c_in > 0 && k % 2 == 1 && 2 * pad + 1 == k && (stride == 1 || stride == 2)
            // 1x1/2 reads one phase; larger strided kernels all four.
            && shifts <= MAX_SHIFTS
    }

    /// Input planes per channel: 1, or 4 phases for a strided kernel larger than 1x1 (a
    /// strided 1x1 reads only the even-even phase).
    pub(crate) fn planes_per_channel(&self) -> usize {
        if self.stride == 2 && self.k > 1 { 4 } else { 1 }
    }

    /// The taps in the weights' order (`c, i, j`): input plane and shift relative to the
    /// output pixel, in a map of the output's size.
    fn taps(&self) -> Vec<(usize, i32, i32)> {
        let (k, p) = (self.k, (self.k / 2) as i32);
        let mut taps = Vec::with_capacity(self.c_in * k * k);
        for c in 0..self.c_in {
            for i in 0..k as i32 {
                for j in 0..k as i32 {
                    taps.push(if self.stride == 1 {
                        (c, i - p, j - p)
                    } else if k == 1 {
                        (c, 0, 0)
                    } else {
                        // Input row 2y + i − p is phase a = (i − p) mod 2, phase row
                        // y + (i − p − a)/2; columns alike.
                        let (a, b) = ((i - p).rem_euclid(2), (j - p).rem_euclid(2));
                        (
                            c * 4 + (a * 2 + b) as usize,
                            (i - p - a) / 2,
                            (j - p - b) / 2,
                        )
                    });
                }
            }
        }
        taps
    }
}

/// The phases of `x` (`[c][h][w]`) a strided [`Shape`] reads: per channel the even-even
/// phase only (1x1) or all four (`[c][a·2 + b][⌈h/2⌉][⌈w/2⌉]`, phase `(a, b)` holding input
/// pixel `(2u + a, 2v + b)`, zero where that lies outside).
pub(crate) fn phases(x: &[f32], c: usize, (h, w): (usize, usize), all: bool, out: &mut Vec<f32>) {
    use rayon::prelude::*;
    let (ph, pw) = (h.div_ceil(2), w.div_ceil(2));
    let n = if all { 4 } else { 1 };
    // Every value is written below.
    out.resize(c * n * ph * pw, 0.0);
    out.par_chunks_mut(ph * pw)
        .enumerate()
        .for_each(|(i, dst)| {
            let (ch, p) = (i / n, i % n);
            let (a, b) = (p / 2, p % 2);
            let plane = &x[ch * h * w..(ch + 1) * h * w];
            for (u, row) in dst.chunks_exact_mut(pw).enumerate() {
                let y = 2 * u + a;
                if y >= h {
                    row.fill(0.0);
                    continue;
                }
                // Pairs (2v + b, 2v + b + 1): the first of each, in a loop that vectorises.
                let src = &plane[y * w + b..(y + 1) * w];
                let pairs = src.chunks_exact(2);
                let last = pairs.remainder().first().copied();
                let mut k = 0;
                for (d, pair) in row.iter_mut().zip(pairs) {
                    *d = pair[0];
                    k += 1;
                }
                if let Some(v) = last {
                    row[k] = v;
                    k += 1;
                }
                row[k..].fill(0.0);
            }
        });
}

/// A convolution prepared for the kernel: packed weights, taps as offsets.
#[derive(Debug, Clone)]
pub(crate) struct Direct {
    pub shape: Shape,
    packed: Packed,
    /// Per tap: input plane, row shift, column shift.
    taps: Vec<(usize, i32, i32)>,
    dys: Vec<i32>,
    dxs: Vec<i32>,
}

impl Direct {
    /// `w` `[c_out, c_in·k·k]`.
    pub(crate) fn new(shape: Shape, w: &[f32], c_out: usize) -> Self {
        let taps = shape.taps();
        let mut dys: Vec<i32> = taps.iter().map(|t| t.1).collect();
        let mut dxs: Vec<i32> = taps.iter().map(|t| t.2).collect();
        for v in [&mut dys, &mut dxs] {
            v.sort_unstable();
            v.dedup();
        }
        assert!(dys.len() <= MAX_SHIFTS && dxs.len() <= MAX_SHIFTS);
        Self {
            shape,
            packed: Packed::new(w, c_out, taps.len()),
            taps,
            dys,
            dxs,
        }
    }

    pub(crate) fn c_out(&self) -> usize {
        self.packed.c_out
    }

    /// Per tap, for the kernels: the offset of its read from the output pixel's own input
    /// position in `band`'s input, and the index of its mask (row shift × column shift).
    fn tap_reads(&self, band: &Band) -> Vec<(isize, usize)> {
        let (w, ndx) = (band.width as isize, self.dxs.len());
        self.taps
            .iter()
            .map(|&(p, dy, dx)| {
                let dyi = self.dys.iter().position(|&d| d == dy).expect("listed");
                let dxi = self.dxs.iter().position(|&d| d == dx).expect("listed");
                (
                    (p * band.in_plane) as isize + dy as isize * w + dx as isize,
                    dyi * ndx + dxi,
                )
            })
            .collect()
    }
}

/// Where a band of output reads its input and writes its output.
pub(crate) struct Band<'a> {
    /// Input planes (`Shape::planes_per_channel` per channel) `in_plane` values apart, each
    /// holding rows `r0..` of a `height` x `width` map (the output's size).
    pub input: &'a [f32],
    pub in_plane: usize,
    /// First row held in the input planes.
    pub r0: usize,
    pub width: usize,
    pub height: usize,
    /// Output rows `y0..y1`.
    pub rows: (usize, usize),
    pub bias: &'a [f32],
    /// Added after the bias: channel planes `res_plane` apart, the band's first pixel at
    /// `res_start` (before the ReLU).
    pub residual: Option<(&'a [f32], usize, usize)>,
    pub relu: bool,
}

impl<'a> Band<'a> {
    /// Rows `rows` of a `height` x `width` map, from `input` holding rows `r0..`; no
    /// residual, no ReLU.
    pub(crate) fn new(
        (input, in_plane, r0): (&'a [f32], usize, usize),
        (height, width): (usize, usize),
        rows: (usize, usize),
        bias: &'a [f32],
    ) -> Self {
        Self {
            input,
            in_plane,
            r0,
            width,
            height,
            rows,
            bias,
            residual: None,
            relu: false,
        }
    }

    pub(crate) fn relu(self, relu: bool) -> Self {
        Self { relu, ..self }
    }

    pub(crate) fn residual(self, residual: Option<(&'a [f32], usize, usize)>) -> Self {
        Self { residual, ..self }
    }
}

/// Runs `conv` over `band`, writing output channel `co`'s pixels of the band at
/// `out + co·out_plane + (y − y0)·width + x`.
///
/// # Safety
/// `out` must be valid for those writes, and nothing else may access them meanwhile. The
/// input, bias and residual are checked here.
pub(crate) unsafe fn run(conv: &Direct, band: &Band, out: *mut f32, out_plane: usize) {
    let isa = isa().expect("the direct kernels need AVX-512F, or AVX2 and FMA");
    // SAFETY: the caller's contract.
    unsafe { run_on(isa, conv, band, out, out_plane) }
}

/// [`run`] on the kernel for `isa`, which the CPU must have (checked).
///
/// # Safety
/// As [`run`].
unsafe fn run_on(isa: Isa, conv: &Direct, band: &Band, out: *mut f32, out_plane: usize) {
    let (y0, y1) = band.rows;
    let w = band.width;
    let len = (y1 - y0) * w;
    if len == 0 {
        return;
    }
    let planes = conv.shape.c_in * conv.shape.planes_per_channel();
    // Every row a valid lane can read must be in the input (masked lanes read nothing).
    let lo = (y0 as i32 + conv.dys[0]).max(0) as usize;
    let hi = ((y1 as i32 - 1 + conv.dys[conv.dys.len() - 1]).min(band.height as i32 - 1)) as usize;
    assert!(y1 <= band.height && lo >= band.r0 && (hi + 1 - band.r0) * w <= band.in_plane);
    assert!(band.input.len() >= planes * band.in_plane);
    assert!(band.bias.len() >= conv.c_out());
    if let Some((r, plane, start)) = band.residual {
        assert!(r.len() >= (conv.c_out() - 1) * plane + start + len);
    }
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY (both): the kernel's instructions are present (checked); the checks above
        // bound every unmasked read, and the caller vouches for the writes.
        Isa::Avx512 => {
            assert!(std::is_x86_feature_detected!("avx512f"));
            unsafe { kernel::run(conv, band, out, out_plane) }
        }
        Isa::Avx2 => {
            assert!(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"));
            unsafe { kernel_avx2::run(conv, band, out, out_plane) }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (isa, out, out_plane);
        unreachable!("direct kernels are x86_64 only; isa() is None here");
    }
}

#[cfg(target_arch = "x86_64")]
mod kernel {
    use super::{Band, Direct, MAX_SHIFTS, MR, NV, PF, TILE};
    use std::arch::x86_64::*;

    /// See [`super::run`]; AVX-512F must be present.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run(conv: &Direct, band: &Band, out: *mut f32, out_plane: usize) {
        // SAFETY: the unmasked loads read pixels inside the map, which `super::run` checked
        // the input holds; weights are read within the packed blocks; the masked stores
        // write the band's pixels, which the caller vouches for.
        unsafe { run_unchecked(conv, band, out, out_plane) }
    }

    #[target_feature(enable = "avx512f")]
    #[allow(unsafe_op_in_unsafe_fn)]
    unsafe fn run_unchecked(conv: &Direct, band: &Band, out: *mut f32, out_plane: usize) {
        let (y0, y1) = band.rows;
        let w = band.width;
        let len = (y1 - y0) * w;
        let ntaps = conv.taps.len();
        let (ndy, ndx) = (conv.dys.len(), conv.dxs.len());
        let offs = conv.tap_reads(band);
        let masked = conv.dys != [0] || conv.dxs != [0];
        let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let (wv, hv) = (_mm512_set1_epi32(w as i32), band.height as i32);
        let mut masks = [[0u16; NV]; MAX_SHIFTS * MAX_SHIFTS];
        let base = band.input.as_ptr().wrapping_add((y0 - band.r0) * w);
        let blocks = conv.c_out().div_ceil(MR);
        let mut q0 = 0;
        while q0 < len {
            let n = (len - q0).min(TILE);
            let mut tail = [0u16; NV];
            for (v, t) in tail.iter_mut().enumerate() {
                let lanes = n.saturating_sub(16 * v).min(16);
                *t = ((1u32 << lanes) - 1) as u16;
            }
            if masked {
                let (ty, tx) = ((y0 + q0 / w) as i32, (q0 % w) as i32);
                for v in 0..NV {
                    // Lane coordinates: x past the row's end wraps to the next row.
                    let mut x = _mm512_add_epi32(_mm512_set1_epi32(tx + 16 * v as i32), iota);
                    let mut y = _mm512_set1_epi32(ty);
                    loop {
                        let over = _mm512_cmpge_epi32_mask(x, wv);
                        if over == 0 {
                            break;
                        }
                        x = _mm512_mask_sub_epi32(x, over, x, wv);
                        y = _mm512_mask_add_epi32(y, over, y, _mm512_set1_epi32(1));
                    }
                    let mut rows = [0u16; MAX_SHIFTS];
                    for (r, &dy) in rows.iter_mut().zip(&conv.dys) {
                        *r = _mm512_cmpge_epi32_mask(y, _mm512_set1_epi32(-dy))
                            & _mm512_cmplt_epi32_mask(y, _mm512_set1_epi32(hv - dy));
                    }
                    for (xi, &dx) in conv.dxs.iter().enumerate() {
                        let col = _mm512_cmpge_epi32_mask(x, _mm512_set1_epi32(-dx))
                            & _mm512_cmplt_epi32_mask(x, _mm512_set1_epi32(w as i32 - dx));
                        for (yi, &r) in rows.iter().enumerate().take(ndy) {
                            masks[yi * ndx + xi][v] = r & col & tail[v];
                        }
                    }
                }
            } else {
                masks[0] = tail;
            }
            let src = base.wrapping_add(q0);
            for b in 0..blocks {
                let wb = conv.packed.w.as_ptr().add(b * ntaps * MR);
                let acc = taps_sum(&offs, &masks, src, wb, b == 0 && !masked);
                let rows = (conv.c_out() - b * MR).min(MR);
                for (r, a) in acc.iter().enumerate().take(rows) {
                    let co = b * MR + r;
                    let bias = _mm512_set1_ps(band.bias[co]);
                    let dst = out.wrapping_add(co * out_plane + q0);
                    for v in 0..NV {
                        let mut val = _mm512_add_ps(a[v], bias);
                        if let Some((res, plane, start)) = band.residual {
                            let rp = res.as_ptr().wrapping_add(co * plane + start + q0 + 16 * v);
                            val = _mm512_add_ps(val, _mm512_maskz_loadu_ps(tail[v], rp));
                        }
                        if band.relu {
                            val = _mm512_max_ps(val, _mm512_setzero_ps());
                        }
                        _mm512_mask_storeu_ps(dst.wrapping_add(16 * v), tail[v], val);
                    }
                }
            }
            q0 += TILE;
        }
    }

    /// One tile's sums over the taps for one block of output channels.
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(unsafe_op_in_unsafe_fn)]
    unsafe fn taps_sum(
        offs: &[(isize, usize)],
        masks: &[[u16; NV]],
        src: *const f32,
        wb: *const f32,
        prefetch: bool,
    ) -> [[__m512; NV]; MR] {
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        for (t, &(off, m)) in offs.iter().enumerate() {
            let p = src.wrapping_offset(off);
            if prefetch {
                // The tile after next, while this block is the first to read the inputs.
                for v in 0..NV {
                    _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(PF + 16 * v) as *const i8);
                }
            }
            // SAFETY: m < ndy · ndx <= MAX_SHIFTS², the masks' length; an unmasked lane
            // reads a pixel inside the map, which `super::run` checked is in the input
            // (masked lanes read nothing).
            let m = masks.get_unchecked(m);
            let xv: [__m512; NV] =
                std::array::from_fn(|v| _mm512_maskz_loadu_ps(m[v], p.wrapping_add(16 * v)));
            let wt = wb.add(t * MR);
            for (r, a) in acc.iter_mut().enumerate() {
                let wr = _mm512_set1_ps(*wt.add(r));
                for v in 0..NV {
                    a[v] = _mm512_fmadd_ps(wr, xv[v], a[v]);
                }
            }
        }
        acc
    }
}

/// The kernel of [`kernel`] on AVX2 + FMA: the same taps, packed weights, order of the sums
/// and epilogue. Tiles of 16 pixels (two registers) by half a block (4 output channels): each
/// tap's two input loads and four weight broadcasts feed 8 fused multiply-adds, enough to
/// keep both FMA pipes busy; the two halves of a block re-read the tile's inputs from L1.
/// (Twelve accumulators, 24 pixels, leave no register for the compiler, which then spills one
/// every tap: 37–40 against 66–74 GFLOP/s single-threaded for a 3x3; 24-pixel tiles written
/// in assembly gained on lone 1x1 layers but lost in the network.) Vector masks for the
/// padding and the tail; tiles whose every tap is inside the map load without them.
#[cfg(target_arch = "x86_64")]
mod kernel_avx2 {
    use super::{Band, Direct, MAX_SHIFTS, MR};
    use std::arch::x86_64::*;

    /// Registers per tile row (8 lanes each).
    const NV: usize = 2;
    /// Output pixels per tile.
    const T: usize = 8 * NV;
    /// Output channels per pass over a tile: half a block.
    const HALF: usize = MR / 2;
    /// Prefetch distance of a 1x1's inputs, values: as far ahead as the AVX-512 kernel's.
    const PF: usize = super::PF;

    /// See [`super::run`]; AVX2 and FMA must be present.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(conv: &Direct, band: &Band, out: *mut f32, out_plane: usize) {
        // SAFETY: as in `kernel::run`.
        unsafe { run_unchecked(conv, band, out, out_plane) }
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(unsafe_op_in_unsafe_fn)]
    unsafe fn run_unchecked(conv: &Direct, band: &Band, out: *mut f32, out_plane: usize) {
        let (y0, y1) = band.rows;
        let w = band.width;
        let len = (y1 - y0) * w;
        let ntaps = conv.taps.len();
        let (ndy, ndx) = (conv.dys.len(), conv.dxs.len());
        let offs = conv.tap_reads(band);
        let spatial = conv.dys != [0] || conv.dxs != [0];
        let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let ones = _mm256_set1_epi32(-1);
        let mut masks = [[_mm256_setzero_si256(); NV]; MAX_SHIFTS * MAX_SHIFTS];
        let base = band.input.as_ptr().wrapping_add((y0 - band.r0) * w);
        let blocks = conv.c_out().div_ceil(MR);
        let hv = band.height as i32;
        // lo <= v < hi, as v > lo − 1 and hi > v.
        let within = |v: __m256i, lo: i32, hi: i32| {
            _mm256_and_si256(
                _mm256_cmpgt_epi32(v, _mm256_set1_epi32(lo - 1)),
                _mm256_cmpgt_epi32(_mm256_set1_epi32(hi), v),
            )
        };
        let mut q0 = 0;
        while q0 < len {
            let n = (len - q0).min(T);
            let tail: [__m256i; NV] = std::array::from_fn(|v| {
                _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32 - 8 * v as i32), iota)
            });
            // Every lane of the tile is an output pixel.
            let whole = n == T;
            let mut full = whole;
            if spatial {
                // Lane coordinates; x past the row's end wraps to the next row.
                let (ty, tx) = ((y0 + q0 / w) as i32, (q0 % w) as i32);
                let (mut xs, mut ys) = ([0i32; T], [0i32; T]);
                for l in 0..T {
                    let (mut x, mut y) = (tx + l as i32, ty);
                    while x >= w as i32 {
                        x -= w as i32;
                        y += 1;
                    }
                    (xs[l], ys[l]) = (x, y);
                }
                for v in 0..NV {
                    let x = _mm256_loadu_si256(xs.as_ptr().add(8 * v) as *const __m256i);
                    let y = _mm256_loadu_si256(ys.as_ptr().add(8 * v) as *const __m256i);
                    let mut rows = [_mm256_setzero_si256(); MAX_SHIFTS];
                    for (r, &dy) in rows.iter_mut().zip(&conv.dys) {
                        *r = _mm256_and_si256(within(y, -dy, hv - dy), tail[v]);
                    }
                    for (xi, &dx) in conv.dxs.iter().enumerate() {
                        let col = within(x, -dx, w as i32 - dx);
                        for (yi, &r) in rows.iter().enumerate().take(ndy) {
                            let m = _mm256_and_si256(r, col);
                            full &= _mm256_testc_si256(m, ones) != 0;
                            masks[yi * ndx + xi][v] = m;
                        }
                    }
                }
            } else {
                masks[0] = tail;
            }
            let src = base.wrapping_add(q0);
            for b in 0..blocks {
                let rows = (conv.c_out() - b * MR).min(MR);
                for h in 0..rows.div_ceil(HALF) {
                    let wb = conv.packed.w.as_ptr().add(b * ntaps * MR + h * HALF);
                    let prefetch = b == 0 && h == 0 && !spatial;
                    let acc = if full {
                        taps_sum::<false>(&offs, &masks, src, wb, prefetch)
                    } else {
                        taps_sum::<true>(&offs, &masks, src, wb, prefetch)
                    };
                    for (r, a) in acc.iter().enumerate().take(rows - h * HALF) {
                        let co = b * MR + h * HALF + r;
                        let bias = _mm256_set1_ps(band.bias[co]);
                        let dst = out.wrapping_add(co * out_plane + q0);
                        for v in 0..NV {
                            let mut val = _mm256_add_ps(a[v], bias);
                            if let Some((res, plane, start)) = band.residual {
                                let rp = res.as_ptr().wrapping_add(co * plane + start + q0 + 8 * v);
                                val = _mm256_add_ps(
                                    val,
                                    if whole {
                                        _mm256_loadu_ps(rp)
                                    } else {
                                        _mm256_maskload_ps(rp, tail[v])
                                    },
                                );
                            }
                            if band.relu {
                                val = _mm256_max_ps(val, _mm256_setzero_ps());
                            }
                            // A masked store is slow on AMD's cores (store-heavy layers
                            // spent a fifth of their time in them): the tail only.
                            if whole {
                                _mm256_storeu_ps(dst.wrapping_add(8 * v), val);
                            } else {
                                _mm256_maskstore_ps(dst.wrapping_add(8 * v), tail[v], val);
                            }
                        }
                    }
                }
            }
            q0 += T;
        }
    }

    /// One tile's sums over the taps for half a block of output channels (`wb` points at the
    /// half's first weight of tap 0; taps are [`MR`] apart). `MASKED`: load through the masks,
    /// else every lane of every tap is inside the map.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(unsafe_op_in_unsafe_fn)]
    unsafe fn taps_sum<const MASKED: bool>(
        offs: &[(isize, usize)],
        masks: &[[__m256i; NV]],
        src: *const f32,
        wb: *const f32,
        prefetch: bool,
    ) -> [[__m256; NV]; HALF] {
        let mut acc = [[_mm256_setzero_ps(); NV]; HALF];
        for (t, &(off, m)) in offs.iter().enumerate() {
            let p = src.wrapping_offset(off);
            if prefetch {
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(PF) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(PF + 16) as *const i8);
            }
            // SAFETY: m < ndy · ndx <= MAX_SHIFTS², the masks' length; an unmasked lane
            // reads a pixel inside the map, which `super::run` checked is in the input
            // (masked lanes read nothing; unmasked tiles have every lane inside).
            let xv: [__m256; NV] = if MASKED {
                let m = masks.get_unchecked(m);
                std::array::from_fn(|v| _mm256_maskload_ps(p.wrapping_add(8 * v), m[v]))
            } else {
                std::array::from_fn(|v| _mm256_loadu_ps(p.wrapping_add(8 * v)))
            };
            let wt = wb.add(t * MR);
            for (r, a) in acc.iter_mut().enumerate() {
                let wr = _mm256_broadcast_ss(&*wt.add(r));
                for v in 0..NV {
                    a[v] = _mm256_fmadd_ps(wr, xv[v], a[v]);
                }
            }
        }
        acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The packed layout by hand: 10 output channels, 2 taps → two blocks of 8; channel 9
    /// tap 1 (value 9·2 + 1 = 19) lands in block 1, tap 1, row 1.
    #[test]
    fn packing_by_hand() {
        let w: Vec<f32> = (0..20).map(|v| v as f32).collect();
        let p = Packed::new(&w, 10, 2);
        assert_eq!(p.w.len(), 2 * 2 * MR);
        assert_eq!(p.w[(2 + 1) * MR + 1], 19.0);
        // Block 0, tap 0: channels 0..8, tap 0 → 0, 2, 4, … 14.
        assert_eq!(&p.w[..MR], &[0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0]);
        // Rows past c_out are zero.
        assert_eq!(p.w[(2 + 1) * MR + 2..(2 + 2) * MR], [0.0; 6]);
    }

    /// The phases of a 3x5 map of 0..15: even-even holds (0,0) (0,2) (0,4) / (2,0) …; the
    /// odd-odd phase has only (1,1) (1,3): the rest is zero. Each channel has its own.
    #[test]
    fn phases_by_hand() {
        let x: Vec<f32> = (0..15).map(|v| v as f32).collect();
        let mut out = vec![];
        phases(&x, 1, (3, 5), true, &mut out);
        assert_eq!(out.len(), 4 * 2 * 3);
        assert_eq!(&out[..6], &[0.0, 2.0, 4.0, 10.0, 12.0, 14.0]);
        assert_eq!(&out[6..12], &[1.0, 3.0, 0.0, 11.0, 13.0, 0.0]);
        assert_eq!(&out[12..18], &[5.0, 7.0, 9.0, 0.0, 0.0, 0.0]);
        assert_eq!(&out[18..], &[6.0, 8.0, 0.0, 0.0, 0.0, 0.0]);
        // Two channels (the second 100 more), even-even only.
        let two: Vec<f32> = x
            .iter()
            .chain(&x.iter().map(|v| v + 100.0).collect::<Vec<_>>())
            .copied()
            .collect();
        phases(&two, 2, (3, 5), false, &mut out);
        assert_eq!(
            out,
            [
                0.0, 2.0, 4.0, 10.0, 12.0, 14.0, 100.0, 102.0, 104.0, 110.0, 112.0, 114.0
            ]
        );
    }

    /// The 7x7/2 stem's taps: input row 2y + i − 3; tap (0, 0) reads (2y − 3, 2x − 3), which is
    /// the odd-odd phase at (y − 2, x − 2); tap (3, 4) reads (2y, 2x + 1): even-odd phase, (y, x).
    #[test]
    fn strided_taps_by_hand() {
        let s = Shape {
            c_in: 2,
            k: 7,
            stride: 2,
        };
        let taps = s.taps();
        assert_eq!(taps.len(), 2 * 49);
        assert_eq!(taps[0], (3, -2, -2));
        assert_eq!(taps[3 * 7 + 4], (1, 0, 0));
        // Channel 1 reads its own four phases.
        assert_eq!(taps[49], (4 + 3, -2, -2));
        assert_eq!(s.planes_per_channel(), 4);
        let one = Shape {
            c_in: 3,
            k: 1,
            stride: 2,
        };
        assert_eq!(one.taps(), [(0, 0, 0), (1, 0, 0), (2, 0, 0)]);
        assert_eq!(one.planes_per_channel(), 1);
    }

    #[test]
    fn supported_shapes() {
        assert!(Shape::supported(3, 3, 1, 1));
        assert!(Shape::supported(1, 7, 2, 3));
        assert!(Shape::supported(64, 1, 2, 0));
        assert!(Shape::supported(4, 7, 1, 3));
        // Not "same" padding, even kernels, stride 3, too many shifts, no channels.
        assert!(!Shape::supported(3, 3, 1, 0));
        assert!(!Shape::supported(3, 2, 1, 0));
        assert!(!Shape::supported(3, 3, 3, 1));
        assert!(!Shape::supported(3, 9, 1, 4));
        assert!(!Shape::supported(0, 3, 1, 1));
    }

    /// The kernels this CPU has.
    fn kernels() -> Vec<Isa> {
        let mut k = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                k.push(Isa::Avx512);
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                k.push(Isa::Avx2);
            }
        }
        if k.is_empty() {
            eprintln!("notice: this CPU has no direct kernel; nothing to test");
        }
        k
    }

    /// Every kernel against the convolution's definition (in f64, zero padding, from the
    /// unpacked weights): 11 output channels (a full block, a partial one, a partial half),
    /// a 13x17 map (tiles across row ends, on the border), a 4x5 one (a tile spans several
    /// rows) and a 16x100 one (spatial kernels' tiles wholly inside the map too, which load
    /// without masks), stride 1 and 2 (through the phases), a band of rows with the input
    /// starting above it, bias, residual and ReLU.
    #[test]
    fn every_kernel_equals_the_definition() {
        let mut seed = 7u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        for isa in kernels() {
            for &(c_in, k, stride) in &[(3, 3, 1), (2, 7, 2), (5, 1, 2), (4, 1, 1), (2, 5, 1)] {
                for &(h, w) in &[(13usize, 17usize), (4, 5), (16, 100)] {
                    let c_out = 11;
                    let pad = k / 2;
                    let (oh, ow) = (
                        (h + 2 * pad - k) / stride + 1,
                        (w + 2 * pad - k) / stride + 1,
                    );
                    let wt: Vec<f32> = (0..c_out * c_in * k * k).map(|_| rnd()).collect();
                    let bias: Vec<f32> = (0..c_out).map(|_| rnd()).collect();
                    let x: Vec<f32> = (0..c_in * h * w).map(|_| rnd()).collect();
                    let res: Vec<f32> = (0..c_out * oh * ow).map(|_| rnd()).collect();
                    let shape = Shape { c_in, k, stride };
                    let d = Direct::new(shape, &wt, c_out);
                    let input = if stride == 1 {
                        x.clone()
                    } else {
                        let mut p = Vec::new();
                        phases(&x, c_in, (h, w), k > 1, &mut p);
                        p
                    };
                    // Output rows 1..oh (all but the first), the input from row 0.
                    let (y0, y1) = (1, oh);
                    let len = (y1 - y0) * ow;
                    let mut out = vec![f32::NAN; c_out * len];
                    let band = Band::new((&input, oh * ow, 0), (oh, ow), (y0, y1), &bias)
                        .relu(true)
                        .residual(Some((&res, oh * ow, y0 * ow)));
                    // SAFETY: `out` holds c_out planes of `len` values.
                    unsafe { run_on(isa, &d, &band, out.as_mut_ptr(), len) };
                    for co in 0..c_out {
                        for y in y0..y1 {
                            for xo in 0..ow {
                                let mut want = bias[co] as f64;
                                for ci in 0..c_in {
                                    for i in 0..k {
                                        for j in 0..k {
                                            let yy = (y * stride + i) as i64 - pad as i64;
                                            let xx = (xo * stride + j) as i64 - pad as i64;
                                            if yy < 0 || xx < 0 || yy >= h as i64 || xx >= w as i64
                                            {
                                                continue;
                                            }
                                            want += wt[((co * c_in + ci) * k + i) * k + j] as f64
                                                * x[(ci * h + yy as usize) * w + xx as usize]
                                                    as f64;
                                        }
                                    }
                                }
                                want += res[(co * oh + y) * ow + xo] as f64;
                                let want = want.max(0.0);
                                let got = out[co * len + (y - y0) * ow + xo] as f64;
                                assert!(
                                    (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                                    "{isa:?} c_in {c_in} k {k} s {stride} {h}x{w}: \
                                     ({co}, {y}, {xo}) {got} vs {want}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// A band whose input lacks a row the kernel reads is refused (before any kernel runs),
    /// not read out of bounds.
    #[test]
    #[should_panic(expected = "assertion failed")]
    fn short_input_is_refused() {
        let d = Direct::new(
            Shape {
                c_in: 1,
                k: 3,
                stride: 1,
            },
            &[1.0; 9],
            1,
        );
        let x = vec![1.0; 4 * 5];
        let mut out = vec![0.0; 5 * 5];
        // Rows 0..5 of a 5x5 map need input rows 0..5; the input holds 4.
        let band = Band::new((&x, 20, 0), (5, 5), (0, 5), &[0.0]);
        unsafe { run(&d, &band, out.as_mut_ptr(), 25) };
    }
}
