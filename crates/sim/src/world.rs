//! Worlds: solids with materials, an optional ground and ceiling, sky and sun, and where the
//! drone starts; and the seeded generators for the paper's environments (§5).

use crate::SimError;
use crate::bvh::{Bvh, Candidate, Frustum, Scratch};
use crate::geom::{Aabb, Hit, Ray, Shape, T_MIN, V3};
use crate::texture::{Material, Texture, pattern_offset};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The paper's environments (§5: "among the trees, on roads, at open spaces, in corridors, in
/// halls, and on stairs") plus the wide fence of its Fig. 6.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Env {
    Forest,
    Road,
    Open,
    Corridor,
    Hall,
    Stairs,
    Fence,
}

impl Env {
    pub const ALL: [Env; 7] = [
        Env::Forest,
        Env::Road,
        Env::Open,
        Env::Corridor,
        Env::Hall,
        Env::Stairs,
        Env::Fence,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Env::Forest => "forest",
            Env::Road => "road",
            Env::Open => "open",
            Env::Corridor => "corridor",
            Env::Hall => "hall",
            Env::Stairs => "stairs",
            Env::Fence => "fence",
        }
    }

    /// Indoor worlds have a ceiling and no sun.
    pub fn indoor(&self) -> bool {
        matches!(self, Env::Corridor | Env::Hall | Env::Stairs)
    }

    /// A comma-separated list such as `forest,corridor`, or `all`.
    pub fn parse_list(s: &str) -> Result<Vec<Env>, SimError> {
        if s.trim() == "all" {
            return Ok(Env::ALL.to_vec());
        }
        let mut out = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let e: Env = part.parse()?;
            if !out.contains(&e) {
                out.push(e);
            }
        }
        if out.is_empty() {
            return Err(SimError::Config(
                "no environment given (e.g. --env forest,road, or all)".into(),
            ));
        }
        Ok(out)
    }
}

impl fmt::Display for Env {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Env {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        Env::ALL
            .iter()
            .copied()
            .find(|e| e.name() == s)
            .ok_or_else(|| SimError::UnknownEnv {
                name: s.to_string(),
                known: Env::ALL
                    .iter()
                    .map(Env::name)
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }
}

/// A solid with its look.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
}

/// Radiance of what no ray hits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sky {
    /// Straight up.
    pub zenith: f32,
    /// At the horizon.
    pub horizon: f32,
}

/// A world ready for ray casting.
#[derive(Debug, Clone)]
pub struct World {
    pub env: Env,
    pub seed: u64,
    pub objects: Vec<Object>,
    /// The plane z = 0, if there is one.
    pub ground: Option<Material>,
    /// A plane z = height above everything, indoors.
    pub ceiling: Option<(f32, Material)>,
    pub sky: Sky,
    /// Unit vector towards the sun (outdoors) or the main light (indoors).
    pub sun: [f32; 3],
    /// Light from everywhere, relative to the sun's 1.
    pub ambient: f32,
    /// Where the drone starts: position and heading (yaw, radians, clockwise from +y).
    pub start: ([f64; 3], f64),
    shapes: Vec<Shape>,
    offsets: Vec<(f32, f32)>,
    bvh: Bvh,
}

/// What a ray saw.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceHit {
    pub t: f32,
    pub normal: V3,
    pub material: Material,
    /// Per-object texture seed, so neighbouring objects do not share one pattern.
    pub texture_seed: u32,
    /// Where the object's pattern starts on the tile ([`crate::texture::pattern_offset`]).
    pub pattern_offset: (f32, f32),
}

impl World {
    /// Builds the hierarchy over `objects`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        env: Env,
        seed: u64,
        objects: Vec<Object>,
        ground: Option<Material>,
        ceiling: Option<(f32, Material)>,
        sky: Sky,
        sun: [f32; 3],
        ambient: f32,
        start: ([f64; 3], f64),
    ) -> World {
        let shapes: Vec<Shape> = objects.iter().map(|o| o.shape).collect();
        let bvh = Bvh::build(&shapes);
        let offsets = (0..objects.len())
            .map(|i| pattern_offset(3 + i as u32))
            .collect();
        let s = V3::from(sun);
        let sun = (s / s.norm().max(1e-9)).into();
        World {
            env,
            seed,
            objects,
            ground,
            ceiling,
            sky,
            sun,
            ambient,
            start,
            shapes,
            offsets,
            bvh,
        }
    }

    /// Generates a world of `env` from `seed`.
    pub fn generate(env: Env, seed: u64) -> World {
        generate(env, seed, None)
    }

    /// Like [`World::generate`] with a given number of obstacles (for benchmarks; worlds
    /// normally pick their own).
    pub fn generate_with(env: Env, seed: u64, obstacles: usize) -> World {
        generate(env, seed, Some(obstacles))
    }

    /// The nearest surface along the ray before `t_max`.
    pub fn trace(&self, ray: &Ray, t_max: f32) -> Option<SurfaceHit> {
        self.trace_with(ray, t_max, &mut Scratch::default())
    }

    /// [`World::trace`] for many coherent rays: `scratch` is kept across them (its hint is
    /// the solid the previous ray hit).
    #[inline(always)]
    pub fn trace_with(&self, ray: &Ray, t_max: f32, scratch: &mut Scratch) -> Option<SurfaceHit> {
        let (best, t_best) = self.planes_hit(ray, t_max);
        let solid = self.bvh.intersect_with(&self.shapes, ray, t_best, scratch);
        self.surface(best, solid)
    }

    /// The solids a tile of primary rays can see before `t_max`, nearest first
    /// ([`Bvh::candidates`]), for [`World::trace_candidates`].
    pub fn candidates(
        &self,
        f: &Frustum,
        t_max: f32,
        out: &mut Vec<Candidate>,
        stack: &mut Vec<u32>,
    ) {
        self.bvh.candidates(f, t_max, out, stack);
    }

    /// [`World::trace_with`] for a ray of the tile whose candidates are `cands`: the same
    /// surface, found without walking the hierarchy.
    #[inline(always)]
    pub fn trace_candidates(
        &self,
        ray: &Ray,
        t_max: f32,
        cands: &[Candidate],
        scratch: &mut Scratch,
    ) -> Option<SurfaceHit> {
        let (best, t_best) = self.planes_hit(ray, t_max);
        let solid = Bvh::intersect_candidates(&self.shapes, cands, ray, t_best, scratch);
        self.surface(best, solid)
    }

    /// The ground and the ceiling: what the ray meets first of them, and the distance the
    /// solids have to beat (strictly: a solid level with the ground does not hide it).
    #[inline(always)]
    fn planes_hit(&self, ray: &Ray, t_max: f32) -> (Option<SurfaceHit>, f32) {
        let mut best: Option<SurfaceHit> = None;
        let mut t_best = t_max;
        if let Some(m) = self.ground
            && ray.dir.z < 0.0
        {
            let t = -ray.origin.z / ray.dir.z;
            if t > T_MIN && t < t_best {
                t_best = t;
                best = Some(SurfaceHit {
                    t,
                    normal: V3::z(),
                    material: m,
                    texture_seed: 1,
                    pattern_offset: pattern_offset(1),
                });
            }
        }
        if let Some((h, m)) = self.ceiling
            && ray.dir.z > 0.0
        {
            let t = (h - ray.origin.z) / ray.dir.z;
            if t > T_MIN && t < t_best {
                t_best = t;
                best = Some(SurfaceHit {
                    t,
                    normal: -V3::z(),
                    material: m,
                    texture_seed: 2,
                    pattern_offset: pattern_offset(2),
                });
            }
        }
        (best, t_best)
    }

    /// The surface seen: solid `i` if one was hit before the planes, else the planes' hit.
    #[inline(always)]
    fn surface(
        &self,
        planes: Option<SurfaceHit>,
        solid: Option<(Hit, usize)>,
    ) -> Option<SurfaceHit> {
        match solid {
            Some((Hit { t, normal }, i)) => Some(SurfaceHit {
                t,
                normal,
                material: self.objects[i].material,
                texture_seed: 3 + i as u32,
                pattern_offset: self.offsets[i],
            }),
            None => planes,
        }
    }

    /// Distance from a point to the nearest surface (solids, ground, ceiling): the drone
    /// collides when this is below its radius.
    pub fn clearance(&self, p: V3) -> f32 {
        let mut d = f32::INFINITY;
        if self.ground.is_some() {
            d = d.min(p.z.max(0.0));
        }
        if let Some((h, _)) = self.ceiling {
            d = d.min((h - p.z).max(0.0));
        }
        for s in &self.shapes {
            d = d.min(s.distance(p));
        }
        d
    }

    /// The bounding box of all solids.
    pub fn bounds(&self) -> Aabb {
        self.shapes
            .iter()
            .fold(Aabb::EMPTY, |b, s| b.union(&s.bounds()))
    }
}

// ---------------------------------------------------------------------------------------
// Generators. Sizes follow real objects: trunks 0.15-0.7 m across, poles 0.14-0.24 m, cars
// 1.8 x 4.4 m, storeys 3 m, doors 0.9 x 2.1 m, steps 0.17 m rise over 0.29 m run.
// ---------------------------------------------------------------------------------------

const GRASS: Material = Material::new(Texture::Grass, 0.32, 4.0, 0.8);
const BARK: Material = Material::new(Texture::Bark, 0.28, 1.5, 0.8);
const LEAVES: Material = Material::new(Texture::Foliage, 0.30, 3.0, 0.9);
const ASPHALT: Material = Material::new(Texture::Asphalt, 0.18, 4.0, 0.7);
const CONCRETE: Material = Material::new(Texture::Concrete, 0.55, 3.0, 0.6);
const WHITE: Material = Material::new(Texture::Plain, 0.85, 1.0, 0.0);
const BRICK: Material = Material::new(Texture::Brick, 0.42, 1.8, 0.7);
const PLASTER: Material = Material::new(Texture::Noise, 0.7, 4.0, 0.3);
const WOOD: Material = Material::new(Texture::Wood, 0.45, 2.0, 0.6);
const METAL: Material = Material::new(Texture::Noise, 0.5, 2.0, 0.3);

struct Builder {
    rng: ChaCha8Rng,
    objects: Vec<Object>,
    limit: Option<usize>,
}

impl Builder {
    fn full(&self) -> bool {
        self.limit.is_some_and(|l| self.objects.len() >= l)
    }

    fn add(&mut self, shape: Shape, material: Material) {
        if !self.full() {
            self.objects.push(Object { shape, material });
        }
    }

    fn cuboid(&mut self, min: [f32; 3], max: [f32; 3], m: Material) {
        self.add(Shape::Cuboid { min, max }, m);
    }

    fn cylinder(&mut self, x: f32, y: f32, r: f32, z0: f32, z1: f32, m: Material) {
        self.add(
            Shape::Cylinder {
                centre: [x, y],
                radius: r,
                z0,
                z1,
            },
            m,
        );
    }

    fn sphere(&mut self, c: [f32; 3], r: f32, m: Material) {
        self.add(
            Shape::Sphere {
                centre: c,
                radius: r,
            },
            m,
        );
    }

    /// A material with its albedo varied by ±`spread`.
    fn vary(&mut self, m: Material, spread: f32) -> Material {
        let a = (m.albedo * (1.0 + self.rng.random_range(-spread..=spread))).clamp(0.02, 1.0);
        Material { albedo: a, ..m }
    }

    fn r(&mut self, lo: f32, hi: f32) -> f32 {
        self.rng.random_range(lo..hi)
    }

    fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p)
    }

    /// A tree: trunk, maybe a canopy of 1-3 spheres, maybe a low branch.
    fn tree(&mut self, x: f32, y: f32) {
        let r = self.r(0.08, 0.35);
        let h = self.r(4.0, 14.0);
        let bark = self.vary(BARK, 0.3);
        self.cylinder(x, y, r, 0.0, h, bark);
        if self.chance(0.7) {
            let n = self.rng.random_range(1..=3);
            for _ in 0..n {
                let cr = self.r(1.0, 2.6);
                let (dx, dy) = (self.r(-0.8, 0.8), self.r(-0.8, 0.8));
                let cz = h - self.r(0.0, 1.5) + cr * 0.3;
                let leaves = self.vary(LEAVES, 0.3);
                self.sphere([x + dx, y + dy, cz.max(cr + 1.8)], cr, leaves);
            }
        }
        if self.chance(0.3) {
            // A low horizontal branch sticking out sideways.
            let z = self.r(1.0, 3.0);
            let len = self.r(0.8, 2.2);
            let t = self.r(0.04, 0.09);
            let side = if self.chance(0.5) { 1.0 } else { -1.0 };
            let (x0, x1) = if side > 0.0 {
                (x, x + len)
            } else {
                (x - len, x)
            };
            self.cuboid([x0, y - t, z - t], [x1, y + t, z + t], bark);
        }
    }

    /// An indoor world: concrete floor, plastered ceiling at `height`, start heading north.
    fn finish_indoor(mut self, env: Env, seed: u64, height: f32, start: [f64; 3]) -> World {
        let floor = self.vary(CONCRETE, 0.3);
        let ceiling = self.vary(PLASTER, 0.1);
        self.finish(
            env,
            seed,
            Some(floor),
            Some((height, ceiling)),
            (start, 0.0),
        )
    }

    fn finish(
        self,
        env: Env,
        seed: u64,
        ground: Option<Material>,
        ceiling: Option<(f32, Material)>,
        start: ([f64; 3], f64),
    ) -> World {
        let indoor = env.indoor();
        let (sky, sun, ambient) = if indoor {
            (
                Sky {
                    zenith: 0.05,
                    horizon: 0.05,
                },
                [0.3, -0.2, 1.0],
                0.55,
            )
        } else {
            (
                Sky {
                    zenith: 0.55,
                    horizon: 0.95,
                },
                [0.4, -0.5, 0.75],
                0.35,
            )
        };
        World::new(
            env,
            seed,
            self.objects,
            ground,
            ceiling,
            sky,
            sun,
            ambient,
            start,
        )
    }
}

/// Points with a minimum spacing, by rejection: at most `n`, inside x in `xr`, y in `yr`,
/// never within `keep_out` of the start (0, 0).
fn scatter(
    b: &mut Builder,
    n: usize,
    xr: (f32, f32),
    yr: (f32, f32),
    spacing: f32,
    keep_out: f32,
) -> Vec<(f32, f32)> {
    let mut pts: Vec<(f32, f32)> = Vec::with_capacity(n);
    let mut tries = 0;
    while pts.len() < n && tries < 50 * n + 100 {
        tries += 1;
        let p = (b.r(xr.0, xr.1), b.r(yr.0, yr.1));
        if p.0.hypot(p.1) < keep_out {
            continue;
        }
        if pts.iter().all(|q| (q.0 - p.0).hypot(q.1 - p.1) >= spacing) {
            pts.push(p);
        }
    }
    pts
}

fn generate(env: Env, seed: u64, obstacles: Option<usize>) -> World {
    // Each environment draws from its own stream, so adding one never changes another.
    let stream = seed ^ (env as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut b = Builder {
        rng: ChaCha8Rng::seed_from_u64(stream),
        objects: Vec::new(),
        limit: obstacles,
    };
    match env {
        Env::Forest => {
            let h = b.r(1.2, 2.5) as f64;
            let n = obstacles.unwrap_or_else(|| b.rng.random_range(60..140));
            // Trunks 1.2-3 m apart: dense enough to need a choice, sparse enough to pass.
            let spacing = b.r(1.2, 3.0);
            let pts = scatter(&mut b, n, (-25.0, 25.0), (1.5, 50.0), spacing, 2.0);
            for (x, y) in pts {
                if b.chance(0.85) {
                    b.tree(x, y);
                } else {
                    let r = b.r(0.3, 0.9);
                    let leaves = b.vary(LEAVES, 0.3);
                    b.sphere([x, y, r * 0.7], r, leaves);
                }
                if b.full() {
                    break;
                }
            }
            let ground = b.vary(GRASS, 0.3);
            b.finish(env, seed, Some(ground), None, ([0.0, 0.0, h], 0.0))
        }
        Env::Road => {
            let width = b.r(7.0, 12.0);
            let kerb = width / 2.0;
            let x0 = b.r(-kerb * 0.25, kerb * 0.25);
            let h = b.r(1.2, 3.0) as f64;
            for side in [-1.0f32, 1.0] {
                // Buildings in a row with gaps, 2 m of pavement from the kerb.
                let mut y = b.r(-5.0, 2.0);
                while y < 80.0 && !b.full() {
                    let len = b.r(6.0, 20.0);
                    let depth = b.r(8.0, 15.0);
                    let height = b.r(6.0, 25.0);
                    let m = match b.rng.random_range(0..4) {
                        0 => WHITE,
                        1 => CONCRETE,
                        _ => BRICK,
                    };
                    let m = b.vary(m, 0.25);
                    let xa = side * (kerb + 2.0);
                    let xb = side * (kerb + 2.0 + depth);
                    b.cuboid([xa.min(xb), y, 0.0], [xa.max(xb), y + len, height], m);
                    y += len + if b.chance(0.4) { b.r(2.0, 8.0) } else { 0.0 };
                }
                // Parked cars along the kerb.
                let mut y = b.r(0.0, 6.0);
                while y < 60.0 && !b.full() {
                    if b.chance(0.6) {
                        let xc = side * (kerb - 1.1);
                        let paint = Material::new(Texture::Noise, b.r(0.1, 0.8), 2.0, 0.25);
                        let bh = b.r(0.55, 0.8);
                        b.cuboid([xc - 0.9, y, 0.25], [xc + 0.9, y + 4.4, 0.25 + bh], paint);
                        let cabin = 0.25 + bh + b.r(0.4, 0.6);
                        b.cuboid(
                            [xc - 0.8, y + 1.1, 0.25 + bh],
                            [xc + 0.8, y + 3.3, cabin],
                            Material::new(Texture::Noise, 0.15, 2.0, 0.5),
                        );
                    }
                    y += b.r(5.0, 9.0);
                }
                // Street-light poles.
                let mut y = b.r(3.0, 15.0);
                while y < 80.0 && !b.full() {
                    let x = side * (kerb + 0.4);
                    let top = b.r(4.0, 7.0);
                    let r = b.r(0.07, 0.12);
                    b.cylinder(x, y, r, 0.0, top, METAL);
                    b.sphere([x - side * 0.6, y, top], 0.25, WHITE);
                    y += b.r(15.0, 25.0);
                }
                if b.chance(0.5) {
                    for y in (0..6).map(|i| 6.0 + 12.0 * i as f32) {
                        let dy = b.r(-2.0, 2.0);
                        b.tree(side * (kerb + 1.2), y + dy);
                    }
                }
            }
            let ground = b.vary(ASPHALT, 0.2);
            // The camera starts on the road, off the centre line.
            b.finish(env, seed, Some(ground), None, ([x0 as f64, 0.0, h], 0.0))
        }
        Env::Open => {
            let h = b.r(1.2, 3.0) as f64;
            let n = obstacles.unwrap_or_else(|| b.rng.random_range(4..14));
            let pts = scatter(&mut b, n, (-30.0, 30.0), (3.0, 60.0), 6.0, 3.0);
            for (x, y) in pts {
                match b.rng.random_range(0..4) {
                    0 | 1 => b.tree(x, y),
                    2 => {
                        let r = b.r(0.4, 1.2);
                        let leaves = b.vary(LEAVES, 0.3);
                        b.sphere([x, y, r * 0.6], r, leaves);
                    }
                    _ => {
                        // A shed or a bench.
                        let (sx, sy, sz) = if b.chance(0.5) {
                            (b.r(2.0, 4.0), b.r(2.0, 3.0), b.r(2.0, 2.6))
                        } else {
                            (b.r(1.4, 2.0), 0.5, 0.45)
                        };
                        b.cuboid([x, y, 0.0], [x + sx, y + sy, sz], WOOD);
                    }
                }
            }
            // A far tree line closes the horizon.
            let mut x = -120.0;
            while x < 120.0 && !b.full() {
                let y = b.r(90.0, 110.0);
                let r = b.r(4.0, 8.0);
                let leaves = b.vary(LEAVES, 0.3);
                b.sphere([x, y, r * 0.8], r, leaves);
                x += b.r(6.0, 12.0);
            }
            let ground = b.vary(GRASS, 0.3);
            b.finish(env, seed, Some(ground), None, ([0.0, 0.0, h], 0.0))
        }
        Env::Corridor => {
            let half = b.r(0.9, 1.6);
            let height = b.r(2.5, 3.2);
            let len = b.r(12.0, 45.0);
            let wall = if b.chance(0.4) { WHITE } else { PLASTER };
            let wall = b.vary(wall, 0.15);
            let end = if b.chance(0.5) { WHITE } else { BRICK };
            b.cuboid([-half - 0.2, -3.0, 0.0], [-half, len, height], wall);
            b.cuboid([half, -3.0, 0.0], [half + 0.2, len, height], wall);
            b.cuboid([-half, len, 0.0], [half, len + 0.2, height], end);
            // Doors, cabinets, benches, radiators and the odd pillar along the walls.
            let mut y = b.r(1.5, 4.0);
            while y < len - 1.0 && !b.full() {
                let side = if b.chance(0.5) { -1.0f32 } else { 1.0 };
                let wx = side * half;
                match b.rng.random_range(0..5) {
                    0 | 1 => {
                        let door = Material::new(Texture::Wood, b.r(0.2, 0.6), 2.0, 0.5);
                        let inset = side * -0.03;
                        b.cuboid(
                            [wx.min(wx + inset), y, 0.0],
                            [wx.max(wx + inset), y + 0.9, 2.1],
                            door,
                        );
                    }
                    2 => {
                        let d = b.r(0.35, 0.6);
                        let m = b.vary(METAL, 0.4);
                        let xi = wx - side * d;
                        let (len, top) = (b.r(0.8, 1.6), b.r(0.9, 2.0));
                        b.cuboid([wx.min(xi), y, 0.0], [wx.max(xi), y + len, top], m);
                    }
                    3 => {
                        let xi = wx - side * 0.4;
                        b.cuboid([wx.min(xi), y, 0.0], [wx.max(xi), y + 1.6, 0.45], WOOD);
                    }
                    _ => {
                        let r = 0.2;
                        b.cylinder(wx - side * r, y, r, 0.0, height, CONCRETE);
                    }
                }
                y += b.r(1.5, 5.0);
            }
            let z = b.r(1.0, (height - 0.6).max(1.1)) as f64;
            let x = b.r(-half * 0.4, half * 0.4) as f64;
            b.finish_indoor(env, seed, height, [x, 0.0, z])
        }
        Env::Hall => {
            let half = b.r(6.0, 15.0);
            let len = b.r(20.0, 40.0);
            let height = b.r(4.0, 8.0);
            let wall = if b.chance(0.3) { WHITE } else { BRICK };
            let wall = b.vary(wall, 0.2);
            b.cuboid([-half - 0.3, -3.0, 0.0], [-half, len, height], wall);
            b.cuboid([half, -3.0, 0.0], [half + 0.3, len, height], wall);
            b.cuboid([-half, len, 0.0], [half, len + 0.3, height], wall);
            // Pillars on a grid.
            let (px, py) = (b.r(4.0, 8.0), b.r(4.0, 8.0));
            let round = b.chance(0.5);
            let mut y = py;
            while y < len - 1.0 {
                let mut x = -half + px / 2.0;
                while x < half {
                    if x.hypot(y) > 2.5 {
                        if round {
                            b.cylinder(x, y, 0.3, 0.0, height, CONCRETE);
                        } else {
                            b.cuboid(
                                [x - 0.3, y - 0.3, 0.0],
                                [x + 0.3, y + 0.3, height],
                                CONCRETE,
                            );
                        }
                    }
                    x += px;
                }
                y += py;
            }
            // Tables (top and four legs), chairs and shelves.
            let n = obstacles.unwrap_or_else(|| b.rng.random_range(5..20));
            let pts = scatter(
                &mut b,
                n,
                (-half + 1.0, half - 1.0),
                (2.5, len - 1.0),
                2.0,
                2.5,
            );
            for (x, y) in pts {
                match b.rng.random_range(0..3) {
                    0 => {
                        let (w, d) = (b.r(1.2, 2.0), b.r(0.7, 1.0));
                        b.cuboid([x, y, 0.72], [x + w, y + d, 0.76], WOOD);
                        for (lx, ly) in [
                            (x, y),
                            (x + w - 0.05, y),
                            (x, y + d - 0.05),
                            (x + w - 0.05, y + d - 0.05),
                        ] {
                            b.cuboid([lx, ly, 0.0], [lx + 0.05, ly + 0.05, 0.72], METAL);
                        }
                    }
                    1 => {
                        b.cuboid([x, y, 0.0], [x + 0.45, y + 0.45, 0.45], WOOD);
                        b.cuboid([x, y + 0.4, 0.45], [x + 0.45, y + 0.45, 0.9], WOOD);
                    }
                    _ => {
                        let m = b.vary(METAL, 0.4);
                        let (len, top) = (b.r(1.0, 2.5), b.r(1.5, 2.2));
                        b.cuboid([x, y, 0.0], [x + len, y + 0.4, top], m);
                    }
                }
            }
            let z = b.r(1.0, 2.5) as f64;
            b.finish_indoor(env, seed, height, [0.0, 0.0, z])
        }
        Env::Stairs => {
            let half = b.r(0.8, 1.6);
            let y0 = b.r(2.0, 4.0);
            let (rise, run) = (0.17, 0.29);
            let steps = b.rng.random_range(8..18);
            let m = if b.chance(0.5) { CONCRETE } else { WOOD };
            for i in 0..steps {
                let y = y0 + i as f32 * run;
                b.cuboid([-half, y, 0.0], [half, y + run, rise * (i + 1) as f32], m);
            }
            let top = rise * steps as f32;
            let y_top = y0 + steps as f32 * run;
            // Landing, then a wall or the next flight turning away.
            let land = b.r(1.2, 3.0);
            b.cuboid([-half, y_top, 0.0], [half, y_top + land, top], m);
            let wall = if b.chance(0.4) { WHITE } else { PLASTER };
            let wall = b.vary(wall, 0.15);
            let height = top + b.r(2.4, 3.5);
            b.cuboid(
                [-half, y_top + land, 0.0],
                [half, y_top + land + 0.2, height],
                wall,
            );
            // Side walls on one side, a railing (posts and a hand rail) on the other.
            let rail_side = if b.chance(0.5) { -1.0f32 } else { 1.0 };
            let wx = -rail_side * half;
            let xo = wx - rail_side * 0.2;
            b.cuboid(
                [wx.min(xo), -3.0, 0.0],
                [wx.max(xo), y_top + land + 0.2, height],
                wall,
            );
            let rx = rail_side * (half - 0.05);
            for i in (0..steps).step_by(2) {
                let y = y0 + (i as f32 + 0.5) * run;
                let z0 = rise * (i + 1) as f32;
                b.cylinder(rx, y, 0.02, z0, z0 + 0.9, METAL);
            }
            b.cuboid(
                [rx - 0.03, y0, rise + 0.9],
                [rx + 0.03, y_top, top + 0.95],
                METAL,
            );
            let z = b.r(1.0, 1.6) as f64;
            b.finish_indoor(env, seed, height, [0.0, 0.0, z])
        }
        Env::Fence => {
            // Paper Fig. 6: a wide obstacle across the whole view at about flight height,
            // with free space above it.
            let y = b.r(3.5, 9.0);
            let fh = b.r(1.0, 2.2);
            let h = (fh + b.r(-0.4, 1.0)).max(0.8) as f64;
            if b.chance(0.5) {
                // Boards.
                let mut x = -30.0;
                let w = b.r(0.08, 0.15);
                let gap = b.r(0.01, 0.05);
                let wood = b.vary(WOOD, 0.3);
                while x < 30.0 && !b.full() {
                    b.cuboid([x, y, 0.0], [x + w, y + 0.03, fh], wood);
                    x += w + gap;
                }
            } else {
                let m = if b.chance(0.5) { BRICK } else { CONCRETE };
                let m = b.vary(m, 0.2);
                b.cuboid([-40.0, y, 0.0], [40.0, y + 0.25, fh], m);
            }
            let n = obstacles.unwrap_or_else(|| b.rng.random_range(5..25));
            let pts = scatter(&mut b, n, (-30.0, 30.0), (y + 3.0, 60.0), 3.0, 0.0);
            for (x, ty) in pts {
                b.tree(x, ty);
            }
            let ground = b.vary(GRASS, 0.3);
            b.finish(env, seed, Some(ground), None, ([0.0, 0.0, h], 0.0))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_env_starts_clear_and_is_deterministic() {
        for env in Env::ALL {
            for seed in 0..5 {
                let w = World::generate(env, seed);
                let p = V3::new(
                    w.start.0[0] as f32,
                    w.start.0[1] as f32,
                    w.start.0[2] as f32,
                );
                assert!(
                    w.clearance(p) > 0.3,
                    "{env} seed {seed}: start has {} m clearance",
                    w.clearance(p)
                );
                assert!(!w.objects.is_empty(), "{env} seed {seed}: empty world");
                let again = World::generate(env, seed);
                assert_eq!(w.objects, again.objects);
            }
        }
    }

    #[test]
    fn env_names_round_trip_and_unknown_is_an_error() {
        for e in Env::ALL {
            assert_eq!(e.name().parse::<Env>().unwrap(), e);
        }
        let err = "jungle".parse::<Env>().unwrap_err().to_string();
        assert!(err.contains("jungle") && err.contains("forest"), "{err}");
        assert_eq!(
            Env::parse_list("forest, corridor,forest").unwrap(),
            vec![Env::Forest, Env::Corridor]
        );
        assert_eq!(Env::parse_list("all").unwrap().len(), 7);
        assert!(Env::parse_list(" , ").is_err());
    }

    #[test]
    fn obstacle_count_is_respected() {
        let w = World::generate_with(Env::Forest, 1, 300);
        assert_eq!(w.objects.len(), 300);
    }
}
