//! The bounded keyframe map: `map.capacity` slots allocated at start, each with a texture (the
//! enhanced image), a reduced depth map, pose and time.
//!
//! When the map is full, a new keyframe replaces the most redundant one, if any is redundant
//! enough, else the oldest. Redundancy is measured, not guessed: each keyframe keeps a grid of
//! surface samples (its depth lifted to the world); a sample is covered when another keyframe
//! sees the same point (in its field of view, at a consistent depth, so not occluded). A
//! keyframe whose covered fraction reaches `map.redundant_coverage` adds nothing the others
//! lack. The memory bound is `slots × (texture + depth) bytes`, stated by
//! [`KeyframeMap::memory_bound_bytes`].

use super::{DepthView, TextureMapping};
use endo_core::camera::CameraModel;
use endo_core::frame::Stamp;
use endo_core::image::{RgbImage, touched_empty};
use nalgebra::{Isometry3, Point3};
use std::time::Instant;

/// Surface samples per keyframe, on a `SAMPLES_X × SAMPLES_Y` grid.
const SAMPLES_X: usize = 16;
const SAMPLES_Y: usize = 12;

/// One keyframe: everything the mapper keeps of it.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Keyframe id from the tracker.
    pub id: u32,
    /// The keyframe's frame: sequence number, capture time, source time.
    pub stamp: Stamp,
    /// When the map stage handed it to the mapper.
    pub handed_over: Instant,
    /// `T_world_camera`.
    pub world_from_camera: Isometry3<f64>,
    /// Lens, raw-frame pixels.
    pub camera: CameraModel,
    /// Raw frame width.
    pub raw_width: u32,
    /// Raw frame height.
    pub raw_height: u32,
    /// Optics' circle in raw pixels.
    pub fov: Option<[f32; 3]>,
    /// The super-resolved image (or the preprocessed one when no enhancer ran).
    pub texture: RgbImage,
    /// Where the texture lies in the raw frame.
    pub mapping: TextureMapping,
    /// Z-depth, mm, `depth_width × depth_height`, covering the raw frame.
    pub depth: Vec<f32>,
    /// Depth map width.
    pub depth_width: u32,
    /// Depth map height.
    pub depth_height: u32,
    /// True when the texture came from an enhancer.
    pub enhanced: bool,
    samples: Vec<Point3<f32>>,
    cam_from_world: Isometry3<f32>,
}

impl Keyframe {
    /// A slot with buffers for textures up to `texture_px` and depth maps up to `depth_px`.
    pub fn with_capacity(texture_px: usize, depth_px: usize) -> Self {
        Self {
            id: 0,
            stamp: Stamp::now(),
            handed_over: Instant::now(),
            world_from_camera: Isometry3::identity(),
            camera: CameraModel { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, distortion: [0.0; 5] },
            raw_width: 0,
            raw_height: 0,
            fov: None,
            texture: RgbImage::with_capacity(texture_px),
            mapping: TextureMapping { x0: 0.0, y0: 0.0, scale: 1.0 },
            depth: touched_empty(depth_px, 0.0),
            depth_width: 0,
            depth_height: 0,
            enhanced: false,
            samples: Vec::with_capacity(SAMPLES_X * SAMPLES_Y),
            cam_from_world: Isometry3::identity(),
        }
    }

    /// The keyframe as a depth map to fuse, with its texture.
    pub fn view(&self) -> DepthView<'_> {
        DepthView {
            depth: &self.depth,
            width: self.depth_width,
            height: self.depth_height,
            raw_width: self.raw_width,
            raw_height: self.raw_height,
            camera: self.camera,
            fov: self.fov,
            world_from_camera: self.world_from_camera,
            texture: (!self.texture.is_empty()).then_some((&self.texture, self.mapping)),
        }
    }

    /// Copies `src` into this slot, reducing its depth map by the smallest whole factor that
    /// fits this slot's depth buffer (nearest sample, so depth edges stay sharp).
    pub fn copy_reduced(&mut self, src: &Keyframe) -> Result<(), endo_core::image::CapacityError> {
        self.texture.copy_from(&src.texture)?;
        let cap = self.depth.capacity().max(1);
        let (sw, sh) = (src.depth_width as usize, src.depth_height as usize);
        let mut f = 1usize;
        while (sw / f) * (sh / f) > cap {
            f += 1;
        }
        let (w, h) = (sw / f, sh / f);
        self.depth.clear();
        for y in 0..h {
            let sy = (y * f + f / 2).min(sh.saturating_sub(1));
            for x in 0..w {
                let sx = (x * f + f / 2).min(sw.saturating_sub(1));
                self.depth.push(src.depth.get(sy * sw + sx).copied().unwrap_or(0.0));
            }
        }
        self.depth_width = w as u32;
        self.depth_height = h as u32;
        self.id = src.id;
        self.stamp.seq = src.stamp.seq;
        self.stamp.t_capture = src.stamp.t_capture;
        self.stamp.t_source_s = src.stamp.t_source_s;
        self.handed_over = src.handed_over;
        self.world_from_camera = src.world_from_camera;
        self.camera = src.camera;
        self.raw_width = src.raw_width;
        self.raw_height = src.raw_height;
        self.fov = src.fov;
        self.mapping = src.mapping;
        self.enhanced = src.enhanced;
        self.refresh_samples(1.0, 1e5);
        Ok(())
    }

    /// Recomputes the surface samples and cached transform from the depth and pose.
    fn refresh_samples(&mut self, min: f32, max: f32) {
        self.cam_from_world = self.world_from_camera.cast::<f32>().inverse();
        self.samples.clear();
        let view = self.view();
        let pose = self.world_from_camera.cast::<f32>();
        let mut pts = [Point3::origin(); SAMPLES_X * SAMPLES_Y];
        let mut n = 0;
        for j in 0..SAMPLES_Y {
            for i in 0..SAMPLES_X {
                let x = ((i as f32 + 0.5) / SAMPLES_X as f32 * view.width as f32) as usize;
                let y = ((j as f32 + 0.5) / SAMPLES_Y as f32 * view.height as f32) as usize;
                let Some(d) = view.depth_at_map(x, y, min, max) else {
                    continue;
                };
                let (u, v) = view.map_to_raw(x as f32, y as f32);
                if !view.in_fov(u, v) {
                    continue;
                }
                let p = view.camera.lift(f64::from(u), f64::from(v), f64::from(d)).cast::<f32>();
                pts[n] = pose * p;
                n += 1;
            }
        }
        self.samples.extend_from_slice(&pts[..n]);
    }

    /// Where this keyframe sees world point `p`: raw pixel and camera-frame depth, if `p` is
    /// in its field of view and not hidden behind a nearer surface of its depth map.
    pub fn sees(&self, p: &Point3<f32>) -> Option<(f32, f32, f32)> {
        let c = self.cam_from_world * p;
        let view = self.view();
        let (u, v) = view.project(c.x, c.y, c.z)?;
        if !view.in_fov(u, v) {
            return None;
        }
        let d = view.depth_at_raw(u, v, 1e-3, f32::MAX)?;
        ((d - c.z).abs() <= (1.5f32).max(0.03 * c.z)).then_some((u, v, c.z))
    }

    /// The camera-frame position of world point `p`.
    pub fn to_camera(&self, p: &Point3<f32>) -> Point3<f32> {
        self.cam_from_world * p
    }

    /// Surface samples with valid depth.
    pub fn sample_count(&self) -> usize {
        self.samples.len()
    }
}

/// Why a keyframe left the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eviction {
    /// Other keyframes see what it saw.
    Redundant,
    /// The oldest, when none was redundant.
    Oldest,
}

/// What inserting a keyframe did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Insertion {
    /// Slot of the new keyframe.
    pub slot: usize,
    /// Slot, id and reason of the keyframe it replaced.
    pub evicted: Option<(usize, u32, Eviction)>,
}

/// The bounded keyframe map.
pub struct KeyframeMap {
    slots: Vec<Keyframe>,
    used: Vec<bool>,
    /// One extra slot the next keyframe is prepared in before anything is evicted.
    spare: usize,
    redundant_coverage: f64,
    /// Keyframes inserted since the start.
    pub inserted: u64,
    /// Keyframes evicted as redundant.
    pub evicted_redundant: u64,
    /// Keyframes evicted as the oldest.
    pub evicted_oldest: u64,
    texture_px: usize,
    depth_px: usize,
}

impl KeyframeMap {
    /// A map of `capacity` keyframes with textures up to `texture_px` and depth maps reduced to
    /// at most `depth_px` values; everything is allocated here.
    pub fn new(capacity: usize, redundant_coverage: f64, texture_px: usize, depth_px: usize) -> Self {
        let capacity = capacity.clamp(1, config::MAX_KEYFRAMES);
        Self {
            slots: (0..=capacity).map(|_| Keyframe::with_capacity(texture_px, depth_px)).collect(),
            used: vec![false; capacity + 1],
            spare: capacity,
            redundant_coverage,
            inserted: 0,
            evicted_redundant: 0,
            evicted_oldest: 0,
            texture_px,
            depth_px,
        }
    }

    /// Keyframes held.
    pub fn len(&self) -> usize {
        self.used.iter().filter(|&&u| u).count()
    }
    /// True when no keyframe is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Most keyframes held.
    pub fn capacity(&self) -> usize {
        self.slots.len() - 1
    }
    /// Bytes of keyframe buffers, allocated at start: the map's memory bound.
    pub fn memory_bound_bytes(&self) -> usize {
        self.slots.len() * (3 * self.texture_px + 4 * self.depth_px + std::mem::size_of::<Keyframe>())
    }
    /// The keyframe in `slot`, if that slot is in use.
    pub fn get(&self, slot: usize) -> Option<&Keyframe> {
        self.used.get(slot).copied().unwrap_or(false).then(|| &self.slots[slot])
    }
    /// `(slot, keyframe)` of every keyframe held, in slot order (allocation-free).
    pub fn held(&self) -> impl Iterator<Item = (usize, &Keyframe)> {
        self.slots.iter().enumerate().filter(|(i, _)| self.used[*i])
    }

    /// `(slot, keyframe)` of every keyframe held, oldest id first.
    pub fn iter(&self) -> impl Iterator<Item = (usize, &Keyframe)> {
        let mut v: Vec<(usize, &Keyframe)> = self.slots.iter().enumerate().filter(|(i, _)| self.used[*i]).collect();
        v.sort_by_key(|(_, k)| k.id);
        v.into_iter()
    }

    /// Fraction of `slot`'s samples that some other held keyframe (or `extra`) sees.
    fn coverage(&self, slot: usize, extra: Option<usize>) -> f64 {
        let k = &self.slots[slot];
        if k.samples.is_empty() {
            return 1.0;
        }
        let other = |j: usize| j != slot && (self.used[j] || Some(j) == extra);
        let seen = k
            .samples
            .iter()
            .filter(|p| (0..self.slots.len()).any(|j| other(j) && self.slots[j].sees(p).is_some()))
            .count();
        seen as f64 / k.samples.len() as f64
    }

    /// Redundancy of every held keyframe: `(slot, covered fraction)`.
    pub fn redundancy(&self) -> Vec<(usize, f64)> {
        (0..self.slots.len()).filter(|&i| self.used[i]).map(|i| (i, self.coverage(i, None))).collect()
    }

    /// Inserts a copy of `kf` (depth reduced to fit), evicting one keyframe when full.
    pub fn insert(&mut self, kf: &Keyframe) -> Result<Insertion, endo_core::image::CapacityError> {
        let spare = self.spare;
        self.slots[spare].copy_reduced(kf)?;
        let evicted = if self.len() < self.capacity() {
            None
        } else {
            let mut best: Option<(usize, f64)> = None;
            for i in (0..self.slots.len()).filter(|&i| self.used[i]) {
                let c = self.coverage(i, Some(spare));
                if best.is_none_or(|(_, b)| c > b) {
                    best = Some((i, c));
                }
            }
            let redundant = best.filter(|&(_, c)| c >= self.redundant_coverage).map(|(i, _)| i);
            let (victim, why) = match redundant {
                Some(i) => (i, Eviction::Redundant),
                None => {
                    let oldest =
                        (0..self.slots.len()).filter(|&i| self.used[i]).min_by_key(|&i| self.slots[i].id).unwrap_or(0);
                    (oldest, Eviction::Oldest)
                }
            };
            match why {
                Eviction::Redundant => self.evicted_redundant += 1,
                Eviction::Oldest => self.evicted_oldest += 1,
            }
            self.used[victim] = false;
            Some((victim, self.slots[victim].id, why))
        };
        self.used[spare] = true;
        self.inserted += 1;
        // The next spare: a free slot (the evicted one when the map was full).
        self.spare = (0..self.slots.len()).find(|&i| !self.used[i]).unwrap_or(spare);
        Ok(Insertion { slot: spare, evicted })
    }

    /// Gives the held keyframe of frame `seq` a new texture of the same crop, `scale` times the
    /// raw resolution (a refined, super-resolved one). Returns its slot, or `None` when no held
    /// keyframe is that frame.
    pub fn replace_texture(
        &mut self,
        seq: u64,
        texture: &RgbImage,
        scale: u32,
    ) -> Result<Option<usize>, endo_core::image::CapacityError> {
        let Some(slot) = (0..self.slots.len()).find(|&i| self.used[i] && self.slots[i].stamp.seq == seq) else {
            return Ok(None);
        };
        let k = &mut self.slots[slot];
        k.texture.copy_from(texture)?;
        k.mapping.scale = scale.max(1) as f32;
        k.enhanced = true;
        Ok(Some(slot))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    const W: u32 = 80;
    const H: u32 = 60;

    /// A keyframe looking at a wall 50 mm in front of it.
    fn keyframe(id: u32, pose: Isometry3<f64>) -> Keyframe {
        let mut k = Keyframe::with_capacity((W * H) as usize, (W * H) as usize);
        k.id = id;
        k.world_from_camera = pose;
        k.camera = CameraModel { fx: 60.0, fy: 60.0, cx: 39.5, cy: 29.5, distortion: [0.0; 5] };
        k.raw_width = W;
        k.raw_height = H;
        k.texture.set_size(W, H).expect("fits");
        k.depth.resize((W * H) as usize, 50.0);
        k.depth_width = W;
        k.depth_height = H;
        k
    }

    fn turned(deg: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_euler_angles(0.0, deg.to_radians(), 0.0))
    }

    #[test]
    fn a_view_the_others_cover_is_evicted_first() {
        let mut map = KeyframeMap::new(2, 0.8, (W * H) as usize, (W * H) as usize / 4);
        map.insert(&keyframe(1, turned(0.0))).expect("fits");
        map.insert(&keyframe(2, turned(90.0))).expect("fits");
        // Nearly the first view again: keyframe 1 is now redundant, 2 is not.
        let ins = map.insert(&keyframe(3, Isometry3::translation(0.5, 0.0, 0.0))).expect("fits");
        assert_eq!(ins.evicted.map(|e| (e.1, e.2)), Some((1, Eviction::Redundant)));
        assert_eq!(map.len(), 2);
        let ids: Vec<u32> = map.iter().map(|(_, k)| k.id).collect();
        assert_eq!(ids, vec![2, 3]);
    }

    #[test]
    fn without_redundancy_the_oldest_goes() {
        let mut map = KeyframeMap::new(2, 0.8, (W * H) as usize, (W * H) as usize / 4);
        for (id, deg) in [(1, 0.0), (2, 90.0), (3, 180.0), (4, 270.0)] {
            map.insert(&keyframe(id, turned(deg))).expect("fits");
        }
        let ids: Vec<u32> = map.iter().map(|(_, k)| k.id).collect();
        assert_eq!(ids, vec![3, 4]);
        assert_eq!((map.evicted_oldest, map.evicted_redundant), (2, 0));
        // Depth was reduced to fit the slots: half resolution on each axis.
        let (_, k) = map.iter().next().expect("one");
        assert_eq!((k.depth_width, k.depth_height), (W / 2, H / 2));
        assert!(k.sample_count() > 100);
    }
}
