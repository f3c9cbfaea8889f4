//! The frame stream: raw frames with their capture time and ground truth, from one process to
//! another on the same machine (a Unix socket), the way a hardware-in-the-loop rig feeds a tower.
//! `endo-edge hil-sim --socket PATH` writes it; `source.kind = "stream"` reads it.
//!
//! All numbers little-endian. The stream starts with a header:
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `ENDOFS01` |
//! | 4, 4 | width, height (pixels, 1 to 4096) |
//! | 8 | nominal frame rate (f64, fps; 0 = unknown) |
//! | 4 | flags: bit 0 = frames carry ground truth; bit 1 = the lens distortion follows the name |
//! | 2 + n | source name, UTF-8, n ≤ 255 |
//! | 8 × 5 | with flag bit 1 only: lens distortion k1, k2, p1, p2, k3 (f64, OpenCV's model; the |
//! |  | lens of every frame, whose intrinsics carry it) |
//!
//! then frames, each a [`FRAME_HEADER_LEN`]-byte header followed by the RGB8 pixels (row-major),
//! and with ground truth the depth (f32 millimetres, 0 = none) and the tool mask (u8):
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic `FRM1` |
//! | 8 | the producer's frame number |
//! | 8 | capture time, `CLOCK_MONOTONIC` nanoseconds (the machine's clock, shared by its processes) |
//! | 8 | source time, seconds since the first frame (f64) |
//! | 4, 4 | width, height (equal to the stream header's) |
//! | 8 × 4 | intrinsics fx, fy, cx, cy (f64, pixels) |
//! | 8 × 7 | `world_from_camera`: translation x, y, z (mm), rotation quaternion x, y, z, w (f64) |
//!
//! A stream that ends between frames has ended; one that ends inside a frame is truncated.

use crate::frame::{Frame, Intrinsics};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::io::{self, Read, Write};

/// First bytes of a stream.
pub const MAGIC: &[u8; 8] = b"ENDOFS01";
/// First bytes of each frame.
pub const FRAME_MAGIC: &[u8; 4] = b"FRM1";
/// Bytes in a frame's header.
pub const FRAME_HEADER_LEN: usize = 4 + 8 + 8 + 8 + 4 + 4 + 8 * 4 + 8 * 7;
/// Largest width or height a stream may announce.
pub const MAX_SIDE: u32 = 4096;

/// Errors reading a frame stream (the caller names the input).
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// Reading failed.
    #[error("{0}")]
    Io(#[from] io::Error),
    /// The bytes are not a frame stream, or a field is out of range.
    #[error("not a valid frame stream: {0}")]
    Invalid(String),
    /// The stream ended inside a frame.
    #[error("the stream ended inside a frame")]
    Truncated,
}

/// What a stream announces before its frames.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamHeader {
    /// Who produces it (for example `hil-sim:slow-survey`).
    pub source: String,
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// Nominal frame rate (0 = unknown).
    pub fps: f64,
    /// Frames carry ground truth (pose, intrinsics, depth, tool mask).
    pub ground_truth: bool,
    /// The lens distortion of every frame (`[k1, k2, p1, p2, k3]`; all zero for a pinhole,
    /// and then not written).
    pub distortion: [f64; 5],
}

impl StreamHeader {
    /// Bytes of one frame after its header.
    pub fn payload_len(&self) -> usize {
        let px = self.width as usize * self.height as usize;
        px * 3 + if self.ground_truth { px * 5 } else { 0 }
    }

    /// Writes the header.
    pub fn write_to(&self, w: &mut impl Write) -> io::Result<()> {
        let name = self.source.as_bytes();
        let name = &name[..name.len().min(255)];
        let lens = self.distortion.iter().any(|&d| d != 0.0);
        let mut b = Vec::with_capacity(30 + name.len() + 40);
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&self.width.to_le_bytes());
        b.extend_from_slice(&self.height.to_le_bytes());
        b.extend_from_slice(&self.fps.to_le_bytes());
        b.extend_from_slice(&(u32::from(self.ground_truth) | u32::from(lens) << 1).to_le_bytes());
        b.extend_from_slice(&(name.len() as u16).to_le_bytes());
        b.extend_from_slice(name);
        if lens {
            for d in self.distortion {
                b.extend_from_slice(&d.to_le_bytes());
            }
        }
        w.write_all(&b)
    }

    /// Reads and checks a header.
    pub fn read_from(r: &mut impl Read) -> Result<Self, StreamError> {
        let mut b = [0u8; 30];
        r.read_exact(&mut b).map_err(eof_is_invalid)?;
        if &b[..8] != MAGIC {
            return Err(StreamError::Invalid("it does not start with ENDOFS01".into()));
        }
        let width = le_u32(&b[8..12]);
        let height = le_u32(&b[12..16]);
        let fps = le_f64(&b[16..24]);
        let flags = le_u32(&b[24..28]);
        let n = u16::from_le_bytes([b[28], b[29]]) as usize;
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(StreamError::Invalid(format!("frame size {width}×{height} is outside 1 to {MAX_SIDE}")));
        }
        if !(fps.is_finite() && (0.0..=1000.0).contains(&fps)) {
            return Err(StreamError::Invalid(format!("frame rate {fps} is outside 0 to 1000")));
        }
        if flags & !3 != 0 {
            return Err(StreamError::Invalid(format!("unknown flags {flags:#x}")));
        }
        if n > 255 {
            return Err(StreamError::Invalid(format!("source name of {n} bytes (at most 255)")));
        }
        let mut name = vec![0u8; n];
        r.read_exact(&mut name).map_err(eof_is_invalid)?;
        let source =
            String::from_utf8(name).map_err(|_| StreamError::Invalid("the source name is not UTF-8".into()))?;
        let mut distortion = [0.0; 5];
        if flags & 2 != 0 {
            let mut d = [0u8; 40];
            r.read_exact(&mut d).map_err(eof_is_invalid)?;
            for (i, v) in distortion.iter_mut().enumerate() {
                *v = le_f64(&d[8 * i..8 * i + 8]);
            }
            // The ranges of `[camera]`'s coefficients: beyond them the model is no lens.
            let limits = [2.0, 2.0, 0.5, 0.5, 2.0];
            if distortion.iter().zip(limits).any(|(v, l)| !(v.is_finite() && v.abs() <= l)) {
                return Err(StreamError::Invalid(format!(
                    "lens distortion {distortion:?} is outside k1, k2, k3 in -2 to 2 and p1, p2 in -0.5 to 0.5"
                )));
            }
        }
        Ok(Self { source, width, height, fps, ground_truth: flags & 1 == 1, distortion })
    }
}

fn eof_is_invalid(e: io::Error) -> StreamError {
    if e.kind() == io::ErrorKind::UnexpectedEof {
        StreamError::Invalid("it ended inside the stream header".into())
    } else {
        StreamError::Io(e)
    }
}

fn le_u32(b: &[u8]) -> u32 {
    u32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

fn le_u64(b: &[u8]) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[..8]);
    u64::from_le_bytes(a)
}

fn le_f64(b: &[u8]) -> f64 {
    f64::from_bits(le_u64(b))
}

/// Appends one frame (its raw image and, when the stream carries it, its ground truth) to
/// `out`, which is cleared first. `t_capture_ns` is the capture time on `CLOCK_MONOTONIC`.
pub fn encode_frame(h: &StreamHeader, seq: u64, t_capture_ns: u64, frame: &Frame, out: &mut Vec<u8>) -> io::Result<()> {
    let (w, hh) = (frame.raw.width(), frame.raw.height());
    if (w, hh) != (h.width, h.height) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("frame {w}×{hh} in a stream of {}×{}", h.width, h.height),
        ));
    }
    let px = w as usize * hh as usize;
    let truth = &frame.truth;
    if h.ground_truth && (truth.depth_mm.len() < px || truth.tool_mask.len() < px) {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, "the frame has no ground truth of its size"));
    }
    out.clear();
    out.reserve(FRAME_HEADER_LEN + h.payload_len());
    out.extend_from_slice(FRAME_MAGIC);
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&t_capture_ns.to_le_bytes());
    out.extend_from_slice(&frame.stamp.t_source_s.to_le_bytes());
    out.extend_from_slice(&w.to_le_bytes());
    out.extend_from_slice(&hh.to_le_bytes());
    let k = &truth.intrinsics;
    for v in [k.fx, k.fy, k.cx, k.cy] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let p = &truth.world_from_camera;
    let q = p.rotation.quaternion();
    for v in [p.translation.x, p.translation.y, p.translation.z, q.i, q.j, q.k, q.w] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&frame.raw.as_bytes()[..px * 3]);
    if h.ground_truth {
        for d in &truth.depth_mm[..px] {
            out.extend_from_slice(&d.to_le_bytes());
        }
        out.extend_from_slice(&truth.tool_mask[..px]);
    }
    Ok(())
}

/// One frame as read: the producer's number and capture time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    /// The producer's frame number.
    pub seq: u64,
    /// Capture time, `CLOCK_MONOTONIC` nanoseconds.
    pub t_capture_ns: u64,
}

/// Reads the next frame into `frame` (raw image, source time, and ground truth when the stream
/// carries it; the ground truth is marked valid only then). Returns `None` when the stream
/// ended cleanly between frames. `scratch` is reused between calls.
pub fn read_frame(
    r: &mut impl Read,
    h: &StreamHeader,
    frame: &mut Frame,
    scratch: &mut Vec<u8>,
) -> Result<Option<FrameInfo>, StreamError> {
    let mut hdr = [0u8; FRAME_HEADER_LEN];
    // The first byte tells an ended stream from a truncated frame.
    loop {
        match r.read(&mut hdr[..1]) {
            Ok(0) => return Ok(None),
            Ok(_) => break,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e.into()),
        }
    }
    read_all(r, &mut hdr[1..])?;
    if &hdr[..4] != FRAME_MAGIC {
        return Err(StreamError::Invalid("a frame does not start with FRM1".into()));
    }
    let seq = le_u64(&hdr[4..12]);
    let t_capture_ns = le_u64(&hdr[12..20]);
    let t_source_s = le_f64(&hdr[20..28]);
    let (w, hh) = (le_u32(&hdr[28..32]), le_u32(&hdr[32..36]));
    if (w, hh) != (h.width, h.height) {
        return Err(StreamError::Invalid(format!("frame {seq} is {w}×{hh} in a stream of {}×{}", h.width, h.height)));
    }
    let f = |i: usize| le_f64(&hdr[36 + 8 * i..44 + 8 * i]);
    let (fx, fy, cx, cy) = (f(0), f(1), f(2), f(3));
    let (tx, ty, tz, qx, qy, qz, qw) = (f(4), f(5), f(6), f(7), f(8), f(9), f(10));
    if !t_source_s.is_finite() {
        return Err(StreamError::Invalid(format!("frame {seq}: source time {t_source_s}")));
    }
    frame.raw.set_size(w, hh).map_err(|e| StreamError::Invalid(format!("frame {seq}: {e}")))?;
    let px = w as usize * hh as usize;
    read_all(r, &mut frame.raw.as_bytes_mut()[..px * 3])?;
    frame.stamp.t_source_s = t_source_s;
    let truth = &mut frame.truth;
    truth.valid = false;
    if h.ground_truth {
        if truth.depth_mm.capacity() < px || truth.tool_mask.capacity() < px {
            return Err(StreamError::Invalid(format!("frame {seq}: the frame slots have no room for ground truth")));
        }
        scratch.resize(px * 4, 0);
        read_all(r, scratch)?;
        truth.depth_mm.clear();
        truth.depth_mm.extend(scratch.chunks_exact(4).map(|b| {
            let d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            // Anything but a finite positive depth is "no surface".
            if d.is_finite() && d > 0.0 { d } else { 0.0 }
        }));
        truth.tool_mask.resize(px, 0);
        read_all(r, &mut truth.tool_mask[..px])?;
        let finite = [fx, fy, cx, cy, tx, ty, tz, qx, qy, qz, qw].iter().all(|v| v.is_finite());
        if !finite || fx <= 0.0 || fy <= 0.0 {
            return Err(StreamError::Invalid(format!("frame {seq}: intrinsics or pose are not finite and positive")));
        }
        let q = Quaternion::new(qw, qx, qy, qz);
        let n = q.norm();
        if (n - 1.0).abs() > 1e-3 {
            return Err(StreamError::Invalid(format!("frame {seq}: the rotation quaternion has norm {n:.6}, not 1")));
        }
        truth.world_from_camera =
            Isometry3::from_parts(Translation3::new(tx, ty, tz), UnitQuaternion::from_quaternion(q));
        truth.intrinsics = Intrinsics { fx, fy, cx, cy, width: w, height: hh, distortion: h.distortion };
        truth.valid = true;
    }
    Ok(Some(FrameInfo { seq, t_capture_ns }))
}

fn read_all(r: &mut impl Read, buf: &mut [u8]) -> Result<(), StreamError> {
    r.read_exact(buf)
        .map_err(|e| if e.kind() == io::ErrorKind::UnexpectedEof { StreamError::Truncated } else { e.into() })
}

/// `CLOCK_MONOTONIC` now, in nanoseconds: the clock the machine's processes share, and the
/// one `Instant` reads on Linux.
#[cfg(target_os = "linux")]
pub fn monotonic_ns() -> u64 {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    (ts.tv_sec.max(0) as u64).saturating_mul(1_000_000_000).saturating_add(ts.tv_nsec.clamp(0, 999_999_999) as u64)
}

/// Turns another process's `CLOCK_MONOTONIC` time into this process's `Instant`: `None` when
/// it lies in the future or more than `max_age` in the past (a clock that is not this
/// machine's, or a frame that waited that long).
#[cfg(target_os = "linux")]
pub fn instant_from_monotonic_ns(ns: u64, max_age: std::time::Duration) -> Option<std::time::Instant> {
    let (now, now_ns) = (std::time::Instant::now(), monotonic_ns());
    let age = std::time::Duration::from_nanos(now_ns.checked_sub(ns)?);
    if age > max_age {
        return None;
    }
    now.checked_sub(age)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(truth: bool) -> StreamHeader {
        StreamHeader {
            source: "test".into(),
            width: 5,
            height: 3,
            fps: 30.0,
            ground_truth: truth,
            distortion: [0.0; 5],
        }
    }

    fn frame(h: &StreamHeader) -> Frame {
        let mut f = Frame::with_capacity(h.width, h.height, 1, true);
        f.raw.set_size(h.width, h.height).expect("fits");
        for (i, b) in f.raw.as_bytes_mut().iter_mut().enumerate() {
            *b = (i * 7) as u8;
        }
        let px = (h.width * h.height) as usize;
        f.truth.depth_mm = (0..px).map(|i| 10.0 + i as f32).collect();
        f.truth.tool_mask = (0..px).map(|i| if i % 2 == 0 { 255 } else { 0 }).collect();
        f.truth.intrinsics =
            Intrinsics { fx: 4.0, fy: 4.5, cx: 2.5, cy: 1.5, width: h.width, height: h.height, distortion: [0.0; 5] };
        f.truth.world_from_camera =
            Isometry3::new(nalgebra::Vector3::new(1.0, -2.0, 3.0), nalgebra::Vector3::new(0.1, 0.2, -0.3));
        f.truth.valid = true;
        f.stamp.t_source_s = 1.25;
        f
    }

    fn stream(h: &StreamHeader, frames: &[&Frame]) -> Vec<u8> {
        let mut bytes = Vec::new();
        h.write_to(&mut bytes).expect("header");
        let mut buf = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            encode_frame(h, i as u64 + 40, 1_000 + i as u64, f, &mut buf).expect("encode");
            bytes.extend_from_slice(&buf);
        }
        bytes
    }

    #[test]
    fn frames_and_ground_truth_survive_the_round_trip() {
        for truth in [true, false] {
            let h = header(truth);
            let a = frame(&h);
            let bytes = stream(&h, &[&a, &a]);
            let mut r = bytes.as_slice();
            assert_eq!(StreamHeader::read_from(&mut r).expect("header"), h);
            let mut b = Frame::with_capacity(5, 3, 1, true);
            let mut scratch = Vec::new();
            for i in 0..2 {
                let info = read_frame(&mut r, &h, &mut b, &mut scratch).expect("frame").expect("not ended");
                assert_eq!(info, FrameInfo { seq: 40 + i, t_capture_ns: 1_000 + i });
                assert_eq!(b.raw.as_bytes(), a.raw.as_bytes());
                assert_eq!(b.stamp.t_source_s, 1.25);
                assert_eq!(b.truth.valid, truth);
                if truth {
                    assert_eq!(b.truth.depth_mm, a.truth.depth_mm);
                    assert_eq!(b.truth.tool_mask, a.truth.tool_mask);
                    assert_eq!(b.truth.intrinsics, a.truth.intrinsics);
                    assert!(
                        (b.truth.world_from_camera.to_homogeneous() - a.truth.world_from_camera.to_homogeneous())
                            .abs()
                            .max()
                            < 1e-12
                    );
                }
            }
            assert!(read_frame(&mut r, &h, &mut b, &mut scratch).expect("clean end").is_none());
        }
    }

    #[test]
    fn the_lens_distortion_travels_in_the_header_and_reaches_every_frame() {
        let lens = [-0.28, 0.07, 0.001, -0.002, 0.0];
        let h = StreamHeader { distortion: lens, ..header(true) };
        let mut a = frame(&h);
        a.truth.intrinsics.distortion = lens;
        let bytes = stream(&h, &[&a]);
        let mut r = bytes.as_slice();
        let read = StreamHeader::read_from(&mut r).expect("header");
        assert_eq!(read, h);
        let mut b = Frame::with_capacity(5, 3, 1, true);
        read_frame(&mut r, &read, &mut b, &mut Vec::new()).expect("frame").expect("not ended");
        assert_eq!(b.truth.intrinsics, a.truth.intrinsics);
        // A pinhole stream writes no coefficients: the header is as long as before.
        let mut plain = Vec::new();
        header(true).write_to(&mut plain).expect("header");
        let mut with = Vec::new();
        h.write_to(&mut with).expect("header");
        assert_eq!(with.len(), plain.len() + 40);
        // Coefficients that are no lens, and a header cut inside them, are refused.
        let k1 = plain.len();
        let mut bad = with.clone();
        bad[k1..k1 + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        let e = StreamHeader::read_from(&mut bad.as_slice()).expect_err("NaN k1");
        assert!(matches!(&e, StreamError::Invalid(m) if m.contains("lens distortion")), "{e}");
        bad[k1..k1 + 8].copy_from_slice(&3.5f64.to_le_bytes());
        assert!(StreamHeader::read_from(&mut bad.as_slice()).is_err());
        let e = StreamHeader::read_from(&mut &with[..with.len() - 3]).expect_err("cut");
        assert!(matches!(&e, StreamError::Invalid(m) if m.contains("header")), "{e}");
    }

    #[test]
    fn broken_streams_are_refused_with_the_reason() {
        let h = header(true);
        let a = frame(&h);
        let good = stream(&h, &[&a]);
        let hdr_len = 30 + 4;
        let mut b = Frame::with_capacity(5, 3, 1, true);
        let mut s = Vec::new();
        let read = |bytes: &[u8], b: &mut Frame, s: &mut Vec<u8>| -> Result<Option<FrameInfo>, StreamError> {
            let mut r = bytes;
            let h = StreamHeader::read_from(&mut r)?;
            read_frame(&mut r, &h, b, s)
        };
        // Every truncation: inside the header it is invalid, inside the frame truncated.
        for cut in 0..good.len() {
            let e = read(&good[..cut], &mut b, &mut s);
            match (cut, e) {
                (c, Ok(None)) if c == hdr_len => {}
                (c, Err(StreamError::Invalid(_))) if c < hdr_len => {}
                (c, Err(StreamError::Truncated)) if c > hdr_len => {}
                (c, other) => panic!("cut at {c}: {other:?}"),
            }
        }
        let mut bad = good.clone();
        bad[0] = b'X';
        assert!(matches!(read(&bad, &mut b, &mut s), Err(StreamError::Invalid(m)) if m.contains("ENDOFS01")));
        let mut bad = good.clone();
        bad[8..12].copy_from_slice(&5000u32.to_le_bytes());
        assert!(matches!(read(&bad, &mut b, &mut s), Err(StreamError::Invalid(m)) if m.contains("5000")));
        let mut bad = good.clone();
        bad[hdr_len..hdr_len + 4].copy_from_slice(b"FRM2");
        assert!(matches!(read(&bad, &mut b, &mut s), Err(StreamError::Invalid(m)) if m.contains("FRM1")));
        let mut bad = good.clone();
        bad[hdr_len + 28..hdr_len + 32].copy_from_slice(&6u32.to_le_bytes());
        assert!(matches!(read(&bad, &mut b, &mut s), Err(StreamError::Invalid(m)) if m.contains("6×3")));
        // A quaternion that is not a rotation, and a focal length that is not positive.
        let mut bad = good.clone();
        let qw = hdr_len + 36 + 8 * 10;
        bad[qw..qw + 8].copy_from_slice(&3.0f64.to_le_bytes());
        assert!(matches!(read(&bad, &mut b, &mut s), Err(StreamError::Invalid(m)) if m.contains("norm")));
        let mut bad = good.clone();
        bad[hdr_len + 36..hdr_len + 44].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(read(&bad, &mut b, &mut s), Err(StreamError::Invalid(m)) if m.contains("not finite")));
        // Depths that are not finite positive numbers read as "no surface".
        let mut odd = good.clone();
        let d0 = hdr_len + FRAME_HEADER_LEN + 5 * 3 * 3;
        odd[d0..d0 + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        odd[d0 + 4..d0 + 8].copy_from_slice(&(-3.0f32).to_le_bytes());
        read(&odd, &mut b, &mut s).expect("valid").expect("a frame");
        assert_eq!(&b.truth.depth_mm[..3], &[0.0, 0.0, 12.0]);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn the_shared_clock_maps_to_instants() {
        let max = std::time::Duration::from_secs(5);
        let t = instant_from_monotonic_ns(monotonic_ns() - 20_000_000, max).expect("20 ms ago");
        let age = t.elapsed().as_secs_f64();
        assert!((0.019..1.0).contains(&age), "{age}");
        assert!(instant_from_monotonic_ns(monotonic_ns() + 1_000_000_000, max).is_none(), "the future");
        assert!(instant_from_monotonic_ns(monotonic_ns().saturating_sub(10_000_000_000), max).is_none(), "too old");
    }

    #[test]
    fn a_frame_of_another_size_is_not_encoded() {
        let h = header(true);
        let mut a = frame(&h);
        a.raw.set_size(4, 3).expect("fits");
        assert!(encode_frame(&h, 0, 0, &a, &mut Vec::new()).is_err());
    }
}
