//! Type descriptions of the published messages and their RIHS01 type hashes.
//!
//! ROS 2 (Iron and later) names every message type by a hash of its description: the fields of
//! the type and of every type it refers to, as `type_description_interfaces/TypeDescription`
//! holds them (REP 2011). rmw_zenoh puts that hash in every key expression, so a subscriber of
//! another version of a message never matches. The hash is SHA-256 over one JSON text:
//!
//! ```text
//! {"type_description": {"type_name": "pkg/msg/Name", "fields": [{"name": "f", "type":
//!   {"type_id": 6, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}}, ...]},
//!  "referenced_type_descriptions": [<every nested type, transitively, sorted by name>]}
//! ```
//!
//! written with `", "` and `": "` separators and keys in that order (Python's `json.dumps` in
//! `rosidl_generator_type_description`), without default values and constants. The
//! descriptions below are those of Jazzy (Kilted's are the same for these types); the tests
//! check every hash against the value ROS 2 itself reports.

use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

/// A field's type in `type_description_interfaces/FieldType` terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ty {
    /// `int32`
    I32,
    /// `uint32`
    U32,
    /// `uint8`
    U8,
    /// `byte` (IDL `octet`)
    Byte,
    /// `float32`
    F32,
    /// `float64`
    F64,
    /// `bool`
    Bool,
    /// `string` (unbounded)
    Str,
    /// Another message type, by its full name.
    Nested(&'static str),
    /// An unbounded sequence (`T[]`) of a primitive type or a nested type.
    Seq(&'static Ty),
}

impl Ty {
    /// The `FieldType` id: primitives 1–22, unbounded sequences of them +144.
    fn type_id(self) -> u8 {
        match self {
            Ty::Nested(_) => 1,
            Ty::U8 => 3,
            Ty::I32 => 6,
            Ty::U32 => 7,
            Ty::F32 => 10,
            Ty::F64 => 11,
            Ty::Bool => 15,
            Ty::Byte => 16,
            Ty::Str => 17,
            Ty::Seq(inner) => 144 + inner.type_id(),
        }
    }

    fn nested_name(self) -> &'static str {
        match self {
            Ty::Nested(n) => n,
            Ty::Seq(inner) => inner.nested_name(),
            _ => "",
        }
    }
}

/// One message type: its full name and fields in order.
#[derive(Debug)]
pub struct TypeDesc {
    /// `package/msg/Name`.
    pub name: &'static str,
    /// `(field name, type)` in declaration order.
    pub fields: &'static [(&'static str, Ty)],
}

macro_rules! desc {
    ($name:literal { $($f:literal : $t:expr),* $(,)? }) => {
        TypeDesc { name: $name, fields: &[$(($f, $t)),*] }
    };
}

/// Every type the published messages use, Jazzy's definitions.
pub static TYPES: &[TypeDesc] = &[
    desc!("builtin_interfaces/msg/Time" { "sec": Ty::I32, "nanosec": Ty::U32 }),
    desc!("builtin_interfaces/msg/Duration" { "sec": Ty::I32, "nanosec": Ty::U32 }),
    desc!("std_msgs/msg/Header" { "stamp": Ty::Nested("builtin_interfaces/msg/Time"), "frame_id": Ty::Str }),
    desc!("std_msgs/msg/ColorRGBA" { "r": Ty::F32, "g": Ty::F32, "b": Ty::F32, "a": Ty::F32 }),
    desc!("std_msgs/msg/String" { "data": Ty::Str }),
    desc!("geometry_msgs/msg/Point" { "x": Ty::F64, "y": Ty::F64, "z": Ty::F64 }),
    desc!("geometry_msgs/msg/Vector3" { "x": Ty::F64, "y": Ty::F64, "z": Ty::F64 }),
    desc!("geometry_msgs/msg/Quaternion" { "x": Ty::F64, "y": Ty::F64, "z": Ty::F64, "w": Ty::F64 }),
    desc!("geometry_msgs/msg/Pose" {
        "position": Ty::Nested("geometry_msgs/msg/Point"),
        "orientation": Ty::Nested("geometry_msgs/msg/Quaternion"),
    }),
    desc!("geometry_msgs/msg/PoseStamped" {
        "header": Ty::Nested("std_msgs/msg/Header"),
        "pose": Ty::Nested("geometry_msgs/msg/Pose"),
    }),
    desc!("geometry_msgs/msg/Transform" {
        "translation": Ty::Nested("geometry_msgs/msg/Vector3"),
        "rotation": Ty::Nested("geometry_msgs/msg/Quaternion"),
    }),
    desc!("geometry_msgs/msg/TransformStamped" {
        "header": Ty::Nested("std_msgs/msg/Header"),
        "child_frame_id": Ty::Str,
        "transform": Ty::Nested("geometry_msgs/msg/Transform"),
    }),
    desc!("tf2_msgs/msg/TFMessage" { "transforms": Ty::Seq(&Ty::Nested("geometry_msgs/msg/TransformStamped")) }),
    desc!("sensor_msgs/msg/CompressedImage" {
        "header": Ty::Nested("std_msgs/msg/Header"),
        "format": Ty::Str,
        "data": Ty::Seq(&Ty::U8),
    }),
    desc!("visualization_msgs/msg/UVCoordinate" { "u": Ty::F32, "v": Ty::F32 }),
    desc!("visualization_msgs/msg/MeshFile" { "filename": Ty::Str, "data": Ty::Seq(&Ty::U8) }),
    desc!("visualization_msgs/msg/Marker" {
        "header": Ty::Nested("std_msgs/msg/Header"),
        "ns": Ty::Str,
        "id": Ty::I32,
        "type": Ty::I32,
        "action": Ty::I32,
        "pose": Ty::Nested("geometry_msgs/msg/Pose"),
        "scale": Ty::Nested("geometry_msgs/msg/Vector3"),
        "color": Ty::Nested("std_msgs/msg/ColorRGBA"),
        "lifetime": Ty::Nested("builtin_interfaces/msg/Duration"),
        "frame_locked": Ty::Bool,
        "points": Ty::Seq(&Ty::Nested("geometry_msgs/msg/Point")),
        "colors": Ty::Seq(&Ty::Nested("std_msgs/msg/ColorRGBA")),
        "texture_resource": Ty::Str,
        "texture": Ty::Nested("sensor_msgs/msg/CompressedImage"),
        "uv_coordinates": Ty::Seq(&Ty::Nested("visualization_msgs/msg/UVCoordinate")),
        "text": Ty::Str,
        "mesh_resource": Ty::Str,
        "mesh_file": Ty::Nested("visualization_msgs/msg/MeshFile"),
        "mesh_use_embedded_materials": Ty::Bool,
    }),
    desc!("diagnostic_msgs/msg/KeyValue" { "key": Ty::Str, "value": Ty::Str }),
    desc!("diagnostic_msgs/msg/DiagnosticStatus" {
        "level": Ty::Byte,
        "name": Ty::Str,
        "message": Ty::Str,
        "hardware_id": Ty::Str,
        "values": Ty::Seq(&Ty::Nested("diagnostic_msgs/msg/KeyValue")),
    }),
    desc!("diagnostic_msgs/msg/DiagnosticArray" {
        "header": Ty::Nested("std_msgs/msg/Header"),
        "status": Ty::Seq(&Ty::Nested("diagnostic_msgs/msg/DiagnosticStatus")),
    }),
];

/// Why a type hash cannot be computed.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum TypeError {
    /// The type, or one it refers to, is not in [`TYPES`].
    #[error("ROS 2 message type `{0}` is not described")]
    Unknown(String),
}

fn find(name: &str) -> Result<&'static TypeDesc, TypeError> {
    TYPES.iter().find(|t| t.name == name).ok_or_else(|| TypeError::Unknown(name.into()))
}

fn push_json_str(out: &mut String, s: &str) {
    // Names are ASCII identifiers and slashes; serde_json escapes anything else as JSON does.
    out.push_str(&serde_json::Value::from(s).to_string());
}

fn push_desc(out: &mut String, t: &TypeDesc) {
    out.push_str("{\"type_name\": ");
    push_json_str(out, t.name);
    out.push_str(", \"fields\": [");
    for (i, (name, ty)) in t.fields.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        out.push_str("{\"name\": ");
        push_json_str(out, name);
        out.push_str(&format!(
            ", \"type\": {{\"type_id\": {}, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": ",
            ty.type_id()
        ));
        push_json_str(out, ty.nested_name());
        out.push_str("}}");
    }
    out.push_str("]}");
}

/// The JSON text whose SHA-256 is the type hash of `name`.
pub fn hashable_json(name: &str) -> Result<String, TypeError> {
    let top = find(name)?;
    // Every nested type, transitively, once, sorted by name.
    let mut refs: BTreeMap<&'static str, &'static TypeDesc> = BTreeMap::new();
    let mut todo: Vec<&'static TypeDesc> = vec![top];
    while let Some(t) = todo.pop() {
        for (_, ty) in t.fields {
            let nested = ty.nested_name();
            if !nested.is_empty() && !refs.contains_key(nested) {
                let d = find(nested)?;
                refs.insert(nested, d);
                todo.push(d);
            }
        }
    }
    let mut out = String::from("{\"type_description\": ");
    push_desc(&mut out, top);
    out.push_str(", \"referenced_type_descriptions\": [");
    for (i, d) in refs.values().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        push_desc(&mut out, d);
    }
    out.push_str("]}");
    Ok(out)
}

/// The RIHS01 type hash of `name` (`RIHS01_` and 64 hex digits).
pub fn type_hash(name: &str) -> Result<String, TypeError> {
    let json = hashable_json(name)?;
    Ok(format!("RIHS01_{}", hex::encode(Sha256::digest(json.as_bytes()))))
}

/// The DDS type name rmw_zenoh puts in key expressions: `pkg/msg/Name` → `pkg::msg::dds_::Name_`.
pub fn dds_name(name: &str) -> String {
    match name.rsplit_once('/') {
        Some((pkg, short)) => format!("{}::dds_::{short}_", pkg.replace('/', "::")),
        None => format!("{name}_"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hashes ROS 2 Jazzy itself reports (`ros2 interface show <type> --show-hash` on a
    /// Jazzy install; the same values are in rosbags' Jazzy type store, which the interop test
    /// asks again at run time).
    const JAZZY: &[(&str, &str)] = &[
        ("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
        ("geometry_msgs/msg/PoseStamped", "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"),
        ("tf2_msgs/msg/TFMessage", "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"),
        ("sensor_msgs/msg/CompressedImage", "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a"),
        ("visualization_msgs/msg/Marker", "RIHS01_45b13ccf791f225962bf74e746f9644518855d783a6f42ba0cc14fde2b4f3ce0"),
        (
            "diagnostic_msgs/msg/DiagnosticArray",
            "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
        ),
    ];

    #[test]
    fn computed_hashes_equal_those_of_ros2_jazzy() {
        for (name, want) in JAZZY {
            assert_eq!(type_hash(name).as_deref(), Ok(*want), "{name}");
        }
    }

    #[test]
    fn a_changed_field_changes_the_hash_and_unknown_types_are_errors() {
        let a = hashable_json("builtin_interfaces/msg/Time").unwrap();
        assert_eq!(
            a,
            "{\"type_description\": {\"type_name\": \"builtin_interfaces/msg/Time\", \"fields\": [{\"name\": \"sec\", \
             \"type\": {\"type_id\": 6, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": \"\"}}, \
             {\"name\": \"nanosec\", \"type\": {\"type_id\": 7, \"capacity\": 0, \"string_capacity\": 0, \
             \"nested_type_name\": \"\"}}]}, \"referenced_type_descriptions\": []}"
        );
        // Duration has Time's fields under another name: another hash.
        assert_ne!(type_hash("builtin_interfaces/msg/Time"), type_hash("builtin_interfaces/msg/Duration"));
        assert_eq!(type_hash("std_msgs/msg/Nope"), Err(TypeError::Unknown("std_msgs/msg/Nope".into())));
    }

    #[test]
    fn dds_names_follow_rmw_zenoh() {
        assert_eq!(dds_name("geometry_msgs/msg/PoseStamped"), "geometry_msgs::msg::dds_::PoseStamped_");
        assert_eq!(dds_name("tf2_msgs/msg/TFMessage"), "tf2_msgs::msg::dds_::TFMessage_");
    }
}
