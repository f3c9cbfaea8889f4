//! `endo-edge sim-export`: a simulated sequence on disk for outside tools.

use anyhow::{Result, bail};
use clap::Args;
use config::{Config, MotionProfile};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// Arguments of `sim-export`.
#[derive(Args)]
pub struct SimExportArgs {
    /// Camera motion profile: slow-survey, fast-pan, push-in or tremor.
    #[arg(long, default_value = "slow-survey")]
    profile: MotionProfile,
    /// Length of the sequence in simulated seconds.
    #[arg(long)]
    seconds: f64,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Configuration whose `[source]` size and rate and `[sim]` settings are used.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Seed (overrides the config).
    #[arg(long)]
    seed: Option<u64>,
    /// Super-resolved views to write, comma-separated: 2, 4 or "none".
    #[arg(long, default_value = "2,4")]
    hr: String,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// The scales of `--hr`: a comma-separated list of 2 and 4, or `none`.
fn hr_scales(arg: &str) -> Result<Vec<u32>> {
    match arg.trim() {
        "none" | "" => Ok(Vec::new()),
        list => list
            .split(',')
            .map(|s| match s.trim() {
                "2" => Ok(2),
                "4" => Ok(4),
                other => bail!("--hr: `{other}` is not a scale; allowed: 2, 4 or none"),
            })
            .collect(),
    }
}

/// Renders the sequence and says where it went.
pub fn sim_export(args: SimExportArgs) -> Result<ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    cfg.sim.profile = args.profile;
    if let Some(seed) = args.seed {
        cfg.sim.seed = seed;
    }
    endo_eval::check_sim_seconds(args.seconds)?;
    let hr_scales = hr_scales(&args.hr)?;
    let frames = (args.seconds * cfg.source.fps).round().max(1.0) as u64;
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    let sim = hil_sim::Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    let t0 = Instant::now();
    let summary =
        hil_sim::export_sequence(&sim, &hil_sim::ExportOptions { out: args.out.clone(), frames, hr_scales, threads })?;
    println!(
        "wrote {} frames of {} ({}x{}, HR {:?}) to {} in {:.1} s",
        summary.frames,
        args.profile.name(),
        summary.intrinsics.width,
        summary.intrinsics.height,
        summary.hr_scales,
        summary.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
