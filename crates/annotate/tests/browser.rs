//! dfannotate end to end in a real browser: Debian's chromium, headless, driven by
//! playwright-core (`tests/browser/label.js`) labels two maps of a copy of datasets/sample with
//! the mouse and the keyboard, reloads and reads back what the page shows; this test checks
//! that against the label files and against a screenshot of the first map. Expected values by
//! hand from the script's drags: right box (400, 40)–(600, 200), left box (20, 50)–(220, 250)
//! nudged 10 px right, so slot 0 (red) = (30, 50)–(230, 250), slot 1 (green) = the right box.

use deepfly_core::dataset::{Label, LabelState};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn here() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn tools() -> bool {
    let chromium =
        Path::new(&std::env::var("CHROMIUM").unwrap_or("/usr/bin/chromium".into())).exists();
    let playwright = here()
        .join("tests/browser/node_modules/playwright-core")
        .exists();
    let node = Command::new("node")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !(chromium && playwright && node) {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have chromium, node and playwright-core (make test installs them)"
        );
        eprintln!(
            "skipping: needs /usr/bin/chromium ({chromium}), node ({node}) and playwright-core \
             in tests/browser ({playwright}); make test installs them"
        );
    }
    chromium && playwright && node
}

#[test]
fn label_two_maps_in_chromium() {
    if !tools() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("sample");
    let copy = Command::new("cp")
        .args(["-r"])
        .arg(here().join("../../datasets/sample"))
        .arg(&root)
        .status()
        .unwrap();
    assert!(copy.success());
    let served = common::serve(&root);
    let shot = dir.path().join("first.png");
    let out = Command::new("node")
        .arg(here().join("tests/browser/label.js"))
        .arg(format!("{}/", served.base))
        .arg(&shot)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the browser script failed: {stderr}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{v}");
    let (first, second) = (v["first"].as_str().unwrap(), v["second"].as_str().unwrap());
    assert!(
        v["refused"].as_str().unwrap().contains("at most 3"),
        "{}",
        v["refused"]
    );

    // What the page showed after the reload is what the files hold.
    let read = |id: &str| -> Label {
        serde_json::from_slice(&std::fs::read(root.join(format!("labels/{id}.json"))).unwrap())
            .unwrap()
    };
    let shown = |id: &str| -> Label { serde_json::from_value(v["kept"][id].clone()).unwrap() };
    let l1 = read(first);
    assert_eq!(l1, shown(first));
    assert_eq!(l1.state, LabelState::Verified);
    let b: Vec<[f32; 4]> = l1.boxes.iter().map(|b| [b.x0, b.y0, b.x1, b.y1]).collect();
    assert_eq!(b, [[30.0, 50.0, 230.0, 250.0], [400.0, 40.0, 600.0, 200.0]]);
    let l2 = read(second);
    assert_eq!(l2, shown(second));
    assert_eq!((l2.state, l2.boxes.len()), (LabelState::Labelled, 0));

    // The screenshot: the map at zoom 1 with slot 0 red on the left box's top edge and slot 1
    // green on the right box's (the page's colours #ff3b30 and #34c759).
    let img = image::open(&shot).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (640, 368));
    let near = |x: u32, y: u32, c: [u8; 3]| {
        let p = img.get_pixel(x, y).0;
        p.iter()
            .zip(c)
            .all(|(a, b)| (*a as i32 - b as i32).abs() < 40)
    };
    assert!(
        near(130, 50, [0xff, 0x3b, 0x30]),
        "{:?}",
        img.get_pixel(130, 50)
    );
    assert!(
        near(500, 40, [0x34, 0xc7, 0x59]),
        "{:?}",
        img.get_pixel(500, 40)
    );
}
