//! The `map` stage and the mapper thread.
//!
//! The stage runs on every frame at the end of the pipeline but only acts on keyframes with a
//! pose: it copies the keyframe (pose, texture, depth, time) into one of a few preallocated
//! buffers and hands it to the mapper through an inbox of `map.queue` places. In real-time
//! mode a full inbox gives up its oldest keyframe for the newest (counted as skipped), so the
//! frame pipeline never waits for fusion and the map's latency stays bounded; in lockstep mode
//! the stage waits instead, so every keyframe is fused in order.
//!
//! The mapper thread fuses the depth into the [`Volume`], inserts the keyframe into the
//! [`KeyframeMap`] (evicting one when full), meshes the chunks that changed, colours their
//! vertices from the keyframe that sees each best, and calls the chunk sink with every new
//! chunk version (an empty mesh tells a subscriber to drop a chunk that no longer exists).

mod inbox;
mod refine;
mod report;
mod worker;

pub use inbox::MapStage;
pub use refine::TextureRefiner;
pub use report::{LatencyMs, MapCounters, MapLatency, MapReport, RefinerReport};
pub use worker::colour_from_keyframes;

use crate::keyframes::{Keyframe, KeyframeMap};
use crate::volume::{ChunkId, ChunkScratch, Mesh, Volume, VolumeParams};
use config::Config;
use crossbeam_queue::ArrayQueue;
use crossbeam_utils::sync::Parker;
use endo_core::camera::CameraModel;
use endo_core::frame::Stamp;
use inbox::{Inbox, Sources};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use worker::Worker;

/// A new version of one chunk, handed to the chunk sink in the mapper thread.
#[derive(Debug, Clone, Copy)]
pub struct ChunkUpdate<'a> {
    /// Stable id.
    pub id: ChunkId,
    /// Version, from 1, incremented on every re-mesh.
    pub version: u32,
    /// The keyframe whose fusion produced it.
    pub keyframe_id: u32,
    /// That keyframe's frame: sequence number, capture time, source time.
    pub stamp: Stamp,
    /// The chunk's mesh; empty when the chunk was removed (its blocks were evicted).
    pub mesh: &'a Mesh,
}

/// Receives chunk updates in the mapper thread; it must return quickly (queue, don't send).
pub type ChunkSink = Box<dyn FnMut(&ChunkUpdate<'_>) + Send>;

/// The current mesh of a chunk with its bookkeeping.
#[derive(Debug, Clone, Default)]
pub struct ChunkEntry {
    /// The mesh.
    pub mesh: Mesh,
    /// Version.
    pub version: u32,
    /// Keyframe of that version.
    pub keyframe_id: u32,
    /// Source clock of that keyframe.
    pub t_source_s: f64,
    /// Bit `i` set: keyframe slot `i` coloured some of its vertices.
    pub colour_slots: u128,
    /// The stamp of that keyframe's frame.
    pub stamp: Option<Stamp>,
    /// Per vertex: the keyframe slot that coloured it, for the atlas.
    pub(crate) best: Vec<u16>,
    /// True while the chunk waits for its texture atlas.
    pub(crate) atlas_due: bool,
    /// True when the version subscribers have carries an atlas.
    pub(crate) shown_textured: bool,
    /// True when this mesh was not emitted: it waits for its atlas (`shown_textured`).
    pub(crate) held: bool,
}

/// Everything the mapper built, returned when it stops.
pub struct MapState {
    /// The TSDF.
    pub volume: Volume,
    /// The keyframe map.
    pub keyframes: KeyframeMap,
    /// The current chunk meshes, by id.
    pub chunks: HashMap<ChunkId, ChunkEntry>,
    /// Final figures.
    pub report: MapReport,
}

impl MapState {
    /// Every chunk with its metadata, sorted by id, for export.
    pub fn chunk_list(&self) -> Vec<(super::encode::ChunkMeta, &Mesh)> {
        let mut v: Vec<_> = self
            .chunks
            .iter()
            .map(|(&id, e)| {
                (
                    super::encode::ChunkMeta {
                        id,
                        version: e.version,
                        keyframe_id: e.keyframe_id,
                        t_source_s: e.t_source_s,
                    },
                    &e.mesh,
                )
            })
            .collect();
        v.sort_by_key(|(m, _)| m.id);
        v
    }
    /// All chunks in one mesh.
    pub fn merged_mesh(&self) -> Mesh {
        let mut all = Mesh::default();
        for (_, m) in self.chunk_list() {
            all.append(m);
        }
        all
    }
}

/// The handle of a running mapper: counters, the chunk sink, and the final state.
pub struct MapperHandle {
    thread: Option<JoinHandle<MapState>>,
    refiner: Option<(JoinHandle<()>, Arc<refine::Jobs>)>,
    counters: Arc<MapCounters>,
    latency: Arc<Mutex<MapLatency>>,
    sink: Arc<Mutex<Option<ChunkSink>>>,
    inbox: Arc<Inbox>,
}

impl MapperHandle {
    /// Counters, live.
    pub fn counters(&self) -> Arc<MapCounters> {
        Arc::clone(&self.counters)
    }
    /// Installs the receiver of chunk updates (replaces any earlier one).
    pub fn set_sink(&self, sink: ChunkSink) {
        if let Ok(mut s) = self.sink.lock() {
            *s = Some(sink);
        }
    }
    /// Keyframe→chunk latency so far.
    pub fn latency(&self) -> (LatencyMs, LatencyMs) {
        self.latency.lock().map_or((LatencyMs::default(), LatencyMs::default()), |l| {
            (LatencyMs::of(&l.fuse_to_chunks_us), LatencyMs::of(&l.handover_to_chunks_us))
        })
    }
    /// Waits for the mapper to fuse what it was handed and stop (after the pipeline ended and
    /// dropped its map stage), and returns what it built. `None` if the mapper thread died.
    pub fn join(mut self) -> Option<MapState> {
        self.inbox.closed.store(true, Ordering::Release);
        self.inbox.wake.unpark();
        let state = self.thread.take()?.join().ok();
        if let Some((thread, jobs)) = self.refiner.take() {
            // The mapper closed the jobs before it stopped; this covers a mapper that died.
            jobs.closed.store(true, Ordering::Release);
            jobs.wake_refiner.unpark();
            if thread.join().is_err() {
                tracing::error!("the texture refiner thread panicked; keyframes kept their plain textures");
            }
        }
        state
    }
}

impl Drop for MapperHandle {
    fn drop(&mut self) {
        self.inbox.closed.store(true, Ordering::Release);
        self.inbox.wake.unpark();
        if let Some((_, jobs)) = &self.refiner {
            jobs.closed.store(true, Ordering::Release);
            jobs.wake_refiner.unpark();
        }
    }
}

/// Builds the map stage and starts its mapper thread, for raw frames up to `max_w × max_h`,
/// textures enhanced up to `max_scale` and depth maps up to `depth_px` values. With a
/// `refiner`, keyframe textures are refined in a thread of its own, `cfg.enhancer.queue` of them
/// waiting at most (see [`TextureRefiner`]); its scale must not exceed `max_scale`.
pub fn mapper(
    cfg: &Config,
    max_w: u32,
    max_h: u32,
    max_scale: u32,
    depth_px: usize,
    load: Option<Arc<endo_core::priority::TrackLoad>>,
    refiner: Option<Box<dyn TextureRefiner>>,
) -> Result<(MapStage, MapperHandle), std::io::Error> {
    let raw_px = max_w as usize * max_h as usize;
    let texture_px = raw_px * (max_scale.max(1) as usize).pow(2);
    let depth_px = depth_px.max(raw_px);
    let buffers = cfg.map.queue.clamp(1, 8) + 2;
    let queue = ArrayQueue::new(cfg.map.queue.clamp(1, 8));
    let free = ArrayQueue::new(buffers);
    for _ in 0..buffers {
        let _ = free.push(Box::new(Keyframe::with_capacity(texture_px, depth_px)));
    }
    let parker = Parker::new();
    let inbox = Arc::new(Inbox {
        queue,
        free,
        closed: AtomicBool::new(false),
        mapper_done: AtomicBool::new(false),
        wake: parker.unparker().clone(),
    });
    let counters = Arc::new(MapCounters::default());
    let latency = Arc::new(Mutex::new(MapLatency::default()));
    let refiner_name = refiner.as_ref().map(|r| r.describe());
    let mut refiner_thread = None;
    let jobs = match refiner {
        Some(r) => {
            let scale = r.scale().clamp(1, max_scale.max(1));
            let refiner_parker = Parker::new();
            let jobs =
                Arc::new(refine::Jobs::new(cfg.enhancer.queue, raw_px, scale, refiner_parker.unparker().clone()));
            counters.refining.store(true, Ordering::Relaxed);
            let (j, wake, c, l) =
                (Arc::clone(&jobs), parker.unparker().clone(), Arc::clone(&counters), Arc::clone(&latency));
            let thread = std::thread::Builder::new().name("enhancer".into()).spawn(move || {
                endo_core::priority::enter_keyframe_work("enhancer", true);
                refine::run_refiner(r, j, refiner_parker, wake, c, l);
            })?;
            refiner_thread = Some((thread, Arc::clone(&jobs)));
            Some(jobs)
        }
        None => None,
    };
    let sink: Arc<Mutex<Option<ChunkSink>>> = Arc::new(Mutex::new(None));
    let volume = Volume::new(VolumeParams::from_config(&cfg.mesh));
    // The map keeps depth at about half the raw resolution on each axis.
    let keyframes = KeyframeMap::new(cfg.map.capacity, cfg.map.redundant_coverage, texture_px, raw_px.div_ceil(4));
    let worker = Worker {
        inbox: Arc::clone(&inbox),
        counters: Arc::clone(&counters),
        latency: Arc::clone(&latency),
        sink: Arc::clone(&sink),
        volume,
        keyframes,
        chunks: HashMap::with_capacity(1024),
        colour: cfg.mesh.colour,
        atlas: (cfg.mesh.texture == config::MeshTexture::Atlas && cfg.mesh.colour == config::MeshColour::Keyframes)
            .then_some(crate::atlas::AtlasParams { max_px: cfg.mesh.atlas_max_px, quality: cfg.mesh.atlas_quality }),
        atlas_scratch: crate::atlas::AtlasScratch::default(),
        best: Vec::with_capacity(4096),
        atlas_queue: std::collections::VecDeque::with_capacity(1024),
        scratch: ChunkScratch::default(),
        mesh: Mesh::default(),
        dirty: Vec::with_capacity(1024),
        yield_to: load
            .filter(|_| !cfg.pipeline.lockstep && cfg.map.yield_above_track_ms > 0.0)
            .map(|l| (l, Duration::from_secs_f64(cfg.map.yield_above_track_ms / 1e3))),
        jobs: jobs.clone(),
        pending: Vec::with_capacity(cfg.enhancer.queue.clamp(1, 8) + 2),
        last_seq: None,
        refiner_name,
    };
    let thread = std::thread::Builder::new().name("mapper".into()).spawn(move || {
        endo_core::priority::enter_keyframe_work("mapper", false);
        worker.run(parker)
    })?;
    let camera = CameraModel::from_config(&cfg.camera);
    let stage = MapStage {
        inbox: Arc::clone(&inbox),
        counters: Arc::clone(&counters),
        sources: Sources {
            depth: cfg.depth.kind,
            intrinsics: cfg.camera.intrinsics,
            camera,
            min_mm: cfg.mesh.min_depth_mm as f32,
            max_mm: cfg.mesh.max_depth_mm as f32,
            poses: cfg.map.poses,
        },
        first_truth: None,
        lockstep: cfg.pipeline.lockstep,
        jobs,
    };
    Ok((stage, MapperHandle { thread: Some(thread), refiner: refiner_thread, counters, latency, sink, inbox }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use endo_core::frame::{Frame, Intrinsics, TrackState};
    use endo_core::stage::Stage;
    use std::sync::atomic::AtomicU64;

    fn keyframe_frame(depth: f32) -> Frame {
        let (w, h) = (64u32, 48u32);
        let mut f = Frame::with_capacity(w, h, 1, true);
        f.raw.set_size(w, h).expect("fits");
        f.pre.set_size(w, h).expect("fits");
        f.truth.valid = true;
        f.truth.intrinsics =
            Intrinsics { fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5, width: w, height: h, distortion: [0.0; 5] };
        f.truth.depth_mm.resize((w * h) as usize, depth);
        f.pose.state = TrackState::Tracking;
        f.pose.keyframe = true;
        f
    }

    #[test]
    fn degenerate_depth_yields_no_chunk_and_no_panic() {
        let mut cfg = Config::default();
        cfg.pipeline.lockstep = true;
        let (mut stage, handle) = mapper(&cfg, 64, 48, 1, 0, None, None).expect("mapper starts");
        let chunks = Arc::new(AtomicU64::new(0));
        let seen = Arc::clone(&chunks);
        handle.set_sink(Box::new(move |_| {
            seen.fetch_add(1, Ordering::Relaxed);
        }));
        for (i, d) in [0.0, f32::NAN, f32::INFINITY, -3.0, 1e9].into_iter().enumerate() {
            let mut f = keyframe_frame(d);
            f.pose.keyframe_id = i as u32;
            stage.process(&mut f).expect("a bad depth map is not a stage failure");
        }
        // A keyframe whose pose is not finite is refused whole, too.
        let mut f = keyframe_frame(50.0);
        f.pose.world_from_camera.translation.vector.x = f64::NAN;
        stage.process(&mut f).expect("no failure");
        drop(stage);
        let state = handle.join().expect("the mapper stops cleanly");
        assert_eq!(state.report.fused, 0);
        assert_eq!(state.report.without_depth, 6);
        assert_eq!(chunks.load(Ordering::Relaxed), 0);
        assert!(state.chunks.is_empty());
        assert_eq!(state.volume.blocks_in_use(), 0);
    }

    #[test]
    fn a_valid_keyframe_is_fused_and_meshed() {
        let mut cfg = Config::default();
        cfg.pipeline.lockstep = true;
        let (mut stage, handle) = mapper(&cfg, 64, 48, 1, 0, None, None).expect("mapper starts");
        let mut f = keyframe_frame(40.0);
        stage.process(&mut f).expect("processed");
        drop(stage);
        let state = handle.join().expect("stops");
        assert_eq!(state.report.fused, 1);
        assert!(state.report.vertices > 100, "{:?}", state.report);
        // A plane at z = 40 mm, seen head-on.
        let m = state.merged_mesh();
        assert!(m.positions.iter().all(|p| (p[2] - 40.0).abs() < 0.3), "vertices off the plane");
    }

    #[test]
    fn in_real_time_fusion_waits_while_the_tracker_is_slow() {
        use endo_core::priority::TrackLoad;
        use std::time::{Duration, Instant};
        let cfg = Config::default();
        assert!(!cfg.pipeline.lockstep && cfg.map.yield_above_track_ms == 30.0);
        let load = Arc::new(TrackLoad::default());
        load.record(Duration::from_millis(50));
        let (mut stage, handle) = mapper(&cfg, 64, 48, 1, 0, Some(Arc::clone(&load)), None).expect("mapper starts");
        let counters = handle.counters();
        let handed = Instant::now();
        stage.process(&mut keyframe_frame(40.0)).expect("handed over");
        std::thread::sleep(Duration::from_millis(150));
        assert_eq!(counters.fused.load(Ordering::Relaxed), 0, "nothing fused while tracking is slow");
        // Tracking speeds up: the running mean falls below 30 ms within a few frames.
        for _ in 0..8 {
            load.record(Duration::from_millis(5));
        }
        let sped_up = Instant::now();
        while counters.fused.load(Ordering::Relaxed) == 0 && sped_up.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(5));
        }
        let window_ms = handed.elapsed().as_secs_f64() * 1e3;
        drop(stage);
        let state = handle.join().expect("stops");
        assert_eq!(state.report.fused, 1);
        assert_eq!(state.report.yielded, 1);
        // The wait is counted, and lies inside the window the test watched. Its length has
        // no lower bound worth asserting: on a loaded machine the worker may take the
        // keyframe late in the 150 ms, and nothing fused in them is what matters.
        let waited = state.report.yielded_ms;
        assert!(waited > 0.0 && waited <= window_ms + 1.0, "waited {waited} ms in a {window_ms} ms window");

        // In lockstep, or with the level at 0, fusion never waits.
        for (lockstep, level) in [(true, 30.0), (false, 0.0)] {
            let mut cfg = Config::default();
            cfg.pipeline.lockstep = lockstep;
            cfg.map.yield_above_track_ms = level;
            let (mut stage, handle) = mapper(&cfg, 64, 48, 1, 0, Some(Arc::clone(&load)), None).expect("starts");
            load.record(Duration::from_secs(10));
            stage.process(&mut keyframe_frame(40.0)).expect("handed over");
            drop(stage);
            let state = handle.join().expect("stops");
            assert_eq!((state.report.fused, state.report.yielded), (1, 0), "lockstep {lockstep}, level {level}");
        }
    }

    /// A refiner that paints every texture one colour, optionally slowly, and counts resets.
    struct Paint {
        colour: [u8; 3],
        delay: Duration,
        resets: Arc<AtomicU64>,
    }
    impl TextureRefiner for Paint {
        fn describe(&self) -> String {
            "paint x2".into()
        }
        fn scale(&self) -> u32 {
            2
        }
        fn refine(&mut self, rgb: &[u8], w: u32, h: u32, out: &mut [u8]) -> Result<(), String> {
            std::thread::sleep(self.delay);
            if rgb.len() != (w * h * 3) as usize || out.len() != rgb.len() * 4 {
                return Err(format!("sizes: {} in, {} out for {w}x{h}", rgb.len(), out.len()));
            }
            out.chunks_exact_mut(3).for_each(|p| p.copy_from_slice(&self.colour));
            Ok(())
        }
        fn reset(&mut self) {
            self.resets.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn paint(delay_ms: u64) -> (Box<dyn TextureRefiner>, Arc<AtomicU64>) {
        let resets = Arc::new(AtomicU64::new(0));
        let r = Paint { colour: [200, 30, 10], delay: Duration::from_millis(delay_ms), resets: Arc::clone(&resets) };
        (Box::new(r), resets)
    }

    #[test]
    fn a_refined_texture_recolours_the_keyframe_chunks_as_new_versions() {
        let mut cfg = Config::default();
        cfg.pipeline.lockstep = true;
        let (refiner, resets) = paint(0);
        let (mut stage, handle) = mapper(&cfg, 64, 48, 2, 0, None, Some(refiner)).expect("mapper starts");
        let versions = Arc::new(Mutex::new(HashMap::<ChunkId, Vec<u32>>::new()));
        let seen = Arc::clone(&versions);
        handle.set_sink(Box::new(move |u| {
            if let Ok(mut v) = seen.lock() {
                v.entry(u.id).or_default().push(u.version);
            }
        }));
        // Segments 0, 0, 1: the refiner's state is reset once, at the new segment.
        for (i, segment) in [0u32, 0, 1].into_iter().enumerate() {
            let mut f = keyframe_frame(40.0);
            f.stamp.seq = 10 * i as u64;
            f.pose.keyframe_id = i as u32;
            f.pose.segment = segment;
            f.pre.as_bytes_mut().fill(90);
            stage.process(&mut f).expect("processed");
        }
        drop(stage);
        let state = handle.join().expect("stops");
        let r = state.report.refiner.clone().expect("a refiner report");
        assert_eq!((r.queued, r.applied, r.skipped, r.failed), (3, 3, 0, 0), "{r:?}");
        assert_eq!(r.compute_ms.count, 3);
        assert_eq!(resets.load(Ordering::Relaxed), 1);
        // Every vertex now carries the refined colour, none the plain grey.
        let m = state.merged_mesh();
        assert!(!m.colours.is_empty());
        assert!(m.colours.iter().all(|c| *c == [200, 30, 10]), "{:?}", &m.colours[..4]);
        // Each chunk was emitted with the plain texture first, then again, in order.
        let v = versions.lock().expect("versions");
        assert!(!v.is_empty());
        for (id, list) in v.iter() {
            assert!(list.len() >= 2, "{id:?}: {list:?}");
            assert!(list.windows(2).all(|w| w[1] == w[0] + 1), "{id:?}: {list:?}");
        }
        assert!(state.keyframes.held().all(|(_, k)| k.enhanced && k.texture.width() == 128));
        assert!(state.report.to_string().contains("paint x2: 3 textures refined of 3 queued"), "{}", state.report);
    }

    #[test]
    fn in_real_time_a_slow_refiner_never_holds_the_stage_and_every_texture_is_accounted_for() {
        let mut cfg = Config::default();
        cfg.enhancer.queue = 1;
        cfg.map.yield_above_track_ms = 0.0;
        let (refiner, _) = paint(400);
        let (mut stage, handle) = mapper(&cfg, 64, 48, 2, 0, None, Some(refiner)).expect("mapper starts");
        let counters = handle.counters();
        for i in 0..8u64 {
            let mut f = keyframe_frame(40.0);
            f.stamp.seq = i;
            f.pose.keyframe_id = i as u32;
            stage.process(&mut f).expect("processed");
        }
        // The stage handed all eight over while the refiner was still on its first: the queue
        // of one gave up the older ones.
        assert_eq!(counters.sr_queued.load(Ordering::Relaxed), 8);
        assert!(counters.sr_skipped.load(Ordering::Relaxed) >= 3, "{counters}");
        drop(stage);
        let state = handle.join().expect("stops");
        let r = state.report.refiner.expect("report");
        assert!(r.applied >= 1, "{r:?}");
        assert_eq!(r.applied + r.unused + r.skipped + r.failed, r.queued, "nothing unaccounted: {r:?}");
    }

    #[test]
    fn a_failing_refiner_leaves_the_plain_texture_and_is_counted() {
        let mut cfg = Config::default();
        cfg.pipeline.lockstep = true;
        struct Fails;
        impl TextureRefiner for Fails {
            fn describe(&self) -> String {
                "fails".into()
            }
            fn scale(&self) -> u32 {
                2
            }
            fn refine(&mut self, _: &[u8], _: u32, _: u32, _: &mut [u8]) -> Result<(), String> {
                Err("no".into())
            }
            fn reset(&mut self) {}
        }
        let (mut stage, handle) = mapper(&cfg, 64, 48, 2, 0, None, Some(Box::new(Fails))).expect("starts");
        let mut f = keyframe_frame(40.0);
        f.pre.as_bytes_mut().fill(90);
        stage.process(&mut f).expect("processed");
        drop(stage);
        let state = handle.join().expect("stops");
        let r = state.report.refiner.clone().expect("report");
        assert_eq!((r.queued, r.applied, r.failed), (1, 0, 1), "{r:?}");
        assert!(state.merged_mesh().colours.iter().all(|c| *c == [90, 90, 90]));
    }
}
