//! Mesh encodings: binary glTF 2.0 (GLB) for subscribers and viewers, PLY for tools.
//!
//! GLB layout: one glTF node per chunk (named `chunk <id>`, with `extras`
//! `{"chunk": "<id>", "version": n, "keyframe": k, "t_source_s": t}`), each with one triangle
//! primitive: `POSITION` (f32 ×3, millimetres, world frame), `NORMAL` (f32 ×3), `COLOR_0`
//! (normalised u8 RGBA) and `u32` indices. The chunk nodes hang under one root node,
//! `endo-world`, that scales millimetres to metres and turns the camera convention (x right,
//! y down, z forward) into glTF's (y up): a viewer shows the map the right way up in metres,
//! while a program that reads the accessors gets the appliance's world coordinates unchanged.
//!
//! [`glb`] writes and [`read_glb`] reads GLB; [`write_ply`] and [`read_ply`] PLY; every failure
//! is an [`EncodeError`] that names what it could not read or write.

mod glb;
mod ply;

pub use glb::{glb, read_glb};
pub use ply::{parse_ply, read_ply, write_ply};

use crate::volume::{ChunkId, Mesh};

/// Why a mesh could not be encoded, written or read.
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
    /// A GLB could not be read.
    #[error("not a valid endo-edge GLB: {0}")]
    Glb(String),
    /// A PLY file could not be read.
    #[error("{file}: {reason}")]
    Ply {
        /// The file.
        file: String,
        /// What is wrong.
        reason: String,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn quad() -> Mesh {
        Mesh {
            positions: vec![[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [1.0, 1.0, 10.0], [0.0, 1.0, 10.0]],
            normals: vec![[0.0, 0.0, -1.0]; 4],
            colours: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]],
            indices: vec![0, 1, 2, 0, 2, 3],
            texture: None,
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

    /// A GLB of `quad()` whose JSON `change` edits, as a peer on the network could send it.
    fn tampered(change: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
        tampered_mesh(&quad(), change)
    }

    /// A GLB of `mesh` whose JSON `change` edits.
    fn tampered_mesh(mesh: &Mesh, change: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
        let meta = ChunkMeta { id: ChunkId([1, 2, 3]), version: 1, keyframe_id: 1, t_source_s: 0.0 };
        let bytes = glb(&[(meta, mesh)]).expect("encodes");
        let g = gltf::binary::Glb::from_slice(&bytes).expect("container");
        let mut json: serde_json::Value = serde_json::from_slice(&g.json).expect("json");
        change(&mut json);
        let mut text = serde_json::to_vec(&json).expect("json");
        while !text.len().is_multiple_of(4) {
            text.push(b' ');
        }
        let out = gltf::binary::Glb {
            header: gltf::binary::Header { magic: *b"glTF", version: 2, length: 0 },
            json: std::borrow::Cow::Owned(text),
            bin: g.bin.clone(),
        };
        out.to_vec().expect("container")
    }

    #[test]
    fn hostile_glb_layouts_are_errors_not_panics() {
        type Change = Box<dyn Fn(&mut serde_json::Value)>;
        let cases: Vec<(&str, Change)> = vec![
            ("position stride 4", Box::new(|j| j["bufferViews"][0]["byteStride"] = 4.into())),
            (
                "accessor index past the list",
                Box::new(|j| j["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 99.into()),
            ),
            ("indices past the list", Box::new(|j| j["meshes"][0]["primitives"][0]["indices"] = 1000.into())),
            ("count past the view", Box::new(|j| j["accessors"][0]["count"] = 1_000_000.into())),
            ("view past the blob", Box::new(|j| j["bufferViews"][1]["byteLength"] = 1_000_000.into())),
            ("view offset overflow", Box::new(|j| j["bufferViews"][0]["byteOffset"] = u64::MAX.into())),
            ("view of a missing buffer", Box::new(|j| j["bufferViews"][0]["buffer"] = 7.into())),
            ("node of a missing mesh", Box::new(|j| j["nodes"][0]["mesh"] = 5.into())),
        ];
        for (what, change) in &cases {
            let bytes = tampered(change);
            match std::panic::catch_unwind(|| read_glb(&bytes)) {
                Ok(Err(e)) => assert!(e.to_string().starts_with("not a valid endo-edge GLB"), "{what}: {e}"),
                Ok(Ok(_)) => panic!("{what}: accepted"),
                Err(_) => panic!("{what}: read_glb panicked"),
            }
        }
        // The untouched file still reads.
        assert_eq!(read_glb(&tampered(|_| {})).expect("valid")[0].1.positions.len(), 4);
    }

    /// `quad()` with its first triangle textured from an 8×8 JPEG atlas.
    fn textured_quad() -> Mesh {
        let mut m = quad();
        let mut jpeg = Vec::new();
        let rgb: Vec<u8> = (0..8 * 8 * 3).map(|i| (i * 5 % 256) as u8).collect();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode(&rgb, 8, 8, image::ExtendedColorType::Rgb8)
            .expect("jpeg");
        m.texture = Some(Box::new(crate::atlas::ChunkTexture {
            source: vec![0, 1, 2],
            uvs: vec![[0.1, 0.1], [0.9, 0.1], [0.9, 0.9]],
            indices: vec![0, 1, 2],
            plain_source: vec![0, 2, 3],
            plain_indices: vec![0, 1, 2],
            image: jpeg,
            format: crate::atlas::AtlasFormat::Jpeg,
            width: 8,
            height: 8,
        }));
        m
    }

    #[test]
    fn a_textured_chunk_is_valid_gltf_and_reads_back_whole() {
        let m = textured_quad();
        let meta = ChunkMeta { id: ChunkId([0, 1, 2]), version: 3, keyframe_id: 2, t_source_s: 0.5 };
        let bytes = glb(&[(meta, &m)]).expect("encode");
        // What a glTF viewer sees: a textured primitive without COLOR_0 (glTF would multiply it
        // into the texture), and a vertex-coloured one for the rest.
        let g = gltf::Gltf::from_slice(&bytes).expect("valid glTF 2.0");
        let blob = g.blob.as_deref().expect("BIN chunk");
        let prims: Vec<_> = g.meshes().next().expect("mesh").primitives().collect();
        assert_eq!(prims.len(), 2);
        let info = prims[0].material().pbr_metallic_roughness().base_color_texture().expect("base colour texture");
        let gltf::image::Source::View { view, mime_type } = info.texture().source().source() else { panic!("uri") };
        assert_eq!(mime_type, "image/jpeg");
        let t = m.texture.as_deref().expect("texture");
        assert_eq!(&blob[view.offset()..view.offset() + view.length()], t.image.as_slice());
        let r = prims[0].reader(|_| Some(blob));
        let uv: Vec<[f32; 2]> = r.read_tex_coords(0).expect("uvs").into_f32().collect();
        assert_eq!(uv, t.uvs);
        assert!(r.read_colors(0).is_none(), "no COLOR_0 on the textured primitive");
        assert!(prims[0].get(&gltf::Semantic::Extras("COLOR_0".into())).is_some());
        assert!(prims[1].reader(|_| Some(blob)).read_colors(0).is_some());
        assert!(prims[1].material().pbr_metallic_roughness().base_color_texture().is_none());
        // Read back: the same triangles, colours and texture (vertices copied per primitive).
        let back = read_glb(&bytes).expect("decode");
        let (got_meta, got) = &back[0];
        assert_eq!(*got_meta, meta);
        assert_eq!(got.faces(), 2);
        let gt = got.texture.as_deref().expect("texture read back");
        assert_eq!((gt.width, gt.height, &gt.image, &gt.uvs, &gt.indices), (8, 8, &t.image, &t.uvs, &t.indices));
        let tri = |mesh: &Mesh, src: &[u32], idx: &[u32]| -> Vec<([f32; 3], [u8; 3])> {
            idx.iter()
                .map(|&i| (mesh.positions[src[i as usize] as usize], mesh.colours[src[i as usize] as usize]))
                .collect()
        };
        assert_eq!(
            tri(got, &gt.source, &gt.indices),
            tri(&m, &t.source, &t.indices),
            "textured triangle and its colours"
        );
        assert_eq!(tri(got, &gt.plain_source, &gt.plain_indices), tri(&m, &t.plain_source, &t.plain_indices));
        // Written again, it is the same file.
        assert_eq!(glb(&[(meta, got)]).expect("encode"), bytes);
    }

    #[test]
    fn hostile_textures_are_errors_not_panics() {
        let m = textured_quad();
        let json: serde_json::Value = {
            let bytes = glb(&[(ChunkMeta { id: ChunkId([0, 0, 0]), version: 1, keyframe_id: 1, t_source_s: 0.0 }, &m)])
                .expect("encodes");
            let g = gltf::binary::Glb::from_slice(&bytes).expect("container");
            serde_json::from_slice(&g.json).expect("json")
        };
        let image_view = json["images"][0]["bufferView"].as_u64().expect("image view") as usize;
        let uv = json["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"].as_u64().expect("uv") as usize;
        type Change = Box<dyn Fn(&mut serde_json::Value)>;
        let cases: Vec<(&str, &str, Change)> = vec![
            (
                "image past the blob",
                "outside",
                Box::new(move |j| j["bufferViews"][image_view]["byteLength"] = 1_000_000.into()),
            ),
            ("image view missing", "", Box::new(|j| j["images"][0]["bufferView"] = 99.into())),
            ("GIF", "MIME type `image/gif`", Box::new(|j| j["images"][0]["mimeType"] = "image/gif".into())),
            ("PNG that is a JPEG", "not a image/png", Box::new(|j| j["images"][0]["mimeType"] = "image/png".into())),
            ("texture of a missing image", "", Box::new(|j| j["textures"][0]["source"] = 9.into())),
            (
                "image without a MIME type",
                "no MIME type",
                Box::new(|j| {
                    j["images"][0].as_object_mut().map(|o| o.remove("mimeType"));
                }),
            ),
            (
                "image of nothing",
                "neither a buffer view nor a URI",
                Box::new(|j| {
                    j["images"][0].as_object_mut().map(|o| o.remove("bufferView"));
                }),
            ),
            ("texcoord of scalars", "TEXCOORD", Box::new(move |j| j["accessors"][uv]["type"] = "SCALAR".into())),
            (
                "header of a JPEG only",
                "texture image",
                Box::new(move |j| j["bufferViews"][image_view]["byteLength"] = 4.into()),
            ),
        ];
        for (what, says, change) in &cases {
            let bad = tampered_mesh(&m, change);
            match std::panic::catch_unwind(|| read_glb(&bad)) {
                Ok(Err(e)) => assert!(e.to_string().contains(says), "{what}: {e}"),
                Ok(Ok(_)) => panic!("{what}: accepted"),
                Err(_) => panic!("{what}: read_glb panicked"),
            }
        }
        // The untouched file still reads, with its texture.
        assert!(read_glb(&tampered_mesh(&m, |_| {})).expect("valid")[0].1.texture.is_some());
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
