//! The loader on a deliberately broken dataset: every problem is reported, with its file and
//! reason, in one pass. The expected list is written out by hand from the breakages below.

use deepfly_core::boxes::{FrameSize, NavBox};
use deepfly_core::dataset::{
    CheckLevel, Dataset, DatasetError, DatasetWriter, Label, LabelState, ProblemKind, Provenance,
    Severity,
};
use image::GrayImage;
use std::fs;
use std::path::Path;

const SIZE: FrameSize = FrameSize::new(64, 40);

fn build(root: &Path) -> Dataset {
    let mut w =
        DatasetWriter::create(root, "broken", SIZE, false, Provenance::source("test")).unwrap();
    let map = GrayImage::from_pixel(64, 40, image::Luma([10]));
    for i in 0..9 {
        let label = Label::labelled(vec![NavBox::new(4.0, 4.0, 20.0, 30.0, SIZE).unwrap()]);
        w.add(
            &format!("s{i}"),
            if i < 7 { "train" } else { "val" },
            &map,
            None,
            &label,
        )
        .unwrap();
    }
    w.finish().unwrap()
}

#[test]
fn every_problem_is_listed_with_file_and_reason() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let ds = build(root);
    assert_eq!(ds.samples().len(), 9);
    // s0: map missing.
    fs::remove_file(root.join("maps/s0.png")).unwrap();
    // s1: map of the wrong size.
    GrayImage::new(32, 40)
        .save(root.join("maps/s1.png"))
        .unwrap();
    // s2: box outside the frame (x1 = 70 > 64).
    fs::write(
        root.join("labels/s2.json"),
        r#"{"state":"labelled","boxes":[{"x0":10,"y0":0,"x1":70,"y1":10}]}"#,
    )
    .unwrap();
    // s3: four boxes.
    let b = r#"{"x0":1,"y0":1,"x1":5,"y1":5}"#;
    fs::write(
        root.join("labels/s3.json"),
        format!(r#"{{"state":"labelled","boxes":[{b},{b},{b},{b}]}}"#),
    )
    .unwrap();
    // s4: unsorted boxes (right one first).
    fs::write(
        root.join("labels/s4.json"),
        r#"{"state":"verified","boxes":[{"x0":40,"y0":0,"x1":60,"y1":10},{"x0":0,"y0":0,"x1":20,"y1":10}]}"#,
    )
    .unwrap();
    // s5: unknown field.
    fs::write(
        root.join("labels/s5.json"),
        "{\n  \"state\": \"labelled\",\n  \"colour\": \"red\"\n}\n",
    )
    .unwrap();
    // s6: a truncated PNG (header intact, data cut).
    let png = fs::read(root.join("maps/s6.png")).unwrap();
    fs::write(root.join("maps/s6.png"), &png[..png.len() / 2]).unwrap();
    // s7: an RGB map instead of greyscale.
    image::RgbImage::new(64, 40)
        .save(root.join("maps/s7.png"))
        .unwrap();
    // A map nobody lists, and a temp file left by a killed write.
    GrayImage::new(64, 40)
        .save(root.join("maps/stray.png"))
        .unwrap();
    fs::write(root.join("labels/.s8.json.tmp.123.0"), "{").unwrap();

    let (_, report) = Dataset::check(root, CheckLevel::Full);
    let got: Vec<(String, Severity, String)> = report
        .problems
        .iter()
        .map(|p| {
            (
                p.path.strip_prefix(root).unwrap().display().to_string(),
                p.severity(),
                p.kind.to_string(),
            )
        })
        .collect();
    let e = Severity::Error;
    let want: Vec<(&str, Severity, &str)> = vec![
        (
            "labels/.s8.json.tmp.123.0",
            Severity::Warning,
            "leftover temporary file of an interrupted write",
        ),
        (
            "labels/s2.json",
            e,
            "box 0: box (10, 0, 70, 10) is outside the 64x40 frame",
        ),
        ("labels/s3.json", e, "4 boxes, at most 3 are allowed"),
        (
            "labels/s3.json",
            e,
            "boxes are not sorted left to right: box 1 is not right of box 0",
        ),
        (
            "labels/s4.json",
            e,
            "boxes are not sorted left to right: box 1 is not right of box 0",
        ),
        ("maps/s0.png", e, "missing map for sample `s0`"),
        ("maps/s1.png", e, "image is 32x40, the manifest says 64x40"),
        ("maps/s7.png", e, "image is Rgb8, expected 8-bit greyscale"),
        (
            "maps/stray.png",
            Severity::Warning,
            "not listed in manifest.json",
        ),
    ];
    // s5 (unknown field) and s6 (truncated) carry library messages; check their start.
    let fixed: Vec<_> = got
        .iter()
        .filter(|(p, ..)| p != "labels/s5.json" && p != "maps/s6.png")
        .map(|(p, s, m)| (p.as_str(), *s, m.as_str()))
        .collect();
    assert_eq!(fixed, want);
    let s5: Vec<_> = got.iter().filter(|(p, ..)| p == "labels/s5.json").collect();
    assert_eq!(s5.len(), 1);
    assert!(
        s5[0].2.starts_with("malformed JSON at line 3, column ")
            && s5[0].2.contains("unknown field `colour`"),
        "{}",
        s5[0].2
    );
    let s6: Vec<_> = got.iter().filter(|(p, ..)| p == "maps/s6.png").collect();
    assert_eq!(s6.len(), 1);
    assert!(s6[0].2.starts_with("corrupt image: "), "{}", s6[0].2);
    assert_eq!(report.errors(), 9);
    assert_eq!(report.warnings(), 2);

    // The header-only check cannot see the truncation, but sees everything else.
    let (_, quick) = Dataset::check(root, CheckLevel::Headers);
    assert_eq!(quick.errors(), 8);
    // Labels only: no image is read, so the wrong size (s1) and the RGB map (s7) go unseen
    // too; the label errors and the missing map remain: 8 - 2 = 6.
    let (_, labels) = Dataset::check(root, CheckLevel::Labels);
    assert_eq!(labels.errors(), 6);

    // open() refuses, listing all errors in its message.
    let err = Dataset::open(root).unwrap_err();
    let DatasetError::Invalid { problems, .. } = &err else {
        panic!("{err}")
    };
    assert_eq!(problems.len(), 10);
    let text = err.to_string();
    assert!(text.contains("the dataset has 8 error(s)"), "{text}");
    assert!(text.contains("maps/s0.png: missing map"), "{text}");
}

#[test]
fn manifest_problems() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    build(root);
    let m = fs::read_to_string(root.join("manifest.json")).unwrap();
    // A duplicate id across splits, a traversal id, a newer version.
    let m = m
        .replace("\"s8\"", "\"s1\"")
        .replace("\"s7\"", "\"../etc\"")
        .replace("\"version\": 1", "\"version\": 2");
    fs::write(root.join("manifest.json"), m).unwrap();
    let (_, r) = Dataset::check(root, CheckLevel::Headers);
    let msgs: Vec<String> = r
        .problems
        .iter()
        .filter(|p| p.path.ends_with("manifest.json"))
        .map(|p| p.kind.to_string())
        .collect();
    assert!(
        msgs.contains(
            &"format version 2 is not supported (this deepfly reads version 1)".to_string()
        ),
        "{msgs:?}"
    );
    assert!(
        msgs.contains(
            &"sample id `s1` is listed in split `train` and again in split `val`".to_string()
        ),
        "{msgs:?}"
    );
    assert!(
        msgs.iter()
            .any(|m| m.starts_with("sample id `../etc` must be")),
        "{msgs:?}"
    );
    // The unlisted label and map of s7 / s8 are reported as warnings.
    assert!(
        r.problems
            .iter()
            .any(|p| p.path.ends_with("maps/s8.png") && p.kind == ProblemKind::Unlisted)
    );

    // A manifest that is not JSON at all: one problem, no dataset.
    fs::write(root.join("manifest.json"), "{ not json").unwrap();
    let (ds, r) = Dataset::check(root, CheckLevel::Headers);
    assert!(ds.is_none());
    assert_eq!(r.problems.len(), 1);
    assert!(
        r.problems[0]
            .kind
            .to_string()
            .starts_with("malformed JSON at line 1")
    );
}

#[test]
fn missing_label_is_unlabelled_and_unchanged_labels_are_not_rewritten() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    build(root);
    fs::remove_file(root.join("labels/s3.json")).unwrap();
    let mut ds = Dataset::open(root).unwrap();
    assert_eq!(ds.sample("s3").unwrap().label.state, LabelState::Unlabelled);
    let same = ds.sample("s2").unwrap().label.clone();
    let before = fs::metadata(root.join("labels/s2.json"))
        .unwrap()
        .modified()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(20));
    assert!(!ds.save_label("s2", &same).unwrap());
    assert_eq!(
        fs::metadata(root.join("labels/s2.json"))
            .unwrap()
            .modified()
            .unwrap(),
        before
    );
    // Saving an invalid label is refused and leaves the file alone.
    let bad = Label {
        state: LabelState::Labelled,
        boxes: vec![NavBox {
            x0: 0.0,
            y0: 0.0,
            x1: 99.0,
            y1: 5.0,
        }],
        ..Label::default()
    };
    assert!(matches!(
        ds.save_label("s2", &bad),
        Err(DatasetError::InvalidLabel { .. })
    ));
    assert_eq!(ds.sample("s2").unwrap().label, same);
    // "No navigable space" is a labelled map with zero boxes, distinct from unlabelled.
    assert!(ds.save_label("s3", &Label::labelled(vec![])).unwrap());
    let reopened = Dataset::open(root).unwrap();
    let l = &reopened.sample("s3").unwrap().label;
    assert_eq!((l.state, l.boxes.len()), (LabelState::Labelled, 0));
    assert!(matches!(
        ds.save_label("nope", &same),
        Err(DatasetError::UnknownSample(_))
    ));
}

#[test]
fn sample_metadata_round_trips_and_bad_metadata_is_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let mut w =
        DatasetWriter::create(root, "meta", SIZE, false, Provenance::source("test")).unwrap();
    let map = GrayImage::from_pixel(64, 40, image::Luma([10]));
    // Files written first (as parallel writers do), listed afterwards in the order wanted.
    for i in [2, 0, 1] {
        w.write_sample(&format!("s{i}"), &map, None, &Label::default())
            .unwrap();
        w.write_meta(
            &format!("s{i}"),
            &serde_json::json!({"env": "forest", "index": i}),
        )
        .unwrap();
    }
    for i in 0..3 {
        w.register(&format!("s{i}"), "train").unwrap();
    }
    // Listing twice, listing a sample without files, and non-object metadata are refused.
    assert!(w.register("s1", "train").is_err());
    assert!(matches!(
        w.register("s9", "train"),
        Err(DatasetError::BadSample(_, ProblemKind::MissingMap(_)))
    ));
    assert!(w.write_meta("s0", &serde_json::json!([1, 2])).is_err());
    let ds = w.finish().unwrap();
    let ids: Vec<&str> = ds.samples().iter().map(|s| s.id.as_str()).collect();
    assert_eq!(ids, ["s0", "s1", "s2"]);
    assert_eq!(
        ds.load_meta("s2").unwrap(),
        Some(serde_json::json!({"env": "forest", "index": 2}))
    );
    // A broken metadata file and one for an unlisted sample: warnings, the dataset loads.
    fs::write(root.join("meta/s1.json"), b"{\"env\": ").unwrap();
    fs::write(root.join("meta/zz.json"), b"{}").unwrap();
    let (ds, report) = Dataset::check(root, CheckLevel::Full);
    assert!(ds.is_some());
    let found: Vec<(String, ProblemKind)> = report
        .problems
        .iter()
        .map(|p| {
            (
                p.path.strip_prefix(root).unwrap().display().to_string(),
                p.kind.clone(),
            )
        })
        .collect();
    assert_eq!(found.len(), 2, "{found:?}");
    assert_eq!(found[0].0, "meta/s1.json");
    assert!(matches!(found[0].1, ProblemKind::BadMeta(_)));
    assert_eq!(
        found[1],
        ("meta/zz.json".to_string(), ProblemKind::Unlisted)
    );
    assert!(
        report
            .problems
            .iter()
            .all(|p| p.severity() == Severity::Warning)
    );
}
