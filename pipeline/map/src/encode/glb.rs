//! Binary glTF 2.0: one node per chunk under the `endo-world` root, written with the `gltf`
//! crate's JSON types and read back with its reader.

use super::{ChunkMeta, EncodeError};
use crate::volume::{ChunkId, Mesh};
use gltf::json;
use gltf::json::validation::{Checked, USize64};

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

/// Appends `bytes` to the binary chunk as one buffer view for `target`.
fn push_view(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    target: json::buffer::Target,
    bytes: impl Iterator<Item = u8>,
) -> json::Index<json::buffer::View> {
    let off = bin.len();
    bin.extend(bytes);
    view(root, off, bin.len() - off, target)
}

/// Little-endian bytes of 3-vectors of `f32`.
fn f32_bytes(v: &[[f32; 3]]) -> impl Iterator<Item = u8> + '_ {
    v.iter().flatten().flat_map(|x| x.to_le_bytes())
}

/// The bounding box of `positions`, for the POSITION accessor's `min` and `max`.
fn bounds(positions: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in positions {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    (lo, hi)
}

/// The chunk's mesh: its vertex data and indices appended to `bin`, one triangle primitive.
fn chunk_mesh(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    material: json::Index<json::Material>,
    meta: &ChunkMeta,
    mesh: &Mesh,
) -> json::Index<json::Mesh> {
    use json::accessor::{ComponentType, Type};
    use json::buffer::Target;
    let n = mesh.positions.len();
    let pos_view = push_view(root, bin, Target::ArrayBuffer, f32_bytes(&mesh.positions));
    let nrm_view = push_view(root, bin, Target::ArrayBuffer, f32_bytes(&mesh.normals));
    let col_view = push_view(root, bin, Target::ArrayBuffer, mesh.colours.iter().flat_map(|c| [c[0], c[1], c[2], 255]));
    let idx_view = push_view(root, bin, Target::ElementArrayBuffer, mesh.indices.iter().flat_map(|i| i.to_le_bytes()));
    pad4(bin);
    let pos = accessor(root, pos_view, n, ComponentType::F32, Type::Vec3, false, Some(bounds(&mesh.positions)));
    let nrm = accessor(root, nrm_view, mesh.normals.len(), ComponentType::F32, Type::Vec3, false, None);
    let col = accessor(root, col_view, mesh.colours.len(), ComponentType::U8, Type::Vec4, true, None);
    let idx = accessor(root, idx_view, mesh.indices.len(), ComponentType::U32, Type::Scalar, false, None);
    let mut attributes = std::collections::BTreeMap::new();
    attributes.insert(Checked::Valid(json::mesh::Semantic::Positions), pos);
    if mesh.normals.len() == n {
        attributes.insert(Checked::Valid(json::mesh::Semantic::Normals), nrm);
    }
    if mesh.colours.len() == n {
        attributes.insert(Checked::Valid(json::mesh::Semantic::Colors(0)), col);
    }
    root.push(json::Mesh {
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
    })
}

/// The chunk's node, with its mesh and its metadata in `extras`.
fn chunk_node(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    material: json::Index<json::Material>,
    meta: &ChunkMeta,
    mesh: &Mesh,
) -> Result<json::Index<json::Node>, EncodeError> {
    let m = chunk_mesh(root, bin, material, meta, mesh);
    let extras = serde_json::value::to_raw_value(&serde_json::json!({
        "chunk": meta.id.to_string(),
        "version": meta.version,
        "keyframe": meta.keyframe_id,
        "t_source_s": meta.t_source_s,
    }))
    .map_err(|e| EncodeError::Json(e.to_string()))?;
    Ok(root.push(json::Node {
        mesh: Some(m),
        name: Some(format!("chunk {}", meta.id)),
        extras: Some(extras),
        ..Default::default()
    }))
}

/// Encodes chunks as one GLB (an empty list gives a valid file with an empty scene).
pub fn glb(chunks: &[(ChunkMeta, &Mesh)]) -> Result<Vec<u8>, EncodeError> {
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
        children.push(chunk_node(&mut root, &mut bin, material, meta, mesh)?);
    }
    if bin.len() > u32::MAX as usize / 2 {
        return Err(EncodeError::TooLarge(bin.len()));
    }
    finish(root, bin, children)
}

/// The scene (the `endo-world` root over the chunk nodes), the buffer, and the GLB container.
fn finish(mut root: json::Root, bin: Vec<u8>, children: Vec<json::Index<json::Node>>) -> Result<Vec<u8>, EncodeError> {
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

/// Checks what the reader of the gltf crate indexes without checking: every node's mesh, every
/// primitive's accessors, their buffer views and buffers exist; every accessor a primitive uses
/// is dense, of a known type, and lies inside its view with a stride of at least one element;
/// every view lies inside the binary chunk.
fn check_layout(root: &json::Root, blob_len: usize) -> Result<(), String> {
    use json::accessor::{ComponentType as C, Type as T};
    use json::mesh::Semantic;
    for (n, node) in root.nodes.iter().enumerate() {
        if node.mesh.is_some_and(|m| m.value() >= root.meshes.len()) {
            return Err(format!("node {n} refers to a mesh that does not exist"));
        }
    }
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            let used = prim.attributes.values().chain(prim.indices.as_ref());
            for index in used {
                check_accessor(root, index.value(), blob_len).map_err(|e| format!("mesh {m} primitive {p}: {e}"))?;
            }
            // The reader assumes the types the specification gives each attribute it reads
            // (and an unknown one is `unreachable!` inside it): check them first.
            let typed = |a: &json::Index<json::Accessor>, ok: &dyn Fn(C, T) -> bool, what: &str| {
                let acc = &root.accessors[a.value()]; // exists: checked above
                match (&acc.component_type, &acc.type_) {
                    (Checked::Valid(c), Checked::Valid(t)) if ok(c.0, *t) => Ok(()),
                    _ => Err(format!("mesh {m} primitive {p}: accessor {} is not a valid {what}", a.value())),
                }
            };
            for (semantic, a) in &prim.attributes {
                match semantic {
                    Checked::Valid(Semantic::Positions) => typed(a, &|c, t| c == C::F32 && t == T::Vec3, "POSITION")?,
                    Checked::Valid(Semantic::Normals) => typed(a, &|c, t| c == C::F32 && t == T::Vec3, "NORMAL")?,
                    Checked::Valid(Semantic::Colors(_)) => typed(
                        a,
                        &|c, t| matches!(c, C::U8 | C::U16 | C::F32) && matches!(t, T::Vec3 | T::Vec4),
                        "COLOR",
                    )?,
                    _ => {}
                }
            }
            if let Some(a) = &prim.indices {
                typed(a, &|c, t| matches!(c, C::U8 | C::U16 | C::U32) && t == T::Scalar, "index list")?;
            }
        }
    }
    Ok(())
}

fn check_accessor(root: &json::Root, a: usize, blob_len: usize) -> Result<(), String> {
    let acc = root.accessors.get(a).ok_or_else(|| format!("accessor {a} does not exist"))?;
    if acc.sparse.is_some() {
        return Err(format!("accessor {a} is sparse (not supported)"));
    }
    let (Checked::Valid(component), Checked::Valid(kind)) = (&acc.component_type, &acc.type_) else {
        return Err(format!("accessor {a} has an unknown component type or type"));
    };
    let comp = component.0.size() as u64;
    let elem = comp * kind.multiplicity() as u64;
    let v = acc.buffer_view.ok_or_else(|| format!("accessor {a} has no buffer view"))?.value();
    let view = root.buffer_views.get(v).ok_or_else(|| format!("accessor {a}: buffer view {v} does not exist"))?;
    if view.buffer.value() >= root.buffers.len() {
        return Err(format!("buffer view {v} refers to a buffer that does not exist"));
    }
    let stride = view.byte_stride.map_or(elem, |s| s.0 as u64);
    if stride < elem || !stride.is_multiple_of(comp) {
        return Err(format!("buffer view {v}: stride {stride} for elements of {elem} bytes"));
    }
    let view_off = view.byte_offset.map_or(0, |o| o.0);
    let view_end = view_off.checked_add(view.byte_length.0).filter(|&e| e <= blob_len as u64);
    if view_end.is_none() {
        return Err(format!("buffer view {v} lies outside the {blob_len}-byte binary chunk"));
    }
    let count = acc.count.0;
    if count == 0 {
        return Err(format!("accessor {a} has no elements"));
    }
    let last = (count - 1).checked_mul(stride).and_then(|x| x.checked_add(elem));
    let end = last.and_then(|x| x.checked_add(acc.byte_offset.map_or(0, |o| o.0)));
    if end.is_none_or(|e| e > view.byte_length.0) {
        return Err(format!("accessor {a}: {count} elements do not fit buffer view {v}"));
    }
    Ok(())
}

/// Reads a GLB written by [`glb`] (or any GLB of triangle meshes): every node named
/// `chunk <id>` becomes one chunk with its metadata from the node's `extras`; other meshes get
/// id `0_0_0`. Positions, normals and colours are read as stored (millimetres, world frame, for
/// endo-edge's own files). Indices that point past the vertices, a missing binary chunk and
/// non-triangle primitives are errors: a decoded mesh is always safe to use.
pub fn read_glb(bytes: &[u8]) -> Result<Vec<(ChunkMeta, Mesh)>, EncodeError> {
    let fail = |m: String| EncodeError::Glb(m);
    // The gltf crate subtracts the header's size from the declared length unchecked.
    let declared = bytes.get(8..12).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    if bytes.get(..4) != Some(b"glTF".as_slice()) || declared.is_none_or(|n| n < 20 || n as usize > bytes.len()) {
        return Err(fail(format!("not a GLB: no `glTF` header with a length of 20 to {} bytes", bytes.len())));
    }
    // The gltf crate's validation and reader trust some indices and every stride (its
    // validation indexes the POSITION accessor unchecked): check those before either runs.
    let raw = gltf::Gltf::from_slice_without_validation(bytes).map_err(|e| fail(e.to_string()))?;
    check_layout(raw.document.as_json(), raw.blob.as_deref().map_or(0, <[u8]>::len)).map_err(fail)?;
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
