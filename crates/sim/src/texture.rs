//! Procedural surface textures as mip-mapped tiles.
//!
//! Stereo needs texture to match, and fails on textureless surfaces (paper Fig. 8), so worlds
//! use both. Each texture kind is a seamless 512 x 512 tile, generated once per process from
//! periodic value noise and the kind's pattern (bricks, boards, bark furrows...), with a mip
//! chain; a surface point is mapped onto the tile by planar projection along its normal's
//! dominant axis and sampled at the level of the pixel footprint, so distant surfaces are
//! band-limited as a real lens and sensor would make them, instead of aliasing.

use crate::geom::V3;
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

/// The look of a surface.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Texture {
    /// Uniform: a white wall, stereo's failure case.
    Plain,
    /// Multi-octave value noise: plaster, paint, generic.
    Noise,
    /// Vertical furrows: tree bark.
    Bark,
    /// Fine blades over patches: grass.
    Grass,
    /// Brick courses with mortar.
    Brick,
    /// Fine grain with stains: concrete.
    Concrete,
    /// Blotchy lit leaves and dark gaps.
    Foliage,
    /// Dark fine grain: roads.
    Asphalt,
    /// Boards with gaps: fences, furniture, steps.
    Wood,
}

const KINDS: usize = 9;

impl Texture {
    fn index(self) -> usize {
        self as usize
    }
}

/// A material: texture, base reflectance, tile size and contrast.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Material {
    pub texture: Texture,
    /// Mean reflectance, 0–1.
    pub albedo: f32,
    /// Metres covered by one texture tile.
    pub scale: f32,
    /// Contrast of the pattern around the mean, 0–1.
    pub contrast: f32,
}

impl Material {
    pub const fn new(texture: Texture, albedo: f32, scale: f32, contrast: f32) -> Self {
        Self {
            texture,
            albedo,
            scale,
            contrast,
        }
    }

    /// Reflectance at surface point `p` with unit normal `n`, seen with a pixel footprint of
    /// `footprint` metres; `seed` shifts the pattern so that neighbouring objects differ.
    #[inline]
    pub fn reflectance(&self, p: V3, n: V3, footprint: f32, seed: u32) -> f32 {
        self.reflectance_at(p, n, footprint, pattern_offset(seed))
    }

    /// [`Material::reflectance`] with the pattern offset of [`pattern_offset`] precomputed.
    #[inline(always)]
    pub fn reflectance_at(&self, p: V3, n: V3, footprint: f32, off: (f32, f32)) -> f32 {
        if self.texture == Texture::Plain || self.contrast == 0.0 {
            return self.albedo;
        }
        let (ax, ay, az) = (n.x.abs(), n.y.abs(), n.z.abs());
        // Horizontal faces: (x, y); vertical faces: (along the face, z).
        let (u, v) = if az >= ax && az >= ay {
            (p.x, p.y)
        } else if ax >= ay {
            (p.y, p.z)
        } else {
            (p.x, p.z)
        };
        let inv = TILE as f32 / self.scale;
        let t = tiles()[self.texture.index()].sample(
            (u + off.0) * inv,
            (v + off.1) * inv,
            footprint * inv,
        );
        (self.albedo * (1.0 + self.contrast * t)).clamp(0.0, 1.0)
    }
}

/// Where on the tile an object's pattern starts (metres), from its seed.
pub fn pattern_offset(seed: u32) -> (f32, f32) {
    let h = hash2(seed as i32, 77, 5);
    let g = hash2(seed as i32, 91, 6);
    (h * 97.0, g * 89.0)
}

/// Tile side in texels (a power of two).
pub const TILE: usize = 512;

/// A square, seamless texture with its mip chain; values about [-1, 1], mean about 0.
pub struct Tile {
    /// Level 0 is `TILE` wide, each next level half as wide.
    levels: Vec<Vec<f32>>,
}

impl Tile {
    fn new(base: Vec<f32>) -> Tile {
        let mut levels = vec![base];
        let mut n = TILE;
        while n > 1 {
            let prev = levels.last().expect("level 0 exists");
            let m = n / 2;
            let mut next = vec![0.0; m * m];
            for y in 0..m {
                for x in 0..m {
                    let at = |xx: usize, yy: usize| prev[yy * n + xx];
                    next[y * m + x] = 0.25
                        * (at(2 * x, 2 * y)
                            + at(2 * x + 1, 2 * y)
                            + at(2 * x, 2 * y + 1)
                            + at(2 * x + 1, 2 * y + 1));
                }
            }
            levels.push(next);
            n = m;
        }
        Tile { levels }
    }

    /// Bilinear sample at texel coordinates `(u, v)` (wrapping) on the mip level whose texels
    /// are about `footprint` level-0 texels wide.
    #[inline(always)]
    pub fn sample(&self, u: f32, v: f32, footprint: f32) -> f32 {
        // round(log2(footprint)) from the float's exponent: floor(log2(x·√2)).
        let e = ((footprint.max(1.0) * std::f32::consts::SQRT_2).to_bits() >> 23) as i32 - 127;
        let level = (e.max(0) as usize).min(self.levels.len() - 1);
        let n = TILE >> level;
        let scale = 1.0 / (1u32 << level) as f32;
        let (x, y) = (u * scale - 0.5, v * scale - 0.5);
        // floor without a libm call (baseline x86-64 has no rounding instruction); at exact
        // negative integers this gives x - 1 with weight 1 on the next texel: the same value.
        let (ix, iy) = (x as i64 - (x < 0.0) as i64, y as i64 - (y < 0.0) as i64);
        let (tx, ty) = (x - ix as f32, y - iy as f32);
        let mask = n as i64 - 1;
        let (x0, y0) = (ix & mask, iy & mask);
        let (x1, y1) = ((x0 + 1) & mask, (y0 + 1) & mask);
        let l = &self.levels[level];
        let at = |xx: i64, yy: i64| l[(yy as usize) * n + xx as usize];
        let a = at(x0, y0) + (at(x1, y0) - at(x0, y0)) * tx;
        let b = at(x0, y1) + (at(x1, y1) - at(x0, y1)) * tx;
        a + (b - a) * ty
    }
}

/// The tiles of every texture kind, generated on first use (about 0.2 s for all).
pub fn tiles() -> &'static [Tile; KINDS] {
    static T: OnceLock<[Tile; KINDS]> = OnceLock::new();
    T.get_or_init(|| {
        let kinds = [
            Texture::Plain,
            Texture::Noise,
            Texture::Bark,
            Texture::Grass,
            Texture::Brick,
            Texture::Concrete,
            Texture::Foliage,
            Texture::Asphalt,
            Texture::Wood,
        ];
        // Plain threads taking the next kind, not rayon's pool: renders ask for the tiles
        // from pool threads, and a pool thread waiting for jobs of its own here may run one
        // of those, which asks again (a re-entrant init: deadlock); pool threads blocked
        // here while another thread initialises could never run that thread's jobs either.
        let next = std::sync::atomic::AtomicUsize::new(0);
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut made: Vec<(usize, Tile)> = std::thread::scope(|s| {
            let workers: Vec<_> = (0..threads.min(KINDS))
                .map(|_| {
                    s.spawn(|| {
                        let mut mine = Vec::new();
                        loop {
                            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            let Some(&k) = kinds.get(i) else {
                                return mine;
                            };
                            mine.push((i, Tile::new(pattern(k))));
                        }
                    })
                })
                .collect();
            workers
                .into_iter()
                .flat_map(|w| w.join().expect("a texture thread panicked"))
                .collect()
        });
        made.sort_by_key(|(i, _)| *i);
        let v: Vec<Tile> = made.into_iter().map(|(_, t)| t).collect();
        v.try_into().ok().expect("one tile per kind")
    })
}

/// Integer lattice hash to [0, 1).
#[inline]
fn hash2(x: i32, y: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Periodic 2-D value noise in [-1, 1] with `cells` lattice cells across the tile
/// (coordinates in tile units 0..1).
fn value_noise(u: f32, v: f32, cells: u32, seed: u32) -> f32 {
    let (x, y) = (u * cells as f32, v * cells as f32);
    let (fx, fy) = (x.floor(), y.floor());
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (tx, ty) = (s(x - fx), s(y - fy));
    let c = cells as i32;
    let (ix, iy) = ((fx as i32).rem_euclid(c), (fy as i32).rem_euclid(c));
    let (jx, jy) = ((ix + 1) % c, (iy + 1) % c);
    let a = hash2(ix, iy, seed) + (hash2(jx, iy, seed) - hash2(ix, iy, seed)) * tx;
    let b = hash2(ix, jy, seed) + (hash2(jx, jy, seed) - hash2(ix, jy, seed)) * tx;
    2.0 * (a + (b - a) * ty) - 1.0
}

/// Periodic fractal noise from `cells` lattice cells across, doubling until texel size;
/// amplitude falls by `gain` per octave.
fn fbm(u: f32, v: f32, cells: u32, gain: f32, seed: u32) -> f32 {
    let (mut sum, mut amp, mut norm) = (0.0, 1.0, 0.0);
    let mut c = cells.max(1);
    let mut o = 0;
    while c as usize <= TILE / 2 {
        sum += amp * value_noise(u, v, c, seed.wrapping_add(o * 1013));
        norm += amp;
        amp *= gain;
        c *= 2;
        o += 1;
    }
    sum / norm.max(1e-6) * 1.6
}

/// Smooth line profile: 1 inside a line of half-width `hw` around 0 (cell units), fading
/// over `soft`.
fn line(d: f32, hw: f32, soft: f32) -> f32 {
    (1.0 - ((d.abs() - hw) / soft).clamp(0.0, 1.0)).clamp(0.0, 1.0)
}

fn pattern(kind: Texture) -> Vec<f32> {
    let n = TILE;
    let mut out = vec![0.0f32; n * n];
    let seed = kind as u32 * 7919 + 1;
    for y in 0..n {
        for x in 0..n {
            let (u, v) = ((x as f32 + 0.5) / n as f32, (y as f32 + 0.5) / n as f32);
            out[y * n + x] = match kind {
                Texture::Plain => 0.0,
                Texture::Noise => fbm(u, v, 4, 0.6, seed),
                Texture::Concrete => {
                    0.7 * fbm(u, v, 16, 0.75, seed) + 0.5 * fbm(u, v, 2, 0.5, seed + 1)
                }
                Texture::Grass => {
                    // Blades: noise stretched along v, on patches.
                    let blades = fbm(u * 1.0, v, 64, 0.8, seed);
                    let patches = fbm(u, v, 4, 0.5, seed + 2);
                    0.8 * blades + 0.5 * patches
                }
                Texture::Asphalt => {
                    0.8 * fbm(u, v, 64, 0.85, seed) + 0.3 * fbm(u, v, 4, 0.5, seed + 3)
                }
                Texture::Foliage => {
                    let leaves = fbm(u, v, 16, 0.7, seed);
                    (leaves * 1.8).clamp(-1.0, 1.0)
                }
                Texture::Bark => {
                    // Furrows: 24 columns of noise varying slowly along v (z).
                    let furrow = value_noise(u, v * 0.125, 24, seed)
                        + 0.5 * value_noise(u, v * 0.25, 48, seed + 1);
                    0.7 * furrow + 0.5 * fbm(u, v, 32, 0.7, seed + 4)
                }
                Texture::Brick => {
                    // 8 bricks across (u) and 24 courses (v) per tile, every other course
                    // shifted by half a brick; mortar 6 % of a course.
                    let (bu, bv) = (u * 8.0, v * 24.0);
                    let row = bv.floor();
                    let shift = if row as i32 % 2 == 1 { 0.5 } else { 0.0 };
                    let col = (bu + shift).floor();
                    let fu = bu + shift - col;
                    let fv = bv - row;
                    let m_u = line(fu.min(1.0 - fu), 0.02, 0.01);
                    let m_v = line(fv.min(1.0 - fv), 0.06, 0.02);
                    let mortar = m_u.max(m_v);
                    let shade = hash2((col as i32).rem_euclid(8), row as i32, seed) * 2.0 - 1.0;
                    let grain = fbm(u, v, 64, 0.7, seed + 5);
                    (0.6 * shade + 0.4 * grain) * (1.0 - mortar) - 1.2 * mortar
                }
                Texture::Wood => {
                    // 16 boards along v with dark gaps; grain along u.
                    let bv = v * 16.0;
                    let board = bv.floor();
                    let f = bv - board;
                    let gap = line(f.min(1.0 - f), 0.04, 0.02);
                    let grain = value_noise(u * 0.25, v, 64, seed + board as u32) * 0.6
                        + 0.4 * fbm(u, v, 32, 0.7, seed + 6);
                    let tone = hash2(board as i32, 3, seed) * 0.8 - 0.4;
                    (grain + tone) * (1.0 - gap) - 1.5 * gap
                }
            };
        }
    }
    // Zero mean, so that `albedo` is the mean reflectance.
    let mean = out.iter().sum::<f32>() / out.len() as f32;
    for v in &mut out {
        *v = (*v - mean).clamp(-1.0, 1.0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_is_plain() {
        let plain = Material::new(Texture::Plain, 0.8, 1.0, 0.5);
        for i in 0..50 {
            let p = V3::new(i as f32 * 0.37, 1.0, i as f32 * 0.11);
            assert_eq!(plain.reflectance(p, V3::z(), 0.01, 1), 0.8);
        }
    }

    #[test]
    fn tiles_are_seamless_band_limited_and_zero_mean() {
        for (k, t) in tiles().iter().enumerate().skip(1) {
            let l0 = &t.levels[0];
            let mean = l0.iter().sum::<f32>() / l0.len() as f32;
            assert!(mean.abs() < 0.05, "kind {k}: mean {mean}");
            let var = l0.iter().map(|v| v * v).sum::<f32>() / l0.len() as f32;
            assert!(var > 0.02, "kind {k}: no texture ({var})");
            // Seamless: sampling across the wrap equals sampling inside.
            let a = t.sample(-0.25, 10.0, 1.0);
            let b = t.sample(TILE as f32 - 0.25, 10.0, 1.0);
            assert!((a - b).abs() < 1e-6);
            // A footprint as large as the tile gives the tile's mean (the 1x1 level).
            let m = t.sample(3.3, 7.7, TILE as f32);
            assert!((m - mean).abs() < 1e-4, "kind {k}: {m} vs {mean}");
        }
    }
}
