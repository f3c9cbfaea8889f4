//! What the mapper counts and measures: live counters, latency histograms, and the report at
//! the end of a run.

use hdrhistogram::Histogram;
use std::sync::atomic::{AtomicU64, Ordering};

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
    /// Keyframes whose fusion waited for the tracker (`map.yield_above_track_ms`).
    pub yielded: AtomicU64,
    /// Microseconds fusion waited for the tracker, in all.
    pub yielded_us: AtomicU64,
    /// True when keyframe textures are refined off the real-time path.
    pub refining: std::sync::atomic::AtomicBool,
    /// Keyframe textures queued for the refiner.
    pub sr_queued: AtomicU64,
    /// Queued textures given up for a newer keyframe before the refiner took them.
    pub sr_skipped: AtomicU64,
    /// Refined textures given to their keyframe (its chunks emitted again).
    pub sr_applied: AtomicU64,
    /// Refined textures whose keyframe had left the map or was never fused.
    pub sr_unused: AtomicU64,
    /// Textures the refiner failed on (the keyframe keeps its plain texture).
    pub sr_failed: AtomicU64,
    /// Microseconds the refiner took on the last texture.
    pub sr_last_us: AtomicU64,
    /// Textured triangles over all chunks now (`mesh.texture = "atlas"`).
    pub textured_faces: AtomicU64,
    /// Bytes of texture atlases over all chunks now.
    pub atlas_bytes: AtomicU64,
    /// Chunk versions emitted again with their texture atlas.
    pub atlases: AtomicU64,
    /// Chunk atlases that could not be built (those chunks keep vertex colours).
    pub atlas_failed: AtomicU64,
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
    /// The refiner on one keyframe texture.
    pub sr_compute_us: Histogram<u64>,
    /// From a keyframe's capture to its chunks emitted again with the refined texture.
    pub sr_capture_to_chunks_us: Histogram<u64>,
    /// Building one chunk's texture atlas (crops, packing, JPEG).
    pub atlas_us: Histogram<u64>,
    /// From a keyframe's capture to one of its chunks emitted again with its atlas.
    pub capture_to_atlas_us: Histogram<u64>,
}

impl Default for MapLatency {
    fn default() -> Self {
        let h = || Histogram::new_with_bounds(1, 600_000_000, 3).unwrap_or_else(|_| unreachable!("valid bounds"));
        Self {
            integrate_us: h(),
            fuse_to_chunks_us: h(),
            handover_to_chunks_us: h(),
            capture_to_chunks_us: h(),
            sr_compute_us: h(),
            sr_capture_to_chunks_us: h(),
            atlas_us: h(),
            capture_to_atlas_us: h(),
        }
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
    pub(crate) fn of(h: &Histogram<u64>) -> Self {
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
    /// Keyframes whose fusion waited for the tracker.
    pub yielded: u64,
    /// Milliseconds fusion waited for the tracker, in all.
    pub yielded_ms: f64,
    /// Textured triangles at the end (of `faces`).
    pub textured_faces: u64,
    /// Bytes of the chunks' texture atlases at the end.
    pub atlas_bytes: u64,
    /// Atlas texels per mm² of textured surface at the end (area-weighted; 0 without atlases).
    pub atlas_texels_per_mm2: f64,
    /// Building one chunk's atlas (after the keyframe's chunks went out with vertex colours).
    pub atlas_ms: LatencyMs,
    /// Keyframe capture → one of its chunks emitted again with its atlas.
    pub capture_to_atlas_ms: LatencyMs,
    /// Chunk versions emitted with an atlas.
    pub atlases: u64,
    /// Chunk atlases that could not be built.
    pub atlas_failed: u64,
    /// The texture refiner off the real-time path, when one ran.
    pub refiner: Option<RefinerReport>,
}

/// What the texture refiner did in a run.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RefinerReport {
    /// The refiner (`omdf-sr x2 (file)`).
    pub name: String,
    /// Keyframe textures queued.
    pub queued: u64,
    /// Queued textures given up for newer keyframes (real time only).
    pub skipped: u64,
    /// Refined textures given to their keyframe.
    pub applied: u64,
    /// Refined textures whose keyframe had left the map.
    pub unused: u64,
    /// Textures it failed on.
    pub failed: u64,
    /// The refiner on one texture.
    pub compute_ms: LatencyMs,
    /// Keyframe capture → its chunks emitted again with the refined texture.
    pub capture_to_chunks_ms: LatencyMs,
}

/// One line: what was fused and held, the mesh, the block budget and the fusion latency.
impl std::fmt::Display for MapReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} keyframes fused ({} skipped, {} without depth), {} held of {}; {} chunks, {} vertices, {} faces; ",
            self.fused,
            self.skipped,
            self.without_depth,
            self.keyframes,
            self.capacity,
            self.chunks,
            self.vertices,
            self.faces
        )?;
        write!(
            f,
            "blocks {} of {} ({} evicted); keyframe to chunks p50 {:.1} ms, p99 {:.1} ms",
            self.blocks, self.max_blocks, self.blocks_evicted, self.fuse_to_chunks_ms.p50, self.fuse_to_chunks_ms.p99
        )?;
        if self.atlas_ms.count > 0 {
            write!(
                f,
                "; textured {} of {} faces, {:.1} texels/mm², atlases {:.1} MiB, p50 {:.1} ms each, capture to textured chunk p50 {:.0} ms, p99 {:.0} ms",
                self.textured_faces,
                self.faces,
                self.atlas_texels_per_mm2,
                self.atlas_bytes as f64 / f64::from(1u32 << 20),
                self.atlas_ms.p50,
                self.capture_to_atlas_ms.p50,
                self.capture_to_atlas_ms.p99
            )?;
        }
        if self.yielded > 0 {
            write!(f, "; {} fusions waited {:.0} ms for the tracker", self.yielded, self.yielded_ms)?;
        }
        if let Some(r) = &self.refiner {
            write!(
                f,
                "; {}: {} textures refined of {} queued ({} skipped, {} unused, {} failed), {:.0} ms p50 / {:.0} ms p99 each, capture to refined chunks p50 {:.0} ms, p99 {:.0} ms",
                r.name,
                r.applied,
                r.queued,
                r.skipped,
                r.unused,
                r.failed,
                r.compute_ms.p50,
                r.compute_ms.p99,
                r.capture_to_chunks_ms.p50,
                r.capture_to_chunks_ms.p99
            )?;
        }
        Ok(())
    }
}

/// The live counters as the status line shows them.
impl std::fmt::Display for MapCounters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        write!(
            f,
            "map {} keyframes ({} skipped), {} chunks, {} vertices, {} blocks",
            get(&self.fused),
            get(&self.skipped),
            get(&self.chunks),
            get(&self.vertices),
            get(&self.blocks)
        )?;
        if self.refining.load(Ordering::Relaxed) {
            write!(
                f,
                ", SR {} of {} ({} skipped, last {:.0} ms)",
                get(&self.sr_applied),
                get(&self.sr_queued),
                get(&self.sr_skipped),
                get(&self.sr_last_us) as f64 / 1e3
            )?;
        }
        Ok(())
    }
}
