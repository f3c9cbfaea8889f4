//! Binary glTF 2.0: one node per chunk under the `endo-world` root, written with the `gltf`
//! crate's JSON types and read back with its reader.

use super::{ChunkMeta, EncodeError};
use crate::atlas::{AtlasFormat, ChunkTexture};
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

/// Little-endian bytes of 2-vectors of `f32`.
fn f32x2_bytes(v: &[[f32; 2]]) -> impl Iterator<Item = u8> + '_ {
    v.iter().flatten().flat_map(|x| x.to_le_bytes())
}

/// `v[i]` for each `i` of `src` (the default where `i` is out of range).
fn gather<T: Copy + Default>(v: &[T], src: &[u32]) -> Vec<T> {
    src.iter().map(|&i| v.get(i as usize).copied().unwrap_or_default()).collect()
}

/// Positions, normals and colours of the mesh vertices `src` names, in that order.
#[expect(clippy::type_complexity, reason = "the three attribute lists of one primitive")]
fn gathered(mesh: &Mesh, src: &[u32]) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[u8; 3]>) {
    (gather(&mesh.positions, src), gather(&mesh.normals, src), gather(&mesh.colours, src))
}

/// The vertex data of one primitive.
struct Prim<'a> {
    positions: &'a [[f32; 3]],
    normals: &'a [[f32; 3]],
    colours: &'a [[u8; 3]],
    indices: &'a [u32],
    /// Atlas coordinates; with them the colours go to `_COLOR_0` (see [`glb`]).
    uvs: Option<&'a [[f32; 2]]>,
}

/// One triangle primitive: its vertex data and indices appended to `bin`.
fn primitive(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    material: json::Index<json::Material>,
    p: &Prim<'_>,
) -> json::mesh::Primitive {
    use json::accessor::{ComponentType, Type};
    use json::buffer::Target;
    use json::mesh::Semantic;
    let n = p.positions.len();
    let pos_view = push_view(root, bin, Target::ArrayBuffer, f32_bytes(p.positions));
    let nrm_view = push_view(root, bin, Target::ArrayBuffer, f32_bytes(p.normals));
    let col_view = push_view(root, bin, Target::ArrayBuffer, p.colours.iter().flat_map(|c| [c[0], c[1], c[2], 255]));
    let uv_view = p.uvs.map(|uv| push_view(root, bin, Target::ArrayBuffer, f32x2_bytes(uv)));
    let idx_view = push_view(root, bin, Target::ElementArrayBuffer, p.indices.iter().flat_map(|i| i.to_le_bytes()));
    pad4(bin);
    let pos = accessor(root, pos_view, n, ComponentType::F32, Type::Vec3, false, Some(bounds(p.positions)));
    let nrm = accessor(root, nrm_view, p.normals.len(), ComponentType::F32, Type::Vec3, false, None);
    let col = accessor(root, col_view, p.colours.len(), ComponentType::U8, Type::Vec4, true, None);
    let idx = accessor(root, idx_view, p.indices.len(), ComponentType::U32, Type::Scalar, false, None);
    let mut attributes = std::collections::BTreeMap::new();
    attributes.insert(Checked::Valid(Semantic::Positions), pos);
    if p.normals.len() == n {
        attributes.insert(Checked::Valid(Semantic::Normals), nrm);
    }
    if let (Some(view), Some(uv)) = (uv_view, p.uvs) {
        let a = accessor(root, view, uv.len(), ComponentType::F32, Type::Vec2, false, None);
        attributes.insert(Checked::Valid(Semantic::TexCoords(0)), a);
    }
    if p.colours.len() == n {
        // glTF multiplies COLOR_0 into the texture: a textured primitive keeps its vertex
        // colours under an application-specific name instead.
        let name = if p.uvs.is_some() { Semantic::Extras("COLOR_0".into()) } else { Semantic::Colors(0) };
        attributes.insert(Checked::Valid(name), col);
    }
    json::mesh::Primitive {
        attributes,
        extensions: None,
        extras: Default::default(),
        indices: Some(idx),
        material: Some(material),
        mode: Checked::Valid(json::mesh::Mode::Triangles),
        targets: None,
    }
}

/// The material of a textured chunk: its atlas (an image in the binary chunk) as base colour.
fn atlas_material(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    sampler: &mut Option<json::Index<json::texture::Sampler>>,
    meta: &ChunkMeta,
    t: &ChunkTexture,
) -> json::Index<json::Material> {
    let off = bin.len();
    bin.extend_from_slice(&t.image);
    let view = root.push(json::buffer::View {
        buffer: json::Index::new(0),
        byte_length: USize64::from(t.image.len()),
        byte_offset: Some(USize64::from(off)),
        byte_stride: None,
        name: None,
        target: None,
        extensions: None,
        extras: Default::default(),
    });
    pad4(bin);
    let image = root.push(json::Image {
        buffer_view: Some(view),
        mime_type: Some(json::image::MimeType(t.format.mime().into())),
        name: Some(format!("atlas {}", meta.id)),
        uri: None,
        extensions: None,
        extras: Default::default(),
    });
    let sampler = *sampler.get_or_insert_with(|| {
        use json::texture::{MagFilter, MinFilter, WrappingMode};
        // No mipmaps: a mip level would blend neighbouring crops of the atlas.
        root.push(json::texture::Sampler {
            mag_filter: Some(Checked::Valid(MagFilter::Linear)),
            min_filter: Some(Checked::Valid(MinFilter::Linear)),
            name: None,
            wrap_s: Checked::Valid(WrappingMode::ClampToEdge),
            wrap_t: Checked::Valid(WrappingMode::ClampToEdge),
            extensions: None,
            extras: Default::default(),
        })
    });
    let texture = root.push(json::Texture {
        name: None,
        sampler: Some(sampler),
        source: image,
        extensions: None,
        extras: Default::default(),
    });
    root.push(json::Material {
        name: Some(format!("atlas {}", meta.id)),
        double_sided: true,
        pbr_metallic_roughness: json::material::PbrMetallicRoughness {
            base_color_texture: Some(json::texture::Info {
                index: texture,
                tex_coord: 0,
                extensions: None,
                extras: Default::default(),
            }),
            metallic_factor: json::material::StrengthFactor(0.0),
            roughness_factor: json::material::StrengthFactor(0.8),
            ..Default::default()
        },
        ..Default::default()
    })
}

/// The chunk's mesh: one vertex-coloured triangle primitive, or with a texture a textured one
/// and one for the triangles the atlas does not cover.
fn chunk_mesh(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    materials: &mut Materials,
    meta: &ChunkMeta,
    mesh: &Mesh,
) -> json::Index<json::Mesh> {
    let mut primitives = Vec::with_capacity(2);
    match mesh.texture.as_deref().filter(|t| !t.indices.is_empty()) {
        None => {
            let p = Prim {
                positions: &mesh.positions,
                normals: &mesh.normals,
                colours: &mesh.colours,
                indices: &mesh.indices,
                uvs: None,
            };
            primitives.push(primitive(root, bin, materials.plain, &p));
        }
        Some(t) => {
            let material = atlas_material(root, bin, &mut materials.sampler, meta, t);
            let (pos, nrm, col) = gathered(mesh, &t.source);
            let p = Prim { positions: &pos, normals: &nrm, colours: &col, indices: &t.indices, uvs: Some(&t.uvs) };
            primitives.push(primitive(root, bin, material, &p));
            if !t.plain_indices.is_empty() {
                let (pos, nrm, col) = gathered(mesh, &t.plain_source);
                let p = Prim { positions: &pos, normals: &nrm, colours: &col, indices: &t.plain_indices, uvs: None };
                primitives.push(primitive(root, bin, materials.plain, &p));
            }
        }
    }
    root.push(json::Mesh {
        name: Some(format!("chunk {}", meta.id)),
        primitives,
        weights: None,
        extensions: None,
        extras: Default::default(),
    })
}

/// The materials every chunk shares.
struct Materials {
    /// Vertex colours.
    plain: json::Index<json::Material>,
    /// The atlases' sampler, made with the first atlas.
    sampler: Option<json::Index<json::texture::Sampler>>,
}

/// The chunk's node, with its mesh and its metadata in `extras`.
fn chunk_node(
    root: &mut json::Root,
    bin: &mut Vec<u8>,
    materials: &mut Materials,
    meta: &ChunkMeta,
    mesh: &Mesh,
) -> Result<json::Index<json::Node>, EncodeError> {
    let m = chunk_mesh(root, bin, materials, meta, mesh);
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

/// Encodes chunks as one GLB (an empty list gives a valid file with an empty scene). A chunk
/// with a texture ([`Mesh::texture`]) gets a primitive with `TEXCOORD_0` and a material whose
/// base colour is its atlas (a JPEG in the binary chunk), and a vertex-coloured primitive for
/// the triangles the atlas does not cover; the textured vertices keep their colours as
/// `_COLOR_0`, because glTF would multiply a `COLOR_0` into the texture.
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
    let mut materials = Materials { plain: material, sampler: None };
    let mut bin: Vec<u8> = Vec::new();
    let mut children = Vec::new();
    for (meta, mesh) in chunks {
        if mesh.positions.is_empty() || mesh.indices.is_empty() {
            continue;
        }
        children.push(chunk_node(&mut root, &mut bin, &mut materials, meta, mesh)?);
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
                    Checked::Valid(Semantic::TexCoords(_)) => {
                        typed(a, &|c, t| matches!(c, C::U8 | C::U16 | C::F32) && t == T::Vec2, "TEXCOORD")?
                    }
                    _ => {}
                }
            }
            if let Some(a) = &prim.indices {
                typed(a, &|c, t| matches!(c, C::U8 | C::U16 | C::U32) && t == T::Scalar, "index list")?;
            }
        }
    }
    for (i, image) in root.images.iter().enumerate() {
        // The gltf crate's image source unwraps both of these.
        let Some(v) = image.buffer_view else {
            if image.uri.is_none() {
                return Err(format!("image {i} has neither a buffer view nor a URI"));
            }
            continue;
        };
        if image.mime_type.is_none() {
            return Err(format!("image {i} in a buffer view has no MIME type"));
        }
        let view = root.buffer_views.get(v.value()).ok_or_else(|| format!("image {i}: buffer view does not exist"))?;
        let off = view.byte_offset.map_or(0, |o| o.0);
        if view.buffer.value() != 0 || off.checked_add(view.byte_length.0).is_none_or(|e| e > blob_len as u64) {
            return Err(format!("image {i} lies outside the {blob_len}-byte binary chunk"));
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
        let mut tex: Option<ChunkTexture> = None;
        let mut plain: (Vec<u32>, Vec<u32>) = (Vec::new(), Vec::new());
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
            let mut colours: Vec<[u8; 3]> =
                reader.read_colors(0).map(|r| r.into_rgb_u8().collect()).unwrap_or_default();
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
            // The first primitive with an atlas becomes the chunk's texture; any other is read
            // as vertex-coloured.
            let atlas = if tex.is_none() { read_atlas(&prim, blob, name)? } else { None };
            if atlas.is_some() && colours.is_empty() {
                colours = extra_colours(&prim, blob).unwrap_or_default();
            }
            let base = u32::try_from(base).map_err(|_| fail("too many vertices".into()))?;
            let count = u32::try_from(n).map_err(|_| fail("too many vertices".into()))?;
            match atlas {
                Some((image, format, width, height)) => {
                    let uvs: Vec<[f32; 2]> = match reader.read_tex_coords(0) {
                        Some(r) => r.into_f32().collect(),
                        None => Vec::new(),
                    };
                    if uvs.len() != n || uvs.iter().flatten().any(|v| !v.is_finite()) {
                        return Err(fail(format!("node `{name}`: TEXCOORD_0 is not one finite pair per vertex")));
                    }
                    tex = Some(ChunkTexture {
                        source: (base..base + count).collect(),
                        uvs,
                        indices: indices.clone(),
                        plain_source: Vec::new(),
                        plain_indices: Vec::new(),
                        image,
                        format,
                        width,
                        height,
                    });
                }
                None => {
                    let pb = u32::try_from(plain.0.len()).map_err(|_| fail("too many vertices".into()))?;
                    plain.0.extend(base..base + count);
                    plain.1.extend(indices.iter().map(|i| i + pb));
                }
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
            m.indices.extend(indices.iter().map(|i| i + base));
        }
        if let Some(mut t) = tex {
            (t.plain_source, t.plain_indices) = plain;
            m.texture = Some(Box::new(t));
        }
        out.push((meta, m));
    }
    Ok(out)
}

/// The atlas of a primitive that has one: `TEXCOORD_0` and a base-colour texture whose image is
/// a JPEG or PNG in the binary chunk. Returns the encoded image, its format and size (read from
/// its header; the image is not decoded).
#[expect(clippy::type_complexity, reason = "a private helper's one tuple")]
fn read_atlas(
    prim: &gltf::Primitive<'_>,
    blob: Option<&[u8]>,
    name: &str,
) -> Result<Option<(Vec<u8>, AtlasFormat, u32, u32)>, EncodeError> {
    let fail = |m: String| EncodeError::Glb(format!("node `{name}`: {m}"));
    if prim.get(&gltf::Semantic::TexCoords(0)).is_none() {
        return Ok(None);
    }
    let Some(info) = prim.material().pbr_metallic_roughness().base_color_texture() else { return Ok(None) };
    if info.tex_coord() != 0 {
        return Ok(None);
    }
    let gltf::image::Source::View { view, mime_type } = info.texture().source().source() else { return Ok(None) };
    let format = match mime_type {
        "image/jpeg" => AtlasFormat::Jpeg,
        "image/png" => AtlasFormat::Png,
        other => return Err(fail(format!("texture of MIME type `{other}` (JPEG or PNG expected)"))),
    };
    // Inside the binary chunk: checked by `check_layout`.
    let bytes = blob.and_then(|b| b.get(view.offset()..view.offset() + view.length()));
    let bytes = bytes.ok_or_else(|| fail("texture image outside the binary chunk".into()))?;
    let magic_ok = match format {
        AtlasFormat::Jpeg => bytes.starts_with(&[0xFF, 0xD8, 0xFF]),
        AtlasFormat::Png => bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
    };
    if !magic_ok {
        return Err(fail(format!("texture image is not a {} file", format.mime())));
    }
    let f = match format {
        AtlasFormat::Jpeg => image::ImageFormat::Jpeg,
        AtlasFormat::Png => image::ImageFormat::Png,
    };
    let (width, height) = image::ImageReader::with_format(std::io::Cursor::new(bytes), f)
        .into_dimensions()
        .map_err(|e| fail(format!("texture image: {e}")))?;
    if width == 0 || height == 0 {
        return Err(fail("texture image has no pixels".into()));
    }
    Ok(Some((bytes.to_vec(), format, width, height)))
}

/// The `_COLOR_0` vertex colours of a textured primitive, when stored as [`glb`] writes them
/// (normalised `u8` RGBA).
fn extra_colours(prim: &gltf::Primitive<'_>, blob: Option<&[u8]>) -> Option<Vec<[u8; 3]>> {
    let a = prim.get(&gltf::Semantic::Extras("COLOR_0".into()))?;
    if a.data_type() != gltf::accessor::DataType::U8 || a.dimensions() != gltf::accessor::Dimensions::Vec4 {
        return None;
    }
    let it = gltf::accessor::Iter::<[u8; 4]>::new(a, |b: gltf::Buffer<'_>| if b.index() == 0 { blob } else { None })?;
    Some(it.map(|c| [c[0], c[1], c[2]]).collect())
}
