//! `endo-edge hil-sim`: the simulated endoscope as its own process, feeding appliances over a
//! Unix socket (the frame stream, docs/frame-stream.md), the way a hardware-in-the-loop rig
//! feeds a tower. An appliance reads it with `source.kind = "stream"`.

use anyhow::{Context, Result, bail};
use clap::Args;
use config::{Config, MotionProfile};
use endo_core::frame::Frame;
use endo_core::frame_stream::{StreamHeader, encode_frame, monotonic_ns};
use endo_core::source::{Filled, FrameSource};
use std::io::{ErrorKind, Write};
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Arguments of `hil-sim`.
#[derive(Args)]
pub struct HilSimArgs {
    /// The Unix socket to serve on (created, readable by this user only; removed at exit).
    #[arg(long)]
    socket: PathBuf,
    /// Configuration whose `[source]` size and rate and `[sim]` settings are used.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Camera motion profile (overrides the config): slow-survey, fast-pan, push-in or tremor.
    #[arg(long)]
    profile: Option<MotionProfile>,
    /// Every frame, as fast as the reader takes them (for a reader in lockstep), instead of in
    /// real time at `source.fps`.
    #[arg(long)]
    lockstep: bool,
    /// Stop after sending this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Stop after this many seconds of serving.
    #[arg(long)]
    seconds: Option<f64>,
}

/// What one run served.
#[derive(Default)]
struct Served {
    frames: u64,
    clients: u64,
    late: u64,
}

/// Serves readers one after another until a limit or a signal.
pub fn hil_sim(args: HilSimArgs) -> Result<ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    if let Some(p) = args.profile {
        cfg.sim.profile = p;
    }
    if let Some(s) = args.seconds
        && !(s > 0.0 && s <= super::MAX_SECONDS)
    {
        bail!("--seconds {s}: must be more than 0 and at most {} (a week)", super::MAX_SECONDS);
    }
    let stop = super::stop_on_signal()?;
    let listener = bind(&args.socket)?;
    let _remove = RemoveOnDrop(args.socket.clone());
    let (w, h, fps) = (cfg.source.width, cfg.source.height, cfg.source.fps);
    let mut source = endo_eval::sim_source(&cfg);
    let header = StreamHeader {
        source: source.name().to_string(),
        width: w,
        height: h,
        fps,
        ground_truth: true,
        distortion: hil_sim::lens_distortion(&cfg.sim),
    };
    println!(
        "hil-sim: serving {w}×{h} {} on {} ({})",
        if args.lockstep { "in lockstep".to_string() } else { format!("at {fps} fps") },
        args.socket.display(),
        source.name()
    );
    let mut frame = Frame::with_capacity(w, h, 1, true);
    let mut buf = Vec::with_capacity(endo_core::frame_stream::FRAME_HEADER_LEN + header.payload_len());
    let started = Instant::now();
    let deadline = args.seconds.map(|s| started + Duration::from_secs_f64(s));
    let over = |served: &Served| {
        stop.load(Ordering::Relaxed)
            || args.frames.is_some_and(|n| served.frames >= n)
            || deadline.is_some_and(|d| Instant::now() >= d)
    };
    let period = Duration::from_secs_f64(1.0 / fps);
    // The camera's clock: frame `seq` is due at `epoch + seq · period`, from the first reader on.
    let mut clock: Option<(Instant, u64)> = None;
    let mut seq = 0u64;
    let mut served = Served::default();
    'clients: while !over(&served) {
        let Some(mut conn) = accept(&listener, &stop, deadline)? else { break };
        served.clients += 1;
        tracing::info!(client = served.clients, "hil-sim: a reader connected");
        if let Err(e) = header.write_to(&mut conn) {
            tracing::warn!("hil-sim: the reader left before the stream header: {e}");
            continue;
        }
        let (epoch, epoch_ns) = *clock.get_or_insert_with(|| (Instant::now(), monotonic_ns()));
        while !over(&served) {
            let mut t_ns = monotonic_ns();
            if !args.lockstep {
                let due = epoch + period.mul_f64(seq as f64);
                if !sleep_until(due, &stop) {
                    break 'clients;
                }
                let behind = Instant::now().saturating_duration_since(due);
                if behind > period {
                    // Frame times already gone are lost, as a camera loses them.
                    let missed = (behind.as_secs_f64() / period.as_secs_f64()).floor() as u64;
                    served.late += missed;
                    seq += missed;
                    continue;
                }
                t_ns = epoch_ns + (period.as_nanos() as u64).saturating_mul(seq);
            }
            frame.stamp.seq = seq;
            match source.fill(seq, &mut frame).map_err(|e| anyhow::anyhow!("{e}"))? {
                Filled::Frame => {}
                Filled::End => break 'clients,
            }
            encode_frame(&header, seq, t_ns, &frame, &mut buf)?;
            match conn.write_all(&buf) {
                Ok(()) => served.frames += 1,
                Err(e) => {
                    let gone = matches!(e.kind(), ErrorKind::BrokenPipe | ErrorKind::ConnectionReset);
                    let slow = matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut);
                    tracing::warn!(
                        "hil-sim: {} ({e}); waiting for the next reader",
                        if gone {
                            "the reader left"
                        } else if slow {
                            "the reader stopped reading"
                        } else {
                            "cannot write"
                        }
                    );
                    continue 'clients;
                }
            }
            seq += 1;
        }
    }
    println!(
        "hil-sim: sent {} frames to {} reader(s) in {:.1} s; {} frame times missed",
        served.frames,
        served.clients,
        started.elapsed().as_secs_f64(),
        served.late
    );
    Ok(ExitCode::SUCCESS)
}

/// Binds the socket: a stale socket from an earlier run is replaced; a live one (another
/// producer) or any other file is refused.
fn bind(path: &Path) -> Result<UnixListener> {
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        if !meta.file_type().is_socket() {
            bail!("--socket {}: exists and is not a socket", path.display());
        }
        if UnixStream::connect(path).is_ok() {
            bail!("--socket {}: another producer is serving on it", path.display());
        }
        std::fs::remove_file(path)
            .with_context(|| format!("--socket {}: cannot remove the stale socket", path.display()))?;
    }
    let listener = UnixListener::bind(path).with_context(|| format!("--socket {}: cannot listen", path.display()))?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
        .with_context(|| format!("--socket {}: cannot restrict it to this user", path.display()))?;
    listener.set_nonblocking(true).with_context(|| format!("--socket {}", path.display()))?;
    Ok(listener)
}

/// The next reader, or `None` when stopped or past the deadline.
fn accept(listener: &UnixListener, stop: &AtomicBool, deadline: Option<Instant>) -> Result<Option<UnixStream>> {
    loop {
        if stop.load(Ordering::Relaxed) || deadline.is_some_and(|d| Instant::now() >= d) {
            return Ok(None);
        }
        match listener.accept() {
            Ok((conn, _)) => {
                conn.set_nonblocking(false)?;
                // A reader that takes nothing for this long is let go; the camera runs on.
                conn.set_write_timeout(Some(Duration::from_secs(2)))?;
                return Ok(Some(conn));
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e).context("cannot accept a reader"),
        }
    }
}

/// Sleeps until `t`; false when stopped meanwhile.
fn sleep_until(t: Instant, stop: &AtomicBool) -> bool {
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = Instant::now();
        if now >= t {
            return true;
        }
        std::thread::sleep((t - now).min(Duration::from_millis(50)));
    }
}

struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}
