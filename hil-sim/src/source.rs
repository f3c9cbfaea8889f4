//! The simulator as a pipeline source.
//!
//! Rendering can be split over several threads by row bands: helper threads, started once,
//! render their bands into buffers of their own while the source thread renders the first band
//! straight into the pooled frame, then the bands are copied in. Hand-offs use a mutex and a
//! condition variable, so no frame allocates.

use crate::{RayTable, Renderer, Simulator, Target, View};
use endo_core::frame::Frame;
use endo_core::source::{Filled, FrameSource, Pacing, SourceError};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

/// A band's buffers and the job it was last given.
struct Band {
    y0: u32,
    rows: u32,
    rgb: Vec<u8>,
    depth: Vec<f32>,
    mask: Vec<u8>,
    /// The view to render next, set by the source thread; taken by the helper.
    job: Option<View>,
    /// Set by the helper when the band holds the job's result.
    done: bool,
    quit: bool,
}

struct Helper {
    band: Arc<(Mutex<Band>, Condvar)>,
    thread: Option<JoinHandle<()>>,
}

/// Feeds frames rendered by a [`Simulator`] to the pipeline, with ground truth attached.
pub struct SimSource {
    sim: Arc<Simulator>,
    name: String,
    /// Rows the source thread renders itself.
    own_rows: u32,
    helpers: Vec<Helper>,
}

impl SimSource {
    /// A source rendering `sim`'s frames on the source thread alone.
    pub fn new(sim: Simulator) -> Self {
        Self::with_threads(sim, 1)
    }

    /// A source rendering with `threads` threads in all (the source thread and `threads - 1`
    /// helpers, started now).
    pub fn with_threads(sim: Simulator, threads: usize) -> Self {
        let sim = Arc::new(sim);
        let name = format!("hil-sim:{}", sim.motion().profile().name());
        let k = sim.intrinsics();
        let threads = threads.clamp(1, (k.height as usize / 8).max(1));
        // Bands of whole guess blocks keep the output independent of the thread count.
        let per = k.height.div_ceil(threads as u32).div_ceil(crate::render::GUESS_BLOCK) * crate::render::GUESS_BLOCK;
        let mut helpers = Vec::new();
        for t in 1..threads as u32 {
            let y0 = (t * per).min(k.height);
            let rows = per.min(k.height - y0);
            if rows == 0 {
                break;
            }
            let px = (k.width * rows) as usize;
            let band = Arc::new((
                Mutex::new(Band {
                    y0,
                    rows,
                    rgb: vec![0; px * 3],
                    depth: vec![0.0; px],
                    mask: vec![0; px],
                    job: None,
                    done: false,
                    quit: false,
                }),
                Condvar::new(),
            ));
            let worker_band = Arc::clone(&band);
            let worker_sim = Arc::clone(&sim);
            let thread = std::thread::Builder::new()
                .name(format!("hil-sim-render-{t}"))
                .spawn(move || helper_loop(&worker_sim, &worker_band))
                .ok();
            helpers.push(Helper { band, thread });
        }
        if helpers.iter().any(|h| h.thread.is_none()) {
            tracing::warn!("cannot start the render helper threads; rendering on the source thread alone");
            stop_helpers(&mut helpers);
            helpers.clear();
        }
        let own_rows = helpers.first().map_or(k.height, |h| h.band.0.lock().map_or(k.height, |b| b.y0));
        Self { sim, name, own_rows, helpers }
    }

    /// The simulator.
    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }
}

fn helper_loop(sim: &Simulator, band: &(Mutex<Band>, Condvar)) {
    let (lock, cv) = band;
    let Ok(mut b) = lock.lock() else { return };
    loop {
        while b.job.is_none() && !b.quit {
            b = match cv.wait(b) {
                Ok(b) => b,
                Err(_) => return,
            };
        }
        if b.quit {
            return;
        }
        let Some(view) = b.job.take() else { continue };
        let Band { y0, rows, rgb, depth, mask, .. } = &mut *b;
        let mut target = Target { rgb, depth: Some(depth), mask: Some(mask) };
        Renderer::new(sim.scene()).render_rows(&view, sim.rays(), *y0, *rows, &mut target);
        b.done = true;
        cv.notify_all();
    }
}

fn stop_helpers(helpers: &mut [Helper]) {
    for h in helpers {
        if let Ok(mut b) = h.band.0.lock() {
            b.quit = true;
        }
        h.band.1.notify_all();
        if let Some(t) = h.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for SimSource {
    fn drop(&mut self) {
        stop_helpers(&mut self.helpers);
    }
}

impl FrameSource for SimSource {
    fn name(&self) -> &str {
        &self.name
    }

    fn max_frame_size(&self) -> (u32, u32) {
        let k = self.sim.intrinsics();
        (k.width, k.height)
    }

    fn provides_ground_truth(&self) -> bool {
        true
    }

    fn pacing(&self) -> Pacing {
        Pacing::Rate(self.sim.fps())
    }

    fn fill(&mut self, seq: u64, frame: &mut Frame) -> Result<Filled, SourceError> {
        let view = self.sim.view(seq, 1);
        let k = view.intrinsics;
        let (w, px) = (k.width as usize, k.width as usize * k.height as usize);
        let fatal = |reason: String| SourceError::Fatal { input: self.name.clone(), reason };
        frame.raw.set_size(k.width, k.height).map_err(|e| fatal(e.to_string()))?;
        let truth = &mut frame.truth;
        if truth.depth_mm.capacity() < px || truth.tool_mask.capacity() < px {
            return Err(fatal("frame slots were made without room for ground truth".into()));
        }
        truth.depth_mm.resize(px, 0.0);
        truth.tool_mask.resize(px, 0);
        for h in &self.helpers {
            let mut b = h.band.0.lock().map_err(|_| fatal("a render helper failed".into()))?;
            b.job = Some(view);
            b.done = false;
            h.band.1.notify_all();
        }
        let own_px = self.own_rows as usize * w;
        let mut target = Target {
            rgb: &mut frame.raw.as_bytes_mut()[..own_px * 3],
            depth: Some(&mut truth.depth_mm[..own_px]),
            mask: Some(&mut truth.tool_mask[..own_px]),
        };
        render_band(&self.sim, self.sim.rays(), &view, self.own_rows, &mut target);
        for h in &self.helpers {
            let (lock, cv) = &*h.band;
            let mut b = lock.lock().map_err(|_| fatal("a render helper failed".into()))?;
            while !b.done {
                b = cv.wait(b).map_err(|_| fatal("a render helper failed".into()))?;
            }
            let start = b.y0 as usize * w;
            let n = b.rows as usize * w;
            frame.raw.as_bytes_mut()[start * 3..(start + n) * 3].copy_from_slice(&b.rgb);
            truth.depth_mm[start..start + n].copy_from_slice(&b.depth);
            truth.tool_mask[start..start + n].copy_from_slice(&b.mask);
        }
        truth.world_from_camera = view.world_from_camera;
        truth.intrinsics = k;
        truth.valid = true;
        frame.stamp.t_source_s = view.time_s;
        Ok(Filled::Frame)
    }
}

fn render_band(sim: &Simulator, rays: &RayTable, view: &View, rows: u32, target: &mut Target<'_>) {
    Renderer::new(sim.scene()).render_rows(view, rays, 0, rows, target);
}
