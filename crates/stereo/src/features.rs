//! Features for rectification: FAST-9 corner scores and BRIEF-256 descriptors, the same
//! corners, scores and Hamming distances as imageproc 0.25's `corners_fast9` and `brief`
//! (tested equal), at a fraction of the time — those two were over half of a rectification.
//!
//! **FAST-9** (Rosten & Drummond 2006): a pixel is a corner at threshold `t` when 9
//! contiguous pixels of a 16-pixel circle of radius 3 are all brighter than `c + t` or all
//! darker than `c − t`; its score is the largest such `t`. imageproc tests each pixel with
//! branches and finds the score by bisection; here the score is computed directly — over the
//! 16 arcs of 9, the smallest saturated difference to the centre; the best arc's minimum `m`
//! means "a corner for every `t < m`" — for 32 pixels at once, so that it compiles to
//! byte-wide vector minima. The circle is imageproc 0.25's, whose points 4 and 8 are swapped
//! against the standard order (fixed in 0.27): the rectifier was tuned with it, and the
//! standard circle measured worse here (3.2° off on the drift test of `tests/rectify.rs`,
//! limit 1.5°; on rendered manoeuvres a median direction error of 0.6° against 0.4°, and two
//! backlit pairs accepted more than 10° off).
//!
//! **BRIEF** (Calonder et al. 2010): bit i of a keypoint's descriptor says whether the 5x5
//! box mean (integer, clipped at the border) at the first point of test i is below that at
//! its second. The means of the whole image are computed once from the integral image
//! instead of four integral reads per test point. imageproc shifts the first test of each
//! 128-bit word out of it, so tests 0 and 128 never count; so here.

use multiversion::multiversion;

/// The circle of radius 3 in imageproc 0.25's order: clockwise from the top, but with the
/// right (3, 0) and bottom (0, 3) points exchanged (see the module notes).
pub const CIRCLE: [(i32, i32); 16] = [
    (0, -3),
    (1, -3),
    (2, -2),
    (3, -1),
    (0, 3),
    (3, 1),
    (2, 2),
    (1, 3),
    (3, 0),
    (-1, 3),
    (-2, 2),
    (-3, 1),
    (-3, 0),
    (-3, -1),
    (-2, -2),
    (-1, -3),
];

/// Pixels per kernel call.
const N: usize = 32;

/// Largest over the 16 arcs of 9 contiguous circle pixels of the smallest difference in one
/// direction, for the 32 pixels starting at `at` (row-major index in an image of width `w`;
/// the circles must lie inside the image).
#[multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn arc_minima(img: &[u8], w: usize, at: usize, out: &mut [u8; N]) {
    let c: &[u8; N] = img[at..at + N].try_into().expect("N pixels");
    let mut bright = [[0u8; N]; 16];
    let mut dark = [[0u8; N]; 16];
    for (i, &(dx, dy)) in CIRCLE.iter().enumerate() {
        let o = (at as isize + dy as isize * w as isize + dx as isize) as usize;
        let p: &[u8; N] = img[o..o + N].try_into().expect("N pixels");
        for j in 0..N {
            bright[i][j] = p[j].saturating_sub(c[j]);
            dark[i][j] = c[j].saturating_sub(p[j]);
        }
    }
    // Minimum over arcs by doubling: runs of 2, 4, 8, then 8 + the 9th.
    #[inline(always)]
    fn run(a: &[[u8; N]; 16], k: usize, out: &mut [[u8; N]; 16]) {
        for s in 0..16 {
            let (p, q) = (&a[s], &a[(s + k) % 16]);
            for j in 0..N {
                out[s][j] = p[j].min(q[j]);
            }
        }
    }
    // A nested function that is always inlined, not a closure: each version of this function
    // then compiles it with its own target features (a closure was compiled once, without
    // them, and called from every version: the AVX2 one ran this part on SSE2).
    #[inline(always)]
    fn arcs(d: &[[u8; N]; 16]) -> [u8; N] {
        let (mut r2, mut r4) = ([[0u8; N]; 16], [[0u8; N]; 16]);
        run(d, 1, &mut r2);
        run(&r2, 2, &mut r4);
        run(&r4, 4, &mut r2);
        let mut best = [0u8; N];
        for s in 0..16 {
            let (r8, ninth) = (&r2[s], &d[(s + 8) % 16]);
            for j in 0..N {
                best[j] = best[j].max(r8[j].min(ninth[j]));
            }
        }
        best
    }
    let (b, d) = (arcs(&bright), arcs(&dark));
    for j in 0..N {
        out[j] = b[j].max(d[j]);
    }
}

/// For row `y` of a `w`-wide image, the arc minimum `m` of every column in `x0..x1` into
/// `out[x0..x1]`: the pixel is a corner at every threshold below `m`, with score `m − 1`.
/// Needs `3 <= y < h − 3`, `x0 >= 3`, `x1 <= w − 3` and `w >= N + 6`.
pub fn row_arc_minima(img: &[u8], w: usize, y: usize, x0: usize, x1: usize, out: &mut [u8]) {
    assert!(x0 >= 3 && x1 + 3 <= w && w >= N + 6 && out.len() >= x1);
    let mut x = x0;
    let mut chunk = [0u8; N];
    while x < x1 {
        // The last chunk is moved back to fit (it recomputes a few pixels).
        let s = x.min(w - 3 - N);
        arc_minima(img, w, y * w + s, &mut chunk);
        let end = (s + N).min(x1);
        out[x..end].copy_from_slice(&chunk[x - s..end - s]);
        x = end;
    }
}

/// The mean (rounded down) of the 5x5 box around every pixel, the box clipped to the image
/// — imageproc's `local_pixel_average` at radius 2, for the whole image.
pub fn box5_means(img: &image::GrayImage) -> Vec<u8> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    // (w + 1) x (h + 1), a zero row and column first.
    let ii: image::ImageBuffer<image::Luma<u32>, Vec<u32>> =
        imageproc::integral_image::integral_image(img);
    let ii = ii.as_raw();
    let iw = w + 1;
    let mut out = vec![0u8; w * h];
    for (y, row) in out.chunks_exact_mut(w).enumerate() {
        let (y0, y1) = (y.saturating_sub(2), (y + 3).min(h));
        let (top, bottom) = (&ii[y0 * iw..(y0 + 1) * iw], &ii[y1 * iw..(y1 + 1) * iw]);
        let mean = |x: usize| {
            let (x0, x1) = (x.saturating_sub(2), (x + 3).min(w));
            let sum = bottom[x1] + top[x0] - top[x1] - bottom[x0];
            (sum / ((y1 - y0) * (x1 - x0)) as u32) as u8
        };
        if y1 - y0 == 5 && w >= 5 {
            // Whole boxes: a division by the constant 25, which vectorises.
            let n = w - 4;
            let (b3, t0) = (&bottom[5..5 + n], &top[..n]);
            let (t3, b0) = (&top[5..5 + n], &bottom[..n]);
            for (k, o) in row[2..w - 2].iter_mut().enumerate() {
                *o = ((b3[k] + t0[k] - t3[k] - b0[k]) / 25) as u8;
            }
            for x in [0, 1, w - 2, w - 1] {
                row[x] = mean(x);
            }
        } else {
            for (x, o) in row.iter_mut().enumerate() {
                *o = mean(x);
            }
        }
    }
    out
}

/// A keypoint with its BRIEF-256 descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feature {
    pub x: u32,
    pub y: u32,
    pub bits: [u64; 4],
}

impl Feature {
    /// Hamming distance between two descriptors (0..=256).
    pub fn hamming(&self, other: &Feature) -> u32 {
        hamming_bits(&self.bits, &other.bits)
    }
}

/// Hamming distance between two 256-bit descriptors. Always inlined, so that a caller compiled
/// for the popcount instruction (the rectifier's multiversioned search) counts with it.
#[inline(always)]
pub fn hamming_bits(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (0..4).map(|i| (a[i] ^ b[i]).count_ones()).sum()
}

/// BRIEF descriptors of `points` from the image's box means ([`box5_means`]) and 256 tests,
/// each two offsets from the keypoint; tests 0 and 128 are not used (see the module notes).
/// Every test point must lie inside the image.
pub fn describe(
    means: &[u8],
    w: usize,
    points: &[(u32, u32)],
    tests: &[[(i32, i32); 2]; 256],
) -> Vec<Feature> {
    // Tests as index offsets in the image.
    let rel: Vec<[isize; 2]> = tests
        .iter()
        .map(|t| t.map(|(dx, dy)| dy as isize * w as isize + dx as isize))
        .collect();
    points
        .iter()
        .map(|&(x, y)| {
            let at = y as isize * w as isize + x as isize;
            let mut bits = [0u64; 4];
            for (i, [p, q]) in rel.iter().enumerate() {
                if i % 128 != 0 {
                    let lower = means[(at + p) as usize] < means[(at + q) as usize];
                    bits[i / 64] |= (lower as u64) << (i % 64);
                }
            }
            Feature { x, y, bits }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The definition, literally: the largest t (0..=254) at which 9 contiguous circle pixels
    /// are all > c + t or all < c − t; None if not a corner even at t = 0.
    fn score_by_definition(img: &[u8], w: usize, x: usize, y: usize) -> Option<u8> {
        let c = img[y * w + x] as i32;
        let p: Vec<i32> = CIRCLE
            .iter()
            .map(|&(dx, dy)| img[(y as i32 + dy) as usize * w + (x as i32 + dx) as usize] as i32)
            .collect();
        let corner = |t: i32| {
            (0..16).any(|s| {
                (0..9).all(|k| p[(s + k) % 16] > c + t) || (0..9).all(|k| p[(s + k) % 16] < c - t)
            })
        };
        (0..=254).rev().find(|&t| corner(t)).map(|t| t as u8)
    }

    #[test]
    fn scores_equal_the_definition_on_random_and_blocky_images() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (w, h) = (71, 20);
        // Noise, and blocks (where real corners with long arcs occur).
        let noise: Vec<u8> = (0..w * h).map(|_| rng.random()).collect();
        let blocks: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                [30u8, 200, 90, 250][(x / 7 + y / 5) % 4] ^ (rng.random::<u8>() & 3)
            })
            .collect();
        for img in [&noise, &blocks] {
            let mut out = vec![0u8; w];
            let mut corners = 0;
            for y in 3..h - 3 {
                row_arc_minima(img, w, y, 3, w - 3, &mut out);
                for (x, &m) in out.iter().enumerate().take(w - 3).skip(3) {
                    let want = score_by_definition(img, w, x, y);
                    let got = (m > 0).then(|| m - 1);
                    assert_eq!(got, want, "pixel ({x}, {y})");
                    corners += want.is_some() as usize;
                }
            }
            assert!(corners > 20, "the image has corners to test ({corners})");
        }
    }

    #[test]
    fn a_bright_square_corner_scores_its_contrast() {
        // A square of 180 on 40 whose top-left pixel is (10, 10). From that pixel, the
        // circle points with dx < 0 or dy < 0 lie outside: positions 9..=15 and 0..=3, 11
        // contiguous, each darker by 140, so the arc minimum is 140 (score 139).
        let (w, h) = (40, 24);
        let img: Vec<u8> = (0..w * h)
            .map(|i| if i % w >= 10 && i / w >= 10 { 180 } else { 40 })
            .collect();
        let mut out = vec![0u8; w];
        row_arc_minima(&img, w, 10, 3, w - 3, &mut out);
        assert_eq!(out[10], 140, "corner pixel");
        // On the top edge, away from the corner: 7 points outside (dy < 0: 13..=15, 0..=3),
        // the 9 others equal to the centre — no arc of 9, not a corner.
        assert_eq!(out[20], 0, "edge pixel");
        // A pixel in the flat inside: no difference at all.
        row_arc_minima(&img, w, 16, 3, w - 3, &mut out);
        assert_eq!(out[20], 0, "flat pixel");
    }

    #[test]
    fn box_means_and_descriptors_by_hand() {
        // A ramp img[y][x] = x + 10 y: the 5x5 mean around (x, y) is x + 10 y; at the corner
        // (0, 0) the box is the 3x3 block of 0..=2 and 0..=20: mean 11.
        let (w, h) = (12, 9);
        let img = image::GrayImage::from_fn(w, h, |x, y| image::Luma([(x + 10 * y) as u8]));
        let m = box5_means(&img);
        let w = w as usize;
        assert_eq!(m[4 * w + 5], 45);
        assert_eq!(m[0], 11);
        // Tests comparing left with right (brighter: bit set), right with left (clear), up
        // with down (set), and test 0 (never counted); the others compare a point with
        // itself (clear).
        let mut tests = [[(0, 0), (0, 0)]; 256];
        tests[0] = [(-1, 0), (1, 0)];
        tests[1] = [(-1, 0), (1, 0)];
        tests[64] = [(1, 0), (-1, 0)];
        tests[255] = [(0, -1), (0, 1)];
        let f = describe(&m, w, &[(5, 4)], &tests);
        assert_eq!(f[0].bits, [2, 0, 0, 1 << 63]);
        let g = Feature {
            bits: [u64::MAX; 4],
            ..f[0]
        };
        assert_eq!(f[0].hamming(&g), 254);
    }
}
