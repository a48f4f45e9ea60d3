//! dfannotate's HTTP API on a copy of datasets/sample (30 maps of 640x368, 4 unlabelled):
//! boxes created, moved and deleted; slots re-ordered left to right; a fourth box, boxes off
//! the map and stale versions refused without touching the file; traversal, oversized bodies
//! and foreign origins refused; an unchanged label not rewritten; the same over a real socket;
//! and `kill -9` during a burst of saves leaves every label file whole (old or new).

use deepfly_annotate::{Annotator, MAX_BODY, Reply, Request};
use deepfly_core::dataset::{Dataset, Label};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

mod common;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A copy of datasets/sample to label.
fn sample_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let t = to.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                copy(&e.path(), &t);
            } else {
                std::fs::copy(e.path(), t).unwrap();
            }
        }
    }
    copy(&repo().join("datasets/sample"), &dir.path().join("sample"));
    dir
}

const HOST: &str = "127.0.0.1:8080";

fn get(a: &Annotator, url: &str) -> Reply {
    a.handle(&Request {
        method: "GET",
        url,
        host: Some(HOST),
        origin: None,
        body: b"",
    })
}

fn put(a: &Annotator, url: &str, body: &Value) -> Reply {
    let b = serde_json::to_vec(body).unwrap();
    a.handle(&Request {
        method: "PUT",
        url,
        host: Some(HOST),
        origin: Some("http://127.0.0.1:8080"),
        body: &b,
    })
}

fn bx(x0: f32, y0: f32, x1: f32, y1: f32) -> Value {
    json!({ "x0": x0, "y0": y0, "x1": x1, "y1": y1 })
}

#[test]
fn label_a_map_through_the_api() {
    let dir = sample_copy();
    let root = dir.path().join("sample");
    let a = Annotator::open(&root).unwrap();
    let d = get(&a, "/api/dataset").value();
    assert_eq!(
        (d["total"].as_u64(), d["unlabelled"].as_u64()),
        (Some(30), Some(4))
    );
    assert_eq!(
        (d["width"].as_u64(), d["height"].as_u64()),
        (Some(640), Some(368))
    );

    // Pages and filters.
    let ids: Vec<String> = Dataset::open(&root)
        .unwrap()
        .samples()
        .iter()
        .map(|s| s.id.clone())
        .collect();
    let page = get(&a, "/api/samples?offset=2&limit=5").value();
    assert_eq!(page["total"], 30);
    assert_eq!(page["items"].as_array().unwrap().len(), 5);
    assert_eq!(page["items"][0]["id"], ids[2].as_str());
    let un = get(&a, "/api/samples?filter=unlabelled").value();
    assert_eq!(un["total"], 4);
    assert_eq!(get(&a, "/api/samples?filter=nope").status, 400);
    assert_eq!(get(&a, "/api/samples?limit=x").status, 400);

    // Label an unlabelled map: two boxes, given right one first.
    let id = un["items"][0]["id"].as_str().unwrap().to_string();
    let url = format!("/api/samples/{id}/label");
    let cur = get(&a, &url).value();
    assert_eq!(cur["label"]["state"], "unlabelled");
    let v0 = cur["version"].as_str().unwrap().to_string();
    let right = bx(400.0, 20.0, 600.0, 200.0);
    let left = bx(10.0, 30.0, 200.0, 220.0);
    let r = put(
        &a,
        &url,
        &json!({ "version": v0, "label": { "state": "labelled", "boxes": [right, left] } }),
    );
    assert_eq!(r.status, 200, "{}", r.value());
    let saved = r.value();
    assert_eq!(saved["label"]["boxes"][0], left, "slots left to right");
    assert_eq!(saved["written"], true);
    let v1 = saved["version"].as_str().unwrap().to_string();
    assert_ne!(v1, v0);
    // On disk: exactly that label, as deepfly-core writes it.
    let path = root.join("labels").join(format!("{id}.json"));
    let bytes = std::fs::read(&path).unwrap();
    let on_disk: Label = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(serde_json::to_value(&on_disk).unwrap(), saved["label"]);
    assert_eq!(deepfly_annotate::version_of(Some(&bytes)), v1);

    // A stale tab (version v0) cannot overwrite: 409 with the stored label, file untouched.
    let r = put(
        &a,
        &url,
        &json!({ "version": v0, "label": { "state": "labelled", "boxes": [] } }),
    );
    assert_eq!(r.status, 409);
    assert_eq!(r.value()["label"], saved["label"]);
    assert_eq!(std::fs::read(&path).unwrap(), bytes);

    // A fourth box, and a box off the map: refused, file untouched.
    let four = json!({ "version": v1, "label": { "state": "labelled", "boxes": [
        bx(0.0, 0.0, 50.0, 50.0), bx(100.0, 0.0, 150.0, 50.0), bx(200.0, 0.0, 250.0, 50.0),
        bx(300.0, 0.0, 350.0, 50.0)] } });
    let r = put(&a, &url, &four);
    assert_eq!(r.status, 422);
    assert!(
        r.value()["error"].as_str().unwrap().contains("at most 3"),
        "{}",
        r.value()
    );
    let off = json!({ "version": v1, "label": { "state": "labelled", "boxes": [bx(600.0, 0.0, 700.0, 50.0)] } });
    assert_eq!(put(&a, &url, &off).status, 422);
    assert_eq!(std::fs::read(&path).unwrap(), bytes);

    // Move the left box 10 px right; then delete both ("no navigable space").
    let moved = json!({ "version": v1, "label": { "state": "labelled",
        "boxes": [bx(20.0, 30.0, 210.0, 220.0), right] } });
    let r = put(&a, &url, &moved);
    assert_eq!(r.status, 200);
    let v2 = r.value()["version"].as_str().unwrap().to_string();
    let r = put(
        &a,
        &url,
        &json!({ "version": v2, "label": { "state": "labelled", "boxes": [] } }),
    );
    assert_eq!(r.status, 200);
    let v3 = r.value()["version"].as_str().unwrap().to_string();
    let stored: Label = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert!(stored.boxes.is_empty() && stored.state.has_answer());

    // The same label again: not rewritten (same bytes, same modification time).
    let before = std::fs::metadata(&path).unwrap().modified().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(20));
    let r = put(
        &a,
        &url,
        &json!({ "version": v3, "label": { "state": "labelled", "boxes": [] } }),
    );
    assert_eq!(
        (r.status, r.value()["written"].as_bool()),
        (200, Some(false))
    );
    assert_eq!(
        std::fs::metadata(&path).unwrap().modified().unwrap(),
        before
    );

    // Malformed saves.
    assert_eq!(put(&a, &url, &json!({ "label": {} })).status, 400);
    assert_eq!(
        put(
            &a,
            &url,
            &json!({ "version": v3, "label": { "state": "maybe" } })
        )
        .status,
        400
    );
}

#[test]
fn traversal_big_bodies_and_other_origins_are_refused() {
    let dir = sample_copy();
    let root = dir.path().join("sample");
    let a = Annotator::open(&root).unwrap();
    for url in [
        "/api/samples/../label",
        "/api/samples/..%2F..%2Fmanifest.json/label",
        "/api/samples/%2e%2e/map.png",
        "/api/samples/.hidden/label",
        "/api/samples/nosuchmap/map.png",
        "/../../etc/passwd",
        "/api/samples/000001/map.png/../../x",
    ] {
        let r = get(&a, url);
        assert_eq!(r.status, 404, "{url}: {}", r.value());
    }
    let big = vec![b' '; MAX_BODY + 1];
    let r = a.handle(&Request {
        method: "PUT",
        url: "/api/samples/000001/label",
        host: Some(HOST),
        origin: None,
        body: &big,
    });
    assert_eq!(r.status, 413);
    let r = a.handle(&Request {
        method: "PUT",
        url: "/api/samples/000001/label",
        host: Some(HOST),
        origin: Some("http://evil.example"),
        body: b"{}",
    });
    assert_eq!(r.status, 403);
    assert!(
        r.value()["error"]
            .as_str()
            .unwrap()
            .contains("evil.example")
    );
    assert_eq!(get(&a, "/api/samples/000001").status, 404);
    let del = a.handle(&Request {
        method: "DELETE",
        url: "/api/samples/000001/label",
        host: Some(HOST),
        origin: None,
        body: b"",
    });
    assert_eq!(del.status, 405);
}

#[test]
fn a_dataset_with_errors_is_refused_and_named() {
    let dir = sample_copy();
    let root = dir.path().join("sample");
    let bad = root.join("labels/000001.json");
    std::fs::write(&bad, b"{ not json").unwrap();
    let e = Annotator::open(&root).err().unwrap().to_string();
    assert!(e.contains("000001.json") && e.contains("error"), "{e}");
}

#[test]
fn over_a_real_socket() {
    let dir = sample_copy();
    let root = dir.path().join("sample");
    let a = std::sync::Arc::new(Annotator::open(&root).unwrap());
    // Port 0: the system picks a free port, so tests side by side never share one.
    let server = deepfly_annotate::Server::bind("127.0.0.1:0").unwrap();
    let addr = server.local_addr();
    std::thread::spawn(move || server.run(a, 2));
    let base = format!("http://{addr}");
    let page = ureq::get(&format!("{base}/")).call().unwrap();
    let html = page.into_body().read_to_string().unwrap();
    assert!(html.contains("dfannotate") && html.contains("/api/samples"));
    let mut png = ureq::get(&format!("{base}/api/samples/000002/map.png"))
        .call()
        .unwrap();
    assert_eq!(png.headers().get("content-type").unwrap(), "image/png");
    assert!(png.headers().get("etag").is_some());
    let bytes = png.body_mut().read_to_vec().unwrap();
    assert_eq!(bytes, std::fs::read(root.join("maps/000002.png")).unwrap());
    let cur: Value = ureq::get(&format!("{base}/api/samples/000002/label"))
        .call()
        .unwrap()
        .body_mut()
        .read_json()
        .unwrap();
    let body = json!({ "version": cur["version"], "label": { "state": "verified",
        "boxes": cur["label"]["boxes"] } });
    let r: Value = ureq::put(&format!("{base}/api/samples/000002/label"))
        .header("Origin", &base)
        .send_json(&body)
        .unwrap()
        .body_mut()
        .read_json()
        .unwrap();
    assert_eq!(r["label"]["state"], "verified");
    // A body over the limit, by Content-Length, over the wire.
    let big = vec![b'x'; MAX_BODY + 10];
    let e = ureq::put(&format!("{base}/api/samples/000002/label"))
        .send(&big[..])
        .unwrap_err();
    assert!(e.to_string().contains("413"), "{e}");
}

/// `kill -9` in the middle of a burst of saves: every label file is whole JSON holding one of
/// the labels the client sent (or the original), never a torn file.
#[test]
fn kill_9_during_a_burst_of_saves_leaves_every_label_whole() {
    let dir = sample_copy();
    let root = dir.path().join("sample");
    let served = common::serve(&root);
    let base = served.base.clone();
    let ids = ["000000", "000001", "000002", "000003"];
    let originals: Vec<Vec<u8>> = ids
        .iter()
        .map(|id| std::fs::read(root.join(format!("labels/{id}.json"))).unwrap_or_default())
        .collect();
    let labels = [
        json!({ "state": "labelled", "boxes": [bx(10.0, 10.0, 300.0, 200.0)] }),
        json!({ "state": "labelled", "boxes": [bx(5.0, 5.0, 100.0, 100.0), bx(200.0, 5.0, 630.0, 360.0)] }),
    ];
    let saves = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (b2, ls, n) = (base.clone(), labels.clone(), saves.clone());
    // The client saves until the server dies and says why it stopped.
    let client = std::thread::spawn(move || -> String {
        for i in 0.. {
            let id = ids[i % ids.len()];
            let url = format!("{b2}/api/samples/{id}/label");
            let cur: Value = match ureq::get(&url).call() {
                Ok(mut r) => match r.body_mut().read_json() {
                    Ok(v) => v,
                    Err(e) => return format!("reading {url}: {e}"),
                },
                Err(e) => return format!("GET {url}: {e}"),
            };
            let body = json!({ "version": cur["version"], "label": ls[i % 2] });
            if let Err(e) = ureq::put(&url).send_json(&body) {
                return format!("PUT {url}: {e}");
            }
            n.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        }
        unreachable!()
    });
    // Kill mid-burst: after at least 20 saves, whatever the machine's speed.
    let t0 = std::time::Instant::now();
    while saves.load(std::sync::atomic::Ordering::SeqCst) < 20 {
        assert!(
            !client.is_finished(),
            "the client stopped before the kill: {}",
            client.join().unwrap()
        );
        assert!(t0.elapsed().as_secs() < 30, "fewer than 20 saves in 30 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let mut served = served;
    served.child.kill().unwrap(); // SIGKILL
    served.child.wait().unwrap();
    let why = client.join().unwrap();
    let saves = saves.load(std::sync::atomic::Ordering::SeqCst);
    println!("{saves} saves, then {why}");
    let allowed: Vec<Label> = labels
        .iter()
        .map(|l| serde_json::from_value(l.clone()).unwrap())
        .collect();
    for (id, orig) in ids.iter().zip(&originals) {
        let path = root.join(format!("labels/{id}.json"));
        let bytes = std::fs::read(&path).unwrap();
        let l: Label = serde_json::from_slice(&bytes)
            .unwrap_or_else(|e| panic!("{}: torn after kill -9: {e}", path.display()));
        assert!(
            allowed.contains(&l) || &bytes == orig,
            "{}: {l:?} is neither old nor new",
            path.display()
        );
    }
    // No temporary files left where the dataset would read them as labels.
    for e in std::fs::read_dir(root.join("labels")).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().to_string();
        assert!(name.ends_with(".json") || name.starts_with('.'), "{name}");
    }
    // And the dataset still opens.
    Dataset::open(&root).unwrap();
}

/// Suggestions: the automatic labeller's boxes are exactly deepfly-sim's `auto_label` on the
/// map (computed here independently); a model's come through the lean runtime; none without
/// `--suggest`; a model that does not load is an error naming it.
#[test]
fn suggested_boxes() {
    let dir = sample_copy();
    let root = dir.path().join("sample");
    let plain = Annotator::open(&root).unwrap();
    assert_eq!(get(&plain, "/api/samples/000003/suggest").status, 404);
    let auto = Annotator::open(&root)
        .unwrap()
        .with_suggestions(&deepfly_annotate::Suggest::Auto)
        .unwrap();
    let ds = Dataset::open(&root).unwrap();
    for id in ["000003", "000007", "000012"] {
        let r = get(&auto, &format!("/api/samples/{id}/suggest"));
        assert_eq!(r.status, 200, "{}", r.value());
        let map = ds.load_map(id).unwrap();
        let want = deepfly_sim::auto_label(&map, &deepfly_sim::LabelConfig::default());
        assert_eq!(
            r.value()["boxes"],
            serde_json::to_value(&want).unwrap(),
            "{id}"
        );
    }
    let model = Annotator::open(&root)
        .unwrap()
        .with_suggestions(&deepfly_annotate::Suggest::Model(
            repo().join("models/demo.safetensors"),
        ))
        .unwrap();
    let r = get(&model, "/api/samples/000003/suggest").value();
    assert!(r["boxes"].as_array().unwrap().len() <= 3, "{r}");
    assert!(r["source"].as_str().unwrap().contains("demo.safetensors"));
    let e = Annotator::open(&root)
        .unwrap()
        .with_suggestions(&deepfly_annotate::Suggest::Model("nope.safetensors".into()))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nope.safetensors"), "{e}");
}
