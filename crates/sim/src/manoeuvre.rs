//! The sideways manoeuvre (paper §3.1): frame A, a slide of about 25 cm to the left, frame B.
//! The slide is never exact: its length varies, the drone drifts forward/back and up/down,
//! its attitude wobbles, and a gust sometimes pushes it. The pair is therefore unrectified,
//! as the real drone sees it, and the true motion is recorded.

use crate::render::Pose;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Statistics of the manoeuvre. Standard deviations; angles in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ManoeuvreConfig {
    /// Commanded slide, metres (paper: ~25 cm).
    pub baseline_m: f64,
    /// Spread of the slide's length, metres.
    pub baseline_sd_m: f64,
    /// Forward/back drift, metres.
    pub forward_sd_m: f64,
    /// Up/down drift, metres.
    pub vertical_sd_m: f64,
    /// Roll, pitch and yaw change between the frames, degrees.
    pub roll_sd_deg: f64,
    pub pitch_sd_deg: f64,
    pub yaw_sd_deg: f64,
    /// Probability of a gust during the slide.
    pub gust_probability: f64,
    /// Largest extra displacement of a gust, metres (uniform direction in the horizontal
    /// plane, uniform length up to this).
    pub gust_m: f64,
    /// Slide to the left (the paper's right-to-left translation), else to the right.
    pub leftward: bool,
}

impl Default for ManoeuvreConfig {
    fn default() -> Self {
        Self {
            baseline_m: 0.25,
            baseline_sd_m: 0.03,
            forward_sd_m: 0.02,
            vertical_sd_m: 0.015,
            roll_sd_deg: 0.4,
            pitch_sd_deg: 0.4,
            yaw_sd_deg: 0.5,
            gust_probability: 0.1,
            gust_m: 0.06,
            leftward: true,
        }
    }
}

impl ManoeuvreConfig {
    /// A slide of exactly `baseline_m`: no spread, drift, wobble or gust (for tests of what
    /// comes after the manoeuvre).
    pub fn exact() -> Self {
        Self {
            baseline_sd_m: 0.0,
            forward_sd_m: 0.0,
            vertical_sd_m: 0.0,
            roll_sd_deg: 0.0,
            pitch_sd_deg: 0.0,
            yaw_sd_deg: 0.0,
            gust_probability: 0.0,
            ..Self::default()
        }
    }

    /// Checks the values a config file may have got wrong; names the key.
    pub fn validate(&self) -> Result<(), String> {
        let nonneg = [
            ("baseline_sd_m", self.baseline_sd_m),
            ("forward_sd_m", self.forward_sd_m),
            ("vertical_sd_m", self.vertical_sd_m),
            ("roll_sd_deg", self.roll_sd_deg),
            ("pitch_sd_deg", self.pitch_sd_deg),
            ("yaw_sd_deg", self.yaw_sd_deg),
            ("gust_m", self.gust_m),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("manoeuvre.{k} must be finite and >= 0, got {v}"));
            }
        }
        if !(self.baseline_m.is_finite() && self.baseline_m > 0.01 && self.baseline_m < 5.0) {
            return Err(format!(
                "manoeuvre.baseline_m must be in (0.01, 5) metres, got {}",
                self.baseline_m
            ));
        }
        if !(0.0..=1.0).contains(&self.gust_probability) {
            return Err(format!(
                "manoeuvre.gust_probability must be in [0, 1], got {}",
                self.gust_probability
            ));
        }
        Ok(())
    }
}

/// What actually happened between frame A and frame B.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Motion {
    /// B's position in A's camera frame (x right, y down, z forward), metres.
    pub translation_cam: [f64; 3],
    /// Attitude change B − A: roll, pitch, yaw, degrees.
    pub rotation_deg: [f64; 3],
    /// Length of the sideways component, metres: the stereo baseline.
    pub baseline_m: f64,
    /// Whether a gust pushed the drone.
    pub gust: bool,
}

/// The two poses of one manoeuvre started at `a`.
pub fn manoeuvre(a: &Pose, cfg: &ManoeuvreConfig, rng: &mut ChaCha8Rng) -> (Pose, Motion) {
    let side = if cfg.leftward { -1.0 } else { 1.0 };
    let slide = (cfg.baseline_m + cfg.baseline_sd_m * normal(rng)).max(0.3 * cfg.baseline_m);
    let mut fwd = cfg.forward_sd_m * normal(rng);
    let mut lateral = side * slide;
    let up = cfg.vertical_sd_m * normal(rng);
    let gust = rng.random_bool(cfg.gust_probability);
    if gust {
        let ang = rng.random_range(0.0..std::f64::consts::TAU);
        let len = rng.random_range(0.0..=cfg.gust_m);
        lateral += len * ang.cos();
        fwd += len * ang.sin();
    }
    let d = |sd: f64, rng: &mut ChaCha8Rng| (sd * normal(rng)).to_radians();
    let (droll, dpitch, dyaw) = (
        d(cfg.roll_sd_deg, rng),
        d(cfg.pitch_sd_deg, rng),
        d(cfg.yaw_sd_deg, rng),
    );
    let (f, r, u) = a.axes();
    let pos = a.position() + r * lateral + f * fwd + u * up;
    let b = Pose {
        position: pos.into(),
        yaw: a.yaw + dyaw,
        pitch: a.pitch + dpitch,
        roll: a.roll + droll,
    };
    let t = a.to_camera(pos);
    let motion = Motion {
        translation_cam: t.into(),
        rotation_deg: [droll.to_degrees(), dpitch.to_degrees(), dyaw.to_degrees()],
        baseline_m: t.x.abs(),
        gust,
    };
    (b, motion)
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// A seeded generator for one manoeuvre.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_manoeuvre_is_a_pure_slide() {
        let cfg = ManoeuvreConfig::exact();
        // Heading east: a slide to the left is towards +y (north).
        let a = Pose::new([1.0, 2.0, 1.5], std::f64::consts::FRAC_PI_2);
        let (b, m) = manoeuvre(&a, &cfg, &mut rng(1));
        assert!((b.position[0] - 1.0).abs() < 1e-12);
        assert!((b.position[1] - 2.25).abs() < 1e-12);
        assert!((b.position[2] - 1.5).abs() < 1e-12);
        assert!((m.translation_cam[0] + 0.25).abs() < 1e-12);
        assert!(m.translation_cam[1].abs() < 1e-12 && m.translation_cam[2].abs() < 1e-12);
        assert_eq!(m.baseline_m, 0.25);
    }

    #[test]
    fn spread_matches_config() {
        let cfg = ManoeuvreConfig {
            gust_probability: 0.0,
            ..ManoeuvreConfig::default()
        };
        let a = Pose::new([0.0, 0.0, 1.5], 0.3);
        let mut r = rng(7);
        let n = 4000;
        let (mut s, mut s2, mut f2) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let (_, m) = manoeuvre(&a, &cfg, &mut r);
            s += m.baseline_m;
            s2 += m.baseline_m * m.baseline_m;
            f2 += m.translation_cam[2] * m.translation_cam[2];
        }
        let mean = s / n as f64;
        let sd = (s2 / n as f64 - mean * mean).sqrt();
        assert!((mean - 0.25).abs() < 0.003, "{mean}");
        assert!((sd - 0.03).abs() < 0.004, "{sd}");
        assert!(((f2 / n as f64).sqrt() - 0.02).abs() < 0.003);
        assert!(
            ManoeuvreConfig {
                gust_probability: 2.0,
                ..cfg
            }
            .validate()
            .is_err()
        );
    }
}
