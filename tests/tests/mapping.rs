//! The keyframe map and live meshing end to end: simulator → pipeline → mapper → mesh chunks.

use config::Config;
use endo_eval::surface::{align_poses, sample_surface, surface_errors, thin, truth_surface};
use endo_graph::prelude::*;
use endo_map::encode::{ChunkMeta, glb};
use endo_map::{ChunkId, MapState};
use nalgebra::{Isometry3, Point3};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Width and height of a chunk's texture atlas, when it has one.
type AtlasSize = Option<(u32, u32)>;

#[derive(Default)]
struct Seen {
    /// (id, version, vertices, GLB) of every chunk update, in order.
    updates: Vec<(ChunkId, u32, usize, Vec<u8>)>,
    /// (faces, textured faces, atlas size) of every update, in the same order.
    faces: Vec<(usize, usize, AtlasSize)>,
}

#[derive(Default)]
struct Truth {
    surface: Vec<Point3<f32>>,
    poses: Vec<(Isometry3<f64>, Isometry3<f64>)>,
}

fn run(cfg: &Config, frames: u64, keep_glb: bool) -> (MapState, Seen, Truth) {
    let std = endo_graph::standard_pipeline(cfg, tests::sim_source(cfg)).expect("standard pipeline");
    let mapper = std.mapping.expect("the map runs by default");
    let seen: Arc<Mutex<Seen>> = Arc::default();
    let sink_seen = Arc::clone(&seen);
    mapper.set_sink(Box::new(move |u| {
        let bytes = if keep_glb {
            let meta =
                ChunkMeta { id: u.id, version: u.version, keyframe_id: u.keyframe_id, t_source_s: u.stamp.t_source_s };
            glb(&[(meta, u.mesh)]).expect("encodes")
        } else {
            Vec::new()
        };
        let mut seen = sink_seen.lock().expect("lock");
        seen.updates.push((u.id, u.version, u.mesh.positions.len(), bytes));
        let t = u.mesh.texture.as_deref();
        seen.faces.push((u.mesh.faces(), t.map_or(0, |t| t.textured_faces()), t.map(|t| (t.width, t.height))));
    }));
    let truth: Arc<Mutex<Truth>> = Arc::default();
    let sink_truth = Arc::clone(&truth);
    let (lo, hi) = (cfg.mesh.min_depth_mm as f32, cfg.mesh.max_depth_mm as f32);
    let report = std
        .builder
        .max_frames(Some(frames))
        .sink(Box::new(move |f: &Frame| {
            if f.pose.keyframe && f.pose.has_pose() {
                let mut t = sink_truth.lock().expect("lock");
                truth_surface(f, lo, hi, 2, &mut t.surface);
                t.poses.push((f.pose.world_from_camera, f.truth.world_from_camera));
            }
        }))
        .start()
        .expect("starts")
        .join();
    assert_eq!(report.completed, frames);
    let state = mapper.join().expect("the mapper stops cleanly");
    let seen = std::mem::take(&mut *seen.lock().expect("lock"));
    let truth = std::mem::take(&mut *truth.lock().expect("lock"));
    (state, seen, truth)
}

#[test]
fn a_simulated_run_is_meshed_in_chunks_that_parse_and_match_the_truth() {
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    let (state, seen, truth) = run(&cfg, 240, true);
    assert!(state.report.fused >= 2, "{:?}", state.report);
    assert!(!seen.updates.is_empty());

    // Versions of a chunk count up by one, and every update is a valid GLB of that chunk.
    // With `mesh.texture = "atlas"` (the default), chunks are textured: all of a chunk's faces
    // are in its GLB, in a textured primitive (its atlas a JPEG of the stated size) and a
    // vertex-coloured one.
    let mut last: HashMap<ChunkId, (u32, usize)> = HashMap::new();
    let mut textured_updates = 0;
    for ((id, version, vertices, bytes), &(faces, textured, atlas)) in seen.updates.iter().zip(&seen.faces) {
        let prev = last.get(id).map_or(0, |v| v.0);
        assert_eq!(*version, prev + 1, "chunk {id}");
        last.insert(*id, (*version, *vertices));
        let g = gltf::Gltf::from_slice(bytes).expect("valid glTF 2.0");
        if *vertices > 0 {
            let node = g.nodes().find(|n| n.mesh().is_some()).expect("a chunk node");
            assert_eq!(node.name(), Some(format!("chunk {id}").as_str()));
            let blob = g.blob.as_deref().expect("binary chunk");
            let prims: Vec<_> = node.mesh().expect("a mesh").primitives().collect();
            let count = |p: &gltf::Primitive<'_>| {
                p.reader(|_| Some(blob)).read_indices().expect("indices").into_u32().len() / 3
            };
            assert_eq!(prims.iter().map(count).sum::<usize>(), faces, "chunk {id} v{version}: every face once");
            if let Some((w, h)) = atlas {
                textured_updates += 1;
                assert_eq!(count(&prims[0]), textured);
                let info = prims[0].material().pbr_metallic_roughness().base_color_texture().expect("its atlas");
                let gltf::image::Source::View { view, .. } = info.texture().source().source() else { panic!("a URI") };
                let jpeg = &blob[view.offset()..view.offset() + view.length()];
                let img = image::load_from_memory(jpeg).expect("the atlas decodes");
                assert_eq!((img.width(), img.height()), (w, h));
            }
        }
    }
    assert!(textured_updates > 0, "no chunk was textured");
    let (faces, textured) = state.chunks.values().fold((0, 0), |(f, t), e| {
        (f + e.mesh.faces(), t + e.mesh.texture.as_deref().map_or(0, |t| t.textured_faces()))
    });
    assert!(textured * 10 >= faces * 9, "{textured} of {faces} faces textured at the end");
    // The map's chunks are the last non-empty version of each.
    let live: usize = last.values().filter(|(_, v)| *v > 0).count();
    assert_eq!(state.chunks.len(), live);
    for (id, e) in &state.chunks {
        assert_eq!(last[id].0, e.version);
    }

    // Against the true surface, after aligning the keyframe trajectory.
    let a = align_poses(&truth.poses, 50.0).cast::<f32>();
    let mesh = state.merged_mesh();
    let samples: Vec<Point3<f32>> = sample_surface(&mesh, 0.25).iter().map(|p| a * p).collect();
    let e = surface_errors(&samples, &thin(&truth.surface, 0.25));
    assert!(e.fscore_2mm > 0.9 && e.chamfer_mm < 1.0, "{e:?}");
}

#[test]
fn eviction_keeps_the_map_bounded_over_a_long_run() {
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    cfg.sim.profile = config::MotionProfile::FastPan;
    cfg.map.capacity = 3;
    cfg.mesh.max_blocks = 256;
    let (state, seen, _) = run(&cfg, 900, false);
    let r = &state.report;
    assert!(r.fused > 6, "a long pan makes many keyframes: {r:?}");
    assert!(state.keyframes.len() <= 3, "{r:?}");
    assert_eq!(r.evicted_redundant + r.evicted_oldest, r.fused - state.keyframes.len() as u64, "{r:?}");
    assert!(state.volume.blocks_in_use() <= 256, "{r:?}");
    assert!(r.blocks_evicted > 0, "{r:?}");
    // Each live chunk holds at least one block, so chunks are bounded by the block budget,
    // and evicted regions were announced as removed (an empty update).
    assert!(state.chunks.len() <= 256);
    assert!(seen.updates.iter().any(|u| u.2 == 0), "no chunk removal was announced");
}

#[test]
fn the_real_phantom_sequence_is_meshed_with_the_learned_depth() {
    let Some(dir) = tests::phantom_dir() else {
        eprintln!("shared data not found; skipping");
        return;
    };
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut cfg = Config::load(root.join("config/replay-phantom.toml")).expect("config");
    cfg.replay.dir = Some(dir.clone());
    cfg.replay.looping = false;
    cfg.pipeline.lockstep = true;
    cfg.depth.model = root.join("models/depth/depth-real-half16-160x120.onnx");
    let source = ReplaySource::open(&dir, 25.0, false).expect("opens");
    let std = endo_graph::standard_pipeline(&cfg, Box::new(source)).expect("standard pipeline");
    let mapper = std.mapping.expect("the map runs");
    let report = std.builder.start().expect("starts").join();
    assert_eq!(report.completed, 50);
    let state = mapper.join().expect("the mapper stops cleanly");
    let r = &state.report;
    eprintln!("phantom map: {r:?}");
    assert!(r.fused >= 1, "{r:?}");
    let mesh = state.merged_mesh();
    assert!(!mesh.positions.is_empty(), "{r:?}");
    assert!(mesh.positions.iter().flatten().chain(mesh.normals.iter().flatten()).all(|v| v.is_finite()));
    let bytes = glb(&state.chunk_list()).expect("encodes");
    assert!(gltf::Gltf::from_slice(&bytes).is_ok());
}
