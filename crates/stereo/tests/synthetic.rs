//! Synthetic pairs with known disparity (expected values are the construction's own
//! disparities), a real scene as a regression guard, and bad inputs.

use deepfly_stereo::eval::{Scene, load_grey, score};
use deepfly_stereo::{Matcher, SgmConfig, StereoError, match_rectified};
use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A random texture: white noise on a grid of `cell` pixels, bilinearly interpolated, so it
/// can be sampled at sub-pixel positions.
struct Texture {
    w: usize,
    h: usize,
    v: Vec<f32>,
}

impl Texture {
    fn new(seed: u64, w: usize, h: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Texture {
            w,
            h,
            v: (0..w * h).map(|_| rng.random_range(0.0..255.0)).collect(),
        }
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let x = x.clamp(0.0, (self.w - 2) as f32);
        let y = y.clamp(0.0, (self.h - 2) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let g = |xx: usize, yy: usize| self.v[yy * self.w + xx];
        (g(x0, y0) * (1.0 - fx) + g(x0 + 1, y0) * fx) * (1.0 - fy)
            + (g(x0, y0 + 1) * (1.0 - fx) + g(x0 + 1, y0 + 1) * fx) * fy
    }
}

const W: u32 = 320;
const H: u32 = 200;

fn image(f: impl Fn(f32, f32) -> f32) -> GrayImage {
    // Sample at pixel centres; the texture is 2.5x coarser than pixels so it is smooth.
    GrayImage::from_fn(W, H, |x, y| {
        image::Luma([f(x as f32 / 2.5, y as f32 / 2.5).round().clamp(0.0, 255.0) as u8])
    })
}

/// Both matchers: full range (32 disparities) and coarse to fine (64, the smallest range that
/// takes the banded path), the latter also with four paths at full size.
fn configs() -> [SgmConfig; 3] {
    [
        SgmConfig {
            max_disparity: 32,
            ..SgmConfig::default()
        },
        SgmConfig {
            max_disparity: 64,
            pyramid: true,
            ..SgmConfig::default()
        },
        SgmConfig {
            max_disparity: 64,
            pyramid: true,
            fine_paths: 4,
            ..SgmConfig::default()
        },
    ]
}

/// Errors |d - truth| over pixels where `keep` holds, sorted.
fn errors(d: &[f32], truth: impl Fn(u32, u32) -> f32, keep: impl Fn(u32, u32) -> bool) -> Vec<f32> {
    let mut e = Vec::new();
    for y in 0..H {
        for x in 0..W {
            if keep(x, y) {
                e.push((d[(y * W + x) as usize] - truth(x, y)).abs());
            }
        }
    }
    e.sort_by(f32::total_cmp);
    e
}

/// Away from the left border (where x - d leaves the right image) and the other edges.
fn interior(x: u32, y: u32) -> bool {
    (40..W - 8).contains(&x) && (8..H - 8).contains(&y)
}

fn pct(e: &[f32], p: f32) -> f32 {
    e[((e.len() - 1) as f32 * p) as usize]
}

#[test]
fn constant_shift_to_sub_pixel() {
    let t = Texture::new(1, 200, 100);
    let d = 7.3f32;
    // Right image: the left one moved left by d pixels (x_right = x_left - d).
    let left = image(|x, y| t.at(x, y));
    let right = image(|x, y| t.at(x + d / 2.5, y));
    for cfg in configs() {
        let out = match_rectified(&left, &right, &cfg).unwrap();
        assert_eq!(out.disparity.data.len(), (W * H) as usize);
        assert!(out.disparity.data.iter().all(|v| v.is_finite()), "dense");
        // Away from the left border, where x - d leaves the right image.
        let e = errors(&out.disparity.data, |_, _| d, interior);
        assert!(pct(&e, 0.5) < 0.2, "median error {}", pct(&e, 0.5));
        assert!(
            pct(&e, 0.95) < 0.5,
            "95th percentile error {} ({cfg:?})",
            pct(&e, 0.95)
        );
    }
}

/// A kept matcher (its working memory reused, buffers swapped between calls) gives what a
/// fresh one gives, bit for bit, when the size changes between pairs and back.
#[test]
fn a_kept_matcher_equals_a_fresh_one_across_sizes() {
    let t = Texture::new(5, 200, 100);
    let (left, right) = (image(|x, y| t.at(x, y)), image(|x, y| t.at(x + 2.0, y)));
    let crop = |img: &GrayImage| image::imageops::crop_imm(img, 30, 20, 250, 140).to_image();
    let pairs = [
        (left.clone(), right.clone()),
        (crop(&left), crop(&right)),
        (left, right),
    ];
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for cfg in configs() {
        let mut kept = Matcher::new(cfg).unwrap();
        for (l, r) in &pairs {
            let a = kept.run(l, r).unwrap();
            let b = Matcher::new(cfg).unwrap().run(l, r).unwrap();
            assert_eq!(bits(&a.disparity.data), bits(&b.disparity.data), "{cfg:?}");
            assert_eq!(bits(&a.confidence), bits(&b.confidence), "{cfg:?}");
        }
    }
}

/// Several threads outside rayon's pool matching at once (as `cargo test` does, or an
/// application with one matcher per camera) all finish, each with the bits one match alone
/// gives: every match brings a helper job that spins for its work (`Matcher::run`), and such a
/// helper may run nested above another match's jobs; its idle limit must let them go on.
#[test]
fn concurrent_matches_from_outside_the_pool_finish_and_agree() {
    let t = Texture::new(9, 200, 100);
    let (left, right) = (image(|x, y| t.at(x, y)), image(|x, y| t.at(x + 4.0, y)));
    let cfg = configs()[1];
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let want = bits(
        &Matcher::new(cfg)
            .unwrap()
            .run(&left, &right)
            .unwrap()
            .disparity
            .data,
    );
    let (tx, rx) = std::sync::mpsc::channel();
    for _ in 0..6 {
        let (tx, l, r) = (tx.clone(), left.clone(), right.clone());
        std::thread::spawn(move || {
            let mut m = Matcher::new(cfg).unwrap();
            let maps: Vec<Vec<u32>> = (0..8)
                .map(|_| bits(&m.run(&l, &r).unwrap().disparity.data))
                .collect();
            tx.send(maps).unwrap();
        });
    }
    for _ in 0..6 {
        // A deadlock fails the test instead of hanging it (the 48 matches take well under
        // a second here).
        let maps = rx
            .recv_timeout(std::time::Duration::from_secs(120))
            .expect("every thread's matches finish");
        assert!(
            maps.iter().all(|m| *m == want),
            "the same bits as one match alone"
        );
    }
}

#[test]
fn slanted_plane() {
    let t = Texture::new(2, 200, 100);
    // d(x_left) = 4 + 0.03 x_left: 4 px at the left edge to 13.6 px at the right.
    let (a, b) = (4.0f32, 0.03f32);
    let left = image(|x, y| t.at(x, y));
    // x_right = x_left (1 - b) - a  =>  x_left = (x_right + a) / (1 - b), in pixels.
    let right = image(|x, y| t.at(((x * 2.5 + a) / (1.0 - b)) / 2.5, y));
    for cfg in configs() {
        let out = match_rectified(&left, &right, &cfg).unwrap();
        let e = errors(
            &out.disparity.data,
            |x, _| a + b * (x as f32 + 0.5),
            interior,
        );
        assert!(pct(&e, 0.5) < 0.25, "median error {}", pct(&e, 0.5));
        assert!(
            pct(&e, 0.95) < 0.75,
            "95th percentile error {} ({cfg:?})",
            pct(&e, 0.95)
        );
    }
}

#[test]
fn two_layers_with_occlusion() {
    let bg = Texture::new(3, 200, 100);
    let fg = Texture::new(4, 200, 100);
    let (dbg, dfg) = (4.0f32, 14.0f32);
    // Foreground square in left-image pixels.
    let inside = |x: f32, y: f32| (120.0..220.0).contains(&x) && (50.0..150.0).contains(&y);
    let left = image(|x, y| {
        if inside(x * 2.5, y * 2.5) {
            fg.at(x, y)
        } else {
            bg.at(x, y)
        }
    });
    // In the right view the foreground covers x_left - dfg; it hides background there.
    let right = image(|x, y| {
        let xl_fg = x * 2.5 + dfg;
        if inside(xl_fg, y * 2.5) {
            fg.at(xl_fg / 2.5, y)
        } else {
            bg.at((x * 2.5 + dbg) / 2.5, y)
        }
    });
    for cfg in configs() {
        let out = match_rectified(&left, &right, &cfg).unwrap();
        let truth = |x: u32, y: u32| {
            if inside(x as f32 + 0.5, y as f32 + 0.5) {
                dfg
            } else {
                dbg
            }
        };
        // Away from the square's edges (4 px) and the occluded strip left of it (dfg - dbg = 10 px).
        let near_edge = |x: u32, y: u32| {
            let (x, y) = (x as f32, y as f32);
            (106.0..224.0).contains(&x) && (46.0..154.0).contains(&y) && !inside(x, y)
                || inside(x, y) && !inside(x - 4.0, y - 4.0)
                || inside(x, y) && !inside(x + 4.0, y + 4.0)
        };
        let e = errors(&out.disparity.data, truth, |x, y| {
            interior(x, y) && !near_edge(x, y)
        });
        assert!(pct(&e, 0.5) < 0.25, "median error {}", pct(&e, 0.5));
        assert!(
            pct(&e, 0.97) < 1.0,
            "97th percentile error {}",
            pct(&e, 0.97)
        );
        // The occluded strip is filled from the background, not the foreground.
        let strip: Vec<f32> = (60..140)
            .map(|y| out.disparity.data[(y * W + 112) as usize])
            .collect();
        let bgish = strip.iter().filter(|&&v| (v - dbg).abs() < 2.0).count();
        assert!(
            bgish as f32 > 0.8 * strip.len() as f32,
            "occlusion filled with {strip:?} ({cfg:?})"
        );
    }
}

/// A real scene, as a regression guard (not the benchmark): bad-2 stays under 4 % (it is 3.24 %
/// in the bench; 3.5 % before the weighted median).
#[test]
fn real_scene_regression_guard() {
    let Some(dir) = deepfly_core::shared::locate("stereo/motorcycle_640x368") else {
        return;
    };
    let scene = Scene::load(&dir).unwrap();
    let cfg = SgmConfig {
        max_disparity: scene.disparities(),
        ..SgmConfig::default()
    };
    let out = match_rectified(&scene.left, &scene.right, &cfg).unwrap();
    let s = score(&out.disparity.data, &scene.gt, &scene.mask);
    assert_eq!(s.density, 100.0);
    assert!(s.bad2 < 4.0, "bad-2 {:.2} %", s.bad2);
}

#[test]
fn bad_inputs_give_typed_errors() {
    let t = Texture::new(5, 200, 100);
    let img = image(|x, y| t.at(x, y));
    let small = GrayImage::from_fn(100, 80, |x, y| *img.get_pixel(x, y));
    assert!(matches!(
        match_rectified(&img, &small, &configs()[1]),
        Err(StereoError::SizeMismatch { .. })
    ));
    let blank = GrayImage::from_pixel(W, H, image::Luma([128]));
    assert!(matches!(
        match_rectified(&blank, &img, &configs()[1]),
        Err(StereoError::NoTexture { which: "left", .. })
    ));
    let one = GrayImage::new(1, 1);
    assert!(matches!(
        match_rectified(&one, &one, &configs()[1]),
        Err(StereoError::TooSmall { .. })
    ));
    let bad = SgmConfig {
        max_disparity: 0,
        ..configs()[1]
    };
    assert!(matches!(
        match_rectified(&img, &img, &bad),
        Err(StereoError::Config(_))
    ));
    let bad = SgmConfig {
        fine_paths: 6,
        ..configs()[1]
    };
    match match_rectified(&img, &img, &bad) {
        Err(StereoError::Config(e)) => assert!(e.contains("fine_paths"), "{e}"),
        other => panic!("fine_paths 6 accepted: {other:?}"),
    }
    let dir = tempfile::tempdir().unwrap();
    let not_png = dir.path().join("x.png");
    std::fs::write(&not_png, b"this is not an image").unwrap();
    let e = load_grey(&not_png).unwrap_err().to_string();
    assert!(e.contains("x.png"), "{e}");
}

/// Odd and small sizes through the banded path (64 disparities, just over the 64-pixel
/// minimum, odd width so the half-size image drops a column) and the one-band path (32): dense
/// maps that still find a constant shift in the interior.
#[test]
fn odd_sizes_through_the_band_paths() {
    let t = Texture::new(6, 200, 100);
    let d = 5.0f32;
    for (w, h, dmax) in [(67u32, 65u32, 64usize), (33, 20, 32), (129, 71, 64)] {
        let left = GrayImage::from_fn(w, h, |x, y| {
            image::Luma([t.at(x as f32 / 2.5, y as f32 / 2.5).round() as u8])
        });
        let right = GrayImage::from_fn(w, h, |x, y| {
            image::Luma([t.at((x as f32 + d) / 2.5, y as f32 / 2.5).round() as u8])
        });
        let cfg = SgmConfig {
            max_disparity: dmax,
            ..SgmConfig::default()
        };
        let out = match_rectified(&left, &right, &cfg).unwrap();
        let v = &out.disparity.data;
        assert_eq!(v.len(), (w * h) as usize);
        assert!(v.iter().all(|x| x.is_finite()), "{w}x{h}: dense");
        // The centre pixel, well inside, within half a pixel of the shift.
        let c = v[((h / 2) * w + w / 2) as usize];
        assert!((c - d).abs() < 0.5, "{w}x{h} D {dmax}: centre {c}");
    }
}

/// JSON overrides (the examples' and the bench's parameter studies): the named fields change,
/// every other field keeps its value; unknown fields, wrong types, refused values and
/// malformed JSON are errors that name the problem.
#[test]
fn overrides_replace_only_the_named_fields() {
    let base = SgmConfig {
        max_disparity: 96,
        ..SgmConfig::default()
    };
    let cfg = base
        .with_overrides(r#"{"p2": 100, "fine_paths": 4}"#)
        .unwrap();
    assert_eq!(
        cfg,
        SgmConfig {
            p2: 100,
            fine_paths: 4,
            ..base
        }
    );
    assert_eq!(base.with_overrides("{}").unwrap(), base);
    let err = |json: &str| match base.with_overrides(json) {
        Err(StereoError::Config(e)) => e,
        other => panic!("{json} accepted: {other:?}"),
    };
    assert!(err(r#"{"p3": 1}"#).contains("p3"));
    assert!(err(r#"{"p2": "high"}"#).contains("invalid type"));
    assert!(err(r#"{"fine_paths": 5}"#).contains("fine_paths must be 8 or 4"));
    assert!(err("[1, 2]").contains("overrides [1, 2]"));
}
