//! Frames from another process on this machine: the frame stream
//! ([`endo_core::frame_stream`]) read from a Unix socket, as `endo-edge hil-sim --socket PATH`
//! writes it. The producer paces the frames and stamps their capture time on the machine's
//! monotonic clock, so latency since capture includes the producer's rendering and the
//! transport, as a camera's buffer time includes its readout.

use config::StreamConfig;
use endo_core::frame::Frame;
use endo_core::frame_stream::{StreamError, StreamHeader, instant_from_monotonic_ns, read_frame};
use endo_core::source::{Filled, FrameSource, Pacing, SourceError};
use std::io::{BufReader, ErrorKind};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A capture time older than this is not believed (it would be a clock that is not this
/// machine's); such frames are stamped on arrival, with a warning.
const MAX_CAPTURE_AGE: Duration = Duration::from_secs(10);

/// The frame stream of a producer on a Unix socket.
pub struct StreamSource {
    input: String,
    name: String,
    header: StreamHeader,
    conn: BufReader<UnixStream>,
    scratch: Vec<u8>,
    frames: u64,
    last_seq: Option<u64>,
    /// Frames the producer numbered but did not send (it fell behind, or dropped them).
    missed: u64,
    warned_clock: bool,
    timeout_ms: u32,
}

impl StreamSource {
    /// Connects to the producer at `cfg.socket`, retrying for `cfg.connect_timeout_s`, and
    /// reads its stream header; the frames must be `want` (the configured `source.width` ×
    /// `source.height`). Errors name the socket.
    pub fn connect(cfg: &StreamConfig, want: (u32, u32), stop: Option<&AtomicBool>) -> Result<Self, SourceError> {
        let input = format!("stream {}", cfg.socket.display());
        let fatal = |reason: String| SourceError::Fatal { input: input.clone(), reason };
        let conn = connect_retrying(&cfg.socket, Duration::from_secs_f64(cfg.connect_timeout_s.max(0.0)), stop)
            .map_err(|e| fatal(format!("cannot connect: {e}")))?;
        conn.set_read_timeout(Some(Duration::from_millis(u64::from(cfg.timeout_ms.max(1)))))
            .map_err(|e| fatal(format!("cannot set the read timeout: {e}")))?;
        let mut conn = BufReader::with_capacity(1 << 16, conn);
        let header = StreamHeader::read_from(&mut conn).map_err(|e| fatal(describe(&e, cfg.timeout_ms)))?;
        if (header.width, header.height) != want {
            return Err(fatal(format!(
                "it sends {}×{} frames; the configuration's source.width × source.height is {}×{}",
                header.width, header.height, want.0, want.1
            )));
        }
        tracing::info!(socket = %cfg.socket.display(), producer = %header.source, width = header.width, height = header.height,
            fps = header.fps, ground_truth = header.ground_truth, "frame stream connected");
        Ok(Self {
            name: format!("stream:{}", header.source),
            input,
            scratch: Vec::with_capacity(header.width as usize * header.height as usize * 4),
            header,
            conn,
            frames: 0,
            last_seq: None,
            missed: 0,
            warned_clock: false,
            timeout_ms: cfg.timeout_ms,
        })
    }

    /// What the producer announced.
    pub fn header(&self) -> &StreamHeader {
        &self.header
    }

    /// Frames read, and frames the producer numbered but never sent.
    pub fn counts(&self) -> (u64, u64) {
        (self.frames, self.missed)
    }
}

fn describe(e: &StreamError, timeout_ms: u32) -> String {
    match e {
        StreamError::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
            format!("no data for {timeout_ms} ms (stream.timeout_ms)")
        }
        other => other.to_string(),
    }
}

fn connect_retrying(path: &Path, patience: Duration, stop: Option<&AtomicBool>) -> std::io::Result<UnixStream> {
    let until = Instant::now() + patience;
    loop {
        match UnixStream::connect(path) {
            Ok(c) => return Ok(c),
            Err(e) => {
                let waiting = matches!(e.kind(), ErrorKind::NotFound | ErrorKind::ConnectionRefused);
                if !waiting || Instant::now() >= until || stop.is_some_and(|s| s.load(Ordering::Relaxed)) {
                    return Err(e);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

impl FrameSource for StreamSource {
    fn name(&self) -> &str {
        &self.name
    }

    fn max_frame_size(&self) -> (u32, u32) {
        (self.header.width, self.header.height)
    }

    fn provides_ground_truth(&self) -> bool {
        self.header.ground_truth
    }

    fn pacing(&self) -> Pacing {
        // The producer paces the frames and stamps them.
        Pacing::Device
    }

    fn nominal_fps(&self) -> Option<f64> {
        (self.header.fps > 0.0).then_some(self.header.fps)
    }

    fn fill(&mut self, _seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        let info = match read_frame(&mut self.conn, &self.header, frame, &mut self.scratch) {
            Ok(Some(info)) => info,
            Ok(None) => {
                tracing::info!(input = %self.input, frames = self.frames, "the producer ended the stream");
                return Ok(Filled::End);
            }
            Err(e) => {
                return Err(SourceError::Fatal {
                    input: self.input.clone(),
                    reason: format!("after {} frames: {}", self.frames, describe(&e, self.timeout_ms)),
                });
            }
        };
        if let Some(last) = self.last_seq {
            self.missed += info.seq.saturating_sub(last + 1);
        }
        self.last_seq = Some(info.seq);
        self.frames += 1;
        frame.stamp.t_capture = match instant_from_monotonic_ns(info.t_capture_ns, MAX_CAPTURE_AGE) {
            Some(t) => t,
            None => {
                if !self.warned_clock {
                    self.warned_clock = true;
                    tracing::warn!(input = %self.input, "capture times are not this machine's monotonic clock; stamping frames on arrival");
                }
                Instant::now()
            }
        };
        Ok(Filled::Frame)
    }
}
