//! The camera and the ray caster: image, true depth and true disparity.

use crate::bvh::Frustum;
use crate::geom::{Ray, V3};
use crate::world::World;
use deepfly_core::FrameSize;
use deepfly_core::disparity::DisparityMap;
use deepfly_core::waypoint::Intrinsics;
use image::GrayImage;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Where the camera is and where it looks. Angles in radians: yaw clockwise from north (+y)
/// as seen from above (turning right is positive, as in NED/FRD body frames), pitch nose-up
/// positive, roll right-wing-down positive; applied yaw, then pitch, then roll.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: [f64; 3],
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

impl Pose {
    pub fn new(position: [f64; 3], yaw: f64) -> Self {
        Self {
            position,
            yaw,
            pitch: 0.0,
            roll: 0.0,
        }
    }

    /// Unit vectors of the body: forward, right, up (world frame).
    pub fn axes(&self) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let (sy, cy) = self.yaw.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        let (sr, cr) = self.roll.sin_cos();
        let f = Vector3::new(sy * cp, cy * cp, sp);
        let r0 = Vector3::new(cy, -sy, 0.0);
        let u0 = r0.cross(&f);
        let r = r0 * cr - u0 * sr;
        let u = r0 * sr + u0 * cr;
        (f, r, u)
    }

    /// Camera-to-world rotation; camera frame x right, y down, z forward (OpenCV).
    pub fn rotation(&self) -> Matrix3<f64> {
        let (f, r, u) = self.axes();
        Matrix3::from_columns(&[r, -u, f])
    }

    pub fn position(&self) -> Vector3<f64> {
        Vector3::from(self.position)
    }

    /// A world point in this camera's frame.
    pub fn to_camera(&self, p: Vector3<f64>) -> Vector3<f64> {
        self.rotation().transpose() * (p - self.position())
    }
}

/// A pinhole camera (no distortion: the Bebop 1's is well under a pixel at map scale).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub pose: Pose,
}

impl Camera {
    /// Pixel (column, row index; centre of pixel `i` at `i`) of a world point, and its depth.
    pub fn project(&self, p: Vector3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.pose.to_camera(p);
        if c.z <= 0.0 {
            return None;
        }
        let k = &self.intrinsics;
        Some((k.cx + k.fx * c.x / c.z, k.cy + k.fy * c.y / c.z, c.z))
    }
}

/// The paper's lighting conditions (§5, Fig. 5: "challenging lighting conditions").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lighting {
    Normal,
    /// Low light: a dim image with strong sensor noise.
    Dark,
    /// Over-exposed: bright surfaces clip at 255.
    Overexposed,
    /// The sun ahead: a clipped sky, dark objects, veiling glare.
    Backlit,
}

impl Lighting {
    pub const ALL: [Lighting; 4] = [
        Lighting::Normal,
        Lighting::Dark,
        Lighting::Overexposed,
        Lighting::Backlit,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Lighting::Normal => "normal",
            Lighting::Dark => "dark",
            Lighting::Overexposed => "overexposed",
            Lighting::Backlit => "backlit",
        }
    }

    /// Exposure gain, read noise (grey levels) and shot-noise factor.
    fn sensor(&self) -> (f32, f32, f32) {
        match self {
            Lighting::Normal => (1.0, 1.0, 0.06),
            Lighting::Dark => (0.12, 2.5, 0.25),
            Lighting::Overexposed => (2.6, 1.0, 0.06),
            Lighting::Backlit => (0.55, 1.5, 0.08),
        }
    }
}

impl fmt::Display for Lighting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Lighting {
    type Err = crate::SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Lighting::ALL
            .iter()
            .copied()
            .find(|l| l.name() == s)
            .ok_or_else(|| {
                crate::SimError::Config(format!(
                    "unknown lighting '{s}' (known: normal, dark, overexposed, backlit)"
                ))
            })
    }
}

/// A rendered view.
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: GrayImage,
    /// Depth along the optical axis (camera z), metres, row-major; `inf` where the ray
    /// hits nothing (sky).
    pub depth: Vec<f32>,
    pub size: FrameSize,
}

impl Frame {
    /// True disparity `d = fx · B / Z` for a baseline `B` (metres); sky (Z = inf) is 0.
    pub fn disparity(&self, fx: f64, baseline: f64) -> DisparityMap {
        let fb = (fx * baseline) as f32;
        let data = self.depth.iter().map(|&z| fb / z).collect();
        DisparityMap::new(self.size, data).expect("depth has one value per pixel")
    }
}

/// Farthest distance rendered (metres along a unit-depth ray).
pub const FAR: f32 = 1.0e4;

/// Renders `world` through `camera` under `lighting`. Noise comes from a hash of
/// `noise_seed` and the pixel, so the result does not depend on thread scheduling.
pub fn render(world: &World, camera: &Camera, lighting: Lighting, noise_seed: u64) -> Frame {
    let k = camera.intrinsics;
    let (w, h) = (k.size.width as usize, k.size.height as usize);
    let ctx = RowCtx::new(world, camera, lighting, noise_seed);
    let mut image = vec![0u8; w * h];
    let mut depth = vec![f32::INFINITY; w * h];
    // Bands of TILE rows in parallel, each in tiles of TILE x TILE pixels.
    image
        .par_chunks_mut(w * TILE)
        .zip(depth.par_chunks_mut(w * TILE))
        .enumerate()
        .for_each(|(b, (iband, dband))| render_band(&ctx, b * TILE, iband, dband));
    Frame {
        image: GrayImage::from_raw(w as u32, h as u32, image).expect("buffer sized w*h"),
        depth,
        size: k.size,
    }
}

/// What every pixel of one render shares.
struct RowCtx<'a> {
    world: &'a World,
    width: usize,
    rot: nalgebra::Matrix3<f32>,
    origin: V3,
    sun: V3,
    gain: f32,
    read_noise: f32,
    shot: f32,
    lighting: Lighting,
    noise_seed: u64,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

impl<'a> RowCtx<'a> {
    fn new(world: &'a World, camera: &Camera, lighting: Lighting, noise_seed: u64) -> Self {
        let k = camera.intrinsics;
        let (gain, read_noise, shot) = lighting.sensor();
        // Backlight: the sun low ahead of the camera, whatever the world says.
        let (fwd, _, _) = camera.pose.axes();
        let sun = if lighting == Lighting::Backlit && !world.env.indoor() {
            let f = fwd.cast::<f32>();
            V3::new(f.x, f.y, 0.25).normalize()
        } else {
            V3::from(world.sun)
        };
        Self {
            world,
            width: k.size.width as usize,
            rot: camera.pose.rotation().cast::<f32>(),
            origin: camera.pose.position().cast::<f32>(),
            sun,
            gain,
            read_noise,
            shot,
            lighting,
            noise_seed,
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
        }
    }
}

/// Side of the square tiles that share one list of candidate solids. Smaller tiles have
/// shorter lists and cost more lists: in a forest a ray tests 1.25 solids with tiles of 8,
/// 1.61 with 16 and 2.44 with 32, and the lists cost 1.5 % of a render at 16; frame times
/// at the three sizes were within this machine's noise.
const TILE: usize = 16;

/// One band of image rows from row `v0` on (`iband.len() / w` rows), tile by tile: each tile
/// collects the solids its frustum can see once (`World::candidates`), nearest first, and
/// its rays test only those, stopping at the first that cannot be nearer than the hit so far
/// — primary rays of one tile are coherent, and a walk of the hierarchy per ray cost three
/// quarters of the render in a forest. Compiled for AVX2/FMA (or SSE4.1) where the CPU has
/// them, with the ray tests inlined. Rust never fuses a multiply and an add by itself, so
/// every version computes bit-identical images.
#[multiversion::multiversion(targets("x86_64+avx2+fma", "x86_64+sse4.1"))]
fn render_band(ctx: &RowCtx, v0: usize, iband: &mut [u8], dband: &mut [f32]) {
    let w = ctx.width;
    let rows = iband.len() / w;
    let mut scratch = crate::bvh::Scratch::default();
    let (mut cands, mut stack) = (Vec::new(), Vec::new());
    let mut l = Lanes::new(ctx.origin);
    for u0 in (0..w).step_by(TILE) {
        let u1 = (u0 + TILE).min(w);
        ctx.world.candidates(
            &ctx.frustum(u0, u1, v0, v0 + rows),
            FAR,
            &mut cands,
            &mut stack,
        );
        let n = u1 - u0;
        for r in 0..rows {
            let v = v0 + r;
            let i0 = r * w + u0;
            // Phase by phase over the tile's row: one pixel's work is a long chain (ray,
            // hit, footprint, texture, noise) and the next pixel's does not fit in the
            // out-of-order window, so pixel by pixel each waited on its own square roots
            // and divisions; here each loop's iterations overlap, and the arithmetic-only
            // phases are vectorised.
            l.rays(ctx, v, u0);
            for j in 0..n {
                l.hits[j] = ctx
                    .world
                    .trace_candidates(&l.ray(j), FAR, &cands, &mut scratch);
            }
            // Footprints first: their square roots and divisions, then the texture reads.
            for (j, d) in dband[i0..i0 + n].iter_mut().enumerate() {
                let ray = l.ray(j);
                match &l.hits[j] {
                    Some(h) => {
                        *d = h.t;
                        l.foot[j] = footprint(ctx, &ray, l.len[j], h);
                    }
                    None => l.lum[j] = sky_radiance(ctx, ray.dir, l.len[j]),
                }
            }
            for j in 0..n {
                if let Some(h) = &l.hits[j] {
                    l.lum[j] = surface_radiance(ctx, &l.ray(j), h, l.foot[j]);
                }
            }
            for (j, g) in l.noise[..n].iter_mut().enumerate() {
                *g = gaussian(ctx.noise_seed, (v * w + u0 + j) as u64);
            }
            l.expose(ctx);
            iband[i0..i0 + n].copy_from_slice(&l.grey[..n]);
        }
    }
}

/// The pixels of one tile row (`TILE` lanes; past the image's edge the lanes are computed
/// and not used), structure of arrays.
struct Lanes {
    origin: V3,
    dir: [[f32; TILE]; 3],
    inv: [[f32; TILE]; 3],
    /// `|dir|`.
    len: [f32; TILE],
    hits: [Option<crate::world::SurfaceHit>; TILE],
    /// Pixel footprints on the surfaces hit ([`footprint`]).
    foot: [f32; TILE],
    /// Radiance of each pixel's surface (or sky), before the sensor.
    lum: [f32; TILE],
    /// Each pixel's normal deviate for the sensor noise.
    noise: [f32; TILE],
    grey: [u8; TILE],
}

impl Lanes {
    fn new(origin: V3) -> Self {
        Lanes {
            origin,
            dir: [[0.0; TILE]; 3],
            inv: [[0.0; TILE]; 3],
            len: [0.0; TILE],
            hits: [None; TILE],
            foot: [0.0; TILE],
            lum: [0.0; TILE],
            noise: [0.0; TILE],
            grey: [0; TILE],
        }
    }

    /// The rays of row `v` from column `u0` on: `dir(u) = row + col · (u − cx)`, their
    /// inverses and lengths as [`Ray::new`] and `V3::norm` compute them.
    #[inline(always)]
    fn rays(&mut self, ctx: &RowCtx, v: usize, u0: usize) {
        let (row, col) = ctx.row_dirs(v);
        for j in 0..TILE {
            let du = (u0 + j) as f32 - ctx.cx;
            for a in 0..3 {
                self.dir[a][j] = row[a] + col[a] * du;
            }
        }
        for a in 0..3 {
            for j in 0..TILE {
                self.inv[a][j] = 1.0 / self.dir[a][j];
            }
        }
        let [x, y, z] = &self.dir;
        for j in 0..TILE {
            self.len[j] = (x[j] * x[j] + y[j] * y[j] + z[j] * z[j]).sqrt();
        }
    }

    #[inline(always)]
    fn ray(&self, j: usize) -> Ray {
        let [x, y, z] = &self.dir;
        let [ix, iy, iz] = &self.inv;
        Ray {
            origin: self.origin,
            dir: V3::new(x[j], y[j], z[j]),
            inv: V3::new(ix[j], iy[j], iz[j]),
        }
    }

    /// [`expose`] over the lanes (a loop the compiler vectorises).
    #[inline(always)]
    fn expose(&mut self, ctx: &RowCtx) {
        let [x, y, z] = &self.dir;
        for j in 0..TILE {
            self.grey[j] = expose(
                ctx,
                V3::new(x[j], y[j], z[j]),
                self.len[j],
                self.lum[j],
                self.noise[j],
            );
        }
    }
}

impl RowCtx<'_> {
    /// `dir(u) = row + col · (u − cx)` for the pixels of row `v`:
    /// `R · ((u − cx)/fx, (v − cy)/fy, 1)`, the row's part once, then one column of R per
    /// pixel.
    #[inline(always)]
    fn row_dirs(&self, v: usize) -> (V3, V3) {
        let row = self.rot.column(1) * ((v as f32 - self.cy) / self.fy) + self.rot.column(2);
        (row, self.rot.column(0) / self.fx)
    }

    /// The frustum of the pixels `u0 .. u1` x `v0 .. v1`, one pixel wider on every side than
    /// their rays (rounding never puts a ray outside it).
    fn frustum(&self, u0: usize, u1: usize, v0: usize, v1: usize) -> Frustum {
        // Camera frame: a pixel's ray has x/z = (u − cx)/fx, y/z = (v − cy)/fy.
        let xl = (u0 as f32 - 1.0 - self.cx) / self.fx;
        let xr = (u1 as f32 - self.cx) / self.fx;
        let yt = (v0 as f32 - 1.0 - self.cy) / self.fy;
        let yb = (v1 as f32 - self.cy) / self.fy;
        let world = |n: V3| {
            let v = self.rot * n;
            [v.x, v.y, v.z]
        };
        // Every ray direction is an affine blend of the four corners': its world components
        // lie between theirs.
        let corners =
            [(xl, yt), (xr, yt), (xl, yb), (xr, yb)].map(|(x, y)| world(V3::new(x, y, 1.0)));
        let (mut dir_min, mut dir_max) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for c in &corners {
            for a in 0..3 {
                dir_min[a] = dir_min[a].min(c[a]);
                dir_max[a] = dir_max[a].max(c[a]);
            }
        }
        Frustum {
            dir_min,
            dir_max,
            origin: [self.origin.x, self.origin.y, self.origin.z],
            planes: [
                world(V3::new(1.0, 0.0, -xl)),
                world(V3::new(-1.0, 0.0, xr)),
                world(V3::new(0.0, 1.0, -yt)),
                world(V3::new(0.0, -1.0, yb)),
            ],
            forward: world(V3::z()),
        }
    }
}

/// The grey level of pixel `index` (row-major) whose ray met `hit`, and its depth into
/// `depth` (left alone for the sky): [`radiance`] then [`expose`], one pixel at a time.
#[cfg(test)]
fn shade(
    ctx: &RowCtx,
    index: usize,
    ray: &Ray,
    hit: Option<crate::world::SurfaceHit>,
    depth: &mut f32,
) -> u8 {
    let len = ray.dir.norm();
    let lum = match hit {
        Some(h) => {
            *depth = h.t;
            surface_radiance(ctx, ray, &h, footprint(ctx, ray, len, &h))
        }
        None => sky_radiance(ctx, ray.dir, len),
    };
    expose(
        ctx,
        ray.dir,
        len,
        lum,
        gaussian(ctx.noise_seed, index as u64),
    )
}

/// Metres covered by one pixel where `ray` (length `len` = `|ray.dir|`) met `hit`: slanted
/// surfaces are blurred along one direction only, and the geometric mean of the two
/// footprints keeps them sharp enough.
#[inline(always)]
fn footprint(ctx: &RowCtx, ray: &Ray, len: f32, hit: &crate::world::SurfaceHit) -> f32 {
    let cos = (hit.normal.dot(&ray.dir) / len).abs().max(0.05);
    hit.t * len / (ctx.fx * cos.sqrt())
}

/// The light reaching the camera along `ray` from the surface it met, seen with a pixel
/// footprint of `footprint` metres, before the sensor.
#[inline(always)]
fn surface_radiance(
    ctx: &RowCtx,
    ray: &Ray,
    hit: &crate::world::SurfaceHit,
    footprint: f32,
) -> f32 {
    let p = ray.at(hit.t);
    let albedo = hit
        .material
        .reflectance_at(p, hit.normal, footprint, hit.pattern_offset);
    let lambert = hit.normal.dot(&ctx.sun).max(0.0);
    albedo * (ctx.world.ambient + (1.0 - ctx.world.ambient) * lambert)
}

/// The sky's light along direction `dir` (length `len`).
#[inline(always)]
fn sky_radiance(ctx: &RowCtx, dir: V3, len: f32) -> f32 {
    let up = dir.z / len;
    let s =
        ctx.world.sky.horizon + (ctx.world.sky.zenith - ctx.world.sky.horizon) * up.clamp(0.0, 1.0);
    if ctx.lighting == Lighting::Backlit {
        // The sky around the sun clips.
        s * 2.5
    } else {
        s
    }
}

/// The sensor: the grey level for `radiance` along direction `dir` (length `len`), with
/// the lighting's gain, glare and noise (`noise`: this pixel's normal deviate).
#[inline(always)]
fn expose(ctx: &RowCtx, dir: V3, len: f32, radiance: f32, noise: f32) -> u8 {
    let RowCtx {
        sun,
        gain,
        read_noise,
        shot,
        lighting,
        ..
    } = *ctx;
    let mut signal = radiance * gain * 255.0;
    if lighting == Lighting::Backlit {
        // Veiling glare: light scattered in the lens from the sun's direction.
        let c = ((dir / len).dot(&sun)).max(0.0);
        signal += 90.0 * c.powi(8) + 20.0;
    }
    let sigma = (read_noise * read_noise + shot * shot * signal.max(0.0)).sqrt();
    // Round half up by truncation (no libm call); clamped first.
    ((signal + sigma * noise).clamp(0.0, 255.0) + 0.5) as u8
}

/// The same image one ray at a time through the hierarchy (the tiles' reference in tests).
#[cfg(test)]
fn render_per_ray(world: &World, camera: &Camera, lighting: Lighting, noise_seed: u64) -> Frame {
    let ctx = RowCtx::new(world, camera, lighting, noise_seed);
    let k = camera.intrinsics;
    let (w, h) = (k.size.width as usize, k.size.height as usize);
    let mut image = vec![0u8; w * h];
    let mut depth = vec![f32::INFINITY; w * h];
    let mut scratch = crate::bvh::Scratch::default();
    for v in 0..h {
        let (row, col) = ctx.row_dirs(v);
        for u in 0..w {
            let ray = Ray::new(ctx.origin, row + col * (u as f32 - ctx.cx));
            let hit = world.trace_with(&ray, FAR, &mut scratch);
            image[v * w + u] = shade(&ctx, v * w + u, &ray, hit, &mut depth[v * w + u]);
        }
    }
    Frame {
        image: GrayImage::from_raw(w as u32, h as u32, image).expect("buffer sized w*h"),
        depth,
        size: k.size,
    }
}

/// A near-normal deviate (mean 0, variance 1) from a counter-based hash: the Irwin–Hall sum of
/// four 16-bit uniforms, rescaled — sensor noise needs the spread, not normal tails, and this
/// avoids two libm calls per pixel.
#[inline]
fn gaussian(seed: u64, i: u64) -> f32 {
    let a = splitmix(seed ^ splitmix(i));
    let s = (a & 0xFFFF) + ((a >> 16) & 0xFFFF) + ((a >> 32) & 0xFFFF) + (a >> 48);
    // Sum of 4 U(0,1) has mean 2 and variance 1/3.
    ((s as f32 + 2.0) / 65536.0 - 2.0) * 3f32.sqrt()
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tiles' candidate lists must see exactly what a walk of the hierarchy per ray sees,
    /// in every environment (stairs and corridors have coplanar faces: ties), from the start
    /// and from the side, with every lighting — and so must a frame size that the tiles do
    /// not divide.
    #[test]
    fn tiles_render_what_rays_through_the_hierarchy_see() {
        let mut checked = 0;
        for (i, env) in crate::Env::ALL.into_iter().enumerate() {
            // Every other environment at an odd size: partial tiles on the right and at the
            // bottom.
            let k = if i % 2 == 0 {
                Intrinsics::BEBOP1
            } else {
                Intrinsics::BEBOP1.scaled_to(FrameSize::new(203 + 8 * i as u32, 117))
            };
            let world = World::generate(env, 3 + i as u64);
            let (p, yaw) = world.start;
            for (j, (dx, dyaw)) in [(0.0, 0.0), (0.7, 0.6), (-0.4, -1.1)]
                .into_iter()
                .enumerate()
            {
                let mut pose = Pose::new([p[0] + dx, p[1] + 1.0, p[2]], yaw + dyaw);
                pose.roll = 0.05 * j as f64;
                let lighting = Lighting::ALL[(i + j) % 4];
                let cam = Camera {
                    intrinsics: k,
                    pose,
                };
                let (a, b) = (
                    render(&world, &cam, lighting, 9),
                    render_per_ray(&world, &cam, lighting, 9),
                );
                assert_eq!(a.image, b.image, "{env:?} view {j}");
                let bits = |f: &Frame| f.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "{env:?} view {j}");
                checked += a.depth.iter().filter(|d| d.is_finite()).count();
            }
        }
        assert!(
            checked > 2_000_000,
            "most rays must hit something: {checked}"
        );
    }

    #[test]
    fn pose_axes_by_hand() {
        // Heading east (yaw 90°): forward +x, right -y, up +z; camera y (down) is -z.
        let p = Pose::new([0.0; 3], std::f64::consts::FRAC_PI_2);
        let (f, r, u) = p.axes();
        assert!((f - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((r - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((u - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-12);
        // Pitch 90° up: forward is +z.
        let mut q = Pose::new([0.0; 3], 0.0);
        q.pitch = std::f64::consts::FRAC_PI_2;
        assert!((q.axes().0 - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-12);
        // Roll right wing down by 90°: right points down.
        let mut q = Pose::new([0.0; 3], 0.0);
        q.roll = std::f64::consts::FRAC_PI_2;
        assert!((q.axes().1 - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        let r = q.rotation();
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn gaussian_moments() {
        let n = 20000;
        let v: Vec<f32> = (0..n).map(|i| gaussian(5, i)).collect();
        let mean = v.iter().sum::<f32>() / n as f32;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n as f32;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
