//! `mesh-eval --views`: the textured map seen from poses that no keyframe had, against the
//! simulator's noise-free view of the same poses at the enhancer's scale — how much of the
//! keyframes' (super-resolved) detail the published mesh shows.
//!
//! For each held-out pose (a frame midway between two consecutive keyframes, or a set number of
//! frames after a keyframe) the map's chunks,
//! as their GLB carries them (encoded, read back, atlases decoded), are drawn by
//! [`crate::render`] at `scale ×` the frame's resolution. The figures are over the pixels
//! *compared*: drawn, inside the optics' circle, not on the tool, and where the drawn surface
//! lies within [`DEPTH_TOLERANCE_MM`] of the true one (elsewhere a difference would be one of
//! geometry, which `mesh-eval`'s surface figures measure). The drawing is first scaled by the
//! one gain that fits it best to the truth there (least squares over R, G and B), because the
//! keyframe textures carry the brightness normalisation of their own frames and the light
//! moves with the camera. Then, on Y: PSNR, SSIM (windows wholly inside the compared pixels),
//! and *detail*, the mean gradient magnitude of the drawing over the truth's (1 when the
//! drawing has the truth's fine structure; lower when blurred; noise raises it).

use crate::image_quality::{gradient_y, masked_y};
use crate::render::{Texture, render};
use anyhow::{Context, Result};
use endo_map::encode;
use nalgebra::Isometry3;
use std::path::Path;

/// Drawn and true surfaces further apart than this (mm) along the ray are not compared.
pub const DEPTH_TOLERANCE_MM: f32 = 2.0;

/// The figures of one held-out pose.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ViewFigures {
    /// The frame whose true pose it is.
    pub seq: u64,
    /// PSNR of Y over the compared pixels, dB.
    pub psnr_y: f64,
    /// SSIM of Y over the windows inside them.
    pub ssim_y: f64,
    /// Mean gradient magnitude of the drawing over the truth's.
    pub detail: f64,
    /// Compared pixels, as a fraction of the view's pixels inside the optics and off the tool.
    pub compared: f64,
    /// Of the compared pixels, the fraction drawn from an atlas.
    pub textured: f64,
    /// The gain applied to the drawing.
    pub gain: f64,
}

/// The held-out poses: up to `n` frames spread evenly over the run, each `after` frames after
/// a keyframe, or with `after = 0` midway between two consecutive keyframes; never a keyframe.
pub fn held_out(keyframes: &[u64], n: usize, after: u64) -> Vec<u64> {
    let mids: Vec<u64> = keyframes
        .windows(2)
        .filter_map(|p| match after {
            0 => (p[1] >= p[0] + 2).then(|| p[0] + (p[1] - p[0]) / 2),
            a => (p[0] + a < p[1]).then_some(p[0] + a),
        })
        .collect();
    if mids.len() <= n {
        return mids;
    }
    (0..n).map(|j| mids[(2 * j + 1) * mids.len() / (2 * n)]).collect()
}

/// Draws `glb` (the map's chunks) from the true pose of each of `seqs` and compares with the
/// simulator's view at `scale`; `align` takes map coordinates to the simulator's world. With
/// `out`, writes `view-SEQ-map.png` and `view-SEQ-truth.png` there.
pub fn compare(
    glb: &[u8],
    sim: &hil_sim::Simulator,
    scale: u32,
    align: &Isometry3<f64>,
    seqs: &[u64],
    threads: usize,
    out: Option<&Path>,
) -> Result<Vec<ViewFigures>> {
    if sim.intrinsics().distortion.iter().any(|&d| d != 0.0) {
        anyhow::bail!(
            "the views are drawn through a pinhole; set sim.lens_k1 = sim.lens_k2 = 0 for `mesh-eval --views`"
        );
    }
    let chunks = encode::read_glb(glb).context("the map's GLB does not read back")?;
    let mut atlases = Vec::with_capacity(chunks.len());
    for (meta, mesh) in &chunks {
        let tex = match &mesh.texture {
            Some(t) => Some(Texture::decode(&t.image).with_context(|| format!("the atlas of chunk {}", meta.id))?),
            None => None,
        };
        atlases.push(tex);
    }
    let drawn: Vec<_> = chunks.iter().zip(&atlases).map(|((_, m), t)| (m, t.as_ref())).collect();
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut figures = Vec::with_capacity(seqs.len());
    for &seq in seqs {
        let truth = sim.render_frame_threads(seq, scale, threads);
        let k = truth.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let cam_from_map = truth.world_from_camera.inverse() * align;
        let r = render(&drawn, &k, &cam_from_map);
        let inside: Vec<bool> = (0..w * h).map(|i| truth.depth_mm[i] > 0.0 && truth.tool_mask[i] != 255).collect();
        let mask: Vec<bool> = (0..w * h)
            .map(|i| inside[i] && r.covered(i) && (r.depth_mm[i] - truth.depth_mm[i]).abs() <= DEPTH_TOLERANCE_MM)
            .collect();
        let (mut rt, mut rr) = (0.0f64, 0.0f64);
        for i in (0..w * h).filter(|&i| mask[i]) {
            for c in 0..3 {
                let (d, t) = (f64::from(r.rgb[i * 3 + c]), f64::from(truth.rgb[i * 3 + c]));
                rt += d * t;
                rr += d * d;
            }
        }
        let gain = if rr > 0.0 { rt / rr } else { 1.0 };
        let drawing: Vec<u8> = r.rgb.iter().map(|&v| (f64::from(v) * gain).round().clamp(0.0, 255.0) as u8).collect();
        if let Some(dir) = out {
            for (name, rgb) in [("map", &drawing), ("truth", &truth.rgb)] {
                let path = dir.join(format!("view-{seq:06}-{name}.png"));
                image::save_buffer(&path, rgb, k.width, k.height, image::ExtendedColorType::Rgb8)
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
        }
        let inside_n = inside.iter().filter(|&&b| b).count();
        let compared_n = mask.iter().filter(|&&b| b).count();
        let textured_n = (0..w * h).filter(|&i| mask[i] && r.textured[i]).count();
        let Some((psnr_y, ssim_y)) = masked_y(&drawing, &truth.rgb, w, h, &mask) else {
            eprintln!("mesh-eval --views: frame {seq}: the map covers too little of its view to compare; left out");
            continue;
        };
        let truth_detail = gradient_y(&truth.rgb, w, h, &mask);
        figures.push(ViewFigures {
            seq,
            psnr_y,
            ssim_y,
            detail: if truth_detail > 0.0 { gradient_y(&drawing, w, h, &mask) / truth_detail } else { 0.0 },
            compared: compared_n as f64 / inside_n.max(1) as f64,
            textured: textured_n as f64 / compared_n.max(1) as f64,
            gain,
        });
    }
    Ok(figures)
}

/// Means over the views: PSNR, SSIM, detail, compared, textured.
pub fn means(v: &[ViewFigures]) -> [f64; 5] {
    let n = v.len().max(1) as f64;
    let mean = |f: fn(&ViewFigures) -> f64| v.iter().map(f).sum::<f64>() / n;
    [mean(|x| x.psnr_y), mean(|x| x.ssim_y), mean(|x| x.detail), mean(|x| x.compared), mean(|x| x.textured)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_out_poses_lie_between_keyframes_and_spread_over_the_run() {
        assert_eq!(held_out(&[0, 10, 11, 20], 8, 0), vec![5, 15]);
        assert_eq!(held_out(&[0, 10, 11, 20], 8, 1), vec![1, 12]);
        assert_eq!(held_out(&[0, 10, 11, 20], 8, 9), vec![9]);
        let kf: Vec<u64> = (0..100).map(|i| i * 4).collect();
        let v = held_out(&kf, 4, 0);
        assert_eq!(v.len(), 4);
        assert!(v.windows(2).all(|p| p[1] > p[0] + 50), "{v:?}");
        assert!(v.iter().all(|s| s % 4 == 2), "{v:?}");
        assert!(held_out(&[3], 4, 0).is_empty());
    }
}
