//! Mesh encodings: binary glTF 2.0 (GLB) for subscribers and viewers, PLY for tools.
//!
//! GLB layout: one glTF node per chunk (named `chunk <id>`, with `extras`
//! `{"chunk": "<id>", "version": n, "keyframe": k, "t_source_s": t}`), each with one triangle
//! primitive: `POSITION` (f32 ×3, millimetres, world frame), `NORMAL` (f32 ×3), `COLOR_0`
//! (normalised u8 RGBA) and `u32` indices. The chunk nodes hang under one root node,
//! `endo-world`, that scales millimetres to metres and turns the camera convention (x right,
//! y down, z forward) into glTF's (y up): a viewer shows the map the right way up in metres,
//! while a program that reads the accessors gets the appliance's world coordinates unchanged.

use super::volume::{ChunkId, Mesh};
use gltf::json;
use gltf::json::validation::{Checked, USize64};
use std::io::Write;

/// Why a mesh could not be encoded or written.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The mesh is larger than glTF's 32-bit sizes allow.
    #[error("mesh too large for GLB: {0} bytes of buffer")]
    TooLarge(usize),
    /// JSON serialisation failed.
    #[error("cannot encode glTF JSON: {0}")]
    Json(String),
    /// Writing failed.
    #[error("cannot write {file}: {source}")]
    Io {
        /// The file.
        file: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Metadata of one chunk in a GLB.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkMeta {
    /// Stable chunk id.
    pub id: ChunkId,
    /// Increments each time the chunk is meshed again.
    pub version: u32,
    /// The keyframe whose fusion produced this version.
    pub keyframe_id: u32,
    /// Source clock of that keyframe, seconds.
    pub t_source_s: f64,
}

fn pad4(buf: &mut Vec<u8>) {
    while !buf.len().is_multiple_of(4) {
        buf.push(0);
    }
}

fn view(
    root: &mut json::Root,
    offset: usize,
    len: usize,
    target: json::buffer::Target,
) -> json::Index<json::buffer::View> {
    root.push(json::buffer::View {
        buffer: json::Index::new(0),
        byte_length: USize64::from(len),
        byte_offset: Some(USize64::from(offset)),
        byte_stride: None,
        name: None,
        target: Some(Checked::Valid(target)),
        extensions: None,
        extras: Default::default(),
    })
}

fn accessor(
    root: &mut json::Root,
    view: json::Index<json::buffer::View>,
    count: usize,
    component: json::accessor::ComponentType,
    type_: json::accessor::Type,
    normalized: bool,
    bounds: Option<([f32; 3], [f32; 3])>,
) -> json::Index<json::Accessor> {
    root.push(json::Accessor {
        buffer_view: Some(view),
        byte_offset: None,
        count: USize64::from(count),
        component_type: Checked::Valid(json::accessor::GenericComponentType(component)),
        extensions: None,
        extras: Default::default(),
        type_: Checked::Valid(type_),
        min: bounds.map(|(lo, _)| serde_json::json!(lo)),
        max: bounds.map(|(_, hi)| serde_json::json!(hi)),
        name: None,
        normalized,
        sparse: None,
    })
}

/// Encodes chunks as one GLB (an empty list gives a valid file with an empty scene).
pub fn glb(chunks: &[(ChunkMeta, &Mesh)]) -> Result<Vec<u8>, EncodeError> {
    use json::accessor::{ComponentType, Type};
    use json::buffer::Target;
    let mut root = json::Root {
        asset: json::Asset {
            generator: Some(format!("endo-edge {}", env!("CARGO_PKG_VERSION"))),
            version: "2.0".into(),
            ..Default::default()
        },
        ..Default::default()
    };
    let material = root.push(json::Material {
        name: Some("vertex-colour".into()),
        double_sided: true,
        pbr_metallic_roughness: json::material::PbrMetallicRoughness {
            metallic_factor: json::material::StrengthFactor(0.0),
            roughness_factor: json::material::StrengthFactor(0.8),
            ..Default::default()
        },
        ..Default::default()
    });
    let mut bin: Vec<u8> = Vec::new();
    let mut children = Vec::new();
    for (meta, mesh) in chunks {
        if mesh.positions.is_empty() || mesh.indices.is_empty() {
            continue;
        }
        let n = mesh.positions.len();
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &mesh.positions {
            for i in 0..3 {
                lo[i] = lo[i].min(p[i]);
                hi[i] = hi[i].max(p[i]);
            }
        }
        let off = bin.len();
        for p in &mesh.positions {
            for v in p {
                bin.extend_from_slice(&v.to_le_bytes());
            }
        }
        let pos_view = view(&mut root, off, bin.len() - off, Target::ArrayBuffer);
        let off = bin.len();
        for p in &mesh.normals {
            for v in p {
                bin.extend_from_slice(&v.to_le_bytes());
            }
        }
        let nrm_view = view(&mut root, off, bin.len() - off, Target::ArrayBuffer);
        let off = bin.len();
        for c in &mesh.colours {
            bin.extend_from_slice(&[c[0], c[1], c[2], 255]);
        }
        let col_view = view(&mut root, off, bin.len() - off, Target::ArrayBuffer);
        let off = bin.len();
        for i in &mesh.indices {
            bin.extend_from_slice(&i.to_le_bytes());
        }
        let idx_view = view(&mut root, off, bin.len() - off, Target::ElementArrayBuffer);
        pad4(&mut bin);
        let pos = accessor(&mut root, pos_view, n, ComponentType::F32, Type::Vec3, false, Some((lo, hi)));
        let nrm = accessor(&mut root, nrm_view, mesh.normals.len(), ComponentType::F32, Type::Vec3, false, None);
        let col = accessor(&mut root, col_view, mesh.colours.len(), ComponentType::U8, Type::Vec4, true, None);
        let idx = accessor(&mut root, idx_view, mesh.indices.len(), ComponentType::U32, Type::Scalar, false, None);
        let mut attributes = std::collections::BTreeMap::new();
        attributes.insert(Checked::Valid(json::mesh::Semantic::Positions), pos);
        if mesh.normals.len() == n {
            attributes.insert(Checked::Valid(json::mesh::Semantic::Normals), nrm);
        }
        if mesh.colours.len() == n {
            attributes.insert(Checked::Valid(json::mesh::Semantic::Colors(0)), col);
        }
        let m = root.push(json::Mesh {
            name: Some(format!("chunk {}", meta.id)),
            primitives: vec![json::mesh::Primitive {
                attributes,
                extensions: None,
                extras: Default::default(),
                indices: Some(idx),
                material: Some(material),
                mode: Checked::Valid(json::mesh::Mode::Triangles),
                targets: None,
            }],
            weights: None,
            extensions: None,
            extras: Default::default(),
        });
        let extras = serde_json::value::to_raw_value(&serde_json::json!({
            "chunk": meta.id.to_string(),
            "version": meta.version,
            "keyframe": meta.keyframe_id,
            "t_source_s": meta.t_source_s,
        }))
        .map_err(|e| EncodeError::Json(e.to_string()))?;
        children.push(root.push(json::Node {
            mesh: Some(m),
            name: Some(format!("chunk {}", meta.id)),
            extras: Some(extras),
            ..Default::default()
        }));
    }
    if bin.len() > u32::MAX as usize / 2 {
        return Err(EncodeError::TooLarge(bin.len()));
    }
    // Millimetres to metres, and camera axes (y down, z forward) to glTF's (y up, z back):
    // a half turn about x.
    let world = root.push(json::Node {
        name: Some("endo-world".into()),
        rotation: Some(json::scene::UnitQuaternion([1.0, 0.0, 0.0, 0.0])),
        scale: Some([0.001, 0.001, 0.001]),
        children: (!children.is_empty()).then_some(children),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        nodes: vec![world],
        name: Some("endo-edge map".into()),
        extensions: None,
        extras: Default::default(),
    });
    root.scene = Some(scene);
    if !bin.is_empty() {
        root.push(json::Buffer {
            byte_length: USize64::from(bin.len()),
            uri: None,
            name: None,
            extensions: None,
            extras: Default::default(),
        });
    }
    let text = json::serialize::to_vec(&root).map_err(|e| EncodeError::Json(e.to_string()))?;
    let mut json_bytes = text;
    while !json_bytes.len().is_multiple_of(4) {
        json_bytes.push(b' ');
    }
    let glb = gltf::binary::Glb {
        header: gltf::binary::Header { magic: *b"glTF", version: 2, length: 0 },
        json: std::borrow::Cow::Owned(json_bytes),
        bin: (!bin.is_empty()).then_some(std::borrow::Cow::Owned(bin)),
    };
    glb.to_vec().map_err(|e| EncodeError::Json(e.to_string()))
}

/// Why a GLB could not be read.
#[derive(Debug, thiserror::Error)]
#[error("not a valid endo-edge GLB: {0}")]
pub struct GlbError(String);

/// Reads a GLB written by [`glb`] (or any GLB of triangle meshes): every node named
/// `chunk <id>` becomes one chunk with its metadata from the node's `extras`; other meshes get
/// id `0_0_0`. Positions, normals and colours are read as stored (millimetres, world frame, for
/// endo-edge's own files). Indices that point past the vertices, a missing binary chunk and
/// non-triangle primitives are errors: a decoded mesh is always safe to use.
pub fn read_glb(bytes: &[u8]) -> Result<Vec<(ChunkMeta, Mesh)>, GlbError> {
    let fail = |m: String| GlbError(m);
    let doc = gltf::Gltf::from_slice(bytes).map_err(|e| fail(e.to_string()))?;
    let blob = doc.blob.as_deref();
    let mut out = Vec::new();
    for node in doc.nodes() {
        let Some(mesh) = node.mesh() else { continue };
        let name = node.name().unwrap_or("");
        let id = match name.strip_prefix("chunk ") {
            Some(id) => id.parse::<ChunkId>().map_err(fail)?,
            None => ChunkId([0, 0, 0]),
        };
        let mut meta = ChunkMeta { id, version: 0, keyframe_id: 0, t_source_s: 0.0 };
        if let Some(extras) = node.extras() {
            let v: serde_json::Value =
                serde_json::from_str(extras.get()).map_err(|e| fail(format!("node `{name}` extras: {e}")))?;
            meta.version = v["version"].as_u64().and_then(|x| u32::try_from(x).ok()).unwrap_or(0);
            meta.keyframe_id = v["keyframe"].as_u64().and_then(|x| u32::try_from(x).ok()).unwrap_or(0);
            meta.t_source_s = v["t_source_s"].as_f64().unwrap_or(0.0);
        }
        let mut m = Mesh::default();
        for prim in mesh.primitives() {
            if prim.mode() != gltf::mesh::Mode::Triangles {
                return Err(fail(format!("node `{name}`: only triangle primitives are supported")));
            }
            let reader = prim.reader(|b| if b.index() == 0 { blob } else { None });
            let base = m.positions.len();
            let positions: Vec<[f32; 3]> =
                reader.read_positions().ok_or_else(|| fail(format!("node `{name}`: no POSITION data")))?.collect();
            let n = positions.len();
            if positions.iter().flatten().any(|v| !v.is_finite()) {
                return Err(fail(format!("node `{name}`: non-finite vertex position")));
            }
            let normals: Vec<[f32; 3]> = reader.read_normals().map(|r| r.collect()).unwrap_or_default();
            let colours: Vec<[u8; 3]> = reader.read_colors(0).map(|r| r.into_rgb_u8().collect()).unwrap_or_default();
            let indices: Vec<u32> = match reader.read_indices() {
                Some(r) => r.into_u32().collect(),
                None => (0..u32::try_from(n).map_err(|_| fail("too many vertices".into()))?).collect(),
            };
            if !indices.len().is_multiple_of(3) {
                return Err(fail(format!("node `{name}`: {} indices is not whole triangles", indices.len())));
            }
            if let Some(bad) = indices.iter().find(|&&i| i as usize >= n) {
                return Err(fail(format!("node `{name}`: index {bad} past the {n} vertices")));
            }
            m.positions.extend_from_slice(&positions);
            if normals.len() == n {
                m.normals.extend_from_slice(&normals);
            } else {
                m.normals.extend(std::iter::repeat_n([0.0; 3], n));
            }
            if colours.len() == n {
                m.colours.extend_from_slice(&colours);
            } else {
                m.colours.extend(std::iter::repeat_n([200; 3], n));
            }
            let base = u32::try_from(base).map_err(|_| fail("too many vertices".into()))?;
            m.indices.extend(indices.iter().map(|i| i + base));
        }
        out.push((meta, m));
    }
    Ok(out)
}

/// Writes `mesh` as binary little-endian PLY: `x y z nx ny nz` as float, `red green blue` as
/// uchar, faces as `uchar` counts with `uint` indices.
pub fn write_ply(mesh: &Mesh, mut w: impl Write) -> std::io::Result<()> {
    let n = mesh.positions.len();
    let f = mesh.indices.len() / 3;
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment endo-edge map, millimetres, T_world of the first camera\n\
         element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         element face {f}\nproperty list uchar uint vertex_indices\nend_header\n"
    )?;
    let mut buf = Vec::with_capacity(n * 27 + f * 13);
    for i in 0..n {
        for v in mesh.positions[i] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        for v in mesh.normals.get(i).copied().unwrap_or([0.0; 3]) {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        buf.extend_from_slice(&mesh.colours.get(i).copied().unwrap_or([200; 3]));
    }
    for t in mesh.indices.chunks_exact(3) {
        buf.push(3);
        for i in t {
            buf.extend_from_slice(&i.to_le_bytes());
        }
    }
    w.write_all(&buf)?;
    w.flush()
}

/// Writes `mesh` to `path`: GLB for `.glb`, PLY otherwise.
pub fn write_file(path: &std::path::Path, chunks: &[(ChunkMeta, &Mesh)]) -> Result<(), EncodeError> {
    let io = |source| EncodeError::Io { file: path.display().to_string(), source };
    let is_glb = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("glb"));
    if is_glb {
        let bytes = glb(chunks)?;
        std::fs::write(path, bytes).map_err(io)
    } else {
        let mut all = Mesh::default();
        for (_, m) in chunks {
            all.append(m);
        }
        let file = std::fs::File::create(path).map_err(io)?;
        write_ply(&all, std::io::BufWriter::new(file)).map_err(io)
    }
}

/// Why a PLY file could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {reason}")]
pub struct PlyError {
    /// The file.
    pub file: String,
    /// What is wrong.
    pub reason: String,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
    fn read(self, b: &[u8]) -> f64 {
        let a = |n: usize| -> [u8; 8] {
            let mut x = [0u8; 8];
            x[..n].copy_from_slice(&b[..n]);
            x
        };
        match self {
            Self::I8 => f64::from(b[0] as i8),
            Self::U8 => f64::from(b[0]),
            Self::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
            Self::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
            Self::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Self::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Self::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Self::F64 => f64::from_le_bytes(a(8)),
        }
    }
}

/// Reads a triangle mesh from a PLY file (ASCII or binary little-endian): vertex `x y z`,
/// optional `nx ny nz` and `red green blue`, and faces (polygons are fanned into triangles).
/// Used to compare meshes made by other tools.
pub fn read_ply(path: &std::path::Path) -> Result<Mesh, PlyError> {
    let file = path.display().to_string();
    let fail = |reason: String| PlyError { file: file.clone(), reason };
    let data = std::fs::read(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    let end = data.windows(11).position(|w| w == b"end_header\n").ok_or_else(|| fail("no `end_header` line".into()))?;
    let header = std::str::from_utf8(&data[..end]).map_err(|_| fail("header is not text".into()))?;
    let mut body = &data[end + 11..];
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(fail("not a PLY file (no `ply` magic)".into()));
    }
    let mut ascii = false;
    // (name, count, properties: (name, type, list count type))
    type Property = (String, Scalar, Option<Scalar>);
    let mut elements: Vec<(String, usize, Vec<Property>)> = Vec::new();
    for line in lines {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["format", "ascii", _] => ascii = true,
            ["format", "binary_little_endian", _] => ascii = false,
            ["format", other, _] => {
                return Err(fail(format!("format `{other}` is not supported (ascii or binary_little_endian)")));
            }
            ["element", name, n] => {
                let n = n.parse().map_err(|_| fail(format!("element `{name}`: bad count `{n}`")))?;
                elements.push((name.to_string(), n, Vec::new()));
            }
            ["property", "list", c, v, name] => {
                let (c, v) = (Scalar::parse(c), Scalar::parse(v));
                let (Some(c), Some(v), Some(e)) = (c, v, elements.last_mut()) else {
                    return Err(fail(format!("bad list property `{line}`")));
                };
                e.2.push((name.to_string(), v, Some(c)));
            }
            ["property", ty, name] => {
                let (Some(ty), Some(e)) = (Scalar::parse(ty), elements.last_mut()) else {
                    return Err(fail(format!("bad property `{line}`")));
                };
                e.2.push((name.to_string(), ty, None));
            }
            _ => {}
        }
    }
    let text = if ascii { std::str::from_utf8(body).map_err(|_| fail("ASCII body is not text".into()))? } else { "" };
    let mut words = text.split_ascii_whitespace();
    let mut next = |ty: Scalar, body: &mut &[u8]| -> Result<f64, String> {
        if ascii {
            words.next().and_then(|w| w.parse::<f64>().ok()).ok_or_else(|| "truncated or bad number".to_string())
        } else {
            let n = ty.size();
            if body.len() < n {
                return Err("file ends early".into());
            }
            let v = ty.read(body);
            *body = &body[n..];
            Ok(v)
        }
    };
    let mut mesh = Mesh::default();
    for (name, count, props) in &elements {
        // An element without properties holds no data, whatever count it claims.
        if props.is_empty() {
            continue;
        }
        for _ in 0..*count {
            let mut vals = [f64::NAN; 9];
            let mut poly: Vec<u32> = Vec::new();
            for (pname, ty, list) in props {
                if let Some(ct) = list {
                    let n = next(*ct, &mut body).map_err(&fail)? as usize;
                    poly.clear();
                    for _ in 0..n {
                        poly.push(next(*ty, &mut body).map_err(&fail)? as u32);
                    }
                    continue;
                }
                let v = next(*ty, &mut body).map_err(&fail)?;
                let slot = ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"].iter().position(|n| n == pname);
                if let Some(i) = slot {
                    vals[i] = v;
                }
            }
            match name.as_str() {
                "vertex" => {
                    if vals[..3].iter().any(|v| !v.is_finite()) {
                        return Err(fail("a vertex lacks finite x, y, z".into()));
                    }
                    mesh.positions.push([vals[0] as f32, vals[1] as f32, vals[2] as f32]);
                    mesh.normals.push(if vals[3].is_finite() {
                        [vals[3] as f32, vals[4] as f32, vals[5] as f32]
                    } else {
                        [0.0; 3]
                    });
                    mesh.colours.push(if vals[6].is_finite() {
                        [vals[6] as u8, vals[7] as u8, vals[8] as u8]
                    } else {
                        [200; 3]
                    });
                }
                "face" => {
                    for k in 1..poly.len().saturating_sub(1) {
                        mesh.indices.extend_from_slice(&[poly[0], poly[k], poly[k + 1]]);
                    }
                }
                _ => {}
            }
        }
    }
    let n = mesh.positions.len() as u32;
    if mesh.indices.iter().any(|&i| i >= n) {
        return Err(fail(format!("a face refers to a vertex beyond the {n} vertices")));
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad() -> Mesh {
        Mesh {
            positions: vec![[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [1.0, 1.0, 10.0], [0.0, 1.0, 10.0]],
            normals: vec![[0.0, 0.0, -1.0]; 4],
            colours: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]],
            indices: vec![0, 1, 2, 0, 2, 3],
        }
    }

    #[test]
    fn glb_round_trips_and_rejects_damage() {
        let m = quad();
        let meta = ChunkMeta { id: ChunkId([-2, 3, 0]), version: 7, keyframe_id: 4, t_source_s: 1.5 };
        let bytes = glb(&[(meta, &m)]).expect("encode");
        let back = read_glb(&bytes).expect("decode");
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].0, meta);
        assert_eq!(back[0].1.positions, m.positions);
        assert_eq!(back[0].1.colours, m.colours);
        assert_eq!(back[0].1.indices, m.indices);
        assert!(read_glb(&bytes[..bytes.len() / 2]).is_err(), "truncated");
        assert!(read_glb(b"not a glb at all").is_err());
        let mut bad = bytes.clone();
        // The last index is the final 4 bytes of the binary chunk: point it past the vertices.
        let n = bad.len();
        bad[n - 4..].copy_from_slice(&99u32.to_le_bytes());
        let e = read_glb(&bad).expect_err("index past the vertices").to_string();
        assert!(e.contains("past the 4 vertices"), "{e}");
    }

    #[test]
    fn ply_round_trips() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("q.ply");
        let m = quad();
        write_file(&path, &[(ChunkMeta { id: ChunkId([0, 0, 0]), version: 1, keyframe_id: 0, t_source_s: 0.0 }, &m)])
            .expect("write");
        assert_eq!(read_ply(&path).expect("read"), m);
    }

    #[test]
    fn broken_ply_is_named_and_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("bad.ply");
        std::fs::write(&path, b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 1 1\n3 0 1 7\n").expect("write");
        let e = read_ply(&path).expect_err("index 7 is out of range").to_string();
        assert!(e.contains("bad.ply") && e.contains("beyond"), "{e}");
        std::fs::write(&path, b"not a mesh").expect("write");
        assert!(read_ply(&path).is_err());
    }

    #[test]
    fn glb_parses_back_as_valid_gltf() {
        let m = quad();
        let meta = ChunkMeta { id: ChunkId([1, -2, 3]), version: 4, keyframe_id: 9, t_source_s: 1.5 };
        let bytes = glb(&[(meta, &m)]).expect("encode");
        let g = gltf::Gltf::from_slice(&bytes).expect("valid glTF 2.0");
        let blob = g.blob.as_deref().expect("BIN chunk");
        let mesh = g.meshes().next().expect("one mesh");
        let prim = mesh.primitives().next().expect("one primitive");
        let reader = prim.reader(|_| Some(blob));
        let pos: Vec<[f32; 3]> = reader.read_positions().expect("positions").collect();
        assert_eq!(pos, m.positions);
        let idx: Vec<u32> = reader.read_indices().expect("indices").into_u32().collect();
        assert_eq!(idx, m.indices);
        let col: Vec<[u8; 4]> = reader.read_colors(0).expect("colours").into_rgba_u8().collect();
        assert_eq!(col[1], [0, 255, 0, 255]);
        let node = g.nodes().find(|n| n.mesh().is_some()).expect("chunk node");
        assert_eq!(node.name(), Some("chunk 1_-2_3"));
        let extras = node.extras().as_ref().expect("extras").get();
        assert!(extras.contains("\"version\":4"), "{extras}");
        // An empty map is still a valid file.
        let empty = glb(&[]).expect("encode");
        assert!(gltf::Gltf::from_slice(&empty).is_ok());
    }
}
