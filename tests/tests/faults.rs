//! The fault matrix, library side: each fault injected, each expecting a clear message,
//! continued service where that is the promise, and nothing lost that was acknowledged. The
//! faults that need the binary (signals, exit codes, refusals at start) are in
//! `firmware-app/tests/faults.rs`; RELIABILITY.md lists them all.

use endo_core::frame::Frame;
use endo_graph::prelude::*;
use endo_net::publisher::{PublishOptions, Publisher};
use image::ImageEncoder;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// One network test at a time: they feed publishers in real time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn sim(width: u32, height: u32) -> Box<dyn FrameSource> {
    let mut cfg = tests::small_sim_config(width, height);
    cfg.sim.render_threads = 1;
    tests::sim_source(&cfg)
}

fn lockstep_run(source: Box<dyn FrameSource>, frames: Option<u64>) -> PipelineReport {
    let mut cfg = config::Config::default();
    cfg.enhancer.kind = config::EnhancerKind::None;
    cfg.odometry.enabled = false;
    cfg.pipeline.lockstep = true;
    endo_graph::standard_pipeline(&cfg, source)
        .expect("pipeline")
        .builder
        .max_frames(frames)
        .start()
        .expect("starts")
        .join()
}

/// A disk that fills up after `room` files.
struct FillingDisk {
    inner: endo_capture::record::Disk,
    room: Arc<AtomicUsize>,
}

impl endo_capture::record::Storage for FillingDisk {
    fn write_file(&mut self, path: &Path, data: &[u8]) -> std::io::Result<()> {
        if self.room.load(Ordering::Relaxed) == 0 {
            // A full disk leaves a truncated file behind, as a real one does.
            std::fs::write(path, &data[..data.len() / 2])?;
            return Err(std::io::Error::from(std::io::ErrorKind::StorageFull));
        }
        self.room.fetch_sub(1, Ordering::Relaxed);
        self.inner.write_file(path, data)
    }
    fn sync(&mut self, dir: &Path) -> std::io::Result<()> {
        self.inner.sync(dir)
    }
}

#[test]
fn disk_full_stops_the_recording_cleanly_and_counts_every_frame_lost() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    let mut opts = RecordOptions::new(1 << 30, RecordFormat::Png, 30.0);
    opts.storage = Box::new(FillingDisk { inner: Default::default(), room: Arc::new(AtomicUsize::new(7)) });
    let recording = RecordingSource::with_options(sim(96, 72), &dir, opts).expect("records");
    let counters = recording.counters_handle();
    let report = lockstep_run(Box::new(recording), Some(20));
    assert_eq!(report.completed, 20, "a full disk never stops the pipeline");
    let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    assert_eq!(g(&counters.written), 7);
    assert_eq!(g(&counters.disk_full), 13, "the frame that hit the full disk and every one after");
    assert_eq!(counters.lost(), 13);
    assert!(counters.stopped.load(Ordering::Relaxed));
    assert!(counters.to_string().contains("STOPPED: disk full"), "{counters}");
    // What was acknowledged is all there: 7 complete frames, 7 index lines, no partial file.
    let files: Vec<_> = std::fs::read_dir(dir.join("frames")).expect("frames").filter_map(|e| e.ok()).collect();
    assert_eq!(files.len(), 7);
    assert!(files.iter().all(|f| f.metadata().is_ok_and(|m| m.len() > 0)));
    let replay = ReplaySource::open(&dir, 30.0, false).expect("the recording up to the full disk replays");
    assert_eq!(replay.len(), 7);
    assert!(g(&counters.syncs) >= 1, "flushed at close");
}

#[test]
fn a_long_gap_in_a_recording_plays_at_most_max_gap_s_long() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    std::fs::create_dir_all(dir.join("frames")).expect("dir");
    let mut index = String::from("# seq\tt_capture_ns\tfile\n");
    // Three frames 33 ms apart, then an hour of nothing, then two more.
    for (seq, t_ms) in [(0u64, 0u64), (1, 33), (2, 66), (3, 3_600_066), (4, 3_600_099)] {
        let name = format!("frames/{seq:08}.png");
        image::RgbImage::from_pixel(32, 24, image::Rgb([seq as u8 * 40, 90, 120])).save(dir.join(&name)).expect("png");
        index.push_str(&format!("{seq}\t{}\t{name}\n", t_ms * 1_000_000));
    }
    std::fs::write(dir.join("index.tsv"), index).expect("index");
    let mut replay = ReplaySource::open(&dir, 30.0, false).expect("opens").with_max_gap(Duration::from_millis(200));
    let mut frame = Frame::with_capacity(32, 24, 1, false);
    let mut times = Vec::new();
    let t0 = Instant::now();
    while let Ok(Filled::Frame) = replay.fill(times.len() as u64, &mut frame) {
        times.push(frame.stamp.t_source_s);
    }
    assert_eq!(times.len(), 5);
    let gap = times[3] - times[2];
    assert!((gap - 0.2).abs() < 1e-6, "the hour is played as 0.2 s: {times:?}");
    assert!((times[4] - times[3] - 0.033).abs() < 1e-6, "the timing after the gap is kept: {times:?}");
    // Played in real time: about 0.3 s in all, not an hour (bounded loose for slow machines).
    assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
}

#[test]
fn a_stop_ends_a_wait_for_a_recorded_time_at_once() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    std::fs::create_dir_all(dir.join("frames")).expect("dir");
    let mut index = String::new();
    for (seq, t_s) in [(0u64, 0u64), (1, 50)] {
        let name = format!("frames/{seq:08}.png");
        image::RgbImage::from_pixel(32, 24, image::Rgb([80, 90, 120])).save(dir.join(&name)).expect("png");
        index.push_str(&format!("{seq}\t{}\t{name}\n", t_s * 1_000_000_000));
    }
    std::fs::write(dir.join("index.tsv"), index).expect("index");
    let mut replay = ReplaySource::open(&dir, 30.0, false).expect("opens").with_max_gap(Duration::from_secs(60));
    let stop = Arc::new(AtomicBool::new(false));
    replay.set_stop(Arc::clone(&stop));
    let mut frame = Frame::with_capacity(32, 24, 1, false);
    assert!(matches!(replay.fill(0, &mut frame), Ok(Filled::Frame)));
    let flag = Arc::clone(&stop);
    let setter = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(200));
        flag.store(true, Ordering::Relaxed);
    });
    let t0 = Instant::now();
    // The second frame is due in 50 s; the stop ends the wait.
    assert!(matches!(replay.fill(1, &mut frame), Ok(Filled::End)));
    let _ = setter.join();
    assert!(t0.elapsed() < Duration::from_secs(40), "waited {:?}", t0.elapsed());
}

/// CRC-32 (ISO-HDLC) as PNG chunks carry it.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

#[test]
fn header_claims_do_not_size_the_pool_and_the_frame_is_skipped_by_name() {
    let tmp = tempfile::tempdir().expect("tempdir");
    image::RgbImage::from_pixel(64, 48, image::Rgb([100, 90, 80])).save(tmp.path().join("a.png")).expect("png");
    // A PNG header claiming 4096 x 4096 and no pixel data: 2.6 GB of pool if believed.
    let mut huge = Vec::new();
    image::codecs::png::PngEncoder::new(&mut huge)
        .write_image(&[0u8; 3], 1, 1, image::ExtendedColorType::Rgb8)
        .expect("png");
    // The pixel data stays that of one pixel.
    huge[16..20].copy_from_slice(&4096u32.to_be_bytes());
    huge[20..24].copy_from_slice(&4096u32.to_be_bytes());
    let crc = crc32(&huge[12..29]);
    huge[29..33].copy_from_slice(&crc.to_be_bytes());
    std::fs::write(tmp.path().join("b.png"), &huge).expect("write");
    assert_eq!(image::image_dimensions(tmp.path().join("b.png")).expect("a valid header"), (4096, 4096));
    let mut replay = ReplaySource::open(tmp.path(), 30.0, false).expect("opens").with_max_size(640, 480);
    assert_eq!(replay.max_frame_size(), (640, 480), "capped at the configured size");
    let mut frame = Frame::with_capacity(640, 480, 1, false);
    assert!(matches!(replay.fill(0, &mut frame), Ok(Filled::Frame)));
    let e = replay.fill(1, &mut frame).expect_err("skipped").to_string();
    assert!(e.contains("b.png") && e.contains("4096x4096 is larger than the 640x480"), "{e}");
}

#[test]
fn a_recording_of_an_unknown_format_version_is_refused_by_name() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    drop(RecordingSource::new(sim(64, 48), &dir, 1 << 20, RecordFormat::Png, 30.0).expect("records"));
    let meta = dir.join("recording.json");
    let text = std::fs::read_to_string(&meta).expect("metadata");
    assert!(text.contains("\"version\": 1"), "{text}");
    std::fs::write(&meta, text.replace("\"version\": 1", "\"version\": 7")).expect("write");
    let e = ReplaySource::open(&dir, 30.0, false).err().expect("refused").to_string();
    assert!(e.contains("recording.json") && e.contains("format version 7"), "{e}");
    std::fs::write(&meta, "{\"format\": \"something else\", \"version\": 1}").expect("write");
    let e = ReplaySource::open(&dir, 30.0, false).err().expect("refused").to_string();
    assert!(e.contains("recording.json") && e.contains("something else"), "{e}");
}

fn zenoh(json5: &str) -> zenoh::Config {
    zenoh::Config::from_json5(json5).expect("zenoh config")
}

/// A zenoh router on `port` (the zenoh crate routes when opened in router mode, as zenohd does).
fn router(port: u16) -> zenoh::Session {
    let cfg = zenoh(&format!(
        r#"{{ mode: "router", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }} }}"#
    ));
    zenoh::open(cfg).wait().expect("router opens")
}

/// A client of the router on `port` counting poses.
fn pose_counter(port: u16) -> (zenoh::Session, Arc<AtomicUsize>) {
    let cfg = zenoh(&format!(
        r#"{{ mode: "client", connect: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
             scouting: {{ multicast: {{ enabled: false }} }} }}"#
    ));
    let session = zenoh::open(cfg).wait().expect("client opens");
    let n = Arc::new(AtomicUsize::new(0));
    let c = Arc::clone(&n);
    session
        .declare_subscriber("endo/tower-1/pose")
        .callback(move |_| {
            c.fetch_add(1, Ordering::Relaxed);
        })
        .background()
        .wait()
        .expect("subscriber");
    (session, n)
}

#[test]
fn router_down_at_boot_then_up_then_restarted_the_publisher_follows_and_counts_unrouted_sends() {
    let _serial = serial();
    let port = tests::free_port();
    let cfg = config::Config::default();
    let mut opts = PublishOptions::from_config(&cfg, 32 * 24 * 3).expect("defaults");
    opts.zenoh = zenoh(&format!(
        r#"{{ mode: "client", connect: {{ endpoints: ["tcp/127.0.0.1:{port}"], exit_on_failure: false }},
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }} }}"#
    ));
    opts.zenoh_source = "client test".into();
    // No router: the publisher starts anyway and says so.
    let publisher = Publisher::start(opts).expect("starts without its router");
    let feed = tests::Feeder::start(&publisher);
    assert!(tests::wait_for(Duration::from_secs(10), || publisher.network().starts_with("no router (")));
    assert!(publisher.status().contains("no router"), "{}", publisher.status());
    assert_eq!(publisher.report().poses_sent, 0);

    // The router comes up: the publisher connects in the background and poses flow.
    let r = router(port);
    assert!(
        tests::wait_for(Duration::from_secs(30), || publisher.network() == "router connected"),
        "{}",
        publisher.network()
    );
    let (client, poses) = pose_counter(port);
    assert!(tests::wait_for(Duration::from_secs(20), || poses.load(Ordering::Relaxed) > 10), "poses reach the client");
    let sent_before = publisher.report().poses_sent;
    assert!(sent_before > 10);
    drop(client);

    // The router goes away: sends reach nobody and are counted as unrouted, not sent.
    r.close().wait().expect("router closes");
    drop(r);
    assert!(
        tests::wait_for(Duration::from_secs(20), || publisher.network().starts_with("no router")),
        "{}",
        publisher.network()
    );
    let unrouted = publisher.report().unrouted;
    std::thread::sleep(Duration::from_millis(500));
    let during = publisher.report();
    assert!(during.unrouted > unrouted, "{during:?}");
    assert!(during.poses_sent <= sent_before + 5, "sends with no route are not counted as sent: {during:?}");

    // The router restarts on the same port: zenoh reconnects, and poses flow again.
    let r = router(port);
    assert!(
        tests::wait_for(Duration::from_secs(30), || publisher.network() == "router connected"),
        "{}",
        publisher.network()
    );
    let (_client, poses) = pose_counter(port);
    assert!(tests::wait_for(Duration::from_secs(20), || poses.load(Ordering::Relaxed) > 10), "poses flow again");
    drop(feed);
    let report = publisher.finish(Duration::from_secs(1));
    assert_eq!(report.send_errors, 0, "{report:?}");
    drop(r);
}

#[test]
fn with_nobody_subscribed_nothing_is_counted_as_sent() {
    let _serial = serial();
    let port = tests::free_port();
    let publisher = Publisher::start(tests::zenoh_peer_on(port, &[])).expect("starts");
    let feed = tests::Feeder::start(&publisher);
    assert!(tests::wait_for(Duration::from_secs(10), || publisher.report().unrouted > 20));
    let r = publisher.report();
    assert_eq!(r.poses_sent, 0, "{r:?}");
    assert!(publisher.network().starts_with("peer, 0 connected"), "{}", publisher.network());
    drop(feed);
    publisher.finish(Duration::from_secs(1));
}
