//! The simulator as a pipeline source.
//!
//! Rendering can be split over several threads: helper threads, started once, and the source
//! thread take the frame's blocks of [`GUESS_BLOCK`] rows one at a time from a shared counter,
//! the source thread rendering straight into the pooled frame and the helpers into buffers of
//! their own, from which their blocks are then copied in. Handing out small blocks instead of
//! one fixed band per thread keeps the threads equally busy where the work per row varies (a near
//! organ, the tool, the deep cavity behind the liver). Hand-offs use a mutex and a condition
//! variable, so no frame allocates.

use crate::render::GUESS_BLOCK;
use crate::{Renderer, Simulator, View, row_blocks};
use endo_core::frame::Frame;
use endo_core::source::{Filled, FrameSource, Pacing, SourceError};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

/// A helper's buffers (laid out as the whole frame, only its blocks written) and the job it
/// was last given.
struct Band {
    rgb: Vec<u8>,
    depth: Vec<f32>,
    mask: Vec<u8>,
    /// The blocks it rendered for the job, by index.
    blocks: Vec<usize>,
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
    /// The next block of the frame being rendered that no thread has taken yet.
    next: Arc<AtomicUsize>,
    helpers: Vec<Helper>,
}

/// Takes the next block of a frame of `blocks` blocks from `next`, if one is left. Every thread's
/// blocks come in increasing order.
fn claim(next: &AtomicUsize, blocks: usize) -> Option<usize> {
    let b = next.fetch_add(1, Ordering::Relaxed);
    (b < blocks).then_some(b)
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
        let blocks = k.height.div_ceil(GUESS_BLOCK) as usize;
        let threads = threads.clamp(1, blocks.max(1));
        let next = Arc::new(AtomicUsize::new(0));
        let px = (k.width * k.height) as usize;
        let mut helpers = Vec::new();
        for t in 1..threads {
            let band = Arc::new((
                Mutex::new(Band {
                    rgb: vec![0; px * 3],
                    depth: vec![0.0; px],
                    mask: vec![0; px],
                    blocks: Vec::with_capacity(blocks),
                    job: None,
                    done: false,
                    quit: false,
                }),
                Condvar::new(),
            ));
            let (worker_band, worker_sim, worker_next) = (Arc::clone(&band), Arc::clone(&sim), Arc::clone(&next));
            let thread = std::thread::Builder::new()
                .name(format!("hil-sim-render-{t}"))
                .spawn(move || helper_loop(&worker_sim, &worker_band, &worker_next))
                .ok();
            helpers.push(Helper { band, thread });
        }
        if helpers.iter().any(|h| h.thread.is_none()) {
            tracing::warn!("cannot start the render helper threads; rendering on the source thread alone");
            stop_helpers(&mut helpers);
            helpers.clear();
        }
        Self { sim, name, next, helpers }
    }

    /// The simulator.
    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }
}

fn helper_loop(sim: &Simulator, band: &(Mutex<Band>, Condvar), next: &AtomicUsize) {
    let (lock, cv) = band;
    let k = sim.intrinsics();
    let (w, blocks) = (k.width as usize, k.height.div_ceil(GUESS_BLOCK) as usize);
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
        {
            let Band { rgb, depth, mask, blocks: mine, .. } = &mut *b;
            mine.clear();
            let mut parts = row_blocks(w, rgb, Some(depth), Some(mask));
            let mut taken = 0;
            Renderer::new(sim.scene()).render_bands(&view, sim.rays(), || {
                let i = claim(next, blocks)?;
                let part = parts.nth(i - taken)?;
                taken = i + 1;
                mine.push(i);
                Some(part)
            });
        }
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
        let blocks = k.height.div_ceil(GUESS_BLOCK) as usize;
        // No helper is rendering now (each finished the last frame): the count starts again.
        self.next.store(0, Ordering::Relaxed);
        for h in &self.helpers {
            let mut b = h.band.0.lock().map_err(|_| fatal("a render helper failed".into()))?;
            b.job = Some(view);
            b.done = false;
            h.band.1.notify_all();
        }
        {
            let mut parts = row_blocks(
                w,
                &mut frame.raw.as_bytes_mut()[..px * 3],
                Some(&mut truth.depth_mm[..px]),
                Some(&mut truth.tool_mask[..px]),
            );
            let mut taken = 0;
            Renderer::new(self.sim.scene()).render_bands(&view, self.sim.rays(), || {
                let i = claim(&self.next, blocks)?;
                let part = parts.nth(i - taken)?;
                taken = i + 1;
                Some(part)
            });
        }
        for h in &self.helpers {
            let (lock, cv) = &*h.band;
            let mut b = lock.lock().map_err(|_| fatal("a render helper failed".into()))?;
            while !b.done {
                b = cv.wait(b).map_err(|_| fatal("a render helper failed".into()))?;
            }
            let block = GUESS_BLOCK as usize * w;
            for &i in &b.blocks {
                let (start, end) = (i * block, ((i + 1) * block).min(px));
                frame.raw.as_bytes_mut()[start * 3..end * 3].copy_from_slice(&b.rgb[start * 3..end * 3]);
                truth.depth_mm[start..end].copy_from_slice(&b.depth[start..end]);
                truth.tool_mask[start..end].copy_from_slice(&b.mask[start..end]);
            }
        }
        truth.world_from_camera = view.world_from_camera;
        truth.intrinsics = k;
        truth.valid = true;
        frame.stamp.t_source_s = view.time_s;
        Ok(Filled::Frame)
    }
}
