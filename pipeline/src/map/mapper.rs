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

use super::keyframes::{Keyframe, KeyframeMap};
use super::volume::{ChunkId, ChunkScratch, Mesh, Volume, VolumeParams, chunk_bounds};
use super::{TextureMapping, sample_texture};
use crate::frame::Frame;
use crate::odometry::CameraModel;
use crate::stage::{Stage, StageError};
use config::{Config, DepthKind, IntrinsicsSource, MapPoses, MeshColour};
use crossbeam_queue::ArrayQueue;
use crossbeam_utils::sync::{Parker, Unparker};
use hdrhistogram::Histogram;
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A new version of one chunk, handed to the chunk sink in the mapper thread.
#[derive(Debug, Clone, Copy)]
pub struct ChunkUpdate<'a> {
    /// Stable id.
    pub id: ChunkId,
    /// Version, from 1, incremented on every re-mesh.
    pub version: u32,
    /// The keyframe whose fusion produced it.
    pub keyframe_id: u32,
    /// That keyframe's frame sequence number.
    pub seq: u64,
    /// That keyframe's capture time.
    pub t_capture: Instant,
    /// That keyframe's source clock, seconds.
    pub t_source_s: f64,
    /// The chunk's mesh; empty when the chunk was removed (its blocks were evicted).
    pub mesh: &'a Mesh,
}

/// Receives chunk updates in the mapper thread; it must return quickly (queue, don't send).
pub type ChunkSink = Box<dyn FnMut(&ChunkUpdate<'_>) + Send>;

/// Counters of the map, shared with the status line.
#[derive(Debug, Default)]
pub struct MapCounters {
    /// Keyframes the stage handed to the mapper.
    pub handed_over: AtomicU64,
    /// Keyframes replaced in the inbox by a newer one before the mapper took them.
    pub skipped: AtomicU64,
    /// Keyframes without usable depth or pose (nothing fused).
    pub without_depth: AtomicU64,
    /// Keyframes fused.
    pub fused: AtomicU64,
    /// Keyframes in the map now.
    pub keyframes: AtomicU64,
    /// Keyframes evicted as redundant.
    pub evicted_redundant: AtomicU64,
    /// Keyframes evicted as the oldest.
    pub evicted_oldest: AtomicU64,
    /// Voxel blocks in use now.
    pub blocks: AtomicU64,
    /// Voxel blocks evicted.
    pub blocks_evicted: AtomicU64,
    /// Voxel blocks refused (the budget was full of blocks the same keyframe needed).
    pub blocks_refused: AtomicU64,
    /// Chunk versions emitted (removals included).
    pub chunks_emitted: AtomicU64,
    /// Chunks with a mesh now.
    pub chunks: AtomicU64,
    /// Vertices over all chunks now.
    pub vertices: AtomicU64,
    /// Triangles over all chunks now.
    pub faces: AtomicU64,
}

/// Latency histograms of the mapper, in microseconds.
#[derive(Debug)]
pub struct MapLatency {
    /// Fusing one keyframe's depth into the TSDF alone.
    pub integrate_us: Histogram<u64>,
    /// From the mapper taking a keyframe to its last chunk emitted.
    pub fuse_to_chunks_us: Histogram<u64>,
    /// From the stage handing the keyframe over to its last chunk emitted (inbox wait included).
    pub handover_to_chunks_us: Histogram<u64>,
    /// From capture to the last chunk emitted (everything before, SR included).
    pub capture_to_chunks_us: Histogram<u64>,
}

impl Default for MapLatency {
    fn default() -> Self {
        let h = || Histogram::new_with_bounds(1, 600_000_000, 3).unwrap_or_else(|_| unreachable!("valid bounds"));
        Self { integrate_us: h(), fuse_to_chunks_us: h(), handover_to_chunks_us: h(), capture_to_chunks_us: h() }
    }
}

/// The percentiles of one histogram, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LatencyMs {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl LatencyMs {
    fn of(h: &Histogram<u64>) -> Self {
        let ms = |v: u64| v as f64 / 1000.0;
        Self { count: h.len(), p50: ms(h.value_at_quantile(0.5)), p99: ms(h.value_at_quantile(0.99)), max: ms(h.max()) }
    }
}

/// The map's figures at the end of a run.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct MapReport {
    /// Keyframes handed to the mapper.
    pub handed_over: u64,
    /// Keyframes skipped in the inbox.
    pub skipped: u64,
    /// Keyframes without usable depth.
    pub without_depth: u64,
    /// Keyframes fused.
    pub fused: u64,
    /// Keyframes held at the end.
    pub keyframes: u64,
    /// Map capacity.
    pub capacity: usize,
    /// Keyframes evicted as redundant.
    pub evicted_redundant: u64,
    /// Keyframes evicted as the oldest.
    pub evicted_oldest: u64,
    /// Blocks in use at the end.
    pub blocks: u64,
    /// Block budget.
    pub max_blocks: usize,
    /// Blocks evicted.
    pub blocks_evicted: u64,
    /// Blocks refused.
    pub blocks_refused: u64,
    /// Chunk versions emitted.
    pub chunks_emitted: u64,
    /// Chunks with a mesh at the end.
    pub chunks: u64,
    /// Vertices at the end.
    pub vertices: u64,
    /// Triangles at the end.
    pub faces: u64,
    /// Memory bound of the keyframe map, MiB.
    pub keyframe_memory_mib: f64,
    /// Memory bound of the volume, MiB.
    pub volume_memory_mib: f64,
    /// Fusing one keyframe into the TSDF (part of `fuse_to_chunks_ms`).
    pub integrate_ms: LatencyMs,
    /// Mapper taking a keyframe → last chunk emitted.
    pub fuse_to_chunks_ms: LatencyMs,
    /// Stage handing over → last chunk emitted.
    pub handover_to_chunks_ms: LatencyMs,
    /// Capture → last chunk emitted.
    pub capture_to_chunks_ms: LatencyMs,
}

struct Inbox {
    queue: ArrayQueue<Box<Keyframe>>,
    free: ArrayQueue<Box<Keyframe>>,
    closed: AtomicBool,
    mapper_done: AtomicBool,
    wake: Unparker,
}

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
        self.thread.take()?.join().ok()
    }
}

impl Drop for MapperHandle {
    fn drop(&mut self) {
        self.inbox.closed.store(true, Ordering::Release);
        self.inbox.wake.unpark();
    }
}

/// How the stage finds a keyframe's depth and lens.
#[derive(Debug, Clone, Copy)]
struct Sources {
    depth: DepthKind,
    intrinsics: IntrinsicsSource,
    camera: CameraModel,
    min_mm: f32,
    max_mm: f32,
    poses: MapPoses,
}

/// The `map` stage: hands keyframes to the mapper.
pub struct MapStage {
    inbox: Arc<Inbox>,
    counters: Arc<MapCounters>,
    sources: Sources,
    lockstep: bool,
    /// The first frame's true pose (the world of `map.poses = "truth"`).
    first_truth: Option<nalgebra::Isometry3<f64>>,
}

impl Drop for MapStage {
    fn drop(&mut self) {
        self.inbox.closed.store(true, Ordering::Release);
        self.inbox.wake.unpark();
    }
}

/// Builds the map stage and starts its mapper thread, for raw frames up to `max_w × max_h`,
/// textures enhanced up to `max_scale` and depth maps up to `depth_px` values.
pub fn mapper(
    cfg: &Config,
    max_w: u32,
    max_h: u32,
    max_scale: u32,
    depth_px: usize,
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
        scratch: ChunkScratch::default(),
        mesh: Mesh::default(),
        dirty: Vec::with_capacity(1024),
    };
    let thread = std::thread::Builder::new().name("mapper".into()).spawn(move || worker.run(parker))?;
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
    };
    Ok((stage, MapperHandle { thread: Some(thread), counters, latency, sink, inbox }))
}

/// Fills `kf` from `frame`; false when the frame has no usable depth, lens or texture.
fn fill(kf: &mut Keyframe, frame: &Frame, s: &Sources, first_truth: Option<&nalgebra::Isometry3<f64>>) -> bool {
    let (rw, rh) = (frame.raw.width(), frame.raw.height());
    let camera = match s.intrinsics {
        IntrinsicsSource::Source if frame.truth.valid => CameraModel::pinhole(&frame.truth.intrinsics),
        IntrinsicsSource::Source => return false,
        IntrinsicsSource::Config => s.camera,
    };
    let (src, dw, dh): (&[f32], u32, u32) = match s.depth {
        DepthKind::Truth if frame.truth.valid => (&frame.truth.depth_mm, rw, rh),
        DepthKind::Model if frame.depth.valid => (&frame.depth.mm, frame.depth.width, frame.depth.height),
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
    kf.depth.clear();
    // Invalid values (NaN, negative, out of range) become 0 here, once.
    kf.depth.extend(src[..n].iter().map(|&d| if d.is_finite() && d >= s.min_mm && d <= s.max_mm { d } else { 0.0 }));
    kf.depth_width = dw;
    kf.depth_height = dh;
    kf.id = frame.pose.keyframe_id;
    kf.seq = frame.seq;
    kf.t_capture = frame.t_capture;
    kf.t_source_s = frame.t_source_s;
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

    fn process(&mut self, frame: &mut Frame) -> Result<(), StageError> {
        if self.first_truth.is_none() && frame.truth.valid {
            self.first_truth = Some(frame.truth.world_from_camera);
        }
        if !(frame.pose.keyframe && frame.pose.has_pose()) {
            return Ok(());
        }
        let err = |reason: &str| StageError::Frame { stage: "map", seq: frame.seq, reason: reason.into() };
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
        Ok(())
    }
}

struct Worker {
    inbox: Arc<Inbox>,
    counters: Arc<MapCounters>,
    latency: Arc<Mutex<MapLatency>>,
    sink: Arc<Mutex<Option<ChunkSink>>>,
    volume: Volume,
    keyframes: KeyframeMap,
    chunks: HashMap<ChunkId, ChunkEntry>,
    colour: MeshColour,
    scratch: ChunkScratch,
    mesh: Mesh,
    dirty: Vec<ChunkId>,
}

impl Worker {
    fn run(mut self, parker: Parker) -> MapState {
        // Tells the map stage the mapper is gone however this thread ends, so a stage waiting
        // in lockstep mode for a buffer reports an error instead of waiting for ever.
        struct Done(Arc<Inbox>);
        impl Drop for Done {
            fn drop(&mut self) {
                self.0.mapper_done.store(true, Ordering::Release);
            }
        }
        let _done = Done(Arc::clone(&self.inbox));
        loop {
            match self.inbox.queue.pop() {
                Some(kf) => {
                    self.process(&kf);
                    let _ = self.inbox.free.push(kf);
                }
                None if self.inbox.closed.load(Ordering::Acquire) => {
                    if self.inbox.queue.is_empty() {
                        break;
                    }
                }
                None => parker.park_timeout(Duration::from_millis(50)),
            }
        }
        let report = self.report();
        MapState { volume: self.volume, keyframes: self.keyframes, chunks: self.chunks, report }
    }

    fn report(&self) -> MapReport {
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let (integ, f, h, cap) = self.latency.lock().map_or_else(
            |_| Default::default(),
            |l| {
                (
                    LatencyMs::of(&l.integrate_us),
                    LatencyMs::of(&l.fuse_to_chunks_us),
                    LatencyMs::of(&l.handover_to_chunks_us),
                    LatencyMs::of(&l.capture_to_chunks_us),
                )
            },
        );
        MapReport {
            handed_over: get(&c.handed_over),
            skipped: get(&c.skipped),
            without_depth: get(&c.without_depth),
            fused: get(&c.fused),
            keyframes: get(&c.keyframes),
            capacity: self.keyframes.capacity(),
            evicted_redundant: get(&c.evicted_redundant),
            evicted_oldest: get(&c.evicted_oldest),
            blocks: get(&c.blocks),
            max_blocks: self.volume.params().max_blocks,
            blocks_evicted: get(&c.blocks_evicted),
            blocks_refused: get(&c.blocks_refused),
            chunks_emitted: get(&c.chunks_emitted),
            chunks: get(&c.chunks),
            vertices: get(&c.vertices),
            faces: get(&c.faces),
            keyframe_memory_mib: self.keyframes.memory_bound_bytes() as f64 / (1 << 20) as f64,
            volume_memory_mib: self.volume.memory_bytes() as f64 / (1 << 20) as f64,
            integrate_ms: integ,
            fuse_to_chunks_ms: f,
            handover_to_chunks_ms: h,
            capture_to_chunks_ms: cap,
        }
    }

    fn process(&mut self, kf: &Keyframe) {
        let t0 = Instant::now();
        let stats = self.volume.integrate(&kf.view());
        let t_integrated = Instant::now();
        if stats.pixels == 0 {
            self.counters.without_depth.fetch_add(1, Ordering::Relaxed);
            return;
        }
        self.counters.fused.fetch_add(1, Ordering::Relaxed);
        match self.keyframes.insert(kf) {
            Ok(ins) => {
                if let Some((slot, _, _)) = ins.evicted {
                    // Chunks coloured from the evicted keyframe take colour from the others.
                    let bit = 1u128 << slot;
                    for (id, e) in &self.chunks {
                        if e.colour_slots & bit != 0 {
                            self.volume.mark_dirty(*id);
                        }
                    }
                }
            }
            Err(e) => tracing::warn!(keyframe = kf.id, "keyframe not kept in the map: {e}"),
        }
        let mut dirty = std::mem::take(&mut self.dirty);
        self.volume.take_dirty(&mut dirty);
        let mut sink = self.sink.lock().ok();
        for &id in &dirty {
            self.volume.mesh_chunk(id, &mut self.scratch, &mut self.mesh);
            let slots = if self.colour == MeshColour::Keyframes && !self.mesh.positions.is_empty() {
                colour_from_keyframes(&mut self.mesh, &self.keyframes, id, self.volume.params().voxel_mm)
            } else {
                0
            };
            let existed = self.chunks.contains_key(&id);
            if self.mesh.indices.is_empty() && !existed {
                continue;
            }
            let entry = self.chunks.entry(id).or_default();
            std::mem::swap(&mut entry.mesh, &mut self.mesh);
            entry.version += 1;
            entry.keyframe_id = kf.id;
            entry.t_source_s = kf.t_source_s;
            entry.colour_slots = slots;
            if let Some(Some(s)) = sink.as_deref_mut() {
                s(&ChunkUpdate {
                    id,
                    version: entry.version,
                    keyframe_id: kf.id,
                    seq: kf.seq,
                    t_capture: kf.t_capture,
                    t_source_s: kf.t_source_s,
                    mesh: &entry.mesh,
                });
            }
            self.counters.chunks_emitted.fetch_add(1, Ordering::Relaxed);
            if entry.mesh.indices.is_empty() {
                self.chunks.remove(&id);
            }
        }
        drop(sink);
        self.dirty = dirty;
        let now = Instant::now();
        let handed = Some(kf.handed_over);
        if let Ok(mut l) = self.latency.lock() {
            let us = |d: Duration| (d.as_micros() as u64).max(1);
            let _ = l.integrate_us.record(us(t_integrated - t0));
            let _ = l.fuse_to_chunks_us.record(us(now - t0));
            if let Some(h) = handed {
                let _ = l.handover_to_chunks_us.record(us(now.saturating_duration_since(h)));
            }
            let _ = l.capture_to_chunks_us.record(us(now.saturating_duration_since(kf.t_capture)));
        }
        let c = &self.counters;
        c.keyframes.store(self.keyframes.len() as u64, Ordering::Relaxed);
        c.evicted_redundant.store(self.keyframes.evicted_redundant, Ordering::Relaxed);
        c.evicted_oldest.store(self.keyframes.evicted_oldest, Ordering::Relaxed);
        c.blocks.store(self.volume.blocks_in_use() as u64, Ordering::Relaxed);
        c.blocks_evicted.store(self.volume.evicted_total(), Ordering::Relaxed);
        c.blocks_refused.store(self.volume.refused_total(), Ordering::Relaxed);
        c.chunks.store(self.chunks.len() as u64, Ordering::Relaxed);
        let (v, f) = self.chunks.values().fold((0, 0), |(v, f), e| (v + e.mesh.positions.len(), f + e.mesh.faces()));
        c.vertices.store(v as u64, Ordering::Relaxed);
        c.faces.store(f as u64, Ordering::Relaxed);
    }
}

/// Colours each vertex from the held keyframe that sees it best (most frontal, nearest),
/// sampling its texture at the vertex's exact projection; vertices no keyframe sees keep the
/// voxel colour. Returns the set of keyframe slots used, as bits.
pub fn colour_from_keyframes(mesh: &mut Mesh, map: &KeyframeMap, id: ChunkId, voxel_mm: f32) -> u128 {
    let (lo, hi) = chunk_bounds(id, voxel_mm);
    let centre = Point3::new((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0);
    let radius = 0.5 * ((hi[0] - lo[0]).powi(2) * 3.0).sqrt();
    // Keyframes whose view can reach the chunk at all.
    let mut cand = [(0usize, None::<&Keyframe>); config::MAX_KEYFRAMES + 1];
    let mut n = 0;
    for (slot, k) in map.held() {
        if k.to_camera(&centre).z + radius > 0.0 && n < cand.len() {
            cand[n] = (slot, Some(k));
            n += 1;
        }
    }
    let mut used = 0u128;
    for i in 0..mesh.positions.len() {
        let p = Point3::from(mesh.positions[i]);
        let nrm = Vector3::from(mesh.normals[i]);
        let mut best: Option<(f32, usize, [u8; 3])> = None;
        for &(slot, k) in &cand[..n] {
            let Some(k) = k else { continue };
            let Some((u, v, z)) = k.sees(&p) else {
                continue;
            };
            let cam = Point3::from(k.world_from_camera.translation.vector.cast::<f32>());
            let to_cam = (cam - p).normalize();
            let cos = nrm.dot(&to_cam);
            if cos < 0.2 {
                continue;
            }
            let score = cos / z;
            if best.is_some_and(|(b, _, _)| b >= score) {
                continue;
            }
            if let Some(c) = sample_texture(&k.texture, &k.mapping, u, v) {
                best = Some((score, slot, c));
            }
        }
        if let Some((_, slot, c)) = best {
            mesh.colours[i] = c;
            used |= 1u128 << (slot % 128);
        }
    }
    used
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{Intrinsics, TrackState};

    fn keyframe_frame(depth: f32) -> Frame {
        let (w, h) = (64u32, 48u32);
        let mut f = Frame::with_capacity(w, h, 1, true);
        f.raw.set_size(w, h).expect("fits");
        f.pre.set_size(w, h).expect("fits");
        f.truth.valid = true;
        f.truth.intrinsics = Intrinsics { fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5, width: w, height: h };
        f.truth.depth_mm.resize((w * h) as usize, depth);
        f.pose.state = TrackState::Tracking;
        f.pose.keyframe = true;
        f
    }

    #[test]
    fn degenerate_depth_yields_no_chunk_and_no_panic() {
        let mut cfg = Config::default();
        cfg.pipeline.lockstep = true;
        let (mut stage, handle) = mapper(&cfg, 64, 48, 1, 0).expect("mapper starts");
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
        let (mut stage, handle) = mapper(&cfg, 64, 48, 1, 0).expect("mapper starts");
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
}
