//! The simulator is deterministic, and its ground truth agrees with its geometry.

use config::{Config, MotionProfile};
use endo_core::camera::CameraModel;
use hil_sim::Simulator;
use nalgebra::Point3;
use std::hash::{DefaultHasher, Hash, Hasher};

fn sim(seed: u64, profile: MotionProfile) -> Simulator {
    let mut cfg = Config::default();
    cfg.sim.seed = seed;
    cfg.sim.profile = profile;
    Simulator::new(&cfg.sim, 320, 240, 30.0)
}

fn digest(bytes: &[u8]) -> u64 {
    let mut h = DefaultHasher::new();
    bytes.hash(&mut h);
    h.finish()
}

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let a = sim(11, MotionProfile::FastPan);
    let b = sim(11, MotionProfile::FastPan);
    let c = sim(12, MotionProfile::FastPan);
    for seq in [0, 17, 90] {
        let fa = a.render_frame(seq, 1);
        // Rendering on several threads gives the same bytes.
        let fb = b.render_frame_threads(seq, 1, 3);
        assert_eq!(digest(&fa.rgb), digest(&fb.rgb), "frame {seq}");
        assert_eq!(fa.depth_mm, fb.depth_mm);
        assert_eq!(fa.tool_mask, fb.tool_mask);
        assert_ne!(digest(&fa.rgb), digest(&c.render_frame(seq, 1).rgb));
    }
    assert_ne!(digest(&a.render_frame(1, 1).rgb), digest(&a.render_frame(2, 1).rgb), "frames change over time");
}

/// Back-projects every third pixel's depth of frame `seq` and measures how far the points lie
/// from the analytic wall and tool: (wall samples, tool samples, worst wall and tool residual, mm).
fn truth_residuals(s: &Simulator, seq: u64) -> (u32, u32, f32, f32) {
    let f = s.render_frame(seq, 1);
    truth_residuals_through(s, &f, &CameraModel::from_intrinsics(&f.intrinsics))
}

/// As [`truth_residuals`], for a rendered frame, lifting its pixels through `camera`.
fn truth_residuals_through(s: &Simulator, f: &hil_sim::SimFrame, camera: &CameraModel) -> (u32, u32, f32, f32) {
    let k = f.intrinsics;
    let (mut wall_n, mut tool_n, mut worst_wall, mut worst_tool) = (0, 0, 0f32, 0f32);
    for y in (0..k.height).step_by(3) {
        for x in (0..k.width).step_by(3) {
            let i = (y * k.width + x) as usize;
            let z = f64::from(f.depth_mm[i]);
            if z <= 0.0 {
                continue;
            }
            assert!(z.is_finite() && z < 400.0, "depth {z} at {x},{y}");
            let p = f.world_from_camera * camera.lift(f64::from(x), f64::from(y), z);
            let pf = p.coords.cast::<f32>();
            if f.tool_mask[i] == 255 {
                let tool = s.scene().tool().expect("tool");
                worst_tool = worst_tool.max(tool.at(f.time_s as f32).distance(&Point3::from(pf)).abs());
                tool_n += 1;
            } else {
                worst_wall = worst_wall.max(s.scene().wall_residual(pf, f.time_s as f32).abs());
                wall_n += 1;
            }
        }
    }
    (wall_n, tool_n, worst_wall, worst_tool)
}

#[test]
fn depth_back_projects_onto_the_analytic_surfaces() {
    for profile in MotionProfile::ALL {
        let s = sim(5, profile);
        for seq in [0u64, 45, 130] {
            let (wall_n, tool_n, worst_wall, worst_tool) = truth_residuals(&s, seq);
            assert!(wall_n > 2000, "{profile:?} {seq}: {wall_n} wall samples");
            assert!(tool_n > 50, "{profile:?} {seq}: the tool is in view ({tool_n} samples)");
            assert!(worst_wall < 0.02, "{profile:?} {seq}: wall residual {worst_wall} mm");
            assert!(worst_tool < 0.02, "{profile:?} {seq}: tool residual {worst_tool} mm");
        }
    }
}

#[test]
fn a_distorted_lens_keeps_exact_ground_truth_through_its_own_model() {
    for (look, k1, k2) in [(config::SimLook::Classic, -0.3, 0.05), (config::SimLook::Surgical, -0.2, 0.0)] {
        let mut cfg = Config::default();
        cfg.sim.seed = 5;
        cfg.sim.look = look;
        (cfg.sim.lens_k1, cfg.sim.lens_k2) = (k1, k2);
        let s = Simulator::new(&cfg.sim, 320, 240, 30.0);
        assert_eq!(s.intrinsics().distortion, [k1, k2, 0.0, 0.0, 0.0], "the frames carry the lens");
        let pinhole =
            Simulator::new(&config::SimConfig { lens_k1: 0.0, lens_k2: 0.0, ..cfg.sim.clone() }, 320, 240, 30.0);
        for seq in [0u64, 130] {
            let f = s.render_frame(seq, 1);
            let (wall_n, tool_n, worst_wall, worst_tool) = truth_residuals(&s, seq);
            assert!(wall_n > 2000, "{look:?} {seq}: {wall_n} wall samples");
            assert!(worst_wall < 0.02, "{look:?} {seq}: wall residual {worst_wall} mm through the lens model");
            if tool_n > 0 {
                assert!(worst_tool < 0.02, "{look:?} {seq}: tool residual {worst_tool} mm");
            }
            // Lifted as if the lens were a pinhole, the same depth misses the wall by far: the
            // image really is distorted, and a tracker must undistort it.
            let ideal = CameraModel { distortion: [0.0; 5], ..CameraModel::from_intrinsics(&f.intrinsics) };
            let (_, _, wrong, _) = truth_residuals_through(&s, &f, &ideal);
            assert!(wrong > 1.0, "{look:?} {seq}: a pinhole lift is off by only {wrong} mm");
            // The field-of-view circle is the optics', the same with and without the lens
            // (within the pixels near the rim that a strong barrel cannot reach).
            let inside = |f: &hil_sim::SimFrame| f.depth_mm.iter().filter(|&&d| d > 0.0).count();
            let p = pinhole.render_frame(seq, 1);
            let (a, b) = (inside(&f), inside(&p));
            assert!(a.abs_diff(b) * 20 < b, "{look:?} {seq}: {a} pixels see the scene, {b} through a pinhole");
        }
    }
}

#[test]
fn ground_truth_looks_like_an_endoscope() {
    let s = sim(7, MotionProfile::SlowSurvey);
    let f = s.render_frame(0, 1);
    let k = f.intrinsics;
    let px = |x: u32, y: u32| {
        let i = ((y * k.width + x) * 3) as usize;
        [f.rgb[i], f.rgb[i + 1], f.rgb[i + 2]]
    };
    // Black corners outside the circular field of view, no depth there.
    assert!(px(0, 0).iter().all(|&c| c < 8));
    assert_eq!(f.depth_mm[0], 0.0);
    // Reddish tissue in the middle of the view.
    let (mut r, mut g) = (0u32, 0u32);
    for y in 100..140 {
        for x in 60..100 {
            let p = px(x, y);
            r += u32::from(p[0]);
            g += u32::from(p[1]);
        }
    }
    assert!(r * 10 > g * 13, "tissue is red: r {r} g {g}");
    // Depth of a laparoscopic working distance.
    let mid = f.depth_mm[(k.height / 2 * k.width + 70) as usize];
    assert!((25.0..120.0).contains(&mid), "{mid}");
    // Saturated specular highlights exist but are rare.
    let white = f.rgb.chunks_exact(3).filter(|p| p.iter().all(|&c| c >= 250)).count();
    let frac = white as f64 / (k.width * k.height) as f64;
    assert!(frac > 0.0005 && frac < 0.05, "highlight fraction {frac}");
}

#[test]
fn views_at_2x_and_4x_match_the_native_view() {
    let s = sim(3, MotionProfile::Tremor);
    let lo = s.render_frame(10, 1);
    let hi = s.render_frame(10, 2);
    assert_eq!(hi.intrinsics.width, 640);
    assert_eq!(hi.world_from_camera, lo.world_from_camera);
    // Averaging the 2× depth over 2×2 blocks reproduces the native depth (same geometry).
    let w = lo.intrinsics.width as usize;
    let mut worst = 0f32;
    for y in (20..220).step_by(7) {
        for x in (20..300).step_by(7) {
            let z = lo.depth_mm[y * w + x];
            if z <= 0.0 || lo.tool_mask[y * w + x] != 0 {
                continue;
            }
            let hw = 2 * w;
            let block = [
                hi.depth_mm[2 * y * hw + 2 * x],
                hi.depth_mm[2 * y * hw + 2 * x + 1],
                hi.depth_mm[(2 * y + 1) * hw + 2 * x],
                hi.depth_mm[(2 * y + 1) * hw + 2 * x + 1],
            ];
            let hb =
                [2 * y * hw + 2 * x, 2 * y * hw + 2 * x + 1, (2 * y + 1) * hw + 2 * x, (2 * y + 1) * hw + 2 * x + 1];
            if block.iter().any(|&b| b <= 0.0) || hb.iter().any(|&i| hi.tool_mask[i] != 0) {
                continue;
            }
            let mean = block.iter().sum::<f32>() / 4.0;
            worst = worst.max((mean - z).abs() / z);
        }
    }
    assert!(worst < 0.01, "relative depth mismatch {worst}");
}

#[test]
fn flat_light_has_no_highlights_no_vignetting_and_keeps_the_geometry() {
    let (lit, flat) = {
        let mut cfg = Config::default();
        let lit = Simulator::new(&cfg.sim, 320, 240, 30.0);
        cfg.sim.flat_light = true;
        (lit, Simulator::new(&cfg.sim, 320, 240, 30.0))
    };
    // Mean luma of the pixels within radius band [r0, r1) of the field-of-view circle.
    let band = |f: &hil_sim::SimFrame, r0: f64, r1: f64| {
        let k = f.intrinsics;
        let radius = 0.55 * f64::from(k.height);
        let (mut sum, mut n) = (0.0, 0u32);
        for y in 0..k.height {
            for x in 0..k.width {
                let r = (f64::from(x) - k.cx).hypot(f64::from(y) - k.cy) / radius;
                let i = (y * k.width + x) as usize;
                if r >= r0 && r < r1 && f.tool_mask[i] != 255 {
                    let p = &f.rgb[i * 3..i * 3 + 3];
                    sum += 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]);
                    n += 1;
                }
            }
        }
        sum / f64::from(n.max(1))
    };
    for seq in [0, 45] {
        let (a, b) = (lit.render_frame(seq, 2), flat.render_frame(seq, 2));
        // The same surfaces at the same depths; only the light differs.
        assert_eq!(a.depth_mm, b.depth_mm);
        assert_ne!(a.rgb, b.rgb);
        let white = |f: &hil_sim::SimFrame| f.rgb.chunks_exact(3).filter(|p| p.iter().all(|&c| c >= 250)).count();
        assert!(white(&a) > 0, "the lens light has highlights");
        assert_eq!(white(&b), 0, "flat light has none");
        // The rim of the circle (the optics' darker edge) is as bright as its middle under flat
        // light, not under the lens light (measured 0.61 and 0.99 at 320x240).
        let (lit_ratio, flat_ratio) =
            (band(&a, 0.92, 0.99) / band(&a, 0.0, 0.4), band(&b, 0.92, 0.99) / band(&b, 0.0, 0.4));
        assert!(lit_ratio < 0.75, "lens light: rim / middle {lit_ratio}");
        assert!((0.9..1.1).contains(&flat_ratio), "flat light: rim / middle {flat_ratio}");
    }
}

fn surgical(seed: u64, profile: MotionProfile, smoke: f64, blood: f64) -> Simulator {
    let mut cfg = Config::default();
    cfg.sim.seed = seed;
    cfg.sim.profile = profile;
    cfg.sim.look = config::SimLook::Surgical;
    cfg.sim.smoke = smoke;
    cfg.sim.blood = blood;
    Simulator::new(&cfg.sim, 320, 240, 30.0)
}

/// Mean RGB over the pixels inside the field of view that are not the tool.
fn mean_tissue_rgb(f: &hil_sim::SimFrame) -> [f64; 3] {
    let (mut sum, mut n) = ([0f64; 3], 0f64);
    for (i, p) in f.rgb.chunks_exact(3).enumerate() {
        if f.depth_mm[i] > 0.0 && f.tool_mask[i] == 0 {
            for c in 0..3 {
                sum[c] += f64::from(p[c]);
            }
            n += 1.0;
        }
    }
    sum.map(|v| v / n.max(1.0))
}

/// The share of wall pixels (every fifth row and column) whose depth is not the first crossing
/// of the wall along their ray, found by marching from the eye in 0.25 mm steps.
fn hidden_fraction(s: &Simulator, seq: u64) -> f64 {
    let f = s.render_frame(seq, 1);
    let k = f.intrinsics;
    let eye = f.world_from_camera.translation.vector.cast::<f32>();
    let (mut n, mut hidden) = (0u32, 0u32);
    for y in (0..k.height).step_by(5) {
        for x in (0..k.width).step_by(5) {
            let i = (y * k.width + x) as usize;
            let z = f64::from(f.depth_mm[i]);
            if z <= 0.0 || f.tool_mask[i] != 0 {
                continue;
            }
            let p_cam = CameraModel::from_intrinsics(&k).lift(f64::from(x), f64::from(y), z);
            let p = (f.world_from_camera * p_cam).coords.cast::<f32>();
            let (dist, dir) = ((p - eye).norm(), (p - eye).normalize());
            let first = (1..4000)
                .map(|k| k as f32 * 0.25)
                .find(|&t| s.scene().wall_residual(eye + dir * t, f.time_s as f32) > 0.0);
            n += 1;
            if first.is_none_or(|t| (t - dist).abs() > 1.0) {
                hidden += 1;
            }
        }
    }
    f64::from(hidden) / f64::from(n.max(1))
}

#[test]
fn surgical_look_keeps_exact_ground_truth_for_both_instruments() {
    let mut kinds = Vec::new();
    for seed in [1u64, 2, 3, 4, 5, 6] {
        for profile in [MotionProfile::SlowSurvey, MotionProfile::PushIn] {
            let s = surgical(seed, profile, 0.0, 0.0);
            let kind = s.scene().tool().expect("tool").kind;
            for seq in [0u64, 130] {
                let (wall_n, tool_n, worst_wall, worst_tool) = truth_residuals(&s, seq);
                assert!(wall_n > 2000, "seed {seed} {profile:?} {seq}: {wall_n} wall samples");
                assert!(worst_wall < 0.02, "seed {seed} {profile:?} {seq}: wall residual {worst_wall} mm");
                let hidden = hidden_fraction(&s, seq);
                assert!(hidden < 0.002, "seed {seed} {profile:?} {seq}: {hidden} of pixels show a hidden surface");
                if tool_n > 0 {
                    kinds.push(kind);
                    assert!(worst_tool < 0.02, "seed {seed} {kind:?} {seq}: tool residual {worst_tool} mm");
                }
            }
        }
    }
    for kind in [hil_sim::scene::ToolKind::Stapler, hil_sim::scene::ToolKind::Grasper] {
        assert!(kinds.contains(&kind), "{kind:?} seen in some frame: {kinds:?}");
    }
}

#[test]
fn surgical_look_is_deterministic_randomised_per_seed_and_deep() {
    let a = surgical(11, MotionProfile::FastPan, 0.0, 0.0);
    let b = surgical(11, MotionProfile::FastPan, 0.0, 0.0);
    let fa = a.render_frame(17, 1);
    assert_eq!(digest(&fa.rgb), digest(&b.render_frame_threads(17, 1, 3).rgb), "same seed, same bytes");
    // Not the classic look of the same seed and pose.
    assert_ne!(digest(&fa.rgb), digest(&sim(11, MotionProfile::FastPan).render_frame(17, 1).rgb));
    // Over seeds the tissue's mean colour and the depth range vary (domain randomisation and
    // organs at different distances).
    let (mut colours, mut near, mut far) = (Vec::new(), f32::INFINITY, 0f32);
    for seed in 1..=8u64 {
        let s = surgical(seed, MotionProfile::SlowSurvey, 0.0, 0.0);
        for seq in [0u64, 200] {
            let f = s.render_frame(seq, 1);
            colours.push(mean_tissue_rgb(&f));
            for (&z, &m) in f.depth_mm.iter().zip(&f.tool_mask) {
                if z > 0.0 && m == 0 {
                    near = near.min(z);
                    far = far.max(z);
                }
            }
        }
    }
    let spread = |c: usize| {
        let v: Vec<f64> = colours.iter().map(|m| m[c]).collect();
        v.iter().copied().fold(f64::MIN, f64::max) - v.iter().copied().fold(f64::MAX, f64::min)
    };
    for c in 0..3 {
        assert!(spread(c) > 15.0, "channel {c}: mean tissue colour spread {:.1} over seeds", spread(c));
    }
    assert!(near < 40.0 && far > 120.0, "tissue depth over seeds {near:.0}..{far:.0} mm");
}

#[test]
fn smoke_veils_the_far_tissue_and_blood_darkens_it() {
    let (clear, smoky, bloody) = (
        surgical(4, MotionProfile::SlowSurvey, 0.0, 0.0),
        surgical(4, MotionProfile::SlowSurvey, 1.0, 0.0),
        surgical(4, MotionProfile::SlowSurvey, 0.0, 0.4),
    );
    for seq in [0u64, 90] {
        let (c, s, b) = (clear.render_frame(seq, 1), smoky.render_frame(seq, 1), bloody.render_frame(seq, 1));
        // The geometry is the same; only the medium and the surface differ.
        assert_eq!(c.depth_mm, s.depth_mm);
        assert_eq!(c.depth_mm, b.depth_mm);
        // Smoke lowers the contrast: the spread of luma inside the view shrinks.
        let luma_sd = |f: &hil_sim::SimFrame| {
            let v: Vec<f64> = f
                .rgb
                .chunks_exact(3)
                .zip(&f.depth_mm)
                .filter(|(_, z)| **z > 0.0)
                .map(|(p, _)| 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]))
                .collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        assert!(luma_sd(&s) < 0.8 * luma_sd(&c), "smoke: luma sd {:.1} against {:.1}", luma_sd(&s), luma_sd(&c));
        // Blood: darker and redder tissue.
        let (mc, mb) = (mean_tissue_rgb(&c), mean_tissue_rgb(&b));
        assert!(mb[1] < 0.85 * mc[1], "blood darkens green: {mb:?} against {mc:?}");
        assert!(mb[0] / mb[1].max(1.0) > mc[0] / mc[1].max(1.0), "blood is redder: {mb:?} against {mc:?}");
    }
}

/// Mean absolute difference between horizontal neighbours inside the view, off the tool.
fn sharpness(f: &hil_sim::SimFrame) -> f64 {
    let w = f.intrinsics.width as usize;
    let (mut sum, mut n) = (0f64, 0f64);
    for (i, px) in f.rgb.chunks_exact(3).enumerate() {
        let j = i + 1;
        if j % w == 0 || f.depth_mm[i] <= 0.0 || f.depth_mm[j] <= 0.0 || f.tool_mask[i] != 0 || f.tool_mask[j] != 0 {
            continue;
        }
        let q = &f.rgb[j * 3..j * 3 + 3];
        sum += (0..3).map(|c| f64::from(px[c].abs_diff(q[c]))).sum::<f64>();
        n += 3.0;
    }
    sum / n.max(1.0)
}

#[test]
fn motion_blur_smears_the_image_and_keeps_the_frames_instant_as_truth() {
    let make = |blur: f64| {
        let mut cfg = Config::default();
        cfg.sim.seed = 3;
        cfg.sim.profile = MotionProfile::FastPan;
        cfg.sim.noise_sigma = 0.0;
        cfg.sim.motion_blur = blur;
        Simulator::new(&cfg.sim, 320, 240, 30.0)
    };
    let (sharp, blurred) = (make(0.0), make(1.0));
    let mut ratios = Vec::new();
    for seq in [10u64, 40, 75] {
        let (a, b) = (sharp.render_frame(seq, 1), blurred.render_frame(seq, 1));
        assert_eq!(a.depth_mm, b.depth_mm, "frame {seq}: depth is the frame's instant");
        assert_eq!(a.tool_mask, b.tool_mask, "frame {seq}: so is the tool mask");
        assert_eq!(a.world_from_camera, b.world_from_camera);
        // The same light: the mean colour moves by little, the detail by much.
        let (ma, mb) = (mean_tissue_rgb(&a), mean_tissue_rgb(&b));
        for c in 0..3 {
            assert!((ma[c] - mb[c]).abs() < 4.0, "frame {seq}: mean {ma:?} became {mb:?}");
        }
        ratios.push(sharpness(&b) / sharpness(&a));
        // Rendering on several threads gives the same bytes, blurred too.
        assert_eq!(digest(&b.rgb), digest(&blurred.render_frame_threads(seq, 1, 3).rgb), "frame {seq}");
        // The 2× view is the sharp ground truth.
        assert_eq!(digest(&sharp.render_frame(seq, 2).rgb), digest(&blurred.render_frame(seq, 2).rgb));
    }
    // The pan's speed varies (frame 10 is near a turn): every frame loses detail, the fast
    // ones much.
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    assert!(ratios.iter().all(|&r| r < 0.97) && mean < 0.85, "neighbour differences, blurred / sharp: {ratios:?}");
}

#[test]
fn a_moving_tool_slides_and_pivots_with_exact_ground_truth() {
    for look in [config::SimLook::Classic, config::SimLook::Surgical] {
        let mut cfg = Config::default();
        cfg.sim.seed = 4;
        cfg.sim.look = look;
        cfg.sim.tool_moves = true;
        let s = Simulator::new(&cfg.sim, 320, 240, 30.0);
        let tool = s.scene().tool().expect("tool");
        assert!(tool.motion.is_some());
        let still = Simulator::new(&config::SimConfig { tool_moves: false, ..cfg.sim.clone() }, 320, 240, 30.0);
        let mut seen = Vec::new();
        for seq in (0u64..240).step_by(12) {
            let (wall_n, tool_n, worst_wall, worst_tool) = truth_residuals(&s, seq);
            assert!(wall_n > 1500, "{look:?} {seq}: {wall_n} wall samples");
            assert!(worst_wall < 0.02, "{look:?} {seq}: wall residual {worst_wall} mm");
            assert!(
                tool_n == 0 || worst_tool < 0.02,
                "{look:?} {seq}: tool residual {worst_tool} mm at the frame's time"
            );
            let f = s.render_frame(seq, 1);
            seen.push(f.tool_mask.iter().filter(|&&m| m == 255).count());
            // The wall is the same scene: where neither image shows the tool, depth agrees.
            let g = still.render_frame(seq, 1);
            // (Within the cast's tolerance: each pixel's cast starts from the rows above.)
            let worst = (0..f.depth_mm.len())
                .filter(|&i| f.tool_mask[i] == 0 && g.tool_mask[i] == 0 && f.depth_mm[i] > 0.0)
                .map(|i| (f.depth_mm[i] - g.depth_mm[i]).abs())
                .fold(0f32, f32::max);
            assert!(worst < 0.05, "{look:?} {seq}: the wall moved by {worst} mm with the tool");
        }
        // Drawn back towards the edge of the view and pushed in again: the tool's share of the
        // image changes by far over the cycle, and its pose in the world does.
        let (lo, hi) = (seen.iter().min().copied().unwrap_or(0), seen.iter().max().copied().unwrap_or(0));
        assert!(hi > 2 * lo + 200, "{look:?}: tool pixels over a cycle {seen:?}");
        let (a, b) = (tool.at(0.0).world_from_tool, tool.at(2.5).world_from_tool);
        let moved = (a.inverse() * b).translation.vector.norm();
        assert!(moved > 3.0, "{look:?}: the tool moved {moved} mm in 2.5 s");
    }
}
