//! The simulated endoscope of endo-edge: a procedural body cavity, a held tool, camera motion and
//! ground truth.
//!
//! A [`Simulator`] renders 640×480 (or any size) RGB frames of a wet, vessel-textured cavity seen
//! through a scope with its light at the lens, a circular field of view, vignetting and sensor
//! noise; with each frame it knows the camera pose, metric depth, the intrinsics and the tool
//! mask, and it can render the same view at 2× and 4× for super-resolution work. Everything is a
//! pure function of the seed and the frame number.
//!
//! ```
//! use hil_sim::Simulator;
//! let mut cfg = config::Config::default();
//! cfg.source.width = 160;
//! cfg.source.height = 120;
//! let sim = Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
//! let frame = sim.render_frame(0, 1);
//! assert_eq!(frame.rgb.len(), 160 * 120 * 3);
//! assert!(frame.depth_mm.iter().any(|&z| z > 20.0 && z < 150.0));
//! ```
#![forbid(unsafe_code)]

pub mod export;
pub mod motion;
pub mod noise;
pub mod render;
pub mod scene;
mod source;
pub mod surgical;

pub use export::{ExportOptions, ExportSummary, export_sequence};
pub use motion::Motion;
pub use render::{MAX_SHUTTER_SAMPLES, RayTable, Renderer, Shutter, Target, View};
pub use scene::Scene;
pub use source::SimSource;
pub use surgical::SurgicalOptions;

use config::{SimConfig, SimLook};
use endo_core::frame::Intrinsics;
use nalgebra::Isometry3;
use std::sync::Mutex;

/// The simulated endoscope: a scene, a lens and a camera path.
pub struct Simulator {
    scene: Scene,
    motion: Motion,
    rays: RayTable,
    intrinsics: Intrinsics,
    fps: f64,
    noise_sigma: f32,
    fov_radius: f64,
    seed: u64,
    flat_light: bool,
    /// Share of the frame interval the shutter is open (0: instant).
    motion_blur: f64,
}

/// One rendered frame and its ground truth, in owned buffers.
#[derive(Debug, Clone)]
pub struct SimFrame {
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Z-depth in mm, 0 outside the field of view.
    pub depth_mm: Vec<f32>,
    /// 255 on the tool.
    pub tool_mask: Vec<u8>,
    /// The intrinsics of this image.
    pub intrinsics: Intrinsics,
    /// `world_from_camera`.
    pub world_from_camera: Isometry3<f64>,
    /// Scene time in seconds.
    pub time_s: f64,
}

/// The simulated lens's distortion, `[k1, k2, p1, p2, k3]` (OpenCV's model): the radial
/// `sim.lens_k1` and `sim.lens_k2`, no tangential part. Every frame's intrinsics carry it.
pub fn lens_distortion(cfg: &SimConfig) -> [f64; 5] {
    [cfg.lens_k1, cfg.lens_k2, 0.0, 0.0, 0.0]
}

impl Simulator {
    /// A simulator producing `width × height` frames at `fps`.
    pub fn new(cfg: &SimConfig, width: u32, height: u32, fps: f64) -> Self {
        let fx = f64::from(width) / 2.0 / (cfg.hfov_deg.to_radians() / 2.0).tan();
        let intrinsics = Intrinsics {
            fx,
            fy: fx,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
            width,
            height,
            distortion: lens_distortion(cfg),
        };
        let rays = RayTable::with_vignetting(&intrinsics, (cfg.fov_radius * f64::from(height)) as f32, !cfg.flat_light);
        let scene = match cfg.look {
            SimLook::Classic => Scene::new(cfg.seed, cfg.breathing, cfg.tool),
            SimLook::Surgical => {
                let opts = SurgicalOptions { smoke: cfg.smoke as f32, blood: cfg.blood as f32 };
                Scene::surgical(cfg.seed, cfg.breathing, cfg.tool, &opts)
            }
        };
        // The surgical look draws the sensor's noise per seed around the configured level.
        let noise_gain = scene.surgical.as_ref().map_or(1.0, |sg| sg.noise_gain);
        Self {
            rays,
            scene: scene.with_flat_light(cfg.flat_light).with_tool_motion(cfg.tool_moves),
            motion: Motion::new(cfg.profile, cfg.seed),
            intrinsics,
            fps,
            noise_sigma: cfg.noise_sigma as f32 * noise_gain,
            fov_radius: cfg.fov_radius,
            seed: cfg.seed,
            flat_light: cfg.flat_light,
            motion_blur: cfg.motion_blur,
        }
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }
    /// The camera path.
    pub fn motion(&self) -> &Motion {
        &self.motion
    }
    /// Intrinsics of the native frames.
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }
    /// The camera rays of the native frames.
    pub fn rays(&self) -> &RayTable {
        &self.rays
    }

    /// Camera rays for views at `scale` × the native resolution (computed now for scales
    /// other than 1).
    pub fn rays_at(&self, scale: u32) -> std::borrow::Cow<'_, RayTable> {
        if scale == 1 {
            std::borrow::Cow::Borrowed(&self.rays)
        } else {
            let view = self.view(0, scale);
            std::borrow::Cow::Owned(RayTable::with_vignetting(&view.intrinsics, view.fov_radius_px, !self.flat_light))
        }
    }

    /// Frames per second of the simulated clock.
    pub fn fps(&self) -> f64 {
        self.fps
    }
    /// Scene time of frame `seq`.
    pub fn time_of(&self, seq: u64) -> f64 {
        seq as f64 / self.fps
    }

    /// The view of frame `seq` at `scale` × the native resolution. Only native frames carry
    /// sensor noise: the 2× and 4× views are the clean ground truth.
    pub fn view(&self, seq: u64, scale: u32) -> View {
        let t = self.time_of(seq);
        let intrinsics = if scale == 1 { self.intrinsics } else { self.intrinsics.scaled(scale) };
        let open_s = self.motion_blur / self.fps;
        let shutter = (scale == 1 && open_s > 0.0).then(|| {
            let (from, to) = (t - open_s / 2.0, t + open_s / 2.0);
            // Enough sub-exposures that the image moves about a pixel between two of them:
            // the sweep in pixels from the rotation and from the eye's travel seen at a near
            // 30 mm, over the whole exposure.
            let (a, b) = (self.motion.pose(from), self.motion.pose(to));
            let d = a.inverse() * b;
            let px = self.intrinsics.fx * (d.rotation.angle() + d.translation.vector.norm() / 30.0);
            Shutter::sampled(px.ceil() as usize + 1, t, open_s, |s| self.motion.pose(s))
        });
        View {
            shutter,
            intrinsics,
            world_from_camera: self.motion.pose(t),
            time_s: t,
            fov_radius_px: (self.fov_radius * f64::from(intrinsics.height)) as f32,
            noise_sigma: if scale == 1 { self.noise_sigma } else { 0.0 },
            noise_key: noise::hash((seq as u32) ^ noise::hash(self.seed as u32 ^ 0x5e45)),
        }
    }

    /// Renders frame `seq` at `scale` × resolution into owned buffers, using `threads` threads.
    pub fn render_frame(&self, seq: u64, scale: u32) -> SimFrame {
        self.render_frame_threads(seq, scale, 1)
    }

    /// As [`Simulator::render_frame`], splitting the rows over `threads` threads.
    pub fn render_frame_threads(&self, seq: u64, scale: u32, threads: usize) -> SimFrame {
        let view = self.view(seq, scale);
        let k = view.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        let mut mask = vec![0u8; w * h];
        let rays = self.rays_at(scale);
        render_parallel(
            &Renderer::new(&self.scene),
            &view,
            &rays,
            &mut rgb,
            Some(&mut depth),
            Some(&mut mask),
            threads,
        );
        SimFrame {
            rgb,
            depth_mm: depth,
            tool_mask: mask,
            intrinsics: k,
            world_from_camera: view.world_from_camera,
            time_s: view.time_s,
        }
    }
}

/// Renders `view` into full-image buffers on `threads` scoped threads.
///
/// The rows are handed out one block of [`render::GUESS_BLOCK`] rows at a time to whichever
/// thread is free, not as one fixed band per thread: the work per row varies a lot (a near
/// organ, the tool, the deep cavity behind the liver in the surgical look), and with fixed bands
/// one thread would wait for the other. Blocks restart the ray cast's guesses, so the bytes do
/// not depend on which thread renders which block.
pub fn render_parallel(
    renderer: &Renderer<'_>,
    view: &View,
    rays: &RayTable,
    rgb: &mut [u8],
    depth: Option<&mut [f32]>,
    mask: Option<&mut [u8]>,
    threads: usize,
) {
    let (w, h) = (view.intrinsics.width as usize, view.intrinsics.height as usize);
    let block = render::GUESS_BLOCK as usize;
    let threads = threads.clamp(1, h.div_ceil(block).max(1));
    if threads == 1 || w == 0 {
        let mut t = Target { rgb, depth, mask };
        renderer.render_rows(view, rays, 0, h as u32, &mut t);
        return;
    }
    let blocks = Mutex::new(row_blocks(w, rgb, depth, mask));
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                renderer.render_bands(view, rays, || blocks.lock().ok()?.next());
            });
        }
    });
}

/// The image's blocks of [`render::GUESS_BLOCK`] rows in order: each block's first row, its row
/// count and its part of the buffers (images `w` pixels wide).
pub(crate) fn row_blocks<'t>(
    w: usize,
    rgb: &'t mut [u8],
    depth: Option<&'t mut [f32]>,
    mask: Option<&'t mut [u8]>,
) -> impl Iterator<Item = (u32, u32, Target<'t>)> + Send {
    let block = render::GUESS_BLOCK as usize * w.max(1);
    let depth =
        depth.into_iter().flat_map(move |d| d.chunks_mut(block)).map(Some).chain(std::iter::repeat_with(|| None));
    let mask = mask.into_iter().flat_map(move |m| m.chunks_mut(block)).map(Some).chain(std::iter::repeat_with(|| None));
    rgb.chunks_mut(block * 3).zip(depth).zip(mask).enumerate().map(move |(i, ((rgb, depth), mask))| {
        let rows = (rgb.len() / (3 * w.max(1))) as u32;
        ((i * render::GUESS_BLOCK as usize) as u32, rows, Target { rgb, depth, mask })
    })
}
