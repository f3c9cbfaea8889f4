//! Cost of handing a frame from one stage to the next: pool take + ring push + ring pop + return,
//! on one thread and across two threads.
//!
//! `cargo bench -p pipeline --bench ring`

use criterion::{Criterion, criterion_group, criterion_main};
use endo_core::prelude::*;
use endo_core::ring::ring;
use std::hint::black_box;

fn handoff(c: &mut Criterion) {
    let pool = FramePool::new(8, || Frame::with_capacity(640, 480, 2, true));
    let mut group = c.benchmark_group("ring");
    let (tx, rx) = ring("bench", 4, WhenFull::OverwriteOldest, false);
    group.bench_function("take + push + pop + return, one thread", |b| {
        b.iter(|| {
            let Some(f) = pool.try_take() else { return };
            tx.push(f);
            black_box(rx.try_recv());
        })
    });
    group.bench_function("overwrite-oldest push into a full ring", |b| {
        let (tx, _rx) = ring("full", 2, WhenFull::OverwriteOldest, false);
        for _ in 0..2 {
            if let Some(f) = pool.try_take() {
                tx.push(f);
            }
        }
        b.iter(|| {
            if let Some(f) = pool.try_take() {
                black_box(tx.push(f));
            }
        })
    });
    group.bench_function("round trip to another thread and back", |b| {
        let (to_worker, worker_rx) = ring("to", 4, WhenFull::DropNewest, true);
        let (worker_tx, back) = ring("back", 4, WhenFull::DropNewest, true);
        let worker = std::thread::spawn(move || {
            while let Some(f) = worker_rx.recv() {
                worker_tx.push(f);
            }
        });
        b.iter(|| {
            if let Some(f) = pool.try_take() {
                to_worker.push(f);
                black_box(back.recv());
            }
        });
        drop(to_worker);
        let _ = worker.join();
    });
    group.finish();
}

criterion_group!(benches, handoff);
criterion_main!(benches);
