//! Range and consistency checks run once after parsing.

use crate::error::{ConfigError, Problem};
use crate::schema::*;
use crate::{MAX_FRAME_SIDE, MAX_POOL_FRAMES, MAX_RING_CAPACITY};
use std::fmt::Display;

/// Collects every problem so that one run of `check-config` reports them all.
#[derive(Default)]
pub(crate) struct Problems(Vec<Problem>);

impl Problems {
    fn range<T: PartialOrd + Display>(&mut self, key: &str, value: T, lo: T, hi: T) {
        // `!(a <= b)` also catches NaN.
        if !(value >= lo && value <= hi) {
            self.push(key, &value, format!("{lo} to {hi}"));
        }
    }

    fn push(&mut self, key: &str, value: &dyn Display, allowed: impl Into<String>) {
        self.0.push(Problem { key: key.into(), value: value.to_string(), allowed: allowed.into() });
    }

    pub(crate) fn into_error(self, file: &str) -> ConfigError {
        ConfigError::Invalid { file: file.to_string(), problems: self.0 }
    }
}

pub(crate) fn validate(cfg: &Config) -> Result<(), Problems> {
    let mut p = Problems::default();
    let name = &cfg.device.name;
    let name_ok = !name.is_empty()
        && name.len() <= 64
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if !name_ok {
        p.push(
            "device.name",
            &format!("{name:?}"),
            "1 to 64 characters of letters, digits, `-` and `_`",
        );
    }

    let s = &cfg.source;
    p.range("source.fps", s.fps, 1.0, 240.0);
    p.range("source.width", s.width, 64, MAX_FRAME_SIDE);
    p.range("source.height", s.height, 64, MAX_FRAME_SIDE);

    let sim = &cfg.sim;
    p.range("sim.hfov_deg", sim.hfov_deg, 30.0, 120.0);
    p.range("sim.noise_sigma", sim.noise_sigma, 0.0, 20.0);
    p.range("sim.fov_radius", sim.fov_radius, 0.3, 1.0);
    p.range("sim.render_threads", sim.render_threads, 1, 16);

    if s.kind == SourceKind::Replay && cfg.replay.dir.is_none() {
        p.push("replay.dir", &"(missing)", "a directory of PNG/JPEG frames when source.kind = \"replay\"");
    }
    p.range("v4l2.buffers", cfg.v4l2.buffers, 4, 32);
    p.range("record.budget_mib", cfg.record.budget_mib, 1, 10_000_000);

    let pl = &cfg.pipeline;
    p.range("pipeline.rings.capture.capacity", pl.rings.capture.capacity, 1, MAX_RING_CAPACITY);
    p.range("pipeline.rings.enhance.capacity", pl.rings.enhance.capacity, 1, MAX_RING_CAPACITY);
    let need = pl.rings.capture.capacity + pl.rings.enhance.capacity + 3;
    if pl.pool_frames < 3 || pl.pool_frames > MAX_POOL_FRAMES {
        p.range("pipeline.pool_frames", pl.pool_frames, 3, MAX_POOL_FRAMES);
    } else if pl.pool_frames < need && need <= MAX_POOL_FRAMES {
        p.push(
            "pipeline.pool_frames",
            &pl.pool_frames,
            format!("{need} to {MAX_POOL_FRAMES} (the ring capacities plus one frame per stage)"),
        );
    }

    let fov = &cfg.preprocess.fov;
    p.range("preprocess.fov.margin", fov.margin, 0.0, 64.0);
    if fov.mode == FovMode::Fixed {
        p.range("preprocess.fov.radius", fov.radius, 1.0, f64::from(MAX_FRAME_SIDE));
        p.range("preprocess.fov.cx", fov.cx, 0.0, f64::from(MAX_FRAME_SIDE));
        p.range("preprocess.fov.cy", fov.cy, 0.0, f64::from(MAX_FRAME_SIDE));
    }
    let b = &cfg.preprocess.brightness;
    p.range("preprocess.brightness.target_mean", b.target_mean, 16.0, 240.0);
    p.range("preprocess.brightness.min_gain", b.min_gain, 0.1, 1.0);
    p.range("preprocess.brightness.max_gain", b.max_gain, 1.0, 16.0);
    p.range("preprocess.brightness.highlight_level", b.highlight_level, 128, 255);
    p.range("preprocess.brightness.smoothing", b.smoothing, 0.0, 0.99);

    let e = &cfg.enhancer;
    if e.scale != 2 && e.scale != 4 {
        p.push("enhancer.scale", &e.scale, "2 or 4");
    }
    p.range("enhancer.every_nth", e.every_nth, 1, 1000);
    p.range("stats.status_interval_s", cfg.stats.status_interval_s, 0.1, 3600.0);

    if p.0.is_empty() { Ok(()) } else { Err(p) }
}
