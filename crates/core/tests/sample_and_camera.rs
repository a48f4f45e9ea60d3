//! The checked-in sample against the contract, and the default intrinsics against the Bebop 1
//! calibration file in ../shared/camera.

use deepfly_core::dataset::Dataset;
use deepfly_core::disparity::{NormaliseConfig, normalise};
use deepfly_core::waypoint::Intrinsics;
use std::path::Path;

fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// Every 8-bit map of the sample is the normalisation of its 16-bit raw disparity: the raw
/// file quantises disparity to 1/256 px, which may move a grey level by one.
#[test]
fn sample_maps_are_normalised_raw_disparity() {
    let ds = Dataset::open(repo().join("datasets/sample")).unwrap();
    assert!(ds.manifest.raw_disparity);
    for s in ds.samples() {
        let raw = ds.load_raw(&s.id).unwrap();
        let map = ds.load_map(&s.id).unwrap();
        let again = normalise(&raw, &NormaliseConfig::default());
        let worst = map
            .as_raw()
            .iter()
            .zip(again.as_raw())
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .unwrap();
        assert!(
            worst <= 1,
            "{}: map and normalised raw differ by {worst}",
            s.id
        );
    }
}

/// `Intrinsics::BEBOP1` is the camera_matrix of ../shared/camera/bebop1_640x368.yaml.
#[test]
fn default_intrinsics_match_the_calibration_file() {
    let path = repo().join("../shared/camera/bebop1_640x368.yaml");
    let Ok(text) = std::fs::read_to_string(&path) else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI must have {}",
            path.display()
        );
        eprintln!(
            "skipped: {} not found (a clone outside the workplace)",
            path.display()
        );
        return;
    };
    // camera_matrix: {rows, cols, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    let after = text.split("camera_matrix:").nth(1).unwrap();
    let data = after.split("data:").nth(1).unwrap();
    let list = data.split('[').nth(1).unwrap().split(']').next().unwrap();
    let k: Vec<f64> = list.split(',').map(|v| v.trim().parse().unwrap()).collect();
    let b = Intrinsics::BEBOP1;
    assert_eq!((k[0], k[2], k[4], k[5]), (b.fx, b.cx, b.fy, b.cy));
    assert!(text.contains("image_width: 640") && text.contains("image_height: 368"));
}
