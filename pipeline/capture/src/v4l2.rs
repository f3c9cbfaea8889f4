//! Live capture from a V4L2 device (USB/HDMI grabbers, UVC scopes) with mmap streaming.
//!
//! Frames arrive in the device's format (YUYV, MJPEG, RGB24 or NV12) and are converted to RGB8
//! straight into the pooled frame ([`crate::convert`]). The buffer's driver timestamp becomes the
//! frame's capture time when the driver says it is on `CLOCK_MONOTONIC` (the usual case; else the
//! dequeue time stands in, with a warning). A corrupt MJPEG frame, or a buffer the
//! driver flags as damaged, is dropped and counted. When the device goes away, or stalls (no
//! frame within `v4l2.timeout_ms`), the source reports it, reopens it with a growing back-off
//! (0.1 s to 2 s), and resumes when it is back, without restarting the appliance; every wait
//! ends within 50 ms of the pipeline being stopped.
//!
//! All `unsafe` code lives in the `v4l` crate (ioctl and mmap); this module needs none.

use crate::convert::{mjpeg_to_rgb, nv12_to_rgb, rgb24_to_rgb, yuyv_to_rgb};
use config::{PixelFormat, V4l2Config};
use endo_core::frame::Frame;
use endo_core::source::{Filled, FrameSource, Pacing, SourceError};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use v4l::buffer::{Flags, Type};
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

/// `V4L2_CID_EXPOSURE_ABSOLUTE`.
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_CID_GAIN`.
const CID_GAIN: u32 = 0x0098_0913;

fn fourcc(p: PixelFormat) -> FourCC {
    FourCC::new(match p {
        PixelFormat::Yuyv => b"YUYV",
        PixelFormat::Mjpeg => b"MJPG",
        PixelFormat::Rgb24 => b"RGB3",
        PixelFormat::Nv12 => b"NV12",
    })
}

/// What a device offers, for `endo-edge devices`.
#[derive(Debug, Clone)]
pub struct DeviceInfo {
    /// Device node.
    pub path: PathBuf,
    /// Driver's name for it.
    pub name: String,
    /// One line per format: fourcc, description, sizes and frame rates.
    pub formats: Vec<String>,
}

/// Lists the video capture devices of this machine; empty when there are none.
pub fn list_devices() -> Vec<DeviceInfo> {
    let mut out = Vec::new();
    let mut nodes = v4l::context::enum_devices();
    nodes.sort_by_key(|n| n.index());
    for node in nodes {
        let path = node.path().to_path_buf();
        let name = node.name().unwrap_or_else(|| "(unnamed)".into());
        let Ok(dev) = Device::with_path(&path) else {
            out.push(DeviceInfo { path, name, formats: vec!["(cannot be opened)".into()] });
            continue;
        };
        let mut formats = Vec::new();
        for f in dev.enum_formats().unwrap_or_default() {
            let mut sizes = Vec::new();
            for fs in dev.enum_framesizes(f.fourcc).unwrap_or_default() {
                for d in fs.size.to_discrete() {
                    let rates: Vec<String> = dev
                        .enum_frameintervals(f.fourcc, d.width, d.height)
                        .unwrap_or_default()
                        .into_iter()
                        .filter_map(|i| match i.interval {
                            v4l::frameinterval::FrameIntervalEnum::Discrete(fr) if fr.numerator > 0 => {
                                Some(format!("{:.0}", f64::from(fr.denominator) / f64::from(fr.numerator)))
                            }
                            _ => None,
                        })
                        .collect();
                    sizes.push(format!(
                        "{}x{}@{}",
                        d.width,
                        d.height,
                        if rates.is_empty() { "?".into() } else { rates.join("/") }
                    ));
                }
            }
            formats.push(format!(
                "{} ({}): {}",
                f.fourcc,
                f.description,
                if sizes.is_empty() { "any size".into() } else { sizes.join(" ") }
            ));
        }
        if formats.is_empty() {
            formats.push("(no capture formats: not a capture node)".into());
        }
        out.push(DeviceInfo { path, name, formats });
    }
    out
}

/// One dequeued buffer.
struct Buffer<'a> {
    data: &'a [u8],
    sequence: u32,
    damaged: bool,
    /// Driver timestamp on `CLOCK_MONOTONIC`, or `None` when the driver's timestamps are on
    /// another clock (then the dequeue time stands in).
    timestamp: Option<Duration>,
}

/// A streaming capture device: the real one, or a stand-in in tests.
trait CaptureDevice: Send {
    /// `(width, height, stride)` of the negotiated format.
    fn geometry(&self) -> (u32, u32, usize);
    /// The next filled buffer, waiting for the device.
    fn next(&mut self) -> std::io::Result<Buffer<'_>>;
}

/// Opens (or reopens) the device.
type Opener = Box<dyn FnMut() -> Result<Box<dyn CaptureDevice>, String> + Send>;

struct Open {
    // Field order matters: the stream must be dropped before the device.
    stream: Stream<'static>,
    _dev: Device,
    width: u32,
    height: u32,
    stride: usize,
}

impl CaptureDevice for Open {
    fn geometry(&self) -> (u32, u32, usize) {
        (self.width, self.height, self.stride)
    }

    fn next(&mut self) -> std::io::Result<Buffer<'_>> {
        let (buf, meta) = CaptureStream::next(&mut self.stream)?;
        let used = (meta.bytesused as usize).min(buf.len());
        let ts = meta.timestamp;
        let monotonic = (meta.flags & Flags::TIMESTAMP_MASK) == Flags::TIMESTAMP_MONOTONIC;
        Ok(Buffer {
            data: &buf[..used],
            sequence: meta.sequence,
            damaged: meta.flags.contains(Flags::ERROR),
            timestamp: monotonic
                .then(|| Duration::new(ts.sec.max(0) as u64, (ts.usec.clamp(0, 999_999) * 1000) as u32)),
        })
    }
}

enum State {
    Streaming(Box<dyn CaptureDevice>),
    Lost { next_try: Instant, backoff: Duration },
}

/// First wait before reopening a lost device, and the longest.
const BACKOFF_FIRST: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// The wait after `current` failed: doubled, at most [`BACKOFF_MAX`].
fn next_backoff(current: Duration) -> Duration {
    (current * 2).clamp(BACKOFF_FIRST, BACKOFF_MAX)
}

/// A V4L2 capture device as a pipeline source.
pub struct V4l2Source {
    cfg: V4l2Config,
    want: (u32, u32, f64),
    opener: Opener,
    name: String,
    state: State,
    /// The negotiated size, fixed for the life of the source (the pool is sized for it).
    size: (u32, u32),
    encoded: Vec<u8>,
    has_encoded: bool,
    /// `(instant, CLOCK_MONOTONIC)` read together, to turn driver timestamps into instants.
    clock_ref: (Instant, Duration),
    warned_clock: bool,
    stalls: u64,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

fn monotonic_now() -> Duration {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    Duration::new(ts.tv_sec.max(0) as u64, ts.tv_nsec.clamp(0, 999_999_999) as u32)
}

fn open_device(path: &Path, cfg: &V4l2Config, want: (u32, u32, f64)) -> Result<Open, String> {
    let dev = Device::with_path(path).map_err(|e| format!("cannot open: {e}"))?;
    let caps = dev.query_caps().map_err(|e| format!("not a V4L2 device: {e}"))?;
    if !caps.capabilities.contains(v4l::capability::Flags::VIDEO_CAPTURE) {
        return Err(format!("{} ({}) cannot capture video", caps.card, caps.driver));
    }
    let mut fmt = dev.format().map_err(|e| format!("cannot read the format: {e}"))?;
    let code = fourcc(cfg.pixel_format);
    fmt.width = want.0;
    fmt.height = want.1;
    fmt.fourcc = code;
    let fmt = dev.set_format(&fmt).map_err(|e| format!("cannot set the format: {e}"))?;
    if fmt.fourcc != code {
        let offered: Vec<String> =
            dev.enum_formats().unwrap_or_default().iter().map(|f| f.fourcc.to_string()).collect();
        return Err(format!("does not deliver {code}; it offers {}", offered.join(", ")));
    }
    if (fmt.width, fmt.height) != (want.0, want.1) {
        tracing::warn!(device = %path.display(), width = fmt.width, height = fmt.height, "the device chose another frame size");
    }
    if let Ok(params) = dev.set_params(&v4l::video::capture::Parameters::with_fps(want.2.round().max(1.0) as u32)) {
        let fr = params.interval;
        if fr.numerator > 0 {
            let fps = f64::from(fr.denominator) / f64::from(fr.numerator);
            if (fps - want.2).abs() > 0.5 {
                tracing::warn!(device = %path.display(), fps, asked = want.2, "the device runs at another frame rate");
            }
        }
    }
    for (id, value, what) in [(CID_EXPOSURE_ABSOLUTE, cfg.exposure, "exposure"), (CID_GAIN, cfg.gain, "gain")] {
        if let Some(v) = value
            && let Err(e) = dev.set_control(v4l::control::Control { id, value: v4l::control::Value::Integer(v) })
        {
            tracing::warn!(device = %path.display(), control = what, error = %e, "control not set");
        }
    }
    let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, cfg.buffers)
        .map_err(|e| format!("cannot start streaming: {e}"))?;
    // A device that stops delivering without an error must not hold the capture thread.
    stream.set_timeout(Duration::from_millis(u64::from(cfg.timeout_ms)));
    let stride = fmt.stride as usize;
    Ok(Open { stream, _dev: dev, width: fmt.width, height: fmt.height, stride })
}

impl V4l2Source {
    /// Opens the device of `cfg` for `width × height` at `fps`. A missing or unusable device
    /// is an error naming its path.
    pub fn open(cfg: &V4l2Config, width: u32, height: u32, fps: f64) -> Result<Self, SourceError> {
        let want = (width, height, fps);
        let (path, dev_cfg) = (cfg.device.clone(), cfg.clone());
        let opener: Opener =
            Box::new(move || open_device(&path, &dev_cfg, want).map(|o| Box::new(o) as Box<dyn CaptureDevice>));
        Self::with_opener(cfg, want, opener)
    }

    fn with_opener(cfg: &V4l2Config, want: (u32, u32, f64), mut opener: Opener) -> Result<Self, SourceError> {
        let device =
            opener().map_err(|reason| SourceError::Fatal { input: cfg.device.display().to_string(), reason })?;
        let (w, h, _) = device.geometry();
        let px = w as usize * h as usize;
        Ok(Self {
            name: format!("v4l2:{}", cfg.device.display()),
            cfg: cfg.clone(),
            want,
            opener,
            state: State::Streaming(device),
            size: (w, h),
            encoded: Vec::with_capacity(px * 3),
            has_encoded: false,
            clock_ref: (Instant::now(), monotonic_now()),
            warned_clock: false,
            stalls: 0,
            stop: None,
        })
    }

    fn capture_instant(&self, t: Duration) -> Instant {
        let (inst, mono) = self.clock_ref;
        if t >= mono { inst + (t - mono) } else { inst.checked_sub(mono - t).unwrap_or(inst) }
    }

    fn reconnect(&mut self) -> Result<(), SourceError> {
        let State::Lost { next_try, backoff } = self.state else { return Ok(()) };
        let input = self.cfg.device.display().to_string();
        if !endo_core::source::sleep_unless_stopped(next_try, self.stop.as_deref()) {
            return Err(SourceError::Skipped { input, reason: "stopped while waiting for the device".into() });
        }
        match (self.opener)() {
            Ok(device) if (device.geometry().0, device.geometry().1) == self.size => {
                tracing::info!(device = %input, "device back; capture resumed");
                self.state = State::Streaming(device);
                self.clock_ref = (Instant::now(), monotonic_now());
                Ok(())
            }
            Ok(device) => {
                let (w, h, _) = device.geometry();
                let reason = format!("came back at {w}x{h}, not {}x{}", self.size.0, self.size.1);
                self.state = State::Lost { next_try: Instant::now() + backoff, backoff: next_backoff(backoff) };
                Err(SourceError::Skipped { input, reason })
            }
            Err(reason) => {
                self.state = State::Lost { next_try: Instant::now() + backoff, backoff: next_backoff(backoff) };
                Err(SourceError::Skipped { input, reason: format!("device absent ({reason}); retrying") })
            }
        }
    }
}

impl FrameSource for V4l2Source {
    fn name(&self) -> &str {
        &self.name
    }

    fn max_frame_size(&self) -> (u32, u32) {
        self.size
    }

    fn pacing(&self) -> Pacing {
        Pacing::Device
    }

    fn encoded(&self) -> Option<&[u8]> {
        self.has_encoded.then_some(self.encoded.as_slice())
    }

    fn nominal_fps(&self) -> Option<f64> {
        Some(self.want.2)
    }

    fn set_stop(&mut self, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        self.stop = Some(stop);
    }

    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        self.has_encoded = false;
        self.reconnect()?;
        let input = self.cfg.device.display().to_string();
        let State::Streaming(device) = &mut self.state else {
            return Err(SourceError::Skipped { input, reason: "device absent".into() });
        };
        let (w, h, stride) = device.geometry();
        let buf = match device.next() {
            Ok(buf) => buf,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                self.stalls += 1;
                let reason = format!(
                    "stalled: no frame within {} ms (v4l2.timeout_ms); reopening (stall {})",
                    self.cfg.timeout_ms, self.stalls
                );
                tracing::warn!(device = %input, "{reason}");
                self.state = State::Lost { next_try: Instant::now(), backoff: BACKOFF_FIRST };
                return Err(SourceError::Skipped { input, reason });
            }
            Err(e) => {
                tracing::warn!(device = %input, error = %e, "device lost; reconnecting");
                self.state = State::Lost { next_try: Instant::now(), backoff: BACKOFF_FIRST };
                return Err(SourceError::Skipped { input, reason: format!("device lost: {e}") });
            }
        };
        let (data, sequence, timestamp) = (buf.data, buf.sequence, buf.timestamp);
        if buf.damaged {
            return Err(SourceError::Skipped {
                input,
                reason: format!("buffer {sequence} flagged as damaged by the driver"),
            });
        }
        let converted = match self.cfg.pixel_format {
            PixelFormat::Yuyv => yuyv_to_rgb(data, w, h, stride, &mut frame.raw),
            PixelFormat::Nv12 => nv12_to_rgb(data, w, h, stride, &mut frame.raw),
            PixelFormat::Rgb24 => rgb24_to_rgb(data, w, h, stride, &mut frame.raw),
            PixelFormat::Mjpeg => {
                let r = mjpeg_to_rgb(data, Some((w, h)), &mut frame.raw);
                if r.is_ok() {
                    self.encoded.clear();
                    self.encoded.extend_from_slice(data);
                    self.has_encoded = true;
                }
                r
            }
        };
        converted
            .map_err(|e| SourceError::Skipped { input: format!("{input} frame {sequence}"), reason: e.to_string() })?;
        let t = match timestamp {
            Some(ts) => self.capture_instant(ts),
            None => {
                if !self.warned_clock {
                    tracing::warn!(device = %input, "the driver's timestamps are not on CLOCK_MONOTONIC; using dequeue times");
                    self.warned_clock = true;
                }
                Instant::now()
            }
        };
        frame.stamp.t_capture = t;
        frame.stamp.t_source_s = t.saturating_duration_since(self.clock_ref.0).as_secs_f64();
        let _ = seq;
        Ok(Filled::Frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// What the stand-in device does, shared with its opener.
    #[derive(Default)]
    struct Script {
        /// Payloads to deliver, front first; `None` makes `next` fail as an unplug does.
        buffers: std::collections::VecDeque<Option<(Vec<u8>, bool)>>,
        /// Opens to refuse before one succeeds.
        refuse_opens: usize,
        opens: usize,
        sequence: u32,
        current: Vec<u8>,
        /// Dequeues to time out (as a stalled device's do) before the next payload.
        stalls: usize,
    }

    struct FakeDevice {
        script: Arc<Mutex<Script>>,
        local: Vec<u8>,
    }

    impl CaptureDevice for FakeDevice {
        fn geometry(&self) -> (u32, u32, usize) {
            (4, 2, 12)
        }
        fn next(&mut self) -> std::io::Result<Buffer<'_>> {
            let mut s = self.script.lock().map_err(|_| std::io::Error::other("poisoned"))?;
            if s.stalls > 0 {
                s.stalls -= 1;
                return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "VIDIOC_DQBUF"));
            }
            match s.buffers.pop_front().flatten() {
                Some((data, damaged)) => {
                    s.sequence += 1;
                    let sequence = s.sequence;
                    s.current = data;
                    self.local.clone_from(&s.current);
                    Ok(Buffer { data: &self.local, sequence, damaged, timestamp: Some(monotonic_now()) })
                }
                None => Err(std::io::Error::from_raw_os_error(19)), // ENODEV
            }
        }
    }

    fn source(script: &Arc<Mutex<Script>>, format: PixelFormat) -> V4l2Source {
        let s = Arc::clone(script);
        let opener: Opener = Box::new(move || {
            let mut st = s.lock().map_err(|_| "poisoned".to_string())?;
            st.opens += 1;
            if st.opens > 1 && st.refuse_opens > 0 {
                st.refuse_opens -= 1;
                return Err("No such file or directory".into());
            }
            Ok(Box::new(FakeDevice { script: Arc::clone(&s), local: Vec::new() }) as Box<dyn CaptureDevice>)
        });
        let cfg = V4l2Config { device: "/dev/video-test".into(), pixel_format: format, ..V4l2Config::default() };
        V4l2Source::with_opener(&cfg, (4, 2, 30.0), opener).expect("opens")
    }

    fn rgb_frame(v: u8) -> Option<(Vec<u8>, bool)> {
        Some((vec![v; 24], false))
    }

    #[test]
    fn a_stalled_device_is_reported_reopened_and_resumed() {
        let script = Arc::new(Mutex::new(Script::default()));
        {
            let mut s = script.lock().expect("lock");
            s.buffers.extend([rgb_frame(10), rgb_frame(20), rgb_frame(30)]);
            s.stalls = 0;
        }
        let mut src = source(&script, PixelFormat::Rgb24);
        let mut frame = Frame::with_capacity(4, 2, 1, false);
        assert!(src.fill(0, &mut frame).is_ok());
        script.lock().expect("lock").stalls = 1;
        let e = src.fill(1, &mut frame).expect_err("stall").to_string();
        assert!(e.starts_with("/dev/video-test: stalled: no frame within 1000 ms (v4l2.timeout_ms)"), "{e}");
        assert!(src.fill(2, &mut frame).is_ok(), "resumes after the reopen");
        assert_eq!(frame.raw.as_bytes()[0], 20);
        assert_eq!(script.lock().expect("lock").opens, 2, "reopened once");
    }

    #[test]
    fn a_stop_ends_the_wait_for_a_lost_device() {
        let script = Arc::new(Mutex::new(Script::default()));
        script.lock().expect("lock").refuse_opens = 100;
        let mut src = source(&script, PixelFormat::Rgb24);
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        src.set_stop(Arc::clone(&stop));
        let mut frame = Frame::with_capacity(4, 2, 1, false);
        // Lost with the longest back-off pending.
        src.state = State::Lost { next_try: Instant::now() + Duration::from_secs(30), backoff: BACKOFF_MAX };
        let flag = Arc::clone(&stop);
        let setter = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            flag.store(true, std::sync::atomic::Ordering::Relaxed);
        });
        let t0 = Instant::now();
        let e = src.fill(0, &mut frame).expect_err("stopped").to_string();
        let _ = setter.join();
        assert!(e.contains("stopped while waiting"), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(5), "the wait ended at the stop, not after 30 s");
    }

    #[test]
    fn an_unplugged_device_is_reported_retried_and_resumed() {
        let script = Arc::new(Mutex::new(Script::default()));
        {
            let mut s = script.lock().expect("lock");
            s.buffers.extend([rgb_frame(10), rgb_frame(20), None, rgb_frame(30), rgb_frame(40)]);
            s.refuse_opens = 2;
        }
        let mut src = source(&script, PixelFormat::Rgb24);
        let mut frame = Frame::with_capacity(4, 2, 1, false);
        let mut log = Vec::new();
        let t0 = Instant::now();
        for seq in 0..8 {
            match src.fill(seq, &mut frame) {
                Ok(Filled::Frame) => log.push(format!("frame {}", frame.raw.as_bytes()[0])),
                Ok(Filled::End) => log.push("end".into()),
                Err(e) => log.push(e.to_string()),
            }
            if log.len() == 7 {
                break;
            }
        }
        assert_eq!(log[0], "frame 10");
        assert_eq!(log[1], "frame 20");
        assert!(log[2].starts_with("/dev/video-test: device lost"), "{log:?}");
        assert!(log[3].contains("device absent") && log[3].contains("retrying"), "{log:?}");
        assert!(log[4].contains("device absent"), "{log:?}");
        assert_eq!(log[5], "frame 30", "{log:?}");
        assert_eq!(log[6], "frame 40", "{log:?}");
        // It waited between attempts: 0 s, then 0.1 s, then 0.2 s.
        assert!(t0.elapsed() >= Duration::from_millis(300), "{:?}", t0.elapsed());
        assert_eq!(script.lock().expect("lock").opens, 4);
    }

    #[test]
    fn corrupt_and_damaged_frames_are_dropped_and_named() {
        let mut jpeg = Vec::new();
        let img = image::RgbImage::from_pixel(4, 2, image::Rgb([200, 100, 50]));
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95).encode_image(&img).expect("encode");
        let script = Arc::new(Mutex::new(Script::default()));
        script.lock().expect("lock").buffers.extend([
            Some((b"\xFF\xD8 not a jpeg".to_vec(), false)),
            Some((jpeg.clone(), true)),
            Some((jpeg.clone(), false)),
        ]);
        let mut src = source(&script, PixelFormat::Mjpeg);
        let mut frame = Frame::with_capacity(4, 2, 1, false);
        let e = src.fill(0, &mut frame).expect_err("corrupt").to_string();
        assert!(e.starts_with("/dev/video-test frame 1: MJPEG frame"), "{e}");
        assert!(src.encoded().is_none());
        let e = src.fill(1, &mut frame).expect_err("damaged").to_string();
        assert!(e.contains("flagged as damaged"), "{e}");
        assert_eq!(src.fill(2, &mut frame).expect("good"), Filled::Frame);
        assert_eq!(src.encoded(), Some(jpeg.as_slice()), "the MJPEG as delivered, for recording");
        let p = frame.raw.pixel(1, 1);
        assert!(p[0].abs_diff(200) < 8 && p[1].abs_diff(100) < 8 && p[2].abs_diff(50) < 8, "{p:?}");
        // Capture times come from the driver's clock and are recent.
        assert!(
            frame.stamp.t_capture <= Instant::now() && frame.stamp.t_capture + Duration::from_secs(5) > Instant::now()
        );
    }

    #[test]
    fn reconnect_back_off_doubles_up_to_two_seconds() {
        let mut b = BACKOFF_FIRST;
        let mut waits = vec![b];
        for _ in 0..6 {
            b = next_backoff(b);
            waits.push(b);
        }
        let ms: Vec<u128> = waits.iter().map(Duration::as_millis).collect();
        assert_eq!(ms, [100, 200, 400, 800, 1600, 2000, 2000]);
    }

    #[test]
    fn the_four_formats_map_to_their_fourcc() {
        assert_eq!(fourcc(PixelFormat::Yuyv), FourCC::new(b"YUYV"));
        assert_eq!(fourcc(PixelFormat::Mjpeg), FourCC::new(b"MJPG"));
        assert_eq!(fourcc(PixelFormat::Rgb24), FourCC::new(b"RGB3"));
        assert_eq!(fourcc(PixelFormat::Nv12), FourCC::new(b"NV12"));
    }
}
