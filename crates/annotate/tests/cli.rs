//! dfannotate's command line: export to COCO, YOLO and VOC and import back through deepfly-core's
//! converters (every labelled map's label comes back equal: the converters are exact), and
//! clear errors for a missing dataset or an unknown format.

use deepfly_core::dataset::Dataset;
use std::path::Path;
use std::process::Command;

fn dfannotate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dfannotate"))
        .args(args)
        .output()
        .unwrap()
}

fn copy_sample(to: &Path) {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/sample");
    assert!(
        Command::new("cp")
            .arg("-r")
            .arg(src)
            .arg(to)
            .status()
            .unwrap()
            .success()
    );
}

#[test]
fn export_and_import_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    copy_sample(&a);
    copy_sample(&b);
    // b forgets its labels.
    std::fs::remove_dir_all(b.join("labels")).unwrap();
    for format in ["coco", "yolo", "voc"] {
        let out = dir.path().join(format!("out-{format}"));
        let o = dfannotate(&[
            "export",
            a.to_str().unwrap(),
            "--format",
            format,
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(text.contains("exported 26 maps"), "{text}");
        let input = if format == "coco" {
            out.join("annotations.json")
        } else {
            out.clone()
        };
        let o = dfannotate(&[
            "import",
            b.to_str().unwrap(),
            "--format",
            format,
            "-i",
            input.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let (da, db) = (Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap());
        for s in da.samples().iter().filter(|s| s.label.state.has_answer()) {
            let t = db.sample(&s.id).unwrap();
            assert_eq!(t.label.boxes, s.label.boxes, "{format} {}", s.id);
        }
    }
}

#[test]
fn bad_invocations_are_named() {
    let o = dfannotate(&["serve", "/nonexistent/ds", "--port", "1"]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("/nonexistent/ds") && e.contains("manifest.json"),
        "{e}"
    );
    let o = dfannotate(&["export", "x", "--format", "pdf", "-o", "y"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("pdf"));
}
