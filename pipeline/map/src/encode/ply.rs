//! PLY: binary little-endian writing, and reading of ASCII and binary PLY with the vertex
//! and face elements checked before they are used.

use super::EncodeError;
use crate::volume::Mesh;
use std::io::Write;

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

/// A property: name, type, and the count type when it is a list.
type Property = (String, Scalar, Option<Scalar>);
/// An element: name, count, properties.
type Element = (String, usize, Vec<Property>);

/// The header after the `ply` line: whether the body is ASCII, and the elements.
fn parse_header<'a>(lines: impl Iterator<Item = &'a str>) -> Result<(bool, Vec<Element>), String> {
    let mut ascii = false;
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["format", "ascii", _] => ascii = true,
            ["format", "binary_little_endian", _] => ascii = false,
            ["format", other, _] => {
                return Err(format!("format `{other}` is not supported (ascii or binary_little_endian)"));
            }
            ["element", name, n] => {
                let n = n.parse().map_err(|_| format!("element `{name}`: bad count `{n}`"))?;
                elements.push((name.to_string(), n, Vec::new()));
            }
            ["property", "list", c, v, name] => {
                let (c, v) = (Scalar::parse(c), Scalar::parse(v));
                let (Some(c), Some(v), Some(e)) = (c, v, elements.last_mut()) else {
                    return Err(format!("bad list property `{line}`"));
                };
                e.2.push((name.to_string(), v, Some(c)));
            }
            ["property", ty, name] => {
                let (Some(ty), Some(e)) = (Scalar::parse(ty), elements.last_mut()) else {
                    return Err(format!("bad property `{line}`"));
                };
                e.2.push((name.to_string(), ty, None));
            }
            _ => {}
        }
    }
    Ok((ascii, elements))
}

/// The body's values, one at a time: words of an ASCII body, or little-endian scalars.
struct Body<'a> {
    words: Option<std::str::SplitAsciiWhitespace<'a>>,
    bytes: &'a [u8],
}

impl Body<'_> {
    fn next(&mut self, ty: Scalar) -> Result<f64, String> {
        if let Some(words) = &mut self.words {
            return words
                .next()
                .and_then(|w| w.parse::<f64>().ok())
                .ok_or_else(|| "truncated or bad number".to_string());
        }
        let n = ty.size();
        if self.bytes.len() < n {
            return Err("file ends early".into());
        }
        let v = ty.read(self.bytes);
        self.bytes = &self.bytes[n..];
        Ok(v)
    }
}

/// Appends a vertex from its `x y z nx ny nz red green blue` values (NaN where absent).
fn push_vertex(mesh: &mut Mesh, vals: &[f64; 9]) -> Result<(), String> {
    if vals[..3].iter().any(|v| !v.is_finite()) {
        return Err("a vertex lacks finite x, y, z".into());
    }
    mesh.positions.push([vals[0] as f32, vals[1] as f32, vals[2] as f32]);
    mesh.normals.push(if vals[3].is_finite() { [vals[3] as f32, vals[4] as f32, vals[5] as f32] } else { [0.0; 3] });
    mesh.colours.push(if vals[6].is_finite() { [vals[6] as u8, vals[7] as u8, vals[8] as u8] } else { [200; 3] });
    Ok(())
}

/// Reads every element of the body into `mesh`: vertices, and faces fanned into triangles.
fn read_elements(elements: &[Element], body: &mut Body<'_>, mesh: &mut Mesh) -> Result<(), String> {
    for (name, count, props) in elements {
        // An element without properties holds no data, whatever count it claims.
        if props.is_empty() {
            continue;
        }
        for _ in 0..*count {
            let mut vals = [f64::NAN; 9];
            let mut poly: Vec<u32> = Vec::new();
            for (pname, ty, list) in props {
                if let Some(ct) = list {
                    let n = body.next(*ct)? as usize;
                    poly.clear();
                    for _ in 0..n {
                        poly.push(body.next(*ty)? as u32);
                    }
                    continue;
                }
                let v = body.next(*ty)?;
                let slot = ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"].iter().position(|n| n == pname);
                if let Some(i) = slot {
                    vals[i] = v;
                }
            }
            match name.as_str() {
                "vertex" => push_vertex(mesh, &vals)?,
                "face" => {
                    for k in 1..poly.len().saturating_sub(1) {
                        mesh.indices.extend_from_slice(&[poly[0], poly[k], poly[k + 1]]);
                    }
                }
                _ => {}
            }
        }
    }
    Ok(())
}

/// Reads a triangle mesh from a PLY file (ASCII or binary little-endian): vertex `x y z`,
/// optional `nx ny nz` and `red green blue`, and faces (polygons are fanned into triangles).
/// Used to compare meshes made by other tools.
pub fn read_ply(path: &std::path::Path) -> Result<Mesh, EncodeError> {
    let file = path.display().to_string();
    let data = std::fs::read(path)
        .map_err(|e| EncodeError::Ply { file: file.clone(), reason: format!("cannot read: {e}") })?;
    parse_ply(&file, &data)
}

/// Parses PLY bytes as [`read_ply`] reads a file; `file` names them in errors.
pub fn parse_ply(file: &str, data: &[u8]) -> Result<Mesh, EncodeError> {
    let fail = |reason: String| EncodeError::Ply { file: file.to_string(), reason };
    let end = data.windows(11).position(|w| w == b"end_header\n").ok_or_else(|| fail("no `end_header` line".into()))?;
    let header = std::str::from_utf8(&data[..end]).map_err(|_| fail("header is not text".into()))?;
    let bytes = &data[end + 11..];
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(fail("not a PLY file (no `ply` magic)".into()));
    }
    let (ascii, elements) = parse_header(lines).map_err(&fail)?;
    let words = if ascii {
        Some(std::str::from_utf8(bytes).map_err(|_| fail("ASCII body is not text".into()))?.split_ascii_whitespace())
    } else {
        None
    };
    let mut mesh = Mesh::default();
    read_elements(&elements, &mut Body { words, bytes }, &mut mesh).map_err(&fail)?;
    let n = mesh.positions.len() as u32;
    if mesh.indices.iter().any(|&i| i >= n) {
        return Err(fail(format!("a face refers to a vertex beyond the {n} vertices")));
    }
    Ok(mesh)
}
