//! Live H.264 over RTP/UDP, as the Bebop streams it (RFC 3550 packets, RFC 6184 payloads:
//! single NAL units, STAP-A aggregates and FU-A fragments), decoded with OpenH264; the luma
//! plane is the grey frame.
//!
//! Capture times: the RTP timestamp (90 kHz) mapped onto this process's monotonic clock
//! ([`crate::clock`]) by the smallest arrival − timestamp offset seen so far, so a frame's time
//! is when its least-delayed packet would have arrived — jitter does not move it. A frame that
//! lost a packet is dropped, and so is everything up to the next IDR picture (a P picture
//! built on a broken one is broken too).

use crate::clock;
use crate::feeds::LiveFrames;
use crate::fly::{Frame, FrameSource, SourceError};
use image::GrayImage;
use openh264::decoder::Decoder;
use openh264::formats::YUVSource;
use std::net::UdpSocket;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Why an RTP packet was not usable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RtpError {
    #[error("RTP packet of {0} bytes is shorter than its header")]
    Short(usize),
    #[error("RTP version {0}, expected 2")]
    Version(u8),
    #[error("RTP padding of {padding} bytes in a packet of {len}")]
    Padding { padding: usize, len: usize },
}

/// The fixed RTP header fields dfinfer uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtpHeader {
    pub marker: bool,
    pub payload_type: u8,
    pub sequence: u16,
    pub timestamp: u32,
    pub ssrc: u32,
}

/// Splits an RTP packet into its header and payload (CSRCs, extension and padding removed).
pub fn parse_rtp(p: &[u8]) -> Result<(RtpHeader, &[u8]), RtpError> {
    if p.len() < 12 {
        return Err(RtpError::Short(p.len()));
    }
    let version = p[0] >> 6;
    if version != 2 {
        return Err(RtpError::Version(version));
    }
    let csrcs = (p[0] & 0x0F) as usize;
    let mut start = 12 + 4 * csrcs;
    if p[0] & 0x10 != 0 {
        // Header extension: 16-bit profile, 16-bit length in 32-bit words.
        if p.len() < start + 4 {
            return Err(RtpError::Short(p.len()));
        }
        let words = u16::from_be_bytes([p[start + 2], p[start + 3]]) as usize;
        start += 4 + 4 * words;
    }
    let mut end = p.len();
    if p[0] & 0x20 != 0 {
        let padding = *p.last().expect("length checked") as usize;
        if padding == 0 || padding > end.saturating_sub(start) {
            return Err(RtpError::Padding {
                padding,
                len: p.len(),
            });
        }
        end -= padding;
    }
    if start > end {
        return Err(RtpError::Short(p.len()));
    }
    let h = RtpHeader {
        marker: p[1] & 0x80 != 0,
        payload_type: p[1] & 0x7F,
        sequence: u16::from_be_bytes([p[2], p[3]]),
        timestamp: u32::from_be_bytes([p[4], p[5], p[6], p[7]]),
        ssrc: u32::from_be_bytes([p[8], p[9], p[10], p[11]]),
    };
    Ok((h, &p[start..end]))
}

/// One picture's NAL units in Annex B form (each after a 00 00 00 01 start code).
#[derive(Debug, Clone, PartialEq)]
pub struct AccessUnit {
    pub annex_b: Vec<u8>,
    pub rtp_timestamp: u32,
    /// Contains an IDR slice (NAL type 5).
    pub idr: bool,
    /// No packet of it was lost and every fragment was whole.
    pub complete: bool,
    /// Arrival of its first packet, on [`crate::clock`].
    pub arrival_s: f64,
}

/// How many payloads of each RFC 6184 kind were seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PayloadCounts {
    pub single: u64,
    pub stap_a: u64,
    pub fu_a: u64,
    pub unsupported: u64,
    pub lost_packets: u64,
}

/// Reassembles access units from RTP packets of one H.264 stream.
#[derive(Debug, Default)]
pub struct Depacketizer {
    au: Vec<u8>,
    au_ts: Option<u32>,
    au_idr: bool,
    au_broken: bool,
    au_arrival: f64,
    fu: Option<Vec<u8>>,
    last_seq: Option<u16>,
    pub counts: PayloadCounts,
}

const START: [u8; 4] = [0, 0, 0, 1];

impl Depacketizer {
    fn add_nal(&mut self, nal: &[u8]) {
        if nal.is_empty() {
            self.au_broken = true;
            return;
        }
        self.au_idr |= nal[0] & 0x1F == 5;
        self.au.extend_from_slice(&START);
        self.au.extend_from_slice(nal);
    }

    fn take(&mut self) -> Option<AccessUnit> {
        let ts = self.au_ts.take()?;
        let au = AccessUnit {
            annex_b: std::mem::take(&mut self.au),
            rtp_timestamp: ts,
            idr: self.au_idr,
            complete: !self.au_broken && self.fu.is_none(),
            arrival_s: self.au_arrival,
        };
        self.au_idr = false;
        self.au_broken = false;
        self.fu = None;
        (!au.annex_b.is_empty() || !au.complete).then_some(au)
    }

    /// Feeds one packet; returns the access units it completes (the previous one when the
    /// timestamp changes without a marker, and this one at its marker bit).
    pub fn push(&mut self, h: &RtpHeader, payload: &[u8], arrival_s: f64) -> Vec<AccessUnit> {
        let mut out = Vec::new();
        if self.au_ts.is_some_and(|t| t != h.timestamp) {
            out.extend(self.take());
        }
        if let Some(last) = self.last_seq {
            let gap = h.sequence.wrapping_sub(last);
            if gap != 1 {
                self.counts.lost_packets += gap.wrapping_sub(1) as u64;
                self.au_broken = true;
                self.fu = None;
            }
        }
        self.last_seq = Some(h.sequence);
        if self.au_ts.is_none() {
            self.au_ts = Some(h.timestamp);
            self.au_arrival = arrival_s;
        }
        match payload.first().map(|b| b & 0x1F) {
            Some(1..=23) => {
                self.counts.single += 1;
                self.add_nal(payload);
            }
            Some(24) => {
                // STAP-A: [header] then (16-bit size, NAL)*.
                self.counts.stap_a += 1;
                let mut rest = &payload[1..];
                while rest.len() >= 2 {
                    let n = u16::from_be_bytes([rest[0], rest[1]]) as usize;
                    if rest.len() < 2 + n {
                        self.au_broken = true;
                        break;
                    }
                    self.add_nal(&rest[2..2 + n]);
                    rest = &rest[2 + n..];
                }
                if !rest.is_empty() {
                    self.au_broken = true;
                }
            }
            Some(28) if payload.len() >= 2 => {
                // FU-A: indicator (F, NRI, 28), header (S, E, R, type), fragment.
                self.counts.fu_a += 1;
                let (ind, fh) = (payload[0], payload[1]);
                let (start, end) = (fh & 0x80 != 0, fh & 0x40 != 0);
                if start {
                    let mut nal = vec![(ind & 0xE0) | (fh & 0x1F)];
                    nal.extend_from_slice(&payload[2..]);
                    self.fu = Some(nal);
                } else if let Some(f) = self.fu.as_mut() {
                    f.extend_from_slice(&payload[2..]);
                } else {
                    // A middle or end without its start: the start was lost.
                    self.au_broken = true;
                }
                if end && let Some(f) = self.fu.take() {
                    self.add_nal(&f);
                }
            }
            _ => {
                self.counts.unsupported += 1;
                self.au_broken = true;
            }
        }
        if h.marker {
            out.extend(self.take());
        }
        out
    }
}

/// Maps 32-bit RTP timestamps (90 kHz, wrapping) onto [`crate::clock`] seconds.
#[derive(Debug, Default)]
struct ClockMap {
    last: Option<u32>,
    extended: i64,
    offset: Option<f64>,
}

impl ClockMap {
    fn capture_s(&mut self, ts: u32, arrival_s: f64) -> f64 {
        match self.last {
            None => self.extended = ts as i64,
            Some(l) => self.extended += ts.wrapping_sub(l) as i32 as i64,
        }
        self.last = Some(ts);
        let media_s = self.extended as f64 / 90_000.0;
        let off = arrival_s - media_s;
        let o = *self.offset.get_or_insert(off);
        self.offset = Some(o.min(off));
        media_s + o.min(off)
    }
}

/// `rtp:HOST:PORT` — listens for an RTP/H.264 stream on that UDP address.
pub struct RtpSource {
    address: String,
    live: Arc<LiveFrames>,
    counts: Arc<Mutex<PayloadCounts>>,
    thread: Option<JoinHandle<()>>,
    /// A grab waits this long for a fresh frame before the stream counts as stopped.
    pub frame_timeout_s: f64,
    /// The time of the last frame handed out (each grab hands out a newer one).
    last_s: f64,
}

impl RtpSource {
    /// Binds `address` (for example `0.0.0.0:55004`, the Bebop's stream port) and starts
    /// receiving and decoding.
    pub fn bind(address: &str) -> Result<Self, SourceError> {
        let sock = UdpSocket::bind(address)
            .map_err(|e| SourceError::Lost(format!("rtp:{address}: cannot listen: {e}")))?;
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .map_err(|e| SourceError::Lost(format!("rtp:{address}: {e}")))?;
        let decoder = Decoder::new()
            .map_err(|e| SourceError::Lost(format!("rtp:{address}: H.264 decoder: {e}")))?;
        let live = Arc::new(LiveFrames::default());
        let counts = Arc::new(Mutex::new(PayloadCounts::default()));
        let (l, c) = (live.clone(), counts.clone());
        let thread = std::thread::spawn(move || receive(sock, decoder, &l, &c));
        Ok(Self {
            address: address.to_string(),
            live,
            counts,
            thread: Some(thread),
            frame_timeout_s: 2.0,
            last_s: f64::NEG_INFINITY,
        })
    }

    /// Frames decoded and access units dropped (lost packets, or waiting for an IDR), and the
    /// payload kinds seen.
    pub fn stats(&self) -> (u64, u64, PayloadCounts) {
        let l = self.live.state.lock().expect("live state");
        (l.frames, l.dropped, *self.counts.lock().expect("counts"))
    }
}

fn receive(
    sock: UdpSocket,
    mut decoder: Decoder,
    live: &LiveFrames,
    counts: &Mutex<PayloadCounts>,
) {
    let mut buf = vec![0u8; 65536];
    let mut depack = Depacketizer::default();
    let mut clock_map = ClockMap::default();
    let mut need_idr = true;
    let dropped = || live.state.lock().expect("live state").dropped += 1;
    while !live.stop.load(Ordering::SeqCst) {
        let n = match sock.recv(&mut buf) {
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => return live.fail(e.to_string()),
        };
        let now = clock::now_s();
        let Ok((h, payload)) = parse_rtp(&buf[..n]) else {
            continue;
        };
        live.state.lock().expect("live state").data_s = Some(now);
        let aus = depack.push(&h, payload, now);
        *counts.lock().expect("counts") = depack.counts;
        for au in aus {
            if !au.complete {
                need_idr = true;
            }
            if need_idr && !(au.complete && au.idr) {
                dropped();
                continue;
            }
            let image = match decoder.decode(&au.annex_b) {
                Ok(Some(yuv)) => {
                    let (w, hgt) = yuv.dimensions();
                    let stride = yuv.strides().0;
                    let y = yuv.y();
                    let mut img = GrayImage::new(w as u32, hgt as u32);
                    for (row, out) in img.chunks_exact_mut(w).enumerate() {
                        out.copy_from_slice(&y[row * stride..row * stride + w]);
                    }
                    img
                }
                Ok(None) => {
                    dropped();
                    continue;
                }
                Err(_) => {
                    need_idr = true;
                    dropped();
                    continue;
                }
            };
            need_idr = false;
            let time_s = clock_map.capture_s(au.rtp_timestamp, au.arrival_s);
            live.publish(Frame { image, time_s });
        }
    }
}

impl FrameSource for RtpSource {
    /// The first frame captured after this call (older ones are stale: the vehicle may have
    /// moved since), waiting up to `frame_timeout_s`.
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let name = format!("rtp:{}", self.address);
        self.live
            .wait_fresh(&mut self.last_s, self.frame_timeout_s, &name)
    }

    fn describe(&self) -> String {
        format!("rtp:{}", self.address)
    }

    fn live(&self) -> bool {
        true
    }
}

impl Drop for RtpSource {
    fn drop(&mut self) {
        self.live.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An RTP packet by hand (RFC 3550 §5.1): V=2, no padding/extension/CSRC.
    fn packet(seq: u16, ts: u32, marker: bool, payload: &[u8]) -> Vec<u8> {
        let mut p = vec![0x80, (marker as u8) << 7 | 96];
        p.extend_from_slice(&seq.to_be_bytes());
        p.extend_from_slice(&ts.to_be_bytes());
        p.extend_from_slice(&0x1234_5678u32.to_be_bytes());
        p.extend_from_slice(payload);
        p
    }

    #[test]
    fn header_fields_csrcs_extension_and_padding() {
        let mut p = vec![0b1011_0001, 0x80 | 96]; // V=2, P=1, X=1, CC=1; M=1, PT=96
        p.extend_from_slice(&7u16.to_be_bytes());
        p.extend_from_slice(&90_000u32.to_be_bytes());
        p.extend_from_slice(&1u32.to_be_bytes());
        p.extend_from_slice(&2u32.to_be_bytes()); // CSRC
        p.extend_from_slice(&[0xBE, 0xDE, 0, 1, 9, 9, 9, 9]); // extension, 1 word
        p.extend_from_slice(&[0x65, 1, 2]); // payload
        p.extend_from_slice(&[0, 0, 3]); // 3 bytes of padding
        let (h, pl) = parse_rtp(&p).unwrap();
        assert_eq!(
            h,
            RtpHeader {
                marker: true,
                payload_type: 96,
                sequence: 7,
                timestamp: 90_000,
                ssrc: 1
            }
        );
        assert_eq!(pl, &[0x65, 1, 2]);
        assert_eq!(parse_rtp(&p[..5]), Err(RtpError::Short(5)));
        let mut v1 = p.clone();
        v1[0] = 0x40;
        assert_eq!(parse_rtp(&v1), Err(RtpError::Version(1)));
    }

    #[test]
    fn single_stap_a_and_fu_a_reassemble_to_annex_b() {
        // RFC 6184: SPS (type 7) and PPS (8) in one STAP-A; an IDR slice (5, NRI 3) in three
        // FU-A fragments; expected bytes by hand.
        let sps = [0x67, 0x42, 0x00, 0x1F];
        let pps = [0x68, 0xCE, 0x3C];
        let mut stap = vec![0x78]; // F=0, NRI=3, type 24
        for n in [&sps[..], &pps[..]] {
            stap.extend_from_slice(&(n.len() as u16).to_be_bytes());
            stap.extend_from_slice(n);
        }
        let idr = [0x65, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE];
        let fu = |s: bool, e: bool, part: &[u8]| {
            let mut v = vec![0x7C, (s as u8) << 7 | (e as u8) << 6 | 5];
            v.extend_from_slice(part);
            v
        };
        let mut d = Depacketizer::default();
        let ts = 3000;
        assert!(
            d.push(
                &parse_rtp(&packet(1, ts, false, &stap)).unwrap().0,
                &stap,
                0.0
            )
            .is_empty()
        );
        let parts = [
            fu(true, false, &idr[1..3]),
            fu(false, false, &idr[3..5]),
            fu(false, true, &idr[5..]),
        ];
        let mut out = Vec::new();
        for (i, p) in parts.iter().enumerate() {
            let pk = packet(2 + i as u16, ts, i == 2, p);
            let (h, pl) = parse_rtp(&pk).unwrap();
            out.extend(d.push(&h, pl, 0.01));
        }
        assert_eq!(out.len(), 1);
        let au = &out[0];
        let mut want = vec![0, 0, 0, 1];
        want.extend_from_slice(&sps);
        want.extend_from_slice(&[0, 0, 0, 1]);
        want.extend_from_slice(&pps);
        want.extend_from_slice(&[0, 0, 0, 1]);
        want.extend_from_slice(&idr);
        assert_eq!(au.annex_b, want);
        assert!(au.idr && au.complete);
        assert_eq!((d.counts.stap_a, d.counts.fu_a, d.counts.single), (1, 3, 0));
        // A single NAL (a P slice, type 1) at the next timestamp, marker set.
        let p = [0x41, 0x9A, 0x01];
        let out = d.push(
            &parse_rtp(&packet(5, ts + 3000, true, &p)).unwrap().0,
            &p,
            0.04,
        );
        assert_eq!(out[0].annex_b, [&[0u8, 0, 0, 1][..], &p[..]].concat());
        assert!(!out[0].idr && out[0].complete);
    }

    #[test]
    fn a_lost_fragment_breaks_its_picture() {
        let mut d = Depacketizer::default();
        let first = [0x7C, 0x85, 1, 2]; // FU-A start of an IDR
        let last = [0x7C, 0x45, 5, 6]; // FU-A end; the middle (seq 2) never came
        d.push(
            &parse_rtp(&packet(1, 10, false, &first)).unwrap().0,
            &first,
            0.0,
        );
        let out = d.push(
            &parse_rtp(&packet(3, 10, true, &last)).unwrap().0,
            &last,
            0.0,
        );
        assert_eq!(out.len(), 1);
        assert!(!out[0].complete);
        assert_eq!(d.counts.lost_packets, 1);
    }

    #[test]
    fn capture_times_follow_the_rtp_clock_not_the_jitter() {
        let mut m = ClockMap::default();
        // 30 fps: 3000 ticks a frame; arrivals jitter by up to 20 ms after 10.0 s.
        let a = m.capture_s(1000, 10.010);
        let b = m.capture_s(4000, 10.0333 + 0.020);
        let c = m.capture_s(7000, 10.0667);
        // The offset settles on the least-delayed frame (c: 10.0667 − 7000/90000).
        assert!((c - 10.0667).abs() < 1e-9, "{c}");
        assert!((a - 10.010).abs() < 1e-9, "{a}");
        assert!(
            (b - (4000.0 / 90_000.0 + 10.010 - 1000.0 / 90_000.0)).abs() < 1e-9,
            "{b}"
        );
        // Wrapping timestamps keep counting up.
        let mut w = ClockMap::default();
        let x = w.capture_s(u32::MAX - 1499, 5.0);
        let y = w.capture_s(1500, 5.0334);
        assert!((y - x - 3000.0 / 90_000.0).abs() < 1e-9, "{x} {y}");
    }
}
