//! Surface nets over one chunk: its voxels and a one-voxel border gathered into a grid, one
//! vertex per cube with a sign change (the mean of its edge crossings), one quad per crossing
//! edge joining the four cubes around it.

use super::{BLOCK, CHUNK_VOXELS, CUBES, ChunkId, ChunkScratch, GRID, Mesh, NO_VERTEX, NOT_MESHED, Volume, Voxel};
use nalgebra::Vector3;

/// Crossings between distances further apart than this are occlusion edges.
const MAX_JUMP: f32 = 1.0;

fn grid_at(s: &ChunkScratch, x: usize, y: usize, z: usize) -> Voxel {
    s.grid[(z * GRID + y) * GRID + x]
}

fn cube_index(x: usize, y: usize, z: usize) -> usize {
    (z * CUBES + y) * CUBES + x
}

/// What a cube's vertex needs besides the grid: the grid's origin in voxels, the voxel size
/// and the weight below which a voxel is unobserved.
struct Net {
    origin: [i32; 3],
    voxel: f32,
    min_w: u16,
}

impl Volume {
    /// Meshes one chunk into `out` (cleared first). Colours come from the voxels.
    pub fn mesh_chunk(&self, id: ChunkId, scratch: &mut ChunkScratch, out: &mut Mesh) {
        out.clear();
        let origin = id.0.map(|c| c * CHUNK_VOXELS - 1);
        if !self.gather(origin, scratch) {
            return;
        }
        scratch.cube_vertex.fill(NOT_MESHED);
        let net = Net { origin, voxel: self.p.voxel_mm, min_w: self.mesh_weight() };
        // One quad per crossing edge whose lower voxel is inside the chunk.
        for z in 1..GRID - 1 {
            for y in 1..GRID - 1 {
                for x in 1..GRID - 1 {
                    let va = grid_at(scratch, x, y, z);
                    if va.weight < net.min_w {
                        continue;
                    }
                    for axis in 0..3 {
                        net.edge_quad(scratch, out, [x, y, z], va, axis);
                    }
                }
            }
        }
    }

    /// Copies the voxels of the grid whose first voxel is `origin` from the blocks that exist
    /// (the rest stays unobserved); false when no block exists there.
    fn gather(&self, origin: [i32; 3], scratch: &mut ChunkScratch) -> bool {
        scratch.grid.fill(Voxel::default());
        let mut any = false;
        let b0 = origin.map(|c| c.div_euclid(BLOCK));
        let b1 = origin.map(|c| (c + GRID as i32 - 1).div_euclid(BLOCK));
        for bz in b0[2]..=b1[2] {
            for by in b0[1]..=b1[1] {
                for bx in b0[0]..=b1[0] {
                    let Some(&slot) = self.index.get(&[bx, by, bz]) else {
                        continue;
                    };
                    any = true;
                    copy_block(&self.blocks[slot as usize], [bx * BLOCK, by * BLOCK, bz * BLOCK], origin, scratch);
                }
            }
        }
        any
    }
}

/// Copies the voxels of the block whose first voxel is `bo` that fall inside the grid.
fn copy_block(block: &[Voxel], bo: [i32; 3], origin: [i32; 3], scratch: &mut ChunkScratch) {
    let inside = |g: i32| (0..GRID as i32).contains(&g);
    for lz in 0..BLOCK {
        let gz = bo[2] + lz - origin[2];
        if !inside(gz) {
            continue;
        }
        for ly in 0..BLOCK {
            let gy = bo[1] + ly - origin[1];
            if !inside(gy) {
                continue;
            }
            for lx in 0..BLOCK {
                let gx = bo[0] + lx - origin[0];
                if !inside(gx) {
                    continue;
                }
                scratch.grid[(gz as usize * GRID + gy as usize) * GRID + gx as usize] =
                    block[((lz * BLOCK + ly) * BLOCK + lx) as usize];
            }
        }
    }
}

impl Net {
    /// The quad of the edge from voxel `p` (distance `va`) along `axis`, if the surface
    /// crosses it and all four cubes around it have a vertex.
    fn edge_quad(&self, scratch: &mut ChunkScratch, out: &mut Mesh, p: [usize; 3], va: Voxel, axis: usize) {
        let [x, y, z] = p;
        let (nx, ny, nz) = match axis {
            0 => (x + 1, y, z),
            1 => (x, y + 1, z),
            _ => (x, y, z + 1),
        };
        let vb = grid_at(scratch, nx, ny, nz);
        if vb.weight < self.min_w {
            return;
        }
        let (da, db) = (va.distance(), vb.distance());
        if (da < 0.0) == (db < 0.0) || (da - db).abs() > MAX_JUMP {
            return;
        }
        // The four cubes around the edge, in the order that winds the quad counter-clockwise
        // about +axis.
        let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut q = [0u32; 4];
        for (k, (ib, ic)) in [(0, 0), (1, 0), (1, 1), (0, 1)].into_iter().enumerate() {
            let mut cube = [x, y, z];
            cube[b] -= ib;
            cube[c] -= ic;
            let vtx = self.vertex_of(scratch, out, cube);
            if vtx == NO_VERTEX {
                return;
            }
            q[k] = vtx;
        }
        // Outside (positive distance) on the +axis side: the winding above already faces
        // outwards.
        if db > 0.0 {
            out.indices.extend_from_slice(&[q[0], q[1], q[2], q[0], q[2], q[3]]);
        } else {
            out.indices.extend_from_slice(&[q[0], q[2], q[1], q[0], q[3], q[2]]);
        }
    }

    /// The vertex of cube `(x, y, z)`, computed on first use: the mean of its edge crossings,
    /// with the colour interpolated the same way and the normal from the trilinear gradient.
    fn vertex_of(&self, s: &mut ChunkScratch, out: &mut Mesh, [x, y, z]: [usize; 3]) -> u32 {
        let ci = cube_index(x, y, z);
        let cached = s.cube_vertex[ci];
        if cached != NOT_MESHED {
            return cached;
        }
        let mut corner = [Voxel::default(); 8];
        let mut d = [0f32; 8];
        for (k, c) in corner.iter_mut().enumerate() {
            *c = grid_at(s, x + (k & 1), y + ((k >> 1) & 1), z + ((k >> 2) & 1));
            d[k] = c.distance();
        }
        if corner.iter().any(|c| c.weight < self.min_w) {
            s.cube_vertex[ci] = NO_VERTEX;
            return NO_VERTEX;
        }
        let Some((local, rgb)) = crossings_mean(&corner, &d) else {
            s.cube_vertex[ci] = NO_VERTEX;
            return NO_VERTEX;
        };
        let normal = trilinear_normal(&d, local);
        let o = self.origin;
        let p = (Vector3::new(x as f32, y as f32, z as f32)
            + local
            + Vector3::new(o[0] as f32, o[1] as f32, o[2] as f32)
            + Vector3::repeat(0.5))
            * self.voxel;
        let idx = out.positions.len() as u32;
        out.positions.push([p.x, p.y, p.z]);
        out.normals.push([normal.x, normal.y, normal.z]);
        out.colours.push(rgb);
        s.cube_vertex[ci] = idx;
        idx
    }
}

/// The mean position (in the cube, 0 to 1 per axis) and colour of a cube's edge crossings;
/// `None` when no edge crosses the surface.
fn crossings_mean(corner: &[Voxel; 8], d: &[f32; 8]) -> Option<(Vector3<f32>, [u8; 3])> {
    let mut sum = Vector3::zeros();
    let mut rgb = [0f32; 3];
    let mut n = 0;
    for a in 0..8usize {
        for bit in [1usize, 2, 4] {
            if a & bit != 0 {
                continue;
            }
            let b = a | bit;
            if (d[a] < 0.0) == (d[b] < 0.0) || (d[a] - d[b]).abs() > MAX_JUMP {
                continue;
            }
            let t = d[a] / (d[a] - d[b]);
            let pa = Vector3::new((a & 1) as f32, ((a >> 1) & 1) as f32, ((a >> 2) & 1) as f32);
            let pb = Vector3::new((b & 1) as f32, ((b >> 1) & 1) as f32, ((b >> 2) & 1) as f32);
            sum += pa + (pb - pa) * t;
            for (acc, (ca, cb)) in rgb.iter_mut().zip(corner[a].rgb.iter().zip(&corner[b].rgb)) {
                *acc += f32::from(*ca) * (1.0 - t) + f32::from(*cb) * t;
            }
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    Some((sum / n as f32, rgb.map(|c| (c / n as f32).round().clamp(0.0, 255.0) as u8)))
}

/// The unit normal from the gradient of the trilinear interpolant of the corner distances `d`
/// at `local` (+z where the gradient vanishes).
fn trilinear_normal(d: &[f32; 8], local: Vector3<f32>) -> Vector3<f32> {
    let (fx, fy, fz) = (local.x, local.y, local.z);
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let gx = lerp(lerp(d[1] - d[0], d[3] - d[2], fy), lerp(d[5] - d[4], d[7] - d[6], fy), fz);
    let gy = lerp(lerp(d[2] - d[0], d[3] - d[1], fx), lerp(d[6] - d[4], d[7] - d[5], fx), fz);
    let gz = lerp(lerp(d[4] - d[0], d[5] - d[1], fx), lerp(d[6] - d[2], d[7] - d[3], fx), fy);
    let grad = Vector3::new(gx, gy, gz);
    if grad.norm() > 1e-12 { grad.normalize() } else { Vector3::z() }
}
