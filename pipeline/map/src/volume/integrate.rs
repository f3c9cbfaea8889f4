//! Projective integration of a depth map: blocks allocated along each ray within the truncation
//! band, then every voxel of the touched blocks projected into the depth map and averaged.

use super::{BLOCK, BlockKey, IntegrationStats, Volume, Voxel, WORLD_LIMIT_MM};
use crate::DepthView;
use nalgebra::{Isometry3, Matrix3, Vector3};

/// A block's voxels seen from the camera: the rotation's columns scaled to one voxel, and the
/// band, so that every voxel's camera coordinates are one addition away.
struct VoxelProjection {
    rx: Vector3<f32>,
    ry: Vector3<f32>,
    rz: Vector3<f32>,
    trunc: f32,
    max_w: f32,
}

impl Volume {
    /// Fuses one depth map. Invalid depth (0, NaN, out of range, outside the field of view)
    /// is skipped; a map with no valid depth changes nothing and marks no chunk.
    pub fn integrate(&mut self, view: &DepthView<'_>) -> IntegrationStats {
        let mut stats = IntegrationStats::default();
        if !view.is_consistent() {
            return stats;
        }
        self.integration = self.integration.wrapping_add(1).max(1);
        self.touched.clear();
        let pose = view.world_from_camera.cast::<f32>();
        self.allocate_along_rays(view, &pose, &mut stats);
        if stats.pixels == 0 {
            return stats;
        }
        let voxel = self.p.voxel_mm;
        let block_mm = voxel * BLOCK as f32;
        let cam_from_world = pose.inverse();
        let r: Matrix3<f32> = cam_from_world.rotation.to_rotation_matrix().into_inner();
        let t = cam_from_world.translation.vector;
        let proj = VoxelProjection {
            rx: r.column(0) * voxel,
            ry: r.column(1) * voxel,
            rz: r.column(2) * voxel,
            trunc: self.p.truncation_voxels * voxel,
            max_w: f32::from(self.p.max_weight),
        };
        let touched = std::mem::take(&mut self.touched);
        for &slot in &touched {
            let key = self.meta[slot as usize].key;
            let origin =
                Vector3::new(key[0] as f32, key[1] as f32, key[2] as f32) * block_mm + Vector3::repeat(0.5 * voxel);
            let base = r * origin + t;
            let (min_mm, max_mm) = (self.p.min_depth_mm, self.p.max_depth_mm);
            update_block(&mut self.blocks[slot as usize], base, &proj, view, min_mm, max_mm);
        }
        stats.blocks = touched.len();
        let before = self.mesh_weight();
        self.fused = self.fused.saturating_add(1);
        if self.mesh_weight() != before {
            // The threshold rose: every chunk meshed at the lower one is meshed again, not only
            // those this map touched (the set holds as many chunks as there are blocks).
            for key in self.index.keys() {
                self.dirty.insert(super::ChunkId::of_block(*key));
            }
        } else {
            for &slot in &touched {
                self.mark_block_dirty(self.meta[slot as usize].key);
            }
        }
        self.touched = touched;
        stats
    }

    /// Touches every block that a valid depth pixel's ray crosses within the truncation band,
    /// sampled at most half a block apart.
    fn allocate_along_rays(&mut self, view: &DepthView<'_>, pose: &Isometry3<f32>, stats: &mut IntegrationStats) {
        let voxel = self.p.voxel_mm;
        let trunc = self.p.truncation_voxels * voxel;
        let block_mm = voxel * BLOCK as f32;
        let (dw, dh) = (view.width as usize, view.height as usize);
        let stride = self.p.depth_stride as usize;
        // Steps along the ray through the band, at most half a block apart.
        let steps = ((2.0 * trunc / (0.5 * block_mm)).ceil() as usize).max(1);
        for y in (0..dh).step_by(stride) {
            for x in (0..dw).step_by(stride) {
                let Some(d) = view.depth_at_map(x, y, self.p.min_depth_mm, self.p.max_depth_mm) else {
                    continue;
                };
                let (u, v) = view.map_to_raw(x as f32, y as f32);
                if !view.in_fov(u, v) {
                    continue;
                }
                stats.pixels += 1;
                let (nx, ny) = view.camera.undistort(f64::from(u), f64::from(v));
                let ray = Vector3::new(nx as f32, ny as f32, 1.0);
                let mut last: Option<BlockKey> = None;
                for k in 0..=steps {
                    let z = d - trunc + 2.0 * trunc * k as f32 / steps as f32;
                    if z <= 0.0 {
                        continue;
                    }
                    let pw = pose * nalgebra::Point3::from(ray * z);
                    // Beyond a kilometre is not anatomy; it also keeps every index in range.
                    if !pw.coords.iter().all(|c| c.abs() < WORLD_LIMIT_MM) {
                        continue;
                    }
                    let b = [
                        (pw.x / block_mm).floor() as i32,
                        (pw.y / block_mm).floor() as i32,
                        (pw.z / block_mm).floor() as i32,
                    ];
                    // Neighbouring samples of a ray mostly fall in the same block.
                    if last != Some(b) {
                        self.touch(b, stats);
                        last = Some(b);
                    }
                }
            }
        }
    }
}

/// Updates the voxels of one block whose first voxel centre is at `base` in camera
/// coordinates: the running average of `clamp((d - z) / τ, ≤ 1)`, the colour near the surface,
/// and the weight; voxels more than τ behind the surface are left alone.
fn update_block(
    block: &mut [Voxel],
    base: Vector3<f32>,
    proj: &VoxelProjection,
    view: &DepthView<'_>,
    min_mm: f32,
    max_mm: f32,
) {
    let trunc = proj.trunc;
    for z in 0..BLOCK as usize {
        for y in 0..BLOCK as usize {
            let row = base + proj.rz * z as f32 + proj.ry * y as f32;
            for x in 0..BLOCK as usize {
                let pc = row + proj.rx * x as f32;
                if pc.z <= 0.0 {
                    continue;
                }
                let Some((u, v)) = view.project(pc.x, pc.y, pc.z) else {
                    continue;
                };
                if !view.in_fov(u, v) {
                    continue;
                }
                let Some(d) = view.depth_at_raw(u, v, min_mm, max_mm) else {
                    continue;
                };
                let sdf = d - pc.z;
                if sdf < -trunc {
                    continue;
                }
                let vx = &mut block[(z * BLOCK as usize + y) * BLOCK as usize + x];
                fuse_voxel(
                    vx,
                    sdf,
                    trunc,
                    proj.max_w,
                    (sdf.abs() < 0.5 * trunc).then(|| view.colour_at_raw(u, v)).flatten(),
                );
            }
        }
    }
}

/// One observation of a voxel: signed distance `sdf` (mm), colour when near the surface.
fn fuse_voxel(vx: &mut Voxel, sdf: f32, trunc: f32, max_w: f32, colour: Option<[u8; 3]>) {
    let tsdf = (sdf / trunc).min(1.0);
    let w = f32::from(vx.weight);
    let old = f32::from(vx.tsdf) / 32767.0;
    let new = (old * w + tsdf) / (w + 1.0);
    vx.tsdf = (new * 32767.0).round().clamp(-32767.0, 32767.0) as i16;
    if let Some(c) = colour {
        for (o, n) in vx.rgb.iter_mut().zip(c) {
            *o = ((f32::from(*o) * w + f32::from(n)) / (w + 1.0)).round().clamp(0.0, 255.0) as u8;
        }
    }
    vx.weight = (w + 1.0).min(max_w) as u16;
}
