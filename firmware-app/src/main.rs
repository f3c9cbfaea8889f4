//! The endo-edge appliance binary: command line, thread wiring, signals and statistics output.
#![forbid(unsafe_code)]

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use config::{Config, MotionProfile, SourceKind};
use endo_edge::net::publisher::{PublishOptions, Publisher};
use pipeline::prelude::*;
use pipeline::stats::PipelineReport;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Default log filter: our own messages at info, zenoh's own only when they matter.
const LOG_DEFAULT: &str = "info,zenoh=warn,zenoh_transport=warn,zenoh_link_tcp=warn,zenoh_link_tls=warn,\
zenoh_link_commons=warn,zenoh_runtime=warn,zenoh_config=warn,zenoh_plugin_trait=warn";

mod mesh_eval;
mod odo_eval;
mod sr_eval;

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
    Run(RunArgs),
    /// Validate a configuration file; exits non-zero and names each problem.
    CheckConfig {
        /// The TOML file.
        file: PathBuf,
    },
    /// List the video capture devices with their formats, sizes and frame rates.
    Devices,
    /// Render a simulated sequence to disk (PNG frames, 16-bit depth, masks, 2×/4× views, TUM
    /// poses, intrinsics) for OpenCV, Open3D or COLMAP.
    SimExport(SimExportArgs),
    /// Evaluate odometry on a simulated sequence against ground truth: ATE, RPE, tracking rate
    /// and tracking time per frame.
    OdoEval(odo_eval::OdoEvalArgs),
    /// Map a simulated run (lockstep) and write its mesh: `.glb` (one node per chunk) or `.ply`.
    MeshExport(mesh_eval::MeshExportArgs),
    /// Map a simulated run and measure the mesh against ground truth: vertices, faces,
    /// density, texture resolution, accuracy, completeness, Chamfer distance, F-scores.
    MeshEval(mesh_eval::MeshEvalArgs),
    /// Receive the meshes, poses, status and keyframe images that towers publish over zenoh and
    /// write them to a directory: chunk GLBs, the merged mesh (GLB and PLY), a TUM trajectory,
    /// the newest status; prints the latency from capture to receipt.
    Subscribe(SubscribeArgs),
    /// Measure a super-resolution network against bicubic and Lanczos: PSNR and SSIM on the Y
    /// channel, per image and mean, on a folder of images or on simulated frames.
    SrEval(sr_eval::SrEvalArgs),
}

#[derive(Args)]
struct SubscribeArgs {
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

#[derive(Args)]
struct RunArgs {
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
    /// Do not publish over zenoh (overrides `publish.enabled`).
    #[arg(long)]
    no_publish: bool,
    /// Listen on this zenoh endpoint instead of the configuration's (for example
    /// `tcp/127.0.0.1:7448`, or `tcp/0.0.0.0:7447` for every interface).
    #[arg(long)]
    zenoh_listen: Option<String>,
}

#[derive(Args)]
struct SimExportArgs {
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
        Command::Run(args) => run(args),
        Command::CheckConfig { file } => check_config(&file),
        Command::SimExport(args) => sim_export(args),
        Command::Devices => devices(),
        Command::OdoEval(args) => odo_eval::odo_eval(args),
        Command::MeshExport(args) => mesh_eval::mesh_export(args),
        Command::MeshEval(args) => mesh_eval::mesh_eval(args),
        Command::Subscribe(args) => subscribe(args),
        Command::SrEval(args) => sr_eval::sr_eval(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn check_config(file: &Path) -> Result<std::process::ExitCode> {
    match Config::load(file) {
        Ok(_) => {
            println!("{}: ok", file.display());
            Ok(std::process::ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("{e}");
            Ok(std::process::ExitCode::from(1))
        }
    }
}

/// Checks `--seconds` of a simulated sequence: more than 0, up to an hour.
fn check_sim_seconds(seconds: f64) -> Result<()> {
    if !(seconds > 0.0 && seconds <= 3600.0) {
        bail!("--seconds {seconds} is out of range; allowed: more than 0, up to 3600");
    }
    Ok(())
}

/// The simulated endoscope of `cfg` as a frame source.
fn sim_source(cfg: &Config) -> Box<dyn FrameSource> {
    let sim = hil_sim::Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    Box::new(hil_sim::SimSource::with_threads(sim, cfg.sim.render_threads as usize))
}

fn make_source(cfg: &Config) -> Result<Box<dyn FrameSource>> {
    Ok(match cfg.source.kind {
        SourceKind::Sim => sim_source(cfg),
        SourceKind::Replay => {
            let dir = cfg.replay.dir.as_deref().context("replay.dir is required for a replay source")?;
            let recorded = cfg.replay.timing == config::ReplayTiming::Recorded;
            Box::new(ReplaySource::open_with_timing(dir, cfg.source.fps, cfg.replay.looping, recorded)?)
        }
        #[cfg(feature = "v4l2")]
        SourceKind::V4l2 => {
            Box::new(pipeline::v4l2::V4l2Source::open(&cfg.v4l2, cfg.source.width, cfg.source.height, cfg.source.fps)?)
        }
        #[cfg(not(feature = "v4l2"))]
        SourceKind::V4l2 => bail!(
            "source.kind = \"v4l2\" ({}): this endo-edge was built without the `v4l2` feature",
            cfg.v4l2.device.display()
        ),
    })
}

#[cfg(feature = "v4l2")]
fn devices() -> Result<std::process::ExitCode> {
    let list = pipeline::v4l2::list_devices();
    if list.is_empty() {
        println!("no video capture devices found (no /dev/video* node)");
    }
    for d in list {
        println!("{}  {}", d.path.display(), d.name);
        for f in d.formats {
            println!("    {f}");
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

#[cfg(not(feature = "v4l2"))]
fn devices() -> Result<std::process::ExitCode> {
    bail!("this endo-edge was built without the `v4l2` feature")
}

fn run(args: RunArgs) -> Result<std::process::ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    if args.lockstep {
        cfg.pipeline.lockstep = true;
    }
    if let Some(dir) = &args.record {
        cfg.record.enabled = true;
        cfg.record.dir = dir.clone();
    }
    if args.mesh_out.is_some() && !(cfg.map.enabled && cfg.odometry.enabled) {
        bail!("--mesh-out needs the map: set map.enabled = true and odometry.enabled = true");
    }
    if args.no_publish {
        cfg.publish.enabled = false;
    }
    let mut source = make_source(&cfg)?;
    let publisher = if cfg.publish.enabled {
        let (w, h) = source.max_frame_size();
        let scale = if cfg.enhancer.kind == config::EnhancerKind::None { 1 } else { cfg.enhancer.scale as usize };
        let image_bytes = w as usize * h as usize * scale * scale * 3;
        let mut opts = PublishOptions::from_config(&cfg, image_bytes)
            .with_context(|| format!("{}: key `publish.zenoh_config`", args.config.display()))?;
        if let Some(endpoint) = &args.zenoh_listen {
            let list = serde_json::to_string(&[endpoint])?;
            endo_edge::net::set_zenoh_key(&mut opts.zenoh, "listen/endpoints", &list, "--zenoh-listen")?;
            opts.zenoh_source = format!("{}, listen = {endpoint} (--zenoh-listen)", opts.zenoh_source);
        }
        Some(Publisher::start(opts)?)
    } else {
        None
    };
    if cfg.record.enabled {
        let format = match cfg.record.format {
            config::RecordFormatConfig::Png => RecordFormat::Png,
            config::RecordFormatConfig::AsDelivered => RecordFormat::AsDelivered,
        };
        let budget = cfg.record.budget_mib.saturating_mul(1 << 20);
        source = Box::new(RecordingSource::new(source, &cfg.record.dir, budget, format, cfg.source.fps)?);
        tracing::info!(dir = %cfg.record.dir.display(), budget_mib = cfg.record.budget_mib, "recording");
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("cannot install the SIGINT/SIGTERM handler")?;
    }
    tracing::info!(
        config = %args.config.display(),
        source = source.name(),
        lockstep = cfg.pipeline.lockstep,
        "starting"
    );
    let standard = pipeline::standard_pipeline(&cfg, source)?;
    let tracking = standard.tracking.clone();
    let mapping = standard.mapping;
    let map_counters = mapping.as_ref().map(|m| m.counters());
    let mut builder = standard.builder;
    if let Some(p) = &publisher {
        if let Some(m) = &mapping {
            m.set_sink(p.chunk_sink());
        }
        builder = builder.sink(p.frame_sink());
    }
    let running = builder.max_frames(args.frames).stop_flag(Arc::clone(&stop)).start()?;
    let started = Instant::now();
    let interval = Duration::from_secs_f64(cfg.stats.status_interval_s);
    let mut next_status = started + interval;
    let mut prev = StatusCursor::new();
    let publish_interval = Duration::from_secs_f64(cfg.publish.status_interval_s);
    let mut next_publish = started + publish_interval;
    let mut publish_prev = (Instant::now(), 0u64);
    while !running.is_finished() {
        std::thread::sleep(Duration::from_millis(20));
        if args.seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
            running.stop();
        }
        if Instant::now() >= next_status {
            let mut line = running.monitor().status_line(&mut prev);
            if let Some(t) = &tracking {
                line.push_str(&tracking_status(t));
            }
            if let Some(m) = &map_counters {
                line.push_str(&map_status(m));
            }
            if let Some(p) = &publisher {
                let r = p.report();
                line.push_str(&format!(
                    " | publish {} chunks ({} superseded, {} dropped, {} waiting), {} poses ({} dropped), {} keyframes",
                    r.mesh_sent,
                    r.mesh_superseded,
                    r.mesh_dropped,
                    r.mesh_waiting,
                    r.poses_sent,
                    r.poses_dropped,
                    r.keyframes_sent
                ));
            }
            tracing::info!("{line}");
            next_status += interval;
        }
        if let Some(p) = &publisher
            && Instant::now() >= next_publish
        {
            let now = Instant::now();
            let done = running.monitor().completed();
            let fps =
                (done - publish_prev.1.min(done)) as f64 / now.duration_since(publish_prev.0).as_secs_f64().max(1e-9);
            publish_prev = (now, done);
            let report = running.monitor().report();
            let status = status_json(&cfg.device.name, &report, fps, tracking.as_deref(), p, map_counters.as_deref());
            p.publish_status(&status);
            next_publish += publish_interval;
        }
    }
    let report = running.join();
    let map_state = mapping.and_then(|m| m.join());
    // The mapper's last chunks are queued now: send them, then say goodbye.
    let publish_report = publisher.map(|p| p.finish(Duration::from_secs(3)));
    print_report(&report);
    if let Some(t) = &tracking {
        println!("tracking:{}", tracking_status(t));
    }
    if let Some(m) = &map_state {
        let r = &m.report;
        println!(
            "map: {} keyframes fused ({} skipped, {} without depth), {} held of {}; {} chunks, {} vertices, {} faces; \
             blocks {} of {} ({} evicted); keyframe to chunks p50 {:.1} ms, p99 {:.1} ms",
            r.fused,
            r.skipped,
            r.without_depth,
            r.keyframes,
            r.capacity,
            r.chunks,
            r.vertices,
            r.faces,
            r.blocks,
            r.max_blocks,
            r.blocks_evicted,
            r.fuse_to_chunks_ms.p50,
            r.fuse_to_chunks_ms.p99
        );
    }
    if let Some(r) = &publish_report {
        println!(
            "publish: {} chunk versions, {} sent ({} MiB), {} superseded, {} dropped, {} deleted; {} poses sent ({} dropped); \
             {} keyframe images ({} replaced); {} status; {} queries ({} replies); {} send errors",
            r.mesh_updates,
            r.mesh_sent,
            r.mesh_bytes >> 20,
            r.mesh_superseded,
            r.mesh_dropped,
            r.mesh_deleted,
            r.poses_sent,
            r.poses_dropped,
            r.keyframes_sent,
            r.keyframes_replaced,
            r.status_sent,
            r.queries,
            r.query_replies,
            r.send_errors
        );
    }
    if let (Some(path), Some(m)) = (&args.mesh_out, &map_state) {
        pipeline::map::encode::write_file(path, &m.chunk_list())?;
        tracing::info!(file = %path.display(), chunks = m.chunks.len(), "mesh written");
    }
    if let Some(path) = &args.stats_json {
        let mut value = serde_json::to_value(&report)?;
        if let (Some(t), Some(obj)) = (&tracking, value.as_object_mut()) {
            obj.insert("tracking".into(), tracking_json(t));
        }
        if let (Some(m), Some(obj)) = (&map_state, value.as_object_mut()) {
            obj.insert("map".into(), serde_json::to_value(&m.report)?);
        }
        if let (Some(p), Some(obj)) = (&publish_report, value.as_object_mut()) {
            obj.insert("publish".into(), serde_json::to_value(p)?);
        }
        let json = serde_json::to_string_pretty(&value)?;
        std::fs::write(path, json).with_context(|| format!("cannot write {}", path.display()))?;
        tracing::info!(file = %path.display(), "statistics written");
    }
    if let Some(e) = &report.source_error {
        eprintln!("error: the source stopped: {e}");
        return Ok(std::process::ExitCode::from(1));
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn tracking_status(t: &TrackerCounters) -> String {
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let (tracked, lost) = (get(&t.tracked), get(&t.lost));
    format!(
        " | track {:.1}% ({} lost), {} keyframes, {} recoveries, {} segments",
        100.0 * tracked as f64 / (tracked + lost).max(1) as f64,
        lost,
        get(&t.keyframes),
        get(&t.recoveries),
        get(&t.segments)
    )
}

fn map_status(m: &pipeline::map::MapCounters) -> String {
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    format!(
        " | map {} keyframes ({} skipped), {} chunks, {} vertices, {} blocks",
        get(&m.fused),
        get(&m.skipped),
        get(&m.chunks),
        get(&m.vertices),
        get(&m.blocks)
    )
}

/// The status message published once a period on `endo/<device>/status`
/// (`docs/zenoh-protocol.md`).
fn status_json(
    device: &str,
    r: &PipelineReport,
    fps: f64,
    tracking: Option<&TrackerCounters>,
    publisher: &Publisher,
    map: Option<&pipeline::map::MapCounters>,
) -> serde_json::Value {
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let last = r.stages.last();
    let stages: serde_json::Map<String, serde_json::Value> = r
        .stages
        .iter()
        .map(|s| {
            (
                s.name.clone(),
                serde_json::json!({
                    "stage_p50_ms": ms(s.latency_us.p50), "stage_p99_ms": ms(s.latency_us.p99),
                    "since_capture_p50_ms": ms(s.since_capture_us.p50), "since_capture_p99_ms": ms(s.since_capture_us.p99),
                }),
            )
        })
        .collect();
    let drops: serde_json::Map<String, serde_json::Value> =
        r.rings.iter().map(|g| (g.name.clone(), serde_json::json!(g.overwritten + g.dropped_newest))).collect();
    serde_json::json!({
        "device": device,
        "uptime_s": r.duration_s,
        "frames": r.completed,
        "fps": fps,
        "source": r.source,
        "latency_ms": {
            "capture_to_end_p50": last.map_or(0.0, |s| ms(s.since_capture_us.p50)),
            "capture_to_end_p99": last.map_or(0.0, |s| ms(s.since_capture_us.p99)),
            "stages": stages,
        },
        "drops": { "total": r.dropped_total, "rings": drops },
        "tracking": {
            "state": publisher.tracking_state(),
            "counters": tracking.map(tracking_json),
        },
        "map": map.map(|m| serde_json::json!({
            "fused": get(&m.fused), "skipped": get(&m.skipped), "chunks": get(&m.chunks),
            "vertices": get(&m.vertices), "blocks": get(&m.blocks),
        })),
        "publish": publisher.report(),
        "network": { "peers": publisher.peers(), "routers": publisher.routers() },
    })
}

fn subscribe(args: SubscribeArgs) -> Result<std::process::ExitCode> {
    use endo_edge::net::subscriber;
    let zenoh = match &args.zenoh_config {
        Some(file) => endo_edge::net::load_zenoh_config(file)?,
        None => subscriber::connect_config(&args.connect)?,
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("cannot install the SIGINT/SIGTERM handler")?;
    }
    if let Some(s) = args.seconds
        && !(s > 0.0 && s.is_finite())
    {
        bail!("--seconds {s}: must be a positive number of seconds");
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
    let lat = |name: &str, l: &subscriber::Latency| {
        println!(
            "  {name:<9} {:>6} samples  capture->receipt p50 {:8.2} ms  p99 {:8.2} ms  max {:8.2} ms",
            l.count, l.p50_ms, l.p99_ms, l.max_ms
        );
    };
    println!(
        "subscribe: {} device(s) {:?} in {:.1} s; {} chunks held ({} vertices, {} faces): {} live, {} from the map query, {} deleted; \
         {} poses ({} with a position), {} status, {} keyframe images, {} invalid",
        r.devices.len(),
        r.devices,
        r.duration_s,
        r.chunks,
        r.vertices,
        r.faces,
        r.mesh_samples,
        r.mesh_query_replies,
        r.mesh_deleted,
        r.poses,
        r.poses_with_position,
        r.status,
        r.keyframe_images,
        r.invalid
    );
    lat("mesh", &r.mesh_latency);
    lat("pose", &r.pose_latency);
    lat("keyframe", &r.keyframe_latency);
    println!("  written to {}", args.out.display());
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn tracking_json(t: &TrackerCounters) -> serde_json::Value {
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    serde_json::json!({
        "tracked": get(&t.tracked),
        "lost": get(&t.lost),
        "keyframes": get(&t.keyframes),
        "recoveries": get(&t.recoveries),
        "segments": get(&t.segments),
        "fallbacks": get(&t.fallbacks),
    })
}

fn ms(us: u64) -> f64 {
    us as f64 / 1000.0
}

fn print_report(r: &PipelineReport) {
    println!(
        "{} frames in {:.1} s ({:.1} fps), {} dropped, {} source errors, {} late, mode {}",
        r.completed,
        r.duration_s,
        r.fps,
        r.dropped_total,
        r.source.errors,
        r.source.late,
        if r.lockstep { "lockstep" } else { "real-time" }
    );
    println!(
        "{:<18} {:>8} {:>9} {:>9} {:>9} {:>12} {:>12} {:>12}",
        "stage", "frames", "p50 ms", "p99 ms", "max ms", "cap p50 ms", "cap p99 ms", "cap max ms"
    );
    for s in &r.stages {
        println!(
            "{:<18} {:>8} {:>9.2} {:>9.2} {:>9.2} {:>12.2} {:>12.2} {:>12.2}",
            s.name,
            s.processed,
            ms(s.latency_us.p50),
            ms(s.latency_us.p99),
            ms(s.latency_us.max),
            ms(s.since_capture_us.p50),
            ms(s.since_capture_us.p99),
            ms(s.since_capture_us.max),
        );
    }
    for ring in &r.rings {
        println!(
            "ring {:<10} capacity {:>2} {:<16} pushed {:>7} overwritten {:>5} dropped {:>5}",
            ring.name, ring.capacity, ring.when_full, ring.pushed, ring.overwritten, ring.dropped_newest
        );
    }
    if let Some(kib) = r.peak_rss_kib {
        println!("peak RSS {:.1} MiB", kib as f64 / 1024.0);
    }
}

fn sim_export(args: SimExportArgs) -> Result<std::process::ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    cfg.sim.profile = args.profile;
    if let Some(seed) = args.seed {
        cfg.sim.seed = seed;
    }
    check_sim_seconds(args.seconds)?;
    let hr_scales: Vec<u32> = match args.hr.trim() {
        "none" | "" => Vec::new(),
        list => list
            .split(',')
            .map(|s| match s.trim() {
                "2" => Ok(2),
                "4" => Ok(4),
                other => bail!("--hr: `{other}` is not a scale; allowed: 2, 4 or none"),
            })
            .collect::<Result<_>>()?,
    };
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
    Ok(std::process::ExitCode::SUCCESS)
}
