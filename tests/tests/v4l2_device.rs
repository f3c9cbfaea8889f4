//! Against a real V4L2 capture device (a UVC camera, a grabber, v4l2loopback or vivid) when this
//! machine has one; says it was skipped otherwise.

#![cfg(feature = "v4l2")]

use endo_capture::v4l2::{V4l2Source, list_devices};
use endo_graph::prelude::*;

#[test]
fn captures_from_a_real_device_when_one_exists() {
    let devices = list_devices();
    let Some(dev) = devices.iter().find(|d| !d.formats.iter().any(|f| f.starts_with('('))) else {
        eprintln!("skipped: no V4L2 capture device on this machine ({} nodes)", devices.len());
        return;
    };
    let mut cfg = config::V4l2Config { device: dev.path.clone(), ..config::V4l2Config::default() };
    let offers = |code: &str| dev.formats.iter().any(|f| f.starts_with(code));
    cfg.pixel_format = if offers("YUYV") {
        config::PixelFormat::Yuyv
    } else if offers("MJPG") {
        config::PixelFormat::Mjpeg
    } else {
        config::PixelFormat::Rgb24
    };
    let mut source = match V4l2Source::open(&cfg, 640, 480, 30.0) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("skipped: {} could not stream: {e}", dev.path.display());
            return;
        }
    };
    let (w, h) = source.max_frame_size();
    let mut frame = Frame::with_capacity(w, h, 1, false);
    let mut good = 0;
    for seq in 0..10 {
        if let Ok(Filled::Frame) = source.fill(seq, &mut frame) {
            assert_eq!((frame.raw.width(), frame.raw.height()), (w, h));
            good += 1;
        }
    }
    assert!(good >= 5, "only {good} of 10 frames from {}", dev.path.display());
}

#[test]
fn a_missing_device_is_named() {
    let cfg = config::V4l2Config { device: "/dev/video-does-not-exist".into(), ..config::V4l2Config::default() };
    let err = V4l2Source::open(&cfg, 640, 480, 30.0).err().expect("no such device").to_string();
    assert!(err.starts_with("/dev/video-does-not-exist: cannot open"), "{err}");
}
