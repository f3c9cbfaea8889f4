//! The scene: a closed body cavity whose wall is a star-shaped surface around the world origin,
//! and a rigid stapler-like tool held still inside it. All lengths in millimetres.
//!
//! The wall is `|p| = R(u, t)` for the direction `u = p / |p|`: an ellipsoid with folds from
//! fractal noise, tabulated once over longitude `φ = atan2(u.y, u.x)` and height `v = u.z` and
//! read back bilinearly, times a slow breathing factor. That function is the exact geometry the
//! renderer intersects, so depth can be checked against it ([`Scene::wall_residual`]).
//!
//! In the surgical look ([`Scene::surgical`], module [`crate::surgical`]) the same radius also
//! carries organs, each texel a material, and the tool is a metal stapler or grasper.

use crate::noise::{fast_atan2, fbm3, perlin2, perlin2_periodic};
use crate::surgical::{Material, Organs, Surgical, SurgicalOptions};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use std::f32::consts::PI;

/// Columns of the wall table (longitude).
pub(crate) const MAP_W: usize = 1024;
const _: () = assert!(MAP_W.is_power_of_two());
/// Rows of the wall table (height `v` from -1 to 1).
pub(crate) const MAP_H: usize = 512;

/// Breathing period in seconds and relative amplitude of the wall's motion.
const BREATH_PERIOD_S: f32 = 4.5;
const BREATH_AMPLITUDE: f32 = 0.012;

/// One texel of the wall table: radius, its derivatives in φ and v, and a low-frequency tint.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C)] // The fields in this order, so that the first four load as one vector.
pub(crate) struct WallTexel {
    pub r: f32,
    pub dr_dphi: f32,
    pub dr_dv: f32,
    pub tint: f32,
    /// Fields whose zero sets are the large and the medium vessels.
    pub vessel: [f32; 2],
}

/// Side of the fine-detail tile in texels, and in millimetres of wall.
pub(crate) const DETAIL_TEXELS: usize = 256;
pub(crate) const DETAIL_MM: f32 = 20.0;
/// Lattice frequency of the fine-detail noise, per mm (10 cells across the tile).
pub(crate) const DETAIL_FREQ: f32 = 0.5;

/// One texel of the periodic fine-detail tile: capillary field and gradient (per mm), mucosal
/// bump gradient (per lattice unit) and mottling.
#[derive(Debug, Clone, Copy, Default)]
// The fields in this order (each tuple's own layout is the compiler's; for three or two f32 it
// is contiguous in practice), so that the first four can load as one vector. Only speed depends
// on it: the samples read the fields by name.
#[repr(C)]
pub(crate) struct DetailTexel {
    pub capillary: (f32, f32, f32),
    pub bump: (f32, f32),
    pub mottle: f32,
}

/// Four lanes of the wall table, interpolated; vessel fields with their gradients in φ and v.
#[derive(Debug, Clone, Copy)]
pub(crate) struct WallSample4 {
    pub r: wide::f32x4,
    pub dr_dphi: wide::f32x4,
    pub dr_dv: wide::f32x4,
    pub tint: wide::f32x4,
    pub vessel: [(wide::f32x4, wide::f32x4, wide::f32x4); 2],
    /// Where in the table the sample was taken (for the tables of the same layout).
    pub corners: Corners4,
}

/// The bilinear corners of four lanes in the wall table: their indices (top-left, top-right,
/// bottom-left, bottom-right; `idx[corner][lane]`) and the fractions between them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Corners4 {
    pub idx: [[usize; 4]; 4],
    pub tx: wide::f32x4,
    pub ty: wide::f32x4,
}

/// Four lanes of [`DetailTexel`], interpolated.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Detail4 {
    pub capillary: (wide::f32x4, wide::f32x4, wide::f32x4),
    pub bump: (wide::f32x4, wide::f32x4),
    pub mottle: wide::f32x4,
}

/// Which instrument the tool is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ToolKind {
    /// A linear stapler: a 10 mm shaft, an anvil and a staple cartridge 30 mm long.
    Stapler,
    /// A grasper: a thin shaft and two serrated jaws 16 mm long, opened a little.
    Grasper,
}

/// Grasper dimensions: jaw length, collar length and radius, shaft radius, half the jaws'
/// opening (radians), and each jaw's box in its own frame (hinged at `x = GRASPER_JAW_LEN`).
pub(crate) const GRASPER_JAW_LEN: f32 = 16.0;
const GRASPER_COLLAR_LEN: f32 = 4.0;
const GRASPER_COLLAR_R: f32 = 3.0;
const GRASPER_SHAFT_R: f32 = 2.6;
const GRASPER_JAW: ([f32; 3], [f32; 3]) = ([0.0, -1.5, 0.1], [GRASPER_JAW_LEN, 1.5, 2.0]);

/// The surgical tool: a shaft, a joint collar and two jaws (a stapler's anvil and staple
/// cartridge, or a grasper's two jaws), described in its own frame: the axis is +x from the tip
/// at the origin, the anvil (upper jaw) on +z.
#[derive(Debug, Clone)]
pub struct Tool {
    /// Which instrument.
    pub kind: ToolKind,
    /// Half the grasper's opening angle, radians (0 for the stapler).
    pub opening: f32,
    /// Length along the axis from the tip to where the shaft leaves the cavity, plus a margin.
    pub visible_len: f32,
    /// `world_from_tool`.
    pub world_from_tool: Isometry3<f32>,
    /// `tool_from_world`.
    pub tool_from_world: Isometry3<f32>,
    /// Where along the axis the shaft leaves the cavity: the pivot of a moving tool.
    pub entry_len: f32,
    /// How the tool moves (`None`: held still).
    pub motion: Option<ToolMotion>,
}

/// A tool worked by the surgeon: it slides along its shaft, out towards the edge of the view and
/// back in, and pivots about where it enters the cavity (the trocar), on two unrelated periods.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolMotion {
    /// Farthest the tip is drawn back along the shaft, mm.
    pub slide_mm: f32,
    /// Period of the slide, s.
    pub slide_period_s: f32,
    /// Largest pivot angle each way, radians.
    pub sway_rad: f32,
    /// Period of the pivot, s.
    pub sway_period_s: f32,
    /// Phases of the slide and the pivot, radians.
    pub phase: [f32; 2],
}

/// Parts of the tool, for texturing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ToolPart {
    /// The long round shaft.
    Shaft,
    /// The collar between shaft and jaws.
    Collar,
    /// The upper jaw.
    Anvil,
    /// The lower jaw holding the staples.
    Cartridge,
    /// A grasper's jaw (either).
    Jaw,
}

/// Jaw length along the axis.
pub(crate) const JAW_LEN: f32 = 30.0;
/// Collar length.
pub(crate) const COLLAR_LEN: f32 = 6.0;
/// Shaft radius.
pub(crate) const SHAFT_R: f32 = 5.0;
/// Collar radius.
pub(crate) const COLLAR_R: f32 = 5.6;
/// Shaft length beyond the collar.
pub(crate) const SHAFT_LEN: f32 = 160.0;

/// Radius of a cylinder about the tool axis that holds every part.
const BOUND_R: f32 = 7.0;

/// Anvil box in tool coordinates: min and max corners.
pub(crate) const ANVIL: ([f32; 3], [f32; 3]) = ([0.0, -3.8, 0.7], [JAW_LEN, 3.8, 4.2]);
/// Cartridge box in tool coordinates.
pub(crate) const CARTRIDGE: ([f32; 3], [f32; 3]) = ([0.0, -4.3, -5.0], [JAW_LEN, 4.3, -0.7]);

/// A simulated scene, immutable once built; rendering only reads it.
pub struct Scene {
    pub(crate) seed: u32,
    pub(crate) wall: Vec<WallTexel>,
    /// The radius alone, compact, for the ray cast's inner loop.
    pub(crate) radius: Vec<f32>,
    /// Smallest radius in the table (before breathing).
    pub(crate) min_wall_radius: f32,
    /// Fine detail repeated every `DETAIL_MM` over the wall.
    pub(crate) detail_tile: Vec<DetailTexel>,
    pub(crate) breathing: bool,
    pub(crate) tool: Option<Tool>,
    /// Even light on every surface: no falloff with distance, no shading, no highlights.
    pub(crate) flat_light: bool,
    /// The surgical look's materials and draws; `None` for the classic look.
    pub(crate) surgical: Option<Surgical>,
}

impl std::fmt::Debug for Scene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scene").field("seed", &self.seed).field("breathing", &self.breathing).finish()
    }
}

/// The periodic detail tile of the wall for scene hash `s`: capillaries, bumps and mottle.
fn detail_tile(s: u32) -> Vec<DetailTexel> {
    let cells = (DETAIL_MM * DETAIL_FREQ) as i32;
    let mut detail_tile = Vec::with_capacity(DETAIL_TEXELS * DETAIL_TEXELS);
    for j in 0..DETAIL_TEXELS {
        for i in 0..DETAIL_TEXELS {
            let (x, y) = (i as f32 / DETAIL_TEXELS as f32 * DETAIL_MM, j as f32 / DETAIL_TEXELS as f32 * DETAIL_MM);
            let (fx, fy) = (x * DETAIL_FREQ, y * DETAIL_FREQ);
            let c = perlin2_periodic(s ^ 0x3333, fx, fy, cells);
            let b = perlin2_periodic(s ^ 0x0b0b, fx, fy, cells);
            detail_tile.push(DetailTexel {
                capillary: (c.0, c.1 * DETAIL_FREQ, c.2 * DETAIL_FREQ),
                bump: (b.1, b.2),
                mottle: b.0,
            });
        }
    }
    detail_tile
}

impl Scene {
    /// Builds the cavity and tool for `seed` in the classic look (about 0.2 s: the wall table is
    /// computed here).
    pub fn new(seed: u64, breathing: bool, with_tool: bool) -> Self {
        Self::build(seed, breathing, with_tool, None)
    }

    /// Builds the cavity and tool for `seed` in the surgical look (module [`crate::surgical`]).
    pub fn surgical(seed: u64, breathing: bool, with_tool: bool, opts: &SurgicalOptions) -> Self {
        Self::build(seed, breathing, with_tool, Some(opts))
    }

    fn build(seed: u64, breathing: bool, with_tool: bool, look: Option<&SurgicalOptions>) -> Self {
        let seed = (seed ^ (seed >> 32)) as u32;
        let s = crate::noise::hash(seed);
        // Cavity semi-axes vary a little with the seed; the surgical cavity is also
        // larger (1.2 to 2×), and its organs push the wall towards the scope.
        let jitter = |k: u32| (crate::noise::hash(s ^ k) >> 8) as f32 / 16_777_216.0 - 0.5;
        let scale = if look.is_some() { 1.2 + 0.8 * (jitter(20) + 0.5) } else { 1.0 };
        let axes = [80.0 + 8.0 * jitter(1), 64.0 + 6.0 * jitter(2), 95.0 + 8.0 * jitter(3)].map(|a| a * scale);
        let organs = look.map(|o| Organs::new(s, crate::motion::view_azimuth() as f32, o));
        let mut material = vec![Material::default(); if organs.is_some() { MAP_W * MAP_H } else { 0 }];
        let mut raw = vec![0f32; MAP_W * MAP_H];
        let mut tint = vec![0f32; MAP_W * MAP_H];
        let mut vessel = vec![[0f32; 2]; MAP_W * MAP_H];
        for j in 0..MAP_H {
            let v = -1.0 + 2.0 * j as f32 / (MAP_H - 1) as f32;
            let sv = (1.0 - v * v).max(0.0).sqrt();
            for i in 0..MAP_W {
                let phi = -PI + 2.0 * PI * i as f32 / MAP_W as f32;
                let u = [sv * phi.cos(), sv * phi.sin(), v];
                let e = (u[0] / axes[0]).powi(2) + (u[1] / axes[1]).powi(2) + (u[2] / axes[2]).powi(2);
                let base = 1.0 / e.sqrt();
                // Folds: broad undulation plus finer ridges, a few millimetres deep.
                let p = [u[0] * 75.0, u[1] * 75.0, u[2] * 75.0];
                let folds =
                    9.0 * fbm3(s ^ 0xf01d, p, 1.0 / 40.0, 3, 0.5) + 2.4 * fbm3(s ^ 0x5eed, p, 1.0 / 9.0, 3, 0.55);
                let t = fbm3(s ^ 0x7147, p, 1.0 / 25.0, 4, 0.55);
                raw[j * MAP_W + i] = match &organs {
                    None => base + folds,
                    Some(org) => {
                        let (r, m) = org.at(u, base, folds, t);
                        material[j * MAP_W + i] = m;
                        r
                    }
                };
                tint[j * MAP_W + i] = t;
                // Vessels: zero sets of domain-warped gradient noise over the surface
                // coordinates (φ·75 mm, v·75 mm); periods 18 mm and 6 mm.
                let (a, b) = (phi * 75.0, v * 75.0);
                let warp = 3.0 * perlin2(s ^ 0x7a7a, a / 9.0, b / 9.0).0;
                vessel[j * MAP_W + i] = [
                    perlin2(s ^ 0x1111, (a + warp) / 18.0, (b - warp) / 18.0).0,
                    perlin2(s ^ 0x2222, (a - warp) / 6.0, (b + warp) / 6.0).0,
                ];
            }
        }
        let mut wall = vec![WallTexel::default(); MAP_W * MAP_H];
        let dphi = 2.0 * PI / MAP_W as f32;
        let dv = 2.0 / (MAP_H - 1) as f32;
        for j in 0..MAP_H {
            for i in 0..MAP_W {
                let at = |i: usize, j: usize| raw[j * MAP_W + i];
                let (il, ir) = ((i + MAP_W - 1) % MAP_W, (i + 1) % MAP_W);
                let (jd, ju) = (j.saturating_sub(1), (j + 1).min(MAP_H - 1));
                wall[j * MAP_W + i] = WallTexel {
                    r: at(i, j),
                    dr_dphi: (at(ir, j) - at(il, j)) / (2.0 * dphi),
                    dr_dv: (at(i, ju) - at(i, jd)) / ((ju - jd).max(1) as f32 * dv),
                    tint: tint[j * MAP_W + i],
                    vessel: vessel[j * MAP_W + i],
                };
            }
        }
        let radius: Vec<f32> = wall.iter().map(|t| t.r).collect();
        let detail_tile = detail_tile(s);
        let min_wall_radius = radius.iter().copied().fold(f32::INFINITY, f32::min);
        let surgical = look.map(|o| Surgical::new(s, o, material));
        let mut scene = Self {
            seed: s,
            wall,
            radius,
            min_wall_radius,
            detail_tile,
            breathing,
            tool: None,
            flat_light: false,
            surgical,
        };
        if with_tool {
            // The surgical look draws a grasper for about half the seeds.
            let kind = if look.is_some() && crate::noise::hash(s ^ 0x6a5b) & 1 == 1 {
                ToolKind::Grasper
            } else {
                ToolKind::Stapler
            };
            let mut tool = Tool::new(s, kind);
            // Where the shaft leaves the cavity (the wall at its largest breathing swell).
            let mut x = tool.jaw_len();
            while x < tool.total_len() {
                let p = tool.world_from_tool * Point3::new(x, 0.0, 0.0);
                if scene.wall_residual_at(p.coords, BREATH_AMPLITUDE) > 0.0 {
                    break;
                }
                x += 1.0;
            }
            tool.entry_len = x;
            tool.visible_len = (x + 3.0 * BOUND_R).min(tool.total_len());
            scene.tool = Some(tool);
        }
        scene
    }

    /// Sets the tool moving (`moves`): it slides 0 to 30 mm back along its shaft and in again
    /// on a 6–8 s cycle, and pivots ±5–8° about where it enters the cavity on another, with
    /// periods and phases drawn from the seed. Without a tool nothing changes.
    pub fn with_tool_motion(mut self, moves: bool) -> Self {
        let s = self.seed;
        if let Some(tool) = self.tool.as_mut() {
            let u = |k: u32| (crate::noise::hash(s ^ k) >> 8) as f32 / 16_777_216.0;
            tool.motion = moves.then(|| ToolMotion {
                slide_mm: 30.0,
                slide_period_s: 6.0 + 2.0 * u(0x7101),
                sway_rad: (5.0 + 3.0 * u(0x7102)).to_radians(),
                sway_period_s: 3.5 + 1.5 * u(0x7103),
                phase: [std::f32::consts::TAU * u(0x7104), std::f32::consts::TAU * u(0x7105)],
            });
            // Drawn back, more of the shaft is inside the cavity.
            let extra = if moves { 30.0 } else { 0.0 };
            tool.visible_len = (tool.entry_len + extra + 3.0 * BOUND_R).min(tool.total_len());
        }
        self
    }

    /// Lights every surface evenly (`flat`), without the lens light's falloff with distance,
    /// its shading and its highlights: a surface point then looks the same from every pose,
    /// which controlled texture experiments need. The default is the endoscope's light.
    pub fn with_flat_light(mut self, flat: bool) -> Self {
        self.flat_light = flat;
        self
    }

    /// Whether the scene is in the surgical look.
    pub fn is_surgical(&self) -> bool {
        self.surgical.is_some()
    }

    /// Bilinear sample of the surgical materials (the surgical look only) at the corners of a
    /// wall sample (they share the wall table's layout): the albedo's three channels, the gloss
    /// and the vessels' visibility.
    #[inline]
    pub(crate) fn material4(&self, sg: &Surgical, at: &Corners4) -> [wide::f32x4; 5] {
        use wide::f32x4;
        let Corners4 { idx, tx, ty } = *at;
        let (first, second) = mix_lanes(&sg.material, &idx, tx, ty, |t| {
            (f32x4::new([t.alb[0], t.alb[1], t.alb[2], t.gloss]), f32x4::new([t.vessel, 0.0, 0.0, 0.0]))
        });
        let [r, g, b, gloss] = f32x4::transpose(first);
        [r, g, b, gloss, f32x4::transpose(second)[0]]
    }

    /// The tool, when the scene has one.
    pub fn tool(&self) -> Option<&Tool> {
        self.tool.as_ref()
    }

    /// Phase term of the breathing motion at time `t` (compute once per frame).
    #[inline]
    pub(crate) fn breath_phase(&self, t: f32) -> f32 {
        if !self.breathing {
            return 0.0;
        }
        BREATH_AMPLITUDE * (2.0 * PI * t / BREATH_PERIOD_S).sin()
    }

    /// Breathing scale of the wall for the phase term `phase` at height `v`.
    #[inline]
    pub(crate) fn breath(&self, phase: f32, v: f32) -> f32 {
        1.0 + phase * (0.6 + 0.4 * v)
    }

    /// Bilinear sample of the wall radius alone.
    #[inline]
    pub(crate) fn sample_r(&self, phi: f32, v: f32) -> f32 {
        let x = (phi + PI) * (MAP_W as f32 / (2.0 * PI));
        let y = ((v + 1.0) * 0.5 * (MAP_H - 1) as f32).clamp(0.0, (MAP_H - 1) as f32 - 1e-3);
        let (xi, yi) = (crate::noise::floor_i(x), crate::noise::floor_i(y));
        let (tx, ty) = (x - xi as f32, y - yi as f32);
        let i0 = (xi as usize) & (MAP_W - 1);
        let i1 = (i0 + 1) & (MAP_W - 1);
        let j0 = yi.max(0) as usize;
        let j1 = (j0 + 1).min(MAP_H - 1);
        let (a, b) = (self.radius[j0 * MAP_W + i0], self.radius[j0 * MAP_W + i1]);
        let (c, d) = (self.radius[j1 * MAP_W + i0], self.radius[j1 * MAP_W + i1]);
        let top = a + (b - a) * tx;
        top + (c + (d - c) * tx - top) * ty
    }

    /// The bilinear corners of four lanes in the wall table.
    #[inline]
    fn corners4(phi: wide::f32x4, v: wide::f32x4) -> Corners4 {
        use wide::{f32x4, i32x4};
        let x = (phi + f32x4::splat(PI)) * f32x4::splat(MAP_W as f32 / (2.0 * PI));
        let y = ((v + f32x4::ONE) * f32x4::splat(0.5 * (MAP_H - 1) as f32))
            .max(f32x4::ZERO)
            .min(f32x4::splat((MAP_H - 1) as f32 - 1e-3));
        // Both coordinates are non-negative here: truncation is the floor.
        let (xi, yi) = (x.fast_trunc_int(), y.fast_trunc_int());
        let (tx, ty) = (x - xi.round_float(), y - yi.round_float());
        let wrap = i32x4::splat(MAP_W as i32 - 1);
        let (i0, last) = (xi & wrap, i32x4::splat(MAP_H as i32 - 1));
        let i1 = (i0 + i32x4::ONE) & wrap;
        let j0 = yi.max(i32x4::ZERO).min(last);
        let (r0, r1) = (j0 * i32x4::splat(MAP_W as i32), (j0 + i32x4::ONE).min(last) * i32x4::splat(MAP_W as i32));
        let idx = [r0 + i0, r0 + i1, r1 + i0, r1 + i1].map(|k| k.to_array().map(|k| k as usize));
        Corners4 { idx, tx, ty }
    }

    /// Four lanes of [`Scene::sample_r`].
    #[inline]
    pub(crate) fn sample_r4(&self, phi: wide::f32x4, v: wide::f32x4) -> wide::f32x4 {
        let Corners4 { idx, tx, ty } = Self::corners4(phi, v);
        let r = &self.radius;
        let [a, b, c, d] = idx.map(|k| wide::f32x4::new([r[k[0]], r[k[1]], r[k[2]], r[k[3]]]));
        let top = a + (b - a) * tx;
        top + (c + (d - c) * tx - top) * ty
    }

    /// Bilinear sample of every field of the wall table at longitudes `phi` (radians) and heights
    /// `v`, four lanes: each lane's corners loaded as vectors of their fields and mixed, then
    /// the lanes transposed into one vector per field.
    #[inline]
    pub(crate) fn sample4(&self, phi: wide::f32x4, v: wide::f32x4) -> WallSample4 {
        use wide::f32x4;
        let corners = Self::corners4(phi, v);
        let Corners4 { idx, tx, ty } = corners;
        let (txa, tya) = (tx.to_array(), ty.to_array());
        let fields = |t: &WallTexel| {
            (f32x4::new([t.r, t.dr_dphi, t.dr_dv, t.tint]), f32x4::new([t.vessel[0], t.vessel[1], 0.0, 0.0]))
        };
        // Per lane: the first vector mixed; the vessel fields mixed with their derivatives in
        // the two fractions.
        let (mut first, mut value, mut d_tx, mut d_ty) =
            ([f32x4::ZERO; 4], [f32x4::ZERO; 4], [f32x4::ZERO; 4], [f32x4::ZERO; 4]);
        for l in 0..4 {
            let at = |k: usize| fields(&self.wall[idx[k][l]]);
            let [a, b, c, d] = [at(0), at(1), at(2), at(3)];
            let (tx, ty) = (f32x4::splat(txa[l]), f32x4::splat(tya[l]));
            first[l] = bilinear(a.0, b.0, c.0, d.0, tx, ty);
            let (a, b, c, d) = (a.1, b.1, c.1, d.1);
            value[l] = bilinear(a, b, c, d, tx, ty);
            d_tx[l] = (f32x4::ONE - ty) * (b - a) + ty * (d - c);
            d_ty[l] = (f32x4::ONE - tx) * (c - a) + tx * (d - b);
        }
        let [r, dr_dphi, dr_dv, tint] = f32x4::transpose(first);
        let ([v0, v1, ..], [x0, x1, ..], [y0, y1, ..]) =
            (f32x4::transpose(value), f32x4::transpose(d_tx), f32x4::transpose(d_ty));
        let (sx, sy) = (f32x4::splat(MAP_W as f32 / (2.0 * PI)), f32x4::splat((MAP_H - 1) as f32 / 2.0));
        WallSample4 { r, dr_dphi, dr_dv, tint, vessel: [(v0, x0 * sx, y0 * sy), (v1, x1 * sx, y1 * sy)], corners }
    }

    /// Bilinear sample of the fine-detail tile at surface coordinates `(a, b)` in mm, four
    /// lanes: corners gathered per lane, interpolated in SIMD.
    #[inline]
    pub(crate) fn detail4(&self, a: wide::f32x4, b: wide::f32x4) -> Detail4 {
        use wide::{f32x4, i32x4};
        let k = f32x4::splat(DETAIL_TEXELS as f32 / DETAIL_MM);
        let (x, y) = (a * k, b * k);
        // Floors (truncation, one less where that rounded up), wrapped onto the periodic tile.
        let floor = |x: f32x4| {
            let t = x.fast_trunc_int();
            t + wide::bytemuck::cast::<f32x4, i32x4>(x.simd_lt(t.round_float()))
        };
        let (xi, yi) = (floor(x), floor(y));
        let (tx, ty) = (x - xi.round_float(), y - yi.round_float());
        let m = i32x4::splat(DETAIL_TEXELS as i32 - 1);
        let (i0, j0) = (xi & m, yi & m);
        let (i1, j1) = ((i0 + i32x4::ONE) & m, (j0 + i32x4::ONE) & m);
        let (r0, r1) = (j0 * i32x4::splat(DETAIL_TEXELS as i32), j1 * i32x4::splat(DETAIL_TEXELS as i32));
        let idx = [r0 + i0, r0 + i1, r1 + i0, r1 + i1].map(|k| k.to_array().map(|k| k as usize));
        let (first, second) = mix_lanes(&self.detail_tile, &idx, tx, ty, |t| {
            let (c, b) = (t.capillary, t.bump);
            (f32x4::new([c.0, c.1, c.2, b.0]), f32x4::new([b.1, t.mottle, 0.0, 0.0]))
        });
        let ([c0, c1, c2, b0], [b1, mottle, ..]) = (f32x4::transpose(first), f32x4::transpose(second));
        Detail4 { capillary: (c0, c1, c2), bump: (b0, b1), mottle }
    }

    /// [`Scene::wall_residual`] for a precomputed breathing phase (inner loops).
    #[inline]
    pub(crate) fn wall_residual_at(&self, p: Vector3<f32>, breath_phase: f32) -> f32 {
        let n = p.norm();
        let v = (p.z / n).clamp(-1.0, 1.0);
        n - self.sample_r(fast_atan2(p.y, p.x), v) * self.breath(breath_phase, v)
    }

    /// Wall radius in the direction of `p` (any non-zero vector) at time `t`.
    pub fn wall_radius(&self, p: Vector3<f32>, t: f32) -> f32 {
        let n = p.norm();
        let v = (p.z / n).clamp(-1.0, 1.0);
        let phi = fast_atan2(p.y, p.x);
        self.sample_r(phi, v) * self.breath(self.breath_phase(t), v)
    }

    /// Signed distance along the radius from the point `p` to the wall at time `t`:
    /// `|p| - R(p / |p|, t)`; zero on the wall.
    pub fn wall_residual(&self, p: Vector3<f32>, t: f32) -> f32 {
        p.norm() - self.wall_radius(p, t)
    }
}

impl Tool {
    fn new(s: u32, kind: ToolKind) -> Self {
        let jitter = |k: u32| (crate::noise::hash(s ^ k) >> 8) as f32 / 16_777_216.0 - 0.5;
        // Tip about 45 mm in front of the scope's rest position, a little left of centre; the
        // shaft leaves the view at its upper right, as a stapler held across the field.
        let (f0, r0) = crate::motion::heading(crate::motion::REST_YAW_DEG.to_radians(), 0.0);
        let (f0, r0) = (f0.cast::<f32>(), r0.cast::<f32>());
        let up = Vector3::z();
        let eye = Vector3::from(crate::motion::REST_EYE).cast::<f32>();
        let tip = eye + f0 * (48.0 + 4.0 * jitter(11)) + r0 * (4.0 + 3.0 * jitter(12)) - up * (7.0 + 2.0 * jitter(13));
        let axis = (-f0 * 0.45 + r0 * 0.7 + up * (0.55 + 0.1 * jitter(14))).normalize();
        // Jaws opened towards the camera's side: roll the tool about its axis.
        let rot = UnitQuaternion::rotation_between(&Vector3::x(), &axis).unwrap_or_else(UnitQuaternion::identity);
        let roll = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.9 + 0.3 * jitter(15));
        let world_from_tool = Isometry3::from_parts(Translation3::from(tip), rot * roll);
        let opening = match kind {
            ToolKind::Stapler => 0.0,
            ToolKind::Grasper => (8.0 + 8.0 * (jitter(16) + 0.5)).to_radians(),
        };
        let mut tool = Self {
            kind,
            opening,
            tool_from_world: world_from_tool.inverse(),
            world_from_tool,
            visible_len: 0.0,
            entry_len: 0.0,
            motion: None,
        };
        tool.visible_len = tool.total_len();
        tool
    }

    /// Length of the jaws along the axis.
    pub fn jaw_len(&self) -> f32 {
        match self.kind {
            ToolKind::Stapler => JAW_LEN,
            ToolKind::Grasper => GRASPER_JAW_LEN,
        }
    }

    /// Length of the whole tool, jaws, collar and shaft.
    pub fn total_len(&self) -> f32 {
        match self.kind {
            ToolKind::Stapler => JAW_LEN + COLLAR_LEN + SHAFT_LEN,
            ToolKind::Grasper => GRASPER_JAW_LEN + GRASPER_COLLAR_LEN + SHAFT_LEN,
        }
    }

    /// The collar's and the shaft's radius.
    fn radii(&self) -> (f32, f32) {
        match self.kind {
            ToolKind::Stapler => (COLLAR_R, SHAFT_R),
            ToolKind::Grasper => (GRASPER_COLLAR_R, GRASPER_SHAFT_R),
        }
    }

    /// A point or direction in tool coordinates moved into the frame of the grasper's jaw
    /// `upper` (which is its box's frame): rotated about the hinge by minus the jaw's opening.
    fn to_jaw(&self, upper: bool, p: &Vector3<f32>, is_point: bool) -> Vector3<f32> {
        let a = if upper { -self.opening } else { self.opening };
        let hinge = Vector3::new(GRASPER_JAW_LEN, 0.0, 0.0);
        let q = if is_point { p - hinge } else { *p };
        let (sa, ca) = a.sin_cos();
        let r = Vector3::new(q.x * ca + q.z * sa, q.y, -q.x * sa + q.z * ca);
        if is_point { r + hinge } else { r }
    }

    /// The box of the grasper's jaw `upper`, in the jaw's frame.
    fn jaw_box(upper: bool) -> ([f32; 3], [f32; 3]) {
        let (lo, hi) = GRASPER_JAW;
        if upper { (lo, hi) } else { ([lo[0], lo[1], -hi[2]], [hi[0], hi[1], -lo[2]]) }
    }

    /// Nearest hit of the ray `o + t d` (world frame, `d` unit) with the tool: distance along
    /// the ray, the hit in tool coordinates, the outward normal in tool coordinates, the part.
    pub fn intersect(&self, o: &Point3<f32>, d: &Vector3<f32>) -> Option<(f32, Point3<f32>, Vector3<f32>, ToolPart)> {
        self.intersect_local(&(self.tool_from_world * o), &(self.tool_from_world.rotation * d))
    }

    /// [`Tool::intersect`] for a ray already in tool coordinates.
    #[inline]
    pub fn intersect_local(
        &self,
        lo: &Point3<f32>,
        ld: &Vector3<f32>,
    ) -> Option<(f32, Point3<f32>, Vector3<f32>, ToolPart)> {
        let (lo, ld) = (*lo, *ld);
        // Everything lies inside a cylinder of radius BOUND_R about the axis, between x = 0 and
        // the length inside the cavity: reject rays that miss that bound with one quadratic.
        let a = ld.y * ld.y + ld.z * ld.z;
        let b = lo.y * ld.y + lo.z * ld.z;
        let c = lo.y * lo.y + lo.z * lo.z - BOUND_R * BOUND_R;
        let disc = b * b - a * c;
        if disc < 0.0 || a < 1e-12 {
            return None;
        }
        let root = disc.sqrt();
        let (t0, t1) = (((-b - root) / a).max(0.0), (-b + root) / a);
        if t1 <= 0.0 {
            return None;
        }
        let (x0, x1) = (lo.x + t0 * ld.x, lo.x + t1 * ld.x);
        if x0.max(x1) < 0.0 || x0.min(x1) > self.visible_len {
            return None;
        }
        let mut best: Option<(f32, Vector3<f32>, ToolPart)> = None;
        let mut take = |hit: Option<(f32, Vector3<f32>)>, part: ToolPart| {
            if let Some((t, n)) = hit
                && best.is_none_or(|b| t < b.0)
            {
                best = Some((t, n, part));
            }
        };
        let (collar_r, shaft_r) = self.radii();
        let (jaw, total) = (self.jaw_len(), self.total_len());
        let collar_end = total - SHAFT_LEN;
        take(ray_cylinder_x(&lo, &ld, shaft_r, collar_end, total), ToolPart::Shaft);
        take(ray_cylinder_x(&lo, &ld, collar_r, jaw, collar_end), ToolPart::Collar);
        match self.kind {
            ToolKind::Stapler => {
                take(ray_box(&lo, &ld, ANVIL.0, ANVIL.1), ToolPart::Anvil);
                take(ray_box(&lo, &ld, CARTRIDGE.0, CARTRIDGE.1), ToolPart::Cartridge);
            }
            ToolKind::Grasper => {
                for upper in [true, false] {
                    // The ray in the jaw's frame; the normal back in the tool's.
                    let (jo, jd) = (self.to_jaw(upper, &lo.coords, true), self.to_jaw(upper, &ld, false));
                    let (blo, bhi) = Self::jaw_box(upper);
                    let hit =
                        ray_box(&Point3::from(jo), &jd, blo, bhi).map(|(t, n)| (t, self.to_jaw(!upper, &n, false)));
                    take(hit, ToolPart::Jaw);
                }
            }
        }
        best.map(|(t, n, part)| (t, lo + ld * t, n, part))
    }

    /// The tool where it is at scene time `t`: itself when held still; a moving tool drawn back
    /// along its shaft and pivoted about its entry point (see [`ToolMotion`]).
    pub fn at(&self, t: f32) -> Tool {
        let Some(m) = self.motion else { return self.clone() };
        let tau = std::f32::consts::TAU;
        let back = m.slide_mm * (0.5 - 0.5 * (tau * t / m.slide_period_s + m.phase[0]).cos());
        let angle = m.sway_rad * (tau * t / m.sway_period_s + m.phase[1]).sin();
        // In the tool's own frame: pivot about the entry point (the jaws swing across the view,
        // about the anvil's axis +z), then slide back along +x.
        let pivot = Vector3::new(self.entry_len, 0.0, 0.0);
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
        let local = Isometry3::from_parts(Translation3::from(pivot - rot * pivot), rot)
            * Isometry3::translation(back, 0.0, 0.0);
        let world_from_tool = self.world_from_tool * local;
        Tool { world_from_tool, tool_from_world: world_from_tool.inverse(), ..self.clone() }
    }

    /// Signed distance from a world point to the tool's surface (negative inside).
    pub fn distance(&self, p_world: &Point3<f32>) -> f32 {
        let p = self.tool_from_world * p_world;
        let (collar_r, shaft_r) = self.radii();
        let (jaw, total) = (self.jaw_len(), self.total_len());
        let shaft = sd_cylinder_x(&p, shaft_r, total - SHAFT_LEN, total);
        let collar = sd_cylinder_x(&p, collar_r, jaw, total - SHAFT_LEN);
        let jaws = match self.kind {
            ToolKind::Stapler => sd_box(&p, ANVIL.0, ANVIL.1).min(sd_box(&p, CARTRIDGE.0, CARTRIDGE.1)),
            ToolKind::Grasper => [true, false]
                .map(|upper| {
                    let (lo, hi) = Self::jaw_box(upper);
                    sd_box(&Point3::from(self.to_jaw(upper, &p.coords, true)), lo, hi)
                })
                .into_iter()
                .fold(f32::INFINITY, f32::min),
        };
        shaft.min(collar).min(jaws)
    }
}

/// Ray against a capped cylinder around the x axis, `x0 <= x <= x1`, radius `r`.
fn ray_cylinder_x(o: &Point3<f32>, d: &Vector3<f32>, r: f32, x0: f32, x1: f32) -> Option<(f32, Vector3<f32>)> {
    let mut best: Option<(f32, Vector3<f32>)> = None;
    let a = d.y * d.y + d.z * d.z;
    if a > 1e-12 {
        let b = o.y * d.y + o.z * d.z;
        let c = o.y * o.y + o.z * o.z - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let x = o.x + t * d.x;
            if t > 1e-3 && (x0..=x1).contains(&x) {
                let n = Vector3::new(0.0, o.y + t * d.y, o.z + t * d.z) / r;
                best = Some((t, n));
            }
        }
    }
    for (xc, nx) in [(x0, -1.0f32), (x1, 1.0)] {
        if d.x.abs() > 1e-9 {
            let t = (xc - o.x) / d.x;
            let (y, z) = (o.y + t * d.y, o.z + t * d.z);
            if t > 1e-3 && y * y + z * z <= r * r && best.is_none_or(|b| t < b.0) {
                best = Some((t, Vector3::new(nx, 0.0, 0.0)));
            }
        }
    }
    best
}

/// `a` to `b` along `tx`, `c` to `d` along `tx`, and between the two along `ty`: the bilinear
/// mix of four corners (top-left, top-right, bottom-left, bottom-right).
#[inline(always)]
fn bilinear(
    a: wide::f32x4,
    b: wide::f32x4,
    c: wide::f32x4,
    d: wide::f32x4,
    tx: wide::f32x4,
    ty: wide::f32x4,
) -> wide::f32x4 {
    let top = a + (b - a) * tx;
    top + (c + (d - c) * tx - top) * ty
}

/// Bilinear samples of a table at four lanes, texel by texel: each lane's four corners
/// (`idx[corner][lane]`) loaded as the two vectors of fields that `fields` makes of a texel,
/// and mixed with that lane's fractions. Returns the lanes' two mixed vectors, lane by lane
/// (transpose them for one vector per field). Each field goes through the same operations as
/// when the fields are gathered across the lanes first, so the results are the same, bit for
/// bit, with a quarter of the loads.
#[inline(always)]
fn mix_lanes<T>(
    table: &[T],
    idx: &[[usize; 4]; 4],
    tx: wide::f32x4,
    ty: wide::f32x4,
    fields: impl Fn(&T) -> (wide::f32x4, wide::f32x4),
) -> ([wide::f32x4; 4], [wide::f32x4; 4]) {
    let (txa, tya) = (tx.to_array(), ty.to_array());
    let lane = |l: usize| {
        let at = |k: usize| fields(&table[idx[k][l]]);
        let [a, b, c, d] = [at(0), at(1), at(2), at(3)];
        let (tx, ty) = (wide::f32x4::splat(txa[l]), wide::f32x4::splat(tya[l]));
        (bilinear(a.0, b.0, c.0, d.0, tx, ty), bilinear(a.1, b.1, c.1, d.1, tx, ty))
    };
    let [l0, l1, l2, l3] = [lane(0), lane(1), lane(2), lane(3)];
    ([l0.0, l1.0, l2.0, l3.0], [l0.1, l1.1, l2.1, l3.1])
}

/// Ray against an axis-aligned box (slab method), with the normal of the face hit.
fn ray_box(o: &Point3<f32>, d: &Vector3<f32>, lo: [f32; 3], hi: [f32; 3]) -> Option<(f32, Vector3<f32>)> {
    let (mut tmin, mut tmax) = (f32::NEG_INFINITY, f32::INFINITY);
    let mut axis = 0;
    let mut sign = 0.0;
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut t0, mut t1) = ((lo[k] - o[k]) * inv, (hi[k] - o[k]) * inv);
        let mut s = -1.0;
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
            s = 1.0;
        }
        if t0 > tmin {
            tmin = t0;
            axis = k;
            sign = s;
        }
        tmax = tmax.min(t1);
    }
    if tmin > tmax || tmin <= 1e-3 {
        return None;
    }
    let mut n = Vector3::zeros();
    n[axis] = sign;
    Some((tmin, n))
}

fn sd_box(p: &Point3<f32>, lo: [f32; 3], hi: [f32; 3]) -> f32 {
    let c = Vector3::new((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0);
    let h = Vector3::new((hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0, (hi[2] - lo[2]) / 2.0);
    let q = (p.coords - c).abs() - h;
    q.map(|v| v.max(0.0)).norm() + q.max().min(0.0)
}

fn sd_cylinder_x(p: &Point3<f32>, r: f32, x0: f32, x1: f32) -> f32 {
    let radial = (p.y * p.y + p.z * p.z).sqrt() - r;
    let axial = (x0 - p.x).max(p.x - x1);
    let outside = (radial.max(0.0).powi(2) + axial.max(0.0).powi(2)).sqrt();
    outside + radial.max(axial).min(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_hits_box_and_cylinder_where_expected() {
        let o = Point3::new(15.0, 0.0, 50.0);
        let d = Vector3::new(0.0, 0.0, -1.0);
        let (t, n) = ray_box(&o, &d, ANVIL.0, ANVIL.1).expect("hit");
        assert!((t - (50.0 - 4.2)).abs() < 1e-4 && n.z == 1.0);
        let o = Point3::new(100.0, 0.0, 50.0);
        let (t, n) = ray_cylinder_x(&o, &d, SHAFT_R, 36.0, 196.0).expect("hit");
        assert!((t - 45.0).abs() < 1e-4 && (n.z - 1.0).abs() < 1e-5);
        assert!(sd_cylinder_x(&Point3::new(100.0, 0.0, 5.0), SHAFT_R, 36.0, 196.0).abs() < 1e-5);
    }

    #[test]
    fn wall_is_an_ellipsoid_with_folds() {
        let scene = Scene::new(1, false, true);
        for dir in [Vector3::x(), Vector3::y(), -Vector3::x()] {
            let r = scene.wall_radius(dir, 0.0);
            assert!((45.0..110.0).contains(&r), "{r}");
        }
    }
}
