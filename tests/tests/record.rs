//! Recording and replay: a recording round-trips through replay bit-exactly, keeps to its disk
//! budget, refuses to overwrite another, and replays at its recorded timing.

use endo_graph::prelude::*;
use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

type Seen = Arc<Mutex<Vec<(u64, f64)>>>;

/// A sink recording a digest of every raw frame and its source time.
fn digest_sink() -> (Seen, Sink) {
    let seen: Seen = Arc::default();
    let s = Arc::clone(&seen);
    let sink: Sink = Box::new(move |f: &Frame| {
        let mut h = DefaultHasher::new();
        (f.raw.width(), f.raw.height(), f.raw.as_bytes()).hash(&mut h);
        if let Ok(mut v) = s.lock() {
            v.push((h.finish(), f.stamp.t_source_s));
        }
    });
    (seen, sink)
}

fn run(source: Box<dyn FrameSource>, lockstep: bool, frames: Option<u64>) -> (PipelineReport, Vec<(u64, f64)>) {
    let mut cfg = config::Config::default();
    cfg.enhancer.kind = config::EnhancerKind::None;
    cfg.odometry.enabled = false;
    cfg.pipeline.lockstep = lockstep;
    let (seen, sink) = digest_sink();
    let report = endo_graph::standard_pipeline(&cfg, source)
        .expect("standard pipeline")
        .builder
        .max_frames(frames)
        .sink(sink)
        .start()
        .expect("starts")
        .join();
    let seen = seen.lock().expect("lock").clone();
    (report, seen)
}

fn sim(width: u32, height: u32, fps: f64) -> Box<dyn FrameSource> {
    let mut cfg = tests::small_sim_config(width, height);
    cfg.source.fps = fps;
    cfg.sim.render_threads = 1;
    tests::sim_source(&cfg)
}

#[test]
fn a_recording_replays_bit_exactly() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    let recording = RecordingSource::new(sim(96, 72, 30.0), &dir, 1 << 30, RecordFormat::Png, 30.0).expect("records");
    let (live, live_seen) = run(Box::new(recording), true, Some(40));
    assert_eq!(live.completed, 40);
    let index = std::fs::read_to_string(dir.join("index.tsv")).expect("index");
    assert_eq!(index.lines().filter(|l| !l.starts_with('#')).count(), 40, "every captured frame recorded");
    assert!(dir.join("recording.json").is_file());

    let replay = ReplaySource::open(&dir, 30.0, false).expect("opens the recording");
    assert_eq!(replay.len(), 40);
    let (back, back_seen) = run(Box::new(replay), true, None);
    assert_eq!(back.completed, 40);
    assert_eq!(back.source.errors, 0);
    let digests = |v: &[(u64, f64)]| v.iter().map(|s| s.0).collect::<Vec<_>>();
    assert_eq!(digests(&live_seen), digests(&back_seen), "replayed frames differ from the recorded ones");
}

#[test]
fn the_disk_budget_is_kept() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    // About three raw frames: a few PNG frames fit, not all 30.
    let budget = 3 * 160 * 120 * 3u64;
    let recording = RecordingSource::new(sim(160, 120, 30.0), &dir, budget, RecordFormat::Png, 30.0).expect("records");
    let (report, _) = run(Box::new(recording), true, Some(30));
    assert_eq!(report.completed, 30, "recording never holds the pipeline back");
    let bytes: u64 = std::fs::read_dir(dir.join("frames"))
        .expect("frames")
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    assert!(bytes <= budget, "{bytes} bytes written for a budget of {budget}");
    let written = std::fs::read_dir(dir.join("frames")).expect("frames").count();
    assert!(written > 0 && written < 30, "{written} frames fit");
    // The index lists exactly the frames on disk, and they are the first ones: no gaps.
    let index = std::fs::read_to_string(dir.join("index.tsv")).expect("index");
    let seqs: Vec<u64> = index
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split('\t').next().and_then(|s| s.parse().ok()).expect("seq"))
        .collect();
    assert_eq!(seqs, (0..written as u64).collect::<Vec<_>>());
}

#[test]
fn an_existing_recording_is_not_overwritten() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    drop(RecordingSource::new(sim(64, 64, 30.0), &dir, 1 << 20, RecordFormat::Png, 30.0).expect("first"));
    let err = RecordingSource::new(sim(64, 64, 30.0), &dir, 1 << 20, RecordFormat::Png, 30.0)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("already holds a recording"), "{err}");
}

#[test]
fn a_recording_replays_at_its_recorded_timing() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    // Real time at 20 fps: 12 frames span 0.55 s.
    let recording = RecordingSource::new(sim(64, 64, 20.0), &dir, 1 << 30, RecordFormat::Png, 20.0).expect("records");
    let (live, _) = run(Box::new(recording), false, Some(12));
    assert_eq!(live.source.captured + live.source.late, 12);
    let index = std::fs::read_to_string(dir.join("index.tsv")).expect("index");
    let times: Vec<f64> = index
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split('\t').nth(1).expect("time").parse::<f64>().expect("ns") * 1e-9)
        .collect();
    assert!(times.windows(2).all(|w| w[1] > w[0]), "{times:?}");
    let span = times.last().copied().unwrap_or(0.0);
    assert!(span > 0.4, "recorded span {span} s");

    let replay = ReplaySource::open(&dir, 1000.0, false).expect("opens");
    assert_eq!(replay.pacing(), Pacing::Device, "a recording is timed by its index, not by fps");
    let t0 = std::time::Instant::now();
    let (back, seen) = run(Box::new(replay), false, None);
    let took = t0.elapsed().as_secs_f64();
    assert_eq!(back.completed as usize, times.len());
    assert!(took >= 0.9 * span, "replayed in {took} s, recorded over {span} s");
    for ((_, t), want) in seen.iter().zip(&times) {
        assert!((t - want).abs() < 1e-6, "source time {t} for recorded {want}");
    }
    // In lockstep the same recording plays as fast as the stages allow.
    let replay = ReplaySource::open(&dir, 1000.0, false).expect("opens");
    let t0 = std::time::Instant::now();
    let (fast, _) = run(Box::new(replay), true, None);
    assert_eq!(fast.completed as usize, times.len());
    assert!(t0.elapsed().as_secs_f64() < span, "lockstep replay waited for the recorded timing");
}

#[test]
fn a_recording_cut_off_mid_line_still_replays_what_it_holds() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    let recording = RecordingSource::new(sim(96, 72, 30.0), &dir, 1 << 30, RecordFormat::Png, 30.0).expect("records");
    let (live, _) = run(Box::new(recording), true, Some(12));
    assert_eq!(live.completed, 12);
    let index = dir.join("index.tsv");
    let whole = std::fs::read_to_string(&index).expect("index");
    assert!(whole.ends_with('\n') && whole.lines().all(|l| l.starts_with('#') || l.split('\t').count() == 3));
    // Torn in the time column, and torn in the file name: the last line only is left out.
    for torn in ["12\t4000", "12\t400000000\tframes/000000"] {
        std::fs::write(&index, format!("{whole}{torn}")).expect("write");
        let replay = ReplaySource::open(&dir, 30.0, false).expect("a torn last line is tolerated");
        assert_eq!(replay.len(), 12, "{torn}");
    }
    // A damaged line before the end is still an error.
    std::fs::write(&index, format!("5\tx\tframes/x.png\n{whole}")).expect("write");
    assert!(ReplaySource::open(&dir, 30.0, false).is_err());
}

#[test]
fn a_damaged_index_is_a_clear_error() {
    let tmp = tempfile::tempdir().expect("tempdir");
    std::fs::write(tmp.path().join("index.tsv"), "# seq\tt\tfile\n0\tnot-a-number\tframes/0.png\n").expect("write");
    let err = ReplaySource::open(tmp.path(), 30.0, false).err().expect("refused").to_string();
    assert!(err.contains("index.tsv") && err.contains("line 2"), "{err}");
    for bad in ["../../etc/passwd", "/etc/passwd"] {
        std::fs::write(tmp.path().join("index.tsv"), format!("0\t5\t{bad}\n")).expect("write");
        let err = ReplaySource::open(tmp.path(), 30.0, false).err().expect("refused").to_string();
        assert!(err.contains("unsafe file name"), "{bad}: {err}");
    }
}

/// A device-like source that delivers MJPEG, as a grabber does.
struct MjpegSource {
    frames: Vec<Vec<u8>>,
    last: usize,
}

impl MjpegSource {
    fn new(n: u32) -> Self {
        let frames = (0..n)
            .map(|k| {
                let img =
                    image::RgbImage::from_fn(48, 32, |x, y| image::Rgb([(x * 5 + k * 9) as u8, (y * 7) as u8, 128]));
                let mut jpeg = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode_image(&img).expect("encode");
                jpeg
            })
            .collect();
        Self { frames, last: 0 }
    }
}

impl FrameSource for MjpegSource {
    fn name(&self) -> &str {
        "mjpeg-test"
    }
    fn max_frame_size(&self) -> (u32, u32) {
        (48, 32)
    }
    fn pacing(&self) -> Pacing {
        Pacing::Device
    }
    fn encoded(&self) -> Option<&[u8]> {
        Some(&self.frames[self.last])
    }
    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        let Some(jpeg) = self.frames.get(seq as usize) else { return Ok(Filled::End) };
        self.last = seq as usize;
        endo_capture::convert::mjpeg_to_rgb(jpeg, Some((48, 32)), &mut frame.raw)
            .map_err(|e| SourceError::Skipped { input: "mjpeg-test".into(), reason: e.to_string() })?;
        Ok(Filled::Frame)
    }
}

#[test]
fn mjpeg_is_recorded_as_delivered_and_replays_identically() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    let source = MjpegSource::new(6);
    let payloads = source.frames.clone();
    let recording = RecordingSource::new(source, &dir, 1 << 30, RecordFormat::AsDelivered, 30.0).expect("records");
    let (live, live_seen) = run(Box::new(recording), true, None);
    assert_eq!(live.completed, 6);
    for (k, payload) in payloads.iter().enumerate() {
        let written = std::fs::read(dir.join(format!("frames/{k:08}.jpg"))).expect("jpg written");
        assert_eq!(&written, payload, "frame {k} is the device's own JPEG, byte for byte");
    }
    let (back, back_seen) = run(Box::new(ReplaySource::open(&dir, 30.0, false).expect("opens")), true, None);
    assert_eq!(back.completed, 6);
    let digests = |v: &[(u64, f64)]| v.iter().map(|s| s.0).collect::<Vec<_>>();
    assert_eq!(digests(&live_seen), digests(&back_seen));
}

#[test]
fn a_looping_recording_keeps_its_clock_running() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("rec");
    let recording = RecordingSource::new(sim(48, 48, 30.0), &dir, 1 << 30, RecordFormat::Png, 30.0).expect("records");
    let (_, live) = run(Box::new(recording), true, Some(5));
    let (back, seen) = run(Box::new(ReplaySource::open(&dir, 30.0, true).expect("opens")), true, Some(12));
    assert_eq!(back.completed, 12);
    // Frames repeat in recorded order ...
    let digests: Vec<u64> = seen.iter().map(|s| s.0).collect();
    let recorded: Vec<u64> = live.iter().map(|s| s.0).collect();
    assert_eq!(&digests[..5], &recorded[..]);
    assert_eq!(&digests[5..10], &recorded[..]);
    // ... while the source clock keeps increasing across loops.
    assert!(seen.windows(2).all(|w| w[1].1 > w[0].1), "{seen:?}");
}
