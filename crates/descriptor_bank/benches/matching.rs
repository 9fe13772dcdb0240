//! The descriptor matching of one query at the demo scenes' size: 4700 grid pixels, each
//! against the cells of its predicted leaf in a bank of 85 000 cells of 128 channels over
//! 4096 leaves (20 mapping frames), on 1 and 2 threads.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use descriptor_bank::LeafBank;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const CHANNELS: usize = 128;
const CELLS: usize = 85_000;
const LEAVES: usize = 4096;
const QUERIES: usize = 4700;

fn unit_rows(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    let mut rows: Vec<f32> = (0..n * CHANNELS)
        .map(|_| rng.random::<f32>() - 0.5)
        .collect();
    for row in rows.chunks_exact_mut(CHANNELS) {
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= norm);
    }
    rows
}

fn bench_best_cells(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let bank = unit_rows(&mut rng, CELLS);
    // Leaves of uneven size, as a K-Means partition gives.
    let mut sizes: Vec<usize> = (0..LEAVES).map(|_| rng.random_range(1..40)).collect();
    let total: usize = sizes.iter().sum();
    sizes.iter_mut().for_each(|s| *s = *s * CELLS / total);
    let mut leaf_starts = vec![0];
    for s in &sizes {
        leaf_starts.push(leaf_starts.last().unwrap() + s);
    }
    *leaf_starts.last_mut().unwrap() = CELLS;
    let queries = unit_rows(&mut rng, QUERIES);
    let leaves: Vec<i64> = (0..QUERIES)
        .map(|_| rng.random_range(0..LEAVES as i64))
        .collect();
    let bank = LeafBank::new(&bank, &leaf_starts, CHANNELS).expect("a valid bank");
    let mut group = c.benchmark_group("best_cells (4700 queries, 85k cells, 4096 leaves)");
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a thread pool");
        group.bench_function(format!("{threads}t"), |b| {
            b.iter(|| pool.install(|| bank.best_cells(black_box(&queries), black_box(&leaves))))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_best_cells);
criterion_main!(benches);
