//! Where frames come from: `[source]`, `[sim]`, `[replay]`, `[record]`, `[v4l2]`.

use serde::Deserialize;
use std::path::PathBuf;

/// Which source feeds the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceKind {
    /// The hil-sim simulated endoscope.
    Sim,
    /// A directory of PNG/JPEG frames.
    Replay,
    /// A V4L2 video device.
    V4l2,
    /// Frames from another process on this machine over a Unix socket (`endo-edge hil-sim
    /// --socket PATH`, or any producer of the frame stream: docs/frame-stream.md).
    Stream,
}

/// `[source]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// `sim`, `replay` or `v4l2`. Default `sim`.
    pub kind: SourceKind,
    /// Frame rate in frames per second, 1 to 240. Default 30. In real-time mode the source is
    /// paced at this rate; in lockstep mode it sets the simulated clock only.
    pub fps: f64,
    /// Frame width in pixels, 64 to 4096 (sim and v4l2). Default 640.
    pub width: u32,
    /// Frame height in pixels, 64 to 4096 (sim and v4l2). Default 480.
    pub height: u32,
}

impl Default for SourceConfig {
    fn default() -> Self {
        Self { kind: SourceKind::Sim, fps: 30.0, width: 640, height: 480 }
    }
}

/// Named camera motion profiles of the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MotionProfile {
    /// A slow sweep across the cavity wall.
    SlowSurvey,
    /// Fast side-to-side panning.
    FastPan,
    /// Advancing towards the tissue and back.
    PushIn,
    /// A nearly still scope with physiological hand tremor.
    Tremor,
}

impl MotionProfile {
    /// Every profile, in documentation order.
    pub const ALL: [MotionProfile; 4] = [Self::SlowSurvey, Self::FastPan, Self::PushIn, Self::Tremor];

    /// The profile's name as written in the config and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::SlowSurvey => "slow-survey",
            Self::FastPan => "fast-pan",
            Self::PushIn => "push-in",
            Self::Tremor => "tremor",
        }
    }
}

impl std::str::FromStr for MotionProfile {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown motion profile `{s}`; allowed: {}", Self::ALL.map(|p| p.name()).join(", ")))
    }
}

/// How the simulated scene looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SimLook {
    /// One pink cavity wall with drawn vessels and a stapler with a coloured cartridge: the look
    /// every simulator figure before the surgical look was measured on.
    Classic,
    /// Surgery: several organs (liver, gallbladder, fat, bowel) with their own geometry and
    /// materials in a cavity whose depth spans about 20 to 200 mm, vessels under the surface,
    /// metal instruments (a stapler or a grasper), and the look randomised per seed (colours,
    /// light power, gloss, noise), so a network trained on many seeds does not learn one look.
    Surgical,
}

impl SimLook {
    /// The look's name as written in the config and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Classic => "classic",
            Self::Surgical => "surgical",
        }
    }
}

/// `[sim]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Seed of the scene and of the motion; the same seed renders the same frames. Default 7.
    pub seed: u64,
    /// Camera motion profile. Default `slow-survey`.
    pub profile: MotionProfile,
    /// Horizontal field of view of the simulated lens in degrees, 30 to 120. Default 70.
    pub hfov_deg: f64,
    /// Slow breathing deformation of the cavity wall. Default true.
    pub breathing: bool,
    /// Standard deviation of sensor noise in 8-bit levels, 0 to 20. Default 2.
    pub noise_sigma: f64,
    /// Radius of the circular field of view as a fraction of the image height, 0.3 to 1.0.
    /// Default 0.55 (the circle is clipped slightly at the top and bottom).
    pub fov_radius: f64,
    /// Render the surgical tool in view. Default true.
    pub tool: bool,
    /// The tool moves: it slides back along its shaft towards the edge of the view and in again,
    /// and pivots about where it enters the cavity (periods and phases per seed). Default false:
    /// held still, a rigid part of the scene (anchored odometry needs that).
    pub tool_moves: bool,
    /// Threads that render each frame, 1 to 16 (blocks of 16 rows, each taken by whichever
    /// thread is free). Default 2.
    pub render_threads: u32,
    /// Light every surface evenly, without the lens light's falloff, shading and highlights
    /// and without vignetting, so a surface point looks the same from every pose (texture experiments:
    /// `mesh-eval --views`). Default false: the endoscope's light.
    pub flat_light: bool,
    /// `classic` or `surgical` (see [`SimLook`]). Default `classic`.
    pub look: SimLook,
    /// Surgical look only: density of surgical smoke, 0 (none) to 1 (dense); the haze grows with
    /// distance and scatters the lens light back. Default 0.
    pub smoke: f64,
    /// Surgical look only: share of the tissue covered by blood, 0 to 0.5 (dark, glossy
    /// patches). Default 0.
    pub blood: f64,
    /// Radial lens distortion k1 of the simulated lens (OpenCV's model, on normalised image
    /// coordinates), -0.5 to 0.5; negative is barrel distortion, as in endoscopes. The frames
    /// carry it with their intrinsics, so `camera.intrinsics = "source"` undistorts with it.
    /// Default 0 (a pinhole).
    pub lens_k1: f64,
    /// Radial lens distortion k2, -0.5 to 0.5. Default 0.
    pub lens_k2: f64,
    /// Motion blur: the share of the frame interval the shutter is open, 0 to 1, sampled at 5
    /// poses along the camera's path (so it costs 5 renders a frame). Native frames only; the
    /// 2× and 4× views stay sharp, like their noise-free ground truth. Depth, mask and pose are
    /// the frame's own instant, the middle of the exposure. Default 0 (an instant exposure).
    pub motion_blur: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            profile: MotionProfile::SlowSurvey,
            hfov_deg: 70.0,
            breathing: true,
            noise_sigma: 2.0,
            fov_radius: 0.55,
            tool: true,
            tool_moves: false,
            render_threads: 2,
            flat_light: false,
            look: SimLook::Classic,
            smoke: 0.0,
            blood: 0.0,
            lens_k1: 0.0,
            lens_k2: 0.0,
            motion_blur: 0.0,
        }
    }
}

/// `[replay]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Directory of `.png` / `.jpg` / `.jpeg` frames, played in file-name order. Relative paths
    /// are taken from the working directory. Required when `source.kind = "replay"`.
    pub dir: Option<PathBuf>,
    /// Start again from the first frame after the last. Default false.
    #[serde(rename = "loop")]
    pub looping: bool,
    /// For a recording (a directory with `index.tsv`): `recorded` plays at the recorded capture
    /// times, `fps` at `source.fps`. Plain directories always play at `source.fps`. Lockstep
    /// mode plays as fast as the stages allow. Default `recorded`.
    pub timing: ReplayTiming,
    /// For a recording played at its recorded timing: the longest wait between two frames, in
    /// seconds, 0.01 to 60. A longer gap in the recorded capture times (the recording was
    /// paused, or the clock jumped) is played as this long, with a warning. Default 1.
    pub max_gap_s: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self { dir: None, looping: false, timing: ReplayTiming::Recorded, max_gap_s: 1.0 }
    }
}

/// How a recording is paced on replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReplayTiming {
    /// At the recorded capture times.
    #[default]
    Recorded,
    /// At `source.fps`.
    Fps,
}

/// How recorded frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RecordFormatConfig {
    /// Lossless PNG.
    #[default]
    Png,
    /// The device's MJPEG frames as delivered (PNG for sources without compressed frames).
    AsDelivered,
}

/// `[record]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// Record every captured frame. Default false.
    pub enabled: bool,
    /// Directory of the recording; created, and must not already hold one. Default
    /// `recordings/latest`.
    pub dir: PathBuf,
    /// Disk budget in MiB, 1 to 10,000,000; frames past it are not recorded. Default 4096.
    pub budget_mib: u64,
    /// `png` (lossless) or `as-delivered`. Default `png`.
    pub format: RecordFormatConfig,
    /// Seconds between flushes of the recording to the disk (`fsync` of the frames written
    /// since and of the index), 0.1 to 3600; at most this much is lost in a power cut. The
    /// index is also flushed when the recording closes. Default 5.
    pub sync_interval_s: f64,
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            dir: PathBuf::from("recordings/latest"),
            budget_mib: 4096,
            format: RecordFormatConfig::Png,
            sync_interval_s: 5.0,
        }
    }
}

/// Pixel formats a V4L2 device may deliver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// Packed YUV 4:2:2.
    Yuyv,
    /// Motion JPEG.
    Mjpeg,
    /// Packed 8-bit RGB.
    Rgb24,
    /// Planar Y with interleaved UV at half resolution.
    Nv12,
}

/// `[v4l2]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct V4l2Config {
    /// Device node. Default `/dev/video0`.
    pub device: PathBuf,
    /// Requested pixel format. Default `yuyv`.
    pub pixel_format: PixelFormat,
    /// Number of mmap streaming buffers, 4 to 32. Default 4.
    pub buffers: u32,
    /// Exposure (V4L2 `exposure_absolute`, device units) to set at start, where the device has
    /// the control; absent: leave the device's setting.
    pub exposure: Option<i64>,
    /// Gain (V4L2 `gain`, device units) to set at start, where the device has the control;
    /// absent: leave the device's setting.
    pub gain: Option<i64>,
    /// Longest wait for a frame in milliseconds, 50 to 60,000; a device that delivers nothing
    /// for this long is reported as stalled and reopened. Default 1000.
    pub timeout_ms: u32,
}

/// `[stream]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StreamConfig {
    /// The producer's Unix socket. Default `/run/endo-edge/hil-sim.sock`.
    pub socket: PathBuf,
    /// How long to keep trying to connect at start, 0 to 600 s (the producer may start
    /// later). Default 10.
    pub connect_timeout_s: f64,
    /// Longest wait for a frame in milliseconds, 50 to 60,000; a producer that sends nothing
    /// for this long stops the run with an error naming the socket. Default 2000.
    pub timeout_ms: u32,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self { socket: PathBuf::from("/run/endo-edge/hil-sim.sock"), connect_timeout_s: 10.0, timeout_ms: 2000 }
    }
}

impl Default for V4l2Config {
    fn default() -> Self {
        Self {
            device: PathBuf::from("/dev/video0"),
            pixel_format: PixelFormat::Yuyv,
            buffers: 4,
            exposure: None,
            gain: None,
            timeout_ms: 1000,
        }
    }
}
