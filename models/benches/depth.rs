//! Time per frame of each shipped depth network (tract, one thread), on a 640×480 frame:
//! area-averaging to the network's input, inference, and copying the output.
//!
//! `cargo bench -p models --bench depth`

use criterion::{Criterion, criterion_group, criterion_main};
use models::DepthNet;
use std::hint::black_box;
use std::path::Path;

fn depth_networks(c: &mut Criterion) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("depth");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "onnx")).collect()
        })
        .unwrap_or_default();
    files.sort();
    let (w, h) = (640u32, 480u32);
    let frame: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    let mut group = c.benchmark_group("depth");
    group.sample_size(30);
    for f in files {
        let Ok(mut net) = DepthNet::load(&f) else { continue };
        let name = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        group.bench_function(format!("{name} on 640x480"), |b| {
            b.iter(|| net.run(black_box(&frame), w, h).map(|o| o[0]).unwrap_or(f32::NAN))
        });
    }
    group.finish();
}

criterion_group!(benches, depth_networks);
criterion_main!(benches);
