//! One synthetic sample from a seed: a world, a camera pose in it, the sideways manoeuvre,
//! both rendered frames and the true depth of the left view. Dataset writing (stereo,
//! normalisation, labels, files) is `dftrain data synth`, on top of this.

use crate::geom::V3;
use crate::manoeuvre::{ManoeuvreConfig, Motion, manoeuvre};
use crate::render::{Camera, Frame, Lighting, Pose, render};
use crate::world::{Env, World};
use crate::{LabelConfig, SimError};
use deepfly_core::FrameSize;
use deepfly_core::waypoint::Intrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Odds of each lighting condition (relative weights; need not sum to 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LightingMix {
    pub normal: f32,
    pub dark: f32,
    pub overexposed: f32,
    pub backlit: f32,
}

impl Default for LightingMix {
    fn default() -> Self {
        Self {
            normal: 0.7,
            dark: 0.1,
            overexposed: 0.1,
            backlit: 0.1,
        }
    }
}

impl LightingMix {
    fn weights(&self) -> [(Lighting, f32); 4] {
        [
            (Lighting::Normal, self.normal),
            (Lighting::Dark, self.dark),
            (Lighting::Overexposed, self.overexposed),
            (Lighting::Backlit, self.backlit),
        ]
    }

    fn draw(&self, rng: &mut ChaCha8Rng) -> Lighting {
        let w = self.weights();
        let total: f32 = w.iter().map(|x| x.1).sum();
        let mut r = rng.random_range(0.0..total);
        for (l, p) in w {
            if r < p {
                return l;
            }
            r -= p;
        }
        Lighting::Normal
    }
}

/// Everything that decides a synthetic sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthConfig {
    /// Environments, used in turn (sample i gets `envs[i % len]`).
    pub envs: Vec<Env>,
    pub lighting: LightingMix,
    /// The camera (default: the Bebop 1 at 640x368).
    pub intrinsics: Intrinsics,
    pub manoeuvre: ManoeuvreConfig,
    pub label: LabelConfig,
    /// The camera is placed up to this far ahead of the world's start, metres.
    pub advance_m: f64,
    /// Heading spread around the world's start heading, degrees (uniform ±).
    pub yaw_deg: f64,
    /// Nose up/down spread, degrees (uniform ±).
    pub pitch_deg: f64,
    /// Nearest surface allowed to the camera at either end of the manoeuvre, metres.
    pub clearance_m: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            envs: Env::ALL.to_vec(),
            lighting: LightingMix::default(),
            intrinsics: Intrinsics::BEBOP1,
            manoeuvre: ManoeuvreConfig::default(),
            label: LabelConfig::default(),
            advance_m: 6.0,
            yaw_deg: 25.0,
            pitch_deg: 3.0,
            clearance_m: 0.4,
        }
    }
}

impl SynthConfig {
    /// Checks everything a user may have got wrong; the message names the setting.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.envs.is_empty() {
            return Err(SimError::Config("envs: at least one environment".into()));
        }
        check_intrinsics(&self.intrinsics)?;
        self.manoeuvre.validate().map_err(SimError::Config)?;
        self.label.validate().map_err(SimError::Config)?;
        let w = self.lighting.weights();
        if w.iter().any(|x| !(x.1.is_finite() && x.1 >= 0.0))
            || w.iter().map(|x| x.1).sum::<f32>() <= 0.0
        {
            return Err(SimError::Config(
                "lighting: weights must be >= 0 and not all 0".into(),
            ));
        }
        for (k, v) in [
            ("advance_m", self.advance_m),
            ("yaw_deg", self.yaw_deg),
            ("pitch_deg", self.pitch_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::Config(format!(
                    "{k} must be finite and >= 0, got {v}"
                )));
            }
        }
        if !(self.clearance_m.is_finite() && self.clearance_m >= 0.0) {
            return Err(SimError::Config(format!(
                "clearance_m must be finite and >= 0, got {}",
                self.clearance_m
            )));
        }
        Ok(())
    }
}

/// Rejects intrinsics no camera has.
pub fn check_intrinsics(k: &Intrinsics) -> Result<(), SimError> {
    let FrameSize { width, height } = k.size;
    if width < 16 || height < 16 || width > 8192 || height > 8192 {
        return Err(SimError::Intrinsics(format!(
            "image size {width}x{height} (need 16..=8192 on each side)"
        )));
    }
    for (n, v) in [("fx", k.fx), ("fy", k.fy)] {
        if !(v.is_finite() && v > 1.0) {
            return Err(SimError::Intrinsics(format!(
                "{n} = {v} (need a focal length > 1 px)"
            )));
        }
    }
    for (n, v, lim) in [("cx", k.cx, width as f64), ("cy", k.cy, height as f64)] {
        if !(v.is_finite() && v >= 0.0 && v <= lim) {
            return Err(SimError::Intrinsics(format!(
                "{n} = {v} lies outside the {width}x{height} image"
            )));
        }
    }
    Ok(())
}

/// A rendered manoeuvre.
#[derive(Debug, Clone)]
pub struct Scene {
    pub env: Env,
    pub lighting: Lighting,
    pub world_seed: u64,
    /// Frame A (taken first) and frame B (after the slide).
    pub pose_a: Pose,
    pub pose_b: Pose,
    pub motion: Motion,
    pub a: Frame,
    pub b: Frame,
    /// Attempts needed to find a pose with clearance.
    pub attempts: u32,
}

impl Scene {
    /// The left view of the pair: B after a slide to the left, else A.
    pub fn left(&self) -> &Frame {
        if self.motion.translation_cam[0] < 0.0 {
            &self.b
        } else {
            &self.a
        }
    }

    /// True disparity of the left view for the actual baseline.
    pub fn true_disparity(&self, k: &Intrinsics) -> deepfly_core::disparity::DisparityMap {
        self.left().disparity(k.fx, self.motion.baseline_m)
    }

    /// What a dataset records of the sample (per-sample provenance).
    pub fn provenance(&self, index: u64) -> SceneRecord {
        SceneRecord {
            index,
            env: self.env,
            lighting: self.lighting,
            world_seed: self.world_seed,
            pose_a: self.pose_a,
            pose_b: self.pose_b,
            motion: self.motion,
        }
    }
}

/// Per-sample provenance as written next to a synthetic sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    pub index: u64,
    pub env: Env,
    pub lighting: Lighting,
    pub world_seed: u64,
    pub pose_a: Pose,
    pub pose_b: Pose,
    pub motion: Motion,
}

/// Mixes a dataset seed and an index into a sample seed (SplitMix64 finaliser).
pub fn sample_seed(seed: u64, index: u64, attempt: u32) -> u64 {
    let mut z = seed
        ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (attempt as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Renders sample `index` of a set seeded `seed`; `attempt` > 0 draws a fresh scene for the
/// same index (after a failed stereo pair, say). The same arguments give the same bytes.
pub fn scene(cfg: &SynthConfig, seed: u64, index: u64, attempt: u32) -> Result<Scene, SimError> {
    cfg.validate()?;
    let s = sample_seed(seed, index, attempt);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let env = cfg.envs[(index % cfg.envs.len() as u64) as usize];
    let world_seed = rng.random::<u64>();
    let world = World::generate(env, world_seed);
    let lighting = cfg.lighting.draw(&mut rng);
    let (start, heading) = world.start;
    let mut tries = 0;
    let (pose_a, pose_b, motion) = loop {
        tries += 1;
        let adv = rng.random_range(0.0..=cfg.advance_m);
        let yaw = heading + rng.random_range(-cfg.yaw_deg..=cfg.yaw_deg).to_radians();
        let mut a = Pose::new(start, heading);
        let (f, _, _) = a.axes();
        let p = a.position() + f * adv;
        a = Pose {
            position: p.into(),
            yaw,
            pitch: rng
                .random_range(-cfg.pitch_deg..=cfg.pitch_deg)
                .to_radians(),
            roll: 0.0,
        };
        let (b, m) = manoeuvre(&a, &cfg.manoeuvre, &mut rng);
        let clear = |q: &Pose| {
            let v = V3::new(
                q.position[0] as f32,
                q.position[1] as f32,
                q.position[2] as f32,
            );
            world.clearance(v) >= cfg.clearance_m
        };
        if (clear(&a) && clear(&b)) || tries >= 20 {
            // The start itself is always clear (tested per world); fall back to it.
            if !(clear(&a) && clear(&b)) {
                let a = Pose::new(start, heading);
                let (b, m) = manoeuvre(&a, &cfg.manoeuvre, &mut rng);
                break (a, b, m);
            }
            break (a, b, m);
        }
    };
    let k = cfg.intrinsics;
    let cam = |pose| Camera {
        intrinsics: k,
        pose,
    };
    let noise = rng.random::<u64>();
    let (a, b) = rayon::join(
        || render(&world, &cam(pose_a), lighting, noise),
        || render(&world, &cam(pose_b), lighting, noise ^ 0xA5A5_A5A5),
    );
    Ok(Scene {
        env,
        lighting,
        world_seed,
        pose_a,
        pose_b,
        motion,
        a,
        b,
        attempts: tries,
    })
}

/// The true depth of a view seen through a rectifying homography `h` (source pixel → output
/// pixel, as deepfly-stereo's rectification reports it for the left view): for every output
/// pixel, the source pixel (nearest neighbour, edges clamped) gives the 3-D point, and its
/// depth is measured along the rectified optical axis (`h = K·R·K⁻¹`, so `R = K⁻¹·h·K`).
/// Disparity in the rectified pair is then `fx · |t| / depth`.
pub fn rectified_depth(depth: &[f32], k: &Intrinsics, h: &[[f64; 3]; 3]) -> Vec<f32> {
    use nalgebra::Matrix3;
    let hm = Matrix3::from_fn(|r, c| h[r][c]);
    let kk = Matrix3::new(k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0);
    let kinv = kk.try_inverse().expect("fx, fy > 0");
    let mut r = kinv * hm * kk;
    let det = r.determinant();
    if det.abs() > 1e-12 {
        r /= det.cbrt();
    }
    let inv = hm.try_inverse().unwrap_or_else(Matrix3::identity);
    let (w, hh) = (k.size.width as usize, k.size.height as usize);
    let mut out = vec![f32::INFINITY; w * hh];
    out.par_chunks_mut(w)
        .enumerate()
        .for_each(|(y, row)| depth_row(depth, (w, hh), &inv, &kinv, &r, y, row));
    out
}

/// One row of [`rectified_depth`]. Multiversioned so that `round` is the SSE4.1 rounding
/// sequence, not two libm calls per pixel (baseline x86-64 has no rounding instruction).
#[multiversion::multiversion(targets("x86_64+avx2+fma", "x86_64+sse4.1"))]
fn depth_row(
    depth: &[f32],
    (w, hh): (usize, usize),
    inv: &nalgebra::Matrix3<f64>,
    kinv: &nalgebra::Matrix3<f64>,
    r: &nalgebra::Matrix3<f64>,
    y: usize,
    row: &mut [f32],
) {
    use nalgebra::Vector3;
    // In chunks, the source positions first (a loop the compiler vectorises, four pixels'
    // two divisions at a time), then the roundings and depth reads: one loop per pixel
    // waited on each pixel's divisions in turn.
    const CHUNK: usize = 64;
    let mut src = [(0f64, 0f64); CHUNK];
    for (c, out) in row.chunks_mut(CHUNK).enumerate() {
        let x0 = c * CHUNK;
        for (j, s) in src.iter_mut().enumerate() {
            let p = inv * Vector3::new((x0 + j) as f64, y as f64, 1.0);
            *s = (p.x / p.z, p.y / p.z);
        }
        for (o, &(sx, sy)) in out.iter_mut().zip(&src) {
            let (ix, iy) = (
                sx.round().clamp(0.0, (w - 1) as f64) as usize,
                sy.round().clamp(0.0, (hh - 1) as f64) as usize,
            );
            let z = depth[iy * w + ix] as f64;
            if !z.is_finite() {
                continue;
            }
            let ray = kinv * Vector3::new(sx, sy, 1.0);
            *o = (r * (ray * z)).z as f32;
        }
    }
}

/// Resamples a per-pixel map into another view by a homography `h` (source pixel → output
/// pixel, as deepfly-stereo's rectification reports it), nearest neighbour, edges clamped:
/// the true depth of the left frame in the rectified left view.
pub fn warp_nearest(values: &[f32], size: FrameSize, h: &[[f64; 3]; 3]) -> Vec<f32> {
    let m = nalgebra::Matrix3::from_fn(|r, c| h[r][c]);
    let inv = m.try_inverse().unwrap_or_else(nalgebra::Matrix3::identity);
    let (w, hh) = (size.width as usize, size.height as usize);
    let mut out = vec![0f32; w * hh];
    for y in 0..hh {
        for x in 0..w {
            let p = inv * nalgebra::Vector3::new(x as f64, y as f64, 1.0);
            let sx = (p.x / p.z).round().clamp(0.0, (w - 1) as f64) as usize;
            let sy = (p.y / p.z).round().clamp(0.0, (hh - 1) as f64) as usize;
            out[y * w + x] = values[sy * w + sx];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera of an odd width (the last chunk of a row is partial).
    fn camera() -> Intrinsics {
        Intrinsics {
            fx: 396.0,
            fy: 400.0,
            cx: 50.3,
            cy: 18.6,
            size: FrameSize::new(101, 37),
        }
    }

    /// `h = K·R·K⁻¹` for a rotation by `theta` about the camera's y axis.
    fn yaw_homography(k: &Intrinsics, theta: f64) -> [[f64; 3]; 3] {
        let (s, c) = theta.sin_cos();
        let kk = nalgebra::Matrix3::new(k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0);
        let r = nalgebra::Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c);
        let h = kk * r * kk.try_inverse().unwrap();
        std::array::from_fn(|i| std::array::from_fn(|j| h[(i, j)]))
    }

    /// No rotation: every depth comes back as it was, sky included.
    #[test]
    fn rectified_depth_through_the_identity_is_the_depth() {
        let k = camera();
        let n = 101 * 37;
        let depth: Vec<f32> = (0..n)
            .map(|i| {
                if i % 7 == 0 {
                    f32::INFINITY
                } else {
                    1.0 + i as f32 * 0.01
                }
            })
            .collect();
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(rectified_depth(&depth, &k, &id), depth);
    }

    /// A wall at depth Z0, seen through a view turned by θ about y. By hand: output pixel
    /// (u, v) looks along q = ((u − cx)/fx, (v − cy)/fy, 1) in the turned frame, i.e. along
    /// Rᵀq in the source frame; the wall meets it at Z0 · Rᵀq / (Rᵀq)_z, whose depth in the
    /// turned frame is Z0 · q_z / (Rᵀq)_z = Z0 / (sin θ · (u − cx)/fx + cos θ).
    #[test]
    fn rectified_depth_of_a_wall_through_a_turn() {
        let k = camera();
        let (z0, theta) = (7.0f64, 5f64.to_radians());
        let depth = vec![z0 as f32; 101 * 37];
        let out = rectified_depth(&depth, &k, &yaw_homography(&k, theta));
        for v in 0..37 {
            for u in 0..101 {
                let want = z0 / (theta.sin() * (u as f64 - k.cx) / k.fx + theta.cos());
                let got = out[v * 101 + u] as f64;
                assert!(
                    (got - want).abs() < 1e-5 * want,
                    "({u}, {v}): {got} against {want}"
                );
            }
        }
    }
}
