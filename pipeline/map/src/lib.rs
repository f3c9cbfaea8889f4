//! The keyframe map of endo-edge: bounded keyframes, a voxel-block TSDF, surface-nets chunks with
//! stable ids, and GLB and PLY files.
//!
//! The keyframe path after the enhancer: depth fused into a voxel-block TSDF, and mesh chunks
//! re-meshed only where new keyframes touched.
//!
//! - [`keyframes`]: the map, a fixed number of preallocated keyframe slots (pose, texture,
//!   reduced depth, time), evicting the most redundant keyframe first, then the oldest.
//! - [`volume`]: the TSDF, its block budget, surface-nets meshing of chunks.
//! - [`mapper`]: the `map` stage, which hands keyframes to a mapper thread through a small
//!   newest-wins inbox so that fusion never holds the frame pipeline, and the mapper itself.
//! - [`atlas`]: each chunk's texture atlas, crops of the keyframes that see it best.
//! - [`encode`]: binary glTF (GLB) and PLY.
//!
//! Surface metrics against a reference live in `endo-eval`.
#![forbid(unsafe_code)]

pub mod atlas;
pub mod encode;
pub mod keyframes;
pub mod mapper;
pub mod volume;

pub use keyframes::{Keyframe, KeyframeMap};
pub use mapper::{ChunkSink, ChunkUpdate, MapCounters, MapStage, MapState, MapperHandle, TextureRefiner, mapper};
pub use volume::{ChunkId, Mesh, Volume, VolumeParams};

use endo_core::camera::CameraModel;
use endo_core::image::RgbImage;
use nalgebra::Isometry3;

/// Where a texture lies relative to the raw frame: raw pixel `(u, v)` is texture pixel
/// `((u + 0.5 - x0) · scale - 0.5, (v + 0.5 - y0) · scale - 0.5)` (a crop, then an upscale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextureMapping {
    /// Left column of the crop in the raw frame.
    pub x0: f32,
    /// Top row of the crop in the raw frame.
    pub y0: f32,
    /// Upscaling factor of the texture over the crop.
    pub scale: f32,
}

/// A depth map with everything needed to fuse it: camera, pose, field of view, and optionally
/// a colour texture.
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    /// Z-depth in millimetres, row-major, `width × height`; 0 or NaN = unknown. The map covers
    /// the whole raw frame at its own resolution.
    pub depth: &'a [f32],
    /// Depth map width.
    pub width: u32,
    /// Depth map height.
    pub height: u32,
    /// Raw frame width (the camera model's pixels).
    pub raw_width: u32,
    /// Raw frame height.
    pub raw_height: u32,
    /// The lens, in raw-frame pixels.
    pub camera: CameraModel,
    /// The optics' circle `(cx, cy, r)` in raw pixels; outside it nothing is seen.
    pub fov: Option<[f32; 3]>,
    /// `T_world_camera`, millimetres.
    pub world_from_camera: Isometry3<f64>,
    /// Colour for the voxels, with where it lies in the raw frame.
    pub texture: Option<(&'a RgbImage, TextureMapping)>,
}

impl DepthView<'_> {
    /// True when the sizes agree and the pose is finite; anything else is refused whole.
    pub fn is_consistent(&self) -> bool {
        let n = self.width as usize * self.height as usize;
        n > 0
            && self.depth.len() >= n
            && self.raw_width > 0
            && self.raw_height > 0
            && self.world_from_camera.translation.vector.iter().all(|v| v.is_finite())
            && self.world_from_camera.rotation.coords.iter().all(|v| v.is_finite())
            && [self.camera.fx, self.camera.fy, self.camera.cx, self.camera.cy].iter().all(|v| v.is_finite())
            && self.camera.fx > 0.0
            && self.camera.fy > 0.0
    }

    /// Depth at map pixel `(x, y)` when it is finite and within `min..=max`.
    #[inline]
    pub fn depth_at_map(&self, x: usize, y: usize, min: f32, max: f32) -> Option<f32> {
        let d = *self.depth.get(y * self.width as usize + x)?;
        (d >= min && d <= max).then_some(d)
    }

    /// The raw-frame pixel at the centre of map pixel `(x, y)`.
    #[inline]
    pub fn map_to_raw(&self, x: f32, y: f32) -> (f32, f32) {
        let sx = self.raw_width as f32 / self.width as f32;
        let sy = self.raw_height as f32 / self.height as f32;
        ((x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5)
    }

    /// Depth of the map pixel nearest to raw pixel `(u, v)`, within `min..=max`.
    #[inline]
    pub fn depth_at_raw(&self, u: f32, v: f32, min: f32, max: f32) -> Option<f32> {
        let sx = self.width as f32 / self.raw_width as f32;
        let sy = self.height as f32 / self.raw_height as f32;
        let x = ((u + 0.5) * sx - 0.5).round();
        let y = ((v + 0.5) * sy - 0.5).round();
        if !(x >= 0.0 && y >= 0.0 && x < self.width as f32 && y < self.height as f32) {
            return None;
        }
        self.depth_at_map(x as usize, y as usize, min, max)
    }

    /// True inside the raw frame and the optics' circle.
    #[inline]
    pub fn in_fov(&self, u: f32, v: f32) -> bool {
        if !(u >= 0.0 && v >= 0.0 && u <= (self.raw_width - 1) as f32 && v <= (self.raw_height - 1) as f32) {
            return false;
        }
        match self.fov {
            Some([cx, cy, r]) if r > 0.0 => (u - cx) * (u - cx) + (v - cy) * (v - cy) <= r * r,
            _ => true,
        }
    }

    /// The raw pixel where camera-frame point `(x, y, z)` is seen (`z > 0`).
    #[inline]
    pub fn project(&self, x: f32, y: f32, z: f32) -> Option<(f32, f32)> {
        if z <= 0.0 {
            return None;
        }
        let (nx, ny) = (x / z, y / z);
        if self.camera.is_distorted() {
            // Beyond this the polynomial model folds back; nothing real is seen there.
            if nx * nx + ny * ny > 4.0 {
                return None;
            }
            let p = self.camera.project_normalised(f64::from(nx), f64::from(ny));
            Some((p.x as f32, p.y as f32))
        } else {
            Some((
                self.camera.fx as f32 * nx + self.camera.cx as f32,
                self.camera.fy as f32 * ny + self.camera.cy as f32,
            ))
        }
    }

    /// Texture colour at raw pixel `(u, v)`, bilinear, if a texture is attached and covers it.
    #[inline]
    pub fn colour_at_raw(&self, u: f32, v: f32) -> Option<[u8; 3]> {
        let (img, m) = self.texture?;
        sample_texture(img, &m, u, v)
    }
}

/// Bilinear colour of `img` at raw pixel `(u, v)` through mapping `m`.
pub fn sample_texture(img: &RgbImage, m: &TextureMapping, u: f32, v: f32) -> Option<[u8; 3]> {
    let tx = (u + 0.5 - m.x0) * m.scale - 0.5;
    let ty = (v + 0.5 - m.y0) * m.scale - 0.5;
    let (w, h) = (img.width() as f32, img.height() as f32);
    if !(tx >= 0.0 && ty >= 0.0 && tx <= w - 1.0 && ty <= h - 1.0) {
        return None;
    }
    let (x0, y0) = (tx.floor() as u32, ty.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(img.width() - 1), (y0 + 1).min(img.height() - 1));
    let (fx, fy) = (tx - x0 as f32, ty - y0 as f32);
    let (a, b, c, d) = (img.pixel(x0, y0), img.pixel(x1, y0), img.pixel(x0, y1), img.pixel(x1, y1));
    let mut out = [0u8; 3];
    for i in 0..3 {
        let top = f32::from(a[i]) * (1.0 - fx) + f32::from(b[i]) * fx;
        let bot = f32::from(c[i]) * (1.0 - fx) + f32::from(d[i]) * fx;
        out[i] = (top * (1.0 - fy) + bot * fy).round().clamp(0.0, 255.0) as u8;
    }
    Some(out)
}
