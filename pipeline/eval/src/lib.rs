//! Evaluation of endo-edge against ground truth: trajectory, surface and image-quality metrics,
//! and the odo-eval, mesh-eval and sr-eval runs.
//!
//! Metrics: [`trajectory`] (ATE after alignment, RPE), [`surface`] (accuracy, completeness,
//! Chamfer distance, F-score against a reference surface), [`image_quality`] (PSNR and SSIM on
//! the Y channel). Runs, each with the arguments of its `endo-edge` command: [`odo`]
//! (`odo-eval`), [`mesh`] (`mesh-export`, `mesh-eval`), [`sr`] (`sr-eval`), [`depth`] (`depth`:
//! a depth network on a folder of frames) and [`photo`] (`photo-eval`: depth and poses checked
//! on video by warping frames, where there is no ground truth). They run the
//! standard pipeline on the simulator in lockstep ([`sim_source`]), so a seed gives the same
//! figures every time.
//!
//! Being the runs behind commands, they report with `anyhow` like the binary does.
#![forbid(unsafe_code)]

pub mod depth;
pub mod image_quality;
pub mod mesh;
pub mod odo;
pub mod photo;
pub mod render;
pub mod sr;
pub mod surface;
pub mod trajectory;
pub mod views;

use endo_core::source::FrameSource;

/// Depth for the tracker (and the map).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DepthArg {
    /// The simulator's ground-truth depth.
    Gt,
    /// The depth network of `[depth]` (`odo-eval --model` names another file).
    Model,
    /// Depth from the light's fall-off (`depth.kind = "shading"` with the file's settings).
    Shading,
}

/// The configuration of an evaluation run: the file's, on the simulator (profile, seed) in
/// lockstep with the tracker on and the depth of `depth`.
pub fn sim_run_config(
    file: &std::path::Path,
    seconds: f64,
    profile: config::MotionProfile,
    seed: Option<u64>,
    depth: DepthArg,
) -> anyhow::Result<config::Config> {
    let mut cfg = config::Config::load(file)?;
    check_sim_seconds(seconds)?;
    cfg.source.kind = config::SourceKind::Sim;
    cfg.sim.profile = profile;
    if let Some(seed) = seed {
        cfg.sim.seed = seed;
    }
    cfg.pipeline.lockstep = true;
    cfg.odometry.enabled = true;
    cfg.depth.kind = match depth {
        DepthArg::Gt => config::DepthKind::Truth,
        DepthArg::Model => config::DepthKind::Model,
        DepthArg::Shading => config::DepthKind::Shading,
    };
    Ok(cfg)
}

/// Checks `--seconds` of a simulated sequence: more than 0, up to an hour.
pub fn check_sim_seconds(seconds: f64) -> anyhow::Result<()> {
    if !(seconds > 0.0 && seconds <= 3600.0) {
        anyhow::bail!("--seconds {seconds} is out of range; allowed: more than 0, up to 3600");
    }
    Ok(())
}

/// The simulated endoscope of `cfg` as a frame source.
pub fn sim_source(cfg: &config::Config) -> Box<dyn FrameSource> {
    let sim = hil_sim::Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    Box::new(hil_sim::SimSource::with_threads(sim, cfg.sim.render_threads as usize))
}
