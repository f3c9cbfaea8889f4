//! `endo-edge odo-eval`: odometry on a simulated sequence in lockstep, against ground truth.

use crate::DepthArg;
use crate::trajectory::{PosePair, TrajectoryErrors, trajectory_errors};
use anyhow::{Context, Result};
use clap::Args;
use config::{AnchorMode, Config, DepthScale, EnhancerKind, MotionProfile, PoseRefine};
use endo_core::stats::{PipelineReport, StageReport};
use endo_graph::prelude::*;
use nalgebra::Isometry3;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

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
    /// The pose's final fit (overrides `odometry.refine`).
    #[arg(long, value_parser = ["auto", "kabsch", "reprojection"])]
    refine: Option<String>,
    /// The scale of estimated depth over time (overrides `odometry.depth_scale`).
    #[arg(long, value_parser = ["per-frame", "segment"])]
    depth_scale: Option<String>,
    /// Diameter of the tool's shaft in mm, for the metric scale of estimated depth (overrides
    /// `odometry.anchor_diameter_mm`; the simulator's stapler is 10 mm, its grasper 5.2 mm).
    #[arg(long)]
    anchor_diameter: Option<f64>,
    /// The estimator's unit in mm (overrides `depth.scale_mm`): a miscalibrated estimator, to
    /// see what the shaft's measurement recovers.
    #[arg(long)]
    scale_mm: Option<f64>,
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

/// The configuration of the run: the file's, with the simulator, lockstep, the tracker on and
/// the enhancer and map off, and the arguments' overrides.
fn configure(args: &OdoEvalArgs) -> Result<Config> {
    let mut cfg = crate::sim_run_config(&args.config, args.seconds, args.profile, args.seed, args.depth)?;
    cfg.enhancer.kind = EnhancerKind::None;
    cfg.map.enabled = false;
    if let Some(m) = &args.model {
        cfg.depth.model = m.clone();
    }
    if cfg.depth.kind.has_stage() {
        // The depth stage adds a ring and a stage.
        cfg.pipeline.pool_frames = cfg.pipeline.pool_frames.max(16);
    }
    if args.anchored {
        cfg.odometry.anchor = AnchorMode::ToolMask;
    }
    match args.refine.as_deref() {
        Some("kabsch") => cfg.odometry.refine = PoseRefine::Kabsch,
        Some("reprojection") => cfg.odometry.refine = PoseRefine::Reprojection,
        Some("auto") => cfg.odometry.refine = PoseRefine::Auto,
        _ => {}
    }
    match args.depth_scale.as_deref() {
        Some("segment") => cfg.odometry.depth_scale = DepthScale::Segment,
        Some("per-frame") => cfg.odometry.depth_scale = DepthScale::PerFrame,
        _ => {}
    }
    if let Some(d) = args.anchor_diameter {
        anyhow::ensure!(d == 0.0 || (1.0..=30.0).contains(&d), "--anchor-diameter {d}: 0 (off) or 1 to 30 mm");
        cfg.odometry.anchor_diameter_mm = d;
    }
    if let Some(s) = args.scale_mm {
        anyhow::ensure!(s.is_finite() && s > 0.0, "--scale-mm {s}: a positive number of millimetres");
        cfg.depth.scale_mm = s;
    }
    Ok(cfg)
}

/// Runs `frames` frames of the simulator through the tracker; one row per frame, in order.
fn track_sequence(cfg: &Config, frames: u64) -> Result<(Vec<Row>, PipelineReport, Arc<TrackerCounters>)> {
    let source = crate::sim_source(cfg);
    let rows: Arc<Mutex<Vec<Row>>> = Arc::new(Mutex::new(Vec::with_capacity(frames as usize)));
    let sink_rows = Arc::clone(&rows);
    let std = endo_graph::standard_pipeline(cfg, source)?;
    let counters = std.tracking.context("odometry did not start")?;
    let report = std
        .builder
        .max_frames(Some(frames))
        .sink(Box::new(move |f: &Frame| {
            if let Ok(mut r) = sink_rows.lock() {
                r.push(Row {
                    seq: f.stamp.seq,
                    t: f.stamp.t_source_s,
                    pose: f.pose,
                    truth: f.truth.valid.then_some(f.truth.world_from_camera),
                });
            }
        }))
        .start()?
        .join();
    let rows = rows.lock().map_err(|_| anyhow::anyhow!("the result list was poisoned"))?.clone();
    Ok((rows, report, counters))
}

/// Writes the tracked poses as a TUM trajectory (`t tx ty tz qx qy qz qw`, millimetres).
fn write_tum(path: &Path, rows: &[Row], args: &OdoEvalArgs) -> Result<()> {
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
    Ok(())
}

/// Writes one CSV row per frame: state, keyframe, counts, residual, pose and true pose.
fn write_frames_csv(path: &Path, rows: &[Row]) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    writeln!(
        f,
        "seq,t_s,state,keyframe,keyframe_id,segment,features,features_3d,matches,inliers,residual_mm,tx,ty,tz,true_tx,true_ty,true_tz"
    )?;
    for r in rows {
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
    Ok(())
}

/// The figures of one evaluation.
struct Summary<'a> {
    args: &'a OdoEvalArgs,
    seed: u64,
    rows: &'a [Row],
    errors: TrajectoryErrors,
    tracked: usize,
    track: &'a StageReport,
    depth: Option<&'a StageReport>,
    keyframes: usize,
    segments: u32,
    recoveries: u64,
    fallbacks: u64,
    /// Segments whose scale was measured on the shaft, and those that started without.
    anchor: (u64, u64),
}

impl Summary<'_> {
    fn mean(&self, f: &dyn Fn(&Row) -> f64) -> f64 {
        self.rows.iter().map(f).sum::<f64>() / self.rows.len().max(1) as f64
    }

    fn json(&self) -> serde_json::Value {
        let n = self.rows.len().max(1);
        let nan = self.rows.iter().any(|r| !r.pose.world_from_camera.translation.vector.iter().all(|v| v.is_finite()));
        let (e, t) = (&self.errors, &self.track.latency_us);
        serde_json::json!({
            "profile": self.args.profile.name(),
            "seconds": self.args.seconds,
            "seed": self.seed,
            "frames": self.rows.len(),
            "depth": depth_name(self.args.depth),
            "anchored": self.args.anchored,
            "ate_rmse_mm": e.ate_rmse_mm,
            "ate_max_mm": e.ate_max_mm,
            "rpe_trans_mm": e.rpe_trans_mm,
            "rpe_rot_deg": e.rpe_rot_deg,
            "tracked_fraction": self.tracked as f64 / n as f64,
            "track_p50_ms": ms(t.p50),
            "track_p99_ms": ms(t.p99),
            "track_max_ms": ms(t.max),
            "depth_p50_ms": self.depth.map(|d| ms(d.latency_us.p50)),
            "depth_p99_ms": self.depth.map(|d| ms(d.latency_us.p99)),
            "keyframes": self.keyframes,
            "segments": self.segments,
            "scale_ratio": e.scale_ratio,
            "anchor_scaled_segments": self.anchor.0,
            "anchor_missed_segments": self.anchor.1,
            "mean_inliers": self.mean(&|r| f64::from(r.pose.inliers)),
            "non_finite_pose": nan,
        })
    }
}

impl std::fmt::Display for Summary<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (a, e, t) = (self.args, &self.errors, &self.track.latency_us);
        let n = self.rows.len().max(1);
        let anchored = if a.anchored { "anchored on the tool" } else { "unanchored" };
        writeln!(
            f,
            "odometry on {} ({} s, {} frames, seed {}), depth {}, {anchored}",
            a.profile.name(),
            a.seconds,
            self.rows.len(),
            self.seed,
            depth_name(a.depth)
        )?;
        let pct = 100.0 * self.tracked as f64 / n as f64;
        writeln!(f, "  tracked        {} of {} frames ({pct:.1}%)", self.tracked, self.rows.len())?;
        writeln!(
            f,
            "  ATE RMSE       {:.3} mm (max {:.3} mm, {} poses of the largest segment)",
            e.ate_rmse_mm, e.ate_max_mm, e.poses
        )?;
        writeln!(
            f,
            "  RPE            {:.4} mm, {:.4} deg per frame ({} pairs)",
            e.rpe_trans_mm, e.rpe_rot_deg, e.rpe_pairs
        )?;
        if let Some(r) = e.scale_ratio {
            writeln!(f, "  scale          {r:.3} × the true path's spread")?;
        }
        if self.anchor.0 + self.anchor.1 > 0 {
            writeln!(
                f,
                "  metric scale   from the shaft in {} of {} segments",
                self.anchor.0,
                self.anchor.0 + self.anchor.1
            )?;
        }
        writeln!(
            f,
            "  tracking time  p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms per frame",
            ms(t.p50),
            ms(t.p99),
            ms(t.max)
        )?;
        if let Some(d) = self.depth {
            writeln!(
                f,
                "  depth stage    p50 {:.2} ms, p99 {:.2} ms per frame (its own stage, beside the tracker)",
                ms(d.latency_us.p50),
                ms(d.latency_us.p99)
            )?;
        }
        writeln!(
            f,
            "  keyframes {}, segments {}, recoveries {}, previous-frame fallbacks {}, mean features {:.0} (3D {:.0}), matches {:.0}, inliers {:.0}",
            self.keyframes,
            self.segments,
            self.recoveries,
            self.fallbacks,
            self.mean(&|r| f64::from(r.pose.features)),
            self.mean(&|r| f64::from(r.pose.features_3d)),
            self.mean(&|r| f64::from(r.pose.matches)),
            self.mean(&|r| f64::from(r.pose.inliers)),
        )
    }
}

fn ms(us: u64) -> f64 {
    us as f64 / 1000.0
}

/// Runs the evaluation and prints the figures.
pub fn odo_eval(args: OdoEvalArgs) -> Result<std::process::ExitCode> {
    let cfg = configure(&args)?;
    let frames = (args.seconds * cfg.source.fps).round().max(1.0) as u64;
    let (rows, report, counters) = track_sequence(&cfg, frames)?;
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
    if let Some(path) = &args.tum {
        write_tum(path, &rows, &args)?;
    }
    if let Some(path) = &args.frames_csv {
        write_frames_csv(path, &rows)?;
    }
    let summary = Summary {
        args: &args,
        seed: cfg.sim.seed,
        rows: &rows,
        errors: trajectory_errors(&pairs),
        tracked: rows.iter().filter(|r| r.pose.has_pose()).count(),
        track: report.stages.iter().find(|s| s.name == "track").context("no track stage in the report")?,
        depth: report.stages.iter().find(|s| s.name == "depth"),
        keyframes: rows.iter().filter(|r| r.pose.keyframe).count(),
        segments: rows.iter().filter(|r| r.pose.has_pose()).map(|r| r.pose.segment).max().map_or(0, |s| s + 1),
        recoveries: counters.recoveries.load(std::sync::atomic::Ordering::Relaxed),
        fallbacks: counters.fallbacks.load(std::sync::atomic::Ordering::Relaxed),
        anchor: (
            counters.anchor_scaled.load(std::sync::atomic::Ordering::Relaxed),
            counters.anchor_missed.load(std::sync::atomic::Ordering::Relaxed),
        ),
    };
    print!("{summary}");
    if args.json {
        println!("{}", summary.json());
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn depth_name(d: DepthArg) -> &'static str {
    match d {
        DepthArg::Gt => "gt",
        DepthArg::Model => "model",
        DepthArg::Shading => "shading",
    }
}
