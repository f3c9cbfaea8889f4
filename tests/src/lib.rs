//! End-to-end tests of endo-edge across crates, and the helpers they share.
#![forbid(unsafe_code)]

use endo_graph::prelude::*;
use std::path::PathBuf;
use std::time::Duration;

/// The shared data folder beside the repository (`../shared/data`), if present.
pub fn shared_data() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    p.is_dir().then_some(p)
}

/// The real phantom sequence shipped in the shared data folder.
pub fn phantom_dir() -> Option<PathBuf> {
    shared_data().map(|d| d.join("phantom-bowel-320x240")).filter(|d| d.is_dir())
}

/// A default configuration with a small simulated frame, for fast tests.
pub fn small_sim_config(width: u32, height: u32) -> config::Config {
    let mut cfg = config::Config::default();
    cfg.source.width = width;
    cfg.source.height = height;
    cfg
}

/// A simulator source for `cfg`.
pub fn sim_source(cfg: &config::Config) -> Box<dyn FrameSource> {
    let sim = hil_sim::Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    Box::new(hil_sim::SimSource::with_threads(sim, cfg.sim.render_threads as usize))
}

/// A stage that takes a fixed time per frame, to overload a pipeline on purpose.
pub struct SlowStage {
    /// Time spent per frame.
    pub per_frame: Duration,
}

impl Stage for SlowStage {
    fn name(&self) -> &'static str {
        "slow"
    }
    fn process(&mut self, _frame: &mut Frame) -> Result<(), StageError> {
        std::thread::sleep(self.per_frame);
        Ok(())
    }
}

/// A TCP port on 127.0.0.1 that is free now, for a test that must name a port before the process
/// that listens on it starts. It is drawn below Linux's ephemeral range (32768 up), which every
/// `:0` listener of the tests running beside it draws from (zenoh's among them), so none of those
/// can take it in the meantime.
pub fn free_port() -> u16 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    let mut x = nanos ^ std::process::id().rotate_left(16);
    for _ in 0..1000 {
        x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let port = u16::try_from(20_000 + (x >> 8) % 12_000).expect("below 32000");
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no free loopback port in 20000..32000")
}

/// The default publisher zenoh configuration (loopback peer, no multicast), listening on `port`,
/// with extra `(key, json5)` settings.
pub fn zenoh_peer_on(port: u16, extra: &[(&str, &str)]) -> endo_net::publisher::PublishOptions {
    let cfg = config::Config::default();
    let mut opts = endo_net::publisher::PublishOptions::from_config(&cfg, 4 * 640 * 480 * 3)
        .expect("the built-in zenoh configuration loads");
    let listen = format!("[\"tcp/127.0.0.1:{port}\"]");
    endo_net::set_zenoh_key(&mut opts.zenoh, "listen/endpoints", &listen, "test").expect("listen endpoint");
    for (k, v) in extra {
        endo_net::set_zenoh_key(&mut opts.zenoh, k, v, "test").expect("zenoh override");
    }
    opts
}

/// Runs `frames` frames of the standard pipeline with `publisher`'s sinks installed; returns
/// the map once the mapper has stopped and its last chunks are handed over.
pub fn run_with_publisher(
    cfg: &config::Config,
    publisher: &endo_net::publisher::Publisher,
    frames: u64,
) -> endo_map::MapState {
    run_with_sinks(cfg, publisher.chunk_sink(), publisher.frame_sink(), frames)
}

/// Runs `frames` frames of the standard pipeline with these sinks installed; returns the map
/// once the mapper has stopped and its last chunks are handed over.
pub fn run_with_sinks(
    cfg: &config::Config,
    chunk_sink: endo_map::ChunkSink,
    frame_sink: endo_core::runner::Sink,
    frames: u64,
) -> endo_map::MapState {
    let std = endo_graph::standard_pipeline(cfg, sim_source(cfg)).expect("standard pipeline");
    let mapper = std.mapping.expect("the map runs by default");
    mapper.set_sink(chunk_sink);
    let report = std.builder.max_frames(Some(frames)).sink(frame_sink).start().expect("starts").join();
    assert_eq!(report.completed, frames, "lockstep processes every frame");
    mapper.join().expect("the mapper stops cleanly")
}

/// The interop clients' interpreter: `ENDO_EDGE_INTEROP_PYTHON`, or the virtual environment
/// that `scripts/setup.sh` makes in `target/interop-venv`; fails the test with what to run when
/// it is missing.
pub fn interop_python() -> PathBuf {
    let python = std::env::var_os("ENDO_EDGE_INTEROP_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/interop-venv/bin/python"));
    assert!(
        python.exists(),
        "{}: missing; ./scripts/setup.sh installs the interop clients (tests/interop/requirements.txt)",
        python.display()
    );
    python
}

/// Starts the interop client `tests/interop/<script>` (stdout piped) connected to the
/// publisher's loopback `port` with `args` after `--connect`, and waits until it has joined.
pub fn start_interop_client(
    script: &str,
    port: u16,
    args: &[&str],
    publisher: &endo_net::publisher::Publisher,
) -> std::process::Child {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("interop").join(script);
    let child = std::process::Command::new(interop_python())
        .arg(&path)
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python client starts");
    assert!(wait_for(Duration::from_secs(30), || publisher.peers() >= 1), "the Python client connects");
    std::thread::sleep(Duration::from_millis(500));
    child
}

/// Polls `cond` every 20 ms for at most `limit`; true when it held.
pub fn wait_for(limit: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = std::time::Instant::now() + limit;
    while std::time::Instant::now() < end {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    cond()
}

/// Feeds a publisher a tracked pose every 20 ms and a keyframe image every fifth frame, from a
/// thread of its own, until dropped: network tests without a pipeline.
pub struct Feeder {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Feeder {
    /// Starts feeding; stops when dropped (or after two minutes).
    pub fn start(publisher: &endo_net::publisher::Publisher) -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = std::sync::Arc::clone(&stop);
        let mut sink = publisher.frame_sink();
        let thread = std::thread::spawn(move || {
            let mut f = endo_core::frame::Frame::with_capacity(64, 48, 1, false);
            f.pre.set_size(64, 48).expect("fits");
            f.pose.state = endo_core::frame::TrackState::Tracking;
            let mut seq = 0u64;
            // Bounded: at most two minutes even if the test forgets to stop it.
            let end = std::time::Instant::now() + Duration::from_secs(120);
            while !flag.load(std::sync::atomic::Ordering::Relaxed) && std::time::Instant::now() < end {
                f.stamp.seq = seq;
                f.stamp.t_capture = std::time::Instant::now();
                f.pose.keyframe = seq.is_multiple_of(5);
                f.pose.keyframe_id = (seq / 5) as u32;
                sink(&f);
                seq += 1;
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        Self { stop, thread: Some(thread) }
    }
}

impl Drop for Feeder {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
