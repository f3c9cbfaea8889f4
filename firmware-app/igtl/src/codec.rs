//! The OpenIGTLink wire format: the 58-byte header (big-endian, CRC-64 ECMA-182 over the
//! body), and the bodies this appliance sends (`TRANSFORM`, `POLYDATA`, `IMAGE`, `STATUS`) and
//! reads (`GET_*` requests, in header version 1 or 2).
//!
//! Written from the protocol documents (`Documents/Protocol/*.md` of the OpenIGTLink
//! repository) and checked against the byte examples of its test suite (see the tests below).
//! Every decoder checks each length against the bytes it was given and returns an error, never
//! panics: the request reader runs on bytes from the network.

use std::fmt;

/// Size of the message header, every version.
pub const HEADER_SIZE: usize = 58;
/// Size of a `TRANSFORM` body: twelve float32.
pub const TRANSFORM_BODY: usize = 48;
/// Size of a whole `TRANSFORM` message.
pub const TRANSFORM_MESSAGE: usize = HEADER_SIZE + TRANSFORM_BODY;
/// Size of the `IMAGE` body's own header.
pub const IMAGE_HEADER: usize = 72;
/// Size of the `POLYDATA` body's own header.
pub const POLYDATA_HEADER: usize = 40;
/// Size of the fixed part of a `STATUS` body (code, subcode, error name).
pub const STATUS_HEADER: usize = 30;
/// Longest type name.
pub const TYPE_LEN: usize = 12;
/// Longest device name.
pub const DEVICE_LEN: usize = 20;

/// CRC-64 as ECMA-182 defines it (polynomial 0x42F0E1EBA9EA3693, no reflection, initial value
/// and final XOR 0): the CRC of every OpenIGTLink body.
pub const CRC64: crc::Crc<u64> = crc::Crc::<u64>::new(&crc::CRC_64_ECMA_182);

/// `STATUS` codes of the protocol that this appliance uses.
pub mod status_code {
    /// All is well.
    pub const OK: u16 = 1;
    /// An error without a better code.
    pub const UNKNOWN_ERROR: u16 = 2;
    /// The requested device does not exist.
    pub const NOT_FOUND: u16 = 4;
    /// Not ready yet (for this appliance: tracking not established or lost).
    pub const NOT_READY: u16 = 13;
    /// Shutting down.
    pub const SHUTTING_DOWN: u16 = 19;
}

/// Why bytes are not a valid OpenIGTLink message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// Fewer bytes than the structure needs.
    #[error("{what}: needs {need} bytes, has {have}")]
    Short {
        /// The structure.
        what: &'static str,
        /// Bytes it needs.
        need: u64,
        /// Bytes there are.
        have: u64,
    },
    /// A header version this codec does not know.
    #[error("header version {0} (1 and 2 are known)")]
    Version(u16),
    /// The body's CRC differs from the header's.
    #[error("{type_name} from `{device}`: CRC of the body is {actual:016x}, the header says {expected:016x}")]
    Crc {
        /// The message type.
        type_name: String,
        /// Its device name.
        device: String,
        /// CRC in the header.
        expected: u64,
        /// CRC of the body.
        actual: u64,
    },
    /// A name that does not fit its field or is not ASCII.
    #[error("{field} `{value}`: must be ASCII of at most {max} bytes")]
    Name {
        /// `type name` or `device name`.
        field: &'static str,
        /// The name.
        value: String,
        /// Its field's size.
        max: usize,
    },
    /// A count or size field that contradicts the others.
    #[error("{what}: {detail}")]
    Invalid {
        /// The structure.
        what: &'static str,
        /// What is wrong.
        detail: String,
    },
}

/// A message header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    /// 1 (protocol 1 and 2) or 2 (protocol 3: extended header and metadata in the body).
    pub version: u16,
    /// Type name, such as `TRANSFORM` or `GET_POLYDATA`.
    pub type_name: String,
    /// Device name.
    pub device: String,
    /// Timestamp: seconds since the Unix epoch in the upper 32 bits, the fraction in the lower.
    pub timestamp: u64,
    /// Bytes of the body that follows.
    pub body_size: u64,
    /// CRC-64 of the body.
    pub crc: u64,
}

impl fmt::Display for Header {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} `{}` (v{}, {} bytes)", self.type_name, self.device, self.version, self.body_size)
    }
}

fn be_u16(b: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([b[at], b[at + 1]])
}

fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn be_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_be_bytes(a)
}

fn be_f32(b: &[u8], at: usize) -> f32 {
    f32::from_bits(be_u32(b, at))
}

fn need(what: &'static str, bytes: &[u8], n: u64) -> Result<(), CodecError> {
    if (bytes.len() as u64) < n {
        return Err(CodecError::Short { what, need: n, have: bytes.len() as u64 });
    }
    Ok(())
}

/// A zero-padded name field read as text (up to the first NUL).
fn name_field(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

fn check_name(field: &'static str, value: &str, max: usize) -> Result<(), CodecError> {
    if value.len() > max || !value.is_ascii() {
        return Err(CodecError::Name { field, value: value.chars().take(64).collect(), max });
    }
    Ok(())
}

fn put_name(out: &mut [u8], value: &str) {
    out.fill(0);
    out[..value.len()].copy_from_slice(value.as_bytes());
}

impl Header {
    /// Reads a header from its 58 bytes (more are ignored). Does not look at the body.
    pub fn parse(b: &[u8]) -> Result<Self, CodecError> {
        need("message header", b, HEADER_SIZE as u64)?;
        let version = be_u16(b, 0);
        if !(1..=2).contains(&version) {
            return Err(CodecError::Version(version));
        }
        Ok(Self {
            version,
            type_name: name_field(&b[2..14]),
            device: name_field(&b[14..34]),
            timestamp: be_u64(b, 34),
            body_size: be_u64(b, 42),
            crc: be_u64(b, 50),
        })
    }

    /// Checks `body` (exactly `body_size` bytes) against the header's CRC.
    pub fn check_body(&self, body: &[u8]) -> Result<(), CodecError> {
        if body.len() as u64 != self.body_size {
            return Err(CodecError::Short { what: "message body", need: self.body_size, have: body.len() as u64 });
        }
        let actual = CRC64.checksum(body);
        if actual != self.crc {
            return Err(CodecError::Crc {
                type_name: self.type_name.clone(),
                device: self.device.clone(),
                expected: self.crc,
                actual,
            });
        }
        Ok(())
    }

    /// The content of `body`: all of it in version 1; in version 2 what lies between the
    /// extended header and the metadata.
    pub fn content<'a>(&self, body: &'a [u8]) -> Result<&'a [u8], CodecError> {
        if self.version == 1 {
            return Ok(body);
        }
        need("extended header", body, 12)?;
        // The metadata section is its header (index count and one header per entry) and then
        // the entries, sized by the two fields after the extended header's own size.
        let ext = be_u16(body, 0) as usize;
        let meta = be_u16(body, 2) as usize + be_u32(body, 4) as usize;
        if ext < 12 || ext.saturating_add(meta) > body.len() {
            return Err(CodecError::Invalid {
                what: "extended header",
                detail: format!("{ext} bytes of extended header and {meta} of metadata in a body of {}", body.len()),
            });
        }
        Ok(&body[ext..body.len() - meta])
    }
}

/// An OpenIGTLink timestamp from Unix nanoseconds: seconds in the upper 32 bits, the fraction
/// of a second (in units of 2^-32 s) in the lower.
pub fn timestamp(unix_ns: u64) -> u64 {
    let secs = unix_ns / 1_000_000_000;
    let frac = ((unix_ns % 1_000_000_000) << 32) / 1_000_000_000;
    (secs << 32) | frac
}

/// Unix nanoseconds of an OpenIGTLink timestamp (to the nanosecond below).
pub fn unix_ns(timestamp: u64) -> u64 {
    let secs = timestamp >> 32;
    let frac = timestamp & 0xffff_ffff;
    secs * 1_000_000_000 + ((frac * 1_000_000_000) >> 32)
}

/// Writes a version-1 header for `body` into `out[..58]`.
pub fn write_header(
    out: &mut [u8],
    type_name: &str,
    device: &str,
    timestamp: u64,
    body: &[u8],
) -> Result<(), CodecError> {
    check_name("type name", type_name, TYPE_LEN)?;
    check_name("device name", device, DEVICE_LEN)?;
    need("message header buffer", out, HEADER_SIZE as u64)?;
    out[0..2].copy_from_slice(&1u16.to_be_bytes());
    put_name(&mut out[2..14], type_name);
    put_name(&mut out[14..34], device);
    out[34..42].copy_from_slice(&timestamp.to_be_bytes());
    out[42..50].copy_from_slice(&(body.len() as u64).to_be_bytes());
    out[50..58].copy_from_slice(&CRC64.checksum(body).to_be_bytes());
    Ok(())
}

/// A whole version-1 message: header then `body`.
pub fn message(type_name: &str, device: &str, timestamp: u64, body: &[u8]) -> Result<Vec<u8>, CodecError> {
    let mut out = vec![0u8; HEADER_SIZE + body.len()];
    let (head, rest) = out.split_at_mut(HEADER_SIZE);
    write_header(head, type_name, device, timestamp, body)?;
    rest.copy_from_slice(body);
    Ok(out)
}

/// A `TRANSFORM` message into a fixed buffer (no allocation): `m` is the rotation column by
/// column, then the translation (millimetres).
pub fn transform_message(
    out: &mut [u8; TRANSFORM_MESSAGE],
    device: &str,
    timestamp: u64,
    m: &[f32; 12],
) -> Result<(), CodecError> {
    let (head, body) = out.split_at_mut(HEADER_SIZE);
    for (i, v) in m.iter().enumerate() {
        body[i * 4..i * 4 + 4].copy_from_slice(&v.to_be_bytes());
    }
    write_header(head, "TRANSFORM", device, timestamp, body)
}

/// The twelve values of a `TRANSFORM` body.
pub fn decode_transform(content: &[u8]) -> Result<[f32; 12], CodecError> {
    need("TRANSFORM body", content, TRANSFORM_BODY as u64)?;
    let mut m = [0f32; 12];
    for (i, v) in m.iter_mut().enumerate() {
        *v = be_f32(content, i * 4);
    }
    Ok(m)
}

/// A `STATUS` body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    /// Status code (see [`status_code`]).
    pub code: u16,
    /// Device-specific subcode.
    pub subcode: i64,
    /// Error name, at most 20 ASCII bytes.
    pub error_name: String,
    /// Free text.
    pub message: String,
}

impl Status {
    /// The body's bytes (the message text NUL-terminated).
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        check_name("status error name", &self.error_name, DEVICE_LEN)?;
        let mut out = vec![0u8; STATUS_HEADER];
        out[0..2].copy_from_slice(&self.code.to_be_bytes());
        out[2..10].copy_from_slice(&self.subcode.to_be_bytes());
        put_name(&mut out[10..30], &self.error_name);
        out.extend(self.message.bytes().filter(|&b| b != 0));
        out.push(0);
        Ok(out)
    }

    /// Reads a `STATUS` body.
    pub fn decode(content: &[u8]) -> Result<Self, CodecError> {
        need("STATUS body", content, STATUS_HEADER as u64)?;
        Ok(Self {
            code: be_u16(content, 0),
            subcode: be_u64(content, 2) as i64,
            error_name: name_field(&content[10..30]),
            message: name_field(&content[30..]),
        })
    }
}

/// An `IMAGE` body's header: size, pixel type and where the image lies.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageHeader {
    /// Components per pixel (3 for RGB).
    pub components: u8,
    /// Scalar type (3 = uint8).
    pub scalar_type: u8,
    /// Pixels along i, j, k.
    pub size: [u16; 3],
    /// Direction of i scaled by the pixel spacing (mm), of j, of k; then the image centre (mm).
    pub matrix: [[f32; 3]; 4],
}

/// Scalar type code of unsigned 8-bit pixels.
pub const SCALAR_UINT8: u8 = 3;

impl ImageHeader {
    /// Bytes of pixel data this header announces.
    pub fn data_len(&self) -> u64 {
        self.size.iter().map(|&s| s as u64).product::<u64>() * self.components as u64 * scalar_bytes(self.scalar_type)
    }

    /// The body: this header (RAS coordinates, whole image, big-endian) then `pixels`, which
    /// must hold exactly [`ImageHeader::data_len`] bytes.
    pub fn encode(&self, pixels: &[u8]) -> Result<Vec<u8>, CodecError> {
        if pixels.len() as u64 != self.data_len() {
            return Err(CodecError::Invalid {
                what: "IMAGE",
                detail: format!("{} pixel bytes for an image of {} bytes", pixels.len(), self.data_len()),
            });
        }
        let mut out = Vec::with_capacity(IMAGE_HEADER + pixels.len());
        out.extend_from_slice(&1u16.to_be_bytes());
        out.extend_from_slice(&[self.components, self.scalar_type, 1, 1]);
        for s in self.size {
            out.extend_from_slice(&s.to_be_bytes());
        }
        for v in self.matrix.iter().flatten() {
            out.extend_from_slice(&v.to_be_bytes());
        }
        for _ in 0..3 {
            out.extend_from_slice(&0u16.to_be_bytes());
        }
        for s in self.size {
            out.extend_from_slice(&s.to_be_bytes());
        }
        out.extend_from_slice(pixels);
        Ok(out)
    }

    /// Reads an `IMAGE` body: its header and its pixel bytes (a whole image only).
    pub fn decode(content: &[u8]) -> Result<(Self, &[u8]), CodecError> {
        need("IMAGE header", content, IMAGE_HEADER as u64)?;
        let size = [be_u16(content, 6), be_u16(content, 8), be_u16(content, 10)];
        let mut matrix = [[0f32; 3]; 4];
        for (i, v) in matrix.iter_mut().flatten().enumerate() {
            *v = be_f32(content, 12 + i * 4);
        }
        let h = Self { components: content[2], scalar_type: content[3], size, matrix };
        let data = &content[IMAGE_HEADER..];
        if data.len() as u64 != h.data_len() {
            return Err(CodecError::Invalid {
                what: "IMAGE",
                detail: format!("{} pixel bytes for a {:?} image of {} bytes", data.len(), size, h.data_len()),
            });
        }
        Ok((h, data))
    }
}

fn scalar_bytes(t: u8) -> u64 {
    match t {
        2 | 3 => 1,
        4 | 5 => 2,
        6 | 7 | 10 => 4,
        11 => 8,
        _ => 0,
    }
}

/// Attribute type: point data, scalars (with any number of components).
pub const ATTR_POINT_SCALAR: u8 = 0x00;

/// A dataset attribute of a `POLYDATA` body (float32 values, `components` per item).
#[derive(Debug, Clone, PartialEq)]
pub struct Attribute {
    /// Type (see [`ATTR_POINT_SCALAR`]).
    pub kind: u8,
    /// Components per item.
    pub components: u8,
    /// Name.
    pub name: String,
    /// `components × items` values.
    pub data: Vec<f32>,
}

/// The parts of a `POLYDATA` body this appliance writes: points and polygons (triangle lists
/// are polygons of three), with point attributes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PolyData {
    /// Point coordinates (mm).
    pub points: Vec<[f32; 3]>,
    /// Polygons as lists of point indices.
    pub polygons: Vec<Vec<u32>>,
    /// Attributes.
    pub attributes: Vec<Attribute>,
}

fn attr_components(kind: u8, declared: u8) -> u64 {
    // As the reference library reads them: scalars carry their own count, vectors and normals
    // three, everything else (tensors, and RGBA too) nine.
    match kind & 0x0f {
        0x00 => declared as u64,
        0x01 | 0x02 => 3,
        _ => 9,
    }
}

/// Writes a `POLYDATA` body from points, triangles (three indices each) and attributes,
/// without building per-polygon lists. The points of an empty mesh make an empty model.
pub fn polydata_body(points: &[[f32; 3]], triangles: &[u32], attributes: &[Attribute]) -> Result<Vec<u8>, CodecError> {
    if !triangles.len().is_multiple_of(3) {
        return Err(CodecError::Invalid { what: "POLYDATA", detail: format!("{} triangle indices", triangles.len()) });
    }
    let n = points.len();
    if let Some(&bad) = triangles.iter().find(|&&i| i as usize >= n) {
        return Err(CodecError::Invalid { what: "POLYDATA", detail: format!("index {bad} with {n} points") });
    }
    for a in attributes {
        check_name("attribute name", &a.name, 255)?;
        if a.kind & 0x0f == 0x04 {
            return Err(CodecError::Invalid {
                what: "POLYDATA attribute",
                detail: "RGBA attributes are read as nine components by the reference library; send colours as a scalar attribute of 3 or 4 components".into(),
            });
        }
        if a.data.len() as u64 != attr_components(a.kind, a.components) * n as u64 {
            return Err(CodecError::Invalid {
                what: "POLYDATA attribute",
                detail: format!("`{}`: {} values for {n} points of {} components", a.name, a.data.len(), a.components),
            });
        }
    }
    let ntri = triangles.len() / 3;
    let mut out = Vec::with_capacity(
        POLYDATA_HEADER
            + n * 12
            + ntri * 16
            + attributes.iter().map(|a| 8 + a.name.len() + a.data.len() * 4).sum::<usize>(),
    );
    let u32s = |out: &mut Vec<u8>, v: &[usize]| {
        for &x in v {
            out.extend_from_slice(&(x as u32).to_be_bytes());
        }
    };
    u32s(&mut out, &[n, 0, 0, 0, 0, ntri, ntri * 16, 0, 0, attributes.len()]);
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }
    for t in triangles.chunks_exact(3) {
        out.extend_from_slice(&3u32.to_be_bytes());
        for &i in t {
            out.extend_from_slice(&i.to_be_bytes());
        }
    }
    write_attributes(&mut out, n, attributes);
    Ok(out)
}

fn write_attributes(out: &mut Vec<u8>, n: usize, attributes: &[Attribute]) {
    for a in attributes {
        out.push(a.kind);
        out.push(a.components);
        out.extend_from_slice(&(n as u32).to_be_bytes());
    }
    let mut names = 0usize;
    for a in attributes {
        out.extend_from_slice(a.name.as_bytes());
        out.push(0);
        names += a.name.len() + 1;
    }
    if names % 2 == 1 {
        out.push(0);
    }
    for a in attributes {
        for v in &a.data {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }
}

impl PolyData {
    /// The body's bytes (polygons of any size).
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let n = self.points.len();
        let mut out = Vec::new();
        let size_polys: usize = self.polygons.iter().map(|p| 4 + 4 * p.len()).sum();
        for &v in &[n, 0, 0, 0, 0, self.polygons.len(), size_polys, 0, 0, self.attributes.len()] {
            out.extend_from_slice(&(v as u32).to_be_bytes());
        }
        for p in &self.points {
            for v in p {
                out.extend_from_slice(&v.to_be_bytes());
            }
        }
        for poly in &self.polygons {
            out.extend_from_slice(&(poly.len() as u32).to_be_bytes());
            for &i in poly {
                if i as usize >= n {
                    return Err(CodecError::Invalid { what: "POLYDATA", detail: format!("index {i} with {n} points") });
                }
                out.extend_from_slice(&i.to_be_bytes());
            }
        }
        for a in &self.attributes {
            check_name("attribute name", &a.name, 255)?;
            if a.data.len() as u64 != attr_components(a.kind, a.components) * n as u64 {
                return Err(CodecError::Invalid {
                    what: "POLYDATA attribute",
                    detail: format!("`{}`: {} values for {n} points", a.name, a.data.len()),
                });
            }
        }
        write_attributes(&mut out, n, &self.attributes);
        Ok(out)
    }

    /// Reads a `POLYDATA` body: points, polygons (vertices, lines and strips are skipped) and
    /// attributes, every count checked against the bytes there are.
    pub fn decode(content: &[u8]) -> Result<Self, CodecError> {
        need("POLYDATA header", content, POLYDATA_HEADER as u64)?;
        let f = |i: usize| be_u32(content, i * 4) as u64;
        let (npoints, sizes) = (f(0), [f(2), f(4), f(6), f(8)]);
        let (npolygons, nattr) = (f(5), f(9));
        let mut at = POLYDATA_HEADER as u64;
        let points_end = at + npoints * 12;
        need("POLYDATA points", content, points_end)?;
        let mut points = Vec::with_capacity(npoints as usize);
        for i in 0..npoints as usize {
            let o = at as usize + i * 12;
            points.push([be_f32(content, o), be_f32(content, o + 4), be_f32(content, o + 8)]);
        }
        at = points_end;
        let cells_end = sizes.iter().fold(at, |a, s| a.saturating_add(*s));
        need("POLYDATA cells", content, cells_end)?;
        let poly_start = at + sizes[0] + sizes[1];
        let poly = &content[poly_start as usize..(poly_start + sizes[2]) as usize];
        let mut polygons = Vec::new();
        let mut p = 0usize;
        while p < poly.len() {
            need("POLYDATA polygon", &poly[p..], 4)?;
            let k = be_u32(poly, p) as u64;
            need("POLYDATA polygon", &poly[p..], 4 + 4 * k)?;
            let idx: Vec<u32> = (0..k as usize).map(|j| be_u32(poly, p + 4 + 4 * j)).collect();
            if let Some(&bad) = idx.iter().find(|&&i| i as u64 >= npoints) {
                return Err(CodecError::Invalid {
                    what: "POLYDATA",
                    detail: format!("index {bad} with {npoints} points"),
                });
            }
            polygons.push(idx);
            p += 4 + 4 * k as usize;
        }
        if polygons.len() as u64 != npolygons {
            return Err(CodecError::Invalid {
                what: "POLYDATA",
                detail: format!("{} polygons in the data, {npolygons} in the header", polygons.len()),
            });
        }
        at = cells_end;
        let heads_end = at.saturating_add(nattr.saturating_mul(6));
        need("POLYDATA attribute headers", content, heads_end)?;
        let mut heads = Vec::new();
        for i in 0..nattr as usize {
            let o = at as usize + i * 6;
            heads.push((content[o], content[o + 1], be_u32(content, o + 2) as u64));
        }
        at = heads_end;
        let mut names = Vec::new();
        for _ in 0..nattr {
            let rest = &content[at as usize..];
            let end = rest.iter().position(|&c| c == 0).ok_or(CodecError::Invalid {
                what: "POLYDATA attribute names",
                detail: "a name without its NUL".into(),
            })?;
            names.push(String::from_utf8_lossy(&rest[..end]).into_owned());
            at += end as u64 + 1;
        }
        let names_len: u64 = names.iter().map(|n| n.len() as u64 + 1).sum();
        if names_len % 2 == 1 {
            at += 1;
        }
        let mut attributes = Vec::new();
        for ((kind, components, items), name) in heads.into_iter().zip(names) {
            let values = attr_components(kind, components).saturating_mul(items);
            let end = at.saturating_add(values.saturating_mul(4));
            need("POLYDATA attribute data", content, end)?;
            let data = (0..values as usize).map(|j| be_f32(content, at as usize + 4 * j)).collect();
            attributes.push(Attribute { kind, components, name, data });
            at = end;
        }
        Ok(Self { points, polygons, attributes })
    }
}

/// One message split off the front of `bytes`: its header, its body (CRC checked) and the
/// bytes after it.
pub fn split_message(bytes: &[u8]) -> Result<(Header, &[u8], &[u8]), CodecError> {
    let header = Header::parse(bytes)?;
    let end = (HEADER_SIZE as u64).saturating_add(header.body_size);
    need("message", bytes, end)?;
    let body = &bytes[HEADER_SIZE..end as usize];
    header.check_body(body)?;
    Ok((header, body, &bytes[end as usize..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unhex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex")).collect()
    }

    // The byte examples of the OpenIGTLink test suite (Testing/igtlutil/igtl_test_data_*.h of
    // https://github.com/openigtlink/OpenIGTLink, BSD licence): the same values encoded here
    // must give the same bytes, CRC included. Timestamp 1234567892 and device `DeviceName`.
    const DEVICE: &str = "DeviceName";
    const STAMP: u64 = 1_234_567_892;

    #[test]
    fn crc_is_ecma_182() {
        // The catalogue check value of CRC-64/ECMA-182.
        assert_eq!(CRC64.checksum(b"123456789"), 0x6c40_df5f_0b49_7347);
    }

    #[test]
    fn transform_matches_the_reference_bytes() {
        let expected = unhex(
            "0001 5452414e53464f524d000000 44657669 63654e61 6d650000 00000000 00000000
             00000000499602d4 0000000000000030 f6dd2b8eb4df6dd2
             BF7473CD 3E4959E6 BE63DD98 BE4959E6 3E12491B 3F7852D6 3E63DD98 3F7852D6 BDC830AE
             42383660 419BC467 42383660",
        );
        let m = [
            -0.954892f32,
            0.196632,
            -0.222525,
            -0.196632,
            0.142857,
            0.970014,
            0.222525,
            0.970014,
            -0.0977491,
            46.0531,
            19.4709,
            46.0531,
        ];
        let mut out = [0u8; TRANSFORM_MESSAGE];
        transform_message(&mut out, DEVICE, STAMP, &m).expect("encodes");
        assert_eq!(out.as_slice(), expected.as_slice());
        let (h, body, rest) = split_message(&expected).expect("decodes");
        assert_eq!((h.type_name.as_str(), h.device.as_str(), h.timestamp, rest.len()), ("TRANSFORM", DEVICE, STAMP, 0));
        assert_eq!(decode_transform(body).expect("transform"), m);
    }

    #[test]
    fn status_matches_the_reference_bytes() {
        let expected = unhex(
            "0001 535441545553000000000000 44657669 63654e61 6d650000 00000000 00000000
             00000000499602d4 0000000000000036 98ee43eed8e431cf
             000f 000000000000000a 414354554154 4f525f44 4953 41424c45 44000000
             41637475 61746f72 20412069 73206469 7361626c 65642e00",
        );
        let s = Status {
            code: 15,
            subcode: 10,
            error_name: "ACTUATOR_DISABLED".into(),
            message: "Actuator A is disabled.".into(),
        };
        let body = s.encode().expect("encodes");
        assert_eq!(message("STATUS", DEVICE, STAMP, &body).expect("message"), expected);
        let (_, body, _) = split_message(&expected).expect("decodes");
        assert_eq!(Status::decode(body).expect("status"), s);
    }

    #[test]
    fn polydata_matches_the_reference_header_and_crc() {
        // The cube of the reference test: 8 points, 6 quads, one scalar attribute `attr`.
        let expected_header = unhex(
            "0001 504f4c594441544100000000 44657669 63654e61 6d650000 00000000 00000000
             00000000499602d4 000000000000012c 73dddfc80c48c62b",
        );
        let points = vec![
            [0., 0., 0.],
            [1., 0., 0.],
            [1., 1., 0.],
            [0., 1., 0.],
            [0., 0., 1.],
            [1., 0., 1.],
            [1., 1., 1.],
            [0., 1., 1.],
        ];
        let polygons = vec![
            vec![0, 1, 2, 3],
            vec![4, 5, 6, 7],
            vec![0, 1, 5, 4],
            vec![1, 2, 6, 5],
            vec![2, 3, 7, 6],
            vec![3, 0, 4, 7],
        ];
        let pd = PolyData {
            points,
            polygons,
            attributes: vec![Attribute {
                kind: ATTR_POINT_SCALAR,
                components: 1,
                name: "attr".into(),
                data: (0..8).map(|i| i as f32).collect(),
            }],
        };
        let body = pd.encode().expect("encodes");
        let msg = message("POLYDATA", DEVICE, STAMP, &body).expect("message");
        assert_eq!(&msg[..HEADER_SIZE], expected_header.as_slice(), "header, body size and CRC");
        assert_eq!(PolyData::decode(&body).expect("decodes"), pd);
    }

    #[test]
    fn triangles_encode_as_polygons_of_three() {
        let pts = [[0., 0., 0.], [10., 0., 0.], [0., 10., 0.], [10., 10., 0.]];
        let colours = Attribute { kind: ATTR_POINT_SCALAR, components: 3, name: "RGB".into(), data: vec![0.5; 12] };
        let body = polydata_body(&pts, &[0, 1, 2, 1, 3, 2], std::slice::from_ref(&colours)).expect("encodes");
        let pd = PolyData::decode(&body).expect("decodes");
        assert_eq!(pd.points.len(), 4);
        assert_eq!(pd.polygons, vec![vec![0, 1, 2], vec![1, 3, 2]]);
        assert_eq!(pd.attributes, vec![colours]);
        assert!(polydata_body(&pts, &[0, 1, 4], &[]).is_err(), "an index past the points");
        let empty = polydata_body(&[], &[], &[]).expect("an empty model");
        assert_eq!(PolyData::decode(&empty).expect("decodes"), PolyData::default());
    }

    #[test]
    fn image_round_trips_and_checks_its_size() {
        let h = ImageHeader {
            components: 3,
            scalar_type: SCALAR_UINT8,
            size: [4, 2, 1],
            matrix: [[0.5, 0., 0.], [0., 0.5, 0.], [0., 0., 1.], [1., 2., 3.]],
        };
        let px: Vec<u8> = (0..24).collect();
        let body = h.encode(&px).expect("encodes");
        assert_eq!(body.len(), IMAGE_HEADER + 24);
        let (back, data) = ImageHeader::decode(&body).expect("decodes");
        assert_eq!((back, data), (h.clone(), px.as_slice()));
        assert!(h.encode(&px[..23]).is_err());
        assert!(ImageHeader::decode(&body[..body.len() - 1]).is_err());
    }

    #[test]
    fn timestamps_convert_both_ways() {
        let ns = 1_765_000_000_123_456_789u64;
        let t = timestamp(ns);
        assert_eq!(t >> 32, 1_765_000_000);
        assert!(ns - unix_ns(t) < 2, "{} vs {ns}", unix_ns(t));
    }

    #[test]
    fn bad_bytes_are_errors() {
        let mut msg = message("GET_STATUS", "", 0, &[]).expect("message");
        assert!(split_message(&msg).is_ok());
        msg[1] = 7;
        assert_eq!(Header::parse(&msg), Err(CodecError::Version(7)));
        let body =
            Status { code: 1, subcode: 0, error_name: "x".into(), message: "m".into() }.encode().expect("status");
        let mut msg = message("STATUS", "d", 0, &body).expect("message");
        msg[HEADER_SIZE] ^= 1;
        assert!(matches!(split_message(&msg), Err(CodecError::Crc { .. })));
        assert!(matches!(split_message(&msg[..40]), Err(CodecError::Short { .. })));
        assert!(message("STATUS", "a-device-name-longer-than-twenty", 0, &[]).is_err());
        // A polygon that claims more indices than there are bytes.
        let mut pd = polydata_body(&[[0.; 3]; 3], &[0, 1, 2], &[]).expect("encodes");
        let at = POLYDATA_HEADER + 36;
        pd[at..at + 4].copy_from_slice(&1000u32.to_be_bytes());
        assert!(PolyData::decode(&pd).is_err());
    }

    #[test]
    fn version_2_content_skips_the_extended_header_and_metadata() {
        let mut body = Vec::new();
        body.extend_from_slice(&12u16.to_be_bytes());
        body.extend_from_slice(&0u16.to_be_bytes());
        body.extend_from_slice(&3u32.to_be_bytes());
        body.extend_from_slice(&9u32.to_be_bytes());
        body.extend_from_slice(b"abc");
        let h = Header {
            version: 2,
            type_name: "GET_STATUS".into(),
            device: String::new(),
            timestamp: 0,
            body_size: 15,
            crc: 0,
        };
        assert_eq!(h.content(&body).expect("content"), b"");
        body[5] = 200;
        body[6] = 0;
        assert!(h.content(&body).is_err());
    }
}
