//! The endo-edge appliance binary: one module per command ([`cmd`]), the reports they print
//! ([`report`]), and the wiring of the pipeline and the network edge (`cmd::run`).
#![forbid(unsafe_code)]

use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod cmd;
mod report;
mod service;

/// Default log filter: our own messages at info, zenoh's own only when they matter.
const LOG_DEFAULT: &str = "info,zenoh=warn,zenoh_transport=warn,zenoh_link_tcp=warn,zenoh_link_tls=warn,\
zenoh_link_commons=warn,zenoh_runtime=warn,zenoh_config=warn,zenoh_plugin_trait=warn";

/// endo-edge: live endoscopic video in, super-resolved keyframes, poses and meshes out.
#[derive(Parser)]
#[command(name = "endo-edge", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the pipeline on the configured source until stopped (Ctrl-C / SIGTERM), a frame
    /// limit, or the end of a recording.
    Run(cmd::run::RunArgs),
    /// Validate a configuration file; exits non-zero and names each problem.
    CheckConfig {
        /// The TOML file.
        file: PathBuf,
    },
    /// List the video capture devices with their formats, sizes and frame rates.
    Devices,
    /// Render a simulated sequence to disk (PNG frames, 16-bit depth, masks, 2×/4× views, TUM
    /// poses, intrinsics) for OpenCV, Open3D or COLMAP.
    SimExport(cmd::sim_export::SimExportArgs),
    /// Run the simulated endoscope as its own process, serving its frames and ground truth on a
    /// Unix socket to appliances with `source.kind = "stream"` (a hardware-in-the-loop feed).
    HilSim(cmd::hil_sim::HilSimArgs),
    /// Evaluate odometry on a simulated sequence against ground truth: ATE, RPE, tracking rate
    /// and tracking time per frame.
    OdoEval(endo_eval::odo::OdoEvalArgs),
    /// Map a simulated run (lockstep) and write its mesh: `.glb` (one node per chunk) or `.ply`.
    MeshExport(endo_eval::mesh::MeshExportArgs),
    /// Map a simulated run and measure the mesh against ground truth: vertices, faces,
    /// density, texture resolution, accuracy, completeness, Chamfer distance, F-scores.
    MeshEval(endo_eval::mesh::MeshEvalArgs),
    /// Receive the meshes, poses, status and keyframe images that towers publish over zenoh and
    /// write them to a directory: chunk GLBs, the merged mesh (GLB and PLY), a TUM trajectory,
    /// the newest status; prints the latency from capture to receipt.
    Subscribe(cmd::subscribe::SubscribeArgs),
    /// Measure a super-resolution network against bicubic and Lanczos: PSNR and SSIM on the Y
    /// channel, per image and mean, on a folder of images or on simulated frames.
    SrEval(endo_eval::sr::SrEvalArgs),
    /// Run the depth network on a folder of frames: one 16-bit PNG per frame, same stem, depth
    /// in units of 0.01 mm, 0 where there is none, at the frame's resolution.
    Depth(endo_eval::depth::DepthArgs),
    /// Check depth maps and poses on video without ground truth: frames a few apart warped into
    /// each other through them, against no warp and a constant depth (mean RGB error).
    PhotoEval(endo_eval::photo::PhotoEvalArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(LOG_DEFAULT)),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(args) => cmd::run::run(args),
        Command::CheckConfig { file } => cmd::check_config(&file),
        Command::SimExport(args) => cmd::sim_export::sim_export(args),
        Command::HilSim(args) => cmd::hil_sim::hil_sim(args),
        Command::Devices => cmd::devices(),
        Command::OdoEval(args) => endo_eval::odo::odo_eval(args),
        Command::MeshExport(args) => endo_eval::mesh::mesh_export(args),
        Command::MeshEval(args) => endo_eval::mesh::mesh_eval(args),
        Command::Subscribe(args) => cmd::subscribe::subscribe(args),
        Command::SrEval(args) => endo_eval::sr::sr_eval(args),
        Command::Depth(args) => endo_eval::depth::depth(args),
        Command::PhotoEval(args) => endo_eval::photo::photo_eval(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", describe(&e));
            std::process::ExitCode::from(2)
        }
    }
}

/// The error and its causes, as `{:#}` joins them, but without a cause whose text the message
/// already holds: many errors name their cause in their own message and also keep it as
/// `source()` for callers that inspect it, and the OS's reason should be said once.
fn describe(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.contains(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}
