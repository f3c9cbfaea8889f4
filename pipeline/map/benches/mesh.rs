//! Cost of the mapper's parts on a 640×480 depth map of a curved wall: fusing one keyframe into
//! the TSDF, meshing one chunk by surface nets, colouring a chunk from held keyframes,
//! building its texture atlas, and encoding it as GLB (with vertex colours only, and textured).
//!
//! `cargo bench -p endo-map --bench mesh`

use criterion::{Criterion, criterion_group, criterion_main};
use endo_core::camera::CameraModel;
use endo_map::atlas::{self, AtlasParams, AtlasScratch};
use endo_map::encode::{ChunkMeta, glb};
use endo_map::keyframes::{Keyframe, KeyframeMap};
use endo_map::mapper::colour_from_keyframes;
use endo_map::volume::ChunkScratch;
use endo_map::{ChunkId, Mesh, TextureMapping, Volume, VolumeParams};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use std::hint::black_box;

const W: u32 = 640;
const H: u32 = 480;

fn camera() -> CameraModel {
    CameraModel { fx: 457.0, fy: 457.0, cx: 319.5, cy: 239.5, distortion: [0.0; 5] }
}

/// A wall 60 mm away with folds a few millimetres deep.
fn wall_depth() -> Vec<f32> {
    let k = camera();
    let mut d = vec![0f32; (W * H) as usize];
    for y in 0..H {
        for x in 0..W {
            let (nx, ny) = ((f64::from(x) - k.cx) / k.fx, (f64::from(y) - k.cy) / k.fy);
            d[(y * W + x) as usize] = (60.0 + 4.0 * (nx * 9.0).sin() * (ny * 7.0).cos() + 10.0 * nx * nx) as f32;
        }
    }
    d
}

fn keyframe(id: u32, pose: Isometry3<f64>, depth: &[f32]) -> Keyframe {
    let mut k = Keyframe::with_capacity((W * H * 4) as usize, (W * H) as usize);
    k.id = id;
    k.world_from_camera = pose;
    k.camera = camera();
    k.raw_width = W;
    k.raw_height = H;
    k.fov = Some([319.5, 239.5, 264.0]);
    k.texture.set_size(2 * W, 2 * H).expect("fits");
    for (i, b) in k.texture.as_bytes_mut().iter_mut().enumerate() {
        *b = (i * 7 % 251) as u8;
    }
    k.mapping = TextureMapping { x0: 0.0, y0: 0.0, scale: 2.0 };
    k.depth.extend_from_slice(depth);
    k.depth_width = W;
    k.depth_height = H;
    k
}

fn params() -> VolumeParams {
    VolumeParams::from_config(&config::MeshConfig::default())
}

fn mapping(c: &mut Criterion) {
    let depth = wall_depth();
    let poses: Vec<Isometry3<f64>> = (0..8)
        .map(|i| {
            Isometry3::from_parts(
                Translation3::new(f64::from(i) * 1.5, 0.0, 0.0),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.01 * f64::from(i), 0.0)),
            )
        })
        .collect();
    let kfs: Vec<Keyframe> = poses.iter().enumerate().map(|(i, p)| keyframe(i as u32, *p, &depth)).collect();
    let mut group = c.benchmark_group("map");
    group.sample_size(20);
    group.bench_function("fuse one 640x480 keyframe into the TSDF", |b| {
        let mut v = Volume::new(params());
        let mut i = 0;
        b.iter(|| {
            let kf = &kfs[i % kfs.len()];
            i += 1;
            black_box(v.integrate(&kf.view()));
        })
    });
    let mut v = Volume::new(params());
    for kf in &kfs {
        v.integrate(&kf.view());
    }
    let mut dirty = Vec::new();
    v.take_dirty(&mut dirty);
    let mut scratch = ChunkScratch::default();
    let mut mesh = Mesh::default();
    // The chunk with the most surface.
    let busiest = dirty
        .iter()
        .copied()
        .max_by_key(|&id| {
            v.mesh_chunk(id, &mut scratch, &mut mesh);
            mesh.positions.len()
        })
        .unwrap_or(ChunkId([0, 0, 0]));
    v.mesh_chunk(busiest, &mut scratch, &mut mesh);
    println!(
        "busiest chunk {busiest}: {} vertices, {} faces; {} chunks in all",
        mesh.positions.len(),
        mesh.faces(),
        dirty.len()
    );
    group.bench_function("surface nets on the busiest chunk", |b| {
        b.iter(|| v.mesh_chunk(black_box(busiest), &mut scratch, &mut mesh))
    });
    let mut map = KeyframeMap::new(24, 0.8, (W * H * 4) as usize, (W * H / 4) as usize);
    for kf in &kfs {
        map.insert(kf).expect("fits");
    }
    let mut best = Vec::new();
    group.bench_function("colour that chunk from 8 keyframes", |b| {
        b.iter(|| black_box(colour_from_keyframes(&mut mesh, &map, busiest, 1.0, &mut best)))
    });
    // Coloured once outside the bench too, so that the atlas below has its keyframes whichever
    // benches a filter picks.
    colour_from_keyframes(&mut mesh, &map, busiest, 1.0, &mut best);
    let meta = ChunkMeta { id: busiest, version: 1, keyframe_id: 0, t_source_s: 0.0 };
    group.bench_function("GLB of that chunk", |b| b.iter(|| black_box(glb(&[(meta, &mesh)]).map(|v| v.len()))));
    // The default settings (1024 texels a side, JPEG 90); the keyframes' texture is noise-like,
    // the worst case for JPEG.
    let d = config::MeshConfig::default();
    let params = AtlasParams { max_px: d.atlas_max_px, quality: d.atlas_quality };
    let mut atlas_scratch = AtlasScratch::default();
    group.bench_function("texture atlas of that chunk", |b| {
        b.iter(|| {
            black_box(atlas::build(&mesh, &best, &map, &params, &mut atlas_scratch).map(|t| t.map(|t| t.image.len())))
        })
    });
    let plain_bytes = glb(&[(meta, &mesh)]).map_or(0, |v| v.len());
    mesh.texture = atlas::build(&mesh, &best, &map, &params, &mut atlas_scratch).ok().flatten().map(Box::new);
    if let Some(t) = mesh.texture.as_deref() {
        println!(
            "atlas {}x{}: {} of {} faces textured, {:.1} texels/mm², GLB {} bytes (vertex colours only: {})",
            t.width,
            t.height,
            t.textured_faces(),
            mesh.faces(),
            t.texels_per_mm2(&mesh).unwrap_or(0.0),
            glb(&[(meta, &mesh)]).map_or(0, |v| v.len()),
            plain_bytes
        );
    }
    group.bench_function("GLB of that chunk, textured", |b| {
        b.iter(|| black_box(glb(&[(meta, &mesh)]).map(|v| v.len())))
    });
    // The JPEG encoders on that atlas: the one used (jpeg-encoder, 4:2:0) and the `image`
    // crate's (4:4:4), on the atlas as built and on a smooth image of the same size.
    if let Some(t) = mesh.texture.as_deref() {
        let noisy = image::load_from_memory(&t.image).expect("the atlas decodes").to_rgb8().into_raw();
        let (w, h) = (t.width, t.height);
        let smooth: Vec<u8> = (0..w * h * 3).map(|i| ((i / 3 % w) / 3 + (i / 3 / w) / 4 + i % 3 * 40) as u8).collect();
        for (what, rgb) in [("atlas", &noisy), ("smooth", &smooth)] {
            println!(
                "JPEG of the {what} image: jpeg-encoder 4:2:0 {} bytes, image 4:4:4 {} bytes",
                atlas::encode_jpeg(rgb, w, h, 90).map_or(0, |v| v.len()),
                image_jpeg(rgb, w, h).len()
            );
            group.bench_function(format!("JPEG of the {what} image, jpeg-encoder 4:2:0 (used)"), |b| {
                b.iter(|| black_box(atlas::encode_jpeg(rgb, w, h, 90).map(|v| v.len())))
            });
            group.bench_function(format!("JPEG of the {what} image, image crate 4:4:4"), |b| {
                b.iter(|| black_box(image_jpeg(rgb, w, h).len()))
            });
        }
    }
    group.bench_function("insert a keyframe into a full map (redundancy check)", |b| {
        let mut i = 100;
        let mut kf = kfs[0].clone();
        b.iter(|| {
            i += 1;
            kf.id = i;
            kf.world_from_camera = poses[(i % 8) as usize];
            black_box(map.insert(&kf).map(|x| x.slot))
        })
    });
    group.finish();
}

/// `rgb` as JPEG at quality 90 with the `image` crate's encoder.
fn image_jpeg(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode(rgb, w, h, image::ExtendedColorType::Rgb8)
        .expect("encodes");
    out
}

criterion_group!(benches, mapping);
criterion_main!(benches);
