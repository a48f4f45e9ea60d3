//! Rays, bounding boxes and the three solid shapes worlds are made of.
//!
//! World frame: x east, y north, z up, metres. The ground is the plane z = 0.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

pub type V3 = Vector3<f32>;

/// A ray `origin + t · dir`. `dir` need not be unit length: the camera casts rays whose
/// camera-frame z component is 1, so `t` is the depth along the optical axis.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: V3,
    pub dir: V3,
    /// Component-wise `1 / dir`, for slab tests.
    pub inv: V3,
}

impl Ray {
    pub fn new(origin: V3, dir: V3) -> Self {
        Self {
            origin,
            dir,
            inv: V3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z),
        }
    }

    pub fn at(&self, t: f32) -> V3 {
        self.origin + self.dir * t
    }
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        min: [f32::INFINITY; 3],
        max: [f32::NEG_INFINITY; 3],
    };

    pub fn new(min: [f32; 3], max: [f32; 3]) -> Self {
        Self { min, max }
    }

    pub fn union(&self, o: &Aabb) -> Aabb {
        let mut r = *self;
        for a in 0..3 {
            r.min[a] = r.min[a].min(o.min[a]);
            r.max[a] = r.max[a].max(o.max[a]);
        }
        r
    }

    pub fn centre(&self) -> [f32; 3] {
        [0, 1, 2].map(|a| 0.5 * (self.min[a] + self.max[a]))
    }

    pub fn extent(&self) -> [f32; 3] {
        [0, 1, 2].map(|a| self.max[a] - self.min[a])
    }

    pub fn surface(&self) -> f32 {
        let e = self.extent().map(|v| v.max(0.0));
        2.0 * (e[0] * e[1] + e[1] * e[2] + e[0] * e[2])
    }

    /// Entry distance of the ray into the box within `(0, t_max)`, if it enters.
    #[inline]
    pub fn enter(&self, ray: &Ray, t_max: f32) -> Option<f32> {
        let mut t0 = 0.0f32;
        let mut t1 = t_max;
        for a in 0..3 {
            let (o, inv) = (ray.origin[a], ray.inv[a]);
            let mut ta = (self.min[a] - o) * inv;
            let mut tb = (self.max[a] - o) * inv;
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            // NaN (0 · inf on a slab face) compares false and leaves the interval alone.
            if ta > t0 {
                t0 = ta;
            }
            if tb < t1 {
                t1 = tb;
            }
        }
        (t0 <= t1).then_some(t0)
    }
}

/// A solid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Shape {
    /// An axis-aligned box: walls, buildings, cars, steps, slats, furniture.
    Cuboid { min: [f32; 3], max: [f32; 3] },
    /// A vertical cylinder with flat caps: trunks, poles, pillars.
    Cylinder {
        /// Axis position (x, y).
        centre: [f32; 2],
        radius: f32,
        /// Bottom and top heights.
        z0: f32,
        z1: f32,
    },
    /// A sphere: foliage, bushes, lamps.
    Sphere { centre: [f32; 3], radius: f32 },
}

/// Where a ray meets a surface.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f32,
    /// Outward unit normal.
    pub normal: V3,
}

impl Shape {
    pub fn bounds(&self) -> Aabb {
        match *self {
            Shape::Cuboid { min, max } => Aabb::new(min, max),
            Shape::Cylinder {
                centre,
                radius,
                z0,
                z1,
            } => Aabb::new(
                [centre[0] - radius, centre[1] - radius, z0],
                [centre[0] + radius, centre[1] + radius, z1],
            ),
            Shape::Sphere { centre, radius } => Aabb::new(
                [centre[0] - radius, centre[1] - radius, centre[2] - radius],
                [centre[0] + radius, centre[1] + radius, centre[2] + radius],
            ),
        }
    }

    /// The nearest intersection with `t` in `(T_MIN, t_max)`; rays starting inside a solid
    /// see its inside surface (the camera is never placed inside one).
    #[inline(always)]
    pub fn intersect(&self, ray: &Ray, t_max: f32) -> Option<Hit> {
        match *self {
            Shape::Cuboid { min, max } => cuboid(ray, min, max, t_max),
            Shape::Cylinder {
                centre,
                radius,
                z0,
                z1,
            } => cylinder(ray, centre, radius, z0, z1, t_max),
            Shape::Sphere { centre, radius } => sphere(ray, centre, radius, t_max),
        }
    }

    /// Distance from a point to the solid (0 inside); used for collision checks.
    pub fn distance(&self, p: V3) -> f32 {
        match *self {
            Shape::Cuboid { min, max } => {
                let d = V3::from_fn(|a, _| (min[a] - p[a]).max(p[a] - max[a]).max(0.0));
                d.norm()
            }
            Shape::Cylinder {
                centre,
                radius,
                z0,
                z1,
            } => {
                let r = ((p.x - centre[0]).hypot(p.y - centre[1]) - radius).max(0.0);
                let z = (z0 - p.z).max(p.z - z1).max(0.0);
                r.hypot(z)
            }
            Shape::Sphere { centre, radius } => ((p - V3::from(centre)).norm() - radius).max(0.0),
        }
    }
}

/// Smallest accepted hit distance (metres along a unit-depth ray): no self-hits.
pub const T_MIN: f32 = 1e-4;

#[inline(always)]
fn cuboid(ray: &Ray, min: [f32; 3], max: [f32; 3], t_max: f32) -> Option<Hit> {
    let mut t0 = f32::NEG_INFINITY;
    let mut t1 = f32::INFINITY;
    let (mut axis0, mut axis1) = (0usize, 0usize);
    for a in 0..3 {
        let (o, inv) = (ray.origin[a], ray.inv[a]);
        if !inv.is_finite() {
            // Parallel to this slab pair: inside it or never.
            if o < min[a] || o > max[a] {
                return None;
            }
            continue;
        }
        let mut ta = (min[a] - o) * inv;
        let mut tb = (max[a] - o) * inv;
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        if ta > t0 {
            t0 = ta;
            axis0 = a;
        }
        if tb < t1 {
            t1 = tb;
            axis1 = a;
        }
    }
    if t0 > t1 {
        return None;
    }
    let (t, axis, outward) = if t0 > T_MIN {
        (t0, axis0, -component(&ray.dir, axis0).signum())
    } else {
        (t1, axis1, component(&ray.dir, axis1).signum())
    };
    if t <= T_MIN || t >= t_max {
        return None;
    }
    // Built from selects: a store into one lane and a reload of the vector stalled.
    let lane = |a: usize| if axis == a { outward } else { 0.0 };
    Some(Hit {
        t,
        normal: V3::new(lane(0), lane(1), lane(2)),
    })
}

/// `v[a]` by selects (indexing a vector held in registers stores it first).
#[inline(always)]
fn component(v: &V3, a: usize) -> f32 {
    match a {
        0 => v.x,
        1 => v.y,
        _ => v.z,
    }
}

#[inline(always)]
fn cylinder(ray: &Ray, c: [f32; 2], r: f32, z0: f32, z1: f32, t_max: f32) -> Option<Hit> {
    let (ox, oy) = (ray.origin.x - c[0], ray.origin.y - c[1]);
    let (dx, dy) = (ray.dir.x, ray.dir.y);
    let mut best: Option<Hit> = None;
    let take = |t: f32, n: V3, best: &mut Option<Hit>| {
        if t > T_MIN && t < t_max && best.is_none_or(|b| t < b.t) {
            *best = Some(Hit { t, normal: n });
        }
    };
    let a = dx * dx + dy * dy;
    if a > 0.0 {
        let b = ox * dx + oy * dy;
        let cc = ox * ox + oy * oy - r * r;
        let disc = b * b - a * cc;
        if disc >= 0.0 {
            let s = disc.sqrt();
            let inv_a = 1.0 / a;
            for t in [(-b - s) * inv_a, (-b + s) * inv_a] {
                let z = ray.origin.z + t * ray.dir.z;
                if z >= z0 && z <= z1 {
                    let n = V3::new(ox + t * dx, oy + t * dy, 0.0) / r;
                    take(t, n, &mut best);
                }
            }
        }
    }
    if ray.dir.z != 0.0 {
        for (zc, nz) in [(z0, -1.0f32), (z1, 1.0)] {
            let t = (zc - ray.origin.z) / ray.dir.z;
            let (x, y) = (ox + t * dx, oy + t * dy);
            if x * x + y * y <= r * r {
                take(t, V3::new(0.0, 0.0, nz), &mut best);
            }
        }
    }
    best
}

#[inline(always)]
fn sphere(ray: &Ray, c: [f32; 3], r: f32, t_max: f32) -> Option<Hit> {
    let oc = ray.origin - V3::from(c);
    let a = ray.dir.norm_squared();
    let b = oc.dot(&ray.dir);
    let cc = oc.norm_squared() - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    // The numerically stable root pair (no cancellation for the near root).
    let q = -b - s.copysign(b);
    let (ta, tb) = if q != 0.0 {
        (q / a, cc / q)
    } else {
        (0.0, 0.0)
    };
    let (t0, t1) = if ta < tb { (ta, tb) } else { (tb, ta) };
    let t = if t0 > T_MIN { t0 } else { t1 };
    if t <= T_MIN || t >= t_max {
        return None;
    }
    let n = (oc + ray.dir * t) / r;
    Some(Hit { t, normal: n })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuboid_face_by_hand() {
        // Ray from the origin along +y meets the box's y = 5 face at t = 5, normal -y.
        let s = Shape::Cuboid {
            min: [-1.0, 5.0, -1.0],
            max: [1.0, 6.0, 1.0],
        };
        let h = s
            .intersect(&Ray::new(V3::zeros(), V3::new(0.0, 1.0, 0.0)), 100.0)
            .unwrap();
        assert_eq!(h.t, 5.0);
        assert_eq!(h.normal, V3::new(0.0, -1.0, 0.0));
        // Beyond t_max: no hit; pointing away: no hit.
        assert!(
            s.intersect(&Ray::new(V3::zeros(), V3::new(0.0, 1.0, 0.0)), 4.0)
                .is_none()
        );
        assert!(
            s.intersect(&Ray::new(V3::zeros(), V3::new(0.0, -1.0, 0.0)), 100.0)
                .is_none()
        );
    }

    #[test]
    fn cylinder_side_and_cap_by_hand() {
        // Axis at (0, 10), radius 0.5: a ray along +y at z = 1 meets the side at y = 9.5.
        let s = Shape::Cylinder {
            centre: [0.0, 10.0],
            radius: 0.5,
            z0: 0.0,
            z1: 2.0,
        };
        let side = s
            .intersect(
                &Ray::new(V3::new(0.0, 0.0, 1.0), V3::new(0.0, 1.0, 0.0)),
                100.0,
            )
            .unwrap();
        assert!((side.t - 9.5).abs() < 1e-5);
        assert!((side.normal - V3::new(0.0, -1.0, 0.0)).norm() < 1e-5);
        // Straight down onto the axis from z = 5: the top cap at t = 3.
        let cap = s
            .intersect(
                &Ray::new(V3::new(0.0, 10.0, 5.0), V3::new(0.0, 0.0, -1.0)),
                100.0,
            )
            .unwrap();
        assert_eq!(cap.t, 3.0);
        assert_eq!(cap.normal, V3::new(0.0, 0.0, 1.0));
        // Passing above the top: nothing.
        assert!(
            s.intersect(
                &Ray::new(V3::new(0.0, 0.0, 2.5), V3::new(0.0, 1.0, 0.0)),
                100.0
            )
            .is_none()
        );
    }

    #[test]
    fn sphere_by_hand_and_distance() {
        // Centre (0, 10, 0), radius 2: a ray along +y meets it at t = 8; a ray offset by
        // x = 1 at t = 10 - sqrt(3).
        let s = Shape::Sphere {
            centre: [0.0, 10.0, 0.0],
            radius: 2.0,
        };
        let h = s
            .intersect(&Ray::new(V3::zeros(), V3::new(0.0, 1.0, 0.0)), 100.0)
            .unwrap();
        assert_eq!(h.t, 8.0);
        let h = s
            .intersect(
                &Ray::new(V3::new(1.0, 0.0, 0.0), V3::new(0.0, 1.0, 0.0)),
                100.0,
            )
            .unwrap();
        assert!((h.t - (10.0 - 3f32.sqrt())).abs() < 1e-5);
        assert_eq!(s.distance(V3::new(0.0, 5.0, 0.0)), 3.0);
        let c = Shape::Cuboid {
            min: [0.0; 3],
            max: [1.0; 3],
        };
        assert_eq!(c.distance(V3::new(4.0, 0.5, 5.0)), 5.0);
        assert_eq!(c.distance(V3::new(0.5, 0.5, 0.5)), 0.0);
    }
}
