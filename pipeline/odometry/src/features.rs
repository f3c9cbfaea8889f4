//! Keypoints and descriptors for endoscopic images: FAST-9 corners spread over a grid, with
//! intensity-centroid orientation and steered BRIEF descriptors (the ORB recipe, single scale).
//!
//! Why this choice: binary descriptors cost a few microseconds each and match by popcount, which
//! fits a 15 ms budget per 640×480 frame on two cores where SIFT does not. The endoscopic
//! difficulties are handled around the detector rather than inside it:
//! - *uneven light*: preprocessing has normalised the brightness, the FAST threshold adapts to
//!   the number of corners, and the grid keeps the best corners of each cell, so dim regions
//!   keep keypoints instead of being starved by bright ones;
//! - *specular highlights*: corners within [`SPECULAR_GUARD`] pixels of a saturated pixel are
//!   discarded (highlights move with the light, not with the tissue);
//! - *low texture*: the threshold drops towards [`MIN_THRESHOLD`]; what is left is judged by
//!   matching and RANSAC, and a frame without enough support is reported as lost;
//! - *the scope's round field of view*: corners whose descriptor patch leaves the circle are
//!   discarded (the dark border's edge is not anatomy);
//! - *instruments* (with [`DetectorParams::instruments`]): corners whose surroundings are mostly
//!   instrument-coloured are discarded, a classical segmentation by colour: tissue is red-
//!   dominant and saturated (pink mucosa, dark red liver, yellow fat), while instruments are
//!   grey or black steel and plastic, or coloured in hues tissue does not have (green to blue
//!   cartridges and insulation). Instruments move on their own, so they are not the scene.
//!
//! A single scale is enough frame to keyframe because keyframes are renewed before the scale
//! changes much (see the tracker).
//!
//! The pixel loops (luminance, smoothing, the FAST segment test and score on 32 pixels at a
//! time, the orientation moments, BRIEF) are compiled once per instruction set by `pulp` and
//! chosen when the detector is built: the release binary targets x86-64-v2 and runs them with
//! AVX2 or AVX-512 where the CPU has them. Every instruction set gives identical keypoints and
//! descriptors (all integer arithmetic; tested), so results never depend on the machine.

use endo_core::image::{RgbImage, luma};

/// Radius of the descriptor patch; corners closer than this to the border are not used.
pub const PATCH_RADIUS: i32 = 15;
/// Corners within this many pixels of a specular highlight are discarded.
pub const SPECULAR_GUARD: i32 = 6;
/// Half the side of the box around a corner whose pixels decide whether it is on an instrument.
pub const INSTRUMENT_GUARD: i32 = 5;
/// Pixels darker than this (luminance) are too dark to tell tissue from an instrument by colour.
pub const INSTRUMENT_MIN_LUMA: u8 = 24;

/// Whether a pixel's colour can tell tissue from an instrument: neither too dark nor a
/// highlight (luminance `y` in [`INSTRUMENT_MIN_LUMA`] to `specular_level`).
#[inline(always)]
pub fn colour_decides(y: u8, specular_level: u8) -> bool {
    y >= INSTRUMENT_MIN_LUMA && y < specular_level
}

/// True for a pixel that looks like an instrument rather than tissue: its colour decides
/// ([`colour_decides`]), and it is either grey (saturation below 1/5) or of a hue tissue does
/// not have (green or blue clearly above red; olive and yellow tissue, where green comes close
/// to red, is not).
#[inline(always)]
pub fn instrument_like(r: u8, g: u8, b: u8, y: u8, specular_level: u8) -> bool {
    let (hi, lo) = (r.max(g).max(b), r.min(g).min(b));
    colour_decides(y, specular_level)
        && (u16::from(hi - lo) * 5 < u16::from(hi) || u16::from(g.max(b)) > u16::from(r) + 12)
}
/// The FAST threshold never adapts below this (8-bit levels), above sensor noise.
pub const MIN_THRESHOLD: u8 = 5;
/// The FAST threshold never adapts above this.
pub const MAX_THRESHOLD: u8 = 80;
const BORDER: i32 = PATCH_RADIUS + 2;
const ANGLE_BINS: usize = 32;
const MAX_CANDIDATES: usize = 1 << 15;

/// A 256-bit binary descriptor.
pub type Descriptor = [u64; 4];

/// A keypoint in the coordinates of the image it was detected in.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Keypoint {
    /// Column, sub-pixel.
    pub x: f32,
    /// Row, sub-pixel.
    pub y: f32,
    /// Corner strength.
    pub score: f32,
    /// Orientation in radians.
    pub angle: f32,
}

/// Detector settings, from `[odometry]`.
#[derive(Debug, Clone, Copy)]
pub struct DetectorParams {
    /// Keypoints kept per frame.
    pub max_features: usize,
    /// Starting FAST threshold.
    pub fast_threshold: u8,
    /// Grid cell side in pixels.
    pub grid_cell: u32,
    /// Luminance of a specular highlight.
    pub specular_level: u8,
    /// Drop corners on instrument-coloured surroundings ([`instrument_like`]).
    pub instruments: bool,
    /// Images wider than this are detected on a copy box-averaged by the smallest integer
    /// factor that brings them to at most this width (see [`Detector::detect`]); 0 detects
    /// every image at its own resolution.
    pub max_width: u32,
}

#[derive(Debug, Clone, Copy, Default)]
struct Candidate {
    x: u16,
    y: u16,
    cell: u32,
    score: u16,
}

/// What one detection saw, for tuning and status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DetectionStats {
    /// Corners after non-maximum suppression.
    pub corners: usize,
    /// Of those, inside the allowed region and away from highlights.
    pub allowed: usize,
    /// Threshold used.
    pub threshold: u8,
}

/// The instruction set a detector's pixel loops run with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstructionSet {
    /// The build's target (x86-64-v2: SSE4.2 and POPCNT), or another architecture's baseline.
    Baseline,
    /// x86-64-v3: AVX2, BMI2, FMA.
    Avx2,
    /// x86-64-v4: AVX-512 F/BW/CD/DQ/VL.
    Avx512,
}

impl InstructionSet {
    fn of(arch: pulp::Arch) -> Self {
        match arch {
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            pulp::Arch::V3(_) => Self::Avx2,
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            pulp::Arch::V4(_) => Self::Avx512,
            _ => Self::Baseline,
        }
    }

    /// The name the start-up log uses.
    pub fn name(self) -> &'static str {
        match self {
            Self::Baseline => "baseline",
            Self::Avx2 => "avx2",
            Self::Avx512 => "avx512",
        }
    }
}

/// FAST + steered BRIEF with all buffers allocated at construction.
#[derive(Debug)]
pub struct Detector {
    params: DetectorParams,
    threshold: u8,
    gray: Vec<u8>,
    smooth: Vec<u8>,
    tmp: Vec<u16>,
    score: Vec<u16>,
    specular: Vec<u32>,
    /// Integral images of instrument-like pixels and of pixels whose colour decides (with
    /// [`DetectorParams::instruments`]).
    instrument: Vec<u32>,
    decided: Vec<u32>,
    raw: Vec<Candidate>,
    nms: Vec<Candidate>,
    kept: Vec<Candidate>,
    pattern: Vec<[[i8; 4]; 256]>,
    /// `pattern` as offsets into a row-major image `pattern_width` pixels wide.
    pattern_offsets: Vec<[[i32; 2]; 256]>,
    pattern_width: usize,
    moments: Moments,
    simd: pulp::Arch,
    /// The box-averaged copy of an image wider than `params.max_width`.
    small: RgbImage,
    /// Input pixels per detection pixel in the last detection.
    factor: u32,
    /// Size of the last detection's luminance image (0 × 0 when it was refused).
    gray_w: u32,
    gray_h: u32,
    /// One reduced row's channel sums.
    reduce_acc: Vec<u32>,
}

/// Pixels of a row block in the orientation moments: the patch's 31 columns and one of weight 0.
const MOMENT_LANES: usize = 32;

/// Weights of the orientation moments, per row offset `v` from the centre (0 to
/// [`PATCH_RADIUS`]) and lane (column offset `lane − 16`): the column offset `u` inside the
/// circular patch and 0 outside (`u`), and 1 inside and 0 outside (`inside`).
#[derive(Debug)]
struct Moments {
    u: [[i32; MOMENT_LANES]; PATCH_RADIUS as usize + 1],
    inside: [[i32; MOMENT_LANES]; PATCH_RADIUS as usize + 1],
}

/// The 16 pixels of the radius-3 Bresenham circle, in order.
const CIRCLE: [(i32, i32); 16] = [
    (0, -3),
    (1, -3),
    (2, -2),
    (3, -1),
    (3, 0),
    (3, 1),
    (2, 2),
    (1, 3),
    (0, 3),
    (-1, 3),
    (-2, 2),
    (-3, 1),
    (-3, 0),
    (-3, -1),
    (-2, -2),
    (-1, -3),
];

/// True when the 16-bit circular mask has 9 contiguous set bits.
fn has_arc9(m: u16) -> bool {
    let m = u32::from(m) | (u32::from(m) << 16);
    let a = m & (m >> 1);
    let b = a & (a >> 2);
    let c = b & (b >> 4);
    (c & (m >> 8)) & 0xffff != 0
}

impl Detector {
    /// A detector for images up to `max_w × max_h`.
    pub fn new(params: DetectorParams, max_w: u32, max_h: u32) -> Self {
        let px = max_w as usize * max_h as usize;
        // A reduced copy is at most max_width wide and, its factor being at least 2, at most
        // half the tallest image high.
        let small_px = if params.max_width > 0 && max_w > params.max_width {
            params.max_width as usize * max_h.div_ceil(2) as usize
        } else {
            0
        };
        let touched = |n: usize| endo_core::image::touched(n, 0u8);
        let mut pattern = Vec::with_capacity(ANGLE_BINS);
        let base = brief_pattern();
        for bin in 0..ANGLE_BINS {
            let a = bin as f64 * std::f64::consts::TAU / ANGLE_BINS as f64;
            let (s, c) = a.sin_cos();
            let mut rot = [[0i8; 4]; 256];
            for (r, p) in rot.iter_mut().zip(base.iter()) {
                let turn = |x: f64, y: f64| ((c * x - s * y).round() as i8, (s * x + c * y).round() as i8);
                let (ax, ay) = turn(f64::from(p[0]), f64::from(p[1]));
                let (bx, by) = turn(f64::from(p[2]), f64::from(p[3]));
                *r = [ax, ay, bx, by];
            }
            pattern.push(rot);
        }
        let mut moments = Moments {
            u: [[0; MOMENT_LANES]; PATCH_RADIUS as usize + 1],
            inside: [[0; MOMENT_LANES]; PATCH_RADIUS as usize + 1],
        };
        for v in 0..=PATCH_RADIUS as usize {
            let r = f64::from(PATCH_RADIUS);
            let umax = (r * r - (v * v) as f64).max(0.0).sqrt().floor() as i32;
            for l in 0..MOMENT_LANES {
                let u = l as i32 - (MOMENT_LANES / 2) as i32;
                if u.abs() <= umax {
                    (moments.u[v][l], moments.inside[v][l]) = (u, 1);
                }
            }
        }
        Self {
            params,
            threshold: params.fast_threshold.clamp(MIN_THRESHOLD, MAX_THRESHOLD),
            gray: touched(px),
            smooth: touched(px),
            tmp: vec![0; px],
            score: vec![0; px],
            specular: vec![0; (max_w as usize + 1) * (max_h as usize + 1)],
            instrument: if params.instruments {
                vec![0; (max_w as usize + 1) * (max_h as usize + 1)]
            } else {
                Vec::new()
            },
            decided: if params.instruments { vec![0; (max_w as usize + 1) * (max_h as usize + 1)] } else { Vec::new() },
            raw: Vec::with_capacity(MAX_CANDIDATES),
            nms: Vec::with_capacity(MAX_CANDIDATES),
            kept: Vec::with_capacity(MAX_CANDIDATES),
            pattern_offsets: vec![[[0; 2]; 256]; ANGLE_BINS],
            pattern_width: 0,
            pattern,
            moments,
            simd: pulp::Arch::new(),
            small: RgbImage::with_capacity(small_px),
            factor: 1,
            gray_w: 0,
            gray_h: 0,
            reduce_acc: Vec::with_capacity(3 * params.max_width as usize),
        }
    }

    /// The same detector restricted to the build's baseline instruction set (x86-64-v2), for
    /// comparisons: its keypoints and descriptors are identical, only slower where the machine
    /// has AVX2 or AVX-512.
    pub fn baseline(mut self) -> Self {
        self.simd = pulp::Arch::Scalar;
        self
    }

    /// The instruction set the pixel loops were dispatched to on this machine.
    pub fn instruction_set(&self) -> InstructionSet {
        InstructionSet::of(self.simd)
    }

    /// The threshold the next detection starts from.
    pub fn threshold(&self) -> u8 {
        self.threshold
    }

    /// The luminance image of the last detection, [`gray_size`](Self::gray_size) pixels.
    pub fn gray(&self) -> &[u8] {
        &self.gray[..self.gray_w as usize * self.gray_h as usize]
    }

    /// Width and height of [`gray`](Self::gray) and the input pixels per luminance pixel
    /// (1, or the reduction factor of an image wider than `max_width`).
    pub fn gray_size(&self) -> (u32, u32, u32) {
        (self.gray_w, self.gray_h, self.factor)
    }

    /// The reduction factor for an image `width` pixels wide: the smallest integer that brings
    /// it to at most `max_width` (1 when it fits or `max_width` is 0).
    pub fn factor_for(&self, width: u32) -> u32 {
        let m = self.params.max_width;
        if m == 0 || width <= m { 1 } else { width.div_ceil(m) }
    }

    /// Detects keypoints in `img` where `allowed(x, y)` holds and writes them and their
    /// descriptors into `keypoints` and `descriptors` (cleared first; never grown beyond
    /// `max_features`). Images larger than the detector's maximum are refused with zero keypoints.
    ///
    /// An image wider than `max_width` is detected on a copy box-averaged by
    /// [`factor_for`](Self::factor_for) its width: corners then sit at the scale of the
    /// texture rather than of sensor noise and compression blocks, and the descriptor patch
    /// spans that many more input pixels. Keypoints, and the positions `allowed` is asked
    /// about, are in `img`'s coordinates either way (pixel centres at integers).
    pub fn detect(
        &mut self,
        img: &RgbImage,
        allowed: impl Fn(f32, f32) -> bool,
        keypoints: &mut Vec<Keypoint>,
        descriptors: &mut Vec<Descriptor>,
    ) -> DetectionStats {
        let f = self.factor_for(img.width());
        if f == 1 || self.small.capacity_pixels() == 0 {
            self.factor = 1;
            return self.detect_at(img, allowed, keypoints, descriptors);
        }
        let mut small = std::mem::replace(&mut self.small, RgbImage::with_capacity(0));
        if !box_reduce(img, f, &mut small, &mut self.reduce_acc) {
            self.small = small;
            keypoints.clear();
            descriptors.clear();
            return DetectionStats { threshold: self.threshold, ..Default::default() };
        }
        self.factor = f;
        // The centre of reduced pixel i is input position f·i + (f − 1)/2.
        let (k, c) = (f as f32, (f as f32 - 1.0) * 0.5);
        let stats = self.detect_at(&small, |x, y| allowed(k * x + c, k * y + c), keypoints, descriptors);
        for p in keypoints.iter_mut() {
            (p.x, p.y) = (k * p.x + c, k * p.y + c);
        }
        self.small = small;
        stats
    }

    fn detect_at(
        &mut self,
        img: &RgbImage,
        allowed: impl Fn(f32, f32) -> bool,
        keypoints: &mut Vec<Keypoint>,
        descriptors: &mut Vec<Descriptor>,
    ) -> DetectionStats {
        keypoints.clear();
        descriptors.clear();
        let (w, h) = (img.width() as usize, img.height() as usize);
        let mut stats = DetectionStats { threshold: self.threshold, ..Default::default() };
        (self.gray_w, self.gray_h) = (0, 0);
        if w * h > self.gray.len() || (w as i32) < 2 * BORDER + 1 || (h as i32) < 2 * BORDER + 1 {
            return stats;
        }
        (self.gray_w, self.gray_h) = (w as u32, h as u32);
        // The pixel loops, compiled for each instruction set pulp knows and chosen at run time:
        // the binary targets x86-64-v2 and uses AVX2 or AVX-512 where the CPU has them.
        let simd = self.simd;
        simd.dispatch(Corners { det: self, img, w, h });
        stats.corners = self.nms.len();
        self.select(w, h, &allowed);
        stats.allowed = self.kept.len();
        // Adapt to the corners in the allowed region (the anchor), not the whole image.
        self.adapt(stats.allowed);

        if self.pattern_width != w {
            for (offs, pat) in self.pattern_offsets.iter_mut().zip(&self.pattern) {
                for (o, p) in offs.iter_mut().zip(pat) {
                    // (Images are far narrower than 2^31 / 13 pixels.)
                    let at = |dx: i8, dy: i8| i32::from(dy) * w as i32 + i32::from(dx);
                    *o = [at(p[0], p[1]), at(p[2], p[3])];
                }
            }
            self.pattern_width = w;
        }
        let cap = self.params.max_features.min(keypoints.capacity()).min(descriptors.capacity());
        simd.dispatch(Describe { det: self, w, n: self.kept.len().min(cap), keypoints, descriptors });
        // Leave the score map zeroed for the next frame (only candidates hold a score).
        for c in &self.raw {
            self.score[c.y as usize * w + c.x as usize] = 0;
        }
        stats
    }

    /// Luminance, its 5×5 box-smoothed copy (for BRIEF) and the integral image of highlights.
    /// Inlined into the caller's dispatched instruction set.
    #[inline(always)]
    fn prepare(&mut self, img: &RgbImage, w: usize, h: usize) {
        for y in 0..h {
            let row = &img.row(y as u32)[..3 * w];
            let g = &mut self.gray[y * w..(y + 1) * w];
            // Blocks of 16 pixels in u16 lanes (77 r + 150 g + 29 b + 128 < 2^16), then the rest.
            let (blocks, rest) = row.as_chunks::<48>();
            let (g_blocks, g_rest) = g.as_chunks_mut::<16>();
            for (o, px) in g_blocks.iter_mut().zip(blocks) {
                for l in 0..16 {
                    let (r, gr, b) = (u16::from(px[3 * l]), u16::from(px[3 * l + 1]), u16::from(px[3 * l + 2]));
                    o[l] = ((77 * r + 150 * gr + 29 * b + 128) >> 8) as u8;
                }
            }
            for (o, px) in g_rest.iter_mut().zip(rest.chunks_exact(3)) {
                *o = luma(px[0], px[1], px[2]);
            }
        }
        // Horizontal 5-tap box sums (edges clamped): the interior as whole-row additions the
        // compiler vectorises, the two pixels at each end apart. Then vertical sums of five rows.
        for y in 0..h {
            let g = &self.gray[y * w..(y + 1) * w];
            let t = &mut self.tmp[y * w..(y + 1) * w];
            let at = |x: isize| u16::from(g[x.clamp(0, w as isize - 1) as usize]);
            let clamped = |x: isize| (x - 2..=x + 2).map(at).sum::<u16>();
            if w < 5 {
                for (x, tx) in t.iter_mut().enumerate() {
                    *tx = clamped(x as isize);
                }
                continue;
            }
            for x in [0, 1, w - 2, w - 1] {
                t[x] = clamped(x as isize);
            }
            let n = w - 4;
            let (g0, g1, g2, g3, g4) = (&g[..n], &g[1..n + 1], &g[2..n + 2], &g[3..n + 3], &g[4..n + 4]);
            for (k, o) in t[2..n + 2].iter_mut().enumerate() {
                *o = u16::from(g0[k]) + u16::from(g1[k]) + u16::from(g2[k]) + u16::from(g3[k]) + u16::from(g4[k]);
            }
        }
        for y in 0..h {
            let r = |k: isize| (y as isize + k).clamp(0, h as isize - 1) as usize * w;
            let (r0, r1, r2, r3, r4) = (r(-2), r(-1), r(0), r(1), r(2));
            let out = &mut self.smooth[y * w..(y + 1) * w];
            let t = &self.tmp;
            let (t0, t1, t2, t3, t4) = (&t[r0..r0 + w], &t[r1..r1 + w], &t[r2..r2 + w], &t[r3..r3 + w], &t[r4..r4 + w]);
            for (x, o) in out.iter_mut().enumerate() {
                let s = u32::from(t0[x]) + u32::from(t1[x]) + u32::from(t2[x]) + u32::from(t3[x]) + u32::from(t4[x]);
                *o = ((s * 2622) >> 16) as u8; // s / 25
            }
        }
        // The integral image of highlights: each row's running count (serial, one addition a
        // pixel), then the row above added as a whole-row addition.
        let level = self.params.specular_level;
        let iw = w + 1;
        self.specular[..iw].fill(0);
        for y in 0..h {
            let (above, this) = self.specular[y * iw..(y + 2) * iw].split_at_mut(iw);
            let mut run = 0u32;
            this[0] = 0;
            for (o, &g) in this[1..].iter_mut().zip(&self.gray[y * w..(y + 1) * w]) {
                run += u32::from(g >= level);
                *o = run;
            }
            for (o, &a) in this.iter_mut().zip(above.iter()) {
                *o += a;
            }
        }
        if self.params.instruments {
            self.instrument[..iw].fill(0);
            self.decided[..iw].fill(0);
            for y in 0..h {
                let row = img.row(y as u32);
                let (mut run, mut known) = (0u32, 0u32);
                self.instrument[(y + 1) * iw] = 0;
                self.decided[(y + 1) * iw] = 0;
                for (x, px) in row.chunks_exact(3).enumerate().take(w) {
                    let luma = self.gray[y * w + x];
                    run += u32::from(instrument_like(px[0], px[1], px[2], luma, level));
                    known += u32::from(colour_decides(luma, level));
                    self.instrument[(y + 1) * iw + x + 1] = self.instrument[y * iw + x + 1] + run;
                    self.decided[(y + 1) * iw + x + 1] = self.decided[y * iw + x + 1] + known;
                }
            }
        }
    }

    /// FAST-9 with a sum-of-excess score and 3×3 non-maximum suppression into `self.raw`.
    ///
    /// The segment test and the score run on [`LANES`] pixels at a time ([`fast_scores`]); a
    /// row's last block overlaps the one before it rather than running short. Only blocks that
    /// hold a corner are written to the score map, whose other pixels stay zero. Inlined into
    /// the caller's dispatched instruction set.
    #[inline(always)]
    fn fast(&mut self, w: usize, h: usize) {
        let t = self.threshold;
        let offs: [isize; 16] = CIRCLE.map(|(dx, dy)| dy as isize * w as isize + dx as isize);
        let b = BORDER as usize;
        self.raw.clear();
        let gray = &self.gray[..w * h];
        let mut scores = [0u16; LANES];
        let end = w - b;
        for y in b..h - b {
            if end - b < LANES {
                // A row narrower than a block: pixel by pixel.
                for x in b..end {
                    let i = y * w + x;
                    let s = corner_score(gray, i, &offs, t);
                    if s > 0 && self.raw.len() < MAX_CANDIDATES {
                        self.score[i] = s;
                        self.raw.push(Candidate { x: x as u16, y: y as u16, cell: 0, score: s });
                    }
                }
                continue;
            }
            let mut x = b;
            while x < end {
                // The last block ends at the row's end; its lanes before `x` were done already.
                let start = x.min(end - LANES);
                let i = y * w + start;
                if self.raw.len() == MAX_CANDIDATES {
                    break;
                }
                let mut corners = fast_scores(gray, i, &offs, t, &mut scores) & (u32::MAX << (x - start));
                if corners != 0 {
                    self.score[i..i + LANES].copy_from_slice(&scores);
                    while corners != 0 {
                        let l = corners.trailing_zeros() as usize;
                        corners &= corners - 1;
                        if self.raw.len() < MAX_CANDIDATES {
                            let score = scores[l];
                            self.raw.push(Candidate { x: (start + l) as u16, y: y as u16, cell: 0, score });
                        } else {
                            // Not a candidate: its score must not suppress its neighbours.
                            self.score[i + l] = 0;
                        }
                    }
                }
                x = start + LANES;
            }
        }
        // The score map keeps every candidate's score until detect() clears it, for the
        // sub-pixel fit.
        let score = &self.score;
        self.nms.clear();
        for c in &self.raw {
            let i = c.y as usize * w + c.x as usize;
            let s = c.score;
            let above = [i - w - 1, i - w, i - w + 1, i - 1];
            let below = [i + 1, i + w - 1, i + w, i + w + 1];
            if above.iter().all(|&j| score[j] < s) && below.iter().all(|&j| score[j] <= s) {
                self.nms.push(*c);
            }
        }
    }

    /// Filters corners by region, highlights and instruments and keeps the strongest of each
    /// grid cell.
    fn select(&mut self, w: usize, h: usize, allowed: &impl Fn(f32, f32) -> bool) {
        let cell = self.params.grid_cell.max(1) as usize;
        let cols = w.div_ceil(cell);
        let iw = w + 1;
        let boxed = |v: &[u32], x: usize, y: usize, g: usize| {
            let (x0, y0, x1, y1) = (x.saturating_sub(g), y.saturating_sub(g), (x + g + 1).min(w), (y + g + 1).min(h));
            (v[y1 * iw + x1] + v[y0 * iw + x0] - v[y0 * iw + x1] - v[y1 * iw + x0], (x1 - x0) * (y1 - y0))
        };
        self.kept.clear();
        for c in &self.nms {
            let (x, y) = (c.x as usize, c.y as usize);
            let (highlights, _) = boxed(&self.specular, x, y, SPECULAR_GUARD as usize);
            // On an instrument: of the pixels around the corner whose colour decides, half or
            // more are instrument-coloured. A box mostly too dark or too bright to tell keeps its
            // corner only when what can be told is tissue.
            let on_instrument = self.params.instruments && {
                let (n, _) = boxed(&self.instrument, x, y, INSTRUMENT_GUARD as usize);
                let (known, _) = boxed(&self.decided, x, y, INSTRUMENT_GUARD as usize);
                known > 0 && 2 * n >= known
            };
            if highlights == 0 && !on_instrument && allowed(x as f32, y as f32) {
                self.kept.push(Candidate { cell: ((y / cell) * cols + x / cell) as u32, ..*c });
            }
        }
        if self.kept.is_empty() {
            return;
        }
        self.kept.sort_unstable_by(|a, b| a.cell.cmp(&b.cell).then(b.score.cmp(&a.score)));
        let mut occupied = 0usize;
        let mut last = u32::MAX;
        for c in &self.kept {
            if c.cell != last {
                occupied += 1;
                last = c.cell;
            }
        }
        let quota = self.params.max_features.div_ceil(occupied).max(1);
        let mut n = 0usize;
        let (mut last, mut in_cell) = (u32::MAX, 0usize);
        for i in 0..self.kept.len() {
            let c = self.kept[i];
            if c.cell != last {
                last = c.cell;
                in_cell = 0;
            }
            if in_cell < quota {
                self.kept[n] = c;
                n += 1;
            }
            in_cell += 1;
        }
        self.kept.truncate(n);
        self.kept.sort_unstable_by(|a, b| b.score.cmp(&a.score).then(a.y.cmp(&b.y)).then(a.x.cmp(&b.x)));
        self.kept.truncate(self.params.max_features);
    }

    /// Moves the threshold towards 2 to 6 corners per wanted keypoint.
    fn adapt(&mut self, corners: usize) {
        let want = self.params.max_features;
        if corners < 2 * want && self.threshold > MIN_THRESHOLD {
            self.threshold -= 1;
        } else if corners > 6 * want && self.threshold < MAX_THRESHOLD {
            self.threshold += 1;
        }
    }

    /// Parabolic sub-pixel offset of the score peak.
    fn subpixel(&self, x: i32, y: i32, w: usize) -> (f32, f32) {
        let s = |dx: i32, dy: i32| f32::from(self.score[(y + dy) as usize * w + (x + dx) as usize]);
        let c = s(0, 0);
        let fit = |a: f32, b: f32| {
            let d = 2.0 * c - a - b;
            if d > 0.0 { (0.5 * (b - a) / d).clamp(-0.5, 0.5) } else { 0.0 }
        };
        (fit(s(-1, 0), s(1, 0)), fit(s(0, -1), s(0, 1)))
    }

    /// Intensity-centroid orientation over the circular patch. The moments are exact in `i32`
    /// (at most 15 × 255 × 709 in magnitude). Each pair of rows `y ± v` is one 32-pixel block
    /// from column `x − 16`, weighted by [`Moments`] (zero outside the circle), so the loops
    /// are fixed-size arrays the compiler vectorises; inlined into the caller's dispatched
    /// instruction set. The caller keeps [`BORDER`] pixels from the edges, so every block lies
    /// inside the image.
    #[inline(always)]
    fn orientation(&self, x: i32, y: i32, w: usize) -> f32 {
        let (x, y) = (x as usize, y as usize);
        let block = |row: usize| -> [i32; MOMENT_LANES] {
            let start = row * w + x - MOMENT_LANES / 2;
            let mut v = [0i32; MOMENT_LANES];
            for (o, &g) in v.iter_mut().zip(&self.gray[start..start + MOMENT_LANES]) {
                *o = i32::from(g);
            }
            v
        };
        let m = &self.moments;
        let centre = block(y);
        let (mut m10, mut m01) = ([0i32; MOMENT_LANES], [0i32; MOMENT_LANES]);
        for l in 0..MOMENT_LANES {
            m10[l] = m.u[0][l] * centre[l];
        }
        for v in 1..=PATCH_RADIUS as usize {
            let (below, above) = (block(y + v), block(y - v));
            let (u, inside) = (&m.u[v], &m.inside[v]);
            for l in 0..MOMENT_LANES {
                m10[l] += u[l] * (below[l] + above[l]);
                m01[l] += v as i32 * inside[l] * (below[l] - above[l]);
            }
        }
        let (m10, m01) = (m10.iter().sum::<i32>(), m01.iter().sum::<i32>());
        (m01 as f32).atan2(m10 as f32)
    }

    /// Steered BRIEF on the smoothed image.
    fn describe(&self, x: i32, y: i32, angle: f32, w: usize) -> Descriptor {
        let turns = angle.rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU;
        let bin = ((turns * ANGLE_BINS as f32).round() as usize) % ANGLE_BINS;
        let centre = y as isize * w as isize + x as isize;
        let at = |o: i32| self.smooth[(centre + o as isize) as usize];
        // A word of 64 tests at a time, its bits gathered in a register.
        let mut d = [0u64; 4];
        for (word, pairs) in d.iter_mut().zip(self.pattern_offsets[bin].chunks_exact(64)) {
            let mut bits = 0u64;
            for (k, &[a, b]) in pairs.iter().enumerate() {
                bits |= u64::from(at(a) < at(b)) << k;
            }
            *word = bits;
        }
        d
    }
}

/// `img` box-averaged by `f` into `out` (each output pixel the mean of an `f × f` block; the
/// last partial column and row are dropped). False when `out` cannot hold it.
fn box_reduce(img: &RgbImage, f: u32, out: &mut RgbImage, acc: &mut Vec<u32>) -> bool {
    let (w, h) = (img.width() / f, img.height() / f);
    if w == 0 || h == 0 || out.set_size(w, h).is_err() {
        return false;
    }
    let (fu, wu) = (f as usize, w as usize);
    let n = f * f;
    let half = n / 2;
    acc.clear();
    acc.resize(wu * 3, 0);
    let dst = out.as_bytes_mut();
    for y in 0..h as usize {
        acc.fill(0);
        for r in 0..fu {
            let row = img.row((y * fu + r) as u32);
            for (x, a) in acc.chunks_exact_mut(3).enumerate() {
                for px in row[x * fu * 3..(x + 1) * fu * 3].chunks_exact(3) {
                    a[0] += u32::from(px[0]);
                    a[1] += u32::from(px[1]);
                    a[2] += u32::from(px[2]);
                }
            }
        }
        for (o, a) in dst[y * wu * 3..(y + 1) * wu * 3].iter_mut().zip(acc.iter()) {
            *o = ((a + half) / n) as u8;
        }
    }
    true
}

/// The dispatched part of detection before selection: luminance, smoothing, FAST and
/// non-maximum suppression. (A struct rather than a closure: pulp inlines `with_simd` into each
/// instruction set's clone, where a closure's body stays one baseline function.)
struct Corners<'a> {
    det: &'a mut Detector,
    img: &'a RgbImage,
    w: usize,
    h: usize,
}

impl pulp::WithSimd for Corners<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        self.det.prepare(self.img, self.w, self.h);
        self.det.fast(self.w, self.h);
    }
}

/// The dispatched part of detection after selection: sub-pixel position, orientation and
/// descriptor of the first `n` kept corners.
struct Describe<'a> {
    det: &'a Detector,
    w: usize,
    n: usize,
    keypoints: &'a mut Vec<Keypoint>,
    descriptors: &'a mut Vec<Descriptor>,
}

impl pulp::WithSimd for Describe<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let (det, w) = (self.det, self.w);
        for c in &det.kept[..self.n] {
            let (x, y) = (i32::from(c.x), i32::from(c.y));
            let (dx, dy) = det.subpixel(x, y, w);
            let angle = det.orientation(x, y, w);
            let d = det.describe(x, y, angle, w);
            self.keypoints.push(Keypoint { x: x as f32 + dx, y: y as f32 + dy, score: f32::from(c.score), angle });
            self.descriptors.push(d);
        }
    }
}

/// Pixels the vectorised segment test handles at once: one AVX2 register of bytes, two SSE ones.
const LANES: usize = 32;

/// FAST-9 on the [`LANES`] pixels from index `i` of `gray`: `scores[l]` is pixel `i + l`'s
/// [`corner_score`] (0 when it is no corner), and bit `l` of the result is set when it is a
/// corner. A corner has 9 contiguous pixels of its circle all brighter than it by more than `t`,
/// or all darker. Written as whole-array operations on fixed-size arrays so that the compiler
/// vectorises it for the instruction set the caller was dispatched to; the circle of every pixel
/// must lie inside `gray` (the caller keeps [`BORDER`] pixels from the edges).
#[inline(always)]
fn fast_scores(gray: &[u8], i: usize, offs: &[isize; 16], t: u8, scores: &mut [u16; LANES]) -> u32 {
    let lanes = |start: usize| -> [u8; LANES] {
        let mut v = [0u8; LANES];
        v.copy_from_slice(&gray[start..start + LANES]);
        v
    };
    let p = lanes(i);
    // (Loops rather than `array::map`, which is not inlined into the dispatched clone.)
    let (mut hi, mut lo) = ([0u8; LANES], [0u8; LANES]);
    for l in 0..LANES {
        hi[l] = p[l].saturating_add(t);
        lo[l] = p[l].saturating_sub(t);
    }
    // The longest run of circle pixels brighter (darker) than the centre by more than t,
    // walking the circle once and 8 more steps across the wrap, and the summed excess over the
    // threshold of the brighter (darker) ones. A threshold saturated at 255 (0) is one no pixel
    // passes, as in `corner_score`.
    let (mut run_b, mut run_d) = ([0u8; LANES], [0u8; LANES]);
    let (mut best_b, mut best_d) = ([0u8; LANES], [0u8; LANES]);
    let (mut sum_b, mut sum_d) = ([0u16; LANES], [0u16; LANES]);
    for &o in offs {
        let c = lanes((i as isize + o) as usize);
        for l in 0..LANES {
            let (eb, ed) = (c[l].saturating_sub(hi[l]), lo[l].saturating_sub(c[l]));
            run_b[l] = (run_b[l] + 1) & if eb > 0 { 0xff } else { 0 };
            run_d[l] = (run_d[l] + 1) & if ed > 0 { 0xff } else { 0 };
            best_b[l] = best_b[l].max(run_b[l]);
            best_d[l] = best_d[l].max(run_d[l]);
            sum_b[l] += u16::from(eb);
            sum_d[l] += u16::from(ed);
        }
    }
    for &o in &offs[..8] {
        let c = lanes((i as isize + o) as usize);
        for l in 0..LANES {
            run_b[l] = (run_b[l] + 1) & if c[l] > hi[l] { 0xff } else { 0 };
            run_d[l] = (run_d[l] + 1) & if c[l] < lo[l] { 0xff } else { 0 };
            best_b[l] = best_b[l].max(run_b[l]);
            best_d[l] = best_d[l].max(run_d[l]);
        }
    }
    for l in 0..LANES {
        let b = if best_b[l] >= 9 { sum_b[l] } else { 0 };
        let d = if best_d[l] >= 9 { sum_d[l] } else { 0 };
        scores[l] = b.max(d);
    }
    let mut corners = 0u32;
    for (l, &s) in scores.iter().enumerate() {
        corners |= u32::from(s != 0) << l;
    }
    corners
}

/// FAST-9 score of pixel `i`: the summed excess over the threshold of the brighter (or darker)
/// circle pixels when they hold a 9-pixel arc, the larger of the two; 0 when it is no corner.
#[inline(always)]
fn corner_score(gray: &[u8], i: usize, offs: &[isize; 16], t: u8) -> u16 {
    let p = i16::from(gray[i]);
    let (hi, lo) = (p + i16::from(t), p - i16::from(t));
    let (mut bright, mut dark) = (0u16, 0u16);
    let (mut sb, mut sd) = (0u16, 0u16);
    for (k, &o) in offs.iter().enumerate() {
        let v = i16::from(gray[(i as isize + o) as usize]);
        if v > hi {
            bright |= 1 << k;
            sb += (v - hi) as u16;
        } else if v < lo {
            dark |= 1 << k;
            sd += (lo - v) as u16;
        }
    }
    if has_arc9(bright) { sb } else { 0 }.max(if has_arc9(dark) { sd } else { 0 })
}

/// 256 test pairs inside a radius-13 disc, Gaussian-distributed around the centre (σ = 31/5,
/// as in BRIEF), from a fixed-seed generator so every build and run uses the same pattern.
fn brief_pattern() -> Vec<[i8; 4]> {
    let mut state = 0x2f6b_1d3a_77c9_0e15u64;
    let mut uniform = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut gauss = move || {
        let (u, v) = (uniform(), uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos() * 31.0 / 5.0
    };
    let mut point = move || loop {
        let (x, y) = (gauss().round(), gauss().round());
        if x * x + y * y <= 13.0 * 13.0 {
            return (x as i8, y as i8);
        }
    };
    let mut out = Vec::with_capacity(256);
    while out.len() < 256 {
        let (a, b) = (point(), point());
        if a != b {
            out.push([a.0, a.1, b.0, b.1]);
        }
    }
    out
}

/// Hamming distance of two descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones() + (a[2] ^ b[2]).count_ones() + (a[3] ^ b[3]).count_ones()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> DetectorParams {
        DetectorParams {
            max_features: 300,
            fast_threshold: 12,
            grid_cell: 32,
            specular_level: 235,
            instruments: false,
            max_width: 0,
        }
    }

    /// A textured test image: a smooth random field of blobs.
    fn texture(w: u32, h: u32, shift: (i32, i32)) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        let b = img.as_bytes_mut();
        for y in 0..h as i32 {
            for x in 0..w as i32 {
                let (u, v) = ((x - shift.0) as f64, (y - shift.1) as f64);
                let f = (u * 0.21).sin() * (v * 0.17).cos()
                    + (u * 0.05 + v * 0.11).sin() * 0.7
                    + ((u * 0.37).cos() * (v * 0.29).sin()) * 0.5;
                let g = (110.0 + 60.0 * f).clamp(0.0, 255.0) as u8;
                let i = (y as usize * w as usize + x as usize) * 3;
                b[i..i + 3].copy_from_slice(&[g, g, g]);
            }
        }
        img
    }

    /// A noisy textured image: the blob field plus pseudo-random noise of `amp` levels, so that
    /// every threshold finds corners of both polarities, arcs across the wrap and runs of 8.
    fn noisy(w: u32, h: u32, seed: u64, amp: u32) -> RgbImage {
        let mut img = texture(w, h, ((seed % 13) as i32, (seed % 7) as i32));
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        for px in img.as_bytes_mut().chunks_exact_mut(3) {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let v = (u32::from(px[0]) + (state % (2 * u64::from(amp) + 1)) as u32).saturating_sub(amp).min(255);
            px.fill(v as u8);
        }
        img
    }

    #[test]
    fn the_vectorised_segment_test_scores_exactly_the_corners_of_the_pixel_by_pixel_one() {
        let (w, h) = (181usize, 97usize); // rows that end in a partial block of lanes
        let offs: [isize; 16] = CIRCLE.map(|(dx, dy)| dy as isize * w as isize + dx as isize);
        let b = BORDER as usize;
        let mut scores = [0u16; LANES];
        let mut corners = 0;
        // Amplitude 255 saturates pixels at 0 and 255, where the thresholds saturate too.
        for (seed, amp) in [(1u64, 0u32), (2, 20), (3, 60), (4, 120), (5, 255)] {
            let img = noisy(w as u32, h as u32, seed, amp);
            let gray: Vec<u8> = img.as_bytes().chunks_exact(3).map(|p| p[0]).collect();
            for t in [MIN_THRESHOLD, 9, 20, 45, MAX_THRESHOLD] {
                for y in b..h - b {
                    let mut x = b;
                    while x + LANES <= w - b {
                        let i = y * w + x;
                        let mask = fast_scores(&gray, i, &offs, t, &mut scores);
                        for (l, &got) in scores.iter().enumerate() {
                            let s = corner_score(&gray, i + l, &offs, t);
                            assert_eq!(got, s, "pixel ({}, {y}) at threshold {t}, seed {seed}", x + l);
                            assert_eq!(mask >> l & 1 == 1, s > 0, "pixel ({}, {y})", x + l);
                            corners += usize::from(s > 0);
                        }
                        x += LANES;
                    }
                }
            }
        }
        assert!(corners > 1000, "the images should hold corners to compare: {corners}");
    }

    #[test]
    fn the_detector_finds_the_corners_orientations_and_descriptors_of_a_pixel_by_pixel_scan() {
        // 181 wide: rows end in a block overlapping the one before; 60 wide: rows narrower than
        // a block, done pixel by pixel.
        for (w, h) in [(181usize, 97usize), (60, 50)] {
            let mut det = Detector::new(params(), w as u32, h as u32);
            let (mut kp, mut ds) = (Vec::with_capacity(300), Vec::with_capacity(300));
            for seed in 0..4u64 {
                let img = noisy(w as u32, h as u32, seed, 40 + 30 * seed as u32);
                let t = det.threshold();
                det.detect(&img, |_, _| true, &mut kp, &mut ds);
                let gray = det.gray().to_vec();
                let offs: [isize; 16] = CIRCLE.map(|(dx, dy)| dy as isize * w as isize + dx as isize);
                let b = BORDER as usize;
                let mut want = Vec::new();
                for y in b..h - b {
                    for x in b..w - b {
                        let s = corner_score(&gray, y * w + x, &offs, t);
                        if s > 0 {
                            want.push((x as u16, y as u16, s));
                        }
                    }
                }
                let got: Vec<_> = det.raw.iter().map(|c| (c.x, c.y, c.score)).collect();
                assert!(!want.is_empty(), "{w}x{h} seed {seed}");
                assert_eq!(got, want, "{w}x{h} seed {seed}");
                assert!(det.score.iter().all(|&s| s == 0), "the score map is left zeroed");
                assert!(!kp.is_empty(), "{w}x{h} seed {seed}");
                assert_eq!(kp.len(), det.kept.len().min(300));
                for ((k, d), c) in kp.iter().zip(&ds).zip(&det.kept) {
                    let (x, y) = (i32::from(c.x), i32::from(c.y));
                    // The moments over the circular patch, pixel by pixel.
                    let (mut m10, mut m01) = (0i32, 0i32);
                    for v in -PATCH_RADIUS..=PATCH_RADIUS {
                        for u in -PATCH_RADIUS..=PATCH_RADIUS {
                            if u * u + v * v <= PATCH_RADIUS * PATCH_RADIUS {
                                let g = i32::from(gray[(y + v) as usize * w + (x + u) as usize]);
                                (m10, m01) = (m10 + u * g, m01 + v * g);
                            }
                        }
                    }
                    assert_eq!(k.angle, (m01 as f32).atan2(m10 as f32), "orientation at ({x}, {y})");
                    let turns = k.angle.rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU;
                    let bin = ((turns * ANGLE_BINS as f32).round() as usize) % ANGLE_BINS;
                    let at =
                        |dx: i8, dy: i8| det.smooth[(y + i32::from(dy)) as usize * w + (x + i32::from(dx)) as usize];
                    for (bit, p) in det.pattern[bin].iter().enumerate() {
                        let set = d[bit / 64] >> (bit % 64) & 1 == 1;
                        assert_eq!(set, at(p[0], p[1]) < at(p[2], p[3]), "bit {bit} at ({x}, {y})");
                    }
                }
            }
        }
    }

    #[test]
    fn every_instruction_set_gives_the_same_keypoints_and_descriptors() {
        let mut best = Detector::new(params(), 320, 240);
        let mut base = Detector::new(params(), 320, 240).baseline();
        assert_eq!(base.instruction_set(), InstructionSet::Baseline);
        let (mut ka, mut da) = (Vec::with_capacity(300), Vec::with_capacity(300));
        let (mut kb, mut db) = (Vec::with_capacity(300), Vec::with_capacity(300));
        for seed in 0..12u64 {
            let img = noisy(320, 240, seed, (seed * 9 % 70) as u32);
            let sa = best.detect(&img, |x, _| x > 20.0, &mut ka, &mut da);
            let sb = base.detect(&img, |x, _| x > 20.0, &mut kb, &mut db);
            assert_eq!(sa, sb, "seed {seed}");
            assert!(!ka.is_empty(), "seed {seed}");
            assert_eq!((&ka, &da), (&kb, &db), "seed {seed} on {:?}", best.instruction_set());
        }
    }

    #[test]
    fn arc_test_needs_nine_contiguous_pixels_across_the_wrap() {
        assert!(has_arc9(0b0000_0001_1111_1111));
        assert!(has_arc9(0b1111_1000_0000_1111)); // 5 + 4 across the wrap
        assert!(!has_arc9(0b0000_0000_1111_1111));
        assert!(!has_arc9(0b1010_1010_1010_1010));
    }

    #[test]
    fn textured_images_give_spread_keypoints_and_flat_ones_none() {
        let mut det = Detector::new(params(), 320, 240);
        let (mut kp, mut ds) = (Vec::with_capacity(300), Vec::with_capacity(300));
        det.detect(&texture(320, 240, (0, 0)), |_, _| true, &mut kp, &mut ds);
        assert!(kp.len() > 100, "only {} keypoints", kp.len());
        assert_eq!(kp.len(), ds.len());
        let left = kp.iter().filter(|k| k.x < 160.0).count();
        assert!(
            left > kp.len() / 4 && left < kp.len() * 3 / 4,
            "the grid should spread keypoints: {left}/{}",
            kp.len()
        );
        let mut flat = RgbImage::new(320, 240);
        flat.as_bytes_mut().fill(90);
        for _ in 0..100 {
            det.detect(&flat, |_, _| true, &mut kp, &mut ds);
            assert!(kp.is_empty());
        }
        assert_eq!(det.threshold(), MIN_THRESHOLD, "no corners should lower the threshold to its floor");
    }

    #[test]
    fn the_region_and_highlights_exclude_keypoints() {
        let mut det = Detector::new(params(), 320, 240);
        let (mut kp, mut ds) = (Vec::with_capacity(300), Vec::with_capacity(300));
        det.detect(&texture(320, 240, (0, 0)), |x, _| x > 200.0, &mut kp, &mut ds);
        assert!(!kp.is_empty() && kp.iter().all(|k| k.x > 199.0));
        let mut img = texture(320, 240, (0, 0));
        for y in 100..140u32 {
            for x in 100..140u32 {
                let i = (y as usize * 320 + x as usize) * 3;
                img.as_bytes_mut()[i..i + 3].fill(255);
            }
        }
        det.detect(&img, |_, _| true, &mut kp, &mut ds);
        // The square covers 100..140; the guard is 6 px, sub-pixel offsets up to 0.5 px.
        let near = kp.iter().filter(|k| k.x > 94.5 && k.x < 145.5 && k.y > 94.5 && k.y < 145.5).count();
        assert_eq!(near, 0, "no keypoint next to the highlight");
    }

    #[test]
    fn instrument_coloured_surroundings_exclude_keypoints_when_asked() {
        // The same texture, tinted as tissue (pink) on the left, as steel (grey) in the middle
        // and as a cartridge (teal) on the right.
        let mut img = texture(330, 240, (0, 0));
        for (i, px) in img.as_bytes_mut().chunks_exact_mut(3).enumerate() {
            let (x, g) = (i % 330, f32::from(px[0]));
            let tint = match x {
                0..110 => [1.0, 0.62, 0.55],
                110..220 => [0.96, 0.97, 1.0],
                _ => [0.35, 0.95, 0.85],
            };
            for c in 0..3 {
                px[c] = (g * tint[c]).min(255.0) as u8;
            }
        }
        let (mut kp, mut ds) = (Vec::with_capacity(300), Vec::with_capacity(300));
        let mut keep = Detector::new(params(), 330, 240);
        keep.detect(&img, |_, _| true, &mut kp, &mut ds);
        let thirds =
            |kp: &[Keypoint]| [0.0, 110.0, 220.0].map(|x0| kp.iter().filter(|k| k.x >= x0 && k.x < x0 + 110.0).count());
        let all = thirds(&kp);
        assert!(all.iter().all(|&n| n > 20), "keypoints everywhere without the test: {all:?}");
        let mut drop = Detector::new(DetectorParams { instruments: true, ..params() }, 330, 240);
        drop.detect(&img, |_, _| true, &mut kp, &mut ds);
        let some = thirds(&kp);
        assert!(some[0] > 20, "the tissue keeps its keypoints: {some:?}");
        // Within the guard of the tissue's edge a corner's box is mostly tissue; beyond, none.
        let deep = kp.iter().filter(|k| k.x > 110.0 + INSTRUMENT_GUARD as f32 + 1.0).count();
        let where_: Vec<_> = kp.iter().filter(|k| k.x > 116.0).map(|k| (k.x as i32, k.y as i32)).collect();
        assert_eq!(deep, 0, "no keypoint on the instruments: {some:?} {where_:?}");
        assert!(instrument_like(40, 42, 45, 41, 235) && instrument_like(60, 200, 170, 150, 235));
        assert!(!instrument_like(200, 110, 100, 135, 235) && !instrument_like(150, 140, 60, 135, 235));
        assert!(!instrument_like(10, 10, 10, 10, 235) && !instrument_like(250, 250, 250, 250, 235), "dark and glare");
    }

    #[test]
    fn a_shifted_image_gives_the_same_descriptors_at_shifted_places() {
        let mut det = Detector::new(params(), 320, 240);
        let (mut ka, mut da) = (Vec::with_capacity(300), Vec::with_capacity(300));
        let (mut kb, mut db) = (Vec::with_capacity(300), Vec::with_capacity(300));
        det.detect(&texture(320, 240, (0, 0)), |_, _| true, &mut ka, &mut da);
        det.detect(&texture(320, 240, (7, -4)), |_, _| true, &mut kb, &mut db);
        let (mut same, mut close) = (0, 0);
        for (k, d) in ka.iter().zip(&da) {
            let twin = kb.iter().zip(&db).find(|(q, _)| (q.x - k.x - 7.0).abs() < 0.6 && (q.y - k.y + 4.0).abs() < 0.6);
            if let Some((_, e)) = twin {
                same += 1;
                close += usize::from(hamming(d, e) < 40);
            }
        }
        assert!(same > 50, "only {same} corners found again after a shift");
        assert!(close * 10 >= same * 9, "only {close} of {same} shifted corners kept their descriptor");
    }

    /// `img` enlarged `f` times, each pixel repeated `f × f` times.
    fn enlarged(img: &RgbImage, f: u32) -> RgbImage {
        let mut big = RgbImage::new(img.width() * f, img.height() * f);
        let w = big.width();
        let b = big.as_bytes_mut();
        for y in 0..img.height() * f {
            for x in 0..w {
                let i = (y * w + x) as usize * 3;
                b[i..i + 3].copy_from_slice(&img.pixel(x / f, y / f));
            }
        }
        big
    }

    #[test]
    fn a_wide_image_is_detected_reduced_and_answered_in_its_own_coordinates() {
        let small = noisy(320, 240, 5, 10);
        let big = enlarged(&small, 2);
        let mut plain = Detector::new(params(), 320, 240);
        let mut reducing = Detector::new(DetectorParams { max_width: 320, ..params() }, 640, 480);
        assert_eq!((reducing.factor_for(320), reducing.factor_for(321), reducing.factor_for(640)), (1, 2, 2));
        assert_eq!((reducing.factor_for(641), plain.factor_for(4000)), (3, 1));
        let (mut ka, mut da) = (Vec::with_capacity(300), Vec::with_capacity(300));
        let (mut kb, mut db) = (Vec::with_capacity(300), Vec::with_capacity(300));
        // `allowed` is asked in each image's own coordinates: the same half of the view.
        let sa = plain.detect(&small, |x, _| x > 100.0, &mut ka, &mut da);
        let sb = reducing.detect(&big, |x, _| x > 200.5, &mut kb, &mut db);
        assert_eq!(reducing.gray_size(), (320, 240, 2));
        assert_eq!(plain.gray_size(), (320, 240, 1));
        assert!(reducing.gray() == plain.gray(), "box-averaging a 2× enlargement gives the image back");
        assert_eq!(sa, sb);
        assert!(ka.len() > 50, "only {} keypoints", ka.len());
        assert_eq!(da, db, "the same corners and descriptors");
        for (a, b) in ka.iter().zip(&kb) {
            assert_eq!((b.x, b.y, b.angle), (2.0 * a.x + 0.5, 2.0 * a.y + 0.5, a.angle), "{a:?} at double scale");
        }
        assert!(kb.iter().all(|k| k.x > 200.0));
        // Without a reduction the enlarged image's corners are its own.
        let mut full = Detector::new(params(), 640, 480);
        full.detect(&big, |_, _| true, &mut kb, &mut db);
        assert_eq!(full.gray_size(), (640, 480, 1));
    }

    /// The blob field `s` times larger, moved by `shift` pixels, with `amp` levels of pixel noise
    /// of its own (`seed`): a soft high-resolution endoscope frame.
    fn soft(w: u32, h: u32, s: f64, shift: (f64, f64), seed: u64, amp: u32) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        for (i, px) in img.as_bytes_mut().chunks_exact_mut(3).enumerate() {
            let (x, y) = ((i % w as usize) as f64, (i / w as usize) as f64);
            let (u, v) = ((x - shift.0) / s, (y - shift.1) / s);
            let f = (u * 0.21).sin() * (v * 0.17).cos()
                + (u * 0.05 + v * 0.11).sin() * 0.7
                + ((u * 0.37).cos() * (v * 0.29).sin()) * 0.5;
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let n = (state % (2 * u64::from(amp) + 1)) as f64 - f64::from(amp);
            px.fill((110.0 + 60.0 * f + n).round().clamp(0.0, 255.0) as u8);
        }
        img
    }

    /// Keypoints of `a` found again in `b` where `shift` moves them (within 1.5 pixels) with
    /// a descriptor that still matches (Hamming distance below 64).
    fn found_again(det: &mut Detector, a: &RgbImage, b: &RgbImage, shift: (f32, f32)) -> usize {
        let (mut ka, mut da) = (Vec::with_capacity(300), Vec::with_capacity(300));
        let (mut kb, mut db) = (Vec::with_capacity(300), Vec::with_capacity(300));
        det.detect(a, |_, _| true, &mut ka, &mut da);
        det.detect(b, |_, _| true, &mut kb, &mut db);
        ka.iter()
            .zip(&da)
            .filter(|(k, d)| {
                kb.iter()
                    .zip(&db)
                    .any(|(q, e)| (q.x - k.x - shift.0).hypot(q.y - k.y - shift.1) < 1.5 && hamming(d, e) < 64)
            })
            .count()
    }

    #[test]
    fn on_a_soft_noisy_wide_frame_the_reduced_copy_keeps_more_keypoints_that_match() {
        // Texture three times coarser than the test texture, noise of its own in each frame: at
        // full resolution most corners are the noise's.
        let (w, h) = (960, 720);
        let a = soft(w, h, 3.0, (0.0, 0.0), 1, 12);
        let b = soft(w, h, 3.0, (6.0, -4.0), 2, 12);
        let mut full = Detector::new(params(), w, h);
        let mut reduced = Detector::new(DetectorParams { max_width: 320, ..params() }, w, h);
        let nf = found_again(&mut full, &a, &b, (6.0, -4.0));
        let nr = found_again(&mut reduced, &a, &b, (6.0, -4.0));
        assert!(nr >= 15 && nr >= 3 * nf, "found again: {nr} reduced against {nf} at full resolution");
    }
}
