//! The replay source: real frames play through; a corrupt or truncated file is skipped with an
//! error that names it, counted, and playback goes on.

use endo_graph::prelude::*;
use std::sync::{Arc, Mutex};

fn replay_pipeline(
    dir: &std::path::Path,
    looping: bool,
    frames: Option<u64>,
) -> (PipelineReport, Vec<(u64, u32, u32)>) {
    let mut cfg = config::Config::default();
    cfg.pipeline.lockstep = true;
    cfg.odometry.enabled = false;
    let source = ReplaySource::open(dir, 30.0, looping).expect("opens");
    let seen = Arc::new(Mutex::new(Vec::new()));
    let sink_seen = Arc::clone(&seen);
    let report = endo_graph::standard_pipeline(&cfg, Box::new(source))
        .expect("standard pipeline")
        .builder
        .max_frames(frames)
        .sink(Box::new(move |f: &Frame| {
            if let Ok(mut s) = sink_seen.lock() {
                s.push((f.stamp.seq, f.enhanced.width(), f.enhanced.height()));
            }
        }))
        .start()
        .expect("starts")
        .join();
    let seen = seen.lock().expect("lock").clone();
    (report, seen)
}

#[test]
fn the_real_phantom_sequence_plays_through() {
    let Some(dir) = tests::phantom_dir() else {
        eprintln!("skipped: ../shared/data/phantom-bowel-320x240 is not present");
        return;
    };
    let (report, seen) = replay_pipeline(&dir, false, None);
    assert_eq!(report.source.captured, 50, "{report:#?}");
    assert_eq!(report.source.errors, 0);
    assert_eq!(report.completed, 50);
    assert!(report.source_error.is_none());
    // Preprocessed and enhanced ×2: the crop is at most the frame, doubled.
    for &(_, w, h) in &seen {
        assert!(w > 100 && w <= 640 && h > 100 && h <= 480, "{w}x{h}");
    }
}

#[test]
fn corrupt_and_truncated_frames_are_skipped_and_counted() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut img = image::RgbImage::new(64, 48);
    for (x, y, p) in img.enumerate_pixels_mut() {
        *p = image::Rgb([(x * 4) as u8, (y * 5) as u8, 90]);
    }
    for i in 0..6 {
        img.save(tmp.path().join(format!("f{i:02}.png"))).expect("write png");
    }
    // f02: truncated to half its bytes; f04: not an image at all.
    let f2 = tmp.path().join("f02.png");
    let bytes = std::fs::read(&f2).expect("read");
    std::fs::write(&f2, &bytes[..bytes.len() / 2]).expect("truncate");
    std::fs::write(tmp.path().join("f04.png"), b"definitely not a PNG").expect("write");
    std::fs::write(tmp.path().join("notes.txt"), b"ignored: not a frame file").expect("write");

    let (report, seen) = replay_pipeline(tmp.path(), false, None);
    assert_eq!(report.source.errors, 2, "{report:#?}");
    assert_eq!(report.source.captured, 4);
    assert_eq!(report.completed, 4);
    assert!(report.source_error.is_none(), "skipped frames are not fatal");
    // The frames after the bad ones still came through, in order.
    let seqs: Vec<u64> = seen.iter().map(|s| s.0).collect();
    assert_eq!(seqs, vec![0, 1, 3, 5]);
}

#[test]
fn skip_errors_name_the_file() {
    let tmp = tempfile::tempdir().expect("tempdir");
    image::RgbImage::new(8, 8).save(tmp.path().join("a.png")).expect("write");
    std::fs::write(tmp.path().join("b.png"), b"\x89PNG\r\n\x1a\nbroken").expect("write");
    let mut src = ReplaySource::open(tmp.path(), 30.0, false).expect("opens");
    let mut frame = Frame::with_capacity(8, 8, 1, false);
    assert_eq!(src.fill(0, &mut frame).expect("first frame"), Filled::Frame);
    let err = src.fill(1, &mut frame).expect_err("second is corrupt").to_string();
    assert!(err.contains("b.png"), "{err}");
    assert_eq!(src.fill(2, &mut frame).expect("end"), Filled::End);
}

#[test]
fn a_missing_or_empty_directory_is_a_clear_error() {
    let err = ReplaySource::open(std::path::Path::new("/nonexistent/frames"), 30.0, false)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.starts_with("/nonexistent/frames: cannot read the directory"), "{err}");
    let tmp = tempfile::tempdir().expect("tempdir");
    let err = ReplaySource::open(tmp.path(), 30.0, false).err().expect("must fail").to_string();
    assert!(err.contains("no .png, .jpg or .jpeg files"), "{err}");
}

#[test]
fn a_looping_replay_of_only_corrupt_files_stops_with_an_error() {
    let tmp = tempfile::tempdir().expect("tempdir");
    image::RgbImage::new(8, 8).save(tmp.path().join("a.png")).expect("write");
    let a = tmp.path().join("a.png");
    let bytes = std::fs::read(&a).expect("read");
    std::fs::write(&a, &bytes[..45]).expect("truncate");
    // The header still parses (so the directory opens) but the data is gone.
    let (report, _) = replay_pipeline(tmp.path(), true, Some(100));
    assert!(report.source_error.is_some(), "{report:#?}");
    assert_eq!(report.completed, 0);
}
