//! `run --poses-out FILE`: the tracked pose of every frame that reached the end of the pipeline,
//! in the TUM trajectory format (README.md, "Odometry").
//!
//! One line per frame: `frame tx ty tz qx qy qz qw`, `world_from_camera` with the translation in
//! metres (TUM's unit; the map's millimetres / 1000) and the rotation as a unit quaternion. The
//! first column is the frame's file name for a replay and its sequence number for any other
//! source. A frame without a pose is a comment line, `# <frame> lost` (or `not-run` where the
//! tracker did not look at it), so that TUM readers skip it and the file still says which frames were not tracked. The world is the
//! first tracked frame's camera; a new track segment after a loss starts at the last pose, so
//! every pose of a run is in that one world.

use endo_core::frame::{Frame, TrackState};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// What was written, for the final report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PosesReport {
    /// Lines with a pose.
    pub tracked: u64,
    /// Comment lines for frames without a pose.
    pub untracked: u64,
}

struct Inner {
    path: PathBuf,
    out: BufWriter<File>,
    names: Option<Vec<String>>,
    report: PosesReport,
    error: Option<std::io::Error>,
    line: String,
}

/// The writer, shared between the pipeline's last stage (its sink) and the end of the run.
#[derive(Clone)]
pub struct PoseWriter {
    inner: Arc<Mutex<Inner>>,
}

impl PoseWriter {
    /// Creates `path` (an existing file is replaced) and writes the header. `names` are the
    /// source's item names ([`endo_core::source::FrameSource::item_names`]).
    pub fn create(path: &Path, names: Option<Vec<String>>) -> anyhow::Result<Self> {
        let file =
            File::create(path).map_err(|e| anyhow::anyhow!("--poses-out {}: cannot create: {e}", path.display()))?;
        let mut out = BufWriter::with_capacity(64 << 10, file);
        let first = if names.is_some() { "file name" } else { "sequence number" };
        writeln!(
            out,
            "# endo-edge poses, TUM format: frame tx ty tz qx qy qz qw (world_from_camera, metres)\n\
             # frame = the frame's {first}; frames without a pose: \"# <frame> lost\" or \"# <frame> not-run\""
        )
        .map_err(|e| anyhow::anyhow!("--poses-out {}: cannot write: {e}", path.display()))?;
        let inner = Inner {
            path: path.to_path_buf(),
            out,
            names,
            report: PosesReport::default(),
            error: None,
            line: String::with_capacity(160),
        };
        Ok(Self { inner: Arc::new(Mutex::new(inner)) })
    }

    /// The sink for the pipeline's last stage: one line per frame.
    pub fn sink(&self) -> endo_core::runner::Sink {
        let inner = Arc::clone(&self.inner);
        Box::new(move |frame: &Frame| {
            if let Ok(mut w) = inner.lock() {
                w.write(frame);
            }
        })
    }

    /// Flushes the file; an error names it (a full disk, for example).
    pub fn finish(self) -> anyhow::Result<PosesReport> {
        let mut w = self.inner.lock().map_err(|_| anyhow::anyhow!("--poses-out: the writer panicked"))?;
        let path = w.path.clone();
        if let Some(e) = w.error.take() {
            anyhow::bail!("--poses-out {}: cannot write: {e}", path.display());
        }
        w.out.flush().map_err(|e| anyhow::anyhow!("--poses-out {}: cannot write: {e}", path.display()))?;
        Ok(w.report)
    }
}

impl Inner {
    fn write(&mut self, frame: &Frame) {
        if self.error.is_some() {
            return;
        }
        use std::fmt::Write as _;
        let line = &mut self.line;
        line.clear();
        let name = frame.source_item.and_then(|i| self.names.as_ref().and_then(|n| n.get(i as usize)));
        let p = &frame.pose;
        let tracked = matches!(p.state, TrackState::Initialised | TrackState::Tracking);
        if !tracked {
            line.push_str("# ");
        }
        // Writing to a String cannot fail.
        let _ = match name {
            Some(n) => write!(line, "{n}"),
            None => write!(line, "{}", frame.stamp.seq),
        };
        if tracked {
            let t = p.world_from_camera.translation.vector / 1000.0;
            let q = p.world_from_camera.rotation.quaternion();
            let _ = write!(line, " {:.7} {:.7} {:.7} {:.9} {:.9} {:.9} {:.9}", t.x, t.y, t.z, q.i, q.j, q.k, q.w);
            self.report.tracked += 1;
        } else {
            line.push(' ');
            line.push_str(p.state.name());
            self.report.untracked += 1;
        }
        line.push('\n');
        if let Err(e) = self.out.write_all(line.as_bytes()) {
            self.error = Some(e);
        }
    }
}

impl std::fmt::Display for PosesReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} poses, {} frames without one", self.tracked, self.untracked)
    }
}
