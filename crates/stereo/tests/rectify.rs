//! Rectification on synthetic translation pairs rendered with a known motion: the expected
//! direction and rotation are the ones the pair was rendered with, and rectified rows are
//! checked by projecting known 3-D points through both cameras.

use deepfly_core::FrameSize;
use deepfly_core::waypoint::Intrinsics;
use deepfly_stereo::rectify::{RectifyConfig, RectifyError, rectify};
use image::GrayImage;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const K: Intrinsics = Intrinsics {
    fx: 280.0,
    fy: 280.0,
    cx: 159.5,
    cy: 119.5,
    size: FrameSize::new(320, 240),
};

/// Value noise on a grid, bilinear.
struct Noise {
    n: usize,
    v: Vec<f64>,
}

impl Noise {
    fn new(seed: u64) -> Self {
        let n = 700;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Noise {
            n,
            v: (0..n * n).map(|_| rng.random_range(0.0..255.0)).collect(),
        }
    }
    fn at(&self, x: f64, y: f64) -> f64 {
        let (x, y) = (
            x.clamp(0.0, (self.n - 2) as f64),
            y.clamp(0.0, (self.n - 2) as f64),
        );
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let g = |a: usize, b: usize| self.v[b * self.n + a];
        (g(x0, y0) * (1.0 - fx) + g(x0 + 1, y0) * fx) * (1.0 - fy)
            + (g(x0, y0 + 1) * (1.0 - fx) + g(x0 + 1, y0 + 1) * fx) * fy
    }
}

/// Fronto-parallel textured rectangles (z, x0..x1, y0..y1, texture cell in metres: about
/// 3 px in the image, like a camera's blur); the last one is an unbounded background.
const PLANES: [(f64, f64, f64, f64, f64, f64); 4] = [
    (4.0, -0.3, 0.5, -0.6, 1.5, 0.045),
    (6.0, -2.5, -0.5, -1.5, 1.0, 0.065),
    (10.0, 0.5, 3.0, -2.0, 0.5, 0.11),
    (25.0, -1e9, 1e9, -1e9, 1e9, 0.27),
];

struct World {
    noise: Noise,
}

impl World {
    /// Nearest surface point along a ray.
    fn hit(&self, o: Vector3<f64>, d: Vector3<f64>) -> Option<(Vector3<f64>, usize)> {
        PLANES
            .iter()
            .enumerate()
            .filter_map(|(i, &(z, x0, x1, y0, y1, _))| {
                let s = (z - o.z) / d.z;
                let p = o + d * s;
                (s > 0.0 && (x0..x1).contains(&p.x) && (y0..y1).contains(&p.y)).then_some((s, p, i))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, p, i)| (p, i))
    }

    /// The view of a camera at centre `c` with world-to-camera rotation `r`.
    fn render(&self, r: &Matrix3<f64>, c: Vector3<f64>) -> GrayImage {
        GrayImage::from_fn(320, 240, |u, v| {
            let ray = r.transpose()
                * Vector3::new((u as f64 - K.cx) / K.fx, (v as f64 - K.cy) / K.fy, 1.0);
            let Some((p, i)) = self.hit(c, ray) else {
                return image::Luma([0]);
            };
            let cell = PLANES[i].5;
            let off = 40.0 * i as f64;
            image::Luma([self
                .noise
                .at(p.x / cell + 350.0 + off, p.y / cell + 350.0)
                .round() as u8])
        })
    }
}

fn project(r: &Matrix3<f64>, c: Vector3<f64>, p: Vector3<f64>) -> (f64, f64) {
    let q = r * (p - c);
    (K.fx * q.x / q.z + K.cx, K.fy * q.y / q.z + K.cy)
}

fn apply(h: &[[f64; 3]; 3], p: (f64, f64)) -> (f64, f64) {
    let v = [
        h[0][0] * p.0 + h[0][1] * p.1 + h[0][2],
        h[1][0] * p.0 + h[1][1] * p.1 + h[1][2],
        h[2][0] * p.0 + h[2][1] * p.1 + h[2][2],
    ];
    (v[0] / v[2], v[1] / v[2])
}

fn rot(roll: f64, pitch: f64, yaw: f64) -> Matrix3<f64> {
    Rotation3::from_euler_angles(pitch.to_radians(), yaw.to_radians(), roll.to_radians())
        .into_inner()
}

/// Renders a pair for camera b at `c` rotated by `r`, rectifies it, and checks the estimate and
/// the rows of 3-D points seen by both cameras.
fn check(c: Vector3<f64>, r: Matrix3<f64>, max_direction_err_deg: f64) {
    let world = World {
        noise: Noise::new(11),
    };
    let (ra, ca) = (Matrix3::identity(), Vector3::zeros());
    let a = world.render(&ra, ca);
    let b = world.render(&r, c);
    let out = rectify(&a, &b, &K, &RectifyConfig::default()).unwrap();
    let e = out.estimate;
    let want = c.normalize();
    let got = Vector3::from(e.direction);
    let angle_err = want.dot(&got).clamp(-1.0, 1.0).acos().to_degrees();
    assert!(
        angle_err < max_direction_err_deg,
        "direction {got:?} vs {want:?}: {angle_err:.2} degrees off ({e:?})"
    );
    let true_rot = ((r.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    assert!(
        (e.rotation_deg - true_rot).abs() < 0.15,
        "rotation {} vs {true_rot}",
        e.rotation_deg
    );
    assert_eq!(e.second_is_left, c.x < 0.0);
    assert!(e.inliers >= 30 && e.median_error_px < 0.5, "{e:?}");
    // Points on the planes, seen in both frames: after rectification they share a row, and
    // the left view's column is right of the right view's (positive disparity).
    let (hl, hr, cl, rl, cr, rr) = if e.second_is_left {
        (out.h_left, out.h_right, c, r, ca, ra)
    } else {
        (out.h_left, out.h_right, ca, ra, c, r)
    };
    let mut dy = Vec::new();
    for &(z, x, y) in &[
        (4.0, 0.0, 0.0),
        (6.0, -1.5, -0.5),
        (10.0, 1.5, -1.0),
        (25.0, 5.0, 3.0),
        (25.0, -6.0, -4.0),
        (6.0, -0.8, 0.8),
    ] {
        let p = Vector3::new(x, y, z);
        let (ul, ur) = (
            apply(&hl, project(&rl, cl, p)),
            apply(&hr, project(&rr, cr, p)),
        );
        dy.push((ul.1 - ur.1).abs());
        assert!(ul.0 - ur.0 > 0.0, "disparity {} at {p:?}", ul.0 - ur.0);
    }
    let worst = dy.iter().copied().fold(0.0, f64::max);
    assert!(worst < 0.5, "rows differ by up to {worst:.3} px: {dy:?}");
}

/// The sub-pixel matches agree with the geometry the pair was rendered with: Sampson error of
/// the true motion, median under 0.1 px, 90 % under 0.25 px.
#[test]
fn matches_fit_the_rendered_geometry() {
    let world = World {
        noise: Noise::new(11),
    };
    let (c, r) = (Vector3::new(0.25, 0.015, -0.02), rot(0.7, 0.5, 1.0));
    let a = world.render(&Matrix3::identity(), Vector3::zeros());
    let b = world.render(&r, c);
    let m = deepfly_stereo::rectify::feature_matches(&a, &b, &RectifyConfig::default());
    assert!(m.len() > 100, "{} matches", m.len());
    // X_b = R X_a + t with t = -R c; E = [t]x R.
    let t = -(r * c);
    let e = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0) * r;
    let n = |p: (f64, f64)| Vector3::new((p.0 - K.cx) / K.fx, (p.1 - K.cy) / K.fy, 1.0);
    let mut errs: Vec<f64> = m
        .iter()
        .map(|&(pa, pb)| {
            let (xa, xb) = (n(pa), n(pb));
            let (ea, etb) = (e * xa, e.transpose() * xb);
            let num = xb.dot(&ea);
            (num * num / (ea.x * ea.x + ea.y * ea.y + etb.x * etb.x + etb.y * etb.y)).sqrt() * K.fx
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    let (med, p90) = (errs[errs.len() / 2], errs[errs.len() * 9 / 10]);
    assert!(
        med < 0.1 && p90 < 0.25,
        "median {med:.3} px, 90th percentile {p90:.3} px"
    );
}

#[test]
fn recovers_sideways_motion_with_drift_and_rotation() {
    // 25 cm right, 1.5 cm down, 2 cm back; roll 0.7, pitch 0.5, yaw 1.0 degrees.
    check(Vector3::new(0.25, 0.015, -0.02), rot(0.7, 0.5, 1.0), 1.5);
}

#[test]
fn the_drone_moving_left_gives_the_second_frame_as_left_view() {
    // Right to left, as the paper's drone: the second frame is the left view.
    check(Vector3::new(-0.25, -0.02, 0.03), rot(-0.4, 0.8, -1.2), 1.5);
}

#[test]
fn rectification_recovers_a_vertical_offset() {
    // A pure 4 cm vertical offset on top of the 25 cm slide, no rotation.
    check(Vector3::new(0.25, 0.04, 0.0), Matrix3::identity(), 1.5);
}

#[test]
fn failed_manoeuvres_are_typed_errors() {
    let world = World {
        noise: Noise::new(12),
    };
    let i = Matrix3::identity();
    let a = world.render(&i, Vector3::zeros());
    let cfg = RectifyConfig::default();
    // Did not move.
    assert!(matches!(
        rectify(&a, &a, &K, &cfg),
        Err(RectifyError::NoMotion { .. })
    ));
    // Flew forward instead of sideways.
    let fwd = world.render(&i, Vector3::new(0.02, 0.0, 0.4));
    let e = rectify(&a, &fwd, &K, &cfg).unwrap_err();
    assert!(matches!(e, RectifyError::NotSideways { .. }), "{e}");
    // Turned 12 degrees while sliding.
    let turned = world.render(&rot(0.0, 0.0, 12.0), Vector3::new(0.25, 0.0, 0.0));
    let e = rectify(&a, &turned, &K, &cfg).unwrap_err();
    assert!(matches!(e, RectifyError::RotationTooLarge { .. }), "{e}");
    // No texture.
    let blank = GrayImage::from_pixel(320, 240, image::Luma([90]));
    assert!(matches!(
        rectify(&blank, &blank, &K, &cfg),
        Err(RectifyError::TooFewMatches { .. })
    ));
    // Different sizes.
    let small = GrayImage::new(160, 120);
    assert!(matches!(
        rectify(&a, &small, &K, &cfg),
        Err(RectifyError::SizeMismatch { .. })
    ));
}

/// The whole chain on an unrectified pair: the near plane (4 m) and the background (25 m) get
/// their disparities f·B/Z = 280 · 0.2512 / Z: 17.6 px and 2.81 px.
#[test]
fn translation_pair_to_disparity() {
    use deepfly_stereo::{SgmConfig, translation_pair};
    let world = World {
        noise: Noise::new(21),
    };
    let (c, r) = (Vector3::new(0.25, 0.015, -0.02), rot(0.3, 0.4, 0.6));
    let a = world.render(&Matrix3::identity(), Vector3::zeros());
    let b = world.render(&r, c);
    let sgm = SgmConfig {
        max_disparity: 32,
        ..SgmConfig::default()
    };
    let out = translation_pair(&a, &b, &K, &RectifyConfig::default(), &sgm).unwrap();
    let d = &out.stereo.disparity;
    let baseline = c.norm();
    for (p, z) in [
        (Vector3::new(0.1, 0.45, 4.0), 4.0),
        (Vector3::new(4.0, 3.0, 25.0), 25.0),
    ] {
        let (u, v) = apply(
            &out.rectified.h_left,
            project(&Matrix3::identity(), Vector3::zeros(), p),
        );
        let mut around: Vec<f32> = Vec::new();
        for dy in -2..=2 {
            for dx in -2..=2 {
                around.push(d.get(
                    (u.round() as i64 + dx) as u32,
                    (v.round() as i64 + dy) as u32,
                ));
            }
        }
        around.sort_by(f32::total_cmp);
        let got = around[12] as f64;
        let want = K.fx * baseline / z;
        assert!(
            (got - want).abs() < 0.5,
            "at {z} m: disparity {got:.2}, expected {want:.2}"
        );
    }
}

/// A real, already rectified pair (../shared/stereo): the estimate must say "slid right, no
/// rotation", in either frame order.
#[test]
fn real_rectified_pair_reads_as_a_pure_slide() {
    use deepfly_stereo::eval::load_grey;
    let Some(dir) = deepfly_core::shared::locate("stereo/motorcycle_640x368") else {
        return;
    };
    let (l, r) = (
        load_grey(&dir.join("left.png")).unwrap(),
        load_grey(&dir.join("right.png")).unwrap(),
    );
    let k = Intrinsics::BEBOP1;
    let cfg = RectifyConfig::default();
    let e = rectify(&l, &r, &k, &cfg).unwrap().estimate;
    assert!(e.direction[0] > 0.98 && !e.second_is_left, "{e:?}");
    assert!(e.rotation_deg < 0.5, "{e:?}");
    let e = rectify(&r, &l, &k, &cfg).unwrap().estimate;
    assert!(e.direction[0] < -0.98 && e.second_is_left, "{e:?}");
}
