//! `endo-edge run`: the pipeline on the configured source, wired to the network edge, with a
//! status line while it runs and the statistics when it ends.

use crate::report;
use anyhow::{Context, Result, bail};
use clap::Args;
use config::{Config, SourceKind};
use endo_core::runner::RunningPipeline;
use endo_core::runner::Sink;
use endo_graph::prelude::*;
use endo_igtl::{IgtlOptions, IgtlServer};
use endo_map::ChunkSink;
use endo_map::MapCounters;
use endo_net::publisher::{PublishOptions, Publisher};
use endo_viewer::foxglove::{FoxgloveOptions, FoxgloveServer};
use endo_viewer::{Viewer, ViewerOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Arguments of `run`.
#[derive(Args)]
pub struct RunArgs {
    /// Configuration file.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Stop after this many frames have been captured.
    #[arg(long)]
    frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    seconds: Option<f64>,
    /// Lockstep mode: nothing dropped, every frame processed in order (overrides the config).
    #[arg(long)]
    lockstep: bool,
    /// Write the final statistics as JSON to this file.
    #[arg(long)]
    stats_json: Option<PathBuf>,
    /// Record every captured frame to this directory (overrides `[record]`).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Write the map's mesh to this file when the run ends: `.glb` (one node per chunk) or
    /// `.ply`.
    #[arg(long)]
    mesh_out: Option<PathBuf>,
    /// Write the tracked pose of every frame to this file, TUM format (`frame tx ty tz qx qy qz
    /// qw`, metres; the frame's file name for a replay, else its sequence number; frames without
    /// a pose as `# <frame> lost` comment lines). Needs `odometry.enabled`.
    #[arg(long)]
    poses_out: Option<PathBuf>,
    /// Replay this folder of PNG/JPEG frames (or recording): sets `source.kind = "replay"` and
    /// overrides `replay.dir`.
    #[arg(long)]
    replay_dir: Option<PathBuf>,
    /// Do not publish over zenoh (overrides `publish.enabled`).
    #[arg(long)]
    no_publish: bool,
    /// Listen on this zenoh endpoint instead of the configuration's (for example
    /// `tcp/127.0.0.1:7448`; beyond loopback use TLS, `tls/0.0.0.0:7447` with the certificates
    /// in the zenoh configuration: plain `tcp/` beyond loopback is refused unless
    /// `publish.allow_plaintext = true`).
    #[arg(long)]
    zenoh_listen: Option<String>,
    /// Serve OpenIGTLink on this address (for example `127.0.0.1:18944`, the port 3D Slicer
    /// connects to; port 0 picks a free one): enables `[igtl]` and overrides `igtl.listen`.
    #[arg(long)]
    igtl_listen: Option<String>,
    /// Publish the ROS 2 topics over rmw_zenoh in this ROS domain (0 to 232, as
    /// `ROS_DOMAIN_ID`) on the zenoh session: enables `[ros2]` and overrides `ros2.domain_id`.
    #[arg(long)]
    ros2_domain: Option<u32>,
    /// Serve the live 3D viewer (enables `[viewer]`); its address is printed at start-up.
    #[arg(long)]
    viewer: bool,
    /// Serve the viewer on this address (for example `127.0.0.1:8080`; port 0 picks a free
    /// one): enables `[viewer]` and overrides `viewer.listen`.
    #[arg(long)]
    viewer_listen: Option<String>,
    /// Serve the viewer and open it in this machine's browser (`xdg-open`), when there is one.
    #[arg(long)]
    viewer_open: bool,
    /// Serve the Foxglove WebSocket protocol on this address (for example `127.0.0.1:8765`;
    /// port 0 picks a free one): enables `[foxglove]` and overrides `foxglove.listen`.
    #[arg(long)]
    foxglove_listen: Option<String>,
    /// Record the Foxglove channels to this MCAP file (enables `[foxglove]`; overrides
    /// `foxglove.mcap`).
    #[arg(long)]
    mcap: Option<PathBuf>,
}

/// The configuration file with the command line's overrides.
fn configure(args: &RunArgs) -> Result<Config> {
    let mut cfg = Config::load(&args.config)?;
    if args.lockstep {
        cfg.pipeline.lockstep = true;
    }
    if let Some(dir) = &args.record {
        cfg.record.enabled = true;
        cfg.record.dir = dir.clone();
    }
    if let Some(dir) = &args.replay_dir {
        cfg.source.kind = SourceKind::Replay;
        cfg.replay.dir = Some(dir.clone());
    }
    if args.poses_out.is_some() && !cfg.odometry.enabled {
        bail!("--poses-out needs the tracker: set odometry.enabled = true");
    }
    if args.mesh_out.is_some() && !(cfg.map.enabled && cfg.odometry.enabled) {
        bail!("--mesh-out needs the map: set map.enabled = true and odometry.enabled = true");
    }
    if args.no_publish {
        cfg.publish.enabled = false;
    }
    if let Some(listen) = &args.igtl_listen {
        cfg.igtl.enabled = true;
        cfg.igtl.listen = listen.clone();
    }
    if let Some(d) = args.ros2_domain {
        if d > 232 {
            bail!("--ros2-domain {d}: a ROS domain id is 0 to 232");
        }
        cfg.ros2.enabled = true;
        cfg.ros2.domain_id = d;
    }
    if args.viewer || args.viewer_open {
        cfg.viewer.enabled = true;
    }
    if let Some(listen) = &args.viewer_listen {
        cfg.viewer.enabled = true;
        cfg.viewer.listen = listen.clone();
    }
    if let Some(listen) = &args.foxglove_listen {
        cfg.foxglove.enabled = true;
        cfg.foxglove.listen = listen.clone();
    }
    if let Some(path) = &args.mcap {
        cfg.foxglove.enabled = true;
        cfg.foxglove.mcap = path.clone();
    }
    if cfg.ros2.enabled && !cfg.publish.enabled {
        bail!("ROS 2 ([ros2] or --ros2-domain) goes out on the zenoh session: it needs publishing (drop --no-publish)");
    }
    if let Some(s) = args.seconds
        && !(s > 0.0 && s <= super::MAX_SECONDS)
    {
        bail!("--seconds {s}: must be more than 0 and at most {} (a week)", super::MAX_SECONDS);
    }
    Ok(cfg)
}

/// The configured source: the simulator, a replay, a V4L2 device, or another process's frame
/// stream (waiting for it to connect at most `stream.connect_timeout_s`, or until `stop`).
fn make_source(cfg: &Config, stop: &std::sync::atomic::AtomicBool) -> Result<Box<dyn FrameSource>> {
    Ok(match cfg.source.kind {
        SourceKind::Sim => endo_eval::sim_source(cfg),
        SourceKind::Replay => {
            let dir = cfg.replay.dir.as_deref().context("replay.dir is required for a replay source")?;
            let recorded = cfg.replay.timing == config::ReplayTiming::Recorded;
            Box::new(
                ReplaySource::open_with_timing(dir, cfg.source.fps, cfg.replay.looping, recorded)?
                    .with_max_size(cfg.source.width, cfg.source.height)
                    .with_max_gap(Duration::from_secs_f64(cfg.replay.max_gap_s)),
            )
        }
        #[cfg(feature = "v4l2")]
        SourceKind::V4l2 => Box::new(endo_capture::v4l2::V4l2Source::open(
            &cfg.v4l2,
            cfg.source.width,
            cfg.source.height,
            cfg.source.fps,
        )?),
        #[cfg(not(feature = "v4l2"))]
        SourceKind::V4l2 => bail!(
            "source.kind = \"v4l2\" ({}): this endo-edge was built without the `v4l2` feature",
            cfg.v4l2.device.display()
        ),
        SourceKind::Stream => Box::new(endo_capture::stream::StreamSource::connect(
            &cfg.stream,
            (cfg.source.width, cfg.source.height),
            Some(stop),
        )?),
    })
}

/// The zenoh publisher when `publish.enabled`, sized for the source's largest image.
fn start_publisher(cfg: &Config, args: &RunArgs, source: &dyn FrameSource) -> Result<Option<Publisher>> {
    if !cfg.publish.enabled {
        return Ok(None);
    }
    let mut opts = PublishOptions::from_config(cfg, keyframe_bytes(cfg, source))
        .with_context(|| format!("{}: key `publish.zenoh_config`", args.config.display()))?;
    if let Some(endpoint) = &args.zenoh_listen {
        let list = serde_json::to_string(&[endpoint])?;
        endo_net::set_zenoh_key(&mut opts.zenoh, "listen/endpoints", &list, "--zenoh-listen")?;
        opts.zenoh_source = format!("{}, listen = {endpoint} (--zenoh-listen)", opts.zenoh_source);
    }
    Ok(Some(Publisher::start(opts)?))
}

/// The OpenIGTLink server when `igtl.enabled`, sized for the source's largest image.
fn start_igtl(cfg: &Config, args: &RunArgs, source: &dyn FrameSource) -> Result<Option<IgtlServer>> {
    if !cfg.igtl.enabled {
        return Ok(None);
    }
    let opts = IgtlOptions::from_config(cfg).with_context(|| args.config.display().to_string())?;
    let server =
        IgtlServer::start(opts, keyframe_bytes(cfg, source)).with_context(|| args.config.display().to_string())?;
    println!(
        "OpenIGTLink: listening on {} (3D Slicer: OpenIGTLinkIF, client, that host and port)",
        server.local_addr()
    );
    Ok(Some(server))
}

/// The largest keyframe image the source can give, RGB bytes (enhanced when an enhancer runs).
fn keyframe_bytes(cfg: &Config, source: &dyn FrameSource) -> usize {
    let (w, h) = source.max_frame_size();
    let scale = if cfg.enhancer.kind == config::EnhancerKind::None { 1 } else { cfg.enhancer.scale as usize };
    w as usize * h as usize * scale * scale * 3
}

/// The viewer when `viewer.enabled`, with its address printed (and opened with `--viewer-open`).
fn start_viewer(cfg: &Config, args: &RunArgs, source: &dyn FrameSource) -> Result<Option<Viewer>> {
    if !cfg.viewer.enabled {
        return Ok(None);
    }
    let opts = ViewerOptions::from_config(cfg, keyframe_bytes(cfg, source));
    let viewer = Viewer::start(opts).with_context(|| args.config.display().to_string())?;
    println!("viewer: open {} in a browser", viewer.url());
    if args.viewer_open {
        match std::process::Command::new("xdg-open")
            .arg(viewer.url())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
        {
            Ok(_) => tracing::info!(url = viewer.url(), "viewer: asked the desktop's browser to open it"),
            Err(e) => {
                tracing::warn!("viewer: --viewer-open: cannot run xdg-open ({e}); open the address above by hand")
            }
        }
    }
    Ok(Some(viewer))
}

/// The Foxglove WebSocket server (and MCAP recording) when `foxglove.enabled`.
fn start_foxglove(cfg: &Config, args: &RunArgs, source: &dyn FrameSource) -> Result<Option<FoxgloveServer>> {
    if !cfg.foxglove.enabled {
        return Ok(None);
    }
    let opts = FoxgloveOptions::from_config(cfg, keyframe_bytes(cfg, source));
    let server = FoxgloveServer::start(opts).with_context(|| args.config.display().to_string())?;
    println!(
        "Foxglove: ws://{} (Foxglove or Lichtblick: Open connection, Foxglove WebSocket){}",
        server.local_addr(),
        server.report().mcap.map_or(String::new(), |m| format!("; recording to {m}"))
    );
    Ok(Some(server))
}

/// A source, and the counters of its recording when one is made.
type Recorded = (Box<dyn FrameSource>, Option<Arc<RecordCounters>>);

/// `source` wrapped by the recorder when `record.enabled`, with the recording's counters.
fn with_recording(cfg: &Config, source: Box<dyn FrameSource>) -> Result<Recorded> {
    if !cfg.record.enabled {
        return Ok((source, None));
    }
    let format = match cfg.record.format {
        config::RecordFormatConfig::Png => RecordFormat::Png,
        config::RecordFormatConfig::AsDelivered => RecordFormat::AsDelivered,
    };
    let budget = cfg.record.budget_mib.saturating_mul(1 << 20);
    let mut opts = RecordOptions::new(budget, format, cfg.source.fps);
    opts.sync_interval = Duration::from_secs_f64(cfg.record.sync_interval_s);
    let recording = RecordingSource::with_options(source, &cfg.record.dir, opts)?;
    let counters = recording.counters_handle();
    tracing::info!(dir = %cfg.record.dir.display(), budget_mib = cfg.record.budget_mib, sync_interval_s = cfg.record.sync_interval_s, "recording");
    Ok((Box::new(recording), Some(counters)))
}

/// Runs the pipeline until stopped, then prints and writes what it did.
pub fn run(args: RunArgs) -> Result<ExitCode> {
    let cfg = configure(&args)?;
    // Before any thread starts: the background threads lower their own priority from this.
    endo_core::priority::set_background_nice(cfg.pipeline.background_nice);
    endo_core::priority::set_keyframe_idle(cfg.pipeline.keyframe_priority == config::KeyframePriority::Idle);
    let stop = super::stop_on_signal()?;
    let source = make_source(&cfg, &stop)?;
    let mut cfg = cfg;
    if cfg.camera.intrinsics == config::IntrinsicsSource::Fov {
        let (w, h) = source.max_frame_size();
        cfg.camera = cfg.camera.resolve(w, h);
        tracing::info!(
            hfov_deg = cfg.camera.hfov_deg,
            fx = cfg.camera.fx,
            cx = cfg.camera.cx,
            cy = cfg.camera.cy,
            "camera.intrinsics = \"fov\": a pinhole at the source's {w}x{h}"
        );
    }
    let publisher = start_publisher(&cfg, &args, source.as_ref())?;
    let igtl = start_igtl(&cfg, &args, source.as_ref())?;
    let viewer = start_viewer(&cfg, &args, source.as_ref())?;
    let foxglove = start_foxglove(&cfg, &args, source.as_ref())?;
    let poses = match &args.poses_out {
        Some(path) => Some(super::poses::PoseWriter::create(path, source.item_names())?),
        None => None,
    };
    let (source, recording) = with_recording(&cfg, source)?;
    tracing::info!(config = %args.config.display(), source = source.name(), lockstep = cfg.pipeline.lockstep, "starting");
    let standard = endo_graph::standard_pipeline(&cfg, source)?;
    let tracking = standard.tracking.clone();
    let mapping = standard.mapping;
    let map_counters = mapping.as_ref().map(|m| m.counters());
    let mut builder = standard.builder;
    // Every network edge gets the same chunks and frames, from the mapper's and the last
    // stage's threads; none of them blocks.
    let mut chunk_sinks: Vec<ChunkSink> = Vec::new();
    let mut frame_sinks: Vec<Sink> = Vec::new();
    if let Some(p) = &publisher {
        chunk_sinks.push(p.chunk_sink());
        frame_sinks.push(p.frame_sink());
    }
    if let Some(i) = &igtl {
        chunk_sinks.push(i.chunk_sink());
        frame_sinks.push(i.frame_sink());
    }
    if let Some(v) = &viewer {
        chunk_sinks.push(v.chunk_sink());
        frame_sinks.push(v.frame_sink());
    }
    if let Some(f) = &foxglove {
        chunk_sinks.push(f.chunk_sink());
        frame_sinks.push(f.frame_sink());
    }
    if let Some(p) = &poses {
        frame_sinks.push(p.sink());
    }
    if let Some(m) = &mapping
        && !chunk_sinks.is_empty()
    {
        m.set_sink(Box::new(move |u: &endo_map::ChunkUpdate<'_>| chunk_sinks.iter_mut().for_each(|s| s(u))));
    }
    if !frame_sinks.is_empty() {
        builder = builder.sink(Box::new(move |f: &endo_core::frame::Frame| frame_sinks.iter_mut().for_each(|s| s(f))));
    }
    let running = builder.max_frames(args.frames).stop_flag(Arc::clone(&stop)).start()?;
    let live = Live {
        cfg: &cfg,
        tracking: tracking.as_deref(),
        map: map_counters.as_deref(),
        publisher: publisher.as_ref(),
        igtl: igtl.as_ref(),
        viewer: viewer.as_ref(),
        foxglove: foxglove.as_ref(),
        recording: recording.as_deref(),
    };
    let mut service = crate::service::Service::from_env();
    service.ready(&format!("running {}", args.config.display()));
    live.watch(&running, args.seconds, &mut service);
    service.stopping();
    let report = running.join();
    let map_state = mapping.and_then(|m| m.join());
    // The mapper's last chunks are queued now: send them, then say goodbye. A signal leaves
    // less time, so that the whole stop stays within its 2 s.
    let grace = if super::signalled() { Duration::from_millis(700) } else { Duration::from_secs(3) };
    let publish_report = publisher.map(|p| p.finish(grace));
    let igtl_report = igtl.map(|i| i.finish(grace / 3));
    let viewer_report = viewer.map(|v| v.finish(grace / 3));
    let foxglove_report = foxglove.map(|f| f.finish(grace / 3));
    print!("{report}");
    if let Some(t) = &tracking {
        println!("tracking: {t}");
    }
    if let Some(m) = &map_state {
        println!("map: {}", m.report);
    }
    if let Some(r) = &publish_report {
        println!("publish: {r}");
    }
    if let Some(r) = &igtl_report {
        println!("{r}");
    }
    if let Some(r) = &viewer_report {
        println!("{r}");
    }
    if let Some(r) = &foxglove_report {
        println!("{r}");
    }
    if let Some(r) = &recording {
        println!("record: {r}");
    }
    let poses_error = match (poses, &args.poses_out) {
        (Some(p), Some(path)) => match p.finish() {
            Ok(r) => {
                println!("poses: {r} in {}", path.display());
                None
            }
            Err(e) => Some(e),
        },
        _ => None,
    };
    if let (Some(path), Some(m)) = (&args.mesh_out, &map_state) {
        endo_map::encode::write_file(path, &m.chunk_list())?;
        tracing::info!(file = %path.display(), chunks = m.chunks.len(), "mesh written");
    }
    if let Some(path) = &args.stats_json {
        let value = report::stats_json(
            &report,
            tracking.as_deref(),
            map_state.as_ref(),
            publish_report.as_ref(),
            igtl_report.as_ref(),
            viewer_report.as_ref(),
            foxglove_report.as_ref(),
        )?;
        let json = serde_json::to_string_pretty(&value)?;
        std::fs::write(path, json).with_context(|| format!("cannot write {}", path.display()))?;
        tracing::info!(file = %path.display(), "statistics written");
    }
    if let Some(e) = poses_error {
        // The mesh and the statistics above are written; the poses are not all on disk.
        eprintln!("error: {e:#}");
        return Ok(ExitCode::from(1));
    }
    if !report.panicked.is_empty() {
        eprintln!("error: {} panicked (the log above says where); the run is incomplete", report.panicked.join(", "));
        return Ok(ExitCode::from(1));
    }
    if let Some(e) = &report.source_error {
        eprintln!("error: the source stopped: {e}");
        return Ok(ExitCode::from(1));
    }
    if let Some(r) = recording.as_deref().filter(|r| r.lost() > 0) {
        eprintln!(
            "error: {} captured frames are missing from the recording in {} ({r})",
            r.lost(),
            cfg.record.dir.display()
        );
        return Ok(ExitCode::from(1));
    }
    Ok(ExitCode::SUCCESS)
}

/// What the status line and the status message read while the pipeline runs.
struct Live<'a> {
    cfg: &'a Config,
    tracking: Option<&'a TrackerCounters>,
    map: Option<&'a MapCounters>,
    publisher: Option<&'a Publisher>,
    igtl: Option<&'a IgtlServer>,
    viewer: Option<&'a Viewer>,
    foxglove: Option<&'a FoxgloveServer>,
    recording: Option<&'a RecordCounters>,
}

impl Live<'_> {
    /// Until the pipeline finishes (or `seconds` pass, then stops it): the status line every
    /// `stats.status_interval_s`, the status message every `publish.status_interval_s`.
    fn watch(&self, running: &RunningPipeline, seconds: Option<f64>, service: &mut crate::service::Service) {
        let started = Instant::now();
        let interval = Duration::from_secs_f64(self.cfg.stats.status_interval_s);
        let mut next_status = started + interval;
        let mut prev = StatusCursor::new();
        let publish_interval = Duration::from_secs_f64(self.cfg.publish.status_interval_s);
        let mut next_publish = started + publish_interval;
        let mut publish_prev = (Instant::now(), 0u64);
        let mut next_tick = started;
        let mut last_line = String::new();
        while !running.is_finished() {
            std::thread::sleep(Duration::from_millis(20));
            if seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
                running.stop();
            }
            if Instant::now() >= next_status {
                last_line = self.status_line(running, &mut prev);
                tracing::info!("{last_line}");
                next_status += interval;
            }
            if Instant::now() >= next_tick {
                service.tick(crate::service::progress(&running.monitor().report()), &last_line);
                next_tick += Duration::from_millis(500);
            }
            if (self.publisher.is_some() || self.igtl.is_some() || self.viewer.is_some() || self.foxglove.is_some())
                && Instant::now() >= next_publish
            {
                let now = Instant::now();
                let done = running.monitor().completed();
                let elapsed = now.duration_since(publish_prev.0).as_secs_f64().max(1e-9);
                let fps = (done - publish_prev.1.min(done)) as f64 / elapsed;
                publish_prev = (now, done);
                let report = running.monitor().report();
                let state = match (self.igtl, self.publisher, self.viewer) {
                    (Some(i), _, _) => i.tracking_state(),
                    (_, Some(p), _) => p.tracking_state(),
                    (_, _, Some(v)) => v.tracking_state(),
                    _ => "not-run",
                };
                let igtl = self.igtl.map(|i| i.report());
                let parts = report::StatusParts {
                    tracking: self.tracking,
                    publisher: self.publisher,
                    map: self.map,
                    igtl: igtl.as_ref(),
                };
                let status = report::status_json(&self.cfg.device.name, &report, fps, state, &parts);
                if let Some(p) = self.publisher {
                    p.publish_status(&status);
                }
                if let Some(i) = self.igtl {
                    i.publish_status(state, &status);
                }
                if let Some(v) = self.viewer {
                    v.publish_status(&status);
                }
                if let Some(f) = self.foxglove {
                    f.publish_status(&status);
                }
                next_publish += publish_interval;
            }
        }
    }

    fn status_line(&self, running: &RunningPipeline, prev: &mut StatusCursor) -> String {
        let mut line = running.monitor().status_line(prev);
        if let Some(t) = self.tracking {
            line.push_str(&format!(" | {t}"));
        }
        if let Some(m) = self.map {
            line.push_str(&format!(" | {m}"));
        }
        if let Some(p) = self.publisher {
            line.push_str(&format!(" | {}", p.status()));
        }
        if let Some(i) = self.igtl {
            line.push_str(&format!(" | {}", i.report()));
        }
        if let Some(v) = self.viewer {
            let r = v.report();
            line.push_str(&format!(
                " | viewer {} page(s), {} skipped",
                r.clients,
                r.versions_skipped + r.poses_skipped
            ));
        }
        if let Some(r) = self.recording {
            line.push_str(&format!(" | {r}"));
        }
        line
    }
}
