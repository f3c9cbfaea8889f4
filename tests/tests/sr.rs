//! OmDF-SR end to end: the shipped networks, run by tract in tiles, against bicubic on freshly
//! rendered simulator frames; tiling seams; the enhancer stage in the pipeline; start-up errors.

use config::{Config, EnhancerKind};
use endo_eval::image_quality::psnr_y;
use image::imageops::FilterType;
use models::{SrFrames, SrNet};
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

const LITE: &str = "models/omdf_sr/omdf-sr-lite-x2-248x328.onnx";
const LITE_INT8: &str = "models/omdf_sr/omdf-sr-lite-x2-248x328.int8.onnx";
const PAPER_INT8: &str = "models/omdf_sr/omdf-sr-paper-x2-128.int8.onnx";
const LITE_X4: &str = "models/omdf_sr/omdf-sr-lite-x4-248x328.onnx";
const LITE_X4_INT8: &str = "models/omdf_sr/omdf-sr-lite-x4-248x328.int8.onnx";

/// The smallest PSNR-Y gain over bicubic the shipped int8 paper network must keep on a fresh
/// simulator frame: the target (its measured gain, about 7 dB on held-out frames, is in
/// models/MANIFEST.toml).
const MARGIN_DB: f64 = 1.5;

/// A clean HR simulator frame (the 2x noise-free view) of `seed`, and its bicubic-downscaled LR.
fn sim_pair(seed: u64, seq: u64, lr_w: u32, lr_h: u32) -> (Vec<u8>, Vec<u8>) {
    sim_pair_at(seed, seq, lr_w, lr_h, 2)
}

/// The same at `scale` (the simulator's noise-free view at `scale` × the LR size).
fn sim_pair_at(seed: u64, seq: u64, lr_w: u32, lr_h: u32, scale: u32) -> (Vec<u8>, Vec<u8>) {
    let mut cfg = Config::default();
    cfg.sim.seed = seed;
    let sim = hil_sim::Simulator::new(&cfg.sim, lr_w, lr_h, 30.0);
    let hr = sim.render_frame_threads(seq, scale, 2).rgb;
    let img = image::RgbImage::from_raw(lr_w * scale, lr_h * scale, hr.clone()).expect("HR buffer");
    let lr = image::imageops::resize(&img, lr_w, lr_h, FilterType::CatmullRom).into_raw();
    (hr, lr)
}

fn bicubic_up(lr: &[u8], w: u32, h: u32) -> Vec<u8> {
    bicubic_up_at(lr, w, h, 2)
}

fn bicubic_up_at(lr: &[u8], w: u32, h: u32, scale: u32) -> Vec<u8> {
    let img = image::RgbImage::from_raw(w, h, lr.to_vec()).expect("LR buffer");
    image::imageops::resize(&img, w * scale, h * scale, FilterType::CatmullRom).into_raw()
}

/// Each shipped x4 network: listed in the manifest, upscales x4 in tiles, and beats bicubic x4
/// on a freshly rendered frame by more than half its gain on held-out frames (the manifest's
/// figure: +2.2 dB for the lite network, fp32 and int8).
#[test]
fn the_shipped_x4_networks_beat_bicubic_x4_on_a_freshly_rendered_frame() {
    for (file, margin_db) in [(LITE_X4, 1.0), (LITE_X4_INT8, 1.0)] {
        let net = SrNet::load(&repo().join(file)).expect("the shipped x4 network loads");
        assert!(matches!(net.verified(), models::manifest::Verified::Listed(_)), "{file} is in the manifest");
        assert_eq!(net.scale(), 4, "{file}");
        let mut sr = SrFrames::new(net, 8);
        // Seed 9, as above.
        let (w, h) = (320, 240);
        let (hr, lr) = sim_pair_at(9, 45, w, h, 4);
        let mut out = vec![0u8; hr.len()];
        sr.run(&lr, w, h, &mut out).expect("runs");
        let (hw, hh) = (4 * w as usize, 4 * h as usize);
        let model = psnr_y(&out, &hr, hw, hh, 4);
        let bicubic = psnr_y(&bicubic_up_at(&lr, w, h, 4), &hr, hw, hh, 4);
        assert!(model >= bicubic + margin_db, "{file}: model {model:.2} dB, bicubic {bicubic:.2} dB");
    }
}

#[test]
fn the_shipped_int8_network_beats_bicubic_on_a_freshly_rendered_frame() {
    let net = SrNet::load(&repo().join(PAPER_INT8)).expect("the shipped int8 network loads");
    assert!(matches!(net.verified(), models::manifest::Verified::Listed(_)), "it is in the manifest");
    assert_eq!(net.scale(), 2);
    let mut sr = SrFrames::new(net, 8);
    // Seed 9: neither the training seed (101) nor the validation one (7).
    let (w, h) = (320, 240);
    let (hr, lr) = sim_pair(9, 45, w, h);
    let mut out = vec![0u8; hr.len()];
    sr.run(&lr, w, h, &mut out).expect("runs");
    let model = psnr_y(&out, &hr, 2 * w as usize, 2 * h as usize, 2);
    let bicubic = psnr_y(&bicubic_up(&lr, w, h), &hr, 2 * w as usize, 2 * h as usize, 2);
    assert!(model >= bicubic + MARGIN_DB, "model {model:.2} dB, bicubic {bicubic:.2} dB");
    // The state the next frame reads is finite and moved away from zero.
    let st = sr.net().carried_state();
    assert!(st.iter().all(|v| v.is_finite()) && st.iter().any(|v| *v != 0.0));
}

#[test]
fn one_tile_covering_the_frame_equals_the_untiled_run() {
    let mut net = SrNet::load(&repo().join(LITE_INT8)).expect("loads");
    let (th, tw) = net.tile();
    let (hr, lr) = sim_pair(9, 10, tw, th);
    assert_eq!(hr.len(), lr.len() * 4);
    // Untiled: the network on the whole frame as one input.
    let plane = (tw * th) as usize;
    let mut input = vec![0f32; 3 * plane];
    for (i, px) in lr.chunks_exact(3).enumerate() {
        for c in 0..3 {
            input[c * plane + i] = f32::from(px[c]) / 255.0;
        }
    }
    let mut direct = vec![0f32; 3 * plane * 4];
    net.run_tile(&input, &mut direct).expect("runs");
    net.reset();
    let mut sr = SrFrames::new(net, 8);
    let mut tiled = vec![0u8; lr.len() * 4];
    sr.run(&lr, tw, th, &mut tiled).expect("runs");
    let oplane = plane * 4;
    let worst = tiled
        .chunks_exact(3)
        .enumerate()
        .flat_map(|(i, px)| (0..3).map(move |c| (px[c], i, c)))
        .map(|(v, i, c)| (f32::from(v) - (direct[c * oplane + i].clamp(0.0, 1.0) * 255.0)).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 1.0, "tiled and untiled differ by {worst} grey levels");
}

#[test]
fn error_near_tile_borders_is_not_higher_than_inside() {
    let net = SrNet::load(&repo().join(LITE_INT8)).expect("loads");
    let mut sr = SrFrames::new(net, 8);
    let (w, h) = (640u32, 480u32);
    let (hr, lr) = sim_pair(9, 90, w, h);
    let mut out = vec![0u8; hr.len()];
    sr.run(&lr, w, h, &mut out).expect("runs");
    let (xs, ys) = sr.tile_origins().expect("tiled");
    let (tw, th) = (sr.net().tile().1, sr.net().tile().0);
    assert!(xs.len() > 1 && ys.len() > 1, "the frame needs several tiles: {xs:?} {ys:?}");
    // Seams: where a tile's edge lies inside the frame, in HR pixels.
    let mut seams_x: Vec<u32> =
        xs.iter().skip(1).map(|x| x * 2).chain(xs.iter().map(|x| (x + tw) * 2).filter(|&e| e < 2 * w)).collect();
    let mut seams_y: Vec<u32> =
        ys.iter().skip(1).map(|y| y * 2).chain(ys.iter().map(|y| (y + th) * 2).filter(|&e| e < 2 * h)).collect();
    seams_x.sort_unstable();
    seams_y.sort_unstable();
    let near = |v: u32, seams: &[u32]| seams.iter().any(|&s| v.abs_diff(s) <= 8);
    let luma = |p: &[u8]| 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]);
    let (mut band, mut nb, mut inside, mut ni) = (0.0, 0usize, 0.0, 0usize);
    for y in 4..2 * h - 4 {
        for x in 4..2 * w - 4 {
            let i = ((y * 2 * w + x) * 3) as usize;
            if luma(&hr[i..i + 3]) < 20.0 {
                continue; // outside the optics' circle
            }
            let e = (luma(&out[i..i + 3]) - luma(&hr[i..i + 3])).abs();
            if near(x, &seams_x) || near(y, &seams_y) {
                band += e;
                nb += 1;
            } else {
                inside += e;
                ni += 1;
            }
        }
    }
    let (band, inside) = (band / nb.max(1) as f64, inside / ni.max(1) as f64);
    assert!(nb > 1000 && ni > 1000);
    assert!(band <= inside * 1.15 + 0.05, "mean |error| near seams {band:.3} vs inside {inside:.3}");
}

#[test]
fn tiles_on_two_threads_give_the_one_thread_image_and_state() {
    let net = SrNet::load(&repo().join(LITE)).expect("loads");
    let mut two = SrFrames::with_threads(net.try_clone().expect("clone"), 8, 2).expect("threads");
    let mut one = SrFrames::new(net, 8);
    assert_eq!((one.threads(), two.threads()), (1, 2));
    let (w, h) = (640u32, 480u32);
    let mut a = vec![0u8; (w * h * 12) as usize];
    let mut b = a.clone();
    // Two consecutive frames, so the second one reads the state the first left.
    for seq in [30, 31] {
        let (_, lr) = sim_pair(9, seq, w, h);
        one.run(&lr, w, h, &mut a).expect("one thread");
        two.run(&lr, w, h, &mut b).expect("two threads");
        assert!(two.tile_origins().is_some_and(|(xs, ys)| xs.len() * ys.len() > 1));
        let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        // The image of the first frame is exactly the same; the second reads a state summed
        // in another order (float rounding), which may move a value by one grey level.
        let worst = a.iter().zip(&b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0);
        assert!(
            (seq == 30 && differ == 0) || (seq == 31 && worst <= 1 && differ < a.len() / 1000),
            "frame {seq}: {differ} values differ, by up to {worst}"
        );
        let (sa, sb) = (one.net().carried_state(), two.net().carried_state());
        let gap = sa.iter().zip(sb).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(gap < 1e-5, "states differ by {gap}");
    }
}

#[test]
fn the_pipeline_super_resolves_keyframe_textures_beside_the_mapper() {
    keyframe_textures_super_resolved_beside_the_mapper(LITE_INT8, 2);
}

#[test]
fn the_pipeline_super_resolves_keyframe_textures_x4_with_the_x4_network() {
    keyframe_textures_super_resolved_beside_the_mapper(LITE_X4_INT8, 4);
}

fn keyframe_textures_super_resolved_beside_the_mapper(model: &str, scale: u32) {
    let mut cfg = tests::small_sim_config(160, 128);
    cfg.pipeline.lockstep = true;
    cfg.enhancer.kind = EnhancerKind::OmdfSr;
    cfg.enhancer.model = repo().join(model);
    cfg.enhancer.scale = scale;
    assert!(cfg.sr_in_background());
    let std = endo_graph::standard_pipeline(&cfg, tests::sim_source(&cfg)).expect("starts with the network");
    let mapper = std.mapping.expect("map");
    // Per keyframe: preprocessed width and height; the frame itself is not enhanced.
    type Seen = std::sync::Arc<std::sync::Mutex<Vec<(u64, u32, u32, bool)>>>;
    let keyframes: Seen = std::sync::Arc::default();
    let seen = std::sync::Arc::clone(&keyframes);
    let report = std
        .builder
        .max_frames(Some(40))
        .sink(Box::new(move |f: &endo_core::frame::Frame| {
            if f.pose.keyframe {
                seen.lock().expect("lock").push((f.stamp.seq, f.pre.width(), f.pre.height(), f.enhanced.is_empty()));
            }
        }))
        .start()
        .expect("runs")
        .join();
    let state = mapper.join().expect("mapper");
    assert_eq!(report.completed, 40);
    let names: Vec<&str> = report.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(!names.iter().any(|n| n.starts_with("enhance")), "no enhancer on the frame path: {names:?}");
    let seen = keyframes.lock().expect("lock").clone();
    assert!(!seen.is_empty() && seen.iter().all(|k| k.3), "{seen:?}");
    let r = state.report.refiner.clone().expect("the refiner's report");
    assert!(state.report.fused >= 1 && r.applied == state.report.fused && r.queued == r.applied, "{r:?}");
    // Every held keyframe's texture is the network's: its preprocessed image, `scale` × as large.
    for (_, k) in state.keyframes.held() {
        let &(_, pw, ph, _) = seen.iter().find(|s| s.0 == k.stamp.seq).expect("a keyframe the sink saw");
        assert!(k.enhanced && (k.texture.width(), k.texture.height()) == (scale * pw, scale * ph), "{}", k.id);
        assert_eq!(k.mapping.scale, scale as f32);
    }
}

#[test]
fn every_nth_frame_is_super_resolved_on_the_frame_path() {
    let mut cfg = tests::small_sim_config(160, 128);
    cfg.pipeline.lockstep = true;
    cfg.enhancer.kind = EnhancerKind::OmdfSr;
    cfg.enhancer.select = config::EnhanceSelect::EveryNth;
    cfg.enhancer.every_nth = 10;
    cfg.enhancer.model = repo().join(LITE_INT8);
    assert!(!cfg.sr_in_background());
    let std = endo_graph::standard_pipeline(&cfg, tests::sim_source(&cfg)).expect("starts with the network");
    let mapper = std.mapping.expect("map");
    type Seen = std::sync::Arc<std::sync::Mutex<Vec<(u64, u32, u32, u32, u32)>>>;
    let enhanced: Seen = std::sync::Arc::default();
    let seen = std::sync::Arc::clone(&enhanced);
    let report = std
        .builder
        .max_frames(Some(40))
        .sink(Box::new(move |f: &endo_core::frame::Frame| {
            if !f.enhanced.is_empty() {
                let e = &f.enhanced;
                seen.lock().expect("lock").push((f.stamp.seq, f.pre.width(), f.pre.height(), e.width(), e.height()));
            }
        }))
        .start()
        .expect("runs")
        .join();
    let _ = mapper.join().expect("mapper");
    let names: Vec<&str> = report.stages.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"enhance-omdf-sr"), "{names:?}");
    let sizes = enhanced.lock().expect("lock").clone();
    assert_eq!(sizes.iter().map(|s| s.0).collect::<Vec<_>>(), [0, 10, 20, 30], "{sizes:?}");
    // The preprocessed image (cropped to the optics' circle), twice as large.
    assert!(sizes.iter().all(|&(_, pw, ph, ew, eh)| pw > 0 && (ew, eh) == (2 * pw, 2 * ph)), "{sizes:?}");
}

#[test]
fn missing_corrupt_wrong_shape_and_wrong_scale_sr_models_fail_at_start_up_naming_the_file() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut cfg = tests::small_sim_config(160, 128);
    cfg.enhancer.kind = EnhancerKind::OmdfSr;
    let start = |cfg: &Config| endo_graph::standard_pipeline(cfg, tests::sim_source(cfg)).err().map(|e| e.to_string());

    cfg.enhancer.model = dir.path().join("absent.onnx");
    let err = start(&cfg).expect("missing file refused");
    assert!(err.contains("enhancer.model") && err.contains("absent.onnx") && err.contains("cannot read"), "{err}");

    let corrupt = dir.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"\x08\x07this is not a protobuf model").expect("write");
    cfg.enhancer.model = corrupt;
    let err = start(&cfg).expect("corrupt file refused");
    assert!(err.contains("corrupt.onnx") && err.contains("not a usable ONNX model"), "{err}");

    cfg.enhancer.model = repo().join("models/testdata/wrong-shape.onnx");
    let err = start(&cfg).expect("wrong shape refused");
    assert!(err.contains("wrong-shape.onnx") && err.contains("state_in"), "{err}");

    // The shipped network, truncated: its manifest checksum no longer matches.
    let bytes = std::fs::read(repo().join(LITE_INT8)).expect("the shipped network");
    let copy_dir = dir.path().join("omdf_sr");
    std::fs::create_dir_all(&copy_dir).expect("dir");
    let copy = copy_dir.join("omdf-sr-lite-x2-248x328.int8.onnx");
    std::fs::write(&copy, &bytes[..bytes.len() / 2]).expect("write");
    let manifest = std::fs::read_to_string(repo().join("models/MANIFEST.toml")).expect("manifest");
    std::fs::write(dir.path().join("MANIFEST.toml"), manifest).expect("write");
    cfg.enhancer.model = copy;
    let err = start(&cfg).expect("truncated file refused");
    assert!(err.contains("omdf-sr-lite-x2-248x328.int8.onnx") && err.contains("SHA-256"), "{err}");

    cfg.enhancer.model = repo().join(LITE_INT8);
    cfg.enhancer.scale = 4;
    let err = start(&cfg).expect("scale mismatch refused");
    assert!(err.contains("upscales x2") && err.contains("enhancer.scale = 4"), "{err}");
}

#[test]
fn enhancer_precision_picks_the_file_of_the_pair_and_auto_keeps_one_that_runs() {
    let pair = |p: &str| models::precision_files(Path::new(p));
    assert_eq!(pair("m/a.onnx"), (PathBuf::from("m/a.onnx"), PathBuf::from("m/a.int8.onnx")));
    assert_eq!(pair("m/a.int8.onnx"), (PathBuf::from("m/a.onnx"), PathBuf::from("m/a.int8.onnx")));
    assert_eq!(pair("m/a.bin"), (PathBuf::from("m/a.bin"), PathBuf::from("m/a.bin")));

    // The name of the file the refiner ran, after a short lockstep run.
    let ran = |precision: config::SrPrecision, model: &Path| -> Result<String, String> {
        let mut cfg = tests::small_sim_config(160, 128);
        cfg.pipeline.lockstep = true;
        cfg.enhancer.kind = EnhancerKind::OmdfSr;
        cfg.enhancer.model = model.to_path_buf();
        cfg.enhancer.precision = precision;
        let std = endo_graph::standard_pipeline(&cfg, tests::sim_source(&cfg)).map_err(|e| e.to_string())?;
        let mapper = std.mapping.expect("map");
        std.builder.max_frames(Some(6)).start().expect("runs").join();
        let state = mapper.join().expect("mapper");
        Ok(state.report.refiner.expect("refiner").name)
    };
    let (fp32, int8) = (repo().join(LITE), repo().join(LITE_INT8));
    let name = ran(config::SrPrecision::Fp32, &int8).expect("fp32 runs");
    assert!(name.ends_with("omdf-sr-lite-x2-248x328.onnx)"), "{name}");
    let name = ran(config::SrPrecision::Int8, &fp32).expect("int8 runs");
    assert!(name.ends_with("omdf-sr-lite-x2-248x328.int8.onnx)"), "{name}");
    let name = ran(config::SrPrecision::Auto, &fp32).expect("auto runs");
    assert!(name.ends_with("248x328.onnx)") || name.ends_with("248x328.int8.onnx)"), "{name}");

    // The file a precision asks for must exist; auto falls back to the named file alone.
    let dir = tempfile::tempdir().expect("temp dir");
    let only = dir.path().join("only.onnx");
    std::fs::copy(&fp32, &only).expect("copy");
    let err = ran(config::SrPrecision::Int8, &only).expect_err("no int8 file");
    assert!(err.contains("only.int8.onnx") && err.contains("cannot read"), "{err}");
    let name = ran_unlisted(&only);
    assert!(name.ends_with("only.onnx)"), "{name}");
}

/// As above for an unlisted copy (allowed), with `precision = "auto"`.
fn ran_unlisted(model: &Path) -> String {
    let mut cfg = tests::small_sim_config(160, 128);
    cfg.pipeline.lockstep = true;
    cfg.enhancer.kind = EnhancerKind::OmdfSr;
    cfg.enhancer.model = model.to_path_buf();
    cfg.models.allow_unlisted = true;
    let std = endo_graph::standard_pipeline(&cfg, tests::sim_source(&cfg)).expect("starts");
    let mapper = std.mapping.expect("map");
    std.builder.max_frames(Some(6)).start().expect("runs").join();
    mapper.join().expect("mapper").report.refiner.expect("refiner").name
}
