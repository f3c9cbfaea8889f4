//! Renders one frame of each motion profile (and its 2× view) to PNG files and prints where.
//!
//! `cargo run --release -p hil-sim --example sim_snapshot -- OUT_DIR [SEQ]`

use config::{Config, MotionProfile};
use hil_sim::Simulator;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(args.next().unwrap_or_else(|| "sim-snapshot".into()));
    let seq: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    std::fs::create_dir_all(&out)?;
    let cfg = Config::default();
    for profile in MotionProfile::ALL {
        let mut sim_cfg = cfg.sim.clone();
        sim_cfg.profile = profile;
        let sim = Simulator::new(&sim_cfg, cfg.source.width, cfg.source.height, cfg.source.fps);
        for scale in [1, 2] {
            let f = sim.render_frame_threads(seq, scale, 2);
            let k = f.intrinsics;
            let path = out.join(format!("{}-x{scale}-{seq:05}.png", profile.name()));
            image::RgbImage::from_raw(k.width, k.height, f.rgb).ok_or("size")?.save(&path)?;
            println!("wrote {}", path.display());
        }
    }
    Ok(())
}
