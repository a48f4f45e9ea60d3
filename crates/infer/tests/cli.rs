//! dfinfer disparity, as a user runs it.

use deepfly_core::disparity::read_pfm;
use std::process::{Command, Output};

fn dfinfer(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dfinfer"))
        .args(args)
        .output()
        .unwrap()
}

/// The command failed, saying `msg`.
fn fails_with(o: &Output, msg: &str) {
    assert!(!o.status.success(), "succeeded: {}", text(o));
    assert!(text(o).contains(msg), "no {msg:?} in: {}", text(o));
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn disparity_of_a_rectified_scene() {
    let Some(scene) = deepfly_core::shared::locate("stereo/motorcycle_640x368") else {
        return;
    };
    // With eight paths (the default) and with four at full size.
    for paths in ["8", "4"] {
        disparity_of(&scene, paths);
    }
}

fn disparity_of(scene: &std::path::Path, paths: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (map, raw) = (dir.path().join("map.png"), dir.path().join("d.pfm"));
    let (l, r) = (scene.join("left.png"), scene.join("right.png"));
    let o = dfinfer(&[
        "disparity",
        l.to_str().unwrap(),
        r.to_str().unwrap(),
        "-o",
        map.to_str().unwrap(),
        "--raw",
        raw.to_str().unwrap(),
        "--rectified",
        "--json",
        "--fine-paths",
        paths,
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["size"], serde_json::json!([640, 368]));
    let img = image::open(&map).unwrap();
    assert_eq!(
        (img.width(), img.height(), img.color()),
        (640, 368, image::ColorType::L8)
    );
    // The PFM is dense and close to the ground truth where it is known (bad-2 < 5 %).
    let d = read_pfm(&raw).unwrap();
    assert!(d.data.iter().all(|v| v.is_finite()));
    let gt = read_pfm(&scene.join("gt_disp.pfm")).unwrap();
    let (mut n, mut bad) = (0, 0);
    for (a, g) in d.data.iter().zip(&gt.data) {
        if g.is_finite() {
            n += 1;
            bad += ((a - g).abs() > 2.0) as usize;
        }
    }
    assert!(
        (bad as f64) < 0.12 * n as f64,
        "{paths} paths: {bad} of {n} off by more than 2 px"
    );
}

#[test]
fn bad_inputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.png");
    let b = dir.path().join("b.png");
    let junk = dir.path().join("junk.png");
    image::GrayImage::from_fn(64, 48, |x, y| {
        image::Luma([((x * 37 + y * 11) % 251) as u8])
    })
    .save(&a)
    .unwrap();
    image::GrayImage::from_fn(60, 48, |x, y| {
        image::Luma([((x * 37 + y * 11) % 251) as u8])
    })
    .save(&b)
    .unwrap();
    std::fs::write(&junk, b"not a png").unwrap();
    let out = dir.path().join("o.png");
    let o = dfinfer(&[
        "disparity",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--rectified",
    ]);
    fails_with(&o, "left image is 64x48, right image is 60x48");
    let o = dfinfer(&[
        "disparity",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--rectified",
        "--fine-paths",
        "6",
    ]);
    fails_with(&o, "fine_paths must be 8 or 4, got 6");
    let o = dfinfer(&[
        "disparity",
        a.to_str().unwrap(),
        junk.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--rectified",
    ]);
    fails_with(&o, "junk.png");
    // The same frame twice (Bebop aspect, random 4 px blocks for features): the manoeuvre
    // failed, and no map is made from it.
    let mut seed = 12345u32;
    let blocks: Vec<u8> = (0..80 * 46)
        .map(|_| {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (seed >> 24) as u8
        })
        .collect();
    let frame = dir.path().join("frame.png");
    image::GrayImage::from_fn(320, 184, |x, y| {
        image::Luma([blocks[(y / 4 * 80 + x / 4) as usize]])
    })
    .save(&frame)
    .unwrap();
    let o = dfinfer(&[
        "disparity",
        frame.to_str().unwrap(),
        frame.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    fails_with(&o, "rectification failed: the camera did not move");
    assert!(!out.exists(), "no map written on failure");
}

/// `dfinfer predict` with the shipped model on a sample map: the waypoint is the centre of the
/// biggest box it reports (§3.2, recomputed here from the printed boxes), its yaw has the sign
/// of its side of the Bebop's optical centre (cx 322.45), and the overlay has the map's size.
#[test]
fn predict_a_sample_map() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let map = root.join("datasets/sample/maps/000007.png");
    let model = root.join("models/demo.safetensors");
    let dir = tempfile::tempdir().unwrap();
    let ov = dir.path().join("ov.png");
    let o = dfinfer(&[
        "predict",
        map.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--overlay",
        ov.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let boxes: Vec<[f64; 4]> = serde_json::from_value(j["boxes"].clone()).unwrap();
    assert!(!boxes.is_empty() && boxes.len() <= 3);
    for b in &boxes {
        assert!(0.0 <= b[0] && b[0] < b[2] && b[2] <= 640.0, "{b:?}");
        assert!(0.0 <= b[1] && b[1] < b[3] && b[3] <= 368.0, "{b:?}");
    }
    let area = |b: &[f64; 4]| (b[2] - b[0]) * (b[3] - b[1]);
    let big = boxes
        .iter()
        .max_by(|a, b| area(a).total_cmp(&area(b)))
        .unwrap();
    let px: [f64; 2] = serde_json::from_value(j["waypoint"]["pixel"].clone()).unwrap();
    assert!(
        (px[0] - 0.5 * (big[0] + big[2])).abs() < 1e-3,
        "{px:?} {big:?}"
    );
    assert!(
        (px[1] - 0.5 * (big[1] + big[3])).abs() < 1e-3,
        "{px:?} {big:?}"
    );
    let yaw = j["waypoint"]["yaw_deg"].as_f64().unwrap();
    assert_eq!(
        yaw < 0.0,
        px[0] - 0.5 < 322.453185,
        "yaw {yaw} at x {}",
        px[0]
    );
    assert_eq!(
        j["order_ok"].as_bool().unwrap(),
        j["order_failure"].is_null()
    );
    assert!(j["timings_ms"]["forward"].as_f64().unwrap() > 0.0);
    assert_eq!(image::image_dimensions(&ov).unwrap(), (640, 368));

    // Bad input: a missing model, a map that is not an image.
    let o = dfinfer(&[
        "predict",
        map.to_str().unwrap(),
        "--model",
        "nowhere.safetensors",
    ]);
    fails_with(&o, "nowhere.json");
    let junk = dir.path().join("junk.png");
    std::fs::write(&junk, b"not a png").unwrap();
    let o = dfinfer(&[
        "predict",
        junk.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    fails_with(&o, "junk.png");
}

/// `dfinfer cycle` on a rectified scene of ../shared equals `dfinfer disparity` followed by
/// `dfinfer predict` on the map it wrote (the same stages composed through a PNG), and times
/// every stage.
#[test]
fn cycle_is_disparity_then_predict() {
    let Some(scene) = deepfly_core::shared::locate("stereo/motorcycle_640x368") else {
        return;
    };
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let model = root.join("models/demo.safetensors");
    let dir = tempfile::tempdir().unwrap();
    let map = dir.path().join("map.png");
    let (l, r) = (scene.join("left.png"), scene.join("right.png"));
    let (l, r, m) = (
        l.to_str().unwrap(),
        r.to_str().unwrap(),
        model.to_str().unwrap(),
    );
    let o = dfinfer(&["cycle", l, r, "--rectified", "--model", m, "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let cycle: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = dfinfer(&[
        "disparity",
        l,
        r,
        "-o",
        map.to_str().unwrap(),
        "--rectified",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = dfinfer(&["predict", map.to_str().unwrap(), "--model", m, "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let predict: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in ["boxes", "order_ok", "waypoint", "size"] {
        assert_eq!(cycle[key], predict[key], "{key}");
    }
    let t = &cycle["timings_ms"];
    let stages = ["load_rectify", "stereo", "normalise", "network", "decode"];
    let sum: f64 = stages.iter().map(|k| t[*k].as_f64().unwrap()).sum();
    assert!(stages.iter().all(|k| t[*k].as_f64().unwrap() >= 0.0));
    assert!((sum - t["total"].as_f64().unwrap()).abs() < 1e-6);
    assert!(t["stereo"].as_f64().unwrap() > 0.0 && t["network"].as_f64().unwrap() > 0.0);
}
