//! One-to-many PnP-RANSAC on the synthetic room of `ransac_core::synthetic` (N = 4800
//! pixels, 30 % inliers): Lambda Twist P3P per solve, the soft-inlier score of one
//! hypothesis, and the full RANSAC (h = 256 + refinement) at q ∈ {1, 10} on 1 and 2
//! threads. `benches/peers_pnp.py` compares the full RANSAC with OpenCV and PoseLib.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use ransac_core::p3p::p3p;
use ransac_core::score::PackedScene;
use ransac_core::synthetic::{SyntheticOptions, synthetic_problem};
use ransac_core::{RansacOptions, ransac};

/// Unit bearings and world points of one minimal set.
type MinimalSet = ([Vector3<f64>; 3], [Vector3<f64>; 3]);

fn bench_p3p(c: &mut Criterion) {
    let p = synthetic_problem(&SyntheticOptions {
        inlier_ratio: 1.0,
        ..Default::default()
    })
    .expect("valid options");
    let k_inv = p.k.try_inverse().expect("valid K");
    // 1024 minimal sets of true points, spread over the image.
    let sets: Vec<MinimalSet> = (0..1024)
        .map(|i| {
            let idx = [
                i * 7 % 4800,
                (i * 131 + 1600) % 4800,
                (i * 977 + 3200) % 4800,
            ];
            let ray = |j: usize| {
                let [u, v] = p.pixels[j];
                (k_inv * Vector3::new(u, v, 1.0)).normalize()
            };
            (idx.map(ray), idx.map(|j| Vector3::from(p.points_world[j])))
        })
        .collect();
    c.bench_function("p3p/lambda_twist (1024 solves)", |b| {
        b.iter(|| {
            let mut n = 0;
            for (rays, points) in &sets {
                n += p3p(black_box(rays), black_box(points)).len();
            }
            n
        })
    });
}

fn bench_score(c: &mut Criterion) {
    let p = synthetic_problem(&SyntheticOptions::default()).expect("valid options");
    let corr = p.correspondences().expect("valid problem");
    let k = p.intrinsics();
    let packed = PackedScene::new(&corr);
    let r = *p.cam_from_world.rotation.to_rotation_matrix().matrix();
    let t = p.cam_from_world.translation.vector;
    c.bench_function("score/one hypothesis (N=4800, q=10)", |b| {
        b.iter(|| packed.score(&k, black_box(&r), black_box(&t), 10.0, f64::INFINITY))
    });
}

fn bench_ransac(c: &mut Criterion) {
    let mut group = c.benchmark_group("ransac (N=4800, h=256, 30% inliers)");
    group.sample_size(20);
    for q in [1, 10] {
        let p = synthetic_problem(&SyntheticOptions {
            q,
            ..Default::default()
        })
        .expect("valid options");
        let corr = p.correspondences().expect("valid problem");
        let k = p.intrinsics();
        for threads in [1, 2] {
            let options = RansacOptions {
                num_threads: Some(threads),
                ..Default::default()
            };
            group.bench_function(format!("q={q} threads={threads}"), |b| {
                b.iter(|| ransac(&corr, &k, &options).expect("valid options"))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_p3p, bench_score, bench_ransac);
criterion_main!(benches);
