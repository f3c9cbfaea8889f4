//! The surgical look: organs with their own shape and material in a deeper cavity, vessels under
//! the surface, metal instruments, smoke and blood, and the look randomised per seed.
//!
//! The wall stays the star-shaped surface of [`crate::Scene`], so the ray cast and the ground
//! truth are unchanged; what changes is its radius, which now carries organs:
//!
//! - a **liver** lobe bulging 25–40 % of the cavity's radius towards the scope, smooth, above
//!   the scope's usual line of sight and to one side of it (drawn per seed), so frames see its
//!   edge and the cavity behind it: near surfaces at 20–40 mm and the far wall at 150–200 mm;
//! - a **gallbladder** hanging under the liver's edge;
//! - **fat** in lobular patches, and **bowel** loops everywhere else.
//!
//! Each texel of the wall carries an albedo and a gloss blended from its organs (and from blood
//! where `blood` asks for it), and how much of the vessel network shows through. Per seed the
//! colours of every organ, the white balance, the light's power, the gloss, the ambient light and
//! the sensor noise are drawn from ranges, so many seeds show many looks ("domain
//! randomisation").

use crate::noise::{fbm3, hash};

/// The surgical look's options, from `[sim]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurgicalOptions {
    /// Smoke density, 0 to 1.
    pub smoke: f32,
    /// Share of the tissue covered by blood, 0 to 0.5.
    pub blood: f32,
}

/// What a wall texel is made of.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C)] // The fields in this order, so that the first four load as one vector.
pub(crate) struct Material {
    /// Linear albedo.
    pub alb: [f32; 3],
    /// Strength of the wet highlights, about 0.5 (fat, liver) to 2 (blood).
    pub gloss: f32,
    /// How much the vessel network shows through, 0 to 1.
    pub vessel: f32,
}

/// The per-scene part of the surgical look.
pub(crate) struct Surgical {
    /// One material per wall texel, the wall table's layout.
    pub material: Vec<Material>,
    /// The lens light's power, relative to the classic look's.
    pub light_gain: f32,
    /// The highlights' strength.
    pub spec_gain: f32,
    /// The ambient light's strength.
    pub ambient_gain: f32,
    /// Sensor noise relative to `sim.noise_sigma`.
    pub noise_gain: f32,
    /// Smoke density per mm of path (0: none).
    pub smoke_per_mm: f32,
    /// The smoke's colour, as lit by the lens light.
    pub smoke_rgb: [f32; 3],
    /// Colour of the stapler's cartridge (manufacturers colour them by staple height).
    pub cartridge: [f32; 3],
}

/// Uniform in `[-0.5, 0.5)` from a hash key.
fn jitter(s: u32, k: u32) -> f32 {
    (hash(s ^ k) >> 8) as f32 / 16_777_216.0 - 0.5
}

/// Unit vector at azimuth `az` and elevation `el` (radians).
fn direction(az: f32, el: f32) -> [f32; 3] {
    [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// A round organ on the wall: where it is centred, its angular radius and edge, how far it
/// bulges towards the centre of the cavity (a fraction of the local radius).
struct Lobe {
    centre: [f32; 3],
    cos_outer: f32,
    cos_inner: f32,
    bulge: f32,
}

impl Lobe {
    fn new(centre: [f32; 3], radius: f32, edge: f32, bulge: f32) -> Self {
        Self { centre, cos_outer: (radius + edge).cos(), cos_inner: (radius - edge).max(0.0).cos(), bulge }
    }

    /// The lobe's weight at direction `u`, its outline roughened by `wobble` (in cosine units).
    fn weight(&self, u: [f32; 3], wobble: f32) -> f32 {
        smoothstep(self.cos_outer, self.cos_inner, dot(u, self.centre) + wobble)
    }
}

/// The organs of one scene: built once, asked per wall texel.
pub(crate) struct Organs {
    s: u32,
    liver: Lobe,
    gallbladder: Lobe,
    blood_threshold: f32,
    palette: [[f32; 3]; 5],
    gloss: [f32; 5],
}

/// Radius under which no organ pushes the wall: the scope's positions stay more than 10 mm
/// inside it (the motion profiles keep the eye within about 45 mm of the centre).
pub(crate) const MIN_RADIUS_MM: f32 = 58.0;

/// Organs in palette order.
const LIVER: usize = 0;
const GALLBLADDER: usize = 1;
const FAT: usize = 2;
const BOWEL: usize = 3;
const BLOOD: usize = 4;

/// Linear albedo of each organ before randomisation: dark red-brown liver, olive gallbladder,
/// yellow fat, pink bowel and peritoneum, dark blood.
const PALETTE: [[f32; 3]; 5] =
    [[0.36, 0.085, 0.065], [0.30, 0.34, 0.14], [0.86, 0.62, 0.26], [0.80, 0.40, 0.35], [0.20, 0.012, 0.016]];
/// Gloss of each organ: the gallbladder's serosa and blood shine most.
const GLOSS: [f32; 5] = [0.7, 1.5, 0.45, 1.0, 2.0];

impl Organs {
    /// The organs of scene hash `s` with `opts`, seen by a scope that usually looks along the
    /// world azimuth `view_az` (radians).
    pub(crate) fn new(s: u32, view_az: f32, opts: &SurgicalOptions) -> Self {
        let j = |k: u32| jitter(s, k);
        let deg = |d: f32| d.to_radians();
        // The liver: above the line of sight, to one side; large.
        let liver_c = direction(view_az + deg(-70.0 + 120.0 * (j(31) + 0.5)), deg(15.0 + 30.0 * (j(32) + 0.5)));
        let liver_r = deg(35.0 + 20.0 * (j(33) + 0.5));
        let liver = Lobe::new(liver_c, liver_r, deg(14.0), 0.25 + 0.15 * (j(34) + 0.5));
        // The gallbladder under the liver's lower edge.
        let (az, el) = (liver_c[1].atan2(liver_c[0]), liver_c[2].asin());
        let gb_c = direction(az + deg(25.0 * j(35)), el - liver_r * 0.85);
        let gallbladder = Lobe::new(gb_c, deg(12.0 + 6.0 * (j(36) + 0.5)), deg(6.0), 0.10);
        // Blood: the (1 - blood) quantile of its field over random directions.
        let mut field: Vec<f32> = (0..4096u32)
            .map(|k| {
                let u = direction(
                    (hash(s ^ 0xb0 ^ k.wrapping_mul(2)) >> 8) as f32 / 16_777_216.0 * std::f32::consts::TAU,
                    ((hash(s ^ 0xb1 ^ k.wrapping_mul(2)) >> 8) as f32 / 16_777_216.0 * 2.0 - 1.0).asin(),
                );
                Self::blood_field(s, u)
            })
            .collect();
        field.sort_by(f32::total_cmp);
        let q = ((1.0 - opts.blood.clamp(0.0, 0.5)) * (field.len() - 1) as f32) as usize;
        let blood_threshold = if opts.blood > 0.0 { field[q] } else { f32::INFINITY };
        // Randomised colours: each organ's channels by ±10 %, then one white balance for all.
        let balance = [1.0 + 0.16 * j(40), 1.0 + 0.12 * j(41), 1.0 + 0.2 * j(42)];
        let palette = std::array::from_fn(|o| {
            std::array::from_fn(|c| PALETTE[o][c] * (1.0 + 0.2 * j(50 + (o * 3 + c) as u32)) * balance[c])
        });
        let gloss = std::array::from_fn(|o| GLOSS[o] * (1.0 + 0.5 * j(70 + o as u32)));
        Self { s, liver, gallbladder, blood_threshold, palette, gloss }
    }

    /// Blood pools low: a noise field biased towards the cavity's floor.
    fn blood_field(s: u32, u: [f32; 3]) -> f32 {
        let p = u.map(|c| c * 75.0);
        fbm3(s ^ 0xb100, p, 1.0 / 16.0, 3, 0.5) - 0.25 * u[2]
    }

    /// The wall at unit direction `u` over the cavity's smooth radius `base`, with the classic
    /// folds `folds` (mm) and tint field `tint`: the radius and the material there.
    pub(crate) fn at(&self, u: [f32; 3], base: f32, folds: f32, tint: f32) -> (f32, Material) {
        let s = self.s;
        let p = u.map(|c| c * 75.0);
        let wobble = 0.05 * fbm3(s ^ 0x11e4, p, 1.0 / 20.0, 3, 0.5);
        let w_liver = self.liver.weight(u, wobble);
        let w_gb = self.gallbladder.weight(u, 0.5 * wobble) * (1.0 - 0.5 * w_liver);
        let free = (1.0 - w_liver) * (1.0 - w_gb);
        let w_fat = smoothstep(0.02, 0.16, fbm3(s ^ 0x0fa7, p, 1.0 / 30.0, 3, 0.5)) * free;
        let w_bowel = (free - w_fat).max(0.0);
        // Bowel loops: ridges where a noise field crosses zero; fat: small lobules.
        let loops = fbm3(s ^ 0x100b, p, 1.0 / 22.0, 2, 0.5);
        let loop_ridge = (1.0 - (loops.abs() * 5.0).min(1.0)).powi(2);
        let lobules = fbm3(s ^ 0x10b, p, 1.0 / 4.0, 2, 0.5);
        let bulge = self.liver.bulge * w_liver + self.gallbladder.bulge * w_gb;
        let r = base * (1.0 - bulge) + folds * (1.0 - 0.85 * w_liver - 0.6 * w_gb) - 7.0 * loop_ridge * w_bowel
            + 2.5 * lobules * w_fat;
        let w_blood = if self.blood_threshold.is_finite() {
            smoothstep(self.blood_threshold, self.blood_threshold + 0.04, Self::blood_field(s, u))
        } else {
            0.0
        };
        // `w` is indexed like `palette` and `gloss`, by the organ constants.
        const { assert!(LIVER == 0 && GALLBLADDER == 1 && FAT == 2 && BOWEL == 3) };
        let w = [w_liver, w_gb, w_fat, w_bowel];
        let shade = 0.85 + 0.3 * smoothstep(-0.35, 0.55, tint);
        let mut alb = [0f32; 3];
        let mut gloss = 0.0;
        for (o, &wo) in w.iter().enumerate() {
            for (a, c) in alb.iter_mut().zip(self.palette[o]) {
                *a += wo * c * shade;
            }
            gloss += wo * self.gloss[o];
        }
        for (a, c) in alb.iter_mut().zip(self.palette[BLOOD]) {
            *a += (c - *a) * w_blood;
        }
        gloss += (self.gloss[BLOOD] - gloss) * w_blood;
        let vessel = (w_bowel + 0.3 * w_fat + 0.15 * w_liver + 0.6 * w_gb) * (1.0 - w_blood);
        (r.max(MIN_RADIUS_MM), Material { alb, gloss, vessel })
    }
}

impl Surgical {
    /// The scene-wide draws of the look for scene hash `s`, with the materials of the wall table.
    pub(crate) fn new(s: u32, opts: &SurgicalOptions, material: Vec<Material>) -> Self {
        let j = |k: u32| jitter(s, k);
        let cartridges = [[0.75, 0.75, 0.72], [0.10, 0.22, 0.55], [0.62, 0.48, 0.12], [0.10, 0.40, 0.18]];
        Self {
            material,
            light_gain: 0.3f32 * (0.9f32 / 0.3).powf(j(80) + 0.5),
            spec_gain: 0.5 + (j(81) + 0.5),
            ambient_gain: 0.5 + 1.5 * (j(82) + 0.5),
            noise_gain: 0.5 * 4f32.powf(j(83) + 0.5),
            smoke_per_mm: opts.smoke.clamp(0.0, 1.0) / 60.0,
            smoke_rgb: [0.55, 0.53, 0.50],
            cartridge: cartridges[(hash(s ^ 84) % cartridges.len() as u32) as usize],
        }
    }
}
