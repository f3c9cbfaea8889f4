//! The renderer: one ray per pixel against the tool and the wall, shaded as an endoscope sees
//! tissue — a light at the lens with inverse-square falloff, wet specular highlights, vessels,
//! vignetting inside a circular field of view, and sensor noise.
//!
//! Texture detail is procedural and band-limited by each pixel's footprint, so a frame rendered
//! at 2× or 4× shows real finer detail rather than an interpolated copy.

use crate::noise::{RowRng4, fast_atan2, hash, value2};
use crate::scene::{DETAIL_FREQ, Detail4, JAW_LEN, Scene, Tool, ToolKind, ToolPart, WallSample4};
use crate::surgical::Surgical;
use endo_core::frame::Intrinsics;
use nalgebra::{Isometry3, Point3, Vector3};
use std::f32::consts::PI;

/// Light power: a face-on wall at 60 mm with albedo 0.8 renders at about 60% of white.
const LIGHT: f32 = 2600.0;
/// Rows between restarts of the ray-cast guesses: the blocks of rows that threads share out.
pub const GUESS_BLOCK: u32 = 16;
/// Widest image rendered (4× of 1024 columns).
pub const MAX_WIDTH: usize = 4096;
/// Wall distance tolerance of the ray cast, mm.
const TOL: f32 = 1e-2;
/// Farthest a ray is marched when the cast's iteration does not settle, mm.
const MARCH_MAX_MM: f32 = 1000.0;
/// Light scattered back from the rest of the cavity.
const AMBIENT: f32 = 0.05;
/// The light of every surface under [`crate::Scene::with_flat_light`]: about what the lens
/// light gives a surface facing it 60 mm away.
const FLAT_LIGHT: f32 = 0.7;

/// What to draw besides the colour image.
pub struct Target<'a> {
    /// RGB8, `3 × width × rows` bytes.
    pub rgb: &'a mut [u8],
    /// Z-depth in millimetres (0 outside the field of view), `width × rows`, if wanted.
    pub depth: Option<&'a mut [f32]>,
    /// 255 where the tool is seen, `width × rows`, if wanted.
    pub mask: Option<&'a mut [u8]>,
}

/// One view to render.
#[derive(Debug, Clone, Copy)]
pub struct View {
    /// Pinhole intrinsics of the image to produce.
    pub intrinsics: Intrinsics,
    /// `world_from_camera`.
    pub world_from_camera: Isometry3<f64>,
    /// Scene time in seconds (breathing).
    pub time_s: f64,
    /// Field-of-view circle radius in pixels of this image; centred on the image.
    pub fov_radius_px: f32,
    /// Sensor noise, standard deviation in 8-bit levels (0 for a clean image).
    pub noise_sigma: f32,
    /// Key of the noise pattern (the frame number): the same key gives the same noise.
    pub noise_key: u32,
    /// Motion blur: where the open shutter is sampled. `None`: an instant exposure.
    pub shutter: Option<Shutter>,
}

/// Most sub-exposures of a blurred frame.
pub const MAX_SHUTTER_SAMPLES: usize = 15;

/// The sub-exposures of a blurred frame: poses and scene times in order, an odd number of them,
/// the middle one the frame's own `world_from_camera` at `time_s`. The image is their mean
/// radiance; depth and mask are the middle one's.
#[derive(Debug, Clone, Copy)]
pub struct Shutter {
    samples: [(Isometry3<f64>, f64); MAX_SHUTTER_SAMPLES],
    n: usize,
}

impl Shutter {
    /// `n` sub-exposures (made odd, 3 to [`MAX_SHUTTER_SAMPLES`]) evenly over an exposure of
    /// `open_s` seconds centred on `mid_s` (the middle one exactly at `mid_s`).
    pub fn sampled(n: usize, mid_s: f64, open_s: f64, pose: impl Fn(f64) -> Isometry3<f64>) -> Self {
        let n = (n | 1).clamp(3, MAX_SHUTTER_SAMPLES);
        let samples = std::array::from_fn(|i| {
            let t = mid_s + open_s * (i.min(n - 1) as f64 / (n - 1) as f64 - 0.5);
            (pose(t), t)
        });
        Self { samples, n }
    }

    /// The sub-exposures, in order.
    pub fn samples(&self) -> &[(Isometry3<f64>, f64)] {
        &self.samples[..self.n]
    }
}

/// Brightness of surgical smoke lit by the lens light, before the look's light gain.
const SMOKE_VEIL: f32 = 0.45;
/// Colour of the light a metal instrument reflects: the tissue around it.
const METAL_SHEEN: [f32; 3] = [1.0, 0.8, 0.74];

/// What the shading of four wall hits shares between the looks: the table samples, the bumped
/// normal, the pixel footprints, the distances and the ray directions.
#[derive(Clone, Copy)]
struct WallGeometry4 {
    smp: WallSample4,
    det: Detail4,
    nb: [F4; 3],
    nb_inv: F4,
    ktp: F4,
    ktv: F4,
    fp: F4,
    s: F4,
    d: [F4; 3],
}

/// Linear light to sRGB-like 8-bit, through a table.
struct Tone {
    lut: Box<[u8; TONE_STEPS]>,
}

const TONE_STEPS: usize = 4096;
/// Linear values above this saturate.
const TONE_MAX: f32 = 1.0;

impl Tone {
    fn new() -> Self {
        let lut = Box::new(std::array::from_fn(|i| {
            let x = i as f32 / (TONE_STEPS - 1) as f32 * TONE_MAX;
            (255.0 * x.powf(1.0 / 2.2) + 0.5).min(255.0) as u8
        }));
        Self { lut }
    }
}

/// What one row's tone pass shares.
struct ToneRow<'a> {
    lut: &'a [u8; TONE_STEPS],
    sigma: F4,
    noisy: bool,
    scale: F4,
    top: F4,
}

impl ToneRow<'_> {
    /// Four linear channel values toned and noised to bytes; `inside` is 1 in the lanes inside
    /// the optics, 0 outside.
    #[inline(always)]
    fn four(&self, rad: F4, inside: F4, rng: &mut RowRng4) -> [u8; 4] {
        let idx = (rad * self.scale).max(F4::ZERO).min(self.top).to_array();
        // The indices are within the table (clamped above); the mask only spares the checks.
        let v = F4::new(idx.map(|i| f32::from(self.lut[i as usize & (TONE_STEPS - 1)]))) * inside;
        let mut x = v + F4::splat(0.5);
        if self.noisy {
            // Inside the optics the noise grows with the signal; outside, a dark floor.
            let amp = inside.simd_gt(F4::ZERO).select(F4::splat(0.5) + v * F4::splat(0.5 / 255.0), F4::splat(0.25));
            x += self.sigma * amp * rng.noise4();
        }
        // Clamped to [0.5, 255.5): truncation then gives the rounded byte.
        x.max(F4::splat(0.5)).min(F4::splat(255.5)).trunc_int().to_array().map(|b| b as u8)
    }
}

/// The tone table, built once per process.
static TONE: std::sync::LazyLock<Tone> = std::sync::LazyLock::new(Tone::new);

/// Where a ray met the wall: distance, and the wall coordinates there.
#[derive(Debug, Clone, Copy, Default)]
struct WallHit {
    s: f32,
    phi: f32,
    v: f32,
    /// The last point evaluated, within the cast's tolerance of the hit.
    p: Vector3<f32>,
}

/// The camera rays of one image geometry, computed once and reused for every frame: the unit
/// direction in the camera frame (its z is the ratio of z-depth to distance) and the vignetting
/// factor, 0 outside the field-of-view circle. With lens distortion in the intrinsics each
/// pixel's ray is the undistorted one (so the image is the distorted lens's); a pixel that no
/// ray reaches (beyond where a strong barrel's polynomial folds back) is outside the view.
#[derive(Clone)]
pub struct RayTable {
    width: u32,
    height: u32,
    rays: Vec<[f32; 4]>,
}

impl RayTable {
    /// Rays for `k`, with a field-of-view circle of `fov_radius_px` centred on the image.
    pub fn new(k: &Intrinsics, fov_radius_px: f32) -> Self {
        Self::with_vignetting(k, fov_radius_px, true)
    }

    /// As [`RayTable::new`]; without `vignetting` every pixel inside the circle gets all the
    /// light (the flat light of [`crate::Scene::with_flat_light`]).
    pub fn with_vignetting(k: &Intrinsics, fov_radius_px: f32, vignetting: bool) -> Self {
        let camera = endo_core::camera::CameraModel::from_intrinsics(k);
        let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
        let (ccx, ccy) = ((k.width as f32 - 1.0) * 0.5, (k.height as f32 - 1.0) * 0.5);
        let mut rays = Vec::with_capacity(k.width as usize * k.height as usize);
        for y in 0..k.height {
            for x in 0..k.width {
                let (px, py) = (x as f32, y as f32);
                let mut rr = ((px - ccx).powi(2) + (py - ccy).powi(2)).sqrt() / fov_radius_px;
                let dc = if camera.is_distorted() {
                    let (nx, ny) = camera.undistort(f64::from(x), f64::from(y));
                    // The fixed-point inversion converges wherever the lens maps a ray to this
                    // pixel; elsewhere its answer does not project back, and the pixel sees
                    // nothing.
                    let back = camera.project_normalised(nx, ny);
                    if (back.x - f64::from(x)).abs() + (back.y - f64::from(y)).abs() > 1e-3 {
                        rr = f32::INFINITY;
                    }
                    Vector3::new(nx as f32, ny as f32, 1.0)
                } else {
                    Vector3::new((px - cx) / fx, (py - cy) / fy, 1.0)
                };
                let d = dc / dc.norm();
                // Natural (cos⁴-like) vignetting and the optics' darker rim.
                let off = dc.x * dc.x + dc.y * dc.y;
                let vig = if rr < 1.0 && !vignetting {
                    1.0
                } else if rr < 1.0 {
                    ((1.0 / (1.0 + off)).powi(2) * (1.0 - smoothstep(0.9, 1.0, rr) * 0.85)).max(1e-6)
                } else {
                    0.0
                };
                rays.push([d.x, d.y, d.z, vig]);
            }
        }
        Self { width: k.width, height: k.height, rays }
    }
}

/// Renders views of one scene. Cheap to make: it only borrows the scene.
pub struct Renderer<'s> {
    scene: &'s Scene,
    tone: &'static Tone,
    /// The lens light's weight (1, or 0 under flat light) and the flat light (0, or
    /// [`FLAT_LIGHT`]): the wall's shading mixes them without a branch per pixel.
    lens: f32,
    flat: f32,
}

#[inline]
fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[inline]
fn mix3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

type F4 = wide::f32x4;

/// What every row of one view shares: the camera, the breathing phase, the tool's frame.
struct ViewSetup<'a> {
    w: usize,
    rot: nalgebra::Rotation3<f32>,
    eye: Point3<f32>,
    breath: f32,
    fp_per_mm: f32,
    geometry_ok: bool,
    /// The tool where it is in this view, the eye in its frame and `tool_from_camera`.
    tool_view: Option<(Tool, Point3<f32>, nalgebra::Rotation3<f32>)>,
    _scene: std::marker::PhantomData<&'a Scene>,
    min_wall_sq: f32,
    /// The surgical look's light for this view: its power and the automatic exposure.
    gain: f32,
}

/// Per-row scratch: what each pixel shows, the wall hits waiting for shading, and the distances
/// found in the two rows above. Each pixel's cast starts from those, which keeps the pixels of
/// a row independent of each other (the CPU overlaps their casts).
struct RowScratch {
    above: [f32; MAX_WIDTH],
    above2: [f32; MAX_WIDTH],
    radiance: [[f32; 3]; MAX_WIDTH],
    vigs: [f32; MAX_WIDTH],
    wall_x: [u16; MAX_WIDTH],
    wall_guess: [f32; MAX_WIDTH],
    wall_dir: [Vector3<f32>; MAX_WIDTH],
}

impl RowScratch {
    fn new() -> Self {
        RowScratch {
            above: [0f32; MAX_WIDTH],
            above2: [0f32; MAX_WIDTH],
            radiance: [[0f32; 3]; MAX_WIDTH],
            vigs: [0f32; MAX_WIDTH],
            wall_x: [0u16; MAX_WIDTH],
            wall_guess: [0f32; MAX_WIDTH],
            wall_dir: [Vector3::<f32>::zeros(); MAX_WIDTH],
        }
    }
}

/// What the bands of one blurred view share: every sub-exposure's setup, its guesses from the
/// rows above, and the row's summed radiance.
struct Blur<'s> {
    subs: Vec<ViewSetup<'s>>,
    guesses: Vec<(Vec<f32>, Vec<f32>)>,
    sum: Vec<[f32; 3]>,
}

impl<'s> Blur<'s> {
    /// The sub-exposures of `view` over `shutter`, all with the light of the frame's own setup
    /// `mid` (its gain, the automatic exposure included, holds for the whole exposure).
    fn new(r: &Renderer<'s>, view: &View, rays: &RayTable, mid: &ViewSetup<'_>, shutter: &Shutter) -> Self {
        let subs: Vec<ViewSetup<'s>> =
            shutter.samples().iter().map(|(p, t)| r.setup(view, rays, p, *t, mid.gain)).collect();
        let w = mid.w;
        Self { guesses: vec![(vec![0f32; w], vec![0f32; w]); subs.len()], sum: vec![[0f32; 3]; w], subs }
    }
}

/// `[f(0), f(1), f(2), f(3)]`, inlined (array `map` is not, in these loops).
#[inline(always)]
fn map4<T>(f: impl Fn(usize) -> T) -> [T; 4] {
    [f(0), f(1), f(2), f(3)]
}

/// `[f(0), f(1), f(2)]`, inlined.
#[inline(always)]
fn map3<T>(f: impl Fn(usize) -> T) -> [T; 3] {
    [f(0), f(1), f(2)]
}

/// Four lanes of [`fast_atan2`].
#[inline]
fn atan2_4(y: F4, x: F4) -> F4 {
    let (ax, ay) = (x.abs(), y.abs());
    let (mn, mx) = (ax.min(ay), ax.max(ay));
    let a = mn / mx.max(F4::splat(1e-30));
    let s = a * a;
    let c = |v: f32| F4::splat(v);
    let mut r = ((((c(-0.004_054_058) * s + c(0.021_867_76)) * s - c(0.055_909_887)) * s + c(0.096_488_25)) * s
        - c(0.139_085_34))
        * s;
    r = ((r + c(0.199_465_36)) * s - c(0.333_298_6)) * s * a + a;
    r = ay.simd_gt(ax).select(c(std::f32::consts::FRAC_PI_2) - r, r);
    r = x.simd_lt(F4::ZERO).select(c(std::f32::consts::PI) - r, r);
    y.simd_lt(F4::ZERO).select(-r, r)
}

/// Four lanes from a per-lane function.
#[inline(always)]
fn lane(f: impl Fn(usize) -> f32) -> F4 {
    F4::new([f(0), f(1), f(2), f(3)])
}

#[inline]
fn smoothstep4(e0: f32, e1: f32, x: F4) -> F4 {
    let t = ((x - F4::splat(e0)) * F4::splat(1.0 / (e1 - e0))).max(F4::ZERO).min(F4::ONE);
    t * t * (F4::splat(3.0) - F4::splat(2.0) * t)
}

#[inline]
fn cross(a: &[F4; 3], b: &[F4; 3]) -> [F4; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline]
fn norm(a: &[F4; 3]) -> F4 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt().max(F4::splat(1e-12))
}

/// Four lanes of [`line`].
#[inline]
fn line4(dist: F4, w: f32, fp: F4) -> F4 {
    let h = F4::splat(0.5) * fp.max(F4::splat(1e-4));
    let half = F4::splat(0.5 * w);
    let overlap = (dist + h).min(half) - (dist - h).max(-half);
    (overlap.max(F4::ZERO) / (h + h)).min(F4::ONE)
}

/// Four lanes of [`contour_distance`] for fields whose gradients are already per mm.
#[inline]
fn contour4(n: (F4, F4, F4)) -> F4 {
    let g = (n.1 * n.1 + n.2 * n.2).sqrt();
    n.0.abs() / g.max(F4::splat(1e-3))
}

/// Box-filtered coverage of a line of width `w` by a pixel of footprint `fp` whose centre lies
/// `dist` from the line's centre (all mm).
#[inline]
fn line(dist: f32, w: f32, fp: f32) -> f32 {
    let h = 0.5 * fp.max(1e-4);
    let overlap = (dist + h).min(0.5 * w) - (dist - h).max(-0.5 * w);
    (overlap.max(0.0) / (2.0 * h)).min(1.0)
}

impl<'s> Renderer<'s> {
    /// A renderer of `scene`.
    pub fn new(scene: &'s Scene) -> Self {
        let (lens, flat) = if scene.flat_light { (0.0, FLAT_LIGHT) } else { (1.0, 0.0) };
        Self { scene, tone: &TONE, lens, flat }
    }

    /// Renders rows `y0 .. y0 + rows` of `view` into `target` (sized for those rows), with the
    /// camera rays of `rays` (made for `view.intrinsics` and `view.fov_radius_px`). Images wider
    /// than [`MAX_WIDTH`] are not rendered (the target is left black).
    pub fn render_rows(&self, view: &View, rays: &RayTable, y0: u32, rows: u32, target: &mut Target<'_>) {
        let target =
            Target { rgb: &mut *target.rgb, depth: target.depth.as_deref_mut(), mask: target.mask.as_deref_mut() };
        let mut band = Some((y0, rows, target));
        self.render_bands(view, rays, || band.take());
    }

    /// Renders the bands of rows that `next` hands out, one after another until it returns
    /// `None`: each is its first row, its row count and its target (sized for those rows). What
    /// every row of the view shares (the pose, the exposure, the scratch rows) is set up once for
    /// all of them, so a thread can take many small bands of one frame at little cost. Bands
    /// that start on multiples of [`GUESS_BLOCK`] render the same bytes in any order and on any
    /// thread.
    pub fn render_bands<'t>(
        &self,
        view: &View,
        rays: &RayTable,
        mut next: impl FnMut() -> Option<(u32, u32, Target<'t>)>,
    ) {
        let k = &view.intrinsics;
        if k.width as usize > MAX_WIDTH {
            while let Some((_, _, target)) = next() {
                target.rgb.fill(0);
            }
            return;
        }
        let v = self.setup(view, rays, &view.world_from_camera, view.time_s, 1.0);
        let v = match self.scene.surgical.as_ref() {
            Some(sg) => ViewSetup { gain: sg.light_gain * self.exposure(&v, rays), ..v },
            None => v,
        };
        // On the stack: a frame allocates nothing unless its shutter is open.
        let mut sc = RowScratch::new();
        let mut blur = view.shutter.as_ref().map(|shutter| Blur::new(self, view, rays, &v, shutter));
        while let Some((y0, rows, mut target)) = next() {
            match blur.as_mut() {
                Some(blur) => self.band_blurred(view, rays, y0, rows, &mut target, blur, &mut sc),
                None => self.band(view, rays, &v, y0, rows, &mut target, &mut sc),
            }
        }
    }

    /// The rows of one band of a view without motion blur.
    #[allow(clippy::too_many_arguments)] // One call per band from `render_bands`.
    fn band(
        &self,
        view: &View,
        rays: &RayTable,
        v: &ViewSetup<'_>,
        y0: u32,
        rows: u32,
        target: &mut Target<'_>,
        sc: &mut RowScratch,
    ) {
        for row in 0..rows {
            let y = y0 + row;
            if row == 0 || y.is_multiple_of(GUESS_BLOCK) {
                // Restart the row-to-row guesses at fixed rows, so that any split of the image
                // into bands of whole blocks renders the same bytes.
                sc.above.fill(0.0);
                sc.above2.fill(0.0);
            }
            let mut rng = RowRng4::new(view.noise_key ^ hash(y));
            let walls = self.geometry_pass(v, rays, y, row, target, sc);
            self.wall_pass(v, rays, y, row, walls, target, sc);
            self.tone_pass(view, row, v.w, &mut rng, target, sc);
        }
    }

    /// What every row of a view at `pose` and scene time `time_s` shares, with the light `gain`.
    fn setup(&self, view: &View, rays: &RayTable, pose: &Isometry3<f64>, time_s: f64, gain: f32) -> ViewSetup<'s> {
        let k = &view.intrinsics;
        let rot = pose.rotation.cast::<f32>().to_rotation_matrix();
        let eye: Point3<f32> = pose.translation.vector.cast::<f32>().into();
        let breath = self.scene.breath_phase(time_s as f32);
        ViewSetup {
            w: k.width as usize,
            rot,
            eye,
            breath,
            fp_per_mm: 1.0 / k.fx as f32,
            geometry_ok: rays.width == k.width && rays.height == k.height,
            // The tool's frame: eye and ray rotation precomputed once per view.
            tool_view: self.scene.tool.as_ref().map(|tl| {
                let tl = tl.at(time_s as f32);
                let eye_local = tl.tool_from_world * eye;
                let tool_from_camera = tl.tool_from_world.rotation.to_rotation_matrix() * rot;
                (tl, eye_local, tool_from_camera)
            }),
            // Points nearer the centre than this are inside the cavity whatever the direction.
            min_wall_sq: (self.scene.min_wall_radius * (1.0 - breath.abs())).powi(2),
            gain,
            _scene: std::marker::PhantomData,
        }
    }

    /// One band of [`Renderer::render_bands`] with the shutter open (`blur`): each row is cast
    /// and shaded from every sub-exposure's pose (each with its own row-to-row guesses), its
    /// mean radiance toned once (one sensor read, one noise draw); depth and mask are the middle
    /// sub-exposure's, which is the frame's pose.
    #[allow(clippy::too_many_arguments)] // One call per band from `render_bands`.
    fn band_blurred(
        &self,
        view: &View,
        rays: &RayTable,
        y0: u32,
        rows: u32,
        target: &mut Target<'_>,
        blur: &mut Blur<'_>,
        sc: &mut RowScratch,
    ) {
        let Blur { subs, guesses, sum } = blur;
        let middle = subs.len() / 2;
        let w = subs[middle].w;
        let inv = 1.0 / subs.len() as f32;
        for row in 0..rows {
            let y = y0 + row;
            if row == 0 || y.is_multiple_of(GUESS_BLOCK) {
                for (a, b) in guesses.iter_mut() {
                    a.fill(0.0);
                    b.fill(0.0);
                }
            }
            sum.fill([0.0; 3]);
            for (i, v) in subs.iter().enumerate() {
                sc.above[..w].copy_from_slice(&guesses[i].0);
                sc.above2[..w].copy_from_slice(&guesses[i].1);
                let mut none = Target { rgb: &mut [], depth: None, mask: None };
                let t = if i == middle { &mut *target } else { &mut none };
                let walls = self.geometry_pass(v, rays, y, row, t, sc);
                self.wall_pass(v, rays, y, row, walls, t, sc);
                guesses[i].0.copy_from_slice(&sc.above[..w]);
                guesses[i].1.copy_from_slice(&sc.above2[..w]);
                for (s, (r, &vig)) in sum.iter_mut().zip(sc.radiance[..w].iter().zip(&sc.vigs[..w])) {
                    if vig > 0.0 {
                        for c in 0..3 {
                            s[c] += r[c] * inv;
                        }
                    }
                }
            }
            sc.radiance[..w].copy_from_slice(sum);
            let mut rng = RowRng4::new(view.noise_key ^ hash(y));
            self.tone_pass(view, row, w, &mut rng, target, sc);
        }
    }

    /// Pass 1 of a row: the tool where it is seen (shaded now), and the wall pixels queued for
    /// casting with their guesses; depth and mask written for the tool. Returns the queue's
    /// length.
    fn geometry_pass(
        &self,
        v: &ViewSetup<'_>,
        rays: &RayTable,
        y: u32,
        row: u32,
        target: &mut Target<'_>,
        sc: &mut RowScratch,
    ) -> usize {
        let (w, rot, eye, breath) = (v.w, &v.rot, &v.eye, v.breath);
        let mut walls = 0usize;
        for x in 0..w {
            let i = row as usize * w + x;
            let ray = if v.geometry_ok { rays.rays[y as usize * w + x] } else { [0.0; 4] };
            let vig = ray[3];
            sc.vigs[x] = vig;
            let mut depth = 0.0;
            let mut tool = false;
            if vig > 0.0 {
                let inv = ray[2];
                let dc = Vector3::new(ray[0], ray[1], ray[2]);
                let d = rot * dc;
                let tool_hit = v.tool_view.as_ref().and_then(|(tl, lo, m)| tl.intersect_local(lo, &(m * dc)));
                // The tool is seen where it is hit inside the cavity; the shaft leaves the
                // cavity through the wall, and beyond it the wall is in front.
                let tool_seen = tool_hit.filter(|h| {
                    let p = eye.coords + d * h.0;
                    p.norm_squared() < v.min_wall_sq || self.scene.wall_residual_at(p, breath) < 0.0
                });
                match tool_seen {
                    Some((th, lp, ln, part)) => {
                        tool = true;
                        sc.above2[x] = 0.0;
                        sc.above[x] = 0.0;
                        sc.radiance[x] =
                            self.shade_tool(&lp, &ln, part, &d, th, th * inv * v.fp_per_mm, v).map(|c| c * vig);
                        depth = th * inv;
                    }
                    None => {
                        // Cast later, four at a time, from a guess extrapolated from the two
                        // rows above (0: none, start from a sphere).
                        let (a1, a2) = (sc.above[x], sc.above2[x]);
                        sc.wall_guess[walls] = match (a1 > 0.0, a2 > 0.0) {
                            (true, true) => 2.0 * a1 - a2,
                            (true, false) => a1,
                            _ => 0.0,
                        };
                        sc.wall_x[walls] = x as u16;
                        sc.wall_dir[walls] = d;
                        walls += 1;
                    }
                }
            }
            if let Some(dep) = target.depth.as_deref_mut() {
                dep[i] = depth;
            }
            if let Some(m) = target.mask.as_deref_mut() {
                m[i] = if tool { 255 } else { 0 };
            }
        }
        walls
    }

    /// Pass 2 of a row: cast and shade the queued wall pixels four at a time (the last group
    /// padded), writing their radiance, depth and next row's guesses.
    #[allow(clippy::too_many_arguments)] // One call per row from `render_rows`.
    fn wall_pass(
        &self,
        v: &ViewSetup<'_>,
        rays: &RayTable,
        y: u32,
        row: u32,
        walls: usize,
        target: &mut Target<'_>,
        sc: &mut RowScratch,
    ) {
        let w = v.w;
        let mut depth_row = target.depth.as_deref_mut().map(|d| &mut d[row as usize * w..(row as usize + 1) * w]);
        let mut j = 0;
        while j < walls {
            let lanes: [usize; 4] = map4(|l| (j + l).min(walls - 1));
            let dirs = map4(|l| sc.wall_dir[lanes[l]]);
            let hits = self.cast_wall4(&v.eye, &dirs, &map4(|l| sc.wall_guess[lanes[l]]), v.breath);
            let fps = map4(|l| {
                let x = sc.wall_x[lanes[l]] as usize;
                hits[l].s * rays.rays[y as usize * w + x][2] * v.fp_per_mm
            });
            let out = self.shade_wall4(&dirs, &hits, v.breath, &fps, v.gain);
            for l in 0..(walls - j).min(4) {
                let x = sc.wall_x[j + l] as usize;
                sc.radiance[x] = out[l].map(|c| c * sc.vigs[x]);
                sc.above2[x] = sc.above[x];
                sc.above[x] = hits[l].s;
                if let Some(d) = depth_row.as_deref_mut() {
                    d[x] = hits[l].s * rays.rays[y as usize * w + x][2];
                }
            }
            j += 4;
        }
    }

    /// Pass 3 of a row: tone, sensor noise, 8-bit output, four channel values at a time (the
    /// row's 3·w channel values are contiguous): three groups of four per four pixels, then the
    /// row's last pixels.
    fn tone_pass(&self, view: &View, row: u32, w: usize, rng: &mut RowRng4, target: &mut Target<'_>, sc: &RowScratch) {
        let tone = ToneRow {
            lut: &self.tone.lut,
            sigma: F4::splat(view.noise_sigma),
            noisy: view.noise_sigma > 0.0,
            scale: F4::splat((TONE_STEPS - 1) as f32 / TONE_MAX),
            top: F4::splat((TONE_STEPS - 1) as f32),
        };
        let out_row = &mut target.rgb[row as usize * w * 3..(row as usize + 1) * w * 3];
        let flat = sc.radiance[..w].as_flattened();
        let vigs = &sc.vigs[..w];
        let quads = w / 4;
        let inside = |v: f32| if v > 0.0 { 1.0f32 } else { 0.0 };
        for ((out, rad), vig) in out_row.chunks_exact_mut(12).zip(flat.chunks_exact(12)).zip(vigs.chunks_exact(4)) {
            let [i0, i1, i2, i3] = [0, 1, 2, 3].map(|p| inside(vig[p]));
            let masks = [[i0, i0, i0, i1], [i1, i1, i2, i2], [i2, i3, i3, i3]];
            for (g, mask) in masks.into_iter().enumerate() {
                let lanes = [rad[4 * g], rad[4 * g + 1], rad[4 * g + 2], rad[4 * g + 3]];
                let bytes = tone.four(F4::new(lanes), F4::new(mask), rng);
                out[4 * g..4 * g + 4].copy_from_slice(&bytes);
            }
        }
        // The last w mod 4 pixels, in groups of up to four channel values.
        let done = quads * 12;
        for (k, (out, rad)) in out_row[done..].chunks_mut(4).zip(flat[done..].chunks(4)).enumerate() {
            let n = rad.len();
            let lanes = map4(|l| if l < n { rad[l] } else { 0.0 });
            let mask = map4(|l| if l < n { inside(vigs[(done + k * 4 + l) / 3]) } else { 0.0 });
            let bytes = tone.four(F4::new(lanes), F4::new(mask), rng);
            out.copy_from_slice(&bytes[..n]);
        }
    }

    /// The wall along four unit rays `o + s d`, from inside the cavity, each from its guess
    /// (0: start from a sphere): a fixed-point iteration on the wall radius with secant steps,
    /// lanes finishing as each converges.
    fn cast_wall4(&self, o: &Point3<f32>, d: &[Vector3<f32>; 4], guess: &[f32; 4], breath: f32) -> [WallHit; 4] {
        let scene = self.scene;
        let (ox, oy, oz) = (F4::splat(o.x), F4::splat(o.y), F4::splat(o.z));
        let (dx, dy, dz) = (lane(|i| d[i].x), lane(|i| d[i].y), lane(|i| d[i].z));
        let b = ox * dx + oy * dy + oz * dz;
        let c0 = F4::splat(o.coords.norm_squared());
        // Sphere hit for radius rho, from inside.
        let hit = |rho: F4| -b + (b * b - (c0 - rho * rho)).max(F4::ZERO).sqrt();
        let (k0, k1) = (F4::splat(0.6 * breath), F4::splat(0.4 * breath));
        // One fixed-point step: the sphere hit for the wall radius at the current point.
        let step = |s: F4| {
            let (px, py, pz) = (ox + dx * s, oy + dy * s, oz + dz * s);
            let n = (px * px + py * py + pz * pz).sqrt().max(F4::splat(1e-6));
            let v = (pz / n).max(-F4::ONE).min(F4::ONE);
            let phi = atan2_4(py, px);
            let r = scene.sample_r4(phi, v) * (F4::ONE + k0 + k1 * v);
            (hit(r), phi, v, [px, py, pz])
        };
        let g = F4::new(*guess);
        let mut s0 = g.simd_gt(F4::ZERO).select(g, hit(F4::splat(75.0)));
        let (t, mut phi, mut v, mut p) = step(s0);
        let mut g0 = t - s0;
        let mut s1 = s0 + g0;
        let tol = F4::splat(TOL);
        let mut done = g0.abs().simd_lt(tol);
        for _ in 0..12 {
            if done.all() {
                break;
            }
            let (t, phi1, v1, p1) = step(s1);
            let g1 = t - s1;
            let conv = g1.abs().simd_lt(tol);
            // Secant on the fixed-point residual, falling back to a plain step.
            let denom = g1 - g0;
            let secant = s1 - g1 * (s1 - s0) / denom;
            let ok = denom.abs().simd_gt(F4::splat(1e-9)) & secant.simd_gt(F4::ZERO) & secant.simd_lt(F4::splat(1e4));
            let next = conv.select(s1 + g1, ok.select(secant, s1 + g1));
            // Lanes already done keep their result and the wall coordinates it came from.
            let live = !done;
            phi = live.select(phi1, phi);
            v = live.select(v1, v);
            p = [0, 1, 2].map(|c| live.select(p1[c], p[c]));
            s0 = live.select(s1, s0);
            g0 = live.select(g1, g0);
            s1 = live.select(next, s1);
            done |= conv;
        }
        let (s, phi, v) = (s1.to_array(), phi.to_array(), v.to_array());
        let p = p.map(|c| c.to_array());
        let mut hits = map4(|i| WallHit { s: s[i], phi: phi[i], v: v[i], p: Vector3::new(p[0][i], p[1][i], p[2][i]) });
        // The surgical look's organs bulge far enough that a ray can graze one and the iteration
        // not settle: march those rays from the eye to the first crossing instead.
        if scene.surgical.is_some() && !done.all() {
            let open = done.to_array();
            for (i, hit) in hits.iter_mut().enumerate() {
                if open[i] == 0.0 {
                    *hit = self.march_wall(o, &d[i], breath);
                }
            }
        }
        hits
    }

    /// The first crossing of the wall along `o + s d`: steps of 1 mm from the eye, then
    /// bisection to well under the cast's tolerance.
    fn march_wall(&self, o: &Point3<f32>, d: &Vector3<f32>, breath: f32) -> WallHit {
        let scene = self.scene;
        let outside = |s: f32| scene.wall_residual_at(o.coords + d * s, breath) > 0.0;
        let (mut lo, mut hi) = (0.0f32, 1.0f32);
        while !outside(hi) && hi < MARCH_MAX_MM {
            lo = hi;
            hi += 1.0;
        }
        for _ in 0..20 {
            let mid = 0.5 * (lo + hi);
            if outside(mid) { hi = mid } else { lo = mid }
        }
        let s = 0.5 * (lo + hi);
        let p = o.coords + d * s;
        let n = p.norm().max(1e-6);
        WallHit { s, phi: fast_atan2(p.y, p.x), v: (p.z / n).clamp(-1.0, 1.0), p }
    }

    /// Shades four wall hits at once (SIMD lanes); the table look-ups are per lane.
    fn shade_wall4(
        &self,
        d: &[Vector3<f32>; 4],
        hit: &[WallHit; 4],
        breath: f32,
        fp: &[f32; 4],
        gain: f32,
    ) -> [[f32; 3]; 4] {
        let g = self.wall_geometry4(d, hit, breath, fp);
        match self.scene.surgical.as_ref() {
            None => self.classic_wall4(&g),
            Some(sg) => self.surgical_wall4(sg, &g, gain),
        }
    }

    /// The surgical look's automatic exposure for a view: the light scaled by the square of the
    /// median distance to the wall along 25 rays over the middle of the field of view, over
    /// 60 mm (the classic look's working distance), within 0.5 to 6, as a camera's exposure
    /// control keeps the tissue in range when the scope looks into the depth of the cavity.
    fn exposure(&self, v: &ViewSetup<'_>, rays: &RayTable) -> f32 {
        if !v.geometry_ok {
            return 1.0;
        }
        let (w, h) = (rays.width as usize, rays.height as usize);
        let dirs: Vec<Vector3<f32>> = (0..25)
            .map(|k| {
                let (x, y) = (w * (2 + 3 * (k % 5)) / 18, h * (2 + 3 * (k / 5)) / 18);
                let r = rays.rays[y * w + x];
                v.rot * Vector3::new(r[0], r[1], r[2])
            })
            .collect();
        let mut dist: Vec<f32> = dirs
            .chunks(4)
            .flat_map(|c| {
                let d = map4(|l| c[l.min(c.len() - 1)]);
                self.cast_wall4(&v.eye, &d, &[0.0; 4], v.breath).map(|hit| hit.s).into_iter().take(c.len())
            })
            .collect();
        dist.sort_by(f32::total_cmp);
        (dist[dist.len() / 2] / 60.0).powi(2).clamp(0.5, 6.0)
    }

    /// The wall's table samples and bumped normal at four hits.
    #[inline]
    fn wall_geometry4(&self, d: &[Vector3<f32>; 4], hit: &[WallHit; 4], breath: f32, fp: &[f32; 4]) -> WallGeometry4 {
        let scene = self.scene;
        let v_s = map4(|i| hit[i].v.clamp(-0.999, 0.999));
        let smp = scene.sample4(lane(|i| hit[i].phi), F4::new(v_s));
        let det = scene.detail4(lane(|i| hit[i].phi) * F4::splat(75.0), F4::new(v_s) * F4::splat(75.0));
        let v = F4::new(v_s);
        let s = lane(|i| hit[i].s);
        let fp = F4::new(*fp);
        let (px, py) = (lane(|i| hit[i].p.x), lane(|i| hit[i].p.y));
        let (dx, dy, dz) = (lane(|i| d[i].x), lane(|i| d[i].y), lane(|i| d[i].z));
        let one = F4::splat(1.0);
        let k = one + F4::splat(breath) * (F4::splat(0.6) + F4::splat(0.4) * v);
        let r = smp.r * k;
        let (rp, rv) = (smp.dr_dphi * k, smp.dr_dv * k);
        let sv = (one - v * v).sqrt();
        let inv_sv = one / sv;
        let inv_rxy = one / (px * px + py * py).sqrt().max(F4::splat(1e-6));
        let (sp, cp) = (py * inv_rxy, px * inv_rxy);
        // Tangents of the wall X(φ, v) = R·u(φ, v) and the normal between them.
        let u = [sv * cp, sv * sp, v];
        let u_phi = [-(sv * sp), sv * cp, F4::ZERO];
        let u_v = [-(v * inv_sv * cp), -(v * inv_sv * sp), one];
        let x_phi: [F4; 3] = map3(|c| u[c] * rp + u_phi[c] * r);
        let x_v: [F4; 3] = map3(|c| u[c] * rv + u_v[c] * r);
        let mut n = cross(&x_phi, &x_v);
        let facing = n[0] * dx + n[1] * dy + n[2] * dz;
        let flip = facing.simd_gt(F4::ZERO).select(-one, one) / norm(&n);
        n = n.map(|c| c * flip);
        // Fine bumps of the wet mucosa: perturb the normal along the unit tangents (lengths
        // about r·sv and r/sv).
        let inv_r = one / r;
        let (ktp, ktv) = (inv_r * inv_sv, inv_r * sv);
        let bump_w = one - smoothstep4(0.3, 1.2, fp * F4::splat(DETAIL_FREQ * 4.0));
        let (b0, b1) = det.bump;
        let amp = F4::splat(0.09) * bump_w;
        let nb: [F4; 3] = map3(|c| n[c] - (x_phi[c] * ktp * b0 + x_v[c] * ktv * b1) * amp);
        let nb_inv = one / norm(&nb);
        WallGeometry4 { smp, det, nb, nb_inv, ktp, ktv, fp, s, d: [dx, dy, dz] }
    }

    /// The classic look's wall: two pinks, drawn vessels, the lens light.
    #[inline]
    fn classic_wall4(&self, g: &WallGeometry4) -> [[f32; 3]; 4] {
        let WallGeometry4 { smp, det, nb, nb_inv, ktp, ktv, fp, s, d: [dx, dy, dz], .. } = *g;
        let one = F4::splat(1.0);

        // Albedo: tissue tint, mottling, three calibres of vessels (contours of smooth noise
        // fields, drawn with box-filtered edges so any resolution shows them sharp).
        let tint_raw = smp.tint;
        let tint = smoothstep4(-0.35, 0.55, tint_raw);
        let mottle = one + F4::splat(0.12) * det.mottle;
        let mut alb: [F4; 3] = map3(|c| {
            let (p0, p1) = ([0.78, 0.30, 0.27][c], [0.86, 0.50, 0.42][c]);
            (F4::splat(p0) + F4::splat(p1 - p0) * tint) * mottle
        });
        // Vessel fields: gradients per mm along φ (arc r·sv) and v (arc r/sv).
        let field = |k: usize| (smp.vessel[k].0, smp.vessel[k].1 * ktp, smp.vessel[k].2 * ktv);
        let n1 = field(0);
        let region = smoothstep4(-0.15, 0.2, tint_raw + F4::splat(0.25 * 18.0) * n1.1);
        let c1 = line4(contour4(n1), 0.8, fp) * region;
        let n2 = field(1);
        let c2 = line4(contour4(n2), 0.28, fp) * (F4::splat(0.25) + F4::splat(0.75) * region);
        let cap = det.capillary;
        let c3 = line4(contour4(cap), 0.09, fp) * (one - smoothstep4(0.25, 0.5, fp));
        for (cov, col) in [
            ((c3 * F4::splat(0.35)).min(one), [0.60, 0.12, 0.13]),
            ((c2 * F4::splat(0.65)).min(one), [0.52, 0.07, 0.09]),
            ((c1 * F4::splat(0.85)).min(one), [0.38, 0.09, 0.18]),
        ] {
            for c in 0..3 {
                alb[c] = alb[c] + (F4::splat(col[c]) - alb[c]) * cov;
            }
        }

        let ndl = (-(nb[0] * dx + nb[1] * dy + nb[2] * dz) * nb_inv).max(F4::ZERO);
        let e = F4::splat(LIGHT) / (s * s);
        // Wet, glossy mucosa: small saturated glints where the bumpy surface faces the lens
        // exactly (ndl^512, by squaring).
        let mut spec = ndl;
        for _ in 0..9 {
            spec = spec * spec;
        }
        let spec = F4::splat(4.0) * spec * e;
        let lens = F4::splat(self.lens);
        let light = (e * (F4::splat(0.15) + F4::splat(0.85) * ndl) + F4::splat(AMBIENT)) * lens + F4::splat(self.flat);
        let spec = spec * lens;
        let out: [[f32; 4]; 3] = map3(|c| (alb[c] * light + spec).to_array());
        map4(|i| [out[0][i], out[1][i], out[2][i]])
    }

    /// The surgical look's wall: the organs' materials, vessels under the surface, a broad wet
    /// sheen beside the glints, the look's light, and smoke.
    #[inline]
    fn surgical_wall4(&self, sg: &Surgical, g: &WallGeometry4, gain: f32) -> [[f32; 3]; 4] {
        let WallGeometry4 { smp, det, nb, nb_inv, ktp, ktv, fp, s, d: [dx, dy, dz] } = *g;
        let one = F4::splat(1.0);
        let mat = self.scene.material4(sg, &smp.corners);
        let mottle = one + F4::splat(0.12) * det.mottle;
        let mut alb: [F4; 3] = map3(|c| mat[c] * mottle);
        // Vessels seen through the serosa: wider, softer and bluer than drawn lines, and only
        // where the organ lets them show (`mat[4]`).
        let field = |k: usize| (smp.vessel[k].0, smp.vessel[k].1 * ktp, smp.vessel[k].2 * ktv);
        let n1 = field(0);
        let region = smoothstep4(-0.15, 0.2, smp.tint + F4::splat(0.25 * 18.0) * n1.1);
        let c1 = line4(contour4(n1), 1.4, fp) * region;
        let c2 = line4(contour4(field(1)), 0.5, fp) * (F4::splat(0.25) + F4::splat(0.75) * region);
        let c3 = line4(contour4(det.capillary), 0.12, fp) * (one - smoothstep4(0.25, 0.5, fp));
        let vis = mat[4];
        for (cov, col) in [
            ((c3 * F4::splat(0.25) * vis).min(one), [0.55, 0.15, 0.15]),
            ((c2 * F4::splat(0.4) * vis).min(one), [0.42, 0.12, 0.17]),
            ((c1 * F4::splat(0.45) * vis).min(one), [0.28, 0.10, 0.24]),
        ] {
            for c in 0..3 {
                alb[c] = alb[c] + (F4::splat(col[c]) - alb[c]) * cov;
            }
        }
        let ndl = (-(nb[0] * dx + nb[1] * dy + nb[2] * dz) * nb_inv).max(F4::ZERO);
        let e = F4::splat(LIGHT * gain) / (s * s);
        // Glints (ndl^512) and a broad wet sheen (ndl^32), by squaring.
        let mut p32 = ndl;
        for _ in 0..5 {
            p32 = p32 * p32;
        }
        let mut p512 = p32;
        for _ in 0..4 {
            p512 = p512 * p512;
        }
        let lens = F4::splat(self.lens);
        let spec = F4::splat(sg.spec_gain) * mat[3] * (F4::splat(4.0) * p512 + F4::splat(0.25) * p32) * e * lens;
        let light = (e * (F4::splat(0.15) + F4::splat(0.85) * ndl) + F4::splat(AMBIENT * sg.ambient_gain)) * lens
            + F4::splat(self.flat);
        let mut out: [F4; 3] = map3(|c| alb[c] * light + spec);
        if sg.smoke_per_mm > 0.0 {
            let haze = one - (-(s * F4::splat(sg.smoke_per_mm))).exp();
            out = map3(|c| out[c] + (F4::splat(sg.smoke_rgb[c] * SMOKE_VEIL * sg.light_gain) - out[c]) * haze);
        }
        let out = out.map(|c| c.to_array());
        map4(|i| [out[0][i], out[1][i], out[2][i]])
    }

    #[allow(clippy::too_many_arguments)] // One call per tool pixel from the row loop.
    fn shade_tool(
        &self,
        lp: &Point3<f32>,
        ln: &Vector3<f32>,
        part: ToolPart,
        d: &Vector3<f32>,
        s: f32,
        fp: f32,
        v: &ViewSetup<'_>,
    ) -> [f32; 3] {
        let Some((tool, _, _)) = v.tool_view.as_ref() else { return [0.0; 3] };
        let gain = v.gain;
        let nw = tool.world_from_tool.rotation * ln;
        let l = -d;
        let ndl = nw.dot(&l).max(0.0);
        if let Some(sg) = self.scene.surgical.as_ref() {
            return self.shade_metal(sg, tool, lp, ln, part, ndl, s, fp, gain);
        }
        let e = LIGHT / (s * s);
        let seed = self.scene.seed;
        let (alb, ks, shin) = match part {
            ToolPart::Shaft => {
                let theta = fast_atan2(lp.z, lp.y);
                let x = lp.x - JAW_LEN;
                // Printed depth rings every 10 mm and a band of lettering blocks.
                let ring = line(((x + 5.0).rem_euclid(10.0) - 5.0).abs(), 0.9, fp);
                let (cx, cy) = ((x / 1.3).floor(), ((theta + PI) / 0.22).floor());
                let in_band = (theta.abs() < 0.45) as u32 as f32;
                let glyph =
                    (hash(seed ^ hash(cx as i32 as u32) ^ hash((cy as i32 as u32) << 8)) & 3 == 0) as u32 as f32;
                let frac_x = (x / 1.3).fract();
                let block = glyph * in_band * (frac_x > 0.15 && frac_x < 0.85) as u32 as f32;
                let white = ring.max(block * 0.9);
                let g = 0.06 + 0.8 * white;
                ([g, g, g * 1.03], 0.35, 3)
            }
            ToolPart::Collar => {
                let theta = fast_atan2(lp.z, lp.y);
                let knurl = line(((theta / 0.25).fract() - 0.5).abs() * 0.25 * 5.6, 0.25, fp);
                let g = 0.32 - 0.2 * knurl;
                ([g, g, g], 0.6, 5)
            }
            ToolPart::Anvil => {
                let brushed = 1.0 + 0.12 * value2(seed ^ 0xa1, lp.x * 0.2, lp.y * 6.0).0;
                let groove = line(((lp.x / 3.0).fract() - 0.5).abs() * 3.0, 0.35, fp);
                let g = (0.38 * brushed) * (1.0 - 0.7 * groove);
                ([g, g, g * 1.02], 0.6, 5)
            }
            ToolPart::Cartridge => {
                // Staggered staple slots on every face, in the face's own coordinates.
                let (u, v) = if ln.z.abs() > 0.5 { (lp.x, lp.y) } else { (lp.x, lp.z) };
                let row = (v / 1.4).floor();
                let shift = if (row as i32) % 2 == 0 { 0.0 } else { 1.5 };
                let su = (u + shift).rem_euclid(3.0);
                let sv = v.rem_euclid(1.4);
                let slot = (su > 0.4 && su < 2.6 && sv > 0.45 && sv < 0.95) as u32 as f32;
                let inside = (lp.x > 1.5 && lp.x < JAW_LEN - 1.0) as u32 as f32;
                let dark = slot * inside;
                let c = mix3([0.16, 0.47, 0.52], [0.03, 0.05, 0.06], dark);
                (c, 0.35, 4)
            }
            // The classic look has no grasper; shaded as plain steel should one appear.
            ToolPart::Jaw => ([0.4, 0.4, 0.4], 0.6, 5),
        };
        // ndl^(2^shin) by squaring.
        let mut sp = ndl;
        for _ in 0..shin {
            sp *= sp;
        }
        if self.scene.flat_light {
            return alb.map(|c| c * FLAT_LIGHT);
        }
        let spec = ks * sp * e;
        alb.map(|c| c * (e * (0.1 + 0.9 * ndl) + AMBIENT) + spec)
    }

    /// The surgical look's instruments: a black insulated shaft, steel jaws and collar whose
    /// highlights carry the tissue's colour, the stapler's cartridge in its maker's colour; the
    /// look's light and smoke.
    #[allow(clippy::too_many_arguments)] // One call per tool pixel from `shade_tool`.
    fn shade_metal(
        &self,
        sg: &Surgical,
        tool: &Tool,
        lp: &Point3<f32>,
        ln: &Vector3<f32>,
        part: ToolPart,
        ndl: f32,
        s: f32,
        fp: f32,
        gain: f32,
    ) -> [f32; 3] {
        let seed = self.scene.seed;
        let steel = |g: f32| ([g, g * 0.99, g * 0.97], 1.2, 5, true);
        let (alb, ks, shin, metal) = match part {
            ToolPart::Shaft => {
                // Printed depth rings on the stapler's shaft only.
                let x = lp.x - tool.jaw_len();
                let ring = if tool.kind == ToolKind::Stapler {
                    line(((x + 5.0).rem_euclid(10.0) - 5.0).abs(), 0.9, fp)
                } else {
                    0.0
                };
                let g = 0.04 + 0.7 * ring;
                ([g, g, g], 0.45, 4, false)
            }
            ToolPart::Collar => steel(0.3),
            ToolPart::Anvil => {
                let brushed = 1.0 + 0.12 * value2(seed ^ 0xa1, lp.x * 0.2, lp.y * 6.0).0;
                let groove = line(((lp.x / 3.0).fract() - 0.5).abs() * 3.0, 0.35, fp);
                steel(0.35 * brushed * (1.0 - 0.6 * groove))
            }
            ToolPart::Cartridge => {
                let (u, v) = if ln.z.abs() > 0.5 { (lp.x, lp.y) } else { (lp.x, lp.z) };
                let shift = if ((v / 1.4).floor() as i32) % 2 == 0 { 0.0 } else { 1.5 };
                let (su, sv) = ((u + shift).rem_euclid(3.0), v.rem_euclid(1.4));
                let slot =
                    (su > 0.4 && su < 2.6 && sv > 0.45 && sv < 0.95 && lp.x > 1.5 && lp.x < JAW_LEN - 1.0) as u32;
                (mix3(sg.cartridge, [0.03, 0.03, 0.035], slot as f32), 0.4, 4, false)
            }
            ToolPart::Jaw => {
                // Serrations across the jaw every 0.8 mm.
                let ridge = line(((lp.x / 0.8).fract() - 0.5).abs() * 0.8, 0.25, fp);
                steel(0.4 * (1.0 - 0.5 * ridge))
            }
        };
        let mut sp = ndl;
        for _ in 0..shin {
            sp *= sp;
        }
        if self.scene.flat_light {
            return alb.map(|c| c * FLAT_LIGHT);
        }
        let e = LIGHT * gain / (s * s);
        let spec = sg.spec_gain * ks * sp * e;
        let ambient = AMBIENT * sg.ambient_gain;
        let out: [f32; 3] = std::array::from_fn(|c| {
            let sheen = if metal { METAL_SHEEN[c] } else { 1.0 };
            alb[c] * (e * (0.1 + 0.9 * ndl) + ambient) + spec * sheen
        });
        if sg.smoke_per_mm > 0.0 {
            let haze = 1.0 - (-s * sg.smoke_per_mm).exp();
            return std::array::from_fn(|c| out[c] + (sg.smoke_rgb[c] * SMOKE_VEIL * sg.light_gain - out[c]) * haze);
        }
        out
    }
}
