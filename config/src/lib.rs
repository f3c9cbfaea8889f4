//! The typed schema of endo-edge's one TOML configuration file, with defaults and validation.
//!
//! Every key has a documented default (the `Default` impls below mirror `config/sim.toml`), unknown
//! keys are rejected, and every number is checked against its allowed range. Errors name the file,
//! the key and what is allowed:
//!
//! ```
//! let err = config::Config::from_toml_str("demo.toml", "[source]\nfps = 0\n").unwrap_err();
//! assert_eq!(
//!     err.to_string(),
//!     "demo.toml: key `source.fps` = 0 is out of range; allowed: 1 to 240"
//! );
//! ```
#![forbid(unsafe_code)]

mod error;
pub mod memory;
mod schema;
mod validate;

pub use error::{ConfigError, ConfigResult};
pub use schema::*;

use std::path::Path;

/// Compile-time maximum of `pipeline.pool_frames`: the frame pool never holds more slots.
pub const MAX_POOL_FRAMES: usize = 64;
/// Compile-time maximum capacity of any ring between stages.
pub const MAX_RING_CAPACITY: usize = 64;
/// Largest frame width and height any source may deliver.
pub const MAX_FRAME_SIDE: u32 = 4096;
/// Most keypoints odometry keeps per frame (`odometry.max_features`).
pub const MAX_FEATURES: usize = 2048;
/// Most keyframes the map holds (`map.capacity`).
pub const MAX_KEYFRAMES: usize = 128;
/// Most voxel blocks the mesh volume holds (`mesh.max_blocks`).
pub const MAX_BLOCKS: usize = 65_536;
/// Most poses waiting for the network (`publish.pose_queue`).
pub const MAX_PUBLISH_QUEUE: usize = 4096;
/// Largest configuration file read: the commented default is about 12 KiB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// True when `name` may name a device (`device.name`) and so a folder and a key-expression
/// chunk: 1 to 64 letters, digits, `-` and `_`. Whatever comes from the network is checked
/// against the same rule before it names anything on disk.
pub fn is_device_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl Config {
    /// Reads, parses and validates the configuration file at `path`.
    pub fn load(path: impl AsRef<Path>) -> ConfigResult<Self> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let read = |error| ConfigError::Read { file: file.clone(), error };
        // Bounded, so that a device node or a huge file cannot take the memory.
        let mut text = String::new();
        std::io::Read::read_to_string(
            &mut std::io::Read::take(std::fs::File::open(path).map_err(read)?, MAX_CONFIG_BYTES + 1),
            &mut text,
        )
        .map_err(read)?;
        if text.len() as u64 > MAX_CONFIG_BYTES {
            return Err(ConfigError::TooLarge { file, limit: MAX_CONFIG_BYTES });
        }
        Self::from_toml_str(&file, &text)
    }

    /// Parses and validates configuration text; `file` names it in error messages.
    pub fn from_toml_str(file: &str, text: &str) -> ConfigResult<Self> {
        let de = toml::Deserializer::new(text);
        let cfg: Config = serde_path_to_error::deserialize(de).map_err(|e| error::parse_error(file, text, e))?;
        validate::validate(&cfg).map_err(|v| v.into_error(file))?;
        cfg.check_memory(file, memory::machine_memory())?;
        Ok(cfg)
    }

    /// The memory this configuration needs, refused when over `limits.max_memory_mib` (or,
    /// when that is 0, half of `machine` bytes); `file` names it in the error.
    pub fn check_memory(&self, file: &str, machine: Option<u64>) -> ConfigResult<memory::Estimate> {
        let estimate = memory::estimate(self);
        match memory::limit_mib(self, machine) {
            Some(limit_mib) if estimate.total_mib() > limit_mib => Err(ConfigError::Memory {
                file: file.to_string(),
                estimate,
                limit_mib,
                from_machine: self.limits.max_memory_mib == 0,
            }),
            _ => Ok(estimate),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        match Config::from_toml_str("t.toml", text) {
            Ok(_) => panic!("expected an error for {text:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn empty_file_gives_documented_defaults() {
        let cfg = Config::from_toml_str("t.toml", "").expect("defaults are valid");
        assert_eq!(cfg, Config::default());
        assert_eq!(cfg.source.kind, SourceKind::Sim);
        assert_eq!(cfg.source.fps, 30.0);
        assert_eq!(cfg.enhancer.kind, EnhancerKind::Bicubic);
    }

    #[test]
    fn a_field_of_view_becomes_the_pinhole_of_the_frames_size() {
        let cfg = Config::from_toml_str("t.toml", "[camera]\nintrinsics = \"fov\"\nhfov_deg = 90.0\n").expect("valid");
        let c = cfg.camera.resolve(1280, 720);
        assert_eq!(c.intrinsics, IntrinsicsSource::Config);
        assert!((c.fx - 640.0).abs() < 1e-9 && (c.fy - 640.0).abs() < 1e-9, "{c:?}");
        assert!((c.cx - 639.5).abs() < 1e-12 && (c.cy - 359.5).abs() < 1e-12, "{c:?}");
        // The simulator's 70-degree lens at 640 x 480 (its sim-export intrinsics).
        let c = Config::from_toml_str("t.toml", "[camera]\nintrinsics = \"fov\"\n")
            .expect("valid")
            .camera
            .resolve(640, 480);
        assert!((c.fx - 457.007_362_157_476_7).abs() < 1e-6, "{c:?}");
        // `config` and `source` are left alone.
        assert_eq!(Config::default().camera.resolve(640, 480), Config::default().camera);
        let e = err("[camera]\nintrinsics = \"fov\"\nhfov_deg = 200.0\n");
        assert!(e.contains("`camera.hfov_deg`") && e.contains("10 to 170"), "{e}");
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let e = err("[source]\nfps = 30\nframerate = 30\n");
        assert!(e.starts_with("t.toml: line 3"), "{e}");
        assert!(e.contains("`source.framerate`"), "{e}");
        assert!(e.contains("unknown key"), "{e}");
    }

    #[test]
    fn ros2_names_domain_and_distribution_are_checked() {
        let ok =
            Config::from_toml_str("t.toml", "[ros2]\nenabled = true\nnamespace = \"/\"\ndistribution = \"kilted\"\n");
        assert!(ok.is_ok(), "{ok:?}");
        assert!(Config::from_toml_str("t.toml", "[ros2]\nnamespace = \"/or_1/endo\"\n").is_ok());
        for ns in ["endo", "/endo/", "//endo", "/1endo", "/en-do"] {
            let e = err(&format!("[ros2]\nnamespace = \"{ns}\"\n"));
            assert!(e.contains("ros2.namespace"), "{e}");
        }
        for node in ["", "endo-edge", "9node", "a/b"] {
            let e = err(&format!("[ros2]\nnode = \"{node}\"\n"));
            assert!(e.contains("ros2.node"), "{e}");
        }
        assert!(err("[ros2]\ndomain_id = 233\n").contains("ros2.domain_id"));
        let e = err("[ros2]\ndistribution = \"humble\"\n");
        assert!(e.contains("ros2.distribution") && e.contains("no type hashes"), "{e}");
        let e = err("[publish]\nenabled = false\n[ros2]\nenabled = true\n");
        assert!(e.contains("ros2.enabled"), "{e}");
    }

    #[test]
    fn viewer_and_foxglove_addresses_and_tls_pair_are_checked() {
        assert!(Config::from_toml_str("t.toml", "[viewer]\nenabled = true\nlisten = \"[::1]:0\"\n").is_ok());
        let e = err("[viewer]\nlisten = \"localhost\"\n");
        assert!(e.contains("viewer.listen") && e.contains("127.0.0.1:8080"), "{e}");
        assert!(err("[viewer]\nmax_clients = 0\n").contains("viewer.max_clients"));
        assert!(err("[viewer]\nclient_timeout_s = 0.1\n").contains("viewer.client_timeout_s"));
        let e = err("[viewer]\ntls_cert = \"cert.pem\"\n");
        assert!(e.contains("viewer.tls_cert") && e.contains("viewer.tls_key"), "{e}");
        assert!(err("[foxglove]\nlisten = \"8765\"\n").contains("foxglove.listen"));
    }

    #[test]
    fn unknown_table_is_named() {
        let e = err("[sourse]\nfps = 30\n");
        assert!(e.contains("`sourse`"), "{e}");
    }

    #[test]
    fn wrong_type_names_key_and_expected_type() {
        let e = err("[pipeline]\npool_frames = \"eight\"\n");
        assert!(e.contains("line 2"), "{e}");
        assert!(e.contains("`pipeline.pool_frames`"), "{e}");
        assert!(e.ends_with("expected a whole number"), "{e}");
    }

    #[test]
    fn bad_enum_lists_allowed_values() {
        let e = err("[sim]\nprofile = \"spin\"\n");
        assert!(e.contains("`sim.profile`"), "{e}");
        assert!(e.contains("slow-survey"), "{e}");
    }

    #[test]
    fn surgical_look_and_its_options_are_checked() {
        let cfg =
            Config::from_toml_str("t.toml", "[sim]\nlook = \"surgical\"\nsmoke = 0.4\nblood = 0.2\n").expect("valid");
        assert_eq!(cfg.sim.look, SimLook::Surgical);
        let e = err("[sim]\nlook = \"photoreal\"\n");
        assert!(e.contains("`sim.look`") && e.contains("classic") && e.contains("surgical"), "{e}");
        assert_eq!(err("[sim]\nsmoke = 1.5\n"), "t.toml: key `sim.smoke` = 1.5 is out of range; allowed: 0 to 1");
        assert!(err("[sim]\nblood = 0.6\n").contains("`sim.blood` = 0.6"));
        let cfg = Config::from_toml_str("t.toml", "[sim]\nlens_k1 = -0.3\nlens_k2 = 0.05\n").expect("valid");
        assert_eq!((cfg.sim.lens_k1, cfg.sim.lens_k2), (-0.3, 0.05));
        assert_eq!(
            err("[sim]\nlens_k1 = -0.8\n"),
            "t.toml: key `sim.lens_k1` = -0.8 is out of range; allowed: -0.5 to 0.5"
        );
        assert!(err("[sim]\nlens_k2 = 0.6\n").contains("`sim.lens_k2` = 0.6"));
        assert!(err("[sim]\nmotion_blur = 1.5\n").contains("`sim.motion_blur` = 1.5"));
    }

    #[test]
    fn shading_depth_and_its_settings_are_checked() {
        let cfg = Config::from_toml_str(
            "t.toml",
            "[pipeline]\npool_frames = 20\n[depth]\nkind = \"shading\"\nshading_exponent = 0.3\n",
        )
        .expect("valid");
        assert_eq!((cfg.depth.kind, cfg.depth.shading_exponent), (DepthKind::Shading, 0.3));
        assert!(cfg.depth.kind.has_stage() && DepthKind::Model.has_stage() && !DepthKind::Truth.has_stage());
        assert_eq!(
            err("[depth]\nshading_exponent = 0\n"),
            "t.toml: key `depth.shading_exponent` = 0 is out of range; allowed: 0.01 to 1"
        );
        assert!(err("[depth]\nshading_blur = 0.5\n").contains("`depth.shading_blur` = 0.5"));
        let e = err("[depth]\nkind = \"sfs\"\n");
        assert!(e.contains("`depth.kind`") && e.contains("shading"), "{e}");
    }

    #[test]
    fn pose_refinement_and_depth_scale_are_read_and_checked() {
        let d = Config::from_toml_str("t.toml", "").expect("valid");
        assert_eq!((d.odometry.refine, d.odometry.depth_scale), (PoseRefine::Auto, DepthScale::PerFrame));
        let cfg = Config::from_toml_str("t.toml", "[odometry]\nrefine = \"reprojection\"\ndepth_scale = \"segment\"\n")
            .expect("valid");
        assert_eq!((cfg.odometry.refine, cfg.odometry.depth_scale), (PoseRefine::Reprojection, DepthScale::Segment));
        let e = err("[odometry]\nrefine = \"bundle\"\n");
        assert!(e.contains("`odometry.refine`") && e.contains("kabsch") && e.contains("reprojection"), "{e}");
        let e = err("[odometry]\ndepth_scale = \"global\"\n");
        assert!(e.contains("`odometry.depth_scale`") && e.contains("per-frame") && e.contains("segment"), "{e}");
        assert_eq!(d.odometry.direct, DirectAlign::Auto);
        let cfg = Config::from_toml_str("t.toml", "[odometry]\ndirect = \"off\"\n").expect("valid");
        assert_eq!(cfg.odometry.direct, DirectAlign::Off);
        let e = err("[odometry]\ndirect = \"always\"\n");
        assert!(e.contains("`odometry.direct`") && e.contains("auto") && e.contains("off"), "{e}");
        assert!(err("[odometry]\ndirect = true\n").contains("`odometry.direct`"));
        assert_eq!(d.odometry.detect_width, 640);
        for w in [0, 160, 8192] {
            let cfg = Config::from_toml_str("t.toml", &format!("[odometry]\ndetect_width = {w}\n")).expect("valid");
            assert_eq!(cfg.odometry.detect_width, w);
        }
        for w in [1, 159, 8193] {
            let e = err(&format!("[odometry]\ndetect_width = {w}\n"));
            assert!(e.contains("odometry.detect_width") && e.contains("0 (full resolution) or 160 to 8192"), "{e}");
        }
    }

    #[test]
    fn anchor_diameter_is_off_by_default_and_checked() {
        assert_eq!(Config::default().odometry.anchor_diameter_mm, 0.0);
        for d in ["0.0", "1.0", "5", "12.5", "30"] {
            let cfg =
                Config::from_toml_str("t.toml", &format!("[odometry]\nanchor_diameter_mm = {d}\n")).expect("valid");
            assert_eq!(cfg.odometry.anchor_diameter_mm, d.parse::<f64>().expect("number"));
        }
        for d in ["0.5", "-5.0", "31.0", "nan", "inf"] {
            let e = err(&format!("[odometry]\nanchor_diameter_mm = {d}\n"));
            assert!(e.contains("odometry.anchor_diameter_mm") && e.contains("0 (off) or 1 to 30 mm"), "{d}: {e}");
        }
    }

    #[test]
    fn out_of_range_names_key_value_and_range() {
        let e = err("[pipeline]\npool_frames = 1000\n");
        assert_eq!(e, "t.toml: key `pipeline.pool_frames` = 1000 is out of range; allowed: 3 to 64");
        let e = err("[pipeline]\nbackground_nice = 20\n");
        assert_eq!(e, "t.toml: key `pipeline.background_nice` = 20 is out of range; allowed: 0 to 19");
        let e = err("[pipeline]\nbackground_nice = -1\n");
        assert!(e.contains("`pipeline.background_nice`"), "{e}");
        let e = err("[pipeline.rings.capture]\ncapacity = 0\n");
        assert!(e.contains("`pipeline.rings.capture.capacity` = 0"), "{e}");
        let e = err("[mesh]\natlas_max_px = 32\n");
        assert_eq!(e, "t.toml: key `mesh.atlas_max_px` = 32 is out of range; allowed: 64 to 4096");
        let e = err("[mesh]\natlas_quality = 101\n");
        assert!(e.contains("`mesh.atlas_quality` = 101"), "{e}");
        let e = err("[mesh]\ntexture = \"png\"\n");
        assert!(e.contains("`mesh.texture`") && e.contains("vertex-colours"), "{e}");
        let e = err("[pipeline]\nkeyframe_priority = \"low\"\n");
        assert!(e.contains("`pipeline.keyframe_priority`") && e.contains("idle") && e.contains("nice"), "{e}");
        let cfg = Config::from_toml_str("t.toml", "[pipeline]\nkeyframe_priority = \"nice\"\n").expect("valid");
        assert_eq!(cfg.pipeline.keyframe_priority, KeyframePriority::Nice);
        assert_eq!(Config::default().pipeline.keyframe_priority, KeyframePriority::Idle);
    }

    #[test]
    fn all_range_errors_are_reported_together() {
        let e = err("[source]\nfps = 0\nwidth = 1\n");
        assert!(e.contains("`source.fps`"), "{e}");
        assert!(e.contains("`source.width`"), "{e}");
    }

    #[test]
    fn pool_must_cover_the_rings() {
        let e = err("[pipeline]\npool_frames = 4\n[pipeline.rings.capture]\ncapacity = 8\n");
        assert!(e.contains("`pipeline.pool_frames`"), "{e}");
    }

    #[test]
    fn replay_needs_a_directory() {
        let e = err("[source]\nkind = \"replay\"\n");
        assert!(e.contains("`replay.dir`"), "{e}");
    }

    #[test]
    fn mesh_depth_range_must_be_ordered() {
        let e = err("[mesh]\nmin_depth_mm = 50\nmax_depth_mm = 40\n");
        assert!(e.contains("`mesh.max_depth_mm` = 40"), "{e}");
        let e = err("[map]\ncapacity = 1000\n");
        assert!(e.contains("`map.capacity` = 1000"), "{e}");
    }

    #[test]
    fn pool_counts_only_the_parts_in_use() {
        // The default needs 15 frames; without the map and the enhancer, 9.
        let e = err("[pipeline]\npool_frames = 12\n");
        assert!(e.contains("`pipeline.pool_frames` = 12") && e.contains("15 to 64"), "{e}");
        let ok = Config::from_toml_str(
            "t.toml",
            "[pipeline]\npool_frames = 9\n[map]\nenabled = false\n[enhancer]\nkind = \"none\"\n",
        );
        assert!(ok.is_ok(), "{ok:?}");
    }

    #[test]
    fn missing_file_is_named() {
        let e = Config::load("/nonexistent/endo.toml").expect_err("a missing file").to_string();
        assert!(e.starts_with("/nonexistent/endo.toml: cannot read"), "{e}");
    }

    #[test]
    fn an_endless_or_huge_file_is_refused_without_reading_it_all() {
        let e = Config::load("/dev/zero").expect_err("not a configuration").to_string();
        assert!(e.starts_with("/dev/zero: larger than 1048576 bytes"), "{e}");
        let dir = tempfile::tempdir().expect("tempdir");
        let big = dir.path().join("big.toml");
        std::fs::write(&big, "#".repeat(MAX_CONFIG_BYTES as usize + 1)).expect("write");
        assert!(Config::load(&big).expect_err("too large").to_string().contains("larger than"));
    }

    #[test]
    fn device_names_are_safe_as_folders_and_keys() {
        for ok in ["tower-1", "OR_3", "a", &"x".repeat(64)] {
            assert!(is_device_name(ok), "{ok}");
        }
        for bad in ["", "..", ".", "a/b", "a b", "*", "a\\b", "é", &"x".repeat(65)] {
            assert!(!is_device_name(bad), "{bad:?}");
        }
    }

    #[test]
    fn a_config_over_its_memory_limit_is_refused_naming_the_keys() {
        let text =
            "[source]\nwidth = 4096\nheight = 4096\n[pipeline]\npool_frames = 64\n[limits]\nmax_memory_mib = 1024\n";
        let e = err(text);
        assert!(e.starts_with("t.toml: needs an estimated "), "{e}");
        assert!(e.contains("over the limit of 1024 MiB (limits.max_memory_mib)"), "{e}");
        assert!(e.contains("frame pool") && e.contains("pipeline.pool_frames"), "{e}");
        let cfg = Config::default();
        let e = cfg.check_memory("d.toml", Some(32 << 20)).expect_err("16 MiB is too little").to_string();
        assert!(e.contains("half of this machine's memory"), "{e}");
        assert!(cfg.check_memory("d.toml", Some(8 << 30)).is_ok());
    }

    #[test]
    fn shipped_files_are_valid() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        for name in ["sim.toml", "v4l2.toml", "replay-phantom.toml", "replay-real.toml", "service.toml"] {
            let path = root.join(name);
            if let Err(e) = Config::load(&path) {
                panic!("{name}: {e}");
            }
        }
        let sim = Config::load(root.join("sim.toml")).expect("sim.toml");
        assert_eq!(sim, Config::default(), "sim.toml must mirror the defaults in code");
    }
}
