//! Frame sources of endo-edge: V4L2 capture, pixel-format conversion, replay of frame folders and
//! recordings, and recording.
//!
//! - [`v4l2`] (feature `v4l2`): live capture from a device with mmap streaming, reopened when it
//!   goes away.
//! - [`convert`]: YUYV, NV12, RGB24 and MJPEG to RGB8, straight into the pooled frame.
//! - [`replay`]: a folder of PNG/JPEG frames, or a recording, at the recorded timing or a rate.
//! - [`record`]: a source wrapper that writes every captured frame within a disk budget.
//! - [`stream`] (Unix): frames from another process over a Unix socket (`endo-edge hil-sim`).
//!
//! Every source implements [`endo_core::source::FrameSource`].
#![forbid(unsafe_code)]

pub mod convert;
pub mod record;
pub mod replay;
#[cfg(target_os = "linux")]
pub mod stream;
#[cfg(feature = "v4l2")]
pub mod v4l2;

pub use record::{RecordCounters, RecordFormat, RecordOptions, RecordingSource};
pub use replay::ReplaySource;
