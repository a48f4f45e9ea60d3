//! Optional refinement toward SPS-Stereo (Yamaguchi et al. 2014): the left image is cut into
//! superpixels (SLIC, Achanta et al. 2012, on intensity), a slanted plane d = a·x + b·y + c is
//! fitted robustly to the matched disparities of each, and pixels that SGM could not match
//! (filled ones) — or that disagree strongly with a well-supported plane — take the plane's
//! value. Textureless and occluded areas get surfaces instead of directional guesses.

use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// SLIC superpixels of side about `side` px; `compactness` weighs position against intensity
/// (grey levels per `side` pixels). Returns a label per pixel and the number of labels.
pub fn slic(img: &GrayImage, side: u32, compactness: f32, iterations: usize) -> (Vec<u32>, usize) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let s = side.max(4) as usize;
    let px = img.as_raw();
    let (gw, gh) = (w.div_ceil(s), h.div_ceil(s));
    // Centres: (x, y, intensity).
    let mut centres: Vec<[f32; 3]> = Vec::with_capacity(gw * gh);
    for gy in 0..gh {
        for gx in 0..gw {
            let (x, y) = ((gx * s + s / 2).min(w - 1), (gy * s + s / 2).min(h - 1));
            centres.push([x as f32, y as f32, px[y * w + x] as f32]);
        }
    }
    let mut label = vec![0u32; w * h];
    let mut dist = vec![f32::INFINITY; w * h];
    let spatial = (compactness / s as f32).powi(2);
    for _ in 0..iterations {
        dist.fill(f32::INFINITY);
        for (k, c) in centres.iter().enumerate() {
            let (cx, cy) = (c[0] as isize, c[1] as isize);
            let (x0, x1) = (
                (cx - s as isize).max(0) as usize,
                ((cx + s as isize) as usize).min(w - 1),
            );
            let (y0, y1) = (
                (cy - s as isize).max(0) as usize,
                ((cy + s as isize) as usize).min(h - 1),
            );
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let p = y * w + x;
                    let di = px[p] as f32 - c[2];
                    let (dx, dy) = (x as f32 - c[0], y as f32 - c[1]);
                    let d = di * di + (dx * dx + dy * dy) * spatial;
                    if d < dist[p] {
                        dist[p] = d;
                        label[p] = k as u32;
                    }
                }
            }
        }
        let mut sums = vec![[0.0f64; 4]; centres.len()];
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let acc = &mut sums[label[p] as usize];
                acc[0] += x as f64;
                acc[1] += y as f64;
                acc[2] += px[p] as f64;
                acc[3] += 1.0;
            }
        }
        for (c, a) in centres.iter_mut().zip(&sums) {
            if a[3] > 0.0 {
                *c = [
                    (a[0] / a[3]) as f32,
                    (a[1] / a[3]) as f32,
                    (a[2] / a[3]) as f32,
                ];
            }
        }
    }
    (label, centres.len())
}

/// A plane d = a·x + b·y + c.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub a: f32,
    pub b: f32,
    pub c: f32,
    /// Fraction of the segment's matched pixels within the inlier band.
    pub support: f32,
}

impl Plane {
    pub fn at(&self, x: f32, y: f32) -> f32 {
        self.a * x + self.b * y + self.c
    }
}

/// Least-squares plane through points (x, y, d).
fn lsq(points: &[(f32, f32, f32)]) -> Option<(f32, f32, f32)> {
    // Centre the coordinates for conditioning.
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.0 as f64, a.1 + p.1 as f64));
    let (mx, my) = (mx / n, my / n);
    let (mut sxx, mut sxy, mut syy, mut sxd, mut syd, mut sd) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for &(x, y, d) in points {
        let (x, y, d) = (x as f64 - mx, y as f64 - my, d as f64);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        sxd += x * d;
        syd += y * d;
        sd += d;
    }
    let det = sxx * syy - sxy * sxy;
    if det.abs() < 1e-9 {
        // Degenerate (a line or a point): a constant plane.
        return Some((0.0, 0.0, (sd / n) as f32));
    }
    let a = (sxd * syy - syd * sxy) / det;
    let b = (syd * sxx - sxd * sxy) / det;
    let c = sd / n - a * mx - b * my;
    Some((a as f32, b as f32, c as f32))
}

/// Robust plane of one segment: RANSAC on 3 points, then least squares on the inliers.
pub fn fit_plane(points: &[(f32, f32, f32)], inlier_px: f32, seed: u64) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let count = |p: &(f32, f32, f32)| {
        points
            .iter()
            .filter(|q| (p.0 * q.0 + p.1 * q.1 + p.2 - q.2).abs() < inlier_px)
            .count()
    };
    let mut best = (0usize, (0.0f32, 0.0f32, 0.0f32));
    for _ in 0..40 {
        let s: Vec<_> = (0..3)
            .map(|_| points[rng.random_range(0..points.len())])
            .collect();
        let Some(pl) = lsq(&s) else { continue };
        let n = count(&(pl.0, pl.1, pl.2));
        if n > best.0 {
            best = (n, pl);
        }
    }
    let (a, b, c) = best.1;
    let inliers: Vec<_> = points
        .iter()
        .copied()
        .filter(|q| (a * q.0 + b * q.1 + c - q.2).abs() < inlier_px)
        .collect();
    let (a, b, c) = lsq(&inliers)?;
    let support = count(&(a, b, c)) as f32 / points.len() as f32;
    Some(Plane { a, b, c, support })
}

/// Replaces unmatched pixels (and strong outliers of well-supported planes) by their segment's
/// plane. `matched` marks pixels SGM matched (before filling).
#[allow(clippy::too_many_arguments)]
pub fn refine_with_planes(
    disp: &mut [f32],
    matched: &[bool],
    labels: &[u32],
    n_labels: usize,
    w: usize,
    max_disp: f32,
    min_points: usize,
    min_support: f32,
) {
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); n_labels];
    for (p, &l) in labels.iter().enumerate() {
        members[l as usize].push(p as u32);
    }
    let planes: Vec<Option<Plane>> = members
        .par_iter()
        .enumerate()
        .map(|(k, ps)| {
            let pts: Vec<(f32, f32, f32)> = ps
                .iter()
                .filter(|&&p| matched[p as usize])
                .map(|&p| {
                    (
                        (p as usize % w) as f32,
                        (p as usize / w) as f32,
                        disp[p as usize],
                    )
                })
                .collect();
            if pts.len() < min_points {
                return None;
            }
            fit_plane(&pts, 1.0, k as u64).filter(|pl| pl.support >= min_support)
        })
        .collect();
    for (ps, pl) in members.iter().zip(&planes) {
        let Some(pl) = pl else { continue };
        for &p in ps {
            let p = p as usize;
            let v = pl.at((p % w) as f32, (p / w) as f32).clamp(0.0, max_disp);
            if !matched[p] || (pl.support > 0.8 && (disp[p] - v).abs() > 3.0) {
                disp[p] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_fit_ignores_outliers() {
        // d = 0.1 x - 0.05 y + 7 on a 10x10 grid, 20 % of points wrong by +15.
        let mut pts = Vec::new();
        for y in 0..10 {
            for x in 0..10 {
                let d = 0.1 * x as f32 - 0.05 * y as f32 + 7.0;
                pts.push((
                    x as f32,
                    y as f32,
                    if (x + y * 10) % 5 == 0 { d + 15.0 } else { d },
                ));
            }
        }
        let p = fit_plane(&pts, 1.0, 0).unwrap();
        assert!(
            (p.a - 0.1).abs() < 1e-4 && (p.b + 0.05).abs() < 1e-4 && (p.c - 7.0).abs() < 1e-3,
            "{p:?}"
        );
        assert!((p.support - 0.8).abs() < 1e-6);
    }

    #[test]
    fn slic_follows_an_intensity_edge() {
        // Left half dark, right half bright: no superpixel straddles the edge at x = 32.
        let img = GrayImage::from_fn(64, 32, |x, _| image::Luma([if x < 32 { 20 } else { 220 }]));
        let (labels, n) = slic(&img, 8, 10.0, 5);
        assert!(n >= 16);
        for l in 0..n as u32 {
            let xs: Vec<usize> = labels
                .iter()
                .enumerate()
                .filter(|(_, v)| **v == l)
                .map(|(p, _)| p % 64)
                .collect();
            if xs.is_empty() {
                continue;
            }
            let left = xs.iter().all(|&x| x < 32);
            let right = xs.iter().all(|&x| x >= 32);
            assert!(left || right, "superpixel {l} straddles the edge");
        }
    }
}
