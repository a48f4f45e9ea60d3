//! Data augmentation (paper §4.3: "two types of data augmentation – mirroring and Gaussian
//! smoothing"). No cropping: "the overall structure of the scene is important in navigation".
//!
//! Draws are deterministic: the choice for one sample depends only on `(seed, epoch, index)`,
//! so a run can be reproduced and resumed without replaying a random stream.

use crate::boxes::{NavBox, sort_left_to_right};
use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Augmentation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Probability that a sample is mirrored left-right.
    pub mirror_probability: f32,
    /// Probability that a sample is Gaussian-smoothed.
    pub smooth_probability: f32,
    /// Smallest smoothing sigma, pixels.
    pub sigma_min: f32,
    /// Largest smoothing sigma, pixels (drawn uniformly in [sigma_min, sigma_max]).
    pub sigma_max: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            mirror_probability: 0.5,
            smooth_probability: 0.5,
            sigma_min: 0.5,
            sigma_max: 2.0,
        }
    }
}

impl AugmentConfig {
    /// Checks the values a config file may have got wrong; names the key.
    pub fn validate(&self) -> Result<(), String> {
        for (key, p) in [
            ("augment.mirror_probability", self.mirror_probability),
            ("augment.smooth_probability", self.smooth_probability),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{key} must be in [0, 1], got {p}"));
            }
        }
        if !(self.sigma_min.is_finite() && self.sigma_min > 0.0) {
            return Err(format!(
                "augment.sigma_min must be > 0, got {}",
                self.sigma_min
            ));
        }
        if !(self.sigma_max.is_finite() && self.sigma_max >= self.sigma_min) {
            return Err(format!(
                "augment.sigma_max must be >= sigma_min ({}), got {}",
                self.sigma_min, self.sigma_max
            ));
        }
        Ok(())
    }
}

/// What is done to one sample.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Augmentation {
    /// Mirror left-right.
    pub mirror: bool,
    /// Gaussian sigma in pixels, if smoothed.
    pub sigma: Option<f32>,
}

impl Augmentation {
    /// The draw for sample `index` in `epoch` of a run seeded with `seed`.
    pub fn draw(cfg: &AugmentConfig, seed: u64, epoch: u64, index: u64) -> Augmentation {
        // SplitMix-style mixing of the three numbers into one ChaCha seed.
        let mut z = seed
            ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ index.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        let mut rng = ChaCha8Rng::seed_from_u64(z ^ (z >> 31));
        let mirror = rng.random::<f32>() < cfg.mirror_probability;
        let smooth = rng.random::<f32>() < cfg.smooth_probability;
        let sigma = rng.random_range(cfg.sigma_min..=cfg.sigma_max);
        Augmentation {
            mirror,
            sigma: smooth.then_some(sigma),
        }
    }

    /// Applies this augmentation to a map and its boxes; boxes come back left to right.
    pub fn apply(&self, map: &GrayImage, boxes: &[NavBox]) -> (GrayImage, Vec<NavBox>) {
        let (mut m, mut b) = if self.mirror {
            (
                image::imageops::flip_horizontal(map),
                mirror_boxes(boxes, map.width()),
            )
        } else {
            (map.clone(), boxes.to_vec())
        };
        if let Some(sigma) = self.sigma {
            m = smooth(&m, sigma);
        }
        sort_left_to_right(&mut b);
        (m, b)
    }
}

/// Mirrors boxes for a map of `width` and re-sorts them, so slot 0 stays the leftmost: boxes
/// A (left), B (right) become mirror(B), mirror(A).
pub fn mirror_boxes(boxes: &[NavBox], width: u32) -> Vec<NavBox> {
    let mut m: Vec<NavBox> = boxes.iter().map(|b| b.mirrored(width)).collect();
    sort_left_to_right(&mut m);
    m
}

/// Gaussian smoothing with standard deviation `sigma` pixels (image's separable filter in f32,
/// OpenCV's kernel size rule, edges clamped). Boxes are unchanged by smoothing. A sigma that
/// is not a positive number returns the map unchanged.
pub fn smooth(map: &GrayImage, sigma: f32) -> GrayImage {
    if !(sigma.is_normal() && sigma > 0.0) {
        return map.clone();
    }
    image::imageops::blur(map, sigma)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boxes::FrameSize;

    #[test]
    fn mirroring_swaps_slots() {
        let f = FrameSize::PAPER;
        let a = NavBox::new(10.0, 20.0, 110.0, 120.0, f).unwrap();
        let b = NavBox::new(400.0, 40.0, 600.0, 140.0, f).unwrap();
        let m = mirror_boxes(&[a, b], 640);
        // By hand: mirror(B) = (640-600, 40, 640-400, 140) = (40, 40, 240, 140);
        // mirror(A) = (530, 20, 630, 120). mirror(B) is now leftmost: slot 0.
        assert_eq!(
            m,
            vec![
                NavBox {
                    x0: 40.0,
                    y0: 40.0,
                    x1: 240.0,
                    y1: 140.0
                },
                NavBox {
                    x0: 530.0,
                    y0: 20.0,
                    x1: 630.0,
                    y1: 120.0
                },
            ]
        );
    }

    #[test]
    fn mirrored_map_pixels_move_with_boxes() {
        // A 4x1 map [1, 2, 3, 4] mirrors to [4, 3, 2, 1]; a box over column 0 moves to column 3.
        let map = GrayImage::from_raw(4, 1, vec![1, 2, 3, 4]).unwrap();
        let aug = Augmentation {
            mirror: true,
            sigma: None,
        };
        let (m, b) = aug.apply(
            &map,
            &[NavBox {
                x0: 0.0,
                y0: 0.0,
                x1: 1.0,
                y1: 1.0,
            }],
        );
        assert_eq!(m.as_raw(), &vec![4, 3, 2, 1]);
        assert_eq!(
            b,
            vec![NavBox {
                x0: 3.0,
                y0: 0.0,
                x1: 4.0,
                y1: 1.0
            }]
        );
    }

    #[test]
    fn smoothing_a_delta_gives_the_gaussian_kernel() {
        // sigma = 1: OpenCV's size rule gives a 5-tap kernel, weights exp(-x^2/2) for
        // x = -2..2 normalised by 1 + 2 e^-0.5 + 2 e^-2 = 2.483_731:
        // w0 = 0.402_620, w1 = 0.244_201, w2 = 0.054_489. A 255 delta becomes
        // 255 w_i w_j: centre 41.34, edge-neighbour 25.07, diagonal 15.21, (2,0) 5.59.
        let mut map = GrayImage::new(11, 11);
        map.put_pixel(5, 5, image::Luma([255]));
        let s = smooth(&map, 1.0);
        let at = |x: u32, y: u32| s.get_pixel(x, y).0[0] as i32;
        for (x, y, want) in [(5, 5, 41), (6, 5, 25), (6, 6, 15), (7, 5, 6), (8, 5, 0)] {
            assert!(
                (at(x, y) - want).abs() <= 1,
                "({x},{y}) = {} want {want}",
                at(x, y)
            );
        }
        // Constant maps stay constant, edges included.
        let flat = GrayImage::from_pixel(9, 7, image::Luma([77]));
        assert!(smooth(&flat, 1.7).pixels().all(|p| p.0[0] == 77));
    }

    #[test]
    fn draws_are_deterministic_and_follow_the_probabilities() {
        let cfg = AugmentConfig::default();
        let a = Augmentation::draw(&cfg, 7, 0, 42);
        assert_eq!(a, Augmentation::draw(&cfg, 7, 0, 42));
        let draws: Vec<_> = (0..4000)
            .map(|i| Augmentation::draw(&cfg, 7, 1, i))
            .collect();
        let mirrored = draws.iter().filter(|d| d.mirror).count() as f64 / 4000.0;
        let smoothed = draws.iter().filter(|d| d.sigma.is_some()).count() as f64 / 4000.0;
        // Binomial(4000, 0.5): sd = 0.0079; 5 sd = 0.04.
        assert!((mirrored - 0.5).abs() < 0.04, "{mirrored}");
        assert!((smoothed - 0.5).abs() < 0.04, "{smoothed}");
        assert!(
            draws
                .iter()
                .filter_map(|d| d.sigma)
                .all(|s| (0.5..=2.0).contains(&s))
        );
        // Another epoch gives other draws.
        assert_ne!(
            draws,
            (0..4000)
                .map(|i| Augmentation::draw(&cfg, 7, 2, i))
                .collect::<Vec<_>>()
        );
        let never = AugmentConfig {
            mirror_probability: 0.0,
            smooth_probability: 0.0,
            ..cfg
        };
        assert!((0..100).all(|i| Augmentation::draw(&never, 1, 0, i) == Augmentation::default()));
    }
}
