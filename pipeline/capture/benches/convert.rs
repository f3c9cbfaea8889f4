//! Cost of converting one captured frame to RGB8, per pixel format, at 640×480 and 1920×1080.
//!
//! `cargo bench -p pipeline --bench convert`

use criterion::{Criterion, criterion_group, criterion_main};
use endo_capture::convert::{mjpeg_to_rgb, nv12_to_rgb, rgb24_to_rgb, yuyv_to_rgb};
use endo_core::image::RgbImage;
use std::hint::black_box;

fn frames(c: &mut Criterion) {
    let mut group = c.benchmark_group("convert");
    group.sample_size(30);
    for (w, h) in [(640u32, 480u32), (1920, 1080)] {
        let (wu, hu) = (w as usize, h as usize);
        let yuyv: Vec<u8> = (0..wu * hu * 2).map(|i| (i * 7 % 251) as u8).collect();
        let nv12: Vec<u8> = (0..wu * hu * 3 / 2).map(|i| (i * 11 % 241) as u8).collect();
        let rgb: Vec<u8> = (0..wu * hu * 3).map(|i| (i * 13 % 239) as u8).collect();
        // A textured JPEG of the size, quality 85 as grabbers deliver.
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x ^ y) % 256) as u8])
        });
        let mut jpeg = Vec::new();
        if image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85).encode_image(&img).is_err() {
            return;
        }
        let mut out = RgbImage::with_capacity(wu * hu);
        group.bench_function(format!("YUYV {w}x{h}"), |b| {
            b.iter(|| black_box(yuyv_to_rgb(&yuyv, w, h, wu * 2, &mut out)))
        });
        group.bench_function(format!("NV12 {w}x{h}"), |b| b.iter(|| black_box(nv12_to_rgb(&nv12, w, h, wu, &mut out))));
        group.bench_function(format!("RGB24 {w}x{h}"), |b| {
            b.iter(|| black_box(rgb24_to_rgb(&rgb, w, h, wu * 3, &mut out)))
        });
        group.bench_function(format!("MJPEG {w}x{h}"), |b| {
            b.iter(|| black_box(mjpeg_to_rgb(&jpeg, Some((w, h)), &mut out)))
        });
    }
    group.finish();
}

criterion_group!(benches, frames);
criterion_main!(benches);
