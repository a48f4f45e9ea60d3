//! Live frame sources besides RTP: MJPEG over HTTP (IP cameras, ESP32-CAM, mjpg-streamer) and
//! a folder a camera process writes timestamped frames into. What they share with
//! [`crate::rtp`]: frames are timed on [`crate::clock`], and a grab hands out the first frame
//! captured after it was asked — an older one is stale, since the vehicle may have moved.

use crate::clock;
use crate::fly::{Frame, FrameSource, SourceError};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The newest frame of a live source, filled by its receiving thread.
#[derive(Debug, Default)]
pub struct LiveState {
    pub frame: Option<Frame>,
    /// When data last arrived (clock seconds).
    pub data_s: Option<f64>,
    pub frames: u64,
    pub dropped: u64,
    /// Why the receiving thread stopped, if it did.
    pub error: Option<String>,
}

/// A live source's hand-over point between its receiving thread and `grab`.
#[derive(Debug, Default)]
pub struct LiveFrames {
    pub state: Mutex<LiveState>,
    ready: Condvar,
    pub stop: AtomicBool,
}

impl LiveFrames {
    pub fn publish(&self, frame: Frame) {
        let mut s = self.state.lock().expect("live state");
        s.frame = Some(frame);
        s.frames += 1;
        drop(s);
        self.ready.notify_all();
    }

    pub fn fail(&self, why: String) {
        self.state.lock().expect("live state").error = Some(why);
        self.ready.notify_all();
    }

    /// The first frame captured from now on, and after `*last_s` (each grab a newer one),
    /// waiting up to `timeout_s`; `name` goes into the errors.
    pub fn wait_fresh(
        &self,
        last_s: &mut f64,
        timeout_s: f64,
        name: &str,
    ) -> Result<Frame, SourceError> {
        let called = clock::now_s();
        let deadline = called + timeout_s;
        let mut s = self.state.lock().expect("live state");
        loop {
            if let Some(f) = &s.frame
                && f.time_s >= called
                && f.time_s > *last_s
            {
                *last_s = f.time_s;
                return Ok(f.clone());
            }
            if let Some(e) = &s.error {
                return Err(SourceError::Lost(format!("{name}: {e}")));
            }
            let now = clock::now_s();
            if now >= deadline {
                let why = match s.data_s {
                    None => "nothing received".to_string(),
                    Some(p) => format!("last data {:.1} s ago", now - p),
                };
                return Err(SourceError::Lost(format!(
                    "{name}: no fresh frame in {timeout_s:.1} s ({why}; {} frames decoded)",
                    s.frames
                )));
            }
            let wait = Duration::from_secs_f64((deadline - now).clamp(0.001, 0.1));
            s = self.ready.wait_timeout(s, wait).expect("live state").0;
        }
    }
}

/// The boundary of a `multipart/x-mixed-replace; boundary=...` content type, without the
/// leading `--` (some servers put it into the parameter too).
pub fn multipart_boundary(content_type: &str) -> Option<String> {
    let (kind, params) = content_type.split_once(';')?;
    if !kind
        .trim()
        .eq_ignore_ascii_case("multipart/x-mixed-replace")
    {
        return None;
    }
    params.split(';').find_map(|p| {
        let (k, v) = p.split_once('=')?;
        k.trim().eq_ignore_ascii_case("boundary").then(|| {
            let v = v.trim().trim_matches('"');
            v.strip_prefix("--").unwrap_or(v).to_string()
        })
    })
}

/// The largest part (one JPEG) or header line accepted from a stream: a server that sends
/// more without a boundary is broken, and is not allowed to fill the memory.
pub const MAX_PART: usize = 16 << 20;

/// Reads the parts of a multipart/x-mixed-replace body: each part's bytes, by its
/// Content-Length when it has one, else up to the next delimiter line.
pub struct MultipartReader<R: Read> {
    r: R,
    buf: Vec<u8>,
    delimiter: Vec<u8>,
}

impl<R: Read> MultipartReader<R> {
    pub fn new(r: R, boundary: &str) -> Self {
        Self {
            r,
            buf: Vec::new(),
            delimiter: format!("--{boundary}").into_bytes(),
        }
    }

    /// Reads more; false at the end of the stream.
    fn fill(&mut self) -> std::io::Result<bool> {
        if self.buf.len() > MAX_PART {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("over {MAX_PART} bytes without a part boundary"),
            ));
        }
        let mut chunk = [0u8; 16384];
        let n = self.r.read(&mut chunk)?;
        self.buf.extend_from_slice(&chunk[..n]);
        Ok(n > 0)
    }

    fn line(&mut self) -> std::io::Result<Option<Vec<u8>>> {
        // Only the bytes not looked at yet are searched: a long line costs its length once.
        let mut from = 0;
        loop {
            if let Some(i) = self.buf[from..].iter().position(|&b| b == b'\n') {
                let i = from + i;
                let mut l: Vec<u8> = self.buf.drain(..=i).collect();
                while l.last().is_some_and(|b| *b == b'\n' || *b == b'\r') {
                    l.pop();
                }
                return Ok(Some(l));
            }
            from = self.buf.len();
            if !self.fill()? {
                return Ok(None);
            }
        }
    }

    /// The next part's body, None at the end of the stream.
    pub fn next_part(&mut self) -> std::io::Result<Option<Vec<u8>>> {
        // Skip to the delimiter line (a part read by its length ends just before it).
        loop {
            let Some(l) = self.line()? else {
                return Ok(None);
            };
            if l.starts_with(&self.delimiter) {
                if l[self.delimiter.len()..].starts_with(b"--") {
                    return Ok(None); // the closing delimiter
                }
                break;
            }
        }
        let mut length = None;
        loop {
            let Some(l) = self.line()? else {
                return Ok(None);
            };
            if l.is_empty() {
                break;
            }
            let text = String::from_utf8_lossy(&l);
            if let Some((k, v)) = text.split_once(':')
                && k.trim().eq_ignore_ascii_case("content-length")
            {
                length = v.trim().parse::<usize>().ok();
            }
        }
        if let Some(n) = length {
            if n > MAX_PART {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("a part of {n} bytes (at most {MAX_PART})"),
                ));
            }
            while self.buf.len() < n {
                if !self.fill()? {
                    return Err(std::io::ErrorKind::UnexpectedEof.into());
                }
            }
            return Ok(Some(self.buf.drain(..n).collect()));
        }
        // No length: up to the line break before the next delimiter, which stays.
        let mut marker = b"\n".to_vec();
        marker.extend_from_slice(&self.delimiter);
        let mut from = 0;
        loop {
            if let Some(i) = self.buf[from..]
                .windows(marker.len())
                .position(|w| w == marker.as_slice())
            {
                let i = from + i;
                let mut body: Vec<u8> = self.buf.drain(..i).collect();
                self.buf.remove(0); // the line break; the delimiter line stays
                if body.last() == Some(&b'\r') {
                    body.pop();
                }
                return Ok(Some(body));
            }
            from = self.buf.len().saturating_sub(marker.len());
            if !self.fill()? {
                return Ok(Some(std::mem::take(&mut self.buf)));
            }
        }
    }
}

/// `mjpeg:http://HOST[:PORT]/PATH` — a multipart/x-mixed-replace stream of JPEG pictures
/// (mjpg-streamer, ESP32-CAM, most IP cameras). MJPEG carries no capture times: a frame is
/// timed when its last byte arrived.
pub struct MjpegSource {
    url: String,
    live: Arc<LiveFrames>,
    /// A grab waits this long for a fresh frame.
    pub frame_timeout_s: f64,
    last_s: f64,
}

impl MjpegSource {
    /// Connects to `url` and starts receiving (the first errors — refused connection, not an
    /// MJPEG stream — come back from the first grab, named).
    pub fn open(url: &str) -> Result<Self, SourceError> {
        if !url.starts_with("http://") {
            return Err(SourceError::Lost(format!(
                "mjpeg:{url}: expected an http:// address"
            )));
        }
        let live = Arc::new(LiveFrames::default());
        let (l, u) = (live.clone(), url.to_string());
        std::thread::spawn(move || {
            if let Err(e) = receive_mjpeg(&u, &l) {
                l.fail(e);
            }
        });
        Ok(Self {
            url: url.to_string(),
            live,
            frame_timeout_s: 5.0,
            last_s: f64::NEG_INFINITY,
        })
    }

    /// Frames decoded and parts dropped (not a JPEG).
    pub fn stats(&self) -> (u64, u64) {
        let s = self.live.state.lock().expect("live state");
        (s.frames, s.dropped)
    }
}

fn receive_mjpeg(url: &str, live: &LiveFrames) -> Result<(), String> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_connect(Some(Duration::from_secs(5)))
        .build()
        .into();
    let resp = agent.get(url).call().map_err(|e| e.to_string())?;
    let ct = resp
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let boundary = multipart_boundary(&ct).ok_or_else(|| {
        format!("not an MJPEG stream: Content-Type {ct:?} (expected multipart/x-mixed-replace)")
    })?;
    let mut parts = MultipartReader::new(resp.into_body().into_reader(), &boundary);
    while !live.stop.load(Ordering::SeqCst) {
        let part = parts
            .next_part()
            .map_err(|e| format!("reading the stream: {e}"))?;
        let Some(bytes) = part else {
            return Err("the stream ended".into());
        };
        let now = clock::now_s();
        live.state.lock().expect("live state").data_s = Some(now);
        match image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg) {
            Ok(img) => live.publish(Frame {
                image: img.to_luma8(),
                time_s: now,
            }),
            Err(_) => live.state.lock().expect("live state").dropped += 1,
        }
    }
    Ok(())
}

impl FrameSource for MjpegSource {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let name = format!("mjpeg:{}", self.url);
        self.live
            .wait_fresh(&mut self.last_s, self.frame_timeout_s, &name)
    }

    fn describe(&self) -> String {
        format!("mjpeg:{}", self.url)
    }

    fn live(&self) -> bool {
        true
    }
}

impl Drop for MjpegSource {
    fn drop(&mut self) {
        // The thread sees it after its current part (a stalled read ends with the process).
        self.live.stop.store(true, Ordering::SeqCst);
    }
}

/// `folder:DIR` — frames a camera process writes into a folder, named by their capture time
/// in seconds since the Unix epoch (`1702481234.567.png`; any other name: the file's
/// modification time). Write each frame under a temporary name and rename it (what
/// `image`-style writers and `mv` do), so a half-written file is never read.
pub struct FolderSource {
    dir: PathBuf,
    /// A grab waits this long for a fresh frame.
    pub frame_timeout_s: f64,
    last_wall: f64,
}

impl FolderSource {
    pub fn new(dir: &Path) -> Result<Self, SourceError> {
        if !dir.is_dir() {
            return Err(SourceError::Lost(format!(
                "folder:{}: not a folder",
                dir.display()
            )));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            frame_timeout_s: 2.0,
            last_wall: f64::NEG_INFINITY,
        })
    }

    /// Image files and their capture times (Unix seconds).
    fn frames(&self) -> Vec<(f64, PathBuf)> {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return vec![];
        };
        rd.filter_map(|e| {
            let e = e.ok()?;
            let p = e.path();
            let ext = p.extension()?.to_str()?.to_ascii_lowercase();
            if !matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
                return None;
            }
            let stem = p.file_stem()?.to_str()?;
            let t = match stem.parse::<f64>() {
                Ok(t) if t.is_finite() => t,
                _ => unix_s(e.metadata().ok()?.modified().ok()?),
            };
            Some((t, p))
        })
        .collect()
    }
}

fn unix_s(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl FrameSource for FolderSource {
    /// The newest frame captured after this call, waiting up to `frame_timeout_s`.
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let called_wall = unix_s(SystemTime::now());
        let t0 = clock::now_s();
        loop {
            let newest = self
                .frames()
                .into_iter()
                .filter(|(t, _)| *t >= called_wall && *t > self.last_wall)
                .max_by(|a, b| a.0.total_cmp(&b.0));
            if let Some((t, p)) = newest {
                match deepfly_stereo::eval::load_grey(&p) {
                    Ok(image) => {
                        self.last_wall = t;
                        // Capture time on the process clock: now, less the frame's age.
                        let age = unix_s(SystemTime::now()) - t;
                        return Ok(Frame {
                            image,
                            time_s: clock::now_s() - age.max(0.0),
                        });
                    }
                    // Not an image (yet?): skip it; the next one will do.
                    Err(_) => self.last_wall = t,
                }
            }
            if clock::now_s() - t0 >= self.frame_timeout_s {
                return Err(SourceError::Lost(format!(
                    "folder:{}: no frame newer than the request in {:.1} s",
                    self.dir.display(),
                    self.frame_timeout_s
                )));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn describe(&self) -> String {
        format!("folder:{}", self.dir.display())
    }

    fn live(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundaries_from_content_types() {
        let b = |s: &str| multipart_boundary(s);
        assert_eq!(
            b("multipart/x-mixed-replace; boundary=frame").as_deref(),
            Some("frame")
        );
        assert_eq!(
            b("multipart/x-mixed-replace;boundary=\"--myboundary\"").as_deref(),
            Some("myboundary")
        );
        assert_eq!(
            b("Multipart/X-Mixed-Replace; charset=x; BOUNDARY=b1").as_deref(),
            Some("b1")
        );
        assert_eq!(b("image/jpeg"), None);
        assert_eq!(b("multipart/form-data; boundary=x"), None);
    }

    /// Parts written by hand (RFC 2046 §5.1.1 framing), with and without Content-Length; a
    /// body may contain the boundary's text when it is not at a line start.
    #[test]
    fn parts_by_length_and_by_boundary() {
        let body =
            b"preamble\r\n--b\r\nContent-Type: image/jpeg\r\nContent-Length: 5\r\n\r\nAB\r\nC\r\n\
--b\r\nContent-Type: image/jpeg\r\n\r\nxx--b yy\r\n--b\r\n\r\nlast\r\n--b--\r\n";
        let mut r = MultipartReader::new(&body[..], "b");
        assert_eq!(r.next_part().unwrap().unwrap(), b"AB\r\nC");
        assert_eq!(r.next_part().unwrap().unwrap(), b"xx--b yy");
        assert_eq!(r.next_part().unwrap().unwrap(), b"last");
        assert_eq!(r.next_part().unwrap(), None);
        // A stream cut inside a part of known length is an error, not a short frame.
        let cut = b"--b\r\nContent-Length: 10\r\n\r\nabc";
        assert!(MultipartReader::new(&cut[..], "b").next_part().is_err());
        // A part announced too big, or an endless stream without a boundary: errors, bounded.
        let huge = format!("--b\r\nContent-Length: {}\r\n\r\n", MAX_PART + 1);
        assert!(
            MultipartReader::new(huge.as_bytes(), "b")
                .next_part()
                .is_err()
        );
        let endless = std::io::repeat(b'x');
        let e = MultipartReader::new(endless, "b").next_part().unwrap_err();
        assert!(e.to_string().contains("without a part boundary"), "{e}");
    }

    #[test]
    fn folder_frames_are_fresh_and_timed_by_their_names() {
        let dir = tempfile::tempdir().unwrap();
        let now = unix_s(SystemTime::now());
        let write = |t: f64, v: u8| {
            let img = image::GrayImage::from_pixel(8, 4, image::Luma([v]));
            let tmp = dir.path().join(format!(".{t:.3}.png.tmp"));
            img.save_with_format(&tmp, image::ImageFormat::Png).unwrap();
            std::fs::rename(&tmp, dir.path().join(format!("{t:.3}.png"))).unwrap();
        };
        // Stale: captured before the grab.
        write(now - 5.0, 10);
        let mut src = FolderSource::new(dir.path()).unwrap();
        src.frame_timeout_s = 2.0;
        let d = dir.path().to_path_buf();
        let writer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            let t = unix_s(SystemTime::now());
            let img = image::GrayImage::from_pixel(8, 4, image::Luma([200]));
            let tmp = d.join(".x.png.tmp");
            img.save_with_format(&tmp, image::ImageFormat::Png).unwrap();
            std::fs::rename(&tmp, d.join(format!("{t:.3}.png"))).unwrap();
        });
        let before = clock::now_s();
        let f = src.grab().unwrap();
        writer.join().unwrap();
        assert_eq!(
            f.image.get_pixel(0, 0)[0],
            200,
            "the fresh frame, not the stale one"
        );
        // Its time is its name's, on the process clock (within the polling and rounding).
        assert!(
            f.time_s >= before + 0.25 && f.time_s <= clock::now_s(),
            "{} {before}",
            f.time_s
        );
        // Nothing newer comes: a clear error naming the folder.
        src.frame_timeout_s = 0.3;
        let e = src.grab().unwrap_err().to_string();
        assert!(
            e.contains("no frame newer") && e.contains(&dir.path().display().to_string()),
            "{e}"
        );
        assert!(FolderSource::new(&dir.path().join("nope")).is_err());
    }
}
