//! `selu_in_place` against the scalar closed form with std's `exp_m1` (what a plain loop
//! gives), on a 16 × 240 × 320 map (ALIKED's first block at a 480 × 640 query), at 1 and 2
//! threads. The extractor's A/B against torch's own SELU is
//! `benches/studies/extractor_study.py`.

use criterion::{Criterion, criterion_group, criterion_main};
use nn_kernels::{SELU_ALPHA, SELU_SCALE, selu_in_place};
use rand::{Rng, SeedableRng};
use std::hint::black_box;

fn scalar_reference(values: &mut [f32]) {
    for v in values.iter_mut() {
        let x = *v;
        *v = if x > 0.0 {
            SELU_SCALE * x
        } else {
            SELU_SCALE * SELU_ALPHA * x.exp_m1()
        };
    }
}

fn bench(c: &mut Criterion) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let values: Vec<f32> = (0..16 * 240 * 320)
        .map(|_| rng.random_range(-3.0..3.0))
        .collect();
    let mut group = c.benchmark_group("selu 16x240x320");
    group.bench_function("scalar exp_m1, 1 thread", |b| {
        let mut work = values.clone();
        b.iter(|| {
            work.copy_from_slice(&values);
            scalar_reference(black_box(&mut work))
        })
    });
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        group.bench_function(format!("selu_in_place, {threads} threads"), |b| {
            let mut work = values.clone();
            b.iter(|| {
                work.copy_from_slice(&values);
                pool.install(|| selu_in_place(black_box(&mut work)))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
