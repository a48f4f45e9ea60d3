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
    let Some(path) = deepfly_core::shared::locate("camera/bebop1_640x368.yaml") else {
        return;
    };
    // Values copied by hand from the file's camera_matrix line.
    let k = Intrinsics::load_camera_info(&path).unwrap();
    assert_eq!(k, Intrinsics::BEBOP1);
    assert_eq!(
        (k.fx, k.cx, k.fy, k.cy),
        (396.17782, 322.453185, 399.798333, 174.243174)
    );
}
