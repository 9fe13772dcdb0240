//! The scene partition of the paper's indoor setting: a 64×64 tree + q = 10 leaf centres on
//! 300 000 points of a synthetic room (walls, floor, ceiling, furniture boxes), at 1 and 2
//! threads. `benches/peers_partition.py` compares the same build with scikit-learn.

use criterion::{Criterion, criterion_group, criterion_main};
use kmeans_tree::{BuildOptions, PartitionTree, Point};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Points on the faces of axis-aligned boxes (a room and furniture in it), 5 mm noise.
fn room_cloud(n: usize, seed: u64) -> Vec<Point> {
    let boxes: [(Point, Point); 4] = [
        ([0.0, 0.0, 0.0], [6.0, 5.0, 3.0]),
        ([1.0, 1.0, 0.0], [2.5, 1.8, 0.75]),
        ([4.0, 3.0, 0.0], [4.6, 4.6, 1.9]),
        ([2.5, 3.5, 0.0], [3.3, 4.3, 0.45]),
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let (lo, hi) = boxes[i % boxes.len()];
            let axis = rng.random_range(0..3);
            let mut p = [0.0; 3];
            for a in 0..3 {
                p[a] = if a == axis {
                    if rng.random::<bool>() { lo[a] } else { hi[a] }
                } else {
                    lo[a] + rng.random::<f64>() * (hi[a] - lo[a])
                };
                p[a] += (rng.random::<f64>() - 0.5) * 0.01;
            }
            p
        })
        .collect()
}

fn partition(c: &mut Criterion) {
    let points = room_cloud(300_000, 0);
    let mut group = c.benchmark_group("partition_64x64_q10_300k");
    group.sample_size(10);
    for threads in [1, 2] {
        let opts = BuildOptions {
            num_threads: Some(threads),
            ..BuildOptions::default()
        };
        group.bench_function(format!("build_{threads}t"), |b| {
            b.iter(|| PartitionTree::build(&points, None, &opts).unwrap())
        });
    }
    let tree = PartitionTree::build(&points, None, &BuildOptions::default()).unwrap();
    group.bench_function("leaf_of_descend", |b| {
        b.iter(|| tree.leaf_of(&points, false).unwrap())
    });
    group.bench_function("leaf_of_exact_kiddo", |b| {
        b.iter(|| tree.leaf_of(&points, true).unwrap())
    });
    group.finish();
}

criterion_group!(benches, partition);
criterion_main!(benches);
