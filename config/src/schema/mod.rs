//! The schema: one struct per TOML table, in the order of the data flow. Defaults here mirror
//! `config/sim.toml`.

mod capture;
mod keyframes;
mod pipeline;
mod tracking;

pub use capture::*;
pub use keyframes::*;
pub use pipeline::*;
pub use tracking::*;

use serde::Deserialize;

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[device]`: identity of this appliance.
    pub device: DeviceConfig,
    /// `[source]`: where frames come from and how fast.
    pub source: SourceConfig,
    /// `[sim]`: the simulated endoscope, used when `source.kind = "sim"`.
    pub sim: SimConfig,
    /// `[replay]`: a directory of recorded frames, used when `source.kind = "replay"`.
    pub replay: ReplayConfig,
    /// `[v4l2]`: a live video device, used when `source.kind = "v4l2"`.
    pub v4l2: V4l2Config,
    /// `[stream]`: frames from another process, used when `source.kind = "stream"`.
    pub stream: StreamConfig,
    /// `[record]`: recording of the captured frames.
    pub record: RecordConfig,
    /// `[pipeline]`: pool, rings and scheduling mode.
    pub pipeline: PipelineConfig,
    /// `[preprocess]`: field-of-view crop and brightness normalisation.
    pub preprocess: PreprocessConfig,
    /// `[camera]`: intrinsics and lens distortion used by odometry.
    pub camera: CameraConfig,
    /// `[depth]`: where per-pixel depth comes from.
    pub depth: DepthConfig,
    /// `[odometry]`: features, matching, Kabsch + RANSAC, tracking loss and keyframes.
    pub odometry: OdometryConfig,
    /// `[enhancer]`: the resolution enhancer on the keyframe path.
    pub enhancer: EnhancerConfig,
    /// `[map]`: the bounded keyframe map.
    pub map: MapConfig,
    /// `[mesh]`: depth fusion into a voxel-block TSDF and mesh extraction.
    pub mesh: MeshConfig,
    /// `[stats]`: status output.
    pub stats: StatsConfig,
    /// `[publish]`: meshes, poses, status and keyframe images over zenoh.
    pub publish: PublishConfig,
    /// `[igtl]`: the OpenIGTLink server (3D Slicer, PLUS, navigation systems).
    pub igtl: IgtlConfig,
    /// `[ros2]`: ROS 2 topics over rmw_zenoh on the publisher's zenoh session.
    pub ros2: Ros2Config,
    /// `[viewer]`: the live 3D viewer the appliance serves to browsers.
    pub viewer: ViewerConfig,
    /// `[foxglove]`: the Foxglove WebSocket server (Foxglove, Lichtblick) and MCAP recording.
    pub foxglove: FoxgloveConfig,
    /// `[models]`: which model files the appliance loads.
    pub models: ModelsConfig,
    /// `[limits]`: resources the configuration may claim.
    pub limits: LimitsConfig,
}

impl Config {
    /// True when the OmDF-SR network refines keyframe textures in a thread of its own, off the
    /// real-time path (`enhancer.kind = "omdf-sr"`, `select = "keyframes"`, odometry and the map
    /// on); otherwise an enhancer runs in the frame pipeline, on the frames it selects.
    pub fn sr_in_background(&self) -> bool {
        self.enhancer.kind == EnhancerKind::OmdfSr
            && self.enhancer.select == EnhanceSelect::Keyframes
            && self.odometry.enabled
            && self.map.enabled
    }
}

/// `[igtl]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IgtlConfig {
    /// Serve OpenIGTLink while `endo-edge run` runs: the camera pose as `TRANSFORM`, the map's
    /// chunks as `POLYDATA`, keyframes as `IMAGE`, health as `STATUS`
    /// (`docs/or-integration.md`). Default false.
    pub enabled: bool,
    /// Address and port to listen on. OpenIGTLink has no encryption: an address other than
    /// loopback needs `allow_plaintext = true`. Port 0 picks a free one (logged). Default
    /// `"127.0.0.1:18944"`, the port 3D Slicer's OpenIGTLinkIF connects to.
    pub listen: String,
    /// Most clients connected at once, 1 to 64; one more is refused and logged. Default 8.
    pub max_clients: usize,
    /// Chunk versions waiting per client, 16 to 65,536 (a newer version replaces a waiting
    /// one; beyond this the client is sent the whole map again once it catches up, counted
    /// as dropped). Default 4096.
    pub queue: usize,
    /// Seconds a client may read nothing while messages wait before it is disconnected (and
    /// logged), 0.5 to 600. Default 5.
    pub client_timeout_s: f64,
    /// Send each keyframe's image as `IMAGE`. Default true.
    pub images: bool,
    /// Distance in millimetres in front of the camera at which keyframe images are placed,
    /// 1 to 1000. Default 50.
    pub image_distance_mm: f64,
    /// Allow `listen` beyond loopback (anyone on that network could then read the video and
    /// the map); it starts with a warning. Default false.
    pub allow_plaintext: bool,
}

impl Default for IgtlConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: "127.0.0.1:18944".into(),
            max_clients: 8,
            queue: 4096,
            client_timeout_s: 5.0,
            images: true,
            image_distance_mm: 50.0,
            allow_plaintext: false,
        }
    }
}

/// `[ros2]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2Config {
    /// Publish ROS 2 topics through the zenoh publisher's session as rmw_zenoh does, so that
    /// `ros2 topic echo` and RViz2 on an `rmw_zenoh_cpp` machine see them: `pose`, `/tf`,
    /// `keyframe/image/compressed`, `mesh` and `status` (`docs/or-integration.md`). Needs
    /// `[publish]`. Default false.
    pub enabled: bool,
    /// ROS domain id, 0 to 232 (`ROS_DOMAIN_ID`). Default 0.
    pub domain_id: u32,
    /// The node's namespace; relative topic names are resolved in it. Default `"/endo"`.
    pub namespace: String,
    /// The node's name. Default `"endo_edge"`.
    pub node: String,
    /// The ROS 2 distribution whose message definitions and type hashes are used: `"jazzy"`
    /// or `"kilted"` (identical for these messages). Default `"jazzy"`.
    pub distribution: String,
    /// Poses (and transforms) waiting to be sent, at most; the oldest is dropped (counted).
    /// Default 64.
    pub pose_queue: usize,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Self {
            enabled: false,
            domain_id: 0,
            namespace: "/endo".into(),
            node: "endo_edge".into(),
            distribution: "jazzy".into(),
            pose_queue: 64,
        }
    }
}

/// `[viewer]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewerConfig {
    /// Serve the live 3D viewer while `endo-edge run` runs: one page (the textured mesh, the
    /// camera's trajectory and frustum, the newest keyframe, a status panel) and its WebSocket
    /// (`docs/viewer.md`). Default false.
    pub enabled: bool,
    /// Address and port to listen on. Beyond loopback it needs TLS (`tls_cert` and `tls_key`)
    /// or `allow_plaintext = true`. Port 0 picks a free one (printed). Default
    /// `"127.0.0.1:8080"`.
    pub listen: String,
    /// Pages connected at once, 1 to 64; one more is refused with HTTP 503 (counted). Default 8.
    pub max_clients: usize,
    /// Seconds a page may take to accept one message before it is disconnected (and logged),
    /// 0.5 to 600. Default 5.
    pub client_timeout_s: f64,
    /// PEM file of the server's certificate chain; with `tls_key`, the viewer serves HTTPS
    /// and WSS only. Empty: plain HTTP. Default empty.
    pub tls_cert: std::path::PathBuf,
    /// PEM file of the certificate's private key. Default empty.
    pub tls_key: std::path::PathBuf,
    /// Allow plain HTTP beyond loopback (anyone on that network could then watch the video and
    /// the map); it starts with a warning. Default false.
    pub allow_plaintext: bool,
}

impl Default for ViewerConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: "127.0.0.1:8080".into(),
            max_clients: 8,
            client_timeout_s: 5.0,
            tls_cert: Default::default(),
            tls_key: Default::default(),
            allow_plaintext: false,
        }
    }
}

/// `[foxglove]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FoxgloveConfig {
    /// Serve the Foxglove WebSocket protocol (Foxglove, Lichtblick): the map as
    /// `foxglove.SceneUpdate`, the camera as `foxglove.FrameTransform`, keyframes as
    /// `foxglove.CompressedImage`, and the status (`docs/viewer.md`). Default false.
    pub enabled: bool,
    /// Address and port to listen on; beyond loopback it needs `allow_plaintext = true` (the
    /// protocol is served without TLS). Port 0 picks a free one (printed). Default
    /// `"127.0.0.1:8765"`, Foxglove's default.
    pub listen: String,
    /// Also record the same channels to this MCAP file (Foxglove and Lichtblick open it).
    /// Empty: no recording. Default empty.
    pub mcap: std::path::PathBuf,
    /// Allow `listen` beyond loopback; it starts with a warning. Default false.
    pub allow_plaintext: bool,
}

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self { enabled: false, listen: "127.0.0.1:8765".into(), mcap: Default::default(), allow_plaintext: false }
    }
}

/// `[models]`
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsConfig {
    /// Load model files that no `MANIFEST.toml` lists (your own exports), with a warning. When
    /// false, `endo-edge run` refuses them: only files whose checksum a manifest vouches for
    /// reach the live path. Default false.
    pub allow_unlisted: bool,
}

/// `[limits]`
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// The most memory, in MiB, that the configuration may need (frame pool, keyframe map,
    /// mesh volume, models; see `endo-edge check-config`), 0 to 16,777,216. A configuration
    /// estimated to need more is refused at `check-config` and at start, naming the keys that
    /// drive it. 0: half of the machine's memory. Default 0.
    pub max_memory_mib: u64,
}

/// `[device]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceConfig {
    /// Name of this tower on the network; letters, digits, `-` and `_`. Default `"tower-1"`.
    pub name: String,
}

impl Default for DeviceConfig {
    fn default() -> Self {
        Self { name: "tower-1".into() }
    }
}

/// `[stats]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StatsConfig {
    /// Seconds between status lines, 0.1 to 3600. Default 2.
    pub status_interval_s: f64,
}

impl Default for StatsConfig {
    fn default() -> Self {
        Self { status_interval_s: 2.0 }
    }
}

/// `[publish]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PublishConfig {
    /// Publish over zenoh while `endo-edge run` runs. Default true.
    pub enabled: bool,
    /// A zenoh configuration file (JSON5, zenoh's own format), relative to the working
    /// directory like every path here. Empty: the built-in peer that listens on
    /// `tcp/127.0.0.1:7447` only, with multicast scouting off (the same as
    /// `config/zenoh/peer-loopback.json5`). Default empty.
    pub zenoh_config: std::path::PathBuf,
    /// Poses waiting to be sent, 1 to 4096 (`MAX_PUBLISH_QUEUE`); when full the oldest is
    /// dropped and counted. (Mesh chunks wait in a queue with one place per chunk the volume
    /// can hold, `mesh.max_blocks`, where a newer version replaces a waiting one.)
    /// Default 64.
    pub pose_queue: usize,
    /// Publish each keyframe's image as JPEG. Default true.
    pub keyframe_images: bool,
    /// JPEG quality of keyframe images, 1 to 100. Default 85.
    pub jpeg_quality: u8,
    /// Seconds between status messages, 0.1 to 60. Default 1.
    pub status_interval_s: f64,
    /// Allow the zenoh configuration to listen on an address other than loopback without TLS
    /// (anyone on that network could then read the video and the map). When false such a
    /// configuration is refused at start; when true it starts with a warning. Default false.
    pub allow_plaintext: bool,
}

impl Default for PublishConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            zenoh_config: std::path::PathBuf::new(),
            pose_queue: 64,
            keyframe_images: true,
            jpeg_quality: 85,
            status_interval_s: 1.0,
            allow_plaintext: false,
        }
    }
}
