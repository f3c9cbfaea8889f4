//! Image quality as the super-resolution literature measures it: on the Y channel (BT.601, in
//! [16, 235]) of 8-bit RGB images, with a border of `scale` pixels cropped.

/// BT.601 luma in [16, 235] of every pixel, f64.
fn luma(rgb: &[u8]) -> Vec<f64> {
    rgb.chunks_exact(3)
        .map(|p| 16.0 + (65.481 * f64::from(p[0]) + 128.553 * f64::from(p[1]) + 24.966 * f64::from(p[2])) / 255.0)
        .collect()
}

fn crop(y: &[f64], w: usize, h: usize, b: usize) -> (Vec<f64>, usize, usize) {
    let (cw, ch) = (w.saturating_sub(2 * b), h.saturating_sub(2 * b));
    let mut out = Vec::with_capacity(cw * ch);
    for row in b..b + ch {
        out.extend_from_slice(&y[row * w + b..row * w + b + cw]);
    }
    (out, cw, ch)
}

/// PSNR of the Y channel, `border` pixels cropped.
pub fn psnr_y(a: &[u8], b: &[u8], w: usize, h: usize, border: usize) -> f64 {
    let (ya, _, _) = crop(&luma(a), w, h, border);
    let (yb, _, _) = crop(&luma(b), w, h, border);
    let mse = ya.iter().zip(&yb).map(|(x, y)| (x - y) * (x - y)).sum::<f64>() / ya.len().max(1) as f64;
    10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
}

/// SSIM of the Y channel (Gaussian window, sigma 1.5, 11 × 11; K1 0.01, K2 0.03), `border`
/// pixels cropped.
pub fn ssim_y(a: &[u8], b: &[u8], w: usize, h: usize, border: usize) -> f64 {
    let (x, cw, ch) = crop(&luma(a), w, h, border);
    let (y, _, _) = crop(&luma(b), w, h, border);
    let (map, ow, oh) = ssim_map(&x, &y, cw, ch);
    if ow * oh == 0 {
        return 1.0;
    }
    map.iter().sum::<f64>() / (ow * oh) as f64
}

/// The SSIM of every 11 × 11 window of two luma images `w × h` wide: `(w − 10) × (h − 10)`
/// values, the window at `(c, r)` centred on pixel `(c + 5, r + 5)`.
fn ssim_map(x: &[f64], y: &[f64], w: usize, h: usize) -> (Vec<f64>, usize, usize) {
    let g: Vec<f64> = (-5..=5).map(|i: i32| (-f64::from(i * i) / (2.0 * 1.5 * 1.5)).exp()).collect();
    let gs: f64 = g.iter().sum();
    let g: Vec<f64> = g.iter().map(|v| v / gs).collect();
    let (ow, oh) = (w.saturating_sub(10), h.saturating_sub(10));
    // Separable Gaussian filter, valid region only.
    let blur = |src: &[f64]| -> Vec<f64> {
        let mut tmp = vec![0.0; h * ow];
        for r in 0..h {
            for c in 0..ow {
                tmp[r * ow + c] = (0..11).map(|k| g[k] * src[r * w + c + k]).sum();
            }
        }
        let mut out = vec![0.0; oh * ow];
        for r in 0..oh {
            for c in 0..ow {
                out[r * ow + c] = (0..11).map(|k| g[k] * tmp[(r + k) * ow + c]).sum();
            }
        }
        out
    };
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(y).map(|(a, b)| a * b).collect();
    let (mx, my, sxx, syy, sxy) = (blur(x), blur(y), blur(&xx), blur(&yy), blur(&xy));
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let map = (0..ow * oh)
        .map(|i| {
            let (vx, vy, cxy) = (sxx[i] - mx[i] * mx[i], syy[i] - my[i] * my[i], sxy[i] - mx[i] * my[i]);
            ((2.0 * mx[i] * my[i] + c1) * (2.0 * cxy + c2)) / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (vx + vy + c2))
        })
        .collect();
    (map, ow, oh)
}

/// PSNR and SSIM of the Y channel over the pixels of `mask` only: the PSNR from their mean
/// squared error, the SSIM the mean over the 11 × 11 windows lying wholly inside the mask.
/// `None` when no window does.
pub fn masked_y(a: &[u8], b: &[u8], w: usize, h: usize, mask: &[bool]) -> Option<(f64, f64)> {
    let (ya, yb) = (luma(a), luma(b));
    let (mut se, mut n) = (0.0, 0usize);
    for i in (0..w * h).filter(|&i| mask[i]) {
        se += (ya[i] - yb[i]) * (ya[i] - yb[i]);
        n += 1;
    }
    // Windows wholly inside: a summed-area table of the mask.
    let mut sat = vec![0u32; (w + 1) * (h + 1)];
    for r in 0..h {
        for c in 0..w {
            sat[(r + 1) * (w + 1) + c + 1] =
                u32::from(mask[r * w + c]) + sat[r * (w + 1) + c + 1] + sat[(r + 1) * (w + 1) + c]
                    - sat[r * (w + 1) + c];
        }
    }
    let (map, ow, oh) = ssim_map(&ya, &yb, w, h);
    let (mut sum, mut windows) = (0.0, 0usize);
    for r in 0..oh {
        for c in 0..ow {
            let inside = sat[(r + 11) * (w + 1) + c + 11] + sat[r * (w + 1) + c]
                - sat[r * (w + 1) + c + 11]
                - sat[(r + 11) * (w + 1) + c];
            if inside == 121 {
                sum += map[r * ow + c];
                windows += 1;
            }
        }
    }
    if n == 0 || windows == 0 {
        return None;
    }
    let psnr = 10.0 * (255.0f64 * 255.0 / (se / n as f64).max(1e-12)).log10();
    Some((psnr, sum / windows as f64))
}

/// Mean magnitude of the Y gradient (central differences) over the pixels of `mask` whose
/// four neighbours are in it too: how much fine detail an image carries there.
pub fn gradient_y(a: &[u8], w: usize, h: usize, mask: &[bool]) -> f64 {
    let y = luma(a);
    let (mut sum, mut n) = (0.0, 0usize);
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            let i = r * w + c;
            if !(mask[i] && mask[i - 1] && mask[i + 1] && mask[i - w] && mask[i + w]) {
                continue;
            }
            let (gx, gy) = ((y[i + 1] - y[i - 1]) / 2.0, (y[i + w] - y[i - w]) / 2.0);
            sum += (gx * gx + gy * gy).sqrt();
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { sum / n as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_images_score_perfectly_and_noise_lowers_both() {
        let (w, h) = (40usize, 30usize);
        let a: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7) % 256) as u8).collect();
        assert!(psnr_y(&a, &a, w, h, 2) > 100.0);
        assert!((ssim_y(&a, &a, w, h, 2) - 1.0).abs() < 1e-9);
        let b: Vec<u8> = a.iter().enumerate().map(|(i, &v)| v.saturating_add((i % 5) as u8 * 3)).collect();
        let p = psnr_y(&a, &b, w, h, 2);
        assert!(p > 20.0 && p < 60.0, "{p}");
        assert!(ssim_y(&a, &b, w, h, 2) < 1.0);
        // A constant offset of 10 grey levels in Y: MSE 100 -> PSNR 28.13 dB.
        let flat = vec![100u8; w * h * 3];
        let up: Vec<u8> = flat.iter().map(|v| v + 10).collect();
        let expect = 10.0 * (255.0f64 * 255.0 / (10.0 * 219.0 / 255.0f64).powi(2)).log10();
        assert!((psnr_y(&flat, &up, w, h, 0) - expect).abs() < 1e-9);
    }

    #[test]
    fn masked_figures_see_only_the_mask_and_equal_the_plain_ones_over_a_full_mask() {
        let (w, h) = (40usize, 30usize);
        let a: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7) % 256) as u8).collect();
        let mut b = a.clone();
        let full = vec![true; w * h];
        let (p, s) = masked_y(&a, &b, w, h, &full).expect("windows inside");
        assert!(p > 100.0 && (s - 1.0).abs() < 1e-9);
        // Damage the right half; a mask of the left half does not see it.
        for r in 0..h {
            for c in w / 2..w {
                b[(r * w + c) * 3] = b[(r * w + c) * 3].wrapping_add(90);
            }
        }
        let left: Vec<bool> = (0..w * h).map(|i| i % w < w / 2).collect();
        let (p, s) = masked_y(&a, &b, w, h, &left).expect("windows inside");
        assert!(p > 100.0 && (s - 1.0).abs() < 1e-9, "{p} {s}");
        let (p, s) = masked_y(&a, &b, w, h, &full).expect("windows inside");
        assert!((p - psnr_y(&a, &b, w, h, 0)).abs() < 1e-9);
        assert!((s - ssim_y(&a, &b, w, h, 0)).abs() < 1e-9);
        // A mask too thin for any window.
        let thin: Vec<bool> = (0..w * h).map(|i| i % w < 5).collect();
        assert!(masked_y(&a, &b, w, h, &thin).is_none());
        // A flat image has no gradient; a ramp of 2 levels per pixel in R has 2 * 65.481 / 255.
        let flat = vec![80u8; w * h * 3];
        assert_eq!(gradient_y(&flat, w, h, &full), 0.0);
        let ramp: Vec<u8> = (0..w * h).flat_map(|i| [(2 * (i % w)) as u8, 0, 0]).collect();
        assert!((gradient_y(&ramp, w, h, &full) - 2.0 * 65.481 / 255.0).abs() < 1e-9);
    }
}
