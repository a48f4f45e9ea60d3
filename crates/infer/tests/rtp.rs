//! dfinfer's RTP/H.264 source against GStreamer (Debian's gst-launch-1.0 with openh264enc and
//! rtph264pay): the frames arrive at the streamed size with the picture that was sent, and a
//! stream that stops is detected. Expected luma values: SMPTE 75 % colour bars (videotestsrc
//! pattern=smpte75) in BT.601 studio range, Y = 16 + 219 · 0.75 · (0.299 R + 0.587 G + 0.114 B):
//! white 180, yellow 162, cyan 131, green 112, magenta 84, red 65, blue 35.

mod common;

use deepfly_infer::fly::{FrameSource, SourceError};
use deepfly_infer::rtp::RtpSource;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn gstreamer_h264_stream_decodes_to_the_bars_and_its_end_is_detected() {
    if !common::have(
        "gst-inspect-1.0",
        &["openh264enc"],
        "GStreamer with openh264enc",
    ) {
        return;
    }
    let port = common::free_udp_port();
    let mut src = RtpSource::bind(&format!("127.0.0.1:{port}")).unwrap();
    // A small MTU, so the pictures (a few kB of bars) travel as FU-A fragments too.
    let pipeline = format!(
        "videotestsrc num-buffers=90 pattern=smpte75 is-live=true \
         ! video/x-raw,format=I420,width=640,height=368,framerate=30/1 \
         ! openh264enc gop-size=30 ! rtph264pay config-interval=-1 aggregate-mode=zero-latency mtu=300 \
         ! udpsink host=127.0.0.1 port={port}"
    );
    let mut gst = Command::new("gst-launch-1.0")
        .arg("-q")
        .args(pipeline.split_whitespace())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // GStreamer takes a moment to start.
    src.frame_timeout_s = 10.0;
    let first = src.grab().expect("a first frame");
    src.frame_timeout_s = 1.0;
    assert_eq!(first.image.dimensions(), (640, 368));
    let want = [180.0, 162.0, 131.0, 112.0, 84.0, 65.0, 35.0];
    for (i, &y) in want.iter().enumerate() {
        // The middle of bar i, in the top part of the pattern, averaged over 9x9 pixels.
        let cx = ((i as f64 + 0.5) * 640.0 / 7.0) as u32;
        let mut sum = 0.0;
        for dy in 0..9 {
            for dx in 0..9 {
                sum += first.image.get_pixel(cx - 4 + dx, 100 + dy)[0] as f64;
            }
        }
        let got = sum / 81.0;
        assert!(
            (got - y).abs() <= 6.0,
            "bar {i}: luma {got:.1}, expected {y}"
        );
    }
    // Frames keep coming, each newer than the last.
    let mut t = first.time_s;
    for _ in 0..10 {
        let f = src.grab().expect("a frame");
        assert!(f.time_s > t, "{} after {t}", f.time_s);
        t = f.time_s;
    }
    let status = gst.wait().unwrap();
    let mut err = String::new();
    use std::io::Read;
    gst.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    println!("gst-launch-1.0: {status}; {}", err.trim());
    assert!(status.success());
    // The stream has stopped: the next grab says so, within its timeout.
    let t0 = std::time::Instant::now();
    let e = src.grab().unwrap_err();
    assert!(t0.elapsed() < Duration::from_secs(3));
    assert!(matches!(e, SourceError::Lost(_)), "{e}");
    assert!(e.to_string().contains("no fresh frame"), "{e}");
    let (frames, dropped, counts) = src.stats();
    println!("{frames} frames decoded, {dropped} dropped, payloads {counts:?}");
    assert!(frames >= 60, "{frames} of 90 frames");
    assert!(counts.fu_a > 0 && counts.stap_a > 0, "{counts:?}");
    assert_eq!(counts.lost_packets, 0);
}
