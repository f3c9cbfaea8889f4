//! `endo-edge mesh-export` and `endo-edge mesh-eval`: the map of a simulated run, written to
//! a file or measured against the simulator's ground truth.

use crate::DepthArg;
use crate::surface::{SurfaceErrors, align_poses, sample_count, sample_surface, surface_errors, thin, truth_surface};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use config::{Config, EnhancerKind, MapPoses, MotionProfile};
use endo_graph::prelude::*;
use endo_map::{MapState, encode};
use nalgebra::{Isometry3, Point3};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Poses that place the keyframes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PosesArg {
    /// The tracker's (the appliance as it runs).
    Tracker,
    /// The simulator's true poses (fusion alone).
    Gt,
}

/// The enhancer whose output textures the keyframes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EnhancerArg {
    /// Unprocessed (preprocessed) frames.
    None,
    /// Bicubic ×`enhancer.scale`.
    Bicubic,
    /// OmDF-SR ×`enhancer.scale`.
    OmdfSr,
}

/// What both commands share: which simulated run to map.
#[derive(Args, Clone)]
pub struct RunSpec {
    /// Camera motion profile: slow-survey, fast-pan, push-in or tremor.
    #[arg(long, default_value = "slow-survey")]
    profile: MotionProfile,
    /// Length of the sequence in simulated seconds.
    #[arg(long)]
    seconds: f64,
    /// Configuration whose `[sim]`, `[camera]`, `[depth]`, `[odometry]`, `[map]` and `[mesh]`
    /// are used.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Seed (overrides the config).
    #[arg(long)]
    seed: Option<u64>,
    /// Depth fused into the map.
    #[arg(long, value_enum, default_value = "gt")]
    depth: DepthArg,
    /// Poses that place the keyframes.
    #[arg(long, value_enum, default_value = "tracker")]
    poses: PosesArg,
    /// Enhancer for the keyframe textures (overrides `[enhancer]`).
    #[arg(long, value_enum)]
    enhancer: Option<EnhancerArg>,
}

/// Arguments of `mesh-export`.
#[derive(Args)]
pub struct MeshExportArgs {
    #[command(flatten)]
    run: RunSpec,
    /// Output file: `.glb` (binary glTF, one node per chunk) or `.ply`.
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `mesh-eval`.
#[derive(Args)]
pub struct MeshEvalArgs {
    #[command(flatten)]
    run: RunSpec,
    /// Print one JSON object with the results as the last line.
    #[arg(long)]
    json: bool,
    /// Also write the mesh (`.glb` or `.ply`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the frame number of every keyframe fused, one per line (to fuse the same frames
    /// with another tool).
    #[arg(long)]
    keyframes_out: Option<PathBuf>,
    /// Evaluate this PLY mesh (world = the simulator's, millimetres, e.g. from Open3D on a
    /// `sim-export` of the same run) instead of the map's.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Also draw the textured map (its GLB) from this many held-out poses, frames midway
    /// between keyframes, at `enhancer.scale` × the frame size, and compare with the
    /// simulator's noise-free view of each: PSNR-Y, SSIM-Y and detail (`endo_eval::views`).
    #[arg(long, default_value_t = 0, conflicts_with = "mesh", value_parser = clap::value_parser!(u32).range(0..=1000))]
    views: u32,
    /// With `--views`: the held-out poses are this many frames after a keyframe (nearly its
    /// light and highlights, so the figures are mostly of the texture) instead of midway
    /// between two (a new viewpoint; light, highlights and breathing have moved on).
    #[arg(long, default_value_t = 0, requires = "views", value_parser = clap::value_parser!(u64).range(0..=1000))]
    views_after: u64,
    /// With `--views`: write each drawing and its truth as PNGs into this folder.
    #[arg(long, requires = "views")]
    views_out: Option<PathBuf>,
}

/// Spacing of the points sampled on the evaluated mesh, mm (finer than the 1 mm F-score).
const SAMPLE_SPACING_MM: f32 = 0.25;
/// Most points sampled on the evaluated mesh (12 bytes each, plus the search tree).
const MAX_SURFACE_SAMPLES: f64 = 2e7;

/// What a keyframe contributes to the reference: its true pose, estimated pose and the
/// ground-truth surface it saw.
struct KeyframeTruth {
    seq: u64,
    estimate: Isometry3<f64>,
    truth: Isometry3<f64>,
}

struct MapRun {
    state: MapState,
    cfg: Config,
    frames: u64,
    wall_s: f64,
    reference: Vec<Point3<f32>>,
    keyframes: Vec<KeyframeTruth>,
    first_truth: Option<Isometry3<f64>>,
    texture: (u32, u32),
    median_depth_mm: f64,
    fx: f64,
}

fn configure(spec: &RunSpec) -> Result<Config> {
    let mut cfg = crate::sim_run_config(&spec.config, spec.seconds, spec.profile, spec.seed, spec.depth)?;
    cfg.map.enabled = true;
    cfg.map.poses = match spec.poses {
        PosesArg::Tracker => MapPoses::Tracker,
        PosesArg::Gt => MapPoses::Truth,
    };
    match spec.enhancer {
        Some(EnhancerArg::None) => cfg.enhancer.kind = EnhancerKind::None,
        Some(EnhancerArg::Bicubic) => cfg.enhancer.kind = EnhancerKind::Bicubic,
        Some(EnhancerArg::OmdfSr) => cfg.enhancer.kind = EnhancerKind::OmdfSr,
        None => {}
    }
    cfg.pipeline.pool_frames = cfg.pipeline.pool_frames.max(20);
    Ok(cfg)
}

/// Runs the simulation in lockstep with the map, collecting the ground truth of each keyframe.
fn map_run(spec: &RunSpec, collect_truth: bool) -> Result<MapRun> {
    let cfg = configure(spec)?;
    let frames = (spec.seconds * cfg.source.fps).round().max(1.0) as u64;
    let source = crate::sim_source(&cfg);
    let std = endo_graph::standard_pipeline(&cfg, source)?;
    let mapper = std.mapping.context("the map did not start")?;
    #[derive(Default)]
    struct Collected {
        reference: Vec<Point3<f32>>,
        keyframes: Vec<KeyframeTruth>,
        first_truth: Option<Isometry3<f64>>,
        texture: (u32, u32),
        depths: Vec<f32>,
        fx: f64,
    }
    let collected: Arc<Mutex<Collected>> = Arc::default();
    let sink_data = Arc::clone(&collected);
    let (min_mm, max_mm) = (cfg.mesh.min_depth_mm as f32, cfg.mesh.max_depth_mm as f32);
    let scale = if cfg.enhancer.kind == EnhancerKind::None { 1.0 } else { f64::from(cfg.enhancer.scale) };
    let background_sr = cfg.sr_in_background();
    let t0 = Instant::now();
    let report = std
        .builder
        .max_frames(Some(frames))
        .sink(Box::new(move |f: &Frame| {
            let Ok(mut c) = sink_data.lock() else { return };
            if c.first_truth.is_none() && f.truth.valid {
                c.first_truth = Some(f.truth.world_from_camera);
            }
            if !(f.pose.keyframe && f.pose.has_pose() && f.truth.valid) {
                return;
            }
            let tex = if f.enhanced.is_empty() { &f.pre } else { &f.enhanced };
            // OmDF-SR on keyframes runs beside the mapper: the frame carries the plain texture.
            let k = if background_sr { scale as u32 } else { 1 };
            c.texture = (tex.width() * k, tex.height() * k);
            c.fx = f.truth.intrinsics.fx * scale;
            c.keyframes.push(KeyframeTruth {
                seq: f.stamp.seq,
                estimate: f.pose.world_from_camera,
                truth: f.truth.world_from_camera,
            });
            if !collect_truth {
                return;
            }
            // The true surface this keyframe saw, every second pixel.
            truth_surface(f, min_mm, max_mm, 2, &mut c.reference);
            let k = &f.truth.intrinsics;
            let d = &f.truth.depth_mm;
            let centre = (k.height as usize / 2) * k.width as usize + k.width as usize / 2;
            if let Some(&z) = d.get(centre).filter(|z| **z >= min_mm && **z <= max_mm) {
                c.depths.push(z);
            }
        }))
        .start()?
        .join();
    let wall_s = t0.elapsed().as_secs_f64();
    if let Some(e) = &report.source_error {
        bail!("the simulator stopped: {e}");
    }
    let state = mapper.join().context("the mapper thread stopped unexpectedly")?;
    let mut c = std::mem::take(&mut *collected.lock().map_err(|_| anyhow::anyhow!("poisoned"))?);
    c.depths.sort_by(f32::total_cmp);
    let median_depth_mm = c.depths.get(c.depths.len() / 2).map_or(0.0, |&d| f64::from(d));
    let reference = thin(&c.reference, 0.25);
    Ok(MapRun {
        state,
        cfg,
        frames,
        wall_s,
        reference,
        keyframes: c.keyframes,
        first_truth: c.first_truth,
        texture: c.texture,
        median_depth_mm,
        fx: c.fx,
    })
}

/// `endo-edge mesh-export`.
pub fn mesh_export(args: MeshExportArgs) -> Result<std::process::ExitCode> {
    let run = map_run(&args.run, false)?;
    let chunks = run.state.chunk_list();
    encode::write_file(&args.out, &chunks)?;
    let r = &run.state.report;
    println!(
        "wrote {} chunks, {} vertices, {} faces from {} keyframes ({} frames of {}) to {}",
        r.chunks,
        r.vertices,
        r.faces,
        r.fused,
        run.frames,
        args.run.profile.name(),
        args.out.display()
    );
    Ok(std::process::ExitCode::SUCCESS)
}

/// `T_sim_world ← T_map_world`: for true poses, the first frame's pose; for the tracker's, the
/// rigid fit of the keyframe poses onto the true ones (positions and orientations).
fn alignment(run: &MapRun, poses: PosesArg) -> Isometry3<f64> {
    let first = run.first_truth.unwrap_or_else(Isometry3::identity);
    if poses == PosesArg::Gt {
        return first;
    }
    let pairs: Vec<_> = run.keyframes.iter().map(|k| (k.estimate, k.truth)).collect();
    if pairs.is_empty() { first } else { align_poses(&pairs, 50.0) }
}

/// `endo-edge mesh-eval`.
pub fn mesh_eval(args: MeshEvalArgs) -> Result<std::process::ExitCode> {
    let run = map_run(&args.run, true)?;
    if let Some(out) = &args.out {
        encode::write_file(out, &run.state.chunk_list())?;
    }
    if let Some(path) = &args.keyframes_out {
        let list: String = run.keyframes.iter().map(|k| format!("{}\n", k.seq)).collect();
        std::fs::write(path, list).with_context(|| format!("cannot write {}", path.display()))?;
    }
    let (mesh, align, source) = match &args.mesh {
        Some(path) => (encode::read_ply(path)?, Isometry3::identity(), path.display().to_string()),
        None => (run.state.merged_mesh(), alignment(&run, args.run.poses), "the map".to_string()),
    };
    // A few triangles spanning kilometres would ask for more points than memory holds.
    let needed = sample_count(&mesh, SAMPLE_SPACING_MM);
    if needed > MAX_SURFACE_SAMPLES {
        bail!(
            "{source}: sampling its surface every {SAMPLE_SPACING_MM} mm takes {needed:.3e} points, more than the \
             {MAX_SURFACE_SAMPLES:.0e} a mesh-eval holds; is it in millimetres?"
        );
    }
    let align32 = align.cast::<f32>();
    let samples: Vec<Point3<f32>> = sample_surface(&mesh, SAMPLE_SPACING_MM).iter().map(|p| align32 * p).collect();
    let e: SurfaceErrors = surface_errors(&samples, &run.reference);
    let area_mm2 = mesh.area_mm2();
    let enhancer = match run.cfg.enhancer.kind {
        EnhancerKind::None => "none".to_string(),
        EnhancerKind::Bicubic => format!("bicubic x{}", run.cfg.enhancer.scale),
        EnhancerKind::OmdfSr => format!("omdf-sr x{} ({})", run.cfg.enhancer.scale, run.cfg.enhancer.model.display()),
    };
    let views = if args.views > 0 {
        let glb = encode::glb(&run.state.chunk_list())?;
        let sim =
            hil_sim::Simulator::new(&run.cfg.sim, run.cfg.source.width, run.cfg.source.height, run.cfg.source.fps);
        let seqs: Vec<u64> = crate::views::held_out(
            &run.keyframes.iter().map(|k| k.seq).collect::<Vec<_>>(),
            args.views as usize,
            args.views_after,
        );
        let threads = run.cfg.sim.render_threads as usize;
        crate::views::compare(&glb, &sim, run.cfg.enhancer.scale, &align, &seqs, threads, args.views_out.as_deref())?
    } else {
        Vec::new()
    };
    let figures = Figures {
        args: &args,
        views,
        run: &run,
        mesh: &mesh,
        e,
        area_mm2,
        density: if area_mm2 > 0.0 { mesh.positions.len() as f64 / (area_mm2 / 100.0) } else { 0.0 },
        texels_per_mm: if run.median_depth_mm > 0.0 { run.fx / run.median_depth_mm } else { 0.0 },
        enhancer,
        source,
    };
    print!("{figures}");
    if args.json {
        println!("{}", figures.json());
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// The figures of one `mesh-eval`.
struct Figures<'a> {
    args: &'a MeshEvalArgs,
    views: Vec<crate::views::ViewFigures>,
    run: &'a MapRun,
    mesh: &'a endo_map::Mesh,
    e: SurfaceErrors,
    area_mm2: f64,
    density: f64,
    texels_per_mm: f64,
    enhancer: String,
    source: String,
}

impl Figures<'_> {
    fn json(&self) -> serde_json::Value {
        let (a, run, e, r) = (&self.args.run, self.run, &self.e, &self.run.state.report);
        serde_json::json!({
            "profile": a.profile.name(),
            "seconds": a.seconds,
            "seed": run.cfg.sim.seed,
            "frames": run.frames,
            "depth": format!("{:?}", a.depth).to_lowercase(),
            "poses": format!("{:?}", a.poses).to_lowercase(),
            "enhancer": self.enhancer,
            "evaluated": self.source,
            "vertices": self.mesh.positions.len(),
            "faces": self.mesh.faces(),
            "area_cm2": self.area_mm2 / 100.0,
            "density_per_cm2": self.density,
            "chunks": r.chunks,
            "texture_width": run.texture.0,
            "texture_height": run.texture.1,
            "texels_per_mm": self.texels_per_mm,
            "accuracy_mm": e.accuracy_mm,
            "completeness_mm": e.completeness_mm,
            "chamfer_mm": e.chamfer_mm,
            "precision_1mm": e.precision_1mm,
            "recall_1mm": e.recall_1mm,
            "fscore_1mm": e.fscore_1mm,
            "precision_2mm": e.precision_2mm,
            "recall_2mm": e.recall_2mm,
            "fscore_2mm": e.fscore_2mm,
            "reference_points": e.reference_points,
            "mesh_samples": e.mesh_samples,
            "map": r,
            "views": self.views,
            "wall_s": run.wall_s,
        })
    }
}

impl std::fmt::Display for Figures<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (a, run, e, r) = (&self.args.run, self.run, &self.e, &self.run.state.report);
        writeln!(
            f,
            "mesh of {} ({} s, {} frames, seed {}), depth {:?}, poses {:?}, enhancer {}, evaluated: {}",
            a.profile.name(),
            a.seconds,
            run.frames,
            run.cfg.sim.seed,
            a.depth,
            a.poses,
            self.enhancer,
            self.source
        )?;
        writeln!(f, "  vertices       {}", self.mesh.positions.len())?;
        writeln!(f, "  faces          {}", self.mesh.faces())?;
        writeln!(f, "  area           {:.1} cm²", self.area_mm2 / 100.0)?;
        writeln!(f, "  density        {:.1} vertices per cm²", self.density)?;
        writeln!(f, "  chunks         {}", r.chunks)?;
        writeln!(
            f,
            "  texture        {}x{} per keyframe, {:.1} texels per mm at the median keyframe centre depth {:.1} mm",
            run.texture.0, run.texture.1, self.texels_per_mm, run.median_depth_mm
        )?;
        if r.atlas_ms.count > 0 {
            writeln!(
                f,
                "  atlases        {} of {} faces textured, {:.1} texels per mm² ({:.1} per mm), {:.0} KiB in all, {:.1} ms p50 / {:.1} ms p99 per chunk ({} built)",
                r.textured_faces,
                r.faces,
                r.atlas_texels_per_mm2,
                r.atlas_texels_per_mm2.sqrt(),
                r.atlas_bytes as f64 / 1024.0,
                r.atlas_ms.p50,
                r.atlas_ms.p99,
                r.atlases
            )?;
        }
        writeln!(f, "  accuracy       {:.3} mm (mesh to truth, mean)", e.accuracy_mm)?;
        writeln!(f, "  completeness   {:.3} mm (truth to mesh, mean)", e.completeness_mm)?;
        writeln!(f, "  Chamfer        {:.3} mm", e.chamfer_mm)?;
        writeln!(
            f,
            "  F-score 1 mm   {:.3} (precision {:.3}, recall {:.3})",
            e.fscore_1mm, e.precision_1mm, e.recall_1mm
        )?;
        writeln!(
            f,
            "  F-score 2 mm   {:.3} (precision {:.3}, recall {:.3})",
            e.fscore_2mm, e.precision_2mm, e.recall_2mm
        )?;
        writeln!(
            f,
            "  keyframes      {} fused, {} held of {}, {} evicted redundant, {} oldest; blocks {} of {}, {} evicted",
            r.fused,
            r.keyframes,
            r.capacity,
            r.evicted_redundant,
            r.evicted_oldest,
            r.blocks,
            r.max_blocks,
            r.blocks_evicted
        )?;
        if !self.views.is_empty() {
            let [psnr, ssim, detail, compared, textured] = crate::views::means(&self.views);
            writeln!(
                f,
                "  views          {} held-out poses at x{}: PSNR-Y {:.2} dB, SSIM-Y {:.4}, detail {:.3} of the truth's; {:.1} % of each view compared, {:.1} % of that textured (means)",
                self.views.len(),
                run.cfg.enhancer.scale,
                psnr,
                ssim,
                detail,
                100.0 * compared,
                100.0 * textured
            )?;
        }
        let l = &r.fuse_to_chunks_ms;
        writeln!(
            f,
            "  keyframe → chunks  p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} keyframes); run {:.1} s wall",
            l.p50, l.p99, l.max, l.count, run.wall_s
        )
    }
}
