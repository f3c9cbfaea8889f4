//! `endo-edge subscribe`: receive what towers publish over zenoh and write it to a directory.

use anyhow::{Result, bail};
use clap::Args;
use endo_net::subscriber;
use std::path::PathBuf;
use std::process::ExitCode;

/// Arguments of `subscribe`.
#[derive(Args)]
pub struct SubscribeArgs {
    /// zenoh endpoint of the tower (or of a router) to connect to; repeat for several.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: Vec<String>,
    /// A zenoh configuration file (JSON5) instead of `--connect`, for routers and TLS.
    #[arg(long, conflicts_with = "connect")]
    zenoh_config: Option<PathBuf>,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Follow this device only (`device.name` of the tower); `*` follows every device.
    #[arg(long, default_value = "*")]
    device: String,
    /// Stop after this many seconds (default: until Ctrl-C, or `--until-gone`).
    #[arg(long)]
    seconds: Option<f64>,
    /// Stop once every tower seen has gone (its liveliness token withdrawn).
    #[arg(long)]
    until_gone: bool,
    /// Do not write keyframe images.
    #[arg(long)]
    no_keyframes: bool,
    /// Print what was received as one JSON object, as the last line.
    #[arg(long)]
    json: bool,
}

/// Subscribes until stopped, then prints what was received.
pub fn subscribe(args: SubscribeArgs) -> Result<ExitCode> {
    let zenoh = match &args.zenoh_config {
        Some(file) => endo_net::load_zenoh_config(file)?,
        None => subscriber::connect_config(&args.connect)?,
    };
    let stop = super::stop_on_signal()?;
    if let Some(s) = args.seconds
        && !(s > 0.0 && s <= super::MAX_SECONDS)
    {
        bail!("--seconds {s}: must be more than 0 and at most {} (a week)", super::MAX_SECONDS);
    }
    if args.device != "*" && !config::is_device_name(&args.device) {
        bail!(
            "--device {:?}: a device name is 1 to 64 letters, digits, `-` and `_` (or `*` for every device)",
            args.device
        );
    }
    let opts = subscriber::SubscribeOptions {
        zenoh,
        device: args.device.clone(),
        out: args.out.clone(),
        seconds: args.seconds,
        until_gone: args.until_gone,
        keyframes: !args.no_keyframes,
        progress_s: 2.0,
    };
    let r = subscriber::run(opts, stop)?;
    print!("{r}");
    println!("  written to {}", args.out.display());
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(ExitCode::SUCCESS)
}
