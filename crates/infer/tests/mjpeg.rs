//! dfinfer's MJPEG source against an HTTP server from Python's standard library streaming
//! JPEG pictures that GStreamer's jpegenc made (`tests/peers/mjpeg_server.py`): every frame
//! received is, pixel for pixel, one of the pictures sent (decoded the same way from the
//! files), with and without Content-Length in the parts, and the end of the stream is
//! reported.

mod common;

use deepfly_infer::feeds::MjpegSource;
use deepfly_infer::fly::FrameSource;
use std::path::{Path, PathBuf};
use std::process::Command;

fn jpegs(dir: &Path) -> Option<Vec<PathBuf>> {
    if !common::have("gst-inspect-1.0", &["jpegenc"], "GStreamer's jpegenc") {
        return None;
    }
    let pipeline = format!(
        "videotestsrc num-buffers=4 pattern=ball ! video/x-raw,width=640,height=368 \
         ! jpegenc ! multifilesink location={}/f%02d.jpg",
        dir.display()
    );
    let s = Command::new("gst-launch-1.0")
        .arg("-q")
        .args(pipeline.split_whitespace())
        .status()
        .unwrap();
    assert!(s.success());
    Some((0..4).map(|i| dir.join(format!("f{i:02}.jpg"))).collect())
}

fn stream(files: &[PathBuf], no_length: bool) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/mjpeg_server.py");
    let mut cmd = Command::new("python3");
    cmd.arg(script)
        .args(["--port", "0", "--fps", "20", "--duration", "2"]);
    if no_length {
        cmd.arg("--no-length");
    }
    let mut server = cmd
        .args(files)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let sent: Vec<image::GrayImage> = files
        .iter()
        .map(|f| image::open(f).unwrap().to_luma8())
        .collect();
    // The server prints its port once it listens (however long Python takes to start).
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(server.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let port: u16 = line
        .trim()
        .parse()
        .unwrap_or_else(|_| panic!("the MJPEG peer printed no port: {line:?}"));
    let mut src = MjpegSource::open(&format!("http://127.0.0.1:{port}/stream.mjpg")).unwrap();
    let mut t = f64::NEG_INFINITY;
    for _ in 0..8 {
        let f = src.grab().expect("a frame");
        assert_eq!(f.image.dimensions(), (640, 368));
        assert!(sent.contains(&f.image), "a frame that was not sent");
        assert!(f.time_s > t);
        t = f.time_s;
    }
    src.frame_timeout_s = 3.0;
    let e = loop {
        match src.grab() {
            Ok(_) => continue,
            Err(e) => break e,
        }
    };
    assert!(e.to_string().contains("the stream ended"), "{e}");
    let (frames, dropped) = src.stats();
    println!("{frames} frames, {dropped} dropped");
    assert_eq!(dropped, 0);
    assert!(server.wait().unwrap().success());
}

#[test]
fn mjpeg_over_http_with_and_without_content_length() {
    let dir = tempfile::tempdir().unwrap();
    let Some(files) = jpegs(dir.path()) else {
        return;
    };
    stream(&files, false);
    stream(&files, true);
}
