//! The lean forward pass (no Burn): an exported network (deepfly-core's model contract:
//! `NAME.safetensors` + `NAME.json`) with every tensor checked against the architecture the
//! sidecar names, batch norm folded into the convolutions at load, convolutions on the
//! AVX-512 direct kernels of [`crate::direct`] (weights packed once at load, no im2col) or,
//! on CPUs without AVX-512 and for shapes those do not take, as im2col + GEMM (ndarray's
//! `general_mat_mul` on matrixmultiply), multi-threaded over bands of rows, with the bias,
//! the residual sum (§4.1's shortcut) and ReLU fused in, and buffers reused across calls.

use crate::direct::{self, Band, Direct};
use deepfly_core::model::{Arch, BN_EPSILON, ModelSpec, Sidecar, SidecarError, read_sidecar};
use ndarray::linalg::general_mat_mul;
use ndarray::{ArrayView2, ArrayViewMut2, ShapeBuilder};
use rayon::prelude::*;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// Why a model cannot be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error(transparent)]
    Sidecar(#[from] SidecarError),
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a safetensors file (truncated or corrupt?): {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: tensor {name} is missing (the sidecar's {arch:?} network needs it)")]
    Missing {
        path: PathBuf,
        name: String,
        arch: Arch,
    },
    #[error("{path}: tensor {name} has shape {got:?}; the sidecar's network needs {want:?}")]
    Shape {
        path: PathBuf,
        name: String,
        got: Vec<usize>,
        want: Vec<usize>,
    },
    #[error("{path}: tensor {name} is {dtype}, not F32")]
    Dtype {
        path: PathBuf,
        name: String,
        dtype: String,
    },
    #[error("{path}: tensor {name} has a non-finite value at index {index}")]
    NotFinite {
        path: PathBuf,
        name: String,
        index: usize,
    },
    #[error(
        "{path}: tensors the sidecar's {arch:?} network has no place for: {names:?} (weights of another network?)"
    )]
    Unexpected {
        path: PathBuf,
        arch: Arch,
        names: Vec<String>,
    },
    #[error("{path}: the sidecar's network cannot be built: {reason}")]
    Spec { path: PathBuf, reason: String },
    #[error("network input has {got} values; the network takes {want} ({width}x{height})")]
    Input {
        got: usize,
        want: usize,
        width: usize,
        height: usize,
    },
}

/// A convolution with batch norm folded in: `y = W · im2col(x) + b`, `W` `[c_out, c_in·k·k]`.
#[derive(Debug, Clone)]
struct Conv {
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
    w: Vec<f32>,
    b: Vec<f32>,
    /// The direct kernel's form of the weights, where this CPU and shape allow
    /// ([`crate::direct`]); else im2col + GEMM.
    direct: Option<Direct>,
}

impl Conv {
    fn new(
        (c_in, c_out): (usize, usize),
        (k, stride, pad): (usize, usize, usize),
        w: Vec<f32>,
        b: Vec<f32>,
    ) -> Self {
        let direct = (direct::available() && direct::Shape::supported(c_in, k, stride, pad))
            .then(|| Direct::new(direct::Shape { c_in, k, stride }, &w, c_out));
        Self {
            c_in,
            c_out,
            k,
            stride,
            pad,
            w,
            b,
            direct,
        }
    }

    /// The same convolution on im2col + GEMM only (the portable path, for tests).
    #[cfg(test)]
    fn gemm_only(mut self) -> Self {
        self.direct = None;
        self
    }

    /// The input `x` (`[c_in, h, w]`) as the direct kernel reads it: itself, or its phases
    /// for a strided kernel (built in `buf`), with the plane stride.
    fn direct_input<'a>(
        d: &Direct,
        x: &'a [f32],
        (h, w): (usize, usize),
        buf: &'a mut Vec<f32>,
    ) -> (&'a [f32], usize) {
        if d.shape.stride == 1 {
            (x, h * w)
        } else {
            direct::phases(x, d.shape.c_in, (h, w), d.shape.k > 1, buf);
            (&buf[..], h.div_ceil(2) * w.div_ceil(2))
        }
    }

    fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad - self.k) / self.stride + 1,
            (w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }

    /// `x` `[c_in, h, w]` → `out` `[c_out, h', w']`; `residual` (`[c_out, h', w']`) is added
    /// before the ReLU. Returns `(h', w')`.
    ///
    /// The output is cut into bands of rows, run in parallel: each band's columns are built
    /// in a per-thread buffer small enough to stay in cache (none for 1x1 stride-1
    /// convolutions, whose columns are the input itself) and multiplied into the band's
    /// columns of `out`; bias, residual and ReLU follow in one pass while the band is in
    /// cache.
    fn forward(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        out: &mut Vec<f32>,
        residual: Option<&[f32]>,
        relu: bool,
    ) -> (usize, usize) {
        let (oh, ow) = self.out_size(h, w);
        let n = oh * ow;
        let kk = self.c_in * self.k * self.k;
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        // Every value is written below: no need to clear what the last call left.
        out.resize(self.c_out * n, 0.0);
        if let Some(d) = &self.direct {
            let out_ptr = SendPtr(out.as_mut_ptr());
            // Taken, not borrowed: a thread that waits in the loop below may run another
            // network's forward meanwhile.
            let mut buf = PHASES.take();
            {
                let (input, in_plane) = Self::direct_input(d, x, (h, w), &mut buf);
                row_bands(oh, 65_536 / (kk * ow).max(1))
                    .par_iter()
                    .for_each(|&rows| {
                        let band = Band::new((input, in_plane, 0), (oh, ow), rows, &self.b)
                            .residual(residual.map(|r| (r, n, rows.0 * ow)))
                            .relu(relu);
                        // SAFETY: bands are disjoint ranges of output rows; `out` holds
                        // c_out · n values and outlives the loop.
                        unsafe { direct::run(d, &band, out_ptr.get().add(rows.0 * ow), n) };
                    });
            }
            PHASES.set(buf);
            return (oh, ow);
        }
        // ~64 K column values (256 KB) per band keeps a band's columns and outputs in L2
        // while packing the weights (once per band) stays cheap.
        let bands = row_bands(oh, 65_536 / (kk * ow).max(1));
        let out_ptr = SendPtr(out.as_mut_ptr());
        let a = ArrayView2::from_shape((self.c_out, kk), &self.w).expect("weights sized at load");
        bands.par_iter().for_each(|&(y0, y1)| {
            let (n0, len) = (y0 * ow, (y1 - y0) * ow);
            // SAFETY: bands are disjoint ranges of output rows, so the columns
            // n0..n0 + len of every channel row are written by this band alone; `out` holds
            // c_out · n values and outlives the parallel loop.
            let mut c = unsafe {
                ArrayViewMut2::from_shape_ptr(
                    (self.c_out, len).strides((n, 1)),
                    out_ptr.get().add(n0),
                )
            };
            COLS.with_borrow_mut(|cols| {
                let b = if direct {
                    ArrayView2::from_shape((kk, len).strides((n, 1)), &x[n0..])
                        .expect("the input holds c_in · h · w values")
                } else {
                    self.columns(x, (h, w), (y0, y1), ow, cols);
                    ArrayView2::from_shape((kk, len), &cols[..kk * len]).expect("columns sized")
                };
                // β = 0: the GEMM writes the band without reading it.
                general_mat_mul(1.0, &a, &b, 0.0, &mut c);
            });
            // Bias, residual and ReLU in one pass over the band while it is in cache.
            let lo = if relu { 0.0 } else { f32::NEG_INFINITY };
            for (co, mut row) in c.rows_mut().into_iter().enumerate() {
                let row = row.as_slice_mut().expect("band rows are contiguous");
                let bias = self.b[co];
                match residual {
                    Some(r) => row
                        .iter_mut()
                        .zip(&r[co * n + n0..co * n + n0 + len])
                        .for_each(|(o, &s)| *o = max(*o + bias + s, lo)),
                    None => row.iter_mut().for_each(|o| *o = max(*o + bias, lo)),
                }
            }
        });
        (oh, ow)
    }
}

impl Conv {
    /// This convolution's columns of `x` for output rows `y0..y1` ([`im2col`]).
    fn columns(
        &self,
        x: &[f32],
        hw: (usize, usize),
        rows: (usize, usize),
        ow: usize,
        cols: &mut Vec<f32>,
    ) {
        im2col(
            x,
            self.c_in,
            hw,
            self.k,
            self.stride,
            self.pad,
            rows,
            ow,
            cols,
        );
    }

    /// The ResNet stem: this convolution, ReLU and a 3x3 stride-2 max pool (padding 1) in one
    /// pass over bands of pooled rows, so that the full-resolution activations (64 × 184 ×
    /// 320 values, 15 MB, at 640x368) are never written out: each band's convolution rows
    /// are made in a per-thread buffer that stays in cache, and pooled from there.
    /// `x` `[c_in, h, w]` → `out` `[c_out, h'', w'']`; returns `(h'', w'')`.
    fn forward_relu_max_pool(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        out: &mut Vec<f32>,
    ) -> (usize, usize) {
        const K: usize = 3;
        const S: usize = 2;
        const P: usize = 1;
        let (oh, ow) = self.out_size(h, w);
        let (ph, pw) = ((oh + 2 * P - K) / S + 1, (ow + 2 * P - K) / S + 1);
        let kk = self.c_in * self.k * self.k;
        // Every value is written below.
        out.resize(self.c_out * ph * pw, 0.0);
        // Four pooled rows (nine convolution rows) per band: ~0.7 MB of activations at
        // 640x368 with 64 channels, within a 2 MB L2.
        let rows = 4;
        let bands: Vec<(usize, usize)> = (0..ph)
            .step_by(rows)
            .map(|q| (q, (q + rows).min(ph)))
            .collect();
        // The convolution rows a pooled row (or column) `o` covers, clipped to `n`.
        let span = |o: usize, n: usize| ((o * S).saturating_sub(P), (o * S + K - P).min(n));
        let out_ptr = SendPtr(out.as_mut_ptr());
        let a = ArrayView2::from_shape((self.c_out, kk), &self.w).expect("weights sized at load");
        let mut phases = PHASES.take();
        let input = self
            .direct
            .as_ref()
            .map(|d| Self::direct_input(d, x, (h, w), &mut phases));
        bands.par_iter().for_each(|&(q0, q1)| {
            let (y0, y1) = (span(q0, oh).0, span(q1 - 1, oh).1);
            let len = (y1 - y0) * ow;
            STEM.with_borrow_mut(|conv| {
                // Every value is written by the kernel.
                conv.resize(self.c_out * len, 0.0);
                if let (Some(d), Some((input, in_plane))) = (&self.direct, input) {
                    let band = Band::new((input, in_plane, 0), (oh, ow), (y0, y1), &self.b);
                    let band = band.relu(true);
                    // SAFETY: `conv` holds c_out planes of `len` values, this thread's own.
                    unsafe { direct::run(d, &band, conv.as_mut_ptr(), len) };
                } else {
                    let mut c = ArrayViewMut2::from_shape((self.c_out, len), &mut conv[..])
                        .expect("sized above");
                    COLS.with_borrow_mut(|cols| {
                        self.columns(x, (h, w), (y0, y1), ow, cols);
                        let b = ArrayView2::from_shape((kk, len), &cols[..kk * len])
                            .expect("columns sized");
                        general_mat_mul(1.0, &a, &b, 0.0, &mut c);
                    });
                    for co in 0..self.c_out {
                        let bias = self.b[co];
                        conv[co * len..(co + 1) * len]
                            .iter_mut()
                            .for_each(|v| *v = max(*v + bias, 0.0));
                    }
                }
                // The pool: rows first (the max of up to three rows), then columns. Padding
                // never wins: every window holds a real value, and after the ReLU every
                // value is >= 0.
                let mut vmax = vec![0f32; ow];
                for co in 0..self.c_out {
                    let plane = &conv[co * len..(co + 1) * len];
                    for q in q0..q1 {
                        let (r0, r1) = span(q, oh);
                        vmax.copy_from_slice(&plane[(r0 - y0) * ow..(r0 - y0 + 1) * ow]);
                        for r in r0 + 1..r1 {
                            let src = &plane[(r - y0) * ow..(r - y0 + 1) * ow];
                            vmax.iter_mut().zip(src).for_each(|(m, &v)| *m = max(*m, v));
                        }
                        // SAFETY: bands are disjoint ranges of pooled rows; row q of channel
                        // co is written by this band alone, and `out` outlives the loop.
                        let dst = unsafe {
                            std::slice::from_raw_parts_mut(
                                out_ptr.get().add((co * ph + q) * pw),
                                pw,
                            )
                        };
                        // Columns 2px − 1, 2px, 2px + 1; the first window is clipped at
                        // the left, the last possibly at the right.
                        dst[0] = max(vmax[0], vmax.get(1).copied().unwrap_or(0.0));
                        // Windows 1 .. ow/2 lie wholly inside (2px + 1 <= ow − 1): the
                        // pair (2px, 2px + 1) and the odd one before, as pairs so that the
                        // loop vectorises.
                        let inner = (ow / 2).min(pw);
                        if inner > 1 {
                            let pairs = vmax.chunks_exact(2);
                            for ((d, cur), prev) in dst[1..inner]
                                .iter_mut()
                                .zip(pairs.clone().skip(1))
                                .zip(pairs)
                            {
                                *d = max(max(cur[0], cur[1]), prev[1]);
                            }
                        }
                        for (px, d) in dst.iter_mut().enumerate().skip(inner.max(1)) {
                            let (a, b) = span(px, ow);
                            *d = vmax[a..b].iter().copied().fold(0.0, max);
                        }
                    }
                }
            });
        });
        PHASES.set(phases);
        (ph, pw)
    }
}

/// `0..oh` cut into bands of about `rows` rows: at least one row, and at least four bands per
/// thread where there are rows enough, for balance.
fn row_bands(oh: usize, rows: usize) -> Vec<(usize, usize)> {
    let threads = rayon::current_num_threads().max(1);
    let rows = rows.min(oh.div_ceil(4 * threads)).clamp(1, oh.max(1));
    (0..oh)
        .step_by(rows)
        .map(|y| (y, (y + rows).min(oh)))
        .collect()
}

thread_local! {
    /// Each thread's convolution rows of the stem's band ([`Conv::forward_relu_max_pool`]).
    static STEM: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The phases of a strided layer's input ([`direct::phases`]), on the calling thread;
    /// taken while in use (see [`Conv::forward`]).
    static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// Each thread's column buffer, kept across calls.
    static COLS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A pointer that may cross threads; [`Conv::forward`] says why its use is sound.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: only used for disjoint writes, see Conv::forward.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Columns of a convolution for output rows `y0..y1`: `[c·k·k, (y1 − y0)·ow]`, row
/// `(c·k + i)·k + j` holding input pixel `(oy·s + i − p, ox·s + j − p)` (0 outside), the order
/// of Burn's `[c_out, c_in, k, k]` weights.
#[allow(clippy::too_many_arguments)]
fn im2col(
    x: &[f32],
    c_in: usize,
    (h, w): (usize, usize),
    k: usize,
    s: usize,
    p: usize,
    (y0, y1): (usize, usize),
    ow: usize,
    cols: &mut Vec<f32>,
) {
    let n = (y1 - y0) * ow;
    // Every value is written below, padding as explicit zeros: no clearing pass.
    cols.resize(c_in * k * k * n, 0.0);
    for c in 0..c_in {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for i in 0..k {
            for j in 0..k {
                let row = &mut cols[((c * k + i) * k + j) * n..][..n];
                for oy in y0..y1 {
                    let iy = (oy * s + i) as isize - p as isize;
                    let dst = &mut row[(oy - y0) * ow..][..ow];
                    if iy < 0 || iy >= h as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * w..][..w];
                    if s == 1 {
                        // Contiguous: the valid run of the row, shifted by j − p.
                        let lo = p.saturating_sub(j).min(ow);
                        let hi = ow.min((w + p).saturating_sub(j)).max(lo);
                        dst[..lo].fill(0.0);
                        dst[hi..].fill(0.0);
                        if lo < hi {
                            dst[lo..hi].copy_from_slice(&src[lo + j - p..hi + j - p]);
                        }
                    } else {
                        // Strided: the valid outputs are those with 0 <= ox·s + j − p < w;
                        // a branch-free loop over that run.
                        let lo = p.saturating_sub(j).div_ceil(s).min(ow);
                        let hi = ow.min((w + p).saturating_sub(j).div_ceil(s)).max(lo);
                        dst[..lo].fill(0.0);
                        dst[hi..].fill(0.0);
                        if lo < hi {
                            let first = lo * s + j - p;
                            let src = &src[first..first + (hi - lo - 1) * s + 1];
                            for (d, &v) in dst[lo..hi].iter_mut().zip(src.iter().step_by(s)) {
                                *d = v;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The larger of two values without `f32::max`'s NaN handling, which keeps the compiler
/// from using the plain max instruction (the maps are finite: the loader rejects NaN
/// weights, and ReLU outputs are finite).
#[inline(always)]
fn max(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// Max pool, `k`x`k`, stride `s`, padding `p` (padding never wins, as -inf): separably,
/// along rows then columns, one channel per task.
#[allow(clippy::too_many_arguments)]
fn max_pool(
    x: &[f32],
    c: usize,
    (h, w): (usize, usize),
    k: usize,
    s: usize,
    p: usize,
    out: &mut Vec<f32>,
) -> (usize, usize) {
    let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
    out.clear();
    out.resize(c * oh * ow, 0.0);
    // The input range a window at output position o covers, clipped.
    let span = |o: usize, n: usize| ((o * s).saturating_sub(p), (o * s + k - p).min(n));
    out.par_chunks_mut(oh * ow)
        .zip(x.par_chunks(h * w))
        .for_each(|(o, plane)| {
            let mut rows = vec![0f32; h * ow];
            for y in 0..h {
                let src = &plane[y * w..(y + 1) * w];
                for ox in 0..ow {
                    let (a, b) = span(ox, w);
                    rows[y * ow + ox] = src[a..b].iter().copied().fold(f32::NEG_INFINITY, max);
                }
            }
            for oy in 0..oh {
                let (a, b) = span(oy, h);
                let dst = &mut o[oy * ow..(oy + 1) * ow];
                dst.copy_from_slice(&rows[a * ow..(a + 1) * ow]);
                for y in a + 1..b {
                    for (d, &v) in dst.iter_mut().zip(&rows[y * ow..(y + 1) * ow]) {
                        *d = max(*d, v);
                    }
                }
            }
        });
    (oh, ow)
}

/// Average pool, `k`x`k`, stride 1, no padding.
fn avg_pool(
    x: &[f32],
    c: usize,
    (h, w): (usize, usize),
    k: usize,
    out: &mut Vec<f32>,
) -> (usize, usize) {
    let (oh, ow) = (h - k + 1, w - k + 1);
    out.clear();
    out.resize(c * oh * ow, 0.0);
    let inv = 1.0 / (k * k) as f32;
    for ch in 0..c {
        let plane = &x[ch * h * w..(ch + 1) * h * w];
        for oy in 0..oh {
            for ox in 0..ow {
                let mut sum = 0.0;
                for iy in oy..oy + k {
                    sum += plane[iy * w + ox..iy * w + ox + k].iter().sum::<f32>();
                }
                out[(ch * oh + oy) * ow + ox] = sum * inv;
            }
        }
    }
    (oh, ow)
}

/// Adaptive average pool to `o`x`o` (cell `i` spans `floor(i·n/o) .. ceil((i+1)·n/o)`).
fn adaptive_avg_pool(x: &[f32], c: usize, (h, w): (usize, usize), o: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(c * o * o, 0.0);
    let span = |i: usize, n: usize| (i * n / o, ((i + 1) * n).div_ceil(o));
    for ch in 0..c {
        let plane = &x[ch * h * w..(ch + 1) * h * w];
        for oy in 0..o {
            let (y0, y1) = span(oy, h);
            for ox in 0..o {
                let (x0, x1) = span(ox, w);
                let mut sum = 0.0;
                for iy in y0..y1 {
                    sum += plane[iy * w + x0..iy * w + x1].iter().sum::<f32>();
                }
                out[(ch * o + oy) * o + ox] = sum / ((y1 - y0) * (x1 - x0)) as f32;
            }
        }
    }
}

/// A fully connected layer: `y = x · W + b`, `W` `[in, out]` as Burn stores it.
#[derive(Debug, Clone)]
struct Linear {
    inputs: usize,
    outputs: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Linear {
    fn forward(&self, x: &[f32], relu: bool) -> Vec<f32> {
        let mut y = self.b.clone();
        let a = ArrayView2::from_shape((1, self.inputs), x).expect("sized by the network");
        let w =
            ArrayView2::from_shape((self.inputs, self.outputs), &self.w).expect("sized at load");
        let mut c = ArrayViewMut2::from_shape((1, self.outputs), &mut y[..]).expect("sized");
        general_mat_mul(1.0, &a, &w, 1.0, &mut c);
        if relu {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        y
    }
}

#[derive(Debug, Clone)]
struct Block {
    reduce: Conv,
    conv: Conv,
    expand: Conv,
    projection: Option<Conv>,
}

impl Conv {
    /// `dst` (`[c_out, (y1 − y0)·ow]`, any row stride) = this convolution's weights × its
    /// columns of `x` for output rows `y0..y1`, without bias (β = 0: `dst` is only written).
    fn gemm_rows(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        (y0, y1): (usize, usize),
        dst: &mut ArrayViewMut2<'_, f32>,
        cols: &mut Vec<f32>,
    ) {
        let (_, ow) = self.out_size(h, w);
        let kk = self.c_in * self.k * self.k;
        let len = (y1 - y0) * ow;
        let a = ArrayView2::from_shape((self.c_out, kk), &self.w).expect("weights sized at load");
        if self.k == 1 && self.stride == 1 && self.pad == 0 {
            let b = ArrayView2::from_shape((kk, len).strides((h * w, 1)), &x[y0 * ow..])
                .expect("the input holds c_in · h · w values");
            general_mat_mul(1.0, &a, &b, 0.0, dst);
        } else {
            self.columns(x, (h, w), (y0, y1), ow, cols);
            let b = ArrayView2::from_shape((kk, len), &cols[..kk * len]).expect("columns sized");
            general_mat_mul(1.0, &a, &b, 0.0, dst);
        }
    }
}

/// Per-thread intermediates of a fused bottleneck band: the reduced rows (with their halo),
/// the 3x3 output, the projected shortcut.
#[derive(Default)]
struct BlockScratch {
    reduced: Vec<f32>,
    middle: Vec<f32>,
    shortcut: Vec<f32>,
}

thread_local! {
    static BLOCK: std::cell::RefCell<BlockScratch> = std::cell::RefCell::new(BlockScratch::default());
}

impl Block {
    /// The whole bottleneck — reduce 1x1 (stride s) and ReLU, 3x3 and ReLU, expand 1x1, the
    /// shortcut and ReLU — per band of output rows, in parallel: the two narrow intermediates (16–48
    /// channels) live in per-thread buffers and never reach memory; only the block's input
    /// (and shortcut) is read and its output written. The 3x3 needs one reduced row above
    /// and below the band, recomputed by both neighbours.
    /// `x` `[c_in, h, w]` → `out` `[c_out, h', w']`; returns `(h', w')`.
    fn forward(&self, x: &[f32], (h, w): (usize, usize), out: &mut Vec<f32>) -> (usize, usize) {
        if let (Some(r), Some(c), Some(e)) =
            (&self.reduce.direct, &self.conv.direct, &self.expand.direct)
            && (self.projection.is_none() || self.projection.as_ref().unwrap().direct.is_some())
        {
            return self.forward_direct([r, c, e], x, (h, w), out);
        }
        let ((oh, ow), n, (wid, c_out), bands) = self.plan((h, w), out);
        let out_ptr = SendPtr(out.as_mut_ptr());
        bands.par_iter().for_each(|&(y0, y1)| {
            let (r0, r1) = (y0.saturating_sub(1), (y1 + 1).min(oh));
            let (len, rlen) = ((y1 - y0) * ow, (r1 - r0) * ow);
            BLOCK.with_borrow_mut(|sc| {
                COLS.with_borrow_mut(|cols| {
                    // Reduce the band's rows and their halo, + bias, ReLU.
                    sc.reduced.resize(wid * rlen, 0.0);
                    let mut r =
                        ArrayViewMut2::from_shape((wid, rlen), &mut sc.reduced[..]).expect("sized");
                    self.reduce.gemm_rows(x, (h, w), (r0, r1), &mut r, cols);
                    for (co, row) in sc.reduced.chunks_mut(rlen).enumerate() {
                        let b = self.reduce.b[co];
                        row.iter_mut().for_each(|v| *v = max(*v + b, 0.0));
                    }
                    // The 3x3 over the reduced rows (an image whose top row is r0: its
                    // padding falls where the map's does), + bias, ReLU.
                    sc.middle.resize(wid * len, 0.0);
                    let mut m =
                        ArrayViewMut2::from_shape((wid, len), &mut sc.middle[..]).expect("sized");
                    self.conv.gemm_rows(
                        &sc.reduced,
                        (r1 - r0, ow),
                        (y0 - r0, y1 - r0),
                        &mut m,
                        cols,
                    );
                    for (co, row) in sc.middle.chunks_mut(len).enumerate() {
                        let b = self.conv.b[co];
                        row.iter_mut().for_each(|v| *v = max(*v + b, 0.0));
                    }
                    // The shortcut of the band's rows.
                    if let Some(p) = &self.projection {
                        sc.shortcut.resize(c_out * len, 0.0);
                        let mut s = ArrayViewMut2::from_shape((c_out, len), &mut sc.shortcut[..])
                            .expect("sized");
                        p.gemm_rows(x, (h, w), (y0, y1), &mut s, cols);
                    }
                    // Expand into the band's columns of `out`, + bias + shortcut, ReLU.
                    // SAFETY: bands are disjoint ranges of output rows, so columns
                    // y0·ow .. y1·ow of every channel row are written by this band alone;
                    // `out` holds c_out · n values and outlives the parallel loop.
                    let mut o = unsafe {
                        ArrayViewMut2::from_shape_ptr(
                            (c_out, len).strides((n, 1)),
                            out_ptr.get().add(y0 * ow),
                        )
                    };
                    let mid = ArrayView2::from_shape((wid, len), &sc.middle[..]).expect("sized");
                    let a = ArrayView2::from_shape((c_out, wid), &self.expand.w)
                        .expect("weights sized at load");
                    general_mat_mul(1.0, &a, &mid, 0.0, &mut o);
                    for (co, mut row) in o.rows_mut().into_iter().enumerate() {
                        let row = row.as_slice_mut().expect("band rows are contiguous");
                        let b = self.expand.b[co];
                        let short: &[f32] = match &self.projection {
                            Some(p) => {
                                let pb = p.b[co];
                                let s = &mut sc.shortcut[co * len..(co + 1) * len];
                                s.iter_mut().for_each(|v| *v += pb);
                                s
                            }
                            None => &x[co * n + y0 * ow..co * n + y1 * ow],
                        };
                        row.iter_mut()
                            .zip(short)
                            .for_each(|(v, &s)| *v = max(*v + b + s, 0.0));
                    }
                });
            });
        });
        (oh, ow)
    }
}

/// A bottleneck's forward over one input size: output size and pixels, bottleneck and output
/// channels, bands of output rows.
type Plan = ((usize, usize), usize, (usize, usize), Vec<(usize, usize)>);

impl Block {
    /// The [`Plan`] for a `h`x`w` input, with `out` sized for the output (every value of
    /// which the forward writes).
    fn plan(&self, (h, w): (usize, usize), out: &mut Vec<f32>) -> Plan {
        let (oh, ow) = self.reduce.out_size(h, w);
        let (wid, c_out) = (self.reduce.c_out, self.expand.c_out);
        out.resize(c_out * oh * ow, 0.0);
        // ~192 K values of 3x3 columns per band (0.75 MB, with the rest within a 2 MB L2) on
        // the GEMM path; the direct path measured the same over 2–8 bands per thread.
        let bands = row_bands(oh, 196_608 / (9 * wid * ow).max(1));
        ((oh, ow), oh * ow, (wid, c_out), bands)
    }

    /// [`Block::forward`] on the direct kernels: the same bands and halo, each convolution
    /// with its bias, shortcut and ReLU in the kernel's epilogue. A strided block reads the
    /// even-even phase of its input, built once.
    fn forward_direct(
        &self,
        [reduce, conv, expand]: [&Direct; 3],
        x: &[f32],
        (h, w): (usize, usize),
        out: &mut Vec<f32>,
    ) -> (usize, usize) {
        let ((oh, ow), n, (wid, c_out), bands) = self.plan((h, w), out);
        let out_ptr = SendPtr(out.as_mut_ptr());
        let mut phases = PHASES.take();
        let (input, in_plane) = Conv::direct_input(reduce, x, (h, w), &mut phases);
        let size = (oh, ow);
        bands.par_iter().for_each(|&(y0, y1)| {
            let (r0, r1) = (y0.saturating_sub(1), (y1 + 1).min(oh));
            let (len, rlen) = ((y1 - y0) * ow, (r1 - r0) * ow);
            BLOCK.with_borrow_mut(|sc| {
                // SAFETY (every `direct::run` below): the destinations are this thread's
                // buffers, sized here, or the band's rows of `out` (bands are disjoint; `out`
                // holds c_out · n values and outlives the loop).
                sc.reduced.resize(wid * rlen, 0.0);
                let band = Band::new((input, in_plane, 0), size, (r0, r1), &self.reduce.b);
                let band = band.relu(true);
                unsafe { direct::run(reduce, &band, sc.reduced.as_mut_ptr(), rlen) };
                sc.middle.resize(wid * len, 0.0);
                let band = Band::new((&sc.reduced, rlen, r0), size, (y0, y1), &self.conv.b);
                let band = band.relu(true);
                unsafe { direct::run(conv, &band, sc.middle.as_mut_ptr(), len) };
                let residual = match &self.projection {
                    Some(p) => {
                        sc.shortcut.resize(c_out * len, 0.0);
                        let d = p.direct.as_ref().expect("checked by forward");
                        let band = Band::new((input, in_plane, 0), size, (y0, y1), &p.b);
                        unsafe { direct::run(d, &band, sc.shortcut.as_mut_ptr(), len) };
                        (&sc.shortcut[..], len, 0)
                    }
                    None => (x, n, y0 * ow),
                };
                let band = Band::new((&sc.middle, len, y0), size, (y0, y1), &self.expand.b);
                let band = band.residual(Some(residual)).relu(true);
                unsafe { direct::run(expand, &band, out_ptr.get().add(y0 * ow), n) };
            });
        });
        PHASES.set(phases);
        (oh, ow)
    }
}

#[derive(Debug, Clone)]
enum Layers {
    ResNet {
        stem: Conv,
        blocks: Vec<Block>,
        avg_pool: usize,
        fc1: Linear,
        fc2: Linear,
    },
    Vgg {
        /// Convolutions per group (each group ends in a 2x2 max pool).
        groups: Vec<Vec<Conv>>,
        fc1: Linear,
        fc2: Linear,
        fc3: Linear,
    },
}

/// Reused activations and columns.
#[derive(Debug, Default)]
struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// A loaded network, ready to run.
#[derive(Debug)]
pub struct Network {
    pub sidecar: Sidecar,
    layers: Layers,
    scratch: Scratch,
}

/// The VGG-16 of deepfly-train (its defaults; the sidecar only names the architecture).
const VGG_GROUPS: [usize; 5] = [2, 2, 3, 3, 3];
const VGG_CHANNELS: [usize; 5] = [64, 128, 256, 512, 512];
const VGG_HIDDEN: usize = 4096;

/// The tensors of a safetensors file, checked as they are taken.
struct Tensors<'a> {
    path: &'a Path,
    arch: Arch,
    st: safetensors::SafeTensors<'a>,
    /// Names taken, to report tensors left over.
    taken: HashSet<String>,
}

impl<'a> Tensors<'a> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, NetError> {
        let path = self.path.to_path_buf();
        let view = self.st.tensor(name).map_err(|_| NetError::Missing {
            path: path.clone(),
            name: name.into(),
            arch: self.arch,
        })?;
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(NetError::Dtype {
                path,
                name: name.into(),
                dtype: format!("{:?}", view.dtype()),
            });
        }
        if view.shape() != shape {
            return Err(NetError::Shape {
                path,
                name: name.into(),
                got: view.shape().to_vec(),
                want: shape.to_vec(),
            });
        }
        let v: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(NetError::NotFinite {
                path,
                name: name.into(),
                index,
            });
        }
        self.taken.insert(name.into());
        Ok(v)
    }

    /// A convolution without bias followed by batch norm (`NAME.conv`, `NAME.bn`), folded.
    fn conv_bn(
        &mut self,
        name: &str,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
    ) -> Result<Conv, NetError> {
        let mut w = self.take(&format!("{name}.conv.weight"), &[c_out, c_in, k, k])?;
        let gamma = self.take(&format!("{name}.bn.gamma"), &[c_out])?;
        let beta = self.take(&format!("{name}.bn.beta"), &[c_out])?;
        let mean = self.take(&format!("{name}.bn.running_mean"), &[c_out])?;
        let var = self.take(&format!("{name}.bn.running_var"), &[c_out])?;
        let per = c_in * k * k;
        let mut b = vec![0.0; c_out];
        for co in 0..c_out {
            // y = γ (x − μ) / √(σ² + ε) + β, folded: W' = W·s, b' = β − μ·s.
            let s = gamma[co] / (var[co] + BN_EPSILON).sqrt();
            w[co * per..(co + 1) * per].iter_mut().for_each(|v| *v *= s);
            b[co] = beta[co] - mean[co] * s;
        }
        Ok(Conv::new((c_in, c_out), (k, stride, k / 2), w, b))
    }

    fn linear(&mut self, name: &str, inputs: usize, outputs: usize) -> Result<Linear, NetError> {
        Ok(Linear {
            inputs,
            outputs,
            w: self.take(&format!("{name}.weight"), &[inputs, outputs])?,
            b: self.take(&format!("{name}.bias"), &[outputs])?,
        })
    }
}

/// Spatial size after the ResNet's stem, max pool and stages, and the pooled size; `None`
/// when the input is too small.
fn resnet_pooled(spec: &ModelSpec) -> Option<(usize, usize)> {
    let conv =
        |n: usize, k: usize, s: usize, p: usize| (n + 2 * p).checked_sub(k).map(|v| v / s + 1);
    let (mut h, mut w) = (spec.height, spec.width);
    for (k, s, p) in [(7, 2, 3), (3, 2, 1)] {
        (h, w) = (conv(h, k, s, p)?, conv(w, k, s, p)?);
    }
    for _ in 1..spec.layout.len() {
        (h, w) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    }
    Some((
        h.checked_sub(spec.avg_pool)? + 1,
        w.checked_sub(spec.avg_pool)? + 1,
    ))
}

impl Network {
    /// Loads `weights` and the sidecar beside it; every tensor the sidecar's architecture
    /// needs must be present, F32, of its shape and finite.
    pub fn load(weights: &Path) -> Result<Self, NetError> {
        let sidecar = read_sidecar(weights)?;
        let bytes = std::fs::read(weights).map_err(|source| NetError::Io {
            path: weights.to_path_buf(),
            source,
        })?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| NetError::Format {
            path: weights.to_path_buf(),
            reason: e.to_string(),
        })?;
        let spec = &sidecar.model;
        let bad = |reason: String| NetError::Spec {
            path: weights.to_path_buf(),
            reason,
        };
        let mut t = Tensors {
            path: weights,
            arch: spec.arch,
            st,
            taken: HashSet::new(),
        };
        let outputs = spec.outputs();
        let layers = match spec.arch {
            Arch::Resnet51 => {
                let n = spec.layout.len();
                if n == 0 || spec.widths.len() != n || spec.channels.len() != n {
                    return Err(bad(
                        "layout, widths and channels need one entry per stage".into()
                    ));
                }
                let sizes = [&spec.layout, &spec.widths, &spec.channels];
                if sizes.iter().any(|v| v.contains(&0))
                    || [spec.stem, spec.hidden, spec.avg_pool].contains(&0)
                {
                    return Err(bad(
                        "every stage needs a block and channels; stem, hidden and avg_pool >= 1"
                            .into(),
                    ));
                }
                let (ph, pw) = resnet_pooled(spec).ok_or_else(|| {
                    bad(format!("input {}x{} is too small", spec.width, spec.height))
                })?;
                let stem = t.conv_bn("stem", 1, spec.stem, 7, 2)?;
                let mut blocks = Vec::new();
                let mut c = spec.stem;
                for stage in 0..n {
                    for b in 0..spec.layout[stage] {
                        let stride = if stage > 0 && b == 0 { 2 } else { 1 };
                        let (width, out) = (spec.widths[stage], spec.channels[stage]);
                        let i = blocks.len();
                        let name = |part: &str| format!("blocks.{i}.{part}");
                        blocks.push(Block {
                            reduce: t.conv_bn(&name("reduce"), c, width, 1, stride)?,
                            conv: t.conv_bn(&name("conv"), width, width, 3, 1)?,
                            expand: t.conv_bn(&name("expand"), width, out, 1, 1)?,
                            projection: if c != out || stride != 1 {
                                Some(t.conv_bn(&name("projection"), c, out, 1, stride)?)
                            } else {
                                None
                            },
                        });
                        c = out;
                    }
                }
                let fc_in = c * ph * pw;
                Layers::ResNet {
                    stem,
                    blocks,
                    avg_pool: spec.avg_pool,
                    fc1: t.linear("fc1", fc_in, spec.hidden)?,
                    fc2: t.linear("fc2", spec.hidden, outputs)?,
                }
            }
            Arch::Vgg16 => {
                let mut groups = Vec::new();
                let (mut c, mut i) = (1, 0);
                for (&n, &ch) in VGG_GROUPS.iter().zip(&VGG_CHANNELS) {
                    let mut g = Vec::new();
                    for _ in 0..n {
                        g.push(Conv::new(
                            (c, ch),
                            (3, 1, 1),
                            t.take(&format!("convs.{i}.weight"), &[ch, c, 3, 3])?,
                            t.take(&format!("convs.{i}.bias"), &[ch])?,
                        ));
                        c = ch;
                        i += 1;
                    }
                    groups.push(g);
                }
                Layers::Vgg {
                    groups,
                    fc1: t.linear("fc1", c * 49, VGG_HIDDEN)?,
                    fc2: t.linear("fc2", VGG_HIDDEN, VGG_HIDDEN)?,
                    fc3: t.linear("fc3", VGG_HIDDEN, outputs)?,
                }
            }
        };
        let mut left: Vec<String> =
            t.st.names()
                .into_iter()
                .filter(|n| !t.taken.contains(*n))
                .map(str::to_string)
                .collect();
        if !left.is_empty() {
            left.sort();
            left.truncate(5);
            return Err(NetError::Unexpected {
                path: weights.to_path_buf(),
                arch: spec.arch,
                names: left,
            });
        }
        Ok(Network {
            sidecar,
            layers,
            scratch: Scratch::default(),
        })
    }

    /// How this CPU runs the convolutions, for reports.
    pub fn convolutions() -> &'static str {
        match direct::isa() {
            Some(direct::Isa::Avx512) => "direct AVX-512 convolutions",
            Some(direct::Isa::Avx2) => "direct AVX2 convolutions",
            None => "im2col + GEMM",
        }
    }

    /// Input values the network takes: `width · height` (one grey channel).
    pub fn input_len(&self) -> usize {
        self.sidecar.model.width * self.sidecar.model.height
    }

    /// `input` `[height, width]` (see [`deepfly_core::model::network_input`]) → the outputs
    /// (12 box numbers, or 4 count logits).
    pub fn forward(&mut self, input: &[f32]) -> Result<Vec<f32>, NetError> {
        let spec = &self.sidecar.model;
        if input.len() != self.input_len() {
            return Err(NetError::Input {
                got: input.len(),
                want: self.input_len(),
                width: spec.width,
                height: spec.height,
            });
        }
        let hw = (spec.height, spec.width);
        let Scratch { a, b } = &mut self.scratch;
        Ok(match &self.layers {
            Layers::ResNet {
                stem,
                blocks,
                avg_pool: k,
                fc1,
                fc2,
            } => {
                let mut s = stem.forward_relu_max_pool(input, hw, a);
                let mut ch = stem.c_out;
                // `a` holds the block input, `b` its output.
                for blk in blocks {
                    s = blk.forward(a, s, b);
                    std::mem::swap(a, b);
                    ch = blk.expand.c_out;
                }
                let s = avg_pool(a, ch, s, *k, b);
                let h = fc1.forward(&b[..ch * s.0 * s.1], true);
                fc2.forward(&h, false)
            }
            Layers::Vgg {
                groups,
                fc1,
                fc2,
                fc3,
            } => {
                a.clear();
                a.extend_from_slice(input);
                let (mut s, mut ch) = (hw, 1);
                for g in groups {
                    for conv in g {
                        s = conv.forward(a, s, b, None, true);
                        std::mem::swap(a, b);
                        ch = conv.c_out;
                    }
                    s = max_pool(a, ch, s, 2, 2, 0, b);
                    std::mem::swap(a, b);
                }
                adaptive_avg_pool(a, ch, s, 7, b);
                let h = fc1.forward(b, true);
                let h = fc2.forward(&h, true);
                fc3.forward(&h, false)
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3x3 convolution by hand: one input channel 3x3 of 1..9, a kernel of ones, padding 1,
    /// bias 0.5: the centre sums all nine (45), a corner its four neighbours (1+2+4+5 = 12).
    #[test]
    fn convolution_by_hand() {
        // Both paths: the direct kernel (where the CPU has it) and im2col + GEMM.
        for gemm in [false, true] {
            let make = |stride: usize, w: f32, b: f32| {
                let c = Conv::new((1, 1), (3, stride, 1), vec![w; 9], vec![b]);
                if gemm { c.gemm_only() } else { c }
            };
            let x: Vec<f32> = (1..=9).map(|v| v as f32).collect();
            let mut out = vec![];
            let s = make(1, 1.0, 0.5).forward(&x, (3, 3), &mut out, None, false);
            assert_eq!(s, (3, 3));
            assert_eq!(out, [12.5, 21.5, 16.5, 27.5, 45.5, 33.5, 24.5, 39.5, 28.5]);
            // Stride 2: the four corners' windows.
            let s = make(2, 1.0, 0.5).forward(&x, (3, 3), &mut out, None, false);
            assert_eq!(s, (2, 2));
            assert_eq!(out, [12.5, 16.5, 24.5, 28.5]);
            // Residual and ReLU: −(1+2+4+5) + 30 = 18 at the corner, −45 + 30 → 0 at the
            // centre.
            let res = vec![30.0; 9];
            make(1, -1.0, 0.0).forward(&x, (3, 3), &mut out, Some(&res), true);
            assert_eq!(out[0], 18.0);
            assert_eq!(out[4], 0.0);
        }
    }

    /// The fused stem (convolution, ReLU, 3x3/2 max pool in bands) equals the three steps
    /// one after the other, on odd sizes where the bands and the borders do not line up.
    #[test]
    fn fused_stem_equals_conv_relu_pool() {
        let mut seed = 7u32;
        let mut rnd = || {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let conv = Conv::new(
            (2, 5),
            (7, 2, 3),
            (0..5 * 2 * 49).map(|_| rnd()).collect(),
            (0..5).map(|_| rnd()).collect(),
        );
        // Convolution outputs 23x31 (odd width) and 23x32 (even); direct kernel and GEMM.
        for ((h, w), (ph, pw), gemm) in [
            ((45, 61), (12, 16), false),
            ((45, 63), (12, 16), false),
            ((45, 61), (12, 16), true),
        ] {
            let conv = if gemm {
                conv.clone().gemm_only()
            } else {
                conv.clone()
            };
            let x: Vec<f32> = (0..2 * h * w).map(|_| rnd()).collect();
            let (mut full, mut pooled, mut fused) = (vec![], vec![], vec![]);
            let s = conv.forward(&x, (h, w), &mut full, None, true);
            let p = max_pool(&full, 5, s, 3, 2, 1, &mut pooled);
            assert_eq!(conv.forward_relu_max_pool(&x, (h, w), &mut fused), p);
            assert_eq!(p, (ph, pw));
            assert_eq!(fused.len(), pooled.len());
            for (a, b) in fused.iter().zip(&pooled) {
                assert!((a - b).abs() < 1e-6, "{a} {b}");
            }
            assert!(fused.iter().any(|&v| v > 0.0));
        }
    }

    /// Both paths — the direct kernel (blocks of 8 output channels, tiles of 48 pixels
    /// across row ends: 11 channels and 13x17 maps leave partial ones) and im2col + GEMM —
    /// equal the convolution's definition (six nested loops) for strided, padded kernels, on
    /// odd sizes; shapes the direct kernel does not take (padding other than "same") fall
    /// back to GEMM.
    #[test]
    fn convolution_equals_its_definition() {
        let mut seed = 11u32;
        let mut rnd = || {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let shapes = [
            (3, 2, 1),
            (7, 2, 3),
            (3, 1, 1),
            (1, 2, 0),
            (1, 1, 0),
            (5, 1, 2),
            (3, 1, 0),
        ];
        for ((k, s, p), gemm) in shapes.into_iter().flat_map(|t| [(t, false), (t, true)]) {
            let (c_in, c_out, h, w) = (3, 11, 13, 17);
            let conv = Conv::new(
                (c_in, c_out),
                (k, s, p),
                (0..c_out * c_in * k * k).map(|_| rnd()).collect(),
                (0..c_out).map(|_| rnd()).collect(),
            );
            assert_eq!(
                conv.direct.is_some(),
                direct::available() && 2 * p + 1 == k,
                "k{k} s{s} p{p}"
            );
            let conv = if gemm { conv.gemm_only() } else { conv };
            let x: Vec<f32> = (0..c_in * h * w).map(|_| rnd()).collect();
            let mut out = vec![];
            let (oh, ow) = conv.forward(&x, (h, w), &mut out, None, false);
            assert_eq!((oh, ow), ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1));
            for co in 0..c_out {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut v = conv.b[co];
                        for ci in 0..c_in {
                            for i in 0..k {
                                for j in 0..k {
                                    let (iy, ix) = (
                                        (oy * s + i) as isize - p as isize,
                                        (ox * s + j) as isize - p as isize,
                                    );
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w
                                    {
                                        v += conv.w[((co * c_in + ci) * k + i) * k + j]
                                            * x[(ci * h + iy as usize) * w + ix as usize];
                                    }
                                }
                            }
                        }
                        let got = out[(co * oh + oy) * ow + ox];
                        assert!(
                            (got - v).abs() < 1e-5,
                            "k{k} s{s} p{p} at {co},{oy},{ox}: {got} vs {v}"
                        );
                    }
                }
            }
        }
    }

    /// The fused bottleneck (bands with a halo) equals its four convolutions run one after
    /// the other over whole maps: identity shortcut at stride 1, projection at stride 2, on
    /// sizes where bands and borders do not line up.
    #[test]
    fn fused_block_equals_its_layers() {
        let mut seed = 3u32;
        let mut rnd = || {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let mut conv = |c_in: usize, c_out: usize, k: usize, stride: usize| {
            Conv::new(
                (c_in, c_out),
                (k, stride, k / 2),
                (0..c_out * c_in * k * k).map(|_| rnd()).collect(),
                (0..c_out).map(|_| rnd() * 0.2).collect(),
            )
        };
        let cases = [(8, 4, 8, 1), (6, 4, 10, 2), (8, 4, 8, 1), (6, 4, 10, 2)];
        for (i, (c, wid, out, stride)) in cases.into_iter().enumerate() {
            // The direct kernels, then GEMM.
            let path = |c: Conv| if i >= 2 { c.gemm_only() } else { c };
            let blk = Block {
                reduce: path(conv(c, wid, 1, stride)),
                conv: path(conv(wid, wid, 3, 1)),
                expand: path(conv(wid, out, 1, 1)),
                projection: (stride != 1 || c != out).then(|| path(conv(c, out, 1, stride))),
            };
            let (h, w) = (37, 23);
            let x: Vec<f32> = (0..c * h * w)
                .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
                .collect();
            let (mut r, mut m, mut p, mut want, mut got) = (vec![], vec![], vec![], vec![], vec![]);
            let s = blk.reduce.forward(&x, (h, w), &mut r, None, true);
            blk.conv.forward(&r, s, &mut m, None, true);
            let short: &[f32] = match &blk.projection {
                Some(pr) => {
                    pr.forward(&x, (h, w), &mut p, None, false);
                    &p
                }
                None => &x,
            };
            let s2 = blk.expand.forward(&m, s, &mut want, Some(short), true);
            assert_eq!(blk.forward(&x, (h, w), &mut got), s2);
            assert_eq!(got.len(), want.len());
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < 1e-5, "stride {stride}: {a} vs {b}");
            }
            assert!(got.iter().any(|&v| v > 0.0) && got.contains(&0.0));
        }
    }

    /// Pools by hand on a 4x4 ramp 0..16.
    #[test]
    fn pools_by_hand() {
        let x: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let mut out = vec![];
        // 3x3 / 2, padding 1: windows clipped at the border; maxima 5, 7, 13, 15.
        assert_eq!(max_pool(&x, 1, (4, 4), 3, 2, 1, &mut out), (2, 2));
        assert_eq!(out, [5.0, 7.0, 13.0, 15.0]);
        // 2x2 average, stride 1: (0+1+4+5)/4 = 2.5 …
        assert_eq!(avg_pool(&x, 1, (4, 4), 2, &mut out), (3, 3));
        assert_eq!(out[0], 2.5);
        assert_eq!(out[8], 12.5);
        // Adaptive to 7x7 from 4x4: cell 0 spans rows 0..1, cell 1 rows 0..2 …
        adaptive_avg_pool(&x, 1, (4, 4), 7, &mut out);
        assert_eq!(out.len(), 49);
        assert_eq!(out[0], 0.0);
        assert_eq!(out[1], 0.5);
        assert_eq!(out[48], 15.0);
    }
}
