//! Range and consistency checks run once after parsing.

use crate::error::{ConfigError, Problem};
use crate::schema::*;
use crate::{
    MAX_BLOCKS, MAX_FEATURES, MAX_FRAME_SIDE, MAX_KEYFRAMES, MAX_POOL_FRAMES, MAX_PUBLISH_QUEUE, MAX_RING_CAPACITY,
};
use std::fmt::Display;

/// Collects every problem so that one run of `check-config` reports them all.
#[derive(Default)]
pub(crate) struct Problems(Vec<Problem>);

impl Problems {
    fn range<T: PartialOrd + Display>(&mut self, key: &str, value: T, lo: T, hi: T) {
        // `!(a <= b)` also catches NaN.
        if !(value >= lo && value <= hi) {
            self.push(key, &value, format!("{lo} to {hi}"));
        }
    }

    fn push(&mut self, key: &str, value: &dyn Display, allowed: impl Into<String>) {
        self.0.push(Problem { key: key.into(), value: value.to_string(), allowed: allowed.into() });
    }

    pub(crate) fn into_error(self, file: &str) -> ConfigError {
        ConfigError::Invalid { file: file.to_string(), problems: self.0 }
    }
}

/// Every range and consistency check, in the order of the file's tables; `Err` holds every
/// problem found.
pub(crate) fn validate(cfg: &Config) -> Result<(), Problems> {
    let mut p = Problems::default();
    device_and_source(cfg, &mut p);
    pipeline(cfg, &mut p);
    preprocess(cfg, &mut p);
    enhancer_and_lens(cfg, &mut p);
    odometry(cfg, &mut p);
    map_and_publish(cfg, &mut p);
    if p.0.is_empty() { Ok(()) } else { Err(p) }
}

/// The device name, the source and the simulator, replay, V4L2 and recording.
fn device_and_source(cfg: &Config, p: &mut Problems) {
    let name = &cfg.device.name;
    if !crate::is_device_name(name) {
        p.push("device.name", &format!("{name:?}"), "1 to 64 characters of letters, digits, `-` and `_`");
    }

    let s = &cfg.source;
    p.range("source.fps", s.fps, 1.0, 240.0);
    p.range("source.width", s.width, 64, MAX_FRAME_SIDE);
    p.range("source.height", s.height, 64, MAX_FRAME_SIDE);

    let sim = &cfg.sim;
    p.range("sim.hfov_deg", sim.hfov_deg, 30.0, 120.0);
    p.range("sim.noise_sigma", sim.noise_sigma, 0.0, 20.0);
    p.range("sim.fov_radius", sim.fov_radius, 0.3, 1.0);
    p.range("sim.render_threads", sim.render_threads, 1, 16);
    p.range("sim.smoke", sim.smoke, 0.0, 1.0);
    p.range("sim.blood", sim.blood, 0.0, 0.5);
    p.range("sim.lens_k1", sim.lens_k1, -0.5, 0.5);
    p.range("sim.lens_k2", sim.lens_k2, -0.5, 0.5);
    p.range("sim.motion_blur", sim.motion_blur, 0.0, 1.0);

    if s.kind == SourceKind::Replay && cfg.replay.dir.is_none() {
        p.push("replay.dir", &"(missing)", "a directory of PNG/JPEG frames when source.kind = \"replay\"");
    }
    p.range("replay.max_gap_s", cfg.replay.max_gap_s, 0.01, 60.0);
    p.range("v4l2.buffers", cfg.v4l2.buffers, 4, 32);
    p.range("v4l2.timeout_ms", cfg.v4l2.timeout_ms, 50, 60_000);
    p.range("stream.connect_timeout_s", cfg.stream.connect_timeout_s, 0.0, 600.0);
    p.range("stream.timeout_ms", cfg.stream.timeout_ms, 50, 60_000);
    if cfg.source.kind == SourceKind::Stream && cfg.stream.socket.as_os_str().is_empty() {
        p.push("stream.socket", &"\"\"", "the path of the producer's Unix socket".to_string());
    }
    p.range("record.budget_mib", cfg.record.budget_mib, 1, 10_000_000);
    p.range("record.sync_interval_s", cfg.record.sync_interval_s, 0.1, 3600.0);
}

/// Ring capacities, and a pool large enough for the rings and stages in use.
fn pipeline(cfg: &Config, p: &mut Problems) {
    let pl = &cfg.pipeline;
    p.range("pipeline.rings.capture.capacity", pl.rings.capture.capacity, 1, MAX_RING_CAPACITY);
    p.range("pipeline.rings.track.capacity", pl.rings.track.capacity, 1, MAX_RING_CAPACITY);
    p.range("pipeline.rings.enhance.capacity", pl.rings.enhance.capacity, 1, MAX_RING_CAPACITY);
    p.range("pipeline.rings.depth.capacity", pl.rings.depth.capacity, 1, MAX_RING_CAPACITY);
    p.range("pipeline.rings.map.capacity", pl.rings.map.capacity, 1, MAX_RING_CAPACITY);
    // Each part in use holds its ring's frames plus the one its stage works on.
    let odo = cfg.odometry.enabled;
    let parts = [
        (true, pl.rings.capture.capacity),
        (odo && cfg.depth.kind.has_stage(), pl.rings.depth.capacity),
        (odo, pl.rings.track.capacity),
        (cfg.enhancer.kind != EnhancerKind::None, pl.rings.enhance.capacity),
        (odo && cfg.map.enabled, pl.rings.map.capacity),
    ];
    let need: usize = 1 + parts.iter().filter(|(on, _)| *on).map(|(_, c)| c + 1).sum::<usize>();
    if pl.pool_frames < 3 || pl.pool_frames > MAX_POOL_FRAMES {
        p.range("pipeline.pool_frames", pl.pool_frames, 3, MAX_POOL_FRAMES);
    } else if pl.pool_frames < need && need <= MAX_POOL_FRAMES {
        p.push(
            "pipeline.pool_frames",
            &pl.pool_frames,
            format!("{need} to {MAX_POOL_FRAMES} (the capacities of the rings in use plus one frame per stage and one at the source)"),
        );
    }
    p.range("pipeline.background_nice", pl.background_nice, 0, 19);
}

/// The field of view and the brightness normalisation.
fn preprocess(cfg: &Config, p: &mut Problems) {
    let fov = &cfg.preprocess.fov;
    p.range("preprocess.fov.margin", fov.margin, 0.0, 64.0);
    if fov.mode == FovMode::Fixed {
        p.range("preprocess.fov.radius", fov.radius, 1.0, f64::from(MAX_FRAME_SIDE));
        p.range("preprocess.fov.cx", fov.cx, 0.0, f64::from(MAX_FRAME_SIDE));
        p.range("preprocess.fov.cy", fov.cy, 0.0, f64::from(MAX_FRAME_SIDE));
    }
    let b = &cfg.preprocess.brightness;
    p.range("preprocess.brightness.target_mean", b.target_mean, 16.0, 240.0);
    p.range("preprocess.brightness.min_gain", b.min_gain, 0.1, 1.0);
    p.range("preprocess.brightness.max_gain", b.max_gain, 1.0, 16.0);
    p.range("preprocess.brightness.highlight_level", b.highlight_level, 128, 255);
    p.range("preprocess.brightness.smoothing", b.smoothing, 0.0, 0.99);
}

/// The enhancer, and the lens when it comes from the configuration.
fn enhancer_and_lens(cfg: &Config, p: &mut Problems) {
    let e = &cfg.enhancer;
    if e.scale != 2 && e.scale != 4 {
        p.push("enhancer.scale", &e.scale, "2 or 4");
    }
    p.range("enhancer.every_nth", e.every_nth, 1, 1000);
    p.range("enhancer.overlap", e.overlap, 0, 32);
    p.range("enhancer.threads", e.threads, 1, 16);
    p.range("enhancer.queue", e.queue, 1, 8);
    if e.kind == EnhancerKind::OmdfSr && e.model.as_os_str().is_empty() {
        p.push("enhancer.model", &"(empty)", "an ONNX file of OmDF-SR when enhancer.kind = \"omdf-sr\"");
    }
    let c = &cfg.camera;
    if c.intrinsics == IntrinsicsSource::Config {
        p.range("camera.fx", c.fx, 1.0, 1e6);
        p.range("camera.fy", c.fy, 1.0, 1e6);
        p.range("camera.cx", c.cx, 0.0, f64::from(MAX_FRAME_SIDE));
        p.range("camera.cy", c.cy, 0.0, f64::from(MAX_FRAME_SIDE));
    }
    if c.intrinsics == IntrinsicsSource::Fov {
        p.range("camera.hfov_deg", c.hfov_deg, 10.0, 170.0);
    }
    for (key, v, lim) in [
        ("camera.k1", c.k1, 2.0),
        ("camera.k2", c.k2, 2.0),
        ("camera.p1", c.p1, 0.5),
        ("camera.p2", c.p2, 0.5),
        ("camera.k3", c.k3, 2.0),
    ] {
        p.range(key, v, -lim, lim);
    }
}

/// Depth and the tracker.
fn odometry(cfg: &Config, p: &mut Problems) {
    let d = &cfg.depth;
    p.range("depth.scale_mm", d.scale_mm, 0.001, 100_000.0);
    p.range("depth.min_mm", d.min_mm, 0.0, 100_000.0);
    p.range("depth.max_mm", d.max_mm, d.min_mm.max(0.0) + 1e-6, 1_000_000.0);
    p.range("depth.model_rel_error", d.model_rel_error, 0.0, 0.5);
    p.range("depth.shading_exponent", d.shading_exponent, 0.01, 1.0);
    p.range("depth.shading_blur", d.shading_blur, 0.0, 0.2);
    let o = &cfg.odometry;
    p.range("odometry.max_features", o.max_features, 32, MAX_FEATURES);
    p.range("odometry.fast_threshold", o.fast_threshold, 3, 80);
    p.range("odometry.grid_cell", o.grid_cell, 8, 256);
    if o.detect_width != 0 && !(160..=8192).contains(&o.detect_width) {
        p.push("odometry.detect_width", &o.detect_width, "0 (full resolution) or 160 to 8192");
    }
    p.range("odometry.specular_level", o.specular_level, 128, 255);
    p.range("odometry.ratio", o.ratio, 0.5, 1.0);
    p.range("odometry.max_hamming", o.max_hamming, 8, 128);
    p.range("odometry.search_radius_px", o.search_radius_px, 0.0, 1000.0);
    p.range("odometry.inlier_mm", o.inlier_mm, 0.01, 50.0);
    p.range("odometry.inlier_rel", o.inlier_rel, 0.0, 0.5);
    p.range("odometry.ransac_max_iterations", o.ransac_max_iterations, 10, 10_000);
    p.range("odometry.ransac_confidence", o.ransac_confidence, 0.5, 0.99999);
    p.range("odometry.min_inliers", o.min_inliers, 4, 1000);
    p.range("odometry.min_inlier_ratio", o.min_inlier_ratio, 0.05, 1.0);
    p.range("odometry.max_step_mm", o.max_step_mm, 0.1, 1000.0);
    p.range("odometry.max_step_deg", o.max_step_deg, 0.1, 180.0);
    p.range("odometry.reinit_after_lost", o.reinit_after_lost, 1, 100_000);
    if o.anchor_diameter_mm != 0.0 && !(1.0..=30.0).contains(&o.anchor_diameter_mm) {
        p.push("odometry.anchor_diameter_mm", &o.anchor_diameter_mm, "0 (off) or 1 to 30 mm");
    }
    if o.anchor == AnchorMode::Region {
        let [x0, y0, x1, y1] = o.region;
        if x1 <= x0 || y1 <= y0 || x1 > MAX_FRAME_SIDE || y1 > MAX_FRAME_SIDE {
            p.push(
                "odometry.region",
                &format!("[{x0}, {y0}, {x1}, {y1}]"),
                format!("[x0, y0, x1, y1] with x0 < x1 <= {MAX_FRAME_SIDE} and y0 < y1 <= {MAX_FRAME_SIDE}"),
            );
        }
    }
    let k = &o.keyframe;
    p.range("odometry.keyframe.min_overlap", k.min_overlap, 0.05, 1.0);
    p.range("odometry.keyframe.max_translation_mm", k.max_translation_mm, 0.1, 1000.0);
    p.range("odometry.keyframe.max_baseline_ratio", k.max_baseline_ratio, 0.0, 1.0);
    p.range("odometry.keyframe.max_rotation_deg", k.max_rotation_deg, 0.5, 180.0);
    p.range("odometry.keyframe.max_interval_s", k.max_interval_s, 0.0, 3600.0);
}

/// The keyframe map, the mesh volume, statistics and publishing.
fn map_and_publish(cfg: &Config, p: &mut Problems) {
    let m = &cfg.map;
    p.range("map.capacity", m.capacity, 2, MAX_KEYFRAMES);
    p.range("map.redundant_coverage", m.redundant_coverage, 0.3, 1.0);
    p.range("map.queue", m.queue, 1, 8);
    p.range("map.yield_above_track_ms", m.yield_above_track_ms, 0.0, 1000.0);
    let me = &cfg.mesh;
    p.range("mesh.voxel_mm", me.voxel_mm, 0.2, 10.0);
    p.range("mesh.truncation_voxels", me.truncation_voxels, 2.0, 16.0);
    p.range("mesh.max_blocks", me.max_blocks, 64, MAX_BLOCKS);
    p.range("mesh.max_weight", me.max_weight, 1, 1000);
    p.range("mesh.min_weight", me.min_weight, 1, me.max_weight.max(1));
    p.range("mesh.min_depth_mm", me.min_depth_mm, 1.0, 100_000.0);
    p.range("mesh.max_depth_mm", me.max_depth_mm, me.min_depth_mm.max(1.0) + 1e-6, 100_000.0);
    p.range("mesh.depth_stride", me.depth_stride, 1, 8);
    p.range("mesh.atlas_max_px", me.atlas_max_px, 64, 4096);
    p.range("mesh.atlas_quality", me.atlas_quality, 50, 100);
    p.range("stats.status_interval_s", cfg.stats.status_interval_s, 0.1, 3600.0);

    let pb = &cfg.publish;
    p.range("publish.pose_queue", pb.pose_queue, 1, MAX_PUBLISH_QUEUE);
    p.range("publish.jpeg_quality", pb.jpeg_quality, 1, 100);
    p.range("publish.status_interval_s", pb.status_interval_s, 0.1, 60.0);
    let ig = &cfg.igtl;
    if let Err(e) = ig.listen.parse::<std::net::SocketAddr>() {
        p.push("igtl.listen", &ig.listen, format!("an address and port such as 127.0.0.1:18944 ({e})"));
    }
    p.range("igtl.max_clients", ig.max_clients, 1, 64);
    p.range("igtl.queue", ig.queue, 16, 65_536);
    p.range("igtl.client_timeout_s", ig.client_timeout_s, 0.5, 600.0);
    p.range("igtl.image_distance_mm", ig.image_distance_mm, 1.0, 1000.0);
    let r2 = &cfg.ros2;
    p.range("ros2.domain_id", r2.domain_id, 0, 232);
    p.range("ros2.pose_queue", r2.pose_queue, 1, MAX_PUBLISH_QUEUE);
    match r2.distribution.as_str() {
        "jazzy" | "kilted" => {}
        "humble" => p.push(
            "ros2.distribution",
            &r2.distribution,
            "jazzy or kilted (Humble's rmw_zenoh has no type hashes and an older visualization_msgs/Marker; \
             see docs/or-integration.md)",
        ),
        _ => p.push("ros2.distribution", &r2.distribution, "jazzy or kilted"),
    }
    if !ros_name(&r2.node) {
        p.push("ros2.node", &r2.node, "a ROS node name: letters, digits and _, not starting with a digit");
    }
    let ns_ok = r2.namespace == "/" || r2.namespace.strip_prefix('/').is_some_and(|rest| rest.split('/').all(ros_name));
    if !ns_ok {
        p.push(
            "ros2.namespace",
            &r2.namespace,
            "/ or /name/name...: each name letters, digits and _, not starting with a digit",
        );
    }
    if r2.enabled && !cfg.publish.enabled {
        p.push(
            "ros2.enabled",
            &r2.enabled,
            "false, or set publish.enabled = true (ROS 2 goes out on its zenoh session)",
        );
    }
    let v = &cfg.viewer;
    if let Err(e) = v.listen.parse::<std::net::SocketAddr>() {
        p.push("viewer.listen", &v.listen, format!("an address and port such as 127.0.0.1:8080 ({e})"));
    }
    p.range("viewer.max_clients", v.max_clients, 1, 64);
    p.range("viewer.client_timeout_s", v.client_timeout_s, 0.5, 600.0);
    if v.tls_cert.as_os_str().is_empty() != v.tls_key.as_os_str().is_empty() {
        p.push(
            "viewer.tls_cert",
            &v.tls_cert.display().to_string(),
            "set with viewer.tls_key (both PEM files), or neither for plain HTTP",
        );
    }
    let fx = &cfg.foxglove;
    if let Err(e) = fx.listen.parse::<std::net::SocketAddr>() {
        p.push("foxglove.listen", &fx.listen, format!("an address and port such as 127.0.0.1:8765 ({e})"));
    }
    p.range("limits.max_memory_mib", cfg.limits.max_memory_mib, 0, 1 << 24);
}

/// A ROS name token: letters, digits and `_`, not starting with a digit.
fn ros_name(s: &str) -> bool {
    let mut c = s.chars();
    matches!(c.next(), Some(f) if f.is_ascii_alphabetic() || f == '_')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_')
}
