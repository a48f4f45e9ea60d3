//! COCO / YOLO / VOC: expected file contents worked out by hand, exact round trips, and imports
//! that never lose or needlessly rewrite a label.

use deepfly_core::boxes::{FrameSize, NavBox};
use deepfly_core::convert::{self, ConvertError, LabelFormat};
use deepfly_core::dataset::{Dataset, DatasetWriter, Label, LabelState, Provenance};
use image::GrayImage;
use proptest::prelude::*;
use std::fs;
use std::path::Path;

const F: FrameSize = FrameSize::PAPER;
const FORMATS: [LabelFormat; 3] = [LabelFormat::Coco, LabelFormat::Yolo, LabelFormat::Voc];

fn dataset(root: &Path, labels: &[Label]) -> Dataset {
    let mut w = DatasetWriter::create(root, "t", F, false, Provenance::source("test")).unwrap();
    let map = GrayImage::new(F.width, F.height);
    for (i, l) in labels.iter().enumerate() {
        w.add(&format!("m{i}"), "train", &map, None, l).unwrap();
    }
    w.finish().unwrap()
}

fn one_box() -> Label {
    Label::labelled(vec![NavBox::new(10.0, 20.0, 110.0, 120.5, F).unwrap()])
}

#[test]
fn coco_by_hand() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(&dir.path().join("ds"), &[one_box(), Label::default()]);
    let out = dir.path().join("coco");
    let s = convert::export(&ds, LabelFormat::Coco, &out).unwrap();
    assert_eq!((s.maps, s.boxes, s.skipped_unlabelled), (1, 1, 1));
    let v: serde_json::Value =
        serde_json::from_slice(&fs::read(out.join("annotations.json")).unwrap()).unwrap();
    // bbox = [x0, y0, x1 - x0, y1 - y0] = [10, 20, 100, 100.5]; area = 100 * 100.5.
    assert_eq!(
        v["annotations"][0]["bbox"],
        serde_json::json!([10.0, 20.0, 100.0, 100.5])
    );
    assert_eq!(v["annotations"][0]["area"], serde_json::json!(10050.0));
    assert_eq!(v["images"][0]["file_name"], "m0.png");
    assert_eq!(v["images"][0]["width"], 640);
    assert_eq!(
        v["images"].as_array().unwrap().len(),
        1,
        "unlabelled maps are left out"
    );
    assert_eq!(v["categories"][0]["name"], "navigable");
}

#[test]
fn yolo_by_hand() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(
        &dir.path().join("ds"),
        &[one_box(), Label::labelled(vec![])],
    );
    let out = dir.path().join("yolo");
    convert::export(&ds, LabelFormat::Yolo, &out).unwrap();
    let line = fs::read_to_string(out.join("labels/m0.txt")).unwrap();
    let f: Vec<f64> = line
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    // cx = (10 + 110) / 2 / 640 = 0.09375; cy = (20 + 120.5) / 2 / 368 = 70.25 / 368;
    // w = 100 / 640 = 0.15625; h = 100.5 / 368.
    assert_eq!(f[0], 0.0);
    assert_eq!(f[1], 0.09375);
    assert!((f[2] - 70.25 / 368.0).abs() < 1e-15);
    assert_eq!(f[3], 0.15625);
    assert!((f[4] - 100.5 / 368.0).abs() < 1e-15);
    // "No navigable space" is an empty file; classes.txt names the class.
    assert_eq!(fs::read_to_string(out.join("labels/m1.txt")).unwrap(), "");
    assert_eq!(
        fs::read_to_string(out.join("classes.txt")).unwrap(),
        "navigable\n"
    );
}

#[test]
fn voc_by_hand() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(&dir.path().join("ds"), &[one_box()]);
    let out = dir.path().join("voc");
    convert::export(&ds, LabelFormat::Voc, &out).unwrap();
    let xml = fs::read_to_string(out.join("m0.xml")).unwrap();
    // VOC devkit: 1-based inclusive indices. Columns 10..=109 (x0 = 10, x1 = 110) are
    // xmin = 11, xmax = 110; y0 = 20 -> ymin = 21; y1 = 120.5 -> ymax = 120.5.
    for want in [
        "<xmin>11</xmin>",
        "<ymin>21</ymin>",
        "<xmax>110</xmax>",
        "<ymax>120.5</ymax>",
        "<filename>m0.png</filename>",
        "<width>640</width>",
        "<name>navigable</name>",
    ] {
        assert!(xml.contains(want), "{want} missing in\n{xml}");
    }
    // A LabelImg-style file with extra elements reads back to the same box.
    let labelimg = "<annotation><folder>maps</folder><filename>m0.png</filename><path>/x/m0.png</path><source><database>Unknown</database></source>\
        <size><width>640</width><height>368</height><depth>1</depth></size><segmented>0</segmented>\
        <object><name>navigable</name><pose>Unspecified</pose><truncated>0</truncated><difficult>0</difficult>\
        <bndbox><xmin>11</xmin><ymin>21</ymin><xmax>110</xmax><ymax>120.5</ymax></bndbox></object></annotation>";
    let other = dir.path().join("labelimg");
    fs::create_dir_all(&other).unwrap();
    fs::write(other.join("m0.xml"), labelimg).unwrap();
    let got = convert::read(LabelFormat::Voc, &other, F).unwrap();
    assert_eq!(got[0].boxes, one_box().boxes);
}

/// Random label sets with fractional coordinates, 0–3 boxes each.
fn label_sets() -> impl Strategy<Value = Vec<Label>> {
    let b = (0.0f32..630.0, 0.0f32..360.0, 0.01f32..640.0, 0.01f32..368.0)
        .prop_filter_map("fits", |(x0, y0, w, h)| {
            NavBox::new(x0, y0, x0 + w, y0 + h, F).ok()
        });
    let label = (proptest::collection::vec(b, 0..=3), 0u8..3).prop_map(|(boxes, s)| {
        let mut l = Label::labelled(boxes);
        l.state = [
            LabelState::Labelled,
            LabelState::Verified,
            LabelState::Unlabelled,
        ][s as usize];
        if l.state == LabelState::Unlabelled {
            l.boxes.clear();
        }
        l
    });
    proptest::collection::vec(label, 1..6)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn export_then_read_is_exact(labels in label_sets()) {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(&dir.path().join("ds"), &labels);
        for format in FORMATS {
            let out = dir.path().join(format.to_string());
            convert::export(&ds, format, &out).unwrap();
            let input = if format == LabelFormat::Coco { out.join("annotations.json") } else { out.clone() };
            let got = convert::read(format, &input, F).unwrap();
            let want: Vec<_> = ds.samples().iter().filter(|s| s.label.state.has_answer()).collect();
            prop_assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(want) {
                prop_assert_eq!(&g.id, &w.id);
                // The same f32 values, bit for bit.
                prop_assert_eq!(&g.boxes, &w.label.boxes, "{}", format);
                if format == LabelFormat::Coco {
                    prop_assert_eq!(g.state, w.label.state);
                }
            }
        }
    }
}

#[test]
fn round_trip_import_touches_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let mut verified = one_box();
    verified.state = LabelState::Verified;
    verified.note = "checked twice".into();
    let mut ds = dataset(
        &root,
        &[verified.clone(), Label::labelled(vec![]), Label::default()],
    );
    let mtime = |p: &Path| fs::metadata(p).unwrap().modified().unwrap();
    let before = mtime(&root.join("labels/m0.json"));
    std::thread::sleep(std::time::Duration::from_millis(20));
    for format in FORMATS {
        let out = dir.path().join(format.to_string());
        convert::export(&ds, format, &out).unwrap();
        let input = if format == LabelFormat::Coco {
            out.join("annotations.json")
        } else {
            out
        };
        let s = convert::import(&mut ds, format, &input).unwrap();
        assert_eq!((s.written, s.unchanged), (0, 2), "{format}");
    }
    assert_eq!(mtime(&root.join("labels/m0.json")), before);
    // Verified state, note, and the unlabelled map all survive.
    let again = Dataset::open(&root).unwrap();
    assert_eq!(again.sample("m0").unwrap().label, verified);
    assert_eq!(
        again.sample("m2").unwrap().label.state,
        LabelState::Unlabelled
    );
}

#[test]
fn changed_labels_are_written_and_bad_files_refused_whole() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let mut ds = dataset(&root, &[one_box(), Label::default()]);
    let yolo = dir.path().join("yolo");
    fs::create_dir_all(&yolo).unwrap();
    // m1 gets a box (centre 320,184, 64x36.8 -> x 288..352, y 165.6..202.4); m0 gets none.
    fs::write(yolo.join("m1.txt"), "0 0.5 0.5 0.1 0.1\n").unwrap();
    fs::write(yolo.join("m0.txt"), "").unwrap();
    let s = convert::import(&mut ds, LabelFormat::Yolo, &yolo).unwrap();
    assert_eq!((s.written, s.unchanged), (2, 0));
    let l1 = &ds.sample("m1").unwrap().label;
    assert_eq!(l1.state, LabelState::Labelled);
    assert_eq!(
        l1.boxes,
        vec![NavBox {
            x0: 288.0,
            y0: 165.6,
            x1: 352.0,
            y1: 202.4
        }]
    );
    assert!(ds.sample("m0").unwrap().label.boxes.is_empty());

    // Three problems in two files and an unknown map: all reported, nothing written.
    fs::write(
        yolo.join("m0.txt"),
        "0 0.5 0.5 0.1\n1 0.5 0.5 0.1 0.1\n0 0.99 0.5 0.1 0.1\n",
    )
    .unwrap();
    let before = fs::read(root.join("labels/m0.json")).unwrap();
    let err = convert::import(&mut ds, LabelFormat::Yolo, &yolo).unwrap_err();
    let ConvertError::Invalid { problems, .. } = &err else {
        panic!("{err}")
    };
    let msgs: Vec<String> = problems.iter().map(|p| p.message.clone()).collect();
    assert_eq!(msgs.len(), 3, "{msgs:?}");
    assert!(msgs[0].starts_with("line 1: expected `class cx cy w h`, got 4 fields"));
    assert!(msgs[1].starts_with("line 2: class 1 is not `navigable`"));
    assert!(
        msgs[2].starts_with("line 3: box (") && msgs[2].contains("outside the 640x368 frame"),
        "{}",
        msgs[2]
    );
    assert_eq!(fs::read(root.join("labels/m0.json")).unwrap(), before);

    fs::write(yolo.join("m0.txt"), "").unwrap();
    fs::write(yolo.join("zz.txt"), "").unwrap();
    let err = convert::import(&mut ds, LabelFormat::Yolo, &yolo)
        .unwrap_err()
        .to_string();
    assert!(err.contains("map `zz` is not in the dataset"), "{err}");

    // VOC whose <filename> names another image: refused (the wrong-file bug).
    let voc = dir.path().join("voc");
    fs::create_dir_all(&voc).unwrap();
    fs::write(voc.join("m0.xml"), "<annotation><filename>m1.png</filename><size><width>640</width><height>368</height></size></annotation>").unwrap();
    let err = convert::import(&mut ds, LabelFormat::Voc, &voc)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("<filename> is `m1.png` but the file is for `m0`"),
        "{err}"
    );
}
