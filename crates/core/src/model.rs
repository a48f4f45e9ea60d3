//! The exported-model contract between `dftrain export` (writes) and dfinfer's lean runtime
//! (reads): `NAME.safetensors` holds the weights, `NAME.json` beside it this module's
//! [`Sidecar`] — the architecture ([`ModelSpec`], paper §4.1), input size and scale, the
//! normalisation that made the maps, the target units and decode threshold.
//!
//! Tensor names are the Burn module paths of deepfly-train's networks, all float32:
//!
//! ```text
//! ResNet  stem.conv.weight [C, 1, 7, 7]                 stem.bn.{gamma,beta,running_mean,running_var} [C]
//!         blocks.I.{reduce,conv,expand,projection}.conv.weight [C_out, C_in, k, k]  (+ .bn.* as above)
//!         fc1.weight [in, out]  fc1.bias [out]  fc2.weight  fc2.bias     (Linear: [in, out], transposed against PyTorch)
//! VGG     convs.I.weight [C_out, C_in, 3, 3]  convs.I.bias [C_out]  fc1/fc2/fc3 as above
//! ```
//!
//! Convolutions have no bias in the ResNet (batch norm follows each); batch norm is
//! `gamma · (x − running_mean) / sqrt(running_var + 1e-5) + beta` ([`BN_EPSILON`]).

use crate::disparity::NormaliseConfig;
use crate::target::{TARGET_LEN, TargetConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `format` of every sidecar.
pub const FORMAT: &str = "deepfly-model";
/// The sidecar version this build reads and writes.
pub const VERSION: u32 = 1;
/// Batch norm's epsilon (Burn's and Caffe's default).
pub const BN_EPSILON: f32 = 1e-5;
/// Classes of the counting head: 0–3 boxes (§6.1).
pub const COUNT_CLASSES: usize = 4;

/// Which network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Arch {
    /// The paper's 51-layer residual network.
    Resnet51,
    /// The VGG-16 comparison (§4.1).
    Vgg16,
}

/// What the network predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Head {
    /// 12 numbers, three boxes (§4.2), Euclidean loss.
    Boxes,
    /// The number of boxes as 4 classes (0–3; the paper's §6.1 counting experiment),
    /// softmax cross-entropy.
    Count,
}

/// The network: `[model]` of a training config, `model` of a sidecar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelSpec {
    pub arch: Arch,
    pub head: Head,
    /// Input size; maps of another size are resampled to it (targets stay in map pixels).
    pub width: usize,
    pub height: usize,
    /// Network input = grey (0–255) × this. Caffe fed raw grey values (1.0).
    pub input_scale: f32,
    /// ResNet: stem channels, blocks per stage, bottleneck widths, stage outputs, average
    /// pool kernel, hidden units.
    pub stem: usize,
    pub layout: Vec<usize>,
    pub widths: Vec<usize>,
    pub channels: Vec<usize>,
    pub avg_pool: usize,
    pub hidden: usize,
}

impl Default for ModelSpec {
    /// The paper's network at 640x368 (§4.1; 818,656 numbers counting batch norm's running
    /// statistics).
    fn default() -> Self {
        Self {
            arch: Arch::Resnet51,
            head: Head::Boxes,
            width: 640,
            height: 368,
            input_scale: 1.0,
            stem: 64,
            layout: vec![3, 4, 6, 3],
            widths: vec![16, 24, 32, 48],
            channels: vec![64, 96, 128, 64],
            avg_pool: 7,
            hidden: 100,
        }
    }
}

impl ModelSpec {
    /// Numbers the network outputs: 12 (boxes) or 4 (count classes).
    pub fn outputs(&self) -> usize {
        match self.head {
            Head::Boxes => TARGET_LEN,
            Head::Count => COUNT_CLASSES,
        }
    }
}

/// The network input for a map: resampled to the model's size with a triangle filter when it
/// differs (targets stay in map pixels), grey × `input_scale`; row-major `[height, width]`.
/// Training and every runtime use this one function, so they feed the network alike.
pub fn network_input(map: &image::GrayImage, spec: &ModelSpec) -> Vec<f32> {
    let (w, h) = (spec.width as u32, spec.height as u32);
    let resized;
    let map = if map.dimensions() == (w, h) {
        map
    } else {
        resized = resize_triangle(map, w, h);
        &resized
    };
    map.as_raw()
        .iter()
        .map(|&g| g as f32 * spec.input_scale)
        .collect()
}

/// `image::imageops::resize(map, w, h, FilterType::Triangle)` for grey maps, bit for bit (a
/// test compares them on up- and down-scales of odd sizes), at a tenth of its time. Bit for
/// bit matters: the shipped model was trained on image's output, and a resampling crate with
/// its own arithmetic (fixed-point SIMD) would feed it other inputs. The same
/// separable passes — rows first into f32, then columns, rounded and clamped — with the same
/// weights and the same order of sums, but the first pass runs along whole rows, so it
/// vectorises (image's generic per-pixel loops took 1.5 ms of the navigation cycle's
/// network stage at 640x368 → 160x92).
pub fn resize_triangle(map: &image::GrayImage, w: u32, h: u32) -> image::GrayImage {
    let (sw, sh) = map.dimensions();
    if sw == 0 || sh == 0 || w == 0 || h == 0 {
        return image::GrayImage::new(w, h);
    }
    if (sw, sh) == (w, h) {
        return map.clone();
    }
    let (sw, w, h) = (sw as usize, w as usize, h as usize);
    let src = map.as_raw();
    // Vertical pass: output row y = Σ weights × source rows, as f32.
    let mut tmp = vec![0f32; sw * h];
    for ((left, ws), row) in triangle_weights(sh, h as u32)
        .into_iter()
        .zip(tmp.chunks_exact_mut(sw))
    {
        for (i, &wt) in ws.iter().enumerate() {
            let s = &src[(left + i) * sw..(left + i + 1) * sw];
            row.iter_mut()
                .zip(s)
                .for_each(|(t, &v)| *t += v as f32 * wt);
        }
    }
    // Horizontal pass, clamped to 0..=255 and rounded as image's `FloatNearest` does.
    let cols = triangle_weights(sw as u32, w as u32);
    let mut out = vec![0u8; w * h];
    for (row, t) in out.chunks_exact_mut(w).zip(tmp.chunks_exact(sw)) {
        for (o, (left, ws)) in row.iter_mut().zip(&cols) {
            let mut v = 0f32;
            for (i, &wt) in ws.iter().enumerate() {
                v += t[left + i] * wt;
            }
            *o = v.clamp(0.0, 255.0).round() as u8;
        }
    }
    image::GrayImage::from_raw(w as u32, h as u32, out).expect("sized above")
}

/// Per output index, the first source index and the normalised triangle weights, computed as
/// image 0.25's `vertical_sample` / `horizontal_sample` compute them (support 1, widened by
/// the ratio when shrinking).
fn triangle_weights(n: u32, new_n: u32) -> Vec<(usize, Vec<f32>)> {
    let ratio = n as f32 / new_n as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio;
    (0..new_n)
        .map(|o| {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, n as i64 - 1);
            let right = ((centre + support).ceil() as i64).clamp(left + 1, n as i64);
            let centre = centre - 0.5;
            let mut ws: Vec<f32> = (left..right)
                .map(|i| {
                    let x = (i as f32 - centre) / sratio;
                    if x.abs() < 1.0 { 1.0 - x.abs() } else { 0.0 }
                })
                .collect();
            let sum = ws.iter().fold(0.0, |a, &b| a + b);
            ws.iter_mut().for_each(|v| *v /= sum);
            (left as usize, ws)
        })
        .collect()
}

/// `NAME.json` beside `NAME.safetensors`: what a runtime needs besides the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    /// Always [`FORMAT`].
    pub format: String,
    pub version: u32,
    pub model: ModelSpec,
    pub normalise: NormaliseConfig,
    pub target: TargetConfig,
    /// Parameters counted as the paper does, and trainable ones.
    pub parameters: usize,
    pub trainable_parameters: usize,
    /// Every tensor: name, shape (dtype float32).
    pub tensors: Vec<(String, Vec<usize>)>,
    /// The checkpoint exported (run folder name / checkpoint).
    pub source: String,
}

/// Why a sidecar cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SidecarError {
    #[error("reading {path} (the sidecar of the model beside it): {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a deepfly model sidecar: {source}")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error(
        "{path}: format {format:?} version {version} (this build reads {FORMAT:?} version {VERSION})"
    )]
    Version {
        path: PathBuf,
        format: String,
        version: u32,
    },
}

/// The sidecar path of a weights file: `model.safetensors` → `model.json`.
pub fn sidecar_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// Reads and checks the sidecar of `weights`.
pub fn read_sidecar(weights: &Path) -> Result<Sidecar, SidecarError> {
    let path = sidecar_path(weights);
    let text = std::fs::read_to_string(&path).map_err(|source| SidecarError::Io {
        path: path.clone(),
        source,
    })?;
    let side: Sidecar = serde_json::from_str(&text).map_err(|source| SidecarError::Parse {
        path: path.clone(),
        source,
    })?;
    if side.format != FORMAT || side.version != VERSION {
        return Err(SidecarError::Version {
            path,
            format: side.format,
            version: side.version,
        });
    }
    Ok(side)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast triangle resize equals image's, bit for bit, on random maps: the network's
    /// 640x368 → 160x92, odd shrinks and stretches, single rows and columns, upscales.
    #[test]
    fn resize_equals_image_crate() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for &((sw, sh), (w, h)) in &[
            ((640, 368), (160, 92)),
            ((641, 367), (160, 92)),
            ((100, 37), (33, 20)),
            ((37, 100), (80, 7)),
            ((1, 9), (4, 3)),
            ((9, 1), (2, 1)),
            ((20, 12), (45, 31)),
            ((5, 5), (5, 2)),
        ] {
            let map = image::GrayImage::from_fn(sw, sh, |_, _| image::Luma([rng.random()]));
            let want = image::imageops::resize(&map, w, h, image::imageops::FilterType::Triangle);
            let got = resize_triangle(&map, w, h);
            assert_eq!(got.dimensions(), (w, h));
            assert!(got == want, "{sw}x{sh} -> {w}x{h}");
        }
        // A flat map stays flat; empty stays empty.
        let flat = image::GrayImage::from_pixel(30, 20, image::Luma([77]));
        assert!(resize_triangle(&flat, 7, 9).pixels().all(|p| p.0[0] == 77));
        assert_eq!(
            resize_triangle(&image::GrayImage::new(0, 0), 3, 2).dimensions(),
            (3, 2)
        );
    }

    /// By hand: a 2x1 map halved to 1x1 with the triangle filter averages the two pixels;
    /// the same size passes through, scaled.
    #[test]
    fn network_input_resamples_and_scales() {
        let spec = ModelSpec {
            width: 2,
            height: 1,
            input_scale: 0.5,
            ..ModelSpec::default()
        };
        let map = image::GrayImage::from_raw(2, 1, vec![10, 30]).unwrap();
        assert_eq!(network_input(&map, &spec), [5.0, 15.0]);
        let half = ModelSpec { width: 1, ..spec };
        assert_eq!(network_input(&map, &half), [10.0]);
    }

    #[test]
    fn sidecar_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let w = dir.path().join("m.safetensors");
        let e = read_sidecar(&w).unwrap_err().to_string();
        assert!(e.contains("m.json"), "{e}");
        std::fs::write(dir.path().join("m.json"), "{\"format\": 3}").unwrap();
        let e = read_sidecar(&w).unwrap_err().to_string();
        assert!(e.contains("not a deepfly model sidecar"), "{e}");
        let side = Sidecar {
            format: "other".into(),
            version: 1,
            model: ModelSpec::default(),
            normalise: NormaliseConfig::default(),
            target: TargetConfig::default(),
            parameters: 0,
            trainable_parameters: 0,
            tensors: vec![],
            source: String::new(),
        };
        std::fs::write(
            dir.path().join("m.json"),
            serde_json::to_string(&side).unwrap(),
        )
        .unwrap();
        let e = read_sidecar(&w).unwrap_err().to_string();
        assert!(e.contains("format \"other\""), "{e}");
    }
}
