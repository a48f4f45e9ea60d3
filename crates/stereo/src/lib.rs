//! deepfly-stereo: a translation pair → dense disparity (paper §3.1).
//!
//! Census 9x7 matching cost, semi-global aggregation over 8 paths (Hirschmüller 2008),
//! coarse to fine (half size over the whole range, then full size over a 32-disparity band per
//! pixel; module `band`), winner-take-all with sub-pixel refinement and a uniqueness test,
//! left-right consistency, speckle removal, filling of every rejected pixel so the map is
//! dense — the network needs a value at every pixel — and an image-guided weighted median
//! that puts depth edges on image edges.

pub mod band;
pub mod census;
pub mod eval;
pub mod features;
mod mem;
pub mod post;
pub mod rectify;
pub mod refine;
pub mod sgm;

use deepfly_core::FrameSize;
use deepfly_core::disparity::{DisparityMap, NormaliseConfig, normalise};
use image::GrayImage;
use multiversion::multiversion;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Dense matching settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SgmConfig {
    /// Disparities searched: 0 .. max_disparity − 1 pixels (64 for 640x368, paper setting).
    pub max_disparity: usize,
    /// Penalty for a ±1 px disparity change between neighbours (census cost units, 0–62).
    pub p1: u16,
    /// Penalty for a larger jump.
    pub p2: u16,
    /// Edge-aware P2: across an intensity step ΔI the penalty is max(P1, P2·γ/(γ+|ΔI|));
    /// 0 = constant P2.
    pub p2_gamma: u16,
    /// Reject a match unless the best cost beats the best non-neighbouring disparity by this
    /// fraction; 0 = keep every match (the default: with the weighted median, ambiguous
    /// matches do better kept than filled — shared scenes' bad-2 2.76 % at 0.05, 2.64 % at 0).
    /// The margin is the `confidence` either way.
    pub uniqueness: f32,
    /// Left-right check tolerance, pixels.
    pub lr_tolerance: f32,
    /// Connected regions smaller than this (pixels) are removed as speckles; 0 = off.
    pub speckle_size: usize,
    /// Neighbours within this many pixels of disparity belong to one region.
    pub speckle_diff: f32,
    /// Apply a 3x3 median after filling (superseded by `weighted_median`; off by default).
    pub median: bool,
    /// Image-guided weighted median after filling (`post::weighted_median`): moves disparity
    /// edges onto image edges, undoing the fattening of the census window. At both levels of
    /// the coarse-to-fine scheme.
    pub weighted_median: bool,
    /// Intensity scale of its weights, grey levels: a neighbour weighs 1 / (1 + (ΔI/σ)²).
    pub wm_sigma: f32,
    /// Slanted-plane refinement over superpixels (module `refine`).
    pub refine: bool,
    /// Superpixel side for the refinement, pixels.
    pub segment_px: u32,
    /// Coarse to fine (module `band`): match at half resolution, then at full resolution
    /// over a band of 32 disparities around the coarse estimate. Used when the range has at
    /// least 32 disparities and the image is at least 64 pixels on each side.
    pub pyramid: bool,
    /// Paths of the full-size level of `pyramid`: 8 (Hirschmüller's eight, as every other
    /// level and single-level matching use) or 4 (horizontal and vertical only: the coarse
    /// level's 8 paths have already placed the band; on the shared scenes bad-2 2.661 %
    /// against 2.643 %, and the full-size aggregation about a third faster).
    pub fine_paths: usize,
}

impl SgmConfig {
    /// This config with the fields of a JSON object replaced (`{"p2": 100, "fine_paths": 4}`:
    /// parameter studies in the examples and the bench). Unknown fields, values of the wrong
    /// type and refused values are errors naming them.
    pub fn with_overrides(&self, json: &str) -> Result<SgmConfig, StereoError> {
        let bad = |e: serde_json::Error| StereoError::Config(format!("overrides {json}: {e}"));
        let fields: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(json).map_err(bad)?;
        let mut v = serde_json::to_value(self).map_err(bad)?;
        for (k, x) in fields {
            v[k] = x;
        }
        let cfg: SgmConfig = serde_json::from_value(v).map_err(bad)?;
        check_config(&cfg)?;
        Ok(cfg)
    }
}

impl Default for SgmConfig {
    fn default() -> Self {
        Self {
            max_disparity: 64,
            p1: 10,
            p2: 120,
            p2_gamma: 16,
            uniqueness: 0.0,
            lr_tolerance: 1.0,
            speckle_size: 100,
            speckle_diff: 1.0,
            median: false,
            weighted_median: true,
            wm_sigma: 20.0,
            refine: false,
            segment_px: 16,
            pyramid: true,
            fine_paths: 8,
        }
    }
}

/// Why a pair cannot be matched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StereoError {
    #[error("left image is {left}, right image is {right}: a pair must have one size")]
    SizeMismatch { left: FrameSize, right: FrameSize },
    #[error("image is {size}; matching needs at least {min}x{min} pixels")]
    TooSmall { size: FrameSize, min: u32 },
    #[error(
        "{which} image has no texture (intensity spread {spread:.2} grey levels): nothing to match"
    )]
    NoTexture { which: &'static str, spread: f32 },
    #[error("bad stereo setting: {0}")]
    Config(String),
}

/// Time per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Timings {
    pub census_ms: f64,
    pub cost_ms: f64,
    pub aggregate_ms: f64,
    /// Winner-take-all (0 where it runs inside the aggregation, as on the band path).
    pub wta_ms: f64,
    /// All of the following: LR check, speckles, filling, refinement, median.
    pub post_ms: f64,
    pub lr_speckle_ms: f64,
    pub fill_ms: f64,
    pub refine_ms: f64,
    /// The 3x3 median and the weighted median.
    pub median_ms: f64,
    /// The half-resolution match (coarse to fine only; 0 otherwise).
    pub coarse_ms: f64,
    /// The whole call of [`Matcher::run`], its input checks (sizes, texture) included.
    pub total_ms: f64,
}

/// What dense matching returns.
#[derive(Debug, Clone)]
pub struct StereoOutput {
    /// Dense disparity of the left view, pixels (every pixel has a value).
    pub disparity: DisparityMap,
    /// Per pixel: 0 where the value was filled in, else the match's uniqueness margin in (0, 1].
    pub confidence: Vec<f32>,
    /// Fraction of pixels matched (not filled), before filling.
    pub matched_fraction: f32,
    pub timings: Timings,
}

impl StereoOutput {
    /// The 0–255 map the network sees (deepfly-core's normalisation).
    pub fn grey(&self, cfg: &NormaliseConfig) -> GrayImage {
        normalise(&self.disparity, cfg)
    }
}

/// Why a translation pair gives no map.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PairError {
    /// The manoeuvre failed or the frames cannot be rectified (paper Table 1, failure (1)).
    #[error("rectification failed")]
    Rectify(#[from] rectify::RectifyError),
    #[error(transparent)]
    Stereo(#[from] StereoError),
}

/// A translation pair turned into a map.
#[derive(Debug, Clone)]
pub struct PairOutput {
    /// The rectified views (left first, whichever frame that was).
    pub rectified: rectify::Rectified,
    /// Dense disparity of the rectified left view.
    pub stereo: StereoOutput,
    /// Rectification time, milliseconds.
    pub rectify_ms: f64,
}

/// The whole of §3.1: frames `a` and `b` of a sideways manoeuvre → motion estimate →
/// rectified pair → dense disparity of the left view.
pub fn translation_pair(
    a: &GrayImage,
    b: &GrayImage,
    k: &deepfly_core::waypoint::Intrinsics,
    rect: &rectify::RectifyConfig,
    sgm: &SgmConfig,
) -> Result<PairOutput, PairError> {
    let t0 = Instant::now();
    let rectified = rectify::rectify(a, b, k, rect)?;
    let rectify_ms = t0.elapsed().as_secs_f64() * 1e3;
    let stereo = match_rectified(&rectified.left, &rectified.right, sgm)?;
    Ok(PairOutput {
        rectified,
        stereo,
        rectify_ms,
    })
}

pub(crate) use deepfly_core::scratch::with_scratch;

/// Smallest image side accepted.
pub const MIN_SIDE: u32 = 16;

/// Standard deviation of the intensities, from exact integer sums (one pass).
fn spread(img: &GrayImage) -> f32 {
    let px = img.as_raw();
    let n = px.len() as f64;
    let (s, s2) = sums(px);
    let mean = s as f64 / n;
    (s2 as f64 / n - mean * mean).max(0.0).sqrt() as f32
}

/// The sum and the sum of squares of `px`. Built for AVX-512 and AVX2 (the baseline SSE2
/// version took 0.2 ms a frame, both images at both levels of the pyramid).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn sums(px: &[u8]) -> (u64, u64) {
    // Chunks of 4096: u32 sums of squares cannot overflow (4096 · 255² < 2³²).
    px.chunks(4096).fold((0u64, 0u64), |(s, s2), c| {
        let (a, b) = c.iter().fold((0u32, 0u32), |(a, b), &v| {
            let v = v as u32;
            (a + v, b + v * v)
        });
        (s + a as u64, s2 + b as u64)
    })
}

/// Checks a pair before matching.
pub fn check_pair(left: &GrayImage, right: &GrayImage) -> Result<(), StereoError> {
    let (l, r) = (
        FrameSize::new(left.width(), left.height()),
        FrameSize::new(right.width(), right.height()),
    );
    if l != r {
        return Err(StereoError::SizeMismatch { left: l, right: r });
    }
    if l.width < MIN_SIDE || l.height < MIN_SIDE {
        return Err(StereoError::TooSmall {
            size: l,
            min: MIN_SIDE,
        });
    }
    let (sl, sr) = rayon::join(|| spread(left), || spread(right));
    for (which, s) in [("left", sl), ("right", sr)] {
        if s < 1.0 {
            return Err(StereoError::NoTexture { which, spread: s });
        }
    }
    Ok(())
}

fn check_config(cfg: &SgmConfig) -> Result<(), StereoError> {
    if cfg.max_disparity < 2 || cfg.max_disparity > 1024 {
        return Err(StereoError::Config(format!(
            "max_disparity must be in 2..=1024, got {}",
            cfg.max_disparity
        )));
    }
    if !(cfg.wm_sigma.is_finite() && cfg.wm_sigma > 0.0) {
        return Err(StereoError::Config(format!(
            "wm_sigma must be a positive number of grey levels, got {}",
            cfg.wm_sigma
        )));
    }
    if cfg.fine_paths != 8 && cfg.fine_paths != 4 {
        return Err(StereoError::Config(format!(
            "fine_paths must be 8 or 4, got {}",
            cfg.fine_paths
        )));
    }
    if cfg.p1 == 0 || cfg.p2 < cfg.p1 || cfg.p2 > sgm::MAX_P2 {
        return Err(StereoError::Config(format!(
            "need 0 < p1 <= p2 <= 190 (path costs are u8), got p1 {} p2 {}",
            cfg.p1, cfg.p2
        )));
    }
    Ok(())
}

/// Dense matching with its working memory kept between calls. The volumes (about 30 MB at
/// 640x368x64 coarse to fine, 75 MB over the full range) are allocated once: on these machines
/// touching fresh memory costs more than the matching, so a flight loop keeps one `Matcher`.
#[derive(Debug, Clone)]
pub struct Matcher {
    cfg: SgmConfig,
    census_l: Vec<u64>,
    census_r: Vec<u64>,
    cost: Vec<u8>,
    fwd: Vec<u16>,
    bwd: Vec<u16>,
    wta: post::Wta,
    /// Band offsets (coarse to fine).
    offsets: Vec<u16>,
    /// The banded passes' states and P2 maps, kept between calls.
    pass_memory: band::PassMemory,
    /// Working copies of the map and the occlusion mask.
    disp: Vec<f32>,
    occluded: Vec<bool>,
    /// The 3x3 median's output when the weighted median follows.
    smoothed: Vec<f32>,
    /// The half-resolution matcher (coarse to fine), made on first use.
    coarse: Option<Box<Matcher>>,
    /// Its last dense map and width.
    coarse_disp: Vec<f32>,
    coarse_conf: Vec<f32>,
    coarse_w: usize,
    coarse_range: band::Extremes,
}

impl Matcher {
    pub fn new(cfg: SgmConfig) -> Result<Self, StereoError> {
        check_config(&cfg)?;
        Ok(Self {
            cfg,
            census_l: Vec::new(),
            census_r: Vec::new(),
            cost: Vec::new(),
            fwd: Vec::new(),
            bwd: Vec::new(),
            wta: post::Wta::default(),
            offsets: Vec::new(),
            pass_memory: band::PassMemory::default(),
            disp: Vec::new(),
            occluded: Vec::new(),
            smoothed: Vec::new(),
            coarse: None,
            coarse_disp: Vec::new(),
            coarse_conf: Vec::new(),
            coarse_w: 0,
            coarse_range: band::Extremes::default(),
        })
    }

    pub fn config(&self) -> &SgmConfig {
        &self.cfg
    }

    /// Dense disparity of the left view of a rectified pair (the right camera is displaced to
    /// the right, so a point at column x in the left image is at x − d in the right one).
    pub fn run(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<StereoOutput, StereoError> {
        // Called from outside rayon's pool, the whole match moves into it once: each of the
        // stages' parallel loops would otherwise hand its work to the pool and block until
        // woken (a futex round trip, and the workers' sleep, per loop).
        let t0 = Instant::now();
        let mut out = if rayon::current_thread_index().is_none() {
            let done = AtomicBool::new(false);
            rayon::scope(|scope| {
                if rayon::current_num_threads() > 1 {
                    // A helper that takes the match's work as it appears and does not sleep
                    // while the match runs (see `help_until`): between the stages' short
                    // parallel loops an idle worker went to sleep, and each loop then began
                    // on one thread while the other was woken (sampled every 2 ms through a
                    // 640x368 match on two threads, a worker slept in half the samples, with
                    // the helper in a sixth; the match 5-7 % faster by turns).
                    scope.spawn(|_| help_until(&done));
                }
                // Set when the match ends, a panic's unwinding included (the scope waits for
                // the helper).
                let _stop = SetOnDrop(&done);
                self.run_in_pool(left, right)
            })
        } else {
            self.run_in_pool(left, right)
        }?;
        // The whole call: the input checks and the move into the pool as well.
        out.timings.total_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(out)
    }

    fn run_in_pool(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<StereoOutput, StereoError> {
        check_pair(left, right)?;
        let cfg = self.cfg;
        let (w, h) = (left.width() as usize, left.height() as usize);
        let dc = cfg.max_disparity.min(w);
        let dims = sgm::Dims { w, h, d: dc };
        let pen = sgm::Penalties {
            p1: cfg.p1,
            p2: cfg.p2,
            p2_gamma: cfg.p2_gamma,
        };
        let banded = cfg.pyramid && dc >= 2 * band::K && w >= 64 && h >= 64;
        // A range of exactly one band (the coarse level at 64 disparities) runs on the band
        // kernels with every band starting at 0: the same costs and the same result as the
        // full-range code, with the faster fused passes.
        let one_band = !banded && dc == band::K;
        if one_band {
            self.offsets.clear();
            self.offsets.resize(w * h, 0);
        }
        let band_path = banded || one_band;
        let mut t = Timings::default();
        let ms = |a: Instant| a.elapsed().as_secs_f64() * 1e3;
        let t0 = Instant::now();
        // (Running the full-size census beside the coarse level measured no faster here.)
        let (cl, cr) = (&mut self.census_l, &mut self.census_r);
        let mut census = move || {
            let t1 = Instant::now();
            rayon::join(
                || census::census_into(left, cl),
                || census::census_into(right, cr),
            );
            ms(t1)
        };
        if banded {
            // Coarse level — the same matcher at half size over half the range.
            let coarse = self.coarse.get_or_insert_with(|| {
                Box::new(
                    Matcher::new(SgmConfig {
                        max_disparity: dc.div_ceil(2),
                        speckle_size: cfg.speckle_size / 4,
                        pyramid: false,
                        fine_paths: 8,
                        refine: false,
                        ..cfg
                    })
                    .expect("a valid config stays valid at half range"),
                )
            });
            let (lc, rc) = rayon::join(|| band::downsample2(left), || band::downsample2(right));
            let c = coarse.run(&lc, &rc)?;
            self.coarse_range
                .compute(&c.disparity.data, lc.width() as usize);
            let range = &self.coarse_range;
            band::offsets_from(&c.disparity.data, range, &lc, left, dc, &mut self.offsets);
            self.coarse_conf = c.confidence;
            self.coarse_disp = c.disparity.data;
            self.coarse_w = lc.width() as usize;
            t.coarse_ms = ms(t0);
        }
        t.census_ms = census();
        let t2 = Instant::now();
        if band_path {
            band::cost_volume_into(
                &self.census_l,
                &self.census_r,
                &self.offsets,
                w,
                census::MAX_COST,
                &mut self.cost,
            );
        } else {
            census::cost_volume_into(&self.census_l, &self.census_r, w, dc, &mut self.cost);
        }
        t.cost_ms = ms(t2);
        let t3 = Instant::now();
        if band_path {
            // Aggregation and WTA in one (band::aggregate_wta); timed as aggregation.
            let input = band::PassInput {
                cost: &self.cost,
                off: &self.offsets,
                guide: left.as_raw(),
                dims,
                pen,
                // Four paths only at the full-size level of the pyramid.
                diagonals: !banded || cfg.fine_paths == 8,
            };
            band::aggregate_wta_with(
                &input,
                cfg.uniqueness,
                &mut self.fwd,
                &mut self.wta,
                &mut self.pass_memory,
            );
        } else {
            sgm::aggregate_into(
                &self.cost,
                left.as_raw(),
                dims,
                pen,
                &mut self.fwd,
                &mut self.bwd,
            );
        }
        t.aggregate_ms = ms(t3);
        let t4 = Instant::now();
        if !band_path {
            post::winner_take_all_into(
                &self.fwd,
                &self.bwd,
                w,
                h,
                dc,
                cfg.uniqueness,
                &mut self.wta,
            );
        }
        t.wta_ms = ms(t4);
        let t5 = Instant::now();
        // The left map becomes the working copy (no copy made: the next WTA rewrites every
        // value of the buffer it gets back).
        std::mem::swap(&mut self.disp, &mut self.wta.left);
        let disp = &mut self.disp;
        let occluded = &mut self.occluded;
        post::left_right_check_into(disp, &self.wta.right, w, cfg.lr_tolerance, occluded);
        post::remove_speckles(disp, w, h, cfg.speckle_size, cfg.speckle_diff);
        let (confidence, matched) = confidence_of(disp, &self.wta.margin, w);
        let matched_mask: Vec<bool> = if cfg.refine {
            disp.iter().map(|d| !d.is_nan()).collect()
        } else {
            Vec::new()
        };
        t.lr_speckle_ms = ms(t5);
        let t6 = Instant::now();
        if banded {
            band::fill_from_coarse_with(
                disp,
                occluded,
                w,
                &self.coarse_disp,
                &self.coarse_range,
                &self.coarse_conf,
                self.coarse_w,
                1.0,
            );
        }
        post::fill(disp, occluded, w, h);
        t.fill_ms = ms(t6);
        let t7 = Instant::now();
        if cfg.refine {
            let (labels, n) = refine::slic(left, cfg.segment_px, 10.0, 5);
            refine::refine_with_planes(
                disp,
                &matched_mask,
                &labels,
                n,
                w,
                (dc - 1) as f32,
                30,
                0.6,
            );
        }
        t.refine_ms = ms(t7);
        let t8 = Instant::now();
        // The map handed out is the only fresh allocation, besides the confidence.
        let mut out = vec![0.0f32; w * h];
        match (cfg.median, cfg.weighted_median) {
            (true, true) => {
                // Every value is written by the median.
                self.smoothed.resize(w * h, 0.0);
                post::median3_into(disp, w, h, &mut self.smoothed);
                post::weighted_median(&self.smoothed, left.as_raw(), w, h, cfg.wm_sigma, &mut out);
            }
            (true, false) => post::median3_into(disp, w, h, &mut out),
            (false, true) => {
                post::weighted_median(disp, left.as_raw(), w, h, cfg.wm_sigma, &mut out)
            }
            (false, false) => out.copy_from_slice(disp),
        }
        let disp = out;
        t.median_ms = ms(t8);
        t.post_ms = ms(t5);
        t.total_ms = ms(t0);
        Ok(StereoOutput {
            disparity: DisparityMap::new(FrameSize::new(w as u32, h as u32), disp)
                .expect("w*h values"),
            confidence,
            matched_fraction: matched as f32 / (w * h) as f32,
            timings: t,
        })
    }
}

/// Runs the pool's pending jobs on this worker, spinning between them instead of sleeping,
/// until `done` or until nothing has come for [`HELP_IDLE`]: what a rayon worker waiting in a
/// join does (it runs others' jobs meanwhile), without the sleep it falls into after a few
/// dozen idle rounds, and so without the wake-up (a futex call, and on a virtual machine a
/// halted vCPU's) that every parallel loop after such a sleep began with. The idle limit keeps
/// it from blocking forever where it runs nested above a job that `done` waits for (possible
/// when several threads outside the pool match at once): it then returns, as a worker would
/// sleep, after at most that long.
fn help_until(done: &AtomicBool) {
    let mut last = Instant::now();
    while !done.load(Ordering::Acquire) {
        if rayon::yield_now() == Some(rayon::Yield::Executed) {
            last = Instant::now();
        } else if last.elapsed() > HELP_IDLE {
            return;
        } else {
            std::hint::spin_loop();
        }
    }
}

/// How long [`help_until`] waits for work: longer than the gaps between a match's parallel
/// loops (microseconds), short against a frame.
const HELP_IDLE: std::time::Duration = std::time::Duration::from_micros(500);

/// Sets its flag when dropped.
struct SetOnDrop<'a>(&'a AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// The confidence of each pixel (its uniqueness margin clamped to 1e-3 ..= 1, 0 without an
/// estimate) and the number of pixels with one, in one parallel pass over rows of `w` whose
/// loops vectorise (a collected parallel iterator and a count took 0.24 ms a frame at
/// 640x368 on one thread, four times this).
fn confidence_of(disp: &[f32], margin: &[f32], w: usize) -> (Vec<f32>, usize) {
    let n = disp.len();
    assert!(margin.len() == n && w > 0);
    let mut out = Vec::with_capacity(n);
    let matched = out.spare_capacity_mut()[..n]
        .par_chunks_mut(w)
        .zip(disp.par_chunks(w).zip(margin.par_chunks(w)))
        .map(|(o, (d, m))| confidence_row(o, d, m))
        .sum();
    // SAFETY: every one of the n values was written above (the chunks cover 0 .. n).
    unsafe { out.set_len(n) };
    (out, matched)
}

/// One row of [`confidence_of`]; returns the row's count of estimates.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn confidence_row(out: &mut [std::mem::MaybeUninit<f32>], d: &[f32], m: &[f32]) -> usize {
    let mut count = 0u32;
    for ((o, &d), &m) in out.iter_mut().zip(d).zip(m) {
        let found = !d.is_nan();
        o.write(if found { m.clamp(1e-3, 1.0) } else { 0.0 });
        count += found as u32;
    }
    count as usize
}

/// One-off dense matching of a rectified pair (see [`Matcher::run`]; keep a [`Matcher`] when
/// matching many pairs).
pub fn match_rectified(
    left: &GrayImage,
    right: &GrayImage,
    cfg: &SgmConfig,
) -> Result<StereoOutput, StereoError> {
    thread_local! {
        /// The last matcher this thread used: its ~30 MB of working memory would otherwise
        /// be allocated and page-faulted in again on every call (a third of a frame's time).
        static KEPT: std::cell::RefCell<Option<Matcher>> = const { std::cell::RefCell::new(None) };
    }
    // Taken out for the call, not borrowed across it (see `with_scratch`).
    let kept = KEPT
        .with_borrow_mut(Option::take)
        .filter(|m| m.config() == cfg);
    let mut m = match kept {
        Some(m) => m,
        None => Matcher::new(*cfg)?,
    };
    let out = m.run(left, right);
    KEPT.with_borrow_mut(|slot| *slot = Some(m));
    out
}
