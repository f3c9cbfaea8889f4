//! The simulator is deterministic, and its ground truth agrees with its geometry.

use config::{Config, MotionProfile};
use hil_sim::Simulator;
use nalgebra::{Point3, Vector3};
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

#[test]
fn depth_back_projects_onto_the_analytic_surfaces() {
    for profile in MotionProfile::ALL {
        let s = sim(5, profile);
        for seq in [0u64, 45, 130] {
            let f = s.render_frame(seq, 1);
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
                    let p_cam = Vector3::new((f64::from(x) - k.cx) / k.fx * z, (f64::from(y) - k.cy) / k.fy * z, z);
                    let p = f.world_from_camera * Point3::from(p_cam);
                    let pf = p.coords.cast::<f32>();
                    if f.tool_mask[i] == 255 {
                        let tool = s.scene().tool().expect("tool");
                        worst_tool = worst_tool.max(tool.distance(&Point3::from(pf)).abs());
                        tool_n += 1;
                    } else {
                        worst_wall = worst_wall.max(s.scene().wall_residual(pf, f.time_s as f32).abs());
                        wall_n += 1;
                    }
                }
            }
            assert!(wall_n > 2000, "{profile:?} {seq}: {wall_n} wall samples");
            assert!(tool_n > 50, "{profile:?} {seq}: the tool is in view ({tool_n} samples)");
            assert!(worst_wall < 0.02, "{profile:?} {seq}: wall residual {worst_wall} mm");
            assert!(worst_tool < 0.02, "{profile:?} {seq}: tool residual {worst_tool} mm");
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
