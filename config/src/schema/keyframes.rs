//! The keyframe path: `[enhancer]`, `[map]`, `[mesh]`.

use serde::Deserialize;
use std::path::PathBuf;

/// Which frames the enhancer works on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnhanceSelect {
    /// The keyframes odometry chooses (every Nth frame when odometry is disabled).
    Keyframes,
    /// Every Nth frame.
    EveryNth,
}

/// Which enhancer runs on the keyframe path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnhancerKind {
    /// No enhancement: frames keep their resolution.
    None,
    /// Bicubic upscaling (Keys, a = -0.5): the explicit baseline enhancer.
    Bicubic,
    /// OmDF-SR super-resolution (`enhancer.model`, run by tract in tiles).
    OmdfSr,
}

/// Which file of the OmDF-SR network runs: `X.onnx` (fp32) or `X.int8.onnx` (int8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SrPrecision {
    /// The one of the two files that runs a tile faster on this CPU, measured at start-up and
    /// logged (the named file alone when the other is missing or unusable).
    Auto,
    /// `X.onnx`.
    Fp32,
    /// `X.int8.onnx`.
    Int8,
}

/// `[enhancer]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnhancerConfig {
    /// `none`, `bicubic` or `omdf-sr`. Default `bicubic`.
    pub kind: EnhancerKind,
    /// Upscaling factor, 2 or 4. Default 2.
    pub scale: u32,
    /// `keyframes` or `every-nth`. Default `keyframes`.
    pub select: EnhanceSelect,
    /// Enhance every Nth frame, 1 to 1000, for `every-nth` or without odometry. Default 1.
    pub every_nth: u32,
    /// The OmDF-SR network (ONNX, contract in models/omdf_sr/export.py), for `omdf-sr`; its
    /// scale must equal `enhancer.scale`. Default `models/omdf_sr/omdf-sr-lite-x2-248x328.onnx`.
    pub model: PathBuf,
    /// `auto`, `fp32` or `int8`: which file of the network `enhancer.model` names (either file
    /// of the pair `X.onnx` / `X.int8.onnx`) runs. `auto` times one tile of each at start-up and
    /// keeps the faster (on CPUs without VNNI int8 is usually slower: every block converts back
    /// and forth). Default `auto`.
    pub precision: SrPrecision,
    /// Overlap of neighbouring tiles in low-resolution pixels, 0 to 32, blended seamlessly.
    /// Default 8.
    pub overlap: u32,
    /// Threads that run the tiles of an enhanced frame, 1 to 16, for `omdf-sr`; the image does
    /// not depend on it. Default 2.
    pub threads: u32,
    /// `omdf-sr` on keyframes with the map on: the network runs in a thread of its own, off the
    /// real-time path, and this many keyframe textures (1 to 8) may wait for it; when full, the
    /// oldest waiting one is given up for the newest (counted) in real time, and the map stage
    /// waits in lockstep. The keyframe's chunks are published at once with its plain texture and
    /// again when the refined one is ready. Default 2.
    pub queue: usize,
}

impl Default for EnhancerConfig {
    fn default() -> Self {
        Self {
            kind: EnhancerKind::Bicubic,
            scale: 2,
            select: EnhanceSelect::Keyframes,
            every_nth: 1,
            model: PathBuf::from("models/omdf_sr/omdf-sr-lite-x2-248x328.onnx"),
            precision: SrPrecision::Auto,
            overlap: 8,
            threads: 2,
            queue: 2,
        }
    }
}

/// Which poses place keyframes in the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MapPoses {
    /// The tracker's poses (the appliance).
    Tracker,
    /// The simulator's true poses relative to the first frame (an oracle, to measure fusion
    /// alone).
    Truth,
}

/// `[map]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// Build the keyframe map and the mesh (needs odometry). Default true.
    pub enabled: bool,
    /// Keyframes kept, 2 to 128 (`MAX_KEYFRAMES`). Each holds its texture (the enhanced image),
    /// a half-resolution depth map and its pose. Default 24.
    pub capacity: usize,
    /// A keyframe whose surface samples are seen by other keyframes at this fraction or more is
    /// redundant; when the map is full the most redundant one above this level is evicted,
    /// otherwise the oldest. 0.3 to 1. Default 0.8.
    pub redundant_coverage: f64,
    /// Keyframes waiting for the mapper, 1 to 8; when full, the oldest waiting one is replaced
    /// by the newest (and counted). Default 2.
    pub queue: usize,
    /// `tracker` or `truth`. Default `tracker`.
    pub poses: MapPoses,
    /// In real time, fusion waits while the tracker's recent time per frame (a running mean)
    /// is above this many milliseconds, for at most one second per keyframe, so that keyframe
    /// work never makes frames late; 0 = never wait. 0 to 1000. Default 30 (about nine tenths of
    /// the frame interval at 30 fps).
    pub yield_above_track_ms: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            capacity: 24,
            redundant_coverage: 0.8,
            queue: 2,
            poses: MapPoses::Tracker,
            yield_above_track_ms: 30.0,
        }
    }
}

/// How mesh vertices get their colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MeshColour {
    /// Sampled at each vertex from the keyframe of the map that sees it best (the full
    /// resolution of the super-resolved texture), voxel colour where none sees it.
    Keyframes,
    /// The colour fused into the voxels (one colour per voxel, averaged over keyframes).
    Voxels,
}

/// What a chunk's GLB carries to show its surface.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MeshTexture {
    /// A texture atlas of crops from the keyframes that see the chunk best, with UVs, so a
    /// viewer shows the keyframes' full (super-resolved) resolution; triangles no keyframe
    /// sees whole keep vertex colours. Needs `mesh.colour = "keyframes"`.
    Atlas,
    /// Vertex colours only (one colour per vertex, about one per voxel), for clients that
    /// ignore textures and to keep chunks small.
    VertexColours,
}

/// `[mesh]`
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeshConfig {
    /// Voxel edge, 0.2 to 10 mm. Default 1.
    pub voxel_mm: f64,
    /// Truncation band of the signed distance, in voxels, 2 to 16. Default 4.
    pub truncation_voxels: f64,
    /// Voxel blocks (8³ voxels, 4 KiB each) in the volume, 64 to 65536 (`MAX_BLOCKS`); when
    /// full, the blocks least recently seen are evicted. Default 8192 (32 MiB).
    pub max_blocks: usize,
    /// Integration weight cap, 1 to 1000: the surface follows change after about this many
    /// observations. Default 32.
    pub max_weight: u32,
    /// Fewest observations (fused keyframes) for a voxel to be meshed, 1 to `max_weight`; while
    /// fewer keyframes have been fused, all of them. Default 1; the configurations for real
    /// video, whose depth is estimated, use 3 (docs/map-and-mesh.md).
    pub min_weight: u32,
    /// Depths fused, 1 to 100000 mm: nearer or farther depth is ignored. Default 5 to 150.
    pub min_depth_mm: f64,
    /// See `min_depth_mm`.
    pub max_depth_mm: f64,
    /// Every Nth depth pixel allocates blocks, 1 to 8 (voxels are updated from every pixel).
    /// Default 2.
    pub depth_stride: u32,
    /// `keyframes` or `voxels`. Default `keyframes`.
    pub colour: MeshColour,
    /// `atlas` or `vertex-colours`. Default `atlas`.
    pub texture: MeshTexture,
    /// Largest side of one chunk's texture atlas, 64 to 4096 texels; crops that do not fit
    /// are downsampled by 2 until they do. Default 1024 (the ×2 texture's full resolution for a
    /// 32 mm chunk at endoscopic distances).
    pub atlas_max_px: u32,
    /// JPEG quality of the atlas, 50 to 100. Default 90.
    pub atlas_quality: u8,
}

impl Default for MeshConfig {
    fn default() -> Self {
        Self {
            voxel_mm: 1.0,
            truncation_voxels: 4.0,
            max_blocks: 8192,
            max_weight: 32,
            min_weight: 1,
            min_depth_mm: 5.0,
            max_depth_mm: 150.0,
            depth_stride: 2,
            colour: MeshColour::Keyframes,
            texture: MeshTexture::Atlas,
            atlas_max_px: 1024,
            atlas_quality: 90,
        }
    }
}
