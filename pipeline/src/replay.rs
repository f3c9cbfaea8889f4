//! Replay of a directory of PNG/JPEG frames, in file-name order.
//!
//! Frame sizes are read from the file headers at start so the pool can be sized; a file that
//! cannot be decoded when its turn comes (corrupt, truncated, too large) is skipped with an error
//! that names it, and playback goes on. Decoding writes straight into the pooled frame when the
//! file is 8-bit RGB; other layouts are converted (the decoder allocates for those).

use crate::frame::Frame;
use crate::source::{FrameSource, Filled, Pacing, SourceError};
use image::{ImageDecoder, ImageReader};
use std::path::{Path, PathBuf};

/// Plays the frames of a directory.
pub struct ReplaySource {
    name: String,
    files: Vec<PathBuf>,
    next: usize,
    looping: bool,
    fps: f64,
    max: (u32, u32),
    failed_in_a_row: usize,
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
        let fatal = |reason: String| SourceError::Fatal { input: dir.display().to_string(), reason };
        let entries = std::fs::read_dir(dir).map_err(|e| fatal(format!("cannot read the directory: {e}")))?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && is_frame_file(p))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(fatal("no .png, .jpg or .jpeg files".into()));
        }
        let mut max = (0, 0);
        for f in &files {
            if let Ok((w, h)) = image::image_dimensions(f) {
                if w <= config::MAX_FRAME_SIDE && h <= config::MAX_FRAME_SIDE {
                    max = (max.0.max(w), max.1.max(h));
                }
            }
        }
        if max == (0, 0) {
            return Err(fatal(format!("none of its {} frame files has a readable header", files.len())));
        }
        Ok(Self { name: format!("replay:{}", dir.display()), files, next: 0, looping, fps, max, failed_in_a_row: 0 })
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
        Pacing::Rate(self.fps)
    }

    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        if self.next >= self.files.len() {
            if !self.looping {
                return Ok(Filled::End);
            }
            self.next = 0;
        }
        let i = self.next;
        self.next += 1;
        frame.t_source_s = seq as f64 / self.fps;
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
