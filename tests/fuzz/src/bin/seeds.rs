//! Writes the starting corpora of the fuzz targets (`seeds DIR`): small valid inputs of each
//! format, made with the project's own writers. AFL++ grows the corpora from these.
use endo_map::encode::{ChunkMeta, glb, write_ply};
use endo_map::volume::{ChunkId, Mesh};
use std::path::Path;

fn put(dir: &Path, target: &str, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    let d = dir.join(target);
    std::fs::create_dir_all(&d)?;
    std::fs::write(d.join(name), bytes)
}

fn main() -> std::io::Result<()> {
    let dir = std::env::args().nth(1).unwrap_or_else(|| "corpus".into());
    let dir = Path::new(&dir);
    let mesh = Mesh {
        positions: vec![[0.0, 0.0, 50.0], [1.0, 0.0, 50.0], [0.0, 1.0, 50.0], [1.0, 1.0, 51.0]],
        normals: vec![[0.0, 0.0, -1.0]; 4],
        colours: vec![[200, 90, 80], [190, 80, 70], [180, 70, 60], [170, 60, 50]],
        indices: vec![0, 1, 2, 2, 1, 3],
        texture: None,
    };
    let meta = ChunkMeta { id: ChunkId([1, -2, 3]), version: 4, keyframe_id: 5, t_source_s: 1.5 };
    let chunk = glb(&[(meta, &mesh)]).map_err(std::io::Error::other)?;
    put(dir, "glb", "chunk.glb", &chunk)?;
    // The same chunk with its first triangle textured from a 4×4 atlas.
    let rgb: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 21 % 256) as u8).collect();
    let image = endo_map::atlas::encode_jpeg(&rgb, 4, 4, 90).map_err(std::io::Error::other)?;
    let textured = Mesh {
        texture: Some(Box::new(endo_map::atlas::ChunkTexture {
            source: vec![0, 1, 2],
            uvs: vec![[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]],
            indices: vec![0, 1, 2],
            plain_source: vec![2, 1, 3],
            plain_indices: vec![0, 1, 2],
            image,
            format: endo_map::atlas::AtlasFormat::Jpeg,
            width: 4,
            height: 4,
        })),
        ..mesh.clone()
    };
    put(dir, "glb", "textured-chunk.glb", &glb(&[(meta, &textured)]).map_err(std::io::Error::other)?)?;
    put(dir, "frame-stream", "two-frames", &frame_stream([0.0; 5])?)?;
    put(dir, "frame-stream", "two-frames-lens", &frame_stream([-0.3, 0.05, 0.001, -0.002, 0.0])?)?;
    let mut ply = Vec::new();
    write_ply(&mesh, &mut ply)?;
    put(dir, "ply", "binary.ply", &ply)?;
    put(
        dir,
        "ply",
        "ascii.ply",
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
          element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
    )?;
    put(dir, "config", "small.toml", b"[source]\nfps = 30.0\nwidth = 320\n[pipeline]\npool_frames = 8\n")?;
    put(
        dir,
        "config",
        "tables.toml",
        b"[odometry]\nanchor = \"region\"\nregion = [0, 0, 10, 10]\n[mesh]\nvoxel_mm = 1.0\n",
    )?;
    put(
        dir,
        "recording",
        "index",
        b"\x00# seq\tt_capture_ns\tfile\n0\t0\tframes/00000000.png\n1\t33000000\tframes/00000001.png\n",
    )?;
    put(
        dir,
        "recording",
        "metadata",
        b"\x01{\"format\": \"endo-edge recording\", \"version\": 1, \"source\": \"sim\", \"max_width\": 640}",
    )?;
    let mut yuyv = vec![0u8, 4, 2, 0];
    yuyv.extend((0..32).map(|i| (i * 7) as u8));
    put(dir, "convert", "yuyv-4x2", &yuyv)?;
    let mut rgb = vec![2u8, 2, 2, 0];
    rgb.extend((0..12).map(|i| (i * 19) as u8));
    put(dir, "convert", "rgb-2x2", &rgb)?;
    let mut key = b"endo/tower-1/mesh/1_-2_3".to_vec();
    let mut msg = vec![0u8, key.len() as u8];
    msg.append(&mut key);
    let att = br#"{"seq":1,"t_capture_unix_ns":1,"t_source_s":0.5}"#;
    msg.push(att.len() as u8);
    msg.extend_from_slice(att);
    msg.extend_from_slice(&chunk);
    put(dir, "subscriber", "mesh", &msg)?;
    let pose = br#"{"seq":1,"t_source_s":0.5,"state":"tracking","position_mm":[1,2,3],"orientation_xyzw":[0,0,0,1]}"#;
    let key = b"endo/tower-1/pose";
    let mut msg = vec![0u8, key.len() as u8];
    msg.extend_from_slice(key);
    msg.push(0);
    msg.extend_from_slice(pose);
    put(dir, "subscriber", "pose", &msg)?;
    // OpenIGTLink: a stream of the messages the server sends and reads (mode byte 0), and
    // bodies alone (mode bytes 1 to 4).
    use endo_igtl::codec;
    let io = std::io::Error::other;
    let mut stream = vec![0u8];
    let mut transform = [0u8; codec::TRANSFORM_MESSAGE];
    codec::transform_message(&mut transform, "endo-camera", 7, &[1., 0., 0., 0., 1., 0., 0., 0., 1., 4., 5., 6.]).map_err(io)?;
    stream.extend_from_slice(&transform);
    let colours = codec::Attribute { kind: codec::ATTR_POINT_SCALAR, components: 3, name: "RGB".into(), data: vec![0.5; 12] };
    let poly = codec::polydata_body(&mesh.positions, &mesh.indices, &[colours]).map_err(io)?;
    stream.extend(codec::message("POLYDATA", "chunk_1_-2_3", 7, &poly).map_err(io)?);
    let status = codec::Status { code: 1, subcode: 0, error_name: "tracking".into(), message: "{}".into() }.encode().map_err(io)?;
    stream.extend(codec::message("STATUS", "endo-edge", 7, &status).map_err(io)?);
    let image = codec::ImageHeader { components: 3, scalar_type: codec::SCALAR_UINT8, size: [2, 2, 1], matrix: [[1., 0., 0.], [0., 1., 0.], [0., 0., 1.], [0., 0., 50.]] };
    let image = image.encode(&[9u8; 12]).map_err(io)?;
    stream.extend(codec::message("IMAGE", "endo-keyframe", 7, &image).map_err(io)?);
    stream.extend(codec::message("GET_POLYDATA", "", 0, &[]).map_err(io)?);
    put(dir, "igtl", "stream", &stream)?;
    for (mode, body) in [(1u8, transform[codec::HEADER_SIZE..].to_vec()), (2, status), (3, poly), (4, image)] {
        let mut b = vec![mode];
        b.extend(body);
        put(dir, "igtl", &format!("body-{mode}"), &b)?;
    }
    Ok(())
}

/// A 4 × 3 frame stream with ground truth and two frames, as `endo-edge hil-sim` writes it, for
/// a lens with `distortion`.
fn frame_stream(distortion: [f64; 5]) -> std::io::Result<Vec<u8>> {
    use endo_core::frame_stream::{StreamHeader, encode_frame};
    let h = StreamHeader { source: "seed".into(), width: 4, height: 3, fps: 30.0, ground_truth: true, distortion };
    let mut f = endo_core::frame::Frame::with_capacity(4, 3, 1, true);
    f.raw.set_size(4, 3).map_err(std::io::Error::other)?;
    f.raw.as_bytes_mut().iter_mut().enumerate().for_each(|(i, b)| *b = (i * 9) as u8);
    f.truth.depth_mm = (0..12).map(|i| 40.0 + i as f32).collect();
    f.truth.tool_mask = (0..12).map(|i| if i < 4 { 255 } else { 0 }).collect();
    f.truth.intrinsics = endo_core::frame::Intrinsics { fx: 3.0, fy: 3.0, cx: 2.0, cy: 1.5, width: 4, height: 3, distortion };
    let mut out = Vec::new();
    h.write_to(&mut out)?;
    let mut buf = Vec::new();
    for seq in 0..2 {
        encode_frame(&h, seq, 1_000_000 * seq, &f, &mut buf)?;
        out.extend_from_slice(&buf);
    }
    Ok(out)
}
