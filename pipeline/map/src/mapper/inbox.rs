//! The `map` stage: keyframes copied into preallocated buffers and handed to the mapper through
//! a small newest-wins inbox (in lockstep mode the stage waits instead).

use super::MapCounters;
use crate::TextureMapping;
use crate::keyframes::Keyframe;
use config::{DepthKind, IntrinsicsSource, MapPoses};
use crossbeam_queue::ArrayQueue;
use crossbeam_utils::sync::Unparker;
use endo_core::camera::CameraModel;
use endo_core::frame::Frame;
use endo_core::stage::{Stage, StageError};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub(crate) struct Inbox {
    pub(crate) queue: ArrayQueue<Box<Keyframe>>,
    pub(crate) free: ArrayQueue<Box<Keyframe>>,
    pub(crate) closed: AtomicBool,
    pub(crate) mapper_done: AtomicBool,
    pub(crate) wake: Unparker,
}

/// How the stage finds a keyframe's depth and lens.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sources {
    pub(crate) depth: DepthKind,
    pub(crate) intrinsics: IntrinsicsSource,
    pub(crate) camera: CameraModel,
    pub(crate) min_mm: f32,
    pub(crate) max_mm: f32,
    pub(crate) poses: MapPoses,
}

/// The `map` stage: hands keyframes to the mapper.
pub struct MapStage {
    pub(crate) inbox: Arc<Inbox>,
    pub(crate) counters: Arc<MapCounters>,
    pub(crate) sources: Sources,
    pub(crate) lockstep: bool,
    /// The first frame's true pose (the world of `map.poses = "truth"`).
    pub(crate) first_truth: Option<nalgebra::Isometry3<f64>>,
    /// The texture refiner's jobs, when one runs.
    pub(crate) jobs: Option<Arc<super::refine::Jobs>>,
}

impl Drop for MapStage {
    fn drop(&mut self) {
        self.inbox.closed.store(true, Ordering::Release);
        self.inbox.wake.unpark();
    }
}

/// Fills `kf` from `frame`; false when the frame has no usable depth, lens or texture.
fn fill(kf: &mut Keyframe, frame: &Frame, s: &Sources, first_truth: Option<&nalgebra::Isometry3<f64>>) -> bool {
    let (rw, rh) = (frame.raw.width(), frame.raw.height());
    let camera = match s.intrinsics {
        IntrinsicsSource::Source if frame.truth.valid => CameraModel::from_intrinsics(&frame.truth.intrinsics),
        IntrinsicsSource::Source => return false,
        // `fov` was resolved to `config` values when the pipeline was built.
        IntrinsicsSource::Config | IntrinsicsSource::Fov => s.camera,
    };
    let (src, dw, dh): (&[f32], u32, u32) = match s.depth {
        DepthKind::Truth if frame.truth.valid => (&frame.truth.depth_mm, rw, rh),
        DepthKind::Model | DepthKind::Shading if frame.depth.valid => {
            (&frame.depth.mm, frame.depth.width, frame.depth.height)
        }
        _ => return false,
    };
    let n = dw as usize * dh as usize;
    if n == 0 || src.len() < n || n > kf.depth.capacity() {
        return false;
    }
    let (texture, scale, enhanced) = if frame.enhanced.is_empty() {
        (&frame.pre, 1u32, false)
    } else {
        (&frame.enhanced, frame.enhanced.width() / frame.pre.width().max(1), true)
    };
    if texture.is_empty() || kf.texture.copy_from(texture).is_err() {
        return false;
    }
    // Estimated depth at the scale of the tracker's poses (`odometry.depth_scale`); the true
    // depth, and any depth under the simulator's true poses, as it is.
    let k = match (s.depth, s.poses) {
        (DepthKind::Model | DepthKind::Shading, MapPoses::Tracker) if frame.pose.depth_scale.is_finite() => {
            frame.pose.depth_scale
        }
        _ => 1.0,
    };
    kf.depth.clear();
    // Invalid values (NaN, negative, out of range) become 0 here, once.
    kf.depth.extend(src[..n].iter().map(|&d| {
        let d = d * k;
        if d.is_finite() && d >= s.min_mm && d <= s.max_mm { d } else { 0.0 }
    }));
    kf.depth_width = dw;
    kf.depth_height = dh;
    kf.id = frame.pose.keyframe_id;
    kf.stamp = frame.stamp;
    kf.world_from_camera = match (s.poses, first_truth) {
        (MapPoses::Tracker, _) => frame.pose.world_from_camera,
        (MapPoses::Truth, Some(first)) if frame.truth.valid => first.inverse() * frame.truth.world_from_camera,
        (MapPoses::Truth, _) => return false,
    };
    kf.camera = camera;
    kf.raw_width = rw;
    kf.raw_height = rh;
    let c = frame.crop;
    kf.fov = (c.radius > 0.0).then_some([c.cx + c.x0 as f32, c.cy + c.y0 as f32, c.radius]);
    kf.mapping = TextureMapping { x0: c.x0 as f32, y0: c.y0 as f32, scale: scale.max(1) as f32 };
    kf.enhanced = enhanced;
    true
}

impl Stage for MapStage {
    fn name(&self) -> &'static str {
        "map"
    }

    fn keyframe_path(&self) -> bool {
        true
    }

    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        if self.first_truth.is_none() && frame.truth.valid {
            self.first_truth = Some(frame.truth.world_from_camera);
        }
        if !(frame.pose.keyframe && frame.pose.has_pose()) {
            return Ok(());
        }
        let err = |reason: &str| StageError::Frame { stage: "map", seq: frame.stamp.seq, reason: reason.into() };
        let inbox = &self.inbox;
        // A free buffer; in real time, else the oldest waiting keyframe (skipped).
        let mut buf = loop {
            if let Some(b) = inbox.free.pop() {
                break b;
            }
            if inbox.mapper_done.load(Ordering::Acquire) {
                return Err(err("the mapper thread has stopped"));
            }
            if !self.lockstep
                && let Some(b) = inbox.queue.pop()
            {
                self.counters.skipped.fetch_add(1, Ordering::Relaxed);
                break b;
            }
            std::thread::sleep(Duration::from_micros(200));
        };
        if !fill(&mut buf, frame, &self.sources, self.first_truth.as_ref()) {
            self.counters.without_depth.fetch_add(1, Ordering::Relaxed);
            let _ = inbox.free.push(buf);
            return Ok(());
        }
        buf.handed_over = Instant::now();
        let mut item = buf;
        loop {
            match inbox.queue.push(item) {
                Ok(()) => break,
                Err(back) => {
                    item = back;
                    if inbox.mapper_done.load(Ordering::Acquire) {
                        let _ = inbox.free.push(item);
                        return Err(err("the mapper thread has stopped"));
                    }
                    if !self.lockstep {
                        if let Some(old) = inbox.queue.pop() {
                            self.counters.skipped.fetch_add(1, Ordering::Relaxed);
                            let _ = inbox.free.push(old);
                        }
                        continue;
                    }
                    inbox.wake.unpark();
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
        }
        self.counters.handed_over.fetch_add(1, Ordering::Relaxed);
        inbox.wake.unpark();
        if let Some(jobs) = &self.jobs {
            jobs.submit(frame, self.lockstep, &self.counters);
        }
        Ok(())
    }
}
