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

/// A TCP port on 127.0.0.1 that was free a moment ago (for one test's zenoh session).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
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
