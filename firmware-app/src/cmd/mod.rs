//! One module per command of `endo-edge`; the evaluation commands live in `endo-eval`.

use anyhow::Result;
use config::Config;
use std::path::Path;
use std::process::ExitCode;

pub mod run;
pub mod sim_export;
pub mod subscribe;

/// The longest `--seconds` a command takes: a week.
pub const MAX_SECONDS: f64 = 7.0 * 24.0 * 3600.0;

/// `endo-edge check-config FILE`: `ok`, or exit 1 with one line per problem.
pub fn check_config(file: &Path) -> Result<ExitCode> {
    match Config::load(file) {
        Ok(_) => {
            println!("{}: ok", file.display());
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("{e}");
            Ok(ExitCode::from(1))
        }
    }
}

/// `endo-edge devices`: the V4L2 capture devices with their formats, sizes and rates.
#[cfg(feature = "v4l2")]
pub fn devices() -> Result<ExitCode> {
    let list = endo_capture::v4l2::list_devices();
    if list.is_empty() {
        println!("no video capture devices found (no /dev/video* node)");
    }
    for d in list {
        println!("{}  {}", d.path.display(), d.name);
        for f in d.formats {
            println!("    {f}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `endo-edge devices` in a build without V4L2.
#[cfg(not(feature = "v4l2"))]
pub fn devices() -> Result<ExitCode> {
    anyhow::bail!("this endo-edge was built without the `v4l2` feature")
}

/// Installs the SIGINT/SIGTERM handler that sets `stop`.
pub fn stop_on_signal() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    use anyhow::Context;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = std::sync::Arc::clone(&stop);
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::Relaxed))
        .context("cannot install the SIGINT/SIGTERM handler")?;
    Ok(stop)
}
