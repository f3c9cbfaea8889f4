//! A truncated signed distance volume (TSDF) in fixed-size voxel blocks with a block budget,
//! fused from depth maps, meshed by surface nets in chunks with stable ids.
//!
//! - **Blocks** of 8³ voxels (8 bytes each: the truncated distance as `i16`, a weight, a
//!   colour) live in an arena allocated once, `mesh.max_blocks` long; a hash map from block
//!   coordinates to arena slots is allocated with that capacity, so integration never grows
//!   memory. When the arena is full, the blocks seen longest ago are evicted (counted).
//! - **Integration** is projective (as KinectFusion): blocks are allocated along each depth
//!   ray within the truncation band, then every voxel of the touched blocks is projected into
//!   the depth map and its running average updated with `clamp((d - z) / τ, -1, 1)`; voxels
//!   more than τ behind the surface are left alone (they may be occluded).
//! - **Chunks** are 4³ blocks (32 voxels a side). A chunk's id is its integer position in the
//!   world, so it is stable for the life of the map: a subscriber replaces a chunk by id.
//!   Integration marks the chunks it touched (and the neighbours whose padding it changed) as
//!   dirty; only those are meshed again.
//! - **Surface nets** (Gibson 1998, "Constrained elastic surface nets"): one vertex per cube
//!   with a sign change, at the mean of its edge crossings; one quad per crossing edge joining
//!   the four cubes around it. No tables, watertight within a chunk, and a chunk's border
//!   vertices are computed from the same voxels as its neighbour's, so chunks meet without
//!   seams. Crossings between voxels whose distances jump by more than one band (an occlusion
//!   edge rather than a surface) are ignored.

use nalgebra::{Isometry3, Vector3};
use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

mod blocks;
mod integrate;
mod surface_nets;

/// A fast hasher for small integer keys (block and chunk coordinates, never from outside the
/// process): multiply-rotate mixing per word, as rustc's FxHash. With the default SipHash and
/// without skipping repeated blocks along a ray, fusing a 640×480 keyframe took 12 % longer.
#[derive(Default, Clone, Copy)]
pub struct CoordHasher(u64);

impl Hasher for CoordHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_u32(&mut self, v: u32) {
        self.write_u64(u64::from(v));
    }
    fn write_i32(&mut self, v: i32) {
        self.write_u64(u64::from(v as u32));
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

type CoordMap<K, V> = HashMap<K, V, BuildHasherDefault<CoordHasher>>;
type CoordSet<K> = HashSet<K, BuildHasherDefault<CoordHasher>>;

/// Voxels along a block's side.
pub const BLOCK: i32 = 8;
/// Voxels in a block.
pub const BLOCK_VOXELS: usize = (BLOCK * BLOCK * BLOCK) as usize;
/// Blocks along a chunk's side.
pub const CHUNK_BLOCKS: i32 = 4;
/// Voxels along a chunk's side.
pub const CHUNK_VOXELS: i32 = BLOCK * CHUNK_BLOCKS;
/// Side of the voxel grid a chunk is meshed from: its voxels plus one on each side.
const GRID: usize = CHUNK_VOXELS as usize + 2;
/// Cubes along the side of that grid.
const CUBES: usize = GRID - 1;

/// Points farther than this from the world origin are not fused, mm.
const WORLD_LIMIT_MM: f32 = 1.0e6;

/// Integer block coordinates.
pub type BlockKey = [i32; 3];

/// A chunk's stable id: its integer position in units of chunks. `Display` gives
/// `x_y_z`, safe in a zenoh key expression or a file name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ChunkId(pub [i32; 3]);

impl std::fmt::Display for ChunkId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}_{}_{}", self.0[0], self.0[1], self.0[2])
    }
}

impl std::str::FromStr for ChunkId {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split('_').collect();
        let parse = |p: &str| p.parse::<i32>().map_err(|_| format!("chunk id `{s}`: `{p}` is not an integer"));
        match parts.as_slice() {
            [x, y, z] => Ok(Self([parse(x)?, parse(y)?, parse(z)?])),
            _ => Err(format!("chunk id `{s}`: expected x_y_z")),
        }
    }
}

impl ChunkId {
    /// The chunk holding block `b`.
    pub fn of_block(b: BlockKey) -> Self {
        Self(b.map(|v| v.div_euclid(CHUNK_BLOCKS)))
    }
}

/// One voxel: truncated signed distance (scaled to ±32767 = ±τ), observation weight, colour.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Voxel {
    tsdf: i16,
    weight: u16,
    rgb: [u8; 3],
}

impl Voxel {
    /// Signed distance in units of the truncation band, -1 to 1 (positive: in front of the
    /// surface, on the camera's side).
    pub fn distance(&self) -> f32 {
        f32::from(self.tsdf) / 32767.0
    }
    /// Observations fused (capped at `mesh.max_weight`).
    pub fn weight(&self) -> u16 {
        self.weight
    }
    /// Fused colour.
    pub fn rgb(&self) -> [u8; 3] {
        self.rgb
    }
}

/// A triangle mesh of one chunk, or of a whole map. Positions in millimetres, world frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<[f32; 3]>,
    /// Unit normals, pointing out of the tissue (towards where the camera was).
    pub normals: Vec<[f32; 3]>,
    /// Vertex colours, sRGB.
    pub colours: Vec<[u8; 3]>,
    /// Triangles, counter-clockwise seen from outside, three indices each.
    pub indices: Vec<u32>,
    /// The chunk's texture atlas, when it has one (`mesh.texture = "atlas"`); the vertex
    /// colours above stay valid either way.
    pub texture: Option<Box<crate::atlas::ChunkTexture>>,
}

impl Mesh {
    /// Empties the mesh, keeping its buffers (the texture goes).
    pub fn clear(&mut self) {
        self.positions.clear();
        self.normals.clear();
        self.colours.clear();
        self.indices.clear();
        self.texture = None;
    }
    /// Triangles.
    pub fn faces(&self) -> usize {
        self.indices.len() / 3
    }
    /// Vertices its GLB carries: with an atlas, the textured triangles' copies and the plain
    /// triangles' vertices (a vertex on the border between them is in both).
    pub fn glb_vertices(&self) -> usize {
        match self.texture.as_deref().filter(|t| !t.indices.is_empty()) {
            Some(t) => t.source.len() + if t.plain_indices.is_empty() { 0 } else { t.plain_source.len() },
            None => self.positions.len(),
        }
    }
    /// Appends `other`, renumbering its indices. Textures are not merged: the result keeps
    /// its own texture, which covers only its own vertices, and `other`'s vertex colours.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.colours.extend_from_slice(&other.colours);
        self.indices.extend(other.indices.iter().map(|i| i + base));
    }
    /// Total triangle area in mm².
    pub fn area_mm2(&self) -> f64 {
        self.indices
            .chunks_exact(3)
            .map(|t| {
                let p = |i: u32| Vector3::from(self.positions[i as usize]).cast::<f64>();
                let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }
}

/// Volume settings (from `[mesh]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VolumeParams {
    /// Voxel edge, mm.
    pub voxel_mm: f32,
    /// Truncation band, in voxels.
    pub truncation_voxels: f32,
    /// Arena size in blocks.
    pub max_blocks: usize,
    /// Weight cap.
    pub max_weight: u16,
    /// Fewest observations for a voxel to be meshed; while fewer depth maps than this have been
    /// fused, every one of them (see [`Volume::mesh_weight`]).
    pub min_weight: u16,
    /// Depths fused, mm.
    pub min_depth_mm: f32,
    /// See `min_depth_mm`.
    pub max_depth_mm: f32,
    /// Every Nth depth pixel allocates blocks.
    pub depth_stride: u32,
}

impl VolumeParams {
    /// The settings of `[mesh]`.
    pub fn from_config(c: &config::MeshConfig) -> Self {
        Self {
            voxel_mm: c.voxel_mm as f32,
            truncation_voxels: c.truncation_voxels as f32,
            max_blocks: c.max_blocks.clamp(1, config::MAX_BLOCKS),
            max_weight: c.max_weight.clamp(1, u32::from(u16::MAX)) as u16,
            min_weight: c.min_weight.clamp(1, u32::from(u16::MAX)) as u16,
            min_depth_mm: c.min_depth_mm as f32,
            max_depth_mm: c.max_depth_mm as f32,
            depth_stride: c.depth_stride.max(1),
        }
    }
    /// Bytes the volume's arena and index take at most.
    pub fn memory_bound_bytes(&self) -> usize {
        let block = std::mem::size_of::<[Voxel; BLOCK_VOXELS]>() + std::mem::size_of::<BlockMeta>();
        // The hash map: key, value and control byte per bucket, at most 2 buckets per entry.
        let index = 2 * (std::mem::size_of::<(BlockKey, u32)>() + 1);
        self.max_blocks * (block + index + 8)
    }
}

/// What one integration did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    /// Depth pixels that were valid and fused.
    pub pixels: usize,
    /// Blocks updated.
    pub blocks: usize,
    /// Blocks newly allocated.
    pub allocated: usize,
    /// Blocks evicted to make room.
    pub evicted: usize,
    /// Blocks that could not be allocated (every block in use was touched by this depth map).
    pub refused: usize,
}

#[derive(Debug, Clone, Copy, Default)]
struct BlockMeta {
    key: BlockKey,
    used: bool,
    /// Integration counter when the block was last updated.
    last_seen: u32,
}

/// The voxel-block TSDF.
pub struct Volume {
    p: VolumeParams,
    blocks: Vec<[Voxel; BLOCK_VOXELS]>,
    meta: Vec<BlockMeta>,
    index: CoordMap<BlockKey, u32>,
    free: Vec<u32>,
    touched: Vec<u32>,
    integration: u32,
    /// Depth maps fused, saturating (`integration` wraps: it dates blocks).
    fused: u32,
    dirty: CoordSet<ChunkId>,
    evicted_total: u64,
    refused_total: u64,
    sort_scratch: Vec<(u32, u32)>,
}

/// Scratch buffers for meshing one chunk, allocated once.
pub struct ChunkScratch {
    grid: Vec<Voxel>,
    cube_vertex: Vec<u32>,
}

impl Default for ChunkScratch {
    fn default() -> Self {
        Self { grid: vec![Voxel::default(); GRID * GRID * GRID], cube_vertex: vec![u32::MAX; CUBES * CUBES * CUBES] }
    }
}

const NO_VERTEX: u32 = u32::MAX;
const NOT_MESHED: u32 = u32::MAX - 1;

impl Volume {
    /// An empty volume; allocates the arena (its pages are touched as blocks come into use).
    pub fn new(p: VolumeParams) -> Self {
        let n = p.max_blocks;
        Self {
            p,
            blocks: vec![[Voxel::default(); BLOCK_VOXELS]; n],
            meta: vec![BlockMeta::default(); n],
            index: CoordMap::with_capacity_and_hasher(n, Default::default()),
            free: (0..n as u32).rev().collect(),
            touched: Vec::with_capacity(n),
            integration: 0,
            fused: 0,
            dirty: CoordSet::with_capacity_and_hasher(n, Default::default()),
            evicted_total: 0,
            refused_total: 0,
            sort_scratch: Vec::with_capacity(n),
        }
    }

    /// The settings.
    pub fn params(&self) -> &VolumeParams {
        &self.p
    }
    /// Blocks in use.
    pub fn blocks_in_use(&self) -> usize {
        self.index.len()
    }
    /// Blocks evicted since the start.
    pub fn evicted_total(&self) -> u64 {
        self.evicted_total
    }
    /// Blocks refused since the start (the arena was full of blocks the same depth map needed).
    pub fn refused_total(&self) -> u64 {
        self.refused_total
    }
    /// Depth maps fused since the start.
    pub fn integrations(&self) -> u32 {
        self.integration
    }

    /// The fewest observations a voxel needs to be meshed now: `min_weight`, or the number of
    /// depth maps fused while it is smaller, so that a camera held still over one or two
    /// keyframes still shows what all of them saw.
    pub fn mesh_weight(&self) -> u16 {
        let fused = u16::try_from(self.fused).unwrap_or(u16::MAX);
        self.p.min_weight.min(fused.max(1))
    }

    /// Bytes in use by the arena and index (the bound, since both are allocated up front).
    pub fn memory_bytes(&self) -> usize {
        self.p.memory_bound_bytes()
    }
}

/// The world-space box of a chunk, millimetres: `(min, max)`.
pub fn chunk_bounds(id: ChunkId, voxel_mm: f32) -> ([f32; 3], [f32; 3]) {
    let side = CHUNK_VOXELS as f32 * voxel_mm;
    let lo = id.0.map(|c| c as f32 * side);
    (lo, [lo[0] + side, lo[1] + side, lo[2] + side])
}

/// `T_world_camera` as a single-precision isometry (convenience for callers).
pub fn pose_f32(p: &Isometry3<f64>) -> Isometry3<f32> {
    p.cast::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DepthView;
    use endo_core::camera::CameraModel;
    use nalgebra::{Translation3, UnitQuaternion};

    const W: u32 = 160;
    const H: u32 = 120;

    fn camera() -> CameraModel {
        CameraModel { fx: 110.0, fy: 110.0, cx: 79.5, cy: 59.5, distortion: [0.0; 5] }
    }

    fn params() -> VolumeParams {
        VolumeParams {
            voxel_mm: 1.0,
            truncation_voxels: 4.0,
            max_blocks: 4096,
            max_weight: 32,
            min_weight: 1,
            min_depth_mm: 5.0,
            max_depth_mm: 200.0,
            depth_stride: 1,
        }
    }

    /// Z-depth of a sphere (centre `c`, radius `r`, world frame) seen from `pose`.
    fn sphere_depth(pose: &Isometry3<f64>, c: Vector3<f64>, r: f64) -> Vec<f32> {
        let k = camera();
        let cam_c = pose.inverse() * nalgebra::Point3::from(c);
        let mut out = vec![0f32; (W * H) as usize];
        for y in 0..H {
            for x in 0..W {
                let d = Vector3::new((f64::from(x) - k.cx) / k.fx, (f64::from(y) - k.cy) / k.fy, 1.0);
                // |t d - c|² = r², nearest root.
                let a = d.norm_squared();
                let b = -2.0 * d.dot(&cam_c.coords);
                let cc = cam_c.coords.norm_squared() - r * r;
                let disc = b * b - 4.0 * a * cc;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / (2.0 * a);
                    if t > 0.0 {
                        out[(y * W + x) as usize] = t as f32;
                    }
                }
            }
        }
        out
    }

    fn view<'a>(depth: &'a [f32], pose: Isometry3<f64>) -> DepthView<'a> {
        DepthView {
            depth,
            width: W,
            height: H,
            raw_width: W,
            raw_height: H,
            camera: camera(),
            fov: None,
            world_from_camera: pose,
            texture: None,
        }
    }

    fn mesh_all(v: &mut Volume) -> Mesh {
        let mut dirty = Vec::new();
        v.take_dirty(&mut dirty);
        let mut scratch = ChunkScratch::default();
        let (mut all, mut m) = (Mesh::default(), Mesh::default());
        for id in dirty {
            v.mesh_chunk(id, &mut scratch, &mut m);
            all.append(&m);
        }
        all
    }

    fn poses() -> Vec<Isometry3<f64>> {
        (0..5)
            .map(|i| {
                let yaw = (f64::from(i) - 2.0) * 0.12;
                let rot = UnitQuaternion::from_euler_angles(0.03 * f64::from(i), yaw, 0.0);
                Isometry3::from_parts(Translation3::new(8.0 * (f64::from(i) - 2.0), 1.5 * f64::from(i), 0.0), rot)
            })
            .collect()
    }

    /// The map as a subscriber holds it: each chunk's latest mesh, updated from the dirty set.
    fn remesh(v: &mut Volume, held: &mut std::collections::HashMap<ChunkId, Mesh>) -> Mesh {
        let mut dirty = Vec::new();
        v.take_dirty(&mut dirty);
        let mut scratch = ChunkScratch::default();
        for id in dirty {
            let mut m = Mesh::default();
            v.mesh_chunk(id, &mut scratch, &mut m);
            held.insert(id, m);
        }
        let mut all = Mesh::default();
        for m in held.values() {
            all.append(m);
        }
        all
    }

    #[test]
    fn with_a_min_weight_only_what_enough_keyframes_saw_is_meshed() {
        // Three keyframes of a sphere; the first also reads a stray surface 150 mm away in a
        // corner of its view, which no other keyframe sees (a keyframe's depth gone wrong).
        let c = Vector3::new(0.0, 2.0, 70.0);
        let views: Vec<(Isometry3<f64>, Vec<f32>)> = poses()[1..4]
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                let mut d = sphere_depth(pose, c, 25.0);
                if i == 0 {
                    for y in 0..24 {
                        for x in 0..24 {
                            d[(y * W + x) as usize] = 150.0;
                        }
                    }
                }
                (*pose, d)
            })
            .collect();
        let stray =
            |m: &Mesh| m.positions.iter().filter(|p| (Vector3::from(**p) - c.cast::<f32>()).norm() > 40.0).count();
        for min_weight in [1u16, 3] {
            let mut v = Volume::new(VolumeParams { min_weight, ..params() });
            let mut held = std::collections::HashMap::new();
            v.integrate(&view(&views[0].1, views[0].0));
            assert_eq!(v.mesh_weight(), 1, "one map fused: what it saw is shown");
            let first = remesh(&mut v, &mut held);
            assert!(
                stray(&first) > 50 && first.positions.len() > 1000,
                "{} stray of {}",
                stray(&first),
                first.positions.len()
            );
            for (pose, d) in &views[1..] {
                v.integrate(&view(d, *pose));
            }
            assert_eq!(v.mesh_weight(), min_weight);
            let all = remesh(&mut v, &mut held);
            let on_sphere = all.positions.len() - stray(&all);
            assert!(on_sphere > 1000, "min_weight {min_weight}: {on_sphere} vertices on the sphere");
            if min_weight == 1 {
                assert!(stray(&all) > 50, "the stray surface stays at min_weight 1");
            } else {
                // Its chunks were meshed again when the threshold rose, though no later map
                // touched them.
                assert_eq!(stray(&all), 0, "min_weight 3: the surface one keyframe saw is gone");
            }
        }
    }

    #[test]
    fn a_fused_sphere_lies_on_the_sphere() {
        let c = Vector3::new(0.0, 2.0, 70.0);
        let r = 25.0;
        let mut v = Volume::new(params());
        for pose in poses() {
            let d = sphere_depth(&pose, c, r);
            let s = v.integrate(&view(&d, pose));
            assert!(s.pixels > 1000 && s.refused == 0, "{s:?}");
        }
        let mesh = mesh_all(&mut v);
        assert!(mesh.positions.len() > 1500, "{} vertices", mesh.positions.len());
        let cf = c.cast::<f32>();
        let errs: Vec<f32> =
            mesh.positions.iter().map(|p| ((Vector3::from(*p) - cf).norm() - r as f32).abs()).collect();
        let rms = (errs.iter().map(|e| e * e).sum::<f32>() / errs.len() as f32).sqrt();
        let max = errs.iter().copied().fold(0.0, f32::max);
        eprintln!("sphere: {} vertices rms {rms} max {max}", mesh.positions.len());
        assert!(rms < 0.1 && max < 0.4, "distance to the sphere: rms {rms} mm, max {max} mm");
        // Normals point out of the sphere, towards the cameras.
        let outward = mesh
            .positions
            .iter()
            .zip(&mesh.normals)
            .filter(|(p, n)| (Vector3::from(**p) - cf).normalize().dot(&Vector3::from(**n)) > 0.7)
            .count();
        assert!(outward as f64 > 0.95 * mesh.positions.len() as f64, "{outward} of {}", mesh.positions.len());
        // Triangles wind counter-clockwise seen from outside.
        let ccw = mesh
            .indices
            .chunks_exact(3)
            .filter(|t| {
                let p = |i: u32| Vector3::from(mesh.positions[i as usize]);
                let n = (p(t[1]) - p(t[0])).cross(&(p(t[2]) - p(t[0])));
                n.dot(&(p(t[0]) - cf)) > 0.0
            })
            .count();
        assert!(ccw as f64 > 0.99 * mesh.faces() as f64, "{ccw} of {} faces wind outwards", mesh.faces());
    }

    #[test]
    fn chunks_meet_without_gaps() {
        // Every edge of the merged mesh of a closed-enough patch is shared by two triangles,
        // except along the patch's outer border: count border edges against the total.
        let c = Vector3::new(0.0, 0.0, 70.0);
        let mut v = Volume::new(params());
        let pose = Isometry3::identity();
        let d = sphere_depth(&pose, c, 25.0);
        v.integrate(&view(&d, pose));
        let mut dirty = Vec::new();
        v.take_dirty(&mut dirty);
        assert!(dirty.len() >= 4, "the patch should span several chunks: {}", dirty.len());
        let mut scratch = ChunkScratch::default();
        let mut m = Mesh::default();
        // Weld vertices by position across chunks and count edge uses.
        let mut ids: HashMap<[i32; 3], u32> = HashMap::new();
        let mut edges: HashMap<(u32, u32), u32> = HashMap::new();
        for id in dirty {
            v.mesh_chunk(id, &mut scratch, &mut m);
            let weld: Vec<u32> = m
                .positions
                .iter()
                .map(|p| {
                    let k = p.map(|x| (x * 1000.0).round() as i32);
                    let n = ids.len() as u32;
                    *ids.entry(k).or_insert(n)
                })
                .collect();
            for t in m.indices.chunks_exact(3) {
                for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                    let (a, b) = (weld[a as usize], weld[b as usize]);
                    *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
                }
            }
        }
        let single = edges.values().filter(|&&n| n == 1).count();
        let over = edges.values().filter(|&&n| n > 2).count();
        assert_eq!(over, 0, "no edge is shared by more than two triangles");
        assert!((single as f64) < 0.05 * edges.len() as f64, "{single} border edges of {}", edges.len());
    }

    #[test]
    fn degenerate_depth_makes_no_chunk() {
        let mut v = Volume::new(params());
        let pose = Isometry3::identity();
        for depth in [
            vec![0f32; (W * H) as usize],
            vec![f32::NAN; (W * H) as usize],
            vec![-5.0; (W * H) as usize],
            vec![f32::INFINITY; (W * H) as usize],
        ] {
            let s = v.integrate(&view(&depth, pose));
            assert_eq!(s.pixels, 0);
        }
        // A buffer shorter than its stated size, and a NaN pose, are refused whole.
        let short = vec![50f32; 10];
        assert_eq!(v.integrate(&view(&short, pose)).pixels, 0);
        let full = vec![50f32; (W * H) as usize];
        let mut bad = pose;
        bad.translation.vector.x = f64::NAN;
        assert_eq!(v.integrate(&view(&full, bad)).pixels, 0);
        let mut dirty = Vec::new();
        v.take_dirty(&mut dirty);
        assert!(dirty.is_empty());
        assert_eq!(v.blocks_in_use(), 0);
    }

    #[test]
    fn the_block_budget_holds_and_evicts_the_oldest() {
        let mut p = params();
        p.max_blocks = 256;
        let mut v = Volume::new(p);
        // A wall seen from cameras sliding sideways: far more surface than 256 blocks.
        for i in 0..40 {
            let pose = Isometry3::translation(f64::from(i) * 12.0, 0.0, 0.0);
            let d = vec![60f32; (W * H) as usize];
            v.integrate(&view(&d, pose));
            assert!(v.blocks_in_use() <= 256);
        }
        assert!(v.evicted_total() > 0);
        // What remains is near the last camera.
        let far = v.voxel([0, 0, 60]);
        assert!(far.is_none(), "the first camera's blocks were evicted first");
        assert!(v.voxel([39 * 12, 0, 60]).is_some());
    }

    #[test]
    fn chunk_ids_round_trip_through_text() {
        for id in [ChunkId([0, 0, 0]), ChunkId([-3, 12, -1])] {
            let s = id.to_string();
            assert_eq!(s.parse::<ChunkId>(), Ok(id));
        }
        assert!("1_2".parse::<ChunkId>().is_err());
        assert_eq!(ChunkId::of_block([-1, 4, 3]), ChunkId([-1, 1, 0]));
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// Whatever arrives as depth and pose, fusion and meshing neither panic nor exceed the
        /// block budget, and every vertex is finite.
        #[test]
        fn arbitrary_depth_and_poses_are_safe(
            values in proptest::collection::vec(
                proptest::prop_oneof![
                    3 => 5.0f32..200.0,
                    1 => proptest::prelude::Just(f32::NAN),
                    1 => proptest::prelude::Just(f32::INFINITY),
                    1 => -100.0f32..5.0,
                    1 => proptest::prelude::Just(0.0f32),
                ],
                48,
            ),
            t in proptest::prop_oneof![
                4 => proptest::array::uniform3(-200.0f64..200.0),
                1 => proptest::array::uniform3(-2.0e7f64..2.0e7),
            ],
            r in proptest::array::uniform3(-3.2f64..3.2),
        ) {
            let mut p = params();
            p.max_blocks = 64;
            let mut v = Volume::new(p);
            // An 8×6 map stretched over the frame: each value covers a 20×20 pixel patch.
            let depth: Vec<f32> = (0..W * H)
                .map(|i| values[((i / W) / 20 * 8 + (i % W) / 20) as usize % values.len()])
                .collect();
            let pose = Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_euler_angles(r[0], r[1], r[2]));
            for _ in 0..2 {
                v.integrate(&view(&depth, pose));
                proptest::prop_assert!(v.blocks_in_use() <= 64);
            }
            let mesh = mesh_all(&mut v);
            proptest::prop_assert!(mesh.positions.iter().flatten().all(|x| x.is_finite()));
            proptest::prop_assert!(mesh.indices.iter().all(|&i| (i as usize) < mesh.positions.len()));
        }
    }
}
