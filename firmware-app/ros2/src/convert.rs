//! The pipeline's data as ROS 2 messages: millimetres become metres, the map's frame is
//! `endo_world` and the camera's `endo_camera` (the optical convention: x right, y down,
//! z forward along the view, as in the pipeline).

use crate::msg::{
    ColorRgba, CompressedImage, DiagnosticArray, DiagnosticStatus, Header, KeyValue, Marker, Pose, PoseStamped,
    Quaternion, TfMessage, Time, TransformStamped, Vec3,
};
use endo_core::frame::PoseEstimate;
use endo_map::volume::{ChunkId, Mesh};

/// The world (map) frame.
pub const WORLD_FRAME: &str = "endo_world";
/// The camera frame.
pub const CAMERA_FRAME: &str = "endo_camera";
/// The namespace of the map's markers.
pub const MARKER_NS: &str = "endo_map";

const M_PER_MM: f64 = 1e-3;

/// The camera's pose in the world, metres; `None` when the frame has no pose (tracking lost,
/// not started).
pub fn camera_pose(p: &PoseEstimate) -> Option<Pose> {
    if !p.has_pose() {
        return None;
    }
    let t = p.world_from_camera.translation.vector * M_PER_MM;
    let q = p.world_from_camera.rotation.coords; // x, y, z, w
    Some(Pose { position: Vec3 { x: t.x, y: t.y, z: t.z }, orientation: Quaternion { x: q.x, y: q.y, z: q.z, w: q.w } })
}

/// `pose`: the camera in `endo_world`, stamped with the frame's capture time.
pub fn pose_stamped(capture_unix_ns: u64, p: &PoseEstimate) -> Option<PoseStamped> {
    let pose = camera_pose(p)?;
    Some(PoseStamped { header: header(capture_unix_ns, WORLD_FRAME), pose })
}

/// `/tf`: `endo_world` → `endo_camera`.
pub fn tf(capture_unix_ns: u64, p: &PoseEstimate) -> Option<TfMessage> {
    let pose = camera_pose(p)?;
    Some(TfMessage {
        transforms: vec![TransformStamped {
            header: header(capture_unix_ns, WORLD_FRAME),
            child_frame_id: CAMERA_FRAME.into(),
            transform: pose,
        }],
    })
}

fn header(unix_ns: u64, frame: &str) -> Header {
    Header { stamp: Time::from_unix_ns(unix_ns), frame_id: frame.into() }
}

/// The marker id of a chunk: its three chunk coordinates, 10 bits each (two's complement),
/// packed as `x << 20 | y << 10 | z`. Ids repeat only for chunks 1,024 chunks apart along an
/// axis (6.5 m at the finest voxel), far beyond any endoscopic map.
pub fn marker_id(id: ChunkId) -> i32 {
    let [x, y, z] = id.0.map(|c| c.rem_euclid(1024));
    (x << 20) | (y << 10) | z
}

/// `mesh`: a chunk as a `TRIANGLE_LIST` marker (three points per triangle, one colour per
/// point) in `endo_world`; an empty mesh (the chunk was removed) gives a `DELETE` for its id.
pub fn chunk_marker(capture_unix_ns: u64, id: ChunkId, mesh: &Mesh) -> Marker {
    let mut m = Marker {
        header: header(capture_unix_ns, WORLD_FRAME),
        ns: MARKER_NS.into(),
        id: marker_id(id),
        kind: Marker::TRIANGLE_LIST,
        scale: Vec3 { x: 1.0, y: 1.0, z: 1.0 },
        color: ColorRgba { r: 1.0, g: 1.0, b: 1.0, a: 1.0 },
        ..Default::default()
    };
    let valid = mesh.indices.iter().all(|&i| (i as usize) < mesh.positions.len());
    if mesh.indices.is_empty() || !valid {
        m.action = Marker::DELETE;
        return m;
    }
    m.action = Marker::ADD;
    m.points.reserve(mesh.indices.len());
    m.colors.reserve(mesh.indices.len());
    let has_colour = mesh.colours.len() == mesh.positions.len();
    for &i in &mesh.indices {
        let p = mesh.positions[i as usize];
        m.points.push(Vec3 {
            x: f64::from(p[0]) * M_PER_MM,
            y: f64::from(p[1]) * M_PER_MM,
            z: f64::from(p[2]) * M_PER_MM,
        });
        let c = if has_colour { mesh.colours[i as usize] } else { [255, 255, 255] };
        m.colors.push(ColorRgba {
            r: f32::from(c[0]) / 255.0,
            g: f32::from(c[1]) / 255.0,
            b: f32::from(c[2]) / 255.0,
            a: 1.0,
        });
    }
    m
}

/// The payload size of a chunk's marker, for reserving: 24 + 16 bytes per point and the rest.
pub fn marker_size_hint(mesh: &Mesh) -> usize {
    512 + mesh.indices.len() * 40
}

/// `keyframe/image/compressed`: a JPEG of a keyframe, in `endo_camera`.
pub fn keyframe_image(capture_unix_ns: u64, jpeg: Vec<u8>) -> CompressedImage {
    CompressedImage { header: header(capture_unix_ns, CAMERA_FRAME), format: "jpeg".into(), data: jpeg }
}

/// `status`: the appliance's status message as one `DiagnosticStatus` named `endo-edge`,
/// every member a key (objects flattened with `.`, nulls left out). The level: OK while the
/// tracker has a pose and nothing was dropped; WARN when frames were dropped
/// (`drops.total`) or tracking is lost.
pub fn diagnostics(unix_ns: u64, device: &str, status: &serde_json::Value) -> DiagnosticArray {
    let mut values = Vec::new();
    flatten("", status, &mut values);
    let get = |k: &str| values.iter().find(|kv: &&KeyValue| kv.key == k).map(|kv| kv.value.as_str());
    let state = get("tracking.state").unwrap_or("unknown").to_string();
    let dropped = get("drops.total").and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    let lost = state == "lost";
    let level = if dropped > 0 || lost { DiagnosticStatus::WARN } else { DiagnosticStatus::OK };
    let message =
        if dropped > 0 { format!("tracking {state}, {dropped} frames dropped") } else { format!("tracking {state}") };
    DiagnosticArray {
        header: header(unix_ns, ""),
        status: vec![DiagnosticStatus { level, name: "endo-edge".into(), message, hardware_id: device.into(), values }],
    }
}

fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<KeyValue>) {
    match v {
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        serde_json::Value::Null => {}
        serde_json::Value::String(s) => out.push(KeyValue { key: prefix.into(), value: s.clone() }),
        other => out.push(KeyValue { key: prefix.into(), value: other.to_string() }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use endo_core::frame::TrackState;

    #[test]
    fn poses_are_in_metres_and_absent_without_tracking() {
        let mut p = PoseEstimate { state: TrackState::Tracking, ..Default::default() };
        p.world_from_camera = nalgebra::Isometry3::translation(10.0, -20.0, 30.0);
        let m = pose_stamped(1_500_000_000, &p).unwrap();
        assert_eq!(m.header.frame_id, WORLD_FRAME);
        assert_eq!(m.header.stamp, Time { sec: 1, nanosec: 500_000_000 });
        assert!((m.pose.position.y + 0.02).abs() < 1e-12 && m.pose.orientation.w == 1.0);
        let t = tf(0, &p).unwrap();
        assert_eq!(t.transforms[0].child_frame_id, CAMERA_FRAME);
        p.state = TrackState::Lost;
        assert!(pose_stamped(0, &p).is_none() && tf(0, &p).is_none());
    }

    #[test]
    fn a_chunk_becomes_a_triangle_list_and_a_removed_one_a_delete() {
        let mesh = Mesh {
            positions: vec![[0.0, 0.0, 100.0], [1000.0, 0.0, 100.0], [0.0, 1000.0, 100.0]],
            normals: vec![[0.0, 0.0, -1.0]; 3],
            colours: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]],
            indices: vec![0, 1, 2, 2, 1, 0],
            texture: None,
        };
        let id = ChunkId([1, -1, 3]);
        let m = chunk_marker(0, id, &mesh);
        assert_eq!((m.kind, m.action, m.points.len(), m.colors.len()), (Marker::TRIANGLE_LIST, Marker::ADD, 6, 6));
        assert_eq!(m.points[1], Vec3 { x: 1.0, y: 0.0, z: 0.1 });
        assert_eq!(m.colors[5], ColorRgba { r: 1.0, g: 0.0, b: 0.0, a: 1.0 });
        let gone = chunk_marker(0, id, &Mesh::default());
        assert_eq!((gone.action, gone.id, gone.points.len()), (Marker::DELETE, m.id, 0));
        // Neighbouring chunks get different ids; a bad index never panics.
        assert_ne!(marker_id(ChunkId([1, -1, 3])), marker_id(ChunkId([1, -1, 4])));
        assert_ne!(marker_id(ChunkId([0, 0, -1])), marker_id(ChunkId([0, 0, 1023 - 1024 + 2])));
        let broken = Mesh { indices: vec![0, 1, 9], ..mesh };
        assert_eq!(chunk_marker(0, id, &broken).action, Marker::DELETE);
    }

    #[test]
    fn status_becomes_one_diagnostic_with_a_level() {
        let s = serde_json::json!({"tracking": {"state": "tracking"}, "drops": {"total": 0}, "fps": 30.0,
            "igtl": {"clients": 2}, "map": null});
        let d = diagnostics(0, "tower-1", &s);
        let st = &d.status[0];
        assert_eq!(
            (st.level, st.hardware_id.as_str(), st.message.as_str()),
            (DiagnosticStatus::OK, "tower-1", "tracking tracking")
        );
        assert!(st.values.iter().any(|kv| kv.key == "igtl.clients" && kv.value == "2"));
        assert!(st.values.iter().all(|kv| kv.key != "map"));
        let s = serde_json::json!({"tracking": {"state": "lost"}, "drops": {"total": 0}});
        assert_eq!(diagnostics(0, "t", &s).status[0].level, DiagnosticStatus::WARN);
        let s = serde_json::json!({"tracking": {"state": "tracking"}, "drops": {"total": 3}});
        let d = diagnostics(0, "t", &s);
        assert_eq!(
            (d.status[0].level, d.status[0].message.as_str()),
            (DiagnosticStatus::WARN, "tracking tracking, 3 frames dropped")
        );
    }
}
