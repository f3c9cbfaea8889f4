//! `endo-edge odo-eval`: odometry on a simulated sequence in lockstep, against ground truth.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use config::{AnchorMode, Config, DepthKind, EnhancerKind, MotionProfile, SourceKind};
use nalgebra::Isometry3;
use pipeline::odometry::{PosePair, trajectory_errors};
use pipeline::prelude::*;
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// Depth used to lift keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DepthArg {
    /// The simulator's ground-truth depth.
    Gt,
    /// The depth network of `[depth]` (or `--model`).
    Model,
}

/// Arguments of `odo-eval`.
#[derive(Args)]
pub struct OdoEvalArgs {
    /// Camera motion profile: slow-survey, fast-pan, push-in or tremor.
    #[arg(long, default_value = "slow-survey")]
    profile: MotionProfile,
    /// Length of the sequence in simulated seconds.
    #[arg(long)]
    seconds: f64,
    /// Depth source.
    #[arg(long, value_enum, default_value = "gt")]
    depth: DepthArg,
    /// Anchored mode: keypoints only on the tool (the simulator's tool mask).
    #[arg(long)]
    anchored: bool,
    /// Configuration whose `[sim]`, `[camera]`, `[depth]` and `[odometry]` are used.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Seed (overrides the config).
    #[arg(long)]
    seed: Option<u64>,
    /// Depth network file (overrides `depth.model`).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Write the estimated trajectory (TUM format, millimetres) to this file.
    #[arg(long)]
    tum: Option<PathBuf>,
    /// Write one CSV row per frame (state, keyframe, features, matches, inliers, residual, pose,
    /// true pose) to this file.
    #[arg(long)]
    frames_csv: Option<PathBuf>,
    /// Print one JSON object with the results as the last line.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy)]
struct Row {
    seq: u64,
    t: f64,
    pose: PoseEstimate,
    truth: Option<Isometry3<f64>>,
}

/// Runs the evaluation and prints the figures.
pub fn odo_eval(args: OdoEvalArgs) -> Result<std::process::ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    crate::check_sim_seconds(args.seconds)?;
    cfg.source.kind = SourceKind::Sim;
    cfg.sim.profile = args.profile;
    if let Some(seed) = args.seed {
        cfg.sim.seed = seed;
    }
    cfg.pipeline.lockstep = true;
    cfg.odometry.enabled = true;
    cfg.enhancer.kind = EnhancerKind::None;
    cfg.map.enabled = false;
    cfg.depth.kind = match args.depth {
        DepthArg::Gt => DepthKind::Truth,
        DepthArg::Model => DepthKind::Model,
    };
    if let Some(m) = &args.model {
        cfg.depth.model = m.clone();
    }
    if cfg.depth.kind == DepthKind::Model {
        // The depth stage adds a ring and a stage.
        cfg.pipeline.pool_frames = cfg.pipeline.pool_frames.max(16);
    }
    if args.anchored {
        cfg.odometry.anchor = AnchorMode::ToolMask;
    }
    let frames = (args.seconds * cfg.source.fps).round().max(1.0) as u64;
    let source = crate::sim_source(&cfg);
    let rows: Arc<Mutex<Vec<Row>>> = Arc::new(Mutex::new(Vec::with_capacity(frames as usize)));
    let sink_rows = Arc::clone(&rows);
    let std = pipeline::standard_pipeline(&cfg, source)?;
    let counters = std.tracking.context("odometry did not start")?;
    let report = std
        .builder
        .max_frames(Some(frames))
        .sink(Box::new(move |f: &Frame| {
            if let Ok(mut r) = sink_rows.lock() {
                r.push(Row {
                    seq: f.seq,
                    t: f.t_source_s,
                    pose: f.pose,
                    truth: f.truth.valid.then_some(f.truth.world_from_camera),
                });
            }
        }))
        .start()?
        .join();
    let rows = rows.lock().map_err(|_| anyhow::anyhow!("the result list was poisoned"))?.clone();

    let pairs: Vec<PosePair> = rows
        .iter()
        .filter(|r| r.pose.has_pose())
        .filter_map(|r| {
            r.truth.map(|t| PosePair {
                seq: r.seq,
                segment: r.pose.segment,
                estimate: r.pose.world_from_camera,
                truth: t,
            })
        })
        .collect();
    let errors = trajectory_errors(&pairs);
    let tracked = rows.iter().filter(|r| r.pose.has_pose()).count();
    let n = rows.len().max(1);
    let track = report.stages.iter().find(|s| s.name == "track").context("no track stage in the report")?;
    let depth_stage = report.stages.iter().find(|s| s.name == "depth");
    let mean = |f: &dyn Fn(&Row) -> f64| rows.iter().map(f).sum::<f64>() / n as f64;
    let keyframes = rows.iter().filter(|r| r.pose.keyframe).count();
    let segments = rows.iter().filter(|r| r.pose.has_pose()).map(|r| r.pose.segment).max().map_or(0, |s| s + 1);
    let nan = rows.iter().any(|r| !r.pose.world_from_camera.translation.vector.iter().all(|v| v.is_finite()));
    if let Some(path) = &args.tum {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
        );
        writeln!(
            f,
            "# endo-edge odometry, {} ({} depth), T_world_camera, mm: t tx ty tz qx qy qz qw",
            args.profile.name(),
            depth_name(args.depth)
        )?;
        for r in rows.iter().filter(|r| r.pose.has_pose()) {
            let p = r.pose.world_from_camera;
            let (t, q) = (p.translation.vector, p.rotation.coords);
            writeln!(f, "{:.6} {:.4} {:.4} {:.4} {:.7} {:.7} {:.7} {:.7}", r.t, t.x, t.y, t.z, q.x, q.y, q.z, q.w)?;
        }
    }

    if let Some(path) = &args.frames_csv {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
        );
        writeln!(
            f,
            "seq,t_s,state,keyframe,keyframe_id,segment,features,features_3d,matches,inliers,residual_mm,tx,ty,tz,true_tx,true_ty,true_tz"
        )?;
        for r in &rows {
            let p = &r.pose;
            let t = p.world_from_camera.translation.vector;
            let g = r.truth.map_or([f64::NAN; 3], |g| [g.translation.x, g.translation.y, g.translation.z]);
            writeln!(
                f,
                "{},{:.6},{:?},{},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
                r.seq,
                r.t,
                p.state,
                p.keyframe,
                p.keyframe_id,
                p.segment,
                p.features,
                p.features_3d,
                p.matches,
                p.inliers,
                p.residual_mm,
                t.x,
                t.y,
                t.z,
                g[0],
                g[1],
                g[2]
            )?;
        }
    }

    let ms = |us: u64| us as f64 / 1000.0;
    println!(
        "odometry on {} ({} s, {} frames, seed {}), depth {}, {}",
        args.profile.name(),
        args.seconds,
        rows.len(),
        cfg.sim.seed,
        depth_name(args.depth),
        if args.anchored { "anchored on the tool" } else { "unanchored" }
    );
    println!("  tracked        {tracked} of {} frames ({:.1}%)", rows.len(), 100.0 * tracked as f64 / n as f64);
    println!(
        "  ATE RMSE       {:.3} mm (max {:.3} mm, {} poses of the largest segment)",
        errors.ate_rmse_mm, errors.ate_max_mm, errors.poses
    );
    println!(
        "  RPE            {:.4} mm, {:.4} deg per frame ({} pairs)",
        errors.rpe_trans_mm, errors.rpe_rot_deg, errors.rpe_pairs
    );
    println!(
        "  tracking time  p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms per frame",
        ms(track.latency_us.p50),
        ms(track.latency_us.p99),
        ms(track.latency_us.max)
    );
    if let Some(d) = depth_stage {
        println!(
            "  depth network  p50 {:.2} ms, p99 {:.2} ms per frame (its own stage, beside the tracker)",
            ms(d.latency_us.p50),
            ms(d.latency_us.p99)
        );
    }
    println!(
        "  keyframes {keyframes}, segments {segments}, recoveries {}, previous-frame fallbacks {}, mean features {:.0} (3D {:.0}), matches {:.0}, inliers {:.0}",
        counters.recoveries.load(std::sync::atomic::Ordering::Relaxed),
        counters.fallbacks.load(std::sync::atomic::Ordering::Relaxed),
        mean(&|r| f64::from(r.pose.features)),
        mean(&|r| f64::from(r.pose.features_3d)),
        mean(&|r| f64::from(r.pose.matches)),
        mean(&|r| f64::from(r.pose.inliers)),
    );
    if args.json {
        let j = serde_json::json!({
            "profile": args.profile.name(),
            "seconds": args.seconds,
            "seed": cfg.sim.seed,
            "frames": rows.len(),
            "depth": depth_name(args.depth),
            "anchored": args.anchored,
            "ate_rmse_mm": errors.ate_rmse_mm,
            "ate_max_mm": errors.ate_max_mm,
            "rpe_trans_mm": errors.rpe_trans_mm,
            "rpe_rot_deg": errors.rpe_rot_deg,
            "tracked_fraction": tracked as f64 / n as f64,
            "track_p50_ms": ms(track.latency_us.p50),
            "track_p99_ms": ms(track.latency_us.p99),
            "track_max_ms": ms(track.latency_us.max),
            "depth_p50_ms": depth_stage.map(|d| ms(d.latency_us.p50)),
            "depth_p99_ms": depth_stage.map(|d| ms(d.latency_us.p99)),
            "keyframes": keyframes,
            "segments": segments,
            "mean_inliers": mean(&|r| f64::from(r.pose.inliers)),
            "non_finite_pose": nan,
        });
        println!("{j}");
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn depth_name(d: DepthArg) -> &'static str {
    match d {
        DepthArg::Gt => "gt",
        DepthArg::Model => "model",
    }
}
