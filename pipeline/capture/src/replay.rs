//! Replay of a directory of PNG/JPEG frames, in file-name order, or of a recording made by
//! [`crate::record::RecordingSource`] (a directory with `index.tsv`), in recorded order and, in
//! real-time mode, at the recorded timing.
//!
//! Frame sizes are read from the file headers at start so the pool can be sized; the appliance
//! caps them with [`ReplaySource::with_max_size`] at the configured frame size, so that no file
//! header can claim the memory. A file that cannot be decoded when its turn comes (corrupt,
//! truncated, larger than the cap) is skipped with an error that names it, and playback goes
//! on. A recording's `recording.json` must be of a format version this build reads; gaps in
//! its capture times are played at most [`ReplaySource::with_max_gap`] long. Decoding writes straight into the pooled frame when the
//! file is 8-bit RGB; other layouts are converted (the decoder allocates for those).

use endo_core::frame::Frame;
use endo_core::source::{Filled, FrameSource, Pacing, SourceError};
use image::{ImageDecoder, ImageReader};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// Plays the frames of a directory.
pub struct ReplaySource {
    name: String,
    files: Vec<PathBuf>,
    next: usize,
    looping: bool,
    fps: f64,
    max: (u32, u32),
    failed_in_a_row: usize,
    /// Recorded capture times (ns from the first frame), one per file, when playing a recording.
    times_ns: Option<Vec<u64>>,
    lockstep: bool,
    start: Option<std::time::Instant>,
    /// Added to recorded times after each loop, minus the time cut from long gaps.
    loop_offset_ns: i128,
    max_gap: Duration,
    stop: Option<Arc<AtomicBool>>,
}

/// Checks a recording's `recording.json`: its format and a version this build reads.
fn check_metadata(file: &Path) -> Result<(), SourceError> {
    let text = std::fs::read(file)
        .map_err(|e| SourceError::Fatal { input: file.display().to_string(), reason: format!("cannot read: {e}") })?;
    check_metadata_bytes(file, &text)
}

/// Checks the bytes of a recording's metadata (`file` names them in errors): JSON of at most
/// 64 KiB, with this build's `format` and `version`.
pub fn check_metadata_bytes(file: &Path, text: &[u8]) -> Result<(), SourceError> {
    let fatal = |reason: String| SourceError::Fatal { input: file.display().to_string(), reason };
    if text.len() > 64 << 10 {
        return Err(fatal("larger than 64 KiB; not recording metadata".into()));
    }
    let v: serde_json::Value = serde_json::from_slice(text).map_err(|e| fatal(format!("not JSON: {e}")))?;
    let format = v.get("format").and_then(|f| f.as_str());
    if format != Some(crate::record::RECORDING_FORMAT) {
        return Err(fatal(format!("`format` is {format:?}, not {:?}", crate::record::RECORDING_FORMAT)));
    }
    match v.get("version").and_then(serde_json::Value::as_u64) {
        Some(n) if n == u64::from(crate::record::RECORDING_VERSION) => Ok(()),
        Some(n) => {
            Err(fatal(format!("format version {n}; this endo-edge reads version {}", crate::record::RECORDING_VERSION)))
        }
        None => Err(fatal("no `version` number".into())),
    }
}

/// Reads a recording's `index.tsv`: files in recorded order with their capture times.
fn read_index(dir: &Path, index: &Path) -> Result<(Vec<PathBuf>, Vec<u64>), SourceError> {
    let fatal = |reason: String| SourceError::Fatal { input: index.display().to_string(), reason };
    let text = std::fs::read_to_string(index).map_err(|e| fatal(format!("cannot read: {e}")))?;
    parse_index(dir, index, &text)
}

/// Parses the text of a recording's index (`index`, in `dir`): the frame files in recorded
/// order with their capture times in ns. A torn last line is left out with a warning; any other
/// malformed line, an unsafe file name or a time going backwards is an error naming the line.
pub fn parse_index(dir: &Path, index: &Path, text: &str) -> Result<(Vec<PathBuf>, Vec<u64>), SourceError> {
    let fatal = |reason: String| SourceError::Fatal { input: index.display().to_string(), reason };
    let (mut files, mut times) = (Vec::new(), Vec::new());
    // A recording cut off by a crash or a power loss may end in a line written in part (the
    // writer writes each line at once): that one line is left out, with a warning.
    let torn = (!text.ends_with('\n')).then(|| text.lines().count().saturating_sub(1));
    for (n, line) in text.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        if torn == Some(n) && !complete_line(dir, line) {
            tracing::warn!(file = %index.display(), line = n + 1, "the last line is incomplete (the recording was cut off); left out");
            break;
        }
        let mut cols = line.split('\t');
        let (_seq, t, file) = (cols.next(), cols.next(), cols.next());
        let t: u64 = t
            .and_then(|t| t.trim().parse().ok())
            .ok_or_else(|| fatal(format!("line {}: expected `seq<TAB>t_capture_ns<TAB>file`", n + 1)))?;
        let file = file
            .map(str::trim)
            .filter(|f| !f.is_empty() && !f.contains("..") && !Path::new(f).is_absolute())
            .ok_or_else(|| fatal(format!("line {}: missing or unsafe file name", n + 1)))?;
        if times.last().is_some_and(|&last| t < last) {
            return Err(fatal(format!("line {}: capture time goes backwards", n + 1)));
        }
        files.push(dir.join(file));
        times.push(t);
    }
    Ok((files, times))
}

/// True when an index line has its three columns, a number in the second and a file of `dir`
/// in the third.
fn complete_line(dir: &Path, line: &str) -> bool {
    let cols: Vec<&str> = line.split('\t').collect();
    cols.len() == 3 && cols[1].trim().parse::<u64>().is_ok() && dir.join(cols[2].trim()).is_file()
}

fn is_frame_file(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

impl ReplaySource {
    /// Opens `dir`. Fails when it is missing, unreadable or holds no frame file with a readable
    /// header.
    pub fn open(dir: &Path, fps: f64, looping: bool) -> Result<Self, SourceError> {
        Self::open_with_timing(dir, fps, looping, true)
    }

    /// Opens `dir`; a recording plays at its recorded timing when `recorded_timing` is true,
    /// else at `fps` like a plain directory.
    pub fn open_with_timing(dir: &Path, fps: f64, looping: bool, recorded_timing: bool) -> Result<Self, SourceError> {
        let fatal = |reason: String| SourceError::Fatal { input: dir.display().to_string(), reason };
        let entries = std::fs::read_dir(dir).map_err(|e| fatal(format!("cannot read the directory: {e}")))?;
        let index = dir.join("index.tsv");
        let (files, times_ns) = if index.is_file() {
            let meta = dir.join("recording.json");
            if meta.exists() {
                check_metadata(&meta)?;
            }
            let (files, times) = read_index(dir, &index)?;
            (files, recorded_timing.then_some(times))
        } else {
            let mut files: Vec<PathBuf> =
                entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file() && is_frame_file(p)).collect();
            files.sort();
            (files, None)
        };
        if files.is_empty() {
            return Err(fatal("no .png, .jpg or .jpeg files".into()));
        }
        let mut max = (0, 0);
        for f in &files {
            if let Ok((w, h)) = image::image_dimensions(f)
                && w <= config::MAX_FRAME_SIDE
                && h <= config::MAX_FRAME_SIDE
            {
                max = (max.0.max(w), max.1.max(h));
            }
        }
        if max == (0, 0) {
            return Err(fatal(format!("none of its {} frame files has a readable header", files.len())));
        }
        Ok(Self {
            name: format!("replay:{}", dir.display()),
            files,
            next: 0,
            looping,
            fps,
            max,
            failed_in_a_row: 0,
            times_ns,
            lockstep: false,
            start: None,
            loop_offset_ns: 0,
            max_gap: Duration::from_secs(1),
            stop: None,
        })
    }

    /// Caps the frame size at `width × height` (the configured `source.width`/`height`): the
    /// pool is sized for no more, whatever a file header claims, and a larger frame is skipped
    /// with an error naming it.
    pub fn with_max_size(mut self, width: u32, height: u32) -> Self {
        self.max = (self.max.0.min(width), self.max.1.min(height));
        self
    }

    /// The longest wait between two frames of a recording at its recorded timing (`replay.max_gap_s`;
    /// default 1 s): a longer gap plays this long, with a warning.
    pub fn with_max_gap(mut self, gap: Duration) -> Self {
        self.max_gap = gap;
        self
    }

    /// Number of frame files found.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// True when the directory held no frame files (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    fn decode_into(&self, path: &Path, frame: &mut Frame) -> Result<(), String> {
        let reader = ImageReader::open(path)
            .map_err(|e| format!("cannot open: {e}"))?
            .with_guessed_format()
            .map_err(|e| format!("cannot read: {e}"))?;
        let decoder = reader.into_decoder().map_err(|e| format!("not a readable image: {e}"))?;
        let (w, h) = decoder.dimensions();
        if w > self.max.0 || h > self.max.1 {
            return Err(format!(
                "{w}x{h} is larger than the {}x{} the pool was sized for (source.width, source.height)",
                self.max.0, self.max.1
            ));
        }
        frame.raw.set_size(w, h).map_err(|e| format!("frame too large: {e}"))?;
        if decoder.color_type() == image::ColorType::Rgb8 {
            decoder
                .read_image(frame.raw.as_bytes_mut())
                .map_err(|e| format!("corrupt or truncated image data: {e}"))?;
        } else {
            let img = image::DynamicImage::from_decoder(decoder)
                .map_err(|e| format!("corrupt or truncated image data: {e}"))?
                .into_rgb8();
            frame.raw.as_bytes_mut().copy_from_slice(img.as_raw());
        }
        Ok(())
    }
}

impl FrameSource for ReplaySource {
    fn name(&self) -> &str {
        &self.name
    }

    fn max_frame_size(&self) -> (u32, u32) {
        self.max
    }

    fn pacing(&self) -> Pacing {
        if self.times_ns.is_some() { Pacing::Device } else { Pacing::Rate(self.fps) }
    }

    fn set_lockstep(&mut self, on: bool) {
        self.lockstep = on;
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(stop);
    }

    fn item_names(&self) -> Option<Vec<String>> {
        Some(
            self.files
                .iter()
                .map(|f| f.file_name().map_or_else(|| f.display().to_string(), |n| n.to_string_lossy().into_owned()))
                .collect(),
        )
    }

    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        if self.next >= self.files.len() {
            if !self.looping {
                return Ok(Filled::End);
            }
            if let Some(times) = &self.times_ns {
                // The next loop starts one mean frame interval after the last frame.
                let last = times.last().copied().unwrap_or(0);
                let step = if times.len() > 1 { last / (times.len() as u64 - 1) } else { (1e9 / self.fps) as u64 };
                self.loop_offset_ns += i128::from(last + step);
            }
            self.next = 0;
        }
        let i = self.next;
        self.next += 1;
        frame.source_item = u32::try_from(i).ok();
        frame.stamp.t_source_s = seq as f64 / self.fps;
        if let Some(times) = &self.times_ns {
            // Recorded gaps longer than `max_gap` are played `max_gap` long.
            if i > 0 {
                let gap = times[i].saturating_sub(times[i - 1]);
                let max = u64::try_from(self.max_gap.as_nanos()).unwrap_or(u64::MAX);
                if gap > max {
                    tracing::warn!(file = %self.files[i].display(), gap_s = gap as f64 * 1e-9, played_s = self.max_gap.as_secs_f64(), "gap in the recorded capture times; played shorter");
                    self.loop_offset_ns -= i128::from(gap - max);
                }
            }
            let t_ns = u64::try_from((i128::from(times[i]) + self.loop_offset_ns).max(0)).unwrap_or(u64::MAX);
            frame.stamp.t_source_s = t_ns as f64 * 1e-9;
            if !self.lockstep {
                let start = *self.start.get_or_insert_with(std::time::Instant::now);
                let due = start + Duration::from_nanos(t_ns);
                if !endo_core::source::sleep_unless_stopped(due, self.stop.as_deref()) {
                    return Ok(Filled::End);
                }
                frame.stamp.t_capture = due;
            }
        }
        let path = &self.files[i];
        match self.decode_into(path, frame) {
            Ok(()) => {
                self.failed_in_a_row = 0;
                Ok(Filled::Frame)
            }
            Err(reason) => {
                // Leave the slot in a defined state.
                let _ = frame.raw.set_size(0, 0);
                self.failed_in_a_row += 1;
                let input = path.display().to_string();
                if self.looping && self.failed_in_a_row > self.files.len() {
                    return Err(SourceError::Fatal {
                        input,
                        reason: format!("every frame file failed to decode; last: {reason}"),
                    });
                }
                Err(SourceError::Skipped { input, reason })
            }
        }
    }
}
