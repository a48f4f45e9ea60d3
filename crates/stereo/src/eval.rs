//! Scoring against ground truth, on scenes laid out like `../shared/stereo`: `left.png`,
//! `right.png`, `gt_disp.pfm` (inf = unknown), `mask_nonocc.png` (255 = score here),
//! `meta.json`.

use deepfly_core::disparity::{DisparityMap, read_pfm};
use image::GrayImage;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One scene with ground truth.
pub struct Scene {
    pub name: String,
    pub left: GrayImage,
    pub right: GrayImage,
    pub gt: DisparityMap,
    pub mask: Vec<bool>,
    /// Largest ground-truth disparity (meta.json `gt_max_disp`).
    pub max_disp: f32,
}

/// Why a scene cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
}

fn file_err(path: &Path, message: impl ToString) -> SceneError {
    SceneError::File {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// Loads an image as 8-bit grey (colour is converted with image's luma weights).
pub fn load_grey(path: &Path) -> Result<GrayImage, SceneError> {
    Ok(image::open(path).map_err(|e| file_err(path, e))?.to_luma8())
}

impl Scene {
    pub fn load(dir: &Path) -> Result<Scene, SceneError> {
        let left = load_grey(&dir.join("left.png"))?;
        let right = load_grey(&dir.join("right.png"))?;
        let gt_path = dir.join("gt_disp.pfm");
        let gt = read_pfm(&gt_path).map_err(|e| file_err(&gt_path, e))?;
        let mask_img = load_grey(&dir.join("mask_nonocc.png"))?;
        let meta_path = dir.join("meta.json");
        let meta: serde_json::Value = serde_json::from_slice(
            &std::fs::read(&meta_path).map_err(|e| file_err(&meta_path, e))?,
        )
        .map_err(|e| file_err(&meta_path, e))?;
        let max_disp = meta["gt_max_disp"]
            .as_f64()
            .ok_or_else(|| file_err(&meta_path, "no gt_max_disp"))? as f32;
        if (gt.size.width, gt.size.height) != left.dimensions()
            || mask_img.dimensions() != left.dimensions()
        {
            return Err(file_err(
                dir,
                "left image, ground truth and mask differ in size",
            ));
        }
        Ok(Scene {
            name: dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            left,
            right,
            gt,
            mask: mask_img.as_raw().iter().map(|&v| v > 127).collect(),
            max_disp,
        })
    }

    /// OpenCV's rule for these scenes: ceil((max + 2) / 16) · 16 disparities.
    pub fn disparities(&self) -> usize {
        (((self.max_disp + 2.0) / 16.0).ceil() * 16.0) as usize
    }
}

/// The scene folders under `root` (those with a `gt_disp.pfm`), sorted.
pub fn scenes_in(root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .map(|r| {
            r.flatten()
                .map(|e| e.path())
                .filter(|p| p.join("gt_disp.pfm").exists())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Scores over the mask (the `../shared/stereo` README's definitions).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Scores {
    /// % of scored pixels with |d − gt| > 1 px; no estimate counts as bad.
    pub bad1: f64,
    /// The same at 2 px.
    pub bad2: f64,
    /// Mean absolute error over scored pixels with an estimate.
    pub mae: f64,
    /// % of all pixels with an estimate.
    pub density: f64,
}

/// Scores `disp` (non-finite or negative = no estimate) against `gt` over `mask`.
pub fn score(disp: &[f32], gt: &DisparityMap, mask: &[bool]) -> Scores {
    let (mut n, mut b1, mut b2, mut est, mut abs) = (0usize, 0usize, 0usize, 0usize, 0.0f64);
    for ((&d, &g), &m) in disp.iter().zip(&gt.data).zip(mask) {
        if !m || !g.is_finite() {
            continue;
        }
        n += 1;
        if !(d.is_finite() && d >= 0.0) {
            b1 += 1;
            b2 += 1;
            continue;
        }
        let e = (d - g).abs();
        b1 += (e > 1.0) as usize;
        b2 += (e > 2.0) as usize;
        est += 1;
        abs += e as f64;
    }
    let density = disp.iter().filter(|d| d.is_finite() && **d >= 0.0).count() as f64
        / disp.len().max(1) as f64;
    let pct = |k: usize| 100.0 * k as f64 / n.max(1) as f64;
    Scores {
        bad1: pct(b1),
        bad2: pct(b2),
        mae: abs / est.max(1) as f64,
        density: 100.0 * density,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use deepfly_core::FrameSize;

    #[test]
    fn scores_by_hand() {
        // gt 10 everywhere but one unknown; scored: 4 pixels (one masked out).
        let gt = DisparityMap::new(
            FrameSize::new(3, 2),
            vec![10.0, 10.0, 10.0, 10.0, 10.0, f32::INFINITY],
        )
        .unwrap();
        let mask = [true, true, true, true, false, true];
        // Errors 0.5, 1.5, 2.5, none; the masked pixel and unknown gt are ignored.
        let disp = [10.5, 11.5, 7.5, f32::NAN, 0.0, 3.0];
        let s = score(&disp, &gt, &mask);
        assert_eq!(s.bad1, 75.0); // 1.5, 2.5, none
        assert_eq!(s.bad2, 50.0); // 2.5, none
        assert!((s.mae - 1.5).abs() < 1e-9); // (0.5 + 1.5 + 2.5) / 3
        assert!((s.density - 500.0 / 6.0).abs() < 1e-9);
    }
}
