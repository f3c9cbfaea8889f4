//! What a configuration will claim in memory, estimated before anything is allocated, and the
//! limit it must fit (`limits.max_memory_mib`).
//!
//! The estimate adds the large preallocations of the pipeline, each tied to the keys that size
//! it: the frame pool (every slot holds the raw, preprocessed and enhanced images, the depth
//! map and, for the simulator, the ground truth), the keyframe map (texture and depth per
//! keyframe), the mesh volume (4 KiB per voxel block) and the models (four times the file,
//! for the optimised plan and its activations). It is an upper bound of those parts; the
//! program itself, the threads and the network buffers add some tens of MiB.

use crate::schema::{Config, DepthKind, EnhancerKind, SourceKind};

/// Bytes of one voxel block of the mesh volume: 8 × 8 × 8 voxels of 8 bytes, and its metadata.
pub const BLOCK_BYTES: u64 = 8 * 8 * 8 * 8 + 64;
/// Share of the machine's memory allowed when `limits.max_memory_mib = 0`: one half.
pub const DEFAULT_SHARE: f64 = 0.5;

/// One part of the estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// What it is.
    pub what: &'static str,
    /// The keys that size it.
    pub keys: &'static str,
    /// Bytes.
    pub bytes: u64,
}

/// The memory a configuration will claim, part by part.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// The parts, largest first.
    pub parts: Vec<Part>,
}

impl Estimate {
    /// Total bytes.
    pub fn total(&self) -> u64 {
        self.parts.iter().map(|p| p.bytes).sum()
    }

    /// Total in MiB, rounded up.
    pub fn total_mib(&self) -> u64 {
        self.total().div_ceil(1 << 20)
    }
}

impl std::fmt::Display for Estimate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} MiB", self.total_mib())?;
        let parts: Vec<String> =
            self.parts.iter().map(|p| format!("{} {} MiB ({})", p.what, p.bytes.div_ceil(1 << 20), p.keys)).collect();
        if !parts.is_empty() {
            write!(f, ": {}", parts.join(", "))?;
        }
        Ok(())
    }
}

/// Estimates what `cfg` claims. Model sizes come from the files when they can be read (a
/// missing file is reported when it is loaded, not here).
pub fn estimate(cfg: &Config) -> Estimate {
    let px = u64::from(cfg.source.width) * u64::from(cfg.source.height);
    let scale = if cfg.enhancer.kind == EnhancerKind::None { 1 } else { u64::from(cfg.enhancer.scale) };
    let truth = if cfg.source.kind == SourceKind::Sim { px * 5 } else { 0 };
    let depth_px = if cfg.odometry.enabled { px * 4 } else { 0 };
    let slot = px * 3 * 2 + px * 3 * scale * scale + truth + depth_px;
    let mut parts = vec![Part {
        what: "frame pool",
        keys: "pipeline.pool_frames, source.width, source.height, enhancer.scale",
        bytes: cfg.pipeline.pool_frames as u64 * slot,
    }];
    if cfg.odometry.enabled && cfg.map.enabled {
        let keyframe = px * 3 * scale * scale + px * 4;
        parts.push(Part {
            what: "keyframe map",
            keys: "map.capacity, source.width, source.height, enhancer.scale",
            bytes: cfg.map.capacity as u64 * keyframe,
        });
        parts.push(Part {
            what: "mesh volume",
            keys: "mesh.max_blocks",
            bytes: cfg.mesh.max_blocks as u64 * BLOCK_BYTES,
        });
    }
    if cfg.igtl.enabled && cfg.igtl.images {
        // The hand-over slot, the encoder's buffer and the newest encoded message.
        parts.push(Part {
            what: "OpenIGTLink images",
            keys: "igtl.images, source.width, source.height, enhancer.scale",
            bytes: 3 * px * 3 * scale * scale,
        });
    }
    let model = |path: &std::path::Path| std::fs::metadata(path).map_or(0, |m| m.len().saturating_mul(4));
    if cfg.odometry.enabled && cfg.depth.kind == DepthKind::Model {
        parts.push(Part { what: "depth model", keys: "depth.model", bytes: model(&cfg.depth.model) });
    }
    if cfg.enhancer.kind == EnhancerKind::OmdfSr {
        parts.push(Part { what: "SR model", keys: "enhancer.model", bytes: model(&cfg.enhancer.model) });
        if cfg.sr_in_background() {
            // Each job holds the plain texture and the refined one.
            parts.push(Part {
                what: "SR texture jobs",
                keys: "enhancer.queue, source.width, source.height, enhancer.scale",
                bytes: (cfg.enhancer.queue.clamp(1, 8) as u64 + 2) * (px * 3 + px * 3 * scale * scale),
            });
        }
    }
    parts.sort_by_key(|p| std::cmp::Reverse(p.bytes));
    Estimate { parts }
}

/// The machine's memory in bytes (`MemTotal` of `/proc/meminfo`), when it can be read.
pub fn machine_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The limit in MiB that applies to `cfg`: `limits.max_memory_mib`, or when that is 0 half of
/// `machine` bytes (no limit when the machine's memory is unknown).
pub fn limit_mib(cfg: &Config, machine: Option<u64>) -> Option<u64> {
    if cfg.limits.max_memory_mib > 0 {
        return Some(cfg.limits.max_memory_mib);
    }
    machine.map(|b| ((b as f64 * DEFAULT_SHARE) as u64) >> 20)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_config_needs_tens_of_mib_and_fits() {
        let cfg = Config::default();
        let e = estimate(&cfg);
        assert!(e.total_mib() > 20 && e.total_mib() < 2000, "{e}");
        assert_eq!(e.parts[0].bytes, e.parts.iter().map(|p| p.bytes).max().unwrap_or(0));
        assert!(e.to_string().contains("frame pool"), "{e}");
        assert_eq!(limit_mib(&cfg, Some(8 << 30)), Some(4096));
        assert_eq!(limit_mib(&cfg, None), None);
    }

    #[test]
    fn big_frames_grow_the_pool_and_name_its_keys() {
        let mut cfg = Config::default();
        let small = estimate(&cfg).total();
        cfg.source.width = 4096;
        cfg.source.height = 4096;
        cfg.pipeline.pool_frames = 64;
        let e = estimate(&cfg);
        assert!(e.total() > 50 * small, "{e}");
        assert!(e.parts[0].keys.contains("pipeline.pool_frames"), "{e}");
        cfg.limits.max_memory_mib = 512;
        assert_eq!(limit_mib(&cfg, Some(64 << 30)), Some(512));
    }
}
