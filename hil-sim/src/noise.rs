//! Seeded hash, value noise (2D with derivatives, 3D) and the per-pixel sensor noise generator.

/// `x.floor()` as an integer, inlined (the baseline x86-64 target has no rounding instruction,
/// so `f32::floor` is a library call).
#[inline(always)]
pub fn floor_i(x: f32) -> i32 {
    let i = x as i32;
    i - i32::from(x < i as f32)
}

/// A 32-bit integer hash (a variant of the lowbias32 finaliser).
#[inline]
pub fn hash(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x21f0_aaad);
    x ^= x >> 15;
    x = x.wrapping_mul(0x735a_2d97);
    x ^= x >> 15;
    x
}

/// One hash per lattice point: coordinates mixed by large odd multipliers, then finalised.
#[inline]
fn corner(seed: u32, x: i32, y: i32) -> u32 {
    hash(seed ^ (x as u32).wrapping_mul(0x9e37_79b1) ^ (y as u32).wrapping_mul(0x85eb_ca77))
}

#[inline]
fn lattice2(seed: u32, x: i32, y: i32) -> f32 {
    let h = corner(seed, x, y);
    (h >> 8) as f32 * (2.0 / 16_777_216.0) - 1.0
}

#[inline]
fn lattice3(seed: u32, x: i32, y: i32, z: i32) -> f32 {
    let h = hash(seed ^ hash((x as u32).wrapping_mul(0x9e37_79b1) ^ hash((y as u32) ^ hash(z as u32))));
    (h >> 8) as f32 * (2.0 / 16_777_216.0) - 1.0
}

/// 2D value noise in [-1, 1] with its partial derivatives `(n, dn/dx, dn/dy)`.
#[inline]
pub fn value2(seed: u32, x: f32, y: f32) -> (f32, f32, f32) {
    let (xi, yi) = (floor_i(x), floor_i(y));
    let (xf, yf) = (xi as f32, yi as f32);
    let (tx, ty) = (x - xf, y - yf);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (dsx, dsy) = (6.0 * tx * (1.0 - tx), 6.0 * ty * (1.0 - ty));
    let a = lattice2(seed, xi, yi);
    let b = lattice2(seed, xi + 1, yi);
    let c = lattice2(seed, xi, yi + 1);
    let d = lattice2(seed, xi + 1, yi + 1);
    let k = a - b - c + d;
    let n = a + (b - a) * sx + (c - a) * sy + k * sx * sy;
    let dx = ((b - a) + k * sy) * dsx;
    let dy = ((c - a) + k * sx) * dsy;
    (n, dx, dy)
}

/// Sixteen unit gradient directions, offset from the axes so contours do not line up with them.
const GRADS: [(f32, f32); 16] = {
    let mut g = [(0.0f32, 0.0f32); 16];
    // cos/sin of (k * 22.5 + 7) degrees, precomputed.
    let c = [
        0.992_546, 0.829_038, 0.515_038, 0.121_869, -0.275_637, -0.629_320, -0.882_948, -0.997_564, -0.992_546,
        -0.829_038, -0.515_038, -0.121_869, 0.275_637, 0.629_320, 0.882_948, 0.997_564,
    ];
    let s = [
        0.121_869, 0.559_193, 0.857_167, 0.992_546, 0.961_262, 0.777_146, 0.469_472, 0.069_756, -0.121_869, -0.559_193,
        -0.857_167, -0.992_546, -0.961_262, -0.777_146, -0.469_472, -0.069_756,
    ];
    let mut k = 0;
    while k < 16 {
        g[k] = (c[k], s[k]);
        k += 1;
    }
    g
};

#[inline]
fn grad2(seed: u32, x: i32, y: i32) -> (f32, f32) {
    GRADS[(corner(seed, x, y) >> 28) as usize]
}

/// [`perlin2`] repeating every `period` lattice cells in x and y (for seamless tiles).
pub fn perlin2_periodic(seed: u32, x: f32, y: f32, period: i32) -> (f32, f32, f32) {
    perlin2_with(x, y, |xi, yi| grad2(seed, xi.rem_euclid(period), yi.rem_euclid(period)))
}

/// 2D gradient (Perlin) noise, about [-1, 1], with its partial derivatives `(n, dn/dx, dn/dy)`.
/// Its contours meander without the grid bias of value noise.
#[inline]
pub fn perlin2(seed: u32, x: f32, y: f32) -> (f32, f32, f32) {
    perlin2_with(x, y, |xi, yi| grad2(seed, xi, yi))
}

#[inline]
fn perlin2_with(x: f32, y: f32, grad: impl Fn(i32, i32) -> (f32, f32)) -> (f32, f32, f32) {
    let (xi, yi) = (floor_i(x), floor_i(y));
    let (xf, yf) = (xi as f32, yi as f32);
    let (fx, fy) = (x - xf, y - yf);
    let fade = |t: f32| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let dfade = |t: f32| 30.0 * t * t * (t - 1.0) * (t - 1.0);
    let (u, v, du, dv) = (fade(fx), fade(fy), dfade(fx), dfade(fy));
    let ga = grad(xi, yi);
    let gb = grad(xi + 1, yi);
    let gc = grad(xi, yi + 1);
    let gd = grad(xi + 1, yi + 1);
    let va = ga.0 * fx + ga.1 * fy;
    let vb = gb.0 * (fx - 1.0) + gb.1 * fy;
    let vc = gc.0 * fx + gc.1 * (fy - 1.0);
    let vd = gd.0 * (fx - 1.0) + gd.1 * (fy - 1.0);
    let k = va - vb - vc + vd;
    let n = va + u * (vb - va) + v * (vc - va) + u * v * k;
    let dx =
        ga.0 + u * (gb.0 - ga.0) + v * (gc.0 - ga.0) + u * v * (ga.0 - gb.0 - gc.0 + gd.0) + du * (vb - va + v * k);
    let dy =
        ga.1 + u * (gb.1 - ga.1) + v * (gc.1 - ga.1) + u * v * (ga.1 - gb.1 - gc.1 + gd.1) + dv * (vc - va + u * k);
    const S: f32 = 1.4;
    (n * S, dx * S, dy * S)
}

/// 3D value noise in [-1, 1].
pub fn value3(seed: u32, x: f32, y: f32, z: f32) -> f32 {
    let (xf, yf, zf) = (x.floor(), y.floor(), z.floor());
    let (xi, yi, zi) = (xf as i32, yf as i32, zf as i32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy, sz) = (s(x - xf), s(y - yf), s(z - zf));
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let plane = |z: i32| {
        let a = lerp(lattice3(seed, xi, yi, z), lattice3(seed, xi + 1, yi, z), sx);
        let b = lerp(lattice3(seed, xi, yi + 1, z), lattice3(seed, xi + 1, yi + 1, z), sx);
        lerp(a, b, sy)
    };
    lerp(plane(zi), plane(zi + 1), sz)
}

/// Fractal sum of 3D value noise: `octaves` octaves from `freq`, each at twice the frequency and
/// `gain` times the amplitude of the one before; roughly in [-1, 1].
pub fn fbm3(seed: u32, p: [f32; 3], freq: f32, octaves: u32, gain: f32) -> f32 {
    let (mut sum, mut amp, mut f, mut norm) = (0.0, 1.0, freq, 0.0);
    for o in 0..octaves {
        sum += amp * value3(seed.wrapping_add(o * 7919), p[0] * f, p[1] * f, p[2] * f);
        norm += amp;
        amp *= gain;
        f *= 2.0;
    }
    sum / norm
}

/// Four streams of a small, fast generator (xorshift32) in SIMD lanes, for the sensor noise
/// along an image row.
#[derive(Debug, Clone, Copy)]
pub struct RowRng4(wide::u32x4);

impl RowRng4 {
    /// Four streams for `key`; the same key gives the same streams.
    pub fn new(key: u32) -> Self {
        Self(wide::u32x4::new([0u32, 1, 2, 3].map(|l| hash(key ^ hash(l)) | 1)))
    }

    /// Zero-mean, unit-variance noise with a triangular distribution (two 16-bit uniforms
    /// from one draw, summed and rescaled), one value per lane: close enough to Gaussian for
    /// sensor noise.
    #[inline]
    pub fn noise4(&mut self) -> wide::f32x4 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        self.0 = x;
        // Under 2^17: exact as i32 and as f32.
        let sum = ((x & wide::u32x4::splat(0xffff)) + (x >> 16u32)).to_array().map(|v| v as i32);
        let sum = wide::f32x4::from_i32x4(wide::i32x4::new(sum));
        (sum * wide::f32x4::splat(1.0 / 65_536.0) - wide::f32x4::ONE) * wide::f32x4::splat(2.449_489_7)
    }
}

/// `atan2(y, x)` to better than 1e-4 rad, several times faster than the libm call.
#[inline]
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    if ax == 0.0 && ay == 0.0 {
        return 0.0;
    }
    let (mn, mx) = if ax < ay { (ax, ay) } else { (ay, ax) };
    let a = mn / mx;
    let s = a * a;
    // Minimax polynomial for atan on [0, 1].
    let mut r = ((((-0.004_054_058 * s + 0.021_867_76) * s - 0.055_909_887) * s + 0.096_488_25) * s - 0.139_085_34) * s;
    r = ((r + 0.199_465_36) * s - 0.333_298_6) * s * a + a;
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 { -r } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atan2_is_accurate() {
        let mut worst = 0f32;
        for i in 0..2000 {
            let a = (i as f32 - 1000.0) * 0.00314;
            let (y, x) = (a.sin() * 3.0, a.cos() * 3.0);
            worst = worst.max((fast_atan2(y, x) - y.atan2(x)).abs());
        }
        assert!(worst < 1e-4, "{worst}");
    }

    /// Checks a noise's analytic derivatives against central differences; returns the largest
    /// magnitude of the noise seen.
    fn check_derivatives(f: impl Fn(f32, f32) -> (f32, f32, f32), tol: f32) -> f32 {
        let e = 1e-3;
        let mut peak = 0f32;
        for i in 0..50 {
            let (x, y) = (i as f32 * 0.37 + 0.1, i as f32 * 0.21 - 3.3);
            let (n, dx, dy) = f(x, y);
            peak = peak.max(n.abs());
            let fx = (f(x + e, y).0 - f(x - e, y).0) / (2.0 * e);
            let fy = (f(x, y + e).0 - f(x, y - e).0) / (2.0 * e);
            assert!((dx - fx).abs() < tol && (dy - fy).abs() < tol, "{dx} {fx} {dy} {fy}");
        }
        peak
    }

    #[test]
    fn noise_derivatives_match_finite_differences() {
        check_derivatives(|x, y| value2(3, x, y), 1e-2);
        let peak = check_derivatives(|x, y| perlin2(9, x, y), 2e-2);
        assert!(peak <= 1.05, "{peak}");
        check_derivatives(|x, y| perlin2_periodic(9, x, y, 10), 2e-2);
        // The periodic variant repeats.
        let (a, b) = (perlin2_periodic(9, 1.3, 2.7, 10), perlin2_periodic(9, 11.3, 12.7, 10));
        assert!((a.0 - b.0).abs() < 1e-4 && (a.1 - b.1).abs() < 1e-3, "{a:?} {b:?}");
    }

    #[test]
    fn row_noise_has_zero_mean_and_unit_variance() {
        let n = 100_000u32;
        let (mut s, mut s2) = (0f64, 0f64);
        let mut rng = RowRng4::new(42);
        for _ in 0..n {
            let g = f64::from(rng.noise4().to_array()[1]);
            s += g;
            s2 += g * g;
        }
        let mean = s / f64::from(n);
        let var = s2 / f64::from(n) - mean * mean;
        assert!(mean.abs() < 0.02 && (var - 1.0).abs() < 0.03, "{mean} {var}");
    }
}
