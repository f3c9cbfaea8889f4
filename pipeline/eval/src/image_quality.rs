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
    let g: Vec<f64> = (-5..=5).map(|i: i32| (-f64::from(i * i) / (2.0 * 1.5 * 1.5)).exp()).collect();
    let gs: f64 = g.iter().sum();
    let g: Vec<f64> = g.iter().map(|v| v / gs).collect();
    // Separable Gaussian filter, valid region only.
    let blur = |src: &[f64]| -> (Vec<f64>, usize, usize) {
        let (ow, oh) = (cw.saturating_sub(10), ch.saturating_sub(10));
        let mut tmp = vec![0.0; ch * ow];
        for r in 0..ch {
            for c in 0..ow {
                tmp[r * ow + c] = (0..11).map(|k| g[k] * src[r * cw + c + k]).sum();
            }
        }
        let mut out = vec![0.0; oh * ow];
        for r in 0..oh {
            for c in 0..ow {
                out[r * ow + c] = (0..11).map(|k| g[k] * tmp[(r + k) * ow + c]).sum();
            }
        }
        (out, ow, oh)
    };
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(&y).map(|(a, b)| a * b).collect();
    let (mx, ow, oh) = blur(&x);
    let (my, _, _) = blur(&y);
    let (sxx, _, _) = blur(&xx);
    let (syy, _, _) = blur(&yy);
    let (sxy, _, _) = blur(&xy);
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let n = ow * oh;
    if n == 0 {
        return 1.0;
    }
    (0..n)
        .map(|i| {
            let (vx, vy, cxy) = (sxx[i] - mx[i] * mx[i], syy[i] - my[i] * my[i], sxy[i] - mx[i] * my[i]);
            ((2.0 * mx[i] * my[i] + c1) * (2.0 * cxy + c2)) / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (vx + vy + c2))
        })
        .sum::<f64>()
        / n as f64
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
}
