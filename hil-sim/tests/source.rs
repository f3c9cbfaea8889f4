//! The simulator as a pipeline source renders, on any number of threads, the very frames the
//! simulator renders on one.

use config::{Config, MotionProfile, SimLook};
use endo_core::frame::Frame;
use endo_core::source::{Filled, FrameSource};
use hil_sim::{SimSource, Simulator};

/// 232 rows: the last block of rows is a partial one.
const W: u32 = 320;
const H: u32 = 232;

fn sim(look: SimLook, blur: f64) -> Simulator {
    let mut cfg = Config::default();
    cfg.sim.seed = 2;
    cfg.sim.profile = MotionProfile::SlowSurvey;
    cfg.sim.look = look;
    cfg.sim.motion_blur = blur;
    Simulator::new(&cfg.sim, W, H, 30.0)
}

#[test]
fn the_source_renders_the_same_bytes_on_any_number_of_threads() {
    for (look, blur) in [(SimLook::Classic, 0.0), (SimLook::Surgical, 0.0), (SimLook::Surgical, 0.8)] {
        let reference = sim(look, blur);
        for threads in [1, 2, 3] {
            let mut source = SimSource::with_threads(sim(look, blur), threads);
            // One frame slot filled again and again, as the pipeline's pool does.
            let mut frame = Frame::with_capacity(W, H, 1, true);
            for seq in [0, 7, 40] {
                frame.reset();
                let filled = source.fill(seq, &mut frame);
                assert!(matches!(filled, Ok(Filled::Frame)), "{look:?}, {threads} threads, frame {seq}");
                let want = reference.render_frame(seq, 1);
                let what = format!("{look:?}, blur {blur}, {threads} threads, frame {seq}");
                assert_eq!(frame.raw.as_bytes(), &want.rgb[..], "{what}: colour");
                assert_eq!(frame.truth.depth_mm, want.depth_mm, "{what}: depth");
                assert_eq!(frame.truth.tool_mask, want.tool_mask, "{what}: tool mask");
                assert!(frame.truth.valid, "{what}: truth");
                assert!(want.depth_mm.iter().filter(|&&z| z > 0.0).count() > (W * H / 3) as usize, "{what}: a view");
            }
        }
    }
}
