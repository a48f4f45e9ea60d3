//! Dense disparity in memory, its 16-bit file form, and the 0–255 map the network sees.
//!
//! Normalisation (paper §4.3: "We normalize the disparity map in range 0 to 255 ... This
//! normalization essentially takes care of varying baselines"): disparity is `d = f·B / Z`, so
//! the same scene seen with another baseline `B` (or focal length) differs by one factor. The
//! map is therefore divided by a robust scale of itself — a high percentile of the valid
//! disparities — and clamped:
//!
//! `grey = round(min(255, 255·d / d_p))`, `d_p` = the `high_percentile` of valid `d`.
//!
//! Any factor cancels, so one scene gives the same map at any baseline. Zero disparity
//! (infinitely far) stays black; no offset is subtracted, so grey is the depth ratio
//! `Z_p / Z`, and "dark = far, bright = near" keeps its meaning across maps. Outliers: the few
//! pixels above the percentile (speckle matches with huge disparity) saturate at 255 instead of
//! darkening the whole map. Invalid pixels (NaN, ±inf, negative — "no estimate") are excluded
//! from the statistics and painted `invalid_grey`, 255 by default: a hole must never look like
//! free space. deepfly-stereo fills holes before this step, so it matters only for maps from
//! elsewhere.

use crate::boxes::FrameSize;
use image::GrayImage;
use serde::{Deserialize, Serialize};

/// A dense float disparity map of the left view, row-major, top row first. Pixels without an
/// estimate hold a non-finite value (`f32::INFINITY` when decoded from file, as in the PFMs of
/// `../shared/stereo`).
#[derive(Debug, Clone, PartialEq)]
pub struct DisparityMap {
    pub size: FrameSize,
    pub data: Vec<f32>,
}

/// Why a disparity buffer is unusable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DisparityError {
    #[error("disparity buffer has {got} values, a {size} map needs {expected}")]
    WrongLength {
        size: FrameSize,
        expected: usize,
        got: usize,
    },
}

/// Whether a disparity value is an estimate.
#[inline(always)]
pub fn is_valid(d: f32) -> bool {
    d.is_finite() && d >= 0.0
}

impl DisparityMap {
    pub fn new(size: FrameSize, data: Vec<f32>) -> Result<Self, DisparityError> {
        let expected = size.width as usize * size.height as usize;
        if data.len() != expected {
            return Err(DisparityError::WrongLength {
                size,
                expected,
                got: data.len(),
            });
        }
        Ok(Self { size, data })
    }

    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[y as usize * self.size.width as usize + x as usize]
    }

    /// 16-bit file form, KITTI's convention: `round(d · 256)`, 0 = no estimate. Valid values
    /// below 1/512 px are stored as 1 (1/256 px) so they stay distinct from "no estimate";
    /// values above 255.996 px saturate at 65535.
    pub fn to_u16(&self) -> Vec<u16> {
        self.data
            .iter()
            .map(|&d| {
                if is_valid(d) {
                    (d * 256.0).round().clamp(1.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect()
    }

    /// Inverse of [`DisparityMap::to_u16`]: `v / 256`, 0 → `f32::INFINITY` (no estimate).
    pub fn from_u16(size: FrameSize, values: &[u16]) -> Result<Self, DisparityError> {
        let data = values
            .iter()
            .map(|&v| {
                if v == 0 {
                    f32::INFINITY
                } else {
                    v as f32 / 256.0
                }
            })
            .collect();
        Self::new(size, data)
    }
}

/// Why a PFM file cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum PfmError {
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a greyscale PFM: {reason}", path.display())]
    Format {
        path: std::path::PathBuf,
        reason: String,
    },
}

/// Parses greyscale PFM bytes (`Pf`, width height, scale: negative = little-endian; rows
/// bottom-to-top, as Middlebury and `../shared/stereo` store them). Non-finite values are kept
/// (they mean "no estimate").
pub fn parse_pfm(bytes: &[u8]) -> Result<DisparityMap, String> {
    // Three whitespace-separated header tokens after the magic, then one whitespace byte.
    let mut pos = 0;
    let mut token = || -> Result<String, String> {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos || pos - start > 32 {
            return Err("truncated or malformed header".into());
        }
        Ok(String::from_utf8_lossy(&bytes[start..pos]).into_owned())
    };
    let magic = token()?;
    if magic == "PF" {
        return Err("colour PFM (PF); disparity must be greyscale (Pf)".into());
    }
    if magic != "Pf" {
        return Err(format!("magic is `{magic}`, expected `Pf`"));
    }
    let w: u32 = token()?
        .parse()
        .map_err(|_| "width is not a number".to_string())?;
    let h: u32 = token()?
        .parse()
        .map_err(|_| "height is not a number".to_string())?;
    let scale: f32 = token()?
        .parse()
        .map_err(|_| "scale is not a number".to_string())?;
    if w == 0 || h == 0 || scale == 0.0 || !scale.is_finite() {
        return Err(format!("bad header: {w}x{h}, scale {scale}"));
    }
    let data_start = pos + 1;
    let n = w as usize * h as usize;
    let need = n.checked_mul(4).ok_or("size overflows")?;
    let Some(body) = bytes.get(data_start..).filter(|b| b.len() >= need) else {
        return Err(format!(
            "{} bytes of data, a {w}x{h} map needs {need}",
            bytes.len().saturating_sub(data_start)
        ));
    };
    let little = scale < 0.0;
    let (wu, hu) = (w as usize, h as usize);
    let mut data = vec![0.0f32; n];
    for (i, c) in body[..need].chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        // File row r counts from the bottom.
        let (r, x) = (i / wu, i % wu);
        data[(hu - 1 - r) * wu + x] = v;
    }
    DisparityMap::new(FrameSize::new(w, h), data).map_err(|e| e.to_string())
}

/// Reads a greyscale PFM file (see [`parse_pfm`]).
pub fn read_pfm(path: &std::path::Path) -> Result<DisparityMap, PfmError> {
    let bytes = std::fs::read(path).map_err(|source| PfmError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_pfm(&bytes).map_err(|reason| PfmError::Format {
        path: path.to_path_buf(),
        reason,
    })
}

/// PFM bytes of a map: `Pf`, little-endian (scale -1), rows bottom-to-top; "no estimate" is
/// written as `inf`, as in `../shared/stereo`.
pub fn pfm_bytes(map: &DisparityMap) -> Vec<u8> {
    let (w, h) = (map.size.width as usize, map.size.height as usize);
    let mut out = format!("Pf\n{w} {h}\n-1\n").into_bytes();
    out.reserve(w * h * 4);
    for r in (0..h).rev() {
        for &v in &map.data[r * w..(r + 1) * w] {
            let v = if is_valid(v) { v } else { f32::INFINITY };
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Writes a PFM file atomically.
pub fn write_pfm(path: &std::path::Path, map: &DisparityMap) -> std::io::Result<()> {
    crate::atomic::write_atomic(path, &pfm_bytes(map))
}

/// How disparity becomes the 0–255 map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NormaliseConfig {
    /// Percentile (0–100, nearest rank) of the valid disparities that maps to grey 255.
    pub high_percentile: f32,
    /// Grey value of pixels without an estimate (255: unknown is treated as an obstacle).
    pub invalid_grey: u8,
}

impl Default for NormaliseConfig {
    fn default() -> Self {
        Self {
            high_percentile: 99.0,
            invalid_grey: 255,
        }
    }
}

impl NormaliseConfig {
    /// Checks the values a config file may have got wrong; names the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.high_percentile > 0.0 && self.high_percentile <= 100.0) {
            return Err(format!(
                "normalise.high_percentile must be in (0, 100], got {}",
                self.high_percentile
            ));
        }
        Ok(())
    }
}

/// Nearest-rank percentile: the value at rank `ceil(p/100 · n)` (1-based) of the sorted
/// values; `None` for no values.
pub fn percentile(values: &mut [f32], p: f32) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let n = values.len();
    let rank = ((p as f64 / 100.0) * n as f64).ceil().clamp(1.0, n as f64) as usize;
    let (_, v, _) = values.select_nth_unstable_by(rank - 1, f32::total_cmp);
    Some(*v)
}

/// The disparity that maps to 255 for this map: the configured percentile of valid values.
/// `None` when no pixel has an estimate.
pub fn normalisation_scale(map: &DisparityMap, cfg: &NormaliseConfig) -> Option<f32> {
    // Radix select, the same value as `percentile` on the valid values: valid values are
    // finite and >= 0, so their bit patterns sort as they do (−0.0, the one exception, goes
    // with +0.0 into bucket 0, where `total_cmp` orders the two as `percentile` does). One
    // pass counts the values per bucket of the top 16 bits, a second collects the bucket that
    // holds the rank — a 640x368 map in about a tenth of the time of a full selection.
    let key = |d: f32| (d.to_bits() & 0x7FFF_FFFF) >> 16;
    let mut hist = vec![0u32; 1 << 15];
    let mut n = 0usize;
    for &d in &map.data {
        if is_valid(d) {
            hist[key(d) as usize] += 1;
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let rank = ((cfg.high_percentile as f64 / 100.0) * n as f64)
        .ceil()
        .clamp(1.0, n as f64) as usize;
    let (mut below, mut bucket) = (0usize, 0u32);
    for (b, &c) in hist.iter().enumerate() {
        if below + c as usize >= rank {
            bucket = b as u32;
            break;
        }
        below += c as usize;
    }
    let mut inside: Vec<f32> = map
        .data
        .iter()
        .copied()
        .filter(|&d| is_valid(d) && key(d) == bucket)
        .collect();
    let (_, v, _) = inside.select_nth_unstable_by(rank - below - 1, f32::total_cmp);
    Some(*v)
}

/// `v.round() as u8` for `v` in [0, 255] (half away from zero) without a call to libm's
/// `roundf` per pixel (baseline x86-64 has no rounding instruction): exact, because the
/// truncation and the fraction of a value under 2²³ are exact in f32.
#[inline(always)]
fn round_grey(v: f32) -> u8 {
    let t = v as u32;
    (t + (v - t as f32 >= 0.5) as u32) as u8
}

/// The 0–255 greyscale map of a disparity map (see the module documentation).
pub fn normalise(map: &DisparityMap, cfg: &NormaliseConfig) -> GrayImage {
    let scale = normalisation_scale(map, cfg).unwrap_or(0.0);
    let mut pixels = vec![0u8; map.data.len()];
    greys(&map.data, scale, cfg.invalid_grey, &mut pixels);
    GrayImage::from_raw(map.size.width, map.size.height, pixels)
        .expect("DisparityMap::new checked the length")
}

/// The grey of every disparity: `invalid` for no estimate, 0 for all-zero maps (`scale` 0:
/// every estimate infinitely far), else `255·d / scale` rounded, at most 255. Branch-free per
/// pixel (the grey is computed for every value and then chosen), so that it vectorises: the
/// same operations per value as the scalar loop, so the same bytes.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.1", "aarch64+neon"))]
fn greys(data: &[f32], scale: f32, invalid: u8, out: &mut [u8]) {
    let zero = scale <= 0.0;
    for (o, &d) in out.iter_mut().zip(data) {
        let g = round_grey((255.0 * d / scale).min(255.0));
        let g = if zero { 0 } else { g };
        *o = if is_valid(d) { g } else { invalid };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_nearest_rank() {
        // 1..=10: the 90th percentile is rank ceil(9) = 9 -> 9; the 95th is rank 10 -> 10;
        // the 1st is rank 1 -> 1.
        let mut v: Vec<f32> = (1..=10).rev().map(|i| i as f32).collect();
        assert_eq!(percentile(&mut v, 90.0), Some(9.0));
        assert_eq!(percentile(&mut v, 95.0), Some(10.0));
        assert_eq!(percentile(&mut v, 1.0), Some(1.0));
        assert_eq!(percentile(&mut [], 50.0), None);
    }

    #[test]
    fn scale_and_rounding_equal_the_plain_definitions() {
        // The radix selection against `percentile` (a full selection), and `round_grey`
        // against `f32::round`, on maps with repeats, zeros (both signs), holes, values that
        // share a bucket and values spread over many.
        let mut seed = 9u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as u32
        };
        for case in 0..40 {
            let data: Vec<f32> = (0..1 + case * 37)
                .map(|_| match next() % 8 {
                    0 => f32::NAN,
                    1 => -0.0,
                    2 => 0.0,
                    3 => 3.0 + (next() % 4) as f32 * 1e-6,
                    4 => -1.0,
                    _ => (next() % 100_000) as f32 / 997.0,
                })
                .collect();
            let map = DisparityMap::new(FrameSize::new(data.len() as u32, 1), data).unwrap();
            for p in [1.0, 50.0, 99.0, 100.0] {
                let cfg = NormaliseConfig {
                    high_percentile: p,
                    ..NormaliseConfig::default()
                };
                let mut valid: Vec<f32> =
                    map.data.iter().copied().filter(|&d| is_valid(d)).collect();
                let want = percentile(&mut valid, p);
                let got = normalisation_scale(&map, &cfg);
                assert_eq!(
                    got.map(f32::to_bits),
                    want.map(f32::to_bits),
                    "case {case} p {p}"
                );
            }
        }
        for i in 0..=255 * 64 {
            let v = i as f32 / 64.0;
            for v in [v, f32::from_bits(v.to_bits().saturating_sub(1)), 0.49999997] {
                assert_eq!(round_grey(v), v.round() as u8, "{v}");
            }
        }
    }

    #[test]
    fn normalise_by_hand() {
        // Ten valid values 1..=10 plus an outlier 100 and a hole. 11 valid values: the 90th
        // percentile is rank ceil(9.9) = 10 -> 10. Grey = round(255 d / 10):
        // 1 -> 25.5 -> 26 (round half away from zero), 5 -> 127.5 -> 128, 10 -> 255,
        // 100 -> clamped 255, inf -> invalid_grey.
        let mut data: Vec<f32> = (1..=10).map(|i| i as f32).collect();
        data.push(100.0);
        data.push(f32::INFINITY);
        let map = DisparityMap::new(FrameSize::new(4, 3), data).unwrap();
        let cfg = NormaliseConfig {
            high_percentile: 90.0,
            invalid_grey: 200,
        };
        let g = normalise(&map, &cfg);
        assert_eq!(
            g.as_raw(),
            &vec![26, 51, 77, 102, 128, 153, 179, 204, 230, 255, 255, 200]
        );
    }

    /// `normalise` (its vectorised grey pass) equals the per-pixel definition — invalid grey
    /// for no estimate, else `round(min(255·d / scale, 255))` with the scale from the plain
    /// percentile and `f32::round` — on a map long enough for the vector loop, holes of every
    /// kind mixed in; and an all-zero map is black.
    #[test]
    fn normalise_equals_its_definition() {
        let mut seed = 3u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as u32
        };
        let data: Vec<f32> = (0..1000)
            .map(|_| match next() % 10 {
                0 => f32::NAN,
                1 => f32::INFINITY,
                2 => -2.5,
                3 => -0.0,
                _ => (next() % 70_000) as f32 / 1000.0,
            })
            .collect();
        let cfg = NormaliseConfig {
            high_percentile: 95.0,
            invalid_grey: 211,
        };
        let mut valid: Vec<f32> = data.iter().copied().filter(|&d| is_valid(d)).collect();
        let scale = percentile(&mut valid, 95.0).unwrap();
        let want: Vec<u8> = data
            .iter()
            .map(|&d| {
                if !d.is_finite() || d < 0.0 {
                    211
                } else {
                    (255.0 * d / scale).min(255.0).round() as u8
                }
            })
            .collect();
        let map = DisparityMap::new(FrameSize::new(40, 25), data).unwrap();
        assert_eq!(normalise(&map, &cfg).as_raw(), &want);
        let zero = DisparityMap::new(FrameSize::new(40, 1), vec![0.0; 40]).unwrap();
        assert_eq!(normalise(&zero, &cfg).as_raw(), &vec![0; 40]);
    }

    #[test]
    fn degenerate_maps() {
        let size = FrameSize::new(2, 2);
        let far = DisparityMap::new(size, vec![0.0; 4]).unwrap();
        assert_eq!(
            normalise(&far, &NormaliseConfig::default()).as_raw(),
            &vec![0; 4]
        );
        let none = DisparityMap::new(size, vec![f32::NAN, -1.0, f32::INFINITY, f32::NEG_INFINITY])
            .unwrap();
        assert_eq!(
            normalise(&none, &NormaliseConfig::default()).as_raw(),
            &vec![255; 4]
        );
        assert!(DisparityMap::new(size, vec![0.0; 3]).is_err());
    }

    /// One scene, two baselines: depth Z per pixel, d = f B / Z with B = 0.25 m and 0.18 m.
    #[test]
    fn same_scene_two_baselines_same_map() {
        let size = FrameSize::new(64, 40);
        let f = 396.17782f32;
        let depth: Vec<f32> = (0..size.width * size.height)
            .map(|i| {
                let (x, y) = (i % size.width, i / size.width);
                // Far background 40 m, a near pole at 2.5 m, a ground ramp, one hole.
                if (20..26).contains(&x) {
                    2.5
                } else if y > 25 {
                    1.5 * 40.0 / (y - 24) as f32
                } else if x == 3 && y == 3 {
                    f32::NAN
                } else {
                    40.0
                }
            })
            .collect();
        let at = |b: f32| {
            let d = depth
                .iter()
                .map(|&z| if z.is_nan() { f32::INFINITY } else { f * b / z });
            normalise(
                &DisparityMap::new(size, d.collect()).unwrap(),
                &NormaliseConfig::default(),
            )
        };
        let (a, b) = (at(0.25), at(0.18));
        let worst = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(p, q)| (*p as i32 - *q as i32).abs())
            .max()
            .unwrap();
        assert!(worst <= 1, "maps differ by {worst} grey levels");
        // And the map is not trivially flat: pole bright, background dark.
        assert_eq!(a.get_pixel(22, 10).0[0], 255);
        assert!(a.get_pixel(40, 10).0[0] < 30);
    }

    #[test]
    fn pfm_by_hand_and_round_trip() {
        // A 2x2 little-endian PFM: file rows bottom-to-top, so the first file row (1, 2) is
        // the bottom image row.
        let mut bytes = b"Pf\n2 2\n-1.0\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, f32::INFINITY] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let m = parse_pfm(&bytes).unwrap();
        assert_eq!(m.size, FrameSize::new(2, 2));
        assert_eq!(m.get(0, 0), 3.0);
        assert!(m.get(1, 0).is_infinite());
        assert_eq!((m.get(0, 1), m.get(1, 1)), (1.0, 2.0));
        // Big-endian (positive scale) reads the same numbers.
        let mut be = b"Pf 2 2 1\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, 4.0] {
            be.extend_from_slice(&v.to_be_bytes());
        }
        assert_eq!(parse_pfm(&be).unwrap().data, vec![3.0, 4.0, 1.0, 2.0]);
        // Our writer's bytes parse back to the same map; NaN becomes inf.
        let mut src = m.clone();
        src.data[1] = f32::NAN;
        let back = parse_pfm(&pfm_bytes(&src)).unwrap();
        assert_eq!(back.data[0], 3.0);
        assert!(back.data[1].is_infinite());
        assert_eq!(&back.data[2..], &[1.0, 2.0]);
        // Bad files: truncated data, colour, garbage.
        assert!(
            parse_pfm(&bytes[..bytes.len() - 1])
                .unwrap_err()
                .contains("needs 16")
        );
        assert!(
            parse_pfm(b"PF\n1 1\n-1\n0000")
                .unwrap_err()
                .contains("colour")
        );
        assert!(parse_pfm(b"P6\n1 1\n255\n").is_err());
        assert!(parse_pfm(b"").is_err());
        assert!(parse_pfm(b"Pf\n0 5\n-1\n").is_err());
    }

    #[test]
    fn reads_the_shared_ground_truth() {
        let Some(path) = crate::shared::locate("stereo/cones/gt_disp.pfm") else {
            return;
        };
        let m = read_pfm(&path).unwrap();
        // meta.json: 450x375, disparities 5.5..55 where known.
        assert_eq!(m.size, FrameSize::new(450, 375));
        let known: Vec<f32> = m.data.iter().copied().filter(|v| v.is_finite()).collect();
        let max = known.iter().copied().fold(0.0, f32::max);
        let min = known.iter().copied().fold(f32::MAX, f32::min);
        assert_eq!((min, max), (5.5, 55.0));
    }

    #[test]
    fn u16_round_trip() {
        let size = FrameSize::new(3, 2);
        let m = DisparityMap::new(size, vec![0.0, 1.5, 16383.0 / 256.0, f32::NAN, -2.0, 300.0])
            .unwrap();
        let v = m.to_u16();
        // 0 -> 1 (kept distinct from "none"), 1.5*256 = 384, (16383/256)*256 = 16383.
        assert_eq!(v, vec![1, 384, 16383, 0, 0, 65535]);
        let back = DisparityMap::from_u16(size, &v).unwrap();
        assert_eq!(back.data[1], 1.5);
        assert_eq!(back.data[2], 16383.0 / 256.0);
        assert!(back.data[3].is_infinite());
    }
}
