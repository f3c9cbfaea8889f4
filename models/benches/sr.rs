//! Time per 640×480 frame of an OmDF-SR network in tract: tiled super-resolution of a rendered
//! simulator frame, median of several runs after a warm-up, and the multiply-add rate.
//!
//! `cargo bench -p models --bench sr -- MODEL.onnx [MACS_PER_LR_PIXEL] [RUNS] [THREADS]`
//! (scripts/bench-sr.sh runs it beside onnxruntime on the same files and threads).

use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let Some(model) = args.first() else {
        eprintln!("usage: cargo bench -p models --bench sr -- MODEL.onnx [MACS_PER_LR_PIXEL] [RUNS] [THREADS]");
        std::process::exit(2);
    };
    let macs: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    let runs: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let threads: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let net = models::SrNet::load(std::path::Path::new(model)).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(1)
    });
    let s = net.scale();
    let (w, h) = (640u32, 480u32);
    // A deterministic textured frame (the timing does not depend on the content).
    let frame: Vec<u8> = (0..w * h * 3).map(|i| ((i * 2654435761u32) >> 24) as u8 / 2 + 64).collect();
    let mut out = vec![0u8; frame.len() * (s * s) as usize];
    let mut sr = models::SrFrames::with_threads(net, 8, threads).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(1)
    });
    sr.run(&frame, w, h, &mut out).expect("warm-up run");
    let mut ms: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            sr.run(&frame, w, h, &mut out).expect("run");
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let median = ms[ms.len() / 2];
    let (xs, ys) = sr.tile_origins().map(|(x, y)| (x.len(), y.len())).unwrap_or((0, 0));
    let (th, tw) = sr.net().tile();
    let tiled_px = (xs * ys) as f64 * f64::from(th * tw);
    let gmacs = macs * tiled_px / 1e9;
    println!(
        "tract {model} ({threads} threads): 640x480 -> x{s} in {median:.1} ms (median of {runs}; min {:.1}, max {:.1}); {}x{} tiles of {tw}x{th}; \
         {gmacs:.1} GMAC per frame incl. overlap -> {:.1} GMAC/s",
        ms[0],
        ms[ms.len() - 1],
        xs,
        ys,
        gmacs / (median / 1e3)
    );
}
