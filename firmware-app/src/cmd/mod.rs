//! One module per command of `endo-edge`; the evaluation commands live in `endo-eval`.

use anyhow::Result;
use config::Config;
use std::path::Path;
use std::process::ExitCode;

pub mod hil_sim;
pub mod poses;
pub mod run;
pub mod sim_export;
pub mod subscribe;

/// The longest `--seconds` a command takes: a week.
pub const MAX_SECONDS: f64 = 7.0 * 24.0 * 3600.0;

/// `endo-edge check-config FILE`: `ok`, or exit 1 with one line per problem.
pub fn check_config(file: &Path) -> Result<ExitCode> {
    match Config::load(file) {
        Ok(cfg) => {
            let limit = config::memory::limit_mib(&cfg, config::memory::machine_memory())
                .map_or_else(|| "no limit".to_string(), |l| format!("limit {l} MiB"));
            println!("{}: ok; needs an estimated {} ({limit})", file.display(), config::memory::estimate(&cfg));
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

/// Set by the first SIGINT/SIGTERM.
static SIGNALLED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The longest a stop takes after SIGINT/SIGTERM before the process exits regardless.
pub const STOP_DEADLINE: std::time::Duration = std::time::Duration::from_millis(1900);

/// True once SIGINT or SIGTERM has arrived.
pub fn signalled() -> bool {
    SIGNALLED.load(std::sync::atomic::Ordering::Relaxed)
}

/// Installs the SIGINT/SIGTERM handler: the first signal sets `stop` (the pipeline drains, the
/// recording closes, the publisher says goodbye) and the process exits at the latest
/// [`STOP_DEADLINE`] later; a second signal exits at once.
pub fn stop_on_signal() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    use anyhow::Context;
    use std::sync::atomic::Ordering;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = std::sync::Arc::clone(&stop);
    ctrlc::set_handler(move || {
        if SIGNALLED.swap(true, Ordering::Relaxed) {
            eprintln!("error: second signal; exiting now");
            std::process::exit(130);
        }
        tracing::info!("signal received; stopping");
        flag.store(true, Ordering::Relaxed);
        let spawned = std::thread::Builder::new().name("stop-deadline".into()).spawn(|| {
            std::thread::sleep(STOP_DEADLINE);
            eprintln!("error: not stopped {STOP_DEADLINE:?} after the signal; exiting now");
            std::process::exit(130);
        });
        if spawned.is_err() {
            std::process::exit(130);
        }
    })
    .context("cannot install the SIGINT/SIGTERM handler")?;
    Ok(stop)
}
