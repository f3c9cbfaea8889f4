//! The mapper thread: fusion into the volume, the keyframe map, re-meshing of the chunks that
//! changed, and vertex colours from the keyframe that sees each vertex best.

use super::inbox::Inbox;
use super::refine::{Job, Jobs};
use super::{
    ChunkEntry, ChunkSink, ChunkUpdate, LatencyMs, MapCounters, MapLatency, MapReport, MapState, RefinerReport,
};
use crate::atlas::{self, AtlasParams, AtlasScratch};
use crate::keyframes::{Keyframe, KeyframeMap};
use crate::sample_texture;
use crate::volume::{ChunkId, ChunkScratch, Mesh, Volume, chunk_bounds};
use config::MeshColour;
use crossbeam_utils::sync::Parker;
use endo_core::frame::Stamp;
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub(crate) struct Worker {
    pub(crate) inbox: Arc<Inbox>,
    pub(crate) counters: Arc<MapCounters>,
    pub(crate) latency: Arc<Mutex<MapLatency>>,
    pub(crate) sink: Arc<Mutex<Option<ChunkSink>>>,
    pub(crate) volume: Volume,
    pub(crate) keyframes: KeyframeMap,
    pub(crate) chunks: HashMap<ChunkId, ChunkEntry>,
    pub(crate) colour: MeshColour,
    /// Texture atlases, when `mesh.texture = "atlas"` (and colours come from keyframes).
    pub(crate) atlas: Option<AtlasParams>,
    pub(crate) atlas_scratch: AtlasScratch,
    /// Per vertex of the chunk being coloured: the slot of the keyframe that coloured it.
    pub(crate) best: Vec<u16>,
    /// Chunks waiting for their atlas, oldest first.
    pub(crate) atlas_queue: std::collections::VecDeque<ChunkId>,
    pub(crate) scratch: ChunkScratch,
    pub(crate) mesh: Mesh,
    pub(crate) dirty: Vec<ChunkId>,
    /// In real time: the tracker's load and the level above which fusion waits.
    pub(crate) yield_to: Option<(Arc<endo_core::priority::TrackLoad>, Duration)>,
    /// The texture refiner's jobs, when one runs.
    pub(crate) jobs: Option<Arc<Jobs>>,
    /// Refined textures whose keyframe the mapper has not taken yet.
    #[expect(clippy::vec_box, reason = "the boxes go back to the free queue as they came")]
    pub(crate) pending: Vec<Box<Job>>,
    /// Sequence number of the last keyframe taken from the inbox.
    pub(crate) last_seq: Option<u64>,
    /// What the refiner is, when one runs.
    pub(crate) refiner_name: Option<String>,
}

/// The longest one keyframe's fusion waits for the tracker.
const MAX_YIELD: Duration = Duration::from_secs(1);

impl Worker {
    pub(crate) fn run(mut self, parker: Parker) -> MapState {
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
            self.take_refined();
            match self.inbox.queue.pop() {
                Some(kf) => {
                    self.yield_to_tracking();
                    self.process(&kf);
                    self.last_seq = Some(kf.stamp.seq);
                    let _ = self.inbox.free.push(kf);
                    self.apply_pending();
                    // At least one atlas per keyframe, so that atlases progress when
                    // keyframes come faster than the mapper takes them.
                    self.texture_next();
                }
                None if self.inbox.closed.load(Ordering::Acquire) => {
                    if !self.inbox.queue.is_empty() || self.texture_next() {
                        continue;
                    }
                    // No keyframe can come any more: the refiner finishes what it holds.
                    match &self.jobs {
                        Some(j) if !j.refiner_done.load(Ordering::Acquire) => {
                            j.closed.store(true, Ordering::Release);
                            j.wake_refiner.unpark();
                            parker.park_timeout(Duration::from_millis(20));
                        }
                        _ => {
                            self.take_refined();
                            break;
                        }
                    }
                }
                None => {
                    if !self.texture_next() {
                        parker.park_timeout(Duration::from_millis(50));
                    }
                }
            }
        }
        for job in std::mem::take(&mut self.pending) {
            self.counters.sr_unused.fetch_add(1, Ordering::Relaxed);
            self.free_job(job);
        }
        let report = self.report();
        MapState { volume: self.volume, keyframes: self.keyframes, chunks: self.chunks, report }
    }

    /// Waits (at most [`MAX_YIELD`]) while the tracker's recent time per frame is above the
    /// configured level, so that fusion does not take the cores frames need; counted.
    fn yield_to_tracking(&self) {
        let Some((load, above)) = &self.yield_to else { return };
        let start = Instant::now();
        let mut waited = false;
        while load.recent() > *above && start.elapsed() < MAX_YIELD && !self.inbox.closed.load(Ordering::Acquire) {
            waited = true;
            std::thread::sleep(Duration::from_millis(5));
        }
        if waited {
            self.counters.yielded.fetch_add(1, Ordering::Relaxed);
            self.counters.yielded_us.fetch_add(start.elapsed().as_micros() as u64, Ordering::Relaxed);
        }
    }

    /// Atlas texels per mm² over the textured triangles of every chunk held (area-weighted).
    fn texels_per_mm2(&self) -> f64 {
        let (mut texels, mut mm2) = (0.0, 0.0);
        for e in self.chunks.values() {
            let Some(t) = e.mesh.texture.as_deref() else { continue };
            let Some(d) = t.texels_per_mm2(&e.mesh) else { continue };
            let area = t.textured_area_mm2(&e.mesh);
            texels += d * area;
            mm2 += area;
        }
        if mm2 > 0.0 { texels / mm2 } else { 0.0 }
    }

    fn report(&self) -> MapReport {
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let (integ, f, h, cap, sr, sr_cap, atlas_ms, atlas_cap) = self.latency.lock().map_or_else(
            |_| Default::default(),
            |l| {
                (
                    LatencyMs::of(&l.integrate_us),
                    LatencyMs::of(&l.fuse_to_chunks_us),
                    LatencyMs::of(&l.handover_to_chunks_us),
                    LatencyMs::of(&l.capture_to_chunks_us),
                    LatencyMs::of(&l.sr_compute_us),
                    LatencyMs::of(&l.sr_capture_to_chunks_us),
                    LatencyMs::of(&l.atlas_us),
                    LatencyMs::of(&l.capture_to_atlas_us),
                )
            },
        );
        let refiner = self.refiner_name.as_ref().map(|name| RefinerReport {
            name: name.clone(),
            queued: get(&c.sr_queued),
            skipped: get(&c.sr_skipped),
            applied: get(&c.sr_applied),
            unused: get(&c.sr_unused),
            failed: get(&c.sr_failed),
            compute_ms: sr,
            capture_to_chunks_ms: sr_cap,
        });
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
            yielded: get(&c.yielded),
            yielded_ms: get(&c.yielded_us) as f64 / 1e3,
            textured_faces: get(&c.textured_faces),
            atlas_bytes: get(&c.atlas_bytes),
            atlas_texels_per_mm2: self.texels_per_mm2(),
            atlas_ms,
            capture_to_atlas_ms: atlas_cap,
            atlases: get(&c.atlases),
            atlas_failed: get(&c.atlas_failed),
            refiner,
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
                    let bit = 1u128 << (slot % 128);
                    for (id, e) in &self.chunks {
                        if e.colour_slots & bit != 0 {
                            self.volume.mark_dirty(*id);
                        }
                    }
                }
            }
            Err(e) => tracing::warn!(keyframe = kf.id, "keyframe not kept in the map: {e}"),
        }
        self.emit_dirty(kf.id, kf.stamp);
        let now = Instant::now();
        let handed = Some(kf.handed_over);
        if let Ok(mut l) = self.latency.lock() {
            let us = |d: Duration| (d.as_micros() as u64).max(1);
            let _ = l.integrate_us.record(us(t_integrated - t0));
            let _ = l.fuse_to_chunks_us.record(us(now - t0));
            if let Some(h) = handed {
                let _ = l.handover_to_chunks_us.record(us(now.saturating_duration_since(h)));
            }
            let _ = l.capture_to_chunks_us.record(us(now.saturating_duration_since(kf.stamp.t_capture)));
        }
        self.store_counters();
    }

    /// Re-meshes the chunks marked dirty and hands every new version to the sink, as the work
    /// of keyframe `keyframe_id`.
    fn emit_dirty(&mut self, keyframe_id: u32, stamp: Stamp) {
        let mut dirty = std::mem::take(&mut self.dirty);
        self.volume.take_dirty(&mut dirty);
        let mut sink = self.sink.lock().ok();
        for &id in &dirty {
            self.volume.mesh_chunk(id, &mut self.scratch, &mut self.mesh);
            let slots = if self.colour == MeshColour::Keyframes && !self.mesh.positions.is_empty() {
                colour_from_keyframes(
                    &mut self.mesh,
                    &self.keyframes,
                    id,
                    self.volume.params().voxel_mm,
                    &mut self.best,
                )
            } else {
                0
            };
            let existed = self.chunks.contains_key(&id);
            if self.mesh.indices.is_empty() && !existed {
                continue;
            }
            let entry = self.chunks.entry(id).or_default();
            std::mem::swap(&mut entry.mesh, &mut self.mesh);
            entry.keyframe_id = keyframe_id;
            entry.t_source_s = stamp.t_source_s;
            entry.colour_slots = slots;
            entry.stamp = Some(stamp);
            // The atlas follows once this keyframe's chunks are all out (see `texture_next`).
            let due = self.atlas.is_some() && slots != 0 && !entry.mesh.indices.is_empty();
            if due {
                std::mem::swap(&mut entry.best, &mut self.best);
                if !entry.atlas_due {
                    self.atlas_queue.push_back(id);
                }
            }
            entry.atlas_due = due;
            // A chunk whose subscribers see a texture keeps showing it until the new atlas is
            // ready (rather than falling back to vertex colours for a moment); a new chunk, or
            // one without an atlas, goes out now.
            entry.held = due && entry.shown_textured;
            if !entry.held {
                entry.version += 1;
                entry.shown_textured = false;
                if let Some(Some(s)) = sink.as_deref_mut() {
                    s(&ChunkUpdate { id, version: entry.version, keyframe_id, stamp, mesh: &entry.mesh });
                }
                self.counters.chunks_emitted.fetch_add(1, Ordering::Relaxed);
            }
            if entry.mesh.indices.is_empty() {
                self.chunks.remove(&id);
            }
        }
        drop(sink);
        self.dirty = dirty;
    }

    /// Builds the texture atlas of the next chunk waiting for one and emits the chunk with it
    /// (one version up); false when none waits. A chunk meshed again before its turn waits
    /// once, for its newest mesh.
    fn texture_next(&mut self) -> bool {
        let Some(params) = self.atlas else { return false };
        while let Some(id) = self.atlas_queue.pop_front() {
            let Some(entry) = self.chunks.get_mut(&id) else { continue };
            if !entry.atlas_due {
                continue;
            }
            entry.atlas_due = false;
            let t0 = Instant::now();
            let built = atlas::build(&entry.mesh, &entry.best, &self.keyframes, &params, &mut self.atlas_scratch);
            let us = |d: Duration| (d.as_micros() as u64).max(1);
            let stamp = entry.stamp.unwrap_or_else(Stamp::now);
            let textured = match built {
                Ok(t) => t.map(|t| entry.mesh.texture = Some(Box::new(t))).is_some(),
                Err(e) => {
                    // The chunk keeps its vertex colours; counted and logged.
                    self.counters.atlas_failed.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(chunk = %id, "cannot build the chunk's texture atlas: {e}");
                    false
                }
            };
            // Emitted with its atlas, or, when it was held back for one that did not come,
            // with vertex colours.
            if textured || entry.held {
                entry.version += 1;
                entry.shown_textured = textured;
                entry.held = false;
                if let Ok(mut sink) = self.sink.lock()
                    && let Some(s) = sink.as_mut()
                {
                    s(&ChunkUpdate {
                        id,
                        version: entry.version,
                        keyframe_id: entry.keyframe_id,
                        stamp,
                        mesh: &entry.mesh,
                    });
                }
                self.counters.chunks_emitted.fetch_add(1, Ordering::Relaxed);
                if textured {
                    self.counters.atlases.fetch_add(1, Ordering::Relaxed);
                }
            }
            if let Ok(mut l) = self.latency.lock() {
                let _ = l.atlas_us.record(us(t0.elapsed()));
                let _ = l.capture_to_atlas_us.record(us(stamp.t_capture.elapsed()));
            }
            if self.atlas_queue.is_empty() {
                self.store_counters();
            }
            return true;
        }
        false
    }

    fn store_counters(&self) {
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
        let (tf, bytes) = self
            .chunks
            .values()
            .filter_map(|e| e.mesh.texture.as_deref())
            .fold((0, 0), |(f, b), t| (f + t.textured_faces(), b + t.image.len()));
        c.textured_faces.store(tf as u64, Ordering::Relaxed);
        c.atlas_bytes.store(bytes as u64, Ordering::Relaxed);
    }

    fn free_job(&self, job: Box<Job>) {
        if let Some(j) = &self.jobs {
            let _ = j.free.push(job);
        }
    }

    /// Takes the refiner's results: each is applied to its keyframe, kept until the mapper
    /// takes that keyframe, or counted as unused when the keyframe is gone.
    fn take_refined(&mut self) {
        let Some(jobs) = self.jobs.clone() else { return };
        while let Some(job) = jobs.done.pop() {
            if !job.ok {
                self.free_job(job);
            } else if self.last_seq.is_none_or(|l| job.seq > l) {
                self.pending.push(job);
            } else {
                self.apply(job);
            }
        }
    }

    /// After a keyframe was taken: applies the results that were waiting for it.
    fn apply_pending(&mut self) {
        let Some(last) = self.last_seq else { return };
        let mut i = 0;
        while i < self.pending.len() {
            if self.pending[i].seq <= last {
                let job = self.pending.swap_remove(i);
                self.apply(job);
            } else {
                i += 1;
            }
        }
    }

    /// Gives a refined texture to its keyframe and emits again every chunk coloured from it.
    fn apply(&mut self, job: Box<Job>) {
        let scale = self.jobs.as_ref().map_or(1, |j| j.scale);
        match self.keyframes.replace_texture(job.seq, &job.output, scale) {
            Ok(Some(slot)) => {
                let bit = 1u128 << (slot % 128);
                for (id, e) in &self.chunks {
                    if e.colour_slots & bit != 0 {
                        self.volume.mark_dirty(*id);
                    }
                }
                let (id, stamp) = self.keyframes.get(slot).map_or((0, Stamp::now()), |k| (k.id, k.stamp));
                self.emit_dirty(id, stamp);
                self.store_counters();
                self.counters.sr_applied.fetch_add(1, Ordering::Relaxed);
                if let Ok(mut l) = self.latency.lock() {
                    let us = (job.t_capture.elapsed().as_micros() as u64).max(1);
                    let _ = l.sr_capture_to_chunks_us.record(us);
                }
            }
            Ok(None) => {
                self.counters.sr_unused.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                tracing::warn!(seq = job.seq, "refined texture not kept: {e}");
                self.counters.sr_failed.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.free_job(job);
    }
}

/// Colours each vertex from the held keyframe that sees it best (most frontal, nearest),
/// sampling its texture at the vertex's exact projection; vertices no keyframe sees keep the
/// voxel colour. Returns the set of keyframe slots used, as bits; `best` gets, per vertex, the
/// slot that coloured it ([`atlas::NO_SLOT`] for none).
pub fn colour_from_keyframes(
    mesh: &mut Mesh,
    map: &KeyframeMap,
    id: ChunkId,
    voxel_mm: f32,
    best: &mut Vec<u16>,
) -> u128 {
    best.clear();
    best.resize(mesh.positions.len(), atlas::NO_SLOT);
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
    for (i, slot_of) in best.iter_mut().enumerate() {
        let p = Point3::from(mesh.positions[i]);
        let nrm = Vector3::from(mesh.normals[i]);
        let mut best_here: Option<(f32, usize, [u8; 3])> = None;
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
            if best_here.is_some_and(|(b, _, _)| b >= score) {
                continue;
            }
            if let Some(c) = sample_texture(&k.texture, &k.mapping, u, v) {
                best_here = Some((score, slot, c));
            }
        }
        if let Some((_, slot, c)) = best_here {
            mesh.colours[i] = c;
            *slot_of = slot as u16;
            used |= 1u128 << (slot % 128);
        }
    }
    used
}
