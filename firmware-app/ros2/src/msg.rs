//! The published ROS 2 messages as plain structs, and their CDR payloads.
//!
//! Field order and types follow the Jazzy definitions in [`crate::types::TYPES`]; the interop
//! test (`tests/tests/ros2.rs`) decodes every published message with rosbags' own Jazzy
//! definitions, which keeps the two in step. The payload is what
//! rmw_zenoh sends: the 4-byte encapsulation header `00 01 00 00` (plain CDR, little endian)
//! and the CDR body, in which every primitive is aligned to its size counted from the end of
//! the header, strings carry a length with the terminating NUL, and sequences a `u32` count.
//! `cdr-encoding` (the CDR serializer of the RustDDS project) writes the body from serde.

use serde::Serialize;

/// The encapsulation header of plain CDR, little endian (`CDR_LE`).
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// `builtin_interfaces/msg/Time` (also used for `Duration`, which has the same layout).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, below 10⁹.
    pub nanosec: u32,
}

impl Time {
    /// A time from nanoseconds since the Unix epoch (clamped to the `i32` seconds of the type).
    pub fn from_unix_ns(ns: u64) -> Self {
        let sec = (ns / 1_000_000_000).min(i32::MAX as u64) as i32;
        Self { sec, nanosec: (ns % 1_000_000_000) as u32 }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Header {
    /// Capture time of the data.
    pub stamp: Time,
    /// The coordinate frame the data is in.
    pub frame_id: String,
}

/// `geometry_msgs/msg/Point` and `Vector3` (same layout), metres.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Vec3 {
    /// x
    pub x: f64,
    /// y
    pub y: f64,
    /// z
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quaternion {
    /// x
    pub x: f64,
    /// y
    pub y: f64,
    /// z
    pub z: f64,
    /// w
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

/// `geometry_msgs/msg/Pose` (and `Transform`, same layout: translation, rotation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Pose {
    /// Position (translation), metres.
    pub position: Vec3,
    /// Orientation (rotation).
    pub orientation: Quaternion,
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PoseStamped {
    /// Stamp and frame.
    pub header: Header,
    /// The pose in that frame.
    pub pose: Pose,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TransformStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// The frame this transform places in the parent.
    pub child_frame_id: String,
    /// Child in parent.
    pub transform: Pose,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CompressedImage {
    /// Stamp and camera frame.
    pub header: Header,
    /// `jpeg` or `png`.
    pub format: String,
    /// The compressed image.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `std_msgs/msg/ColorRGBA`, 0 to 1.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ColorRgba {
    /// Red.
    pub r: f32,
    /// Green.
    pub g: f32,
    /// Blue.
    pub b: f32,
    /// Opacity.
    pub a: f32,
}

/// `visualization_msgs/msg/UVCoordinate`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct UvCoordinate {
    /// u
    pub u: f32,
    /// v
    pub v: f32,
}

/// `visualization_msgs/msg/MeshFile`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MeshFile {
    /// File name (its extension says the format).
    pub filename: String,
    /// The file.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `visualization_msgs/msg/Marker` (Jazzy: with the texture and embedded-mesh fields).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Marker {
    /// Stamp and frame.
    pub header: Header,
    /// Namespace; with `id` it names the marker.
    pub ns: String,
    /// Id within the namespace.
    pub id: i32,
    /// Shape ([`Marker::TRIANGLE_LIST`], ...).
    #[serde(rename = "type")]
    pub kind: i32,
    /// [`Marker::ADD`] or [`Marker::DELETE`].
    pub action: i32,
    /// Pose of the points' frame in the header's frame.
    pub pose: Pose,
    /// Scale (1 for triangle lists).
    pub scale: Vec3,
    /// Colour when `colors` is empty.
    pub color: ColorRgba,
    /// How long the marker lasts; 0 is forever.
    pub lifetime: Time,
    /// Re-transform with the frame every update.
    pub frame_locked: bool,
    /// Triangle corners, three per triangle, metres.
    pub points: Vec<Vec3>,
    /// One colour per point.
    pub colors: Vec<ColorRgba>,
    /// Texture URI (unused).
    pub texture_resource: String,
    /// Embedded texture (unused).
    pub texture: CompressedImage,
    /// Texture coordinates (unused).
    pub uv_coordinates: Vec<UvCoordinate>,
    /// Text (unused).
    pub text: String,
    /// Mesh URI (unused).
    pub mesh_resource: String,
    /// Embedded mesh (unused).
    pub mesh_file: MeshFile,
    /// Use the mesh's materials (unused).
    pub mesh_use_embedded_materials: bool,
}

impl Marker {
    /// `type`: a list of triangles.
    pub const TRIANGLE_LIST: i32 = 11;
    /// `action`: add or replace.
    pub const ADD: i32 = 0;
    /// `action`: remove.
    pub const DELETE: i32 = 2;
}

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct KeyValue {
    /// Key.
    pub key: String,
    /// Value.
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DiagnosticStatus {
    /// [`DiagnosticStatus::OK`], `WARN`, `ERROR` or `STALE`.
    pub level: u8,
    /// What this is the status of.
    pub name: String,
    /// One line for people.
    pub message: String,
    /// The device.
    pub hardware_id: String,
    /// The figures.
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    /// Level: all good.
    pub const OK: u8 = 0;
    /// Level: working, degraded.
    pub const WARN: u8 = 1;
    /// Level: not working.
    pub const ERROR: u8 = 2;
}

/// `diagnostic_msgs/msg/DiagnosticArray`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DiagnosticArray {
    /// Stamp.
    pub header: Header,
    /// One entry per part.
    pub status: Vec<DiagnosticStatus>,
}

/// A message type that can be published: its ROS name (for the type hash and DDS name).
pub trait Message: Serialize {
    /// `package/msg/Name`.
    const NAME: &'static str;
}

impl Message for PoseStamped {
    const NAME: &'static str = "geometry_msgs/msg/PoseStamped";
}
impl Message for TfMessage {
    const NAME: &'static str = "tf2_msgs/msg/TFMessage";
}
impl Message for CompressedImage {
    const NAME: &'static str = "sensor_msgs/msg/CompressedImage";
}
impl Message for Marker {
    const NAME: &'static str = "visualization_msgs/msg/Marker";
}
impl Message for DiagnosticArray {
    const NAME: &'static str = "diagnostic_msgs/msg/DiagnosticArray";
}

/// The payload of `msg`: encapsulation header and CDR body. `size_hint` bytes are reserved.
pub fn encode<M: Message>(msg: &M, size_hint: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(size_hint + 4);
    out.extend_from_slice(&CDR_LE);
    // The body's alignment counts from its own start, which a separate buffer gives; the
    // serializer only fails on writer errors, and a Vec never fails.
    let body = cdr_encoding::to_vec_with_size_hint::<M, byteorder::LittleEndian>(msg, size_hint).unwrap_or_default();
    out.extend_from_slice(&body);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_stamped_bytes_follow_cdr() {
        let m = PoseStamped {
            header: Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "w".into() },
            pose: Pose { position: Vec3 { x: 1.5, y: 0.0, z: 0.0 }, orientation: Quaternion::default() },
        };
        let b = encode(&m, 0);
        let mut want = CDR_LE.to_vec();
        want.extend_from_slice(&1i32.to_le_bytes());
        want.extend_from_slice(&2u32.to_le_bytes());
        want.extend_from_slice(&2u32.to_le_bytes()); // "w" and its NUL
        want.extend_from_slice(b"w\0");
        want.extend_from_slice(&[0; 2]); // body offset 14 → 16, the 8-byte boundary
        for v in [1.5f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(b, want);
    }

    #[test]
    fn byte_sequences_are_a_count_and_the_bytes() {
        let m = CompressedImage { header: Header::default(), format: "jpeg".into(), data: vec![9, 8, 7] };
        let b = encode(&m, 0);
        // stamp 8, frame_id: len 4 + NUL 1 → 13, pad to 16, "jpeg\0" len at 16, text 20..25,
        // pad to 28, count 3, data.
        assert_eq!(&b[4 + 8..4 + 13], &[1, 0, 0, 0, 0]);
        assert_eq!(&b[4 + 16..4 + 25], &[5, 0, 0, 0, b'j', b'p', b'e', b'g', 0]);
        assert_eq!(&b[4 + 28..], &[3, 0, 0, 0, 9, 8, 7]);
    }

    #[test]
    fn unix_time_splits_into_seconds_and_nanoseconds() {
        assert_eq!(Time::from_unix_ns(1_700_000_000_123_456_789), Time { sec: 1_700_000_000, nanosec: 123_456_789 });
        assert_eq!(Time::from_unix_ns(u64::MAX).sec, i32::MAX);
    }
}
