//! `dfinfer fly` as a user runs it: a simulated flight leaves a consistent log, trajectory
//! and summary; its recording replays to the same decisions; bad settings are named.

use std::path::Path;
use std::process::{Command, Output};

fn dfinfer(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dfinfer"))
        .args(args)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("../.."))
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn lines(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_simulated_flight_and_its_replay() {
    let dir = tempfile::tempdir().unwrap();
    let (out, rec, out2) = (
        dir.path().join("out"),
        dir.path().join("rec"),
        dir.path().join("out2"),
    );
    let o = dfinfer(&[
        "fly",
        "--source",
        "sim:open,forest:5",
        "--planner",
        "labeller",
        "--legs",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let all: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(all.len(), 2);
    for (s, name) in all.iter().zip(["open-normal-5", "forest-normal-5"]) {
        let flight = out.join(name);
        let cycles = lines(&flight.join("cycles.jsonl"));
        let n = |k: &str| s[k].as_u64().unwrap() as usize;
        // One JSON line per cycle; the outcomes add up to the summary's counts.
        assert_eq!(cycles.len(), n("cycles"), "{name}");
        let count = |o: &str| cycles.iter().filter(|c| c["outcome"] == o).count();
        assert_eq!(count("leg"), n("legs"));
        assert_eq!(count("translation_failed"), n("translation_failures"));
        assert_eq!(
            n("successes") + n("failures_1") + n("failures_2"),
            n("decisions")
        );
        assert!(n("legs") <= 3);
        // A flight that ends with 3 legs flew at least 3 × 5 m, plus the slides.
        if n("legs") == 3 && !s["collided"].as_bool().unwrap() {
            assert!(s["distance_m"].as_f64().unwrap() >= 15.0, "{s}");
        }
        // Every leg's verdict: a success is a clear leg.
        for c in &cycles {
            if c["outcome"] == "leg" {
                assert_eq!(c["verdict"]["success"], c["verdict"]["leg_clear"], "{c}");
            }
            if c["decision"].is_object() {
                let file = flight.join(format!("overlay-{:04}.png", c["cycle"].as_u64().unwrap()));
                assert_eq!(image::image_dimensions(&file).unwrap(), (640, 368));
            }
        }
        assert_eq!(
            image::image_dimensions(flight.join("trajectory.png")).unwrap(),
            (900, 900)
        );
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("Outdoors, normal light"), "{md}");

    // The recording replays: the same frames through the same pipeline give the same
    // decisions, and the commands go to stdout as JSON lines.
    let o = dfinfer(&[
        "fly",
        "--source",
        &format!("replay:{}", rec.join("open-normal-5").display()),
        "--planner",
        "labeller",
        "--legs",
        "3",
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let first = lines(&out.join("open-normal-5/cycles.jsonl"));
    let again = lines(&out2.join("replay-labeller/cycles.jsonl"));
    let decided: Vec<_> = first.iter().filter(|c| c["decision"].is_object()).collect();
    assert!(!decided.is_empty());
    for c in &decided {
        let r = again
            .iter()
            .find(|r| r["cycle"] == c["cycle"])
            .unwrap_or_else(|| panic!("cycle {} not replayed", c["cycle"]));
        assert_eq!(r["decision"], c["decision"], "cycle {}", c["cycle"]);
    }
    let commands: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let slides = commands.iter().filter(|c| c["command"] == "slide").count();
    assert!(slides >= decided.len(), "{commands:?}");
    assert!(
        commands
            .iter()
            .all(|c| c["command"] != "slide" || c["right_m"] == -0.25)
    );
    assert_eq!(commands.last().unwrap()["command"], "land");

    // Recording into the same folder again would overwrite it: refused, the frames kept.
    let before = std::fs::read(rec.join("open-normal-5/cycle-0001/a.png")).unwrap();
    let o = dfinfer(&[
        "fly",
        "--source",
        "sim:open:5",
        "--planner",
        "labeller",
        "--legs",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("already holds a recording"),
        "{}",
        text(&o)
    );
    assert_eq!(
        std::fs::read(rec.join("open-normal-5/cycle-0001/a.png")).unwrap(),
        before
    );
}

#[test]
fn bad_settings_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    let o = dfinfer(&[
        "fly",
        "--source",
        "sim:nowhere",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("unknown environment 'nowhere'"),
        "{}",
        text(&o)
    );
    let o = dfinfer(&["fly", "--source", "files:a.png,b.png", "--link", "sim"]);
    assert!(
        text(&o).contains("--link sim needs --source sim:ENV"),
        "{}",
        text(&o)
    );
    let cfg = dir.path().join("fly.toml");
    std::fs::write(&cfg, "[fly]\nlegs = 2\nleg_lenght = 5.0\n").unwrap();
    let o = dfinfer(&[
        "fly",
        "--source",
        "sim:open",
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("leg_lenght"), "{}", text(&o));
    // A value the matcher refuses: named, before any flight.
    std::fs::write(&cfg, "[stereo]\nfine_paths = 6\n").unwrap();
    let o = dfinfer(&[
        "fly",
        "--source",
        "sim:open",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("[stereo]") && text(&o).contains("fine_paths must be 8 or 4"),
        "{}",
        text(&o)
    );
    assert!(!out.exists(), "a flight began");
    let o = dfinfer(&[
        "fly",
        "--source",
        "sim:open",
        "--model",
        "nowhere.safetensors",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("nowhere.json"), "{}", text(&o));
}

/// `dfinfer depth-eval` (paper Table 2) on simulated manoeuvres. Bounds from the geometry:
/// depth error is `Z² · δd / (fx · B)`; with fx 396 px and B 0.25 m, one pixel of disparity
/// error is 0.25 m at 5 m and 1.0 m at 10 m. Sub-pixel matching must keep the median error
/// under those, and the error must grow with depth.
#[test]
fn depth_eval_reproduces_table_2_layout() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("depth.json");
    let o = dfinfer(&[
        "depth-eval",
        "--source",
        "sim:forest,road,open,hall:3",
        "--count",
        "8",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let bins = r["bins"].as_array().unwrap();
    assert_eq!(bins.len(), 3);
    let med = |i: usize| bins[i]["median_error_m"].as_f64().unwrap();
    assert!(
        bins.iter().all(|b| b["pixels"].as_u64().unwrap() > 1000),
        "{r}"
    );
    assert!(med(1) < 0.25, "2-5 m median {}", med(1));
    assert!(med(2) < 1.0, "5-10 m median {}", med(2));
    assert!(med(2) > med(1), "error grows with depth: {r}");
    let md = std::fs::read_to_string(dir.path().join("depth.md")).unwrap();
    assert!(
        md.contains("| depth range | < 2 m | 2 - 5 m | 5 - 10 m |"),
        "{md}"
    );
}
