//! Behaviour of the partition tree against brute-force references.

use kmeans_tree::{BuildOptions, KmeansError, PartitionTree, Point};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn blobs(n: usize, n_blobs: usize, seed: u64) -> Vec<Point> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centres: Vec<Point> = (0..n_blobs)
        .map(|_| {
            [
                rng.random::<f64>() * 10.0,
                rng.random::<f64>() * 10.0,
                rng.random::<f64>() * 3.0,
            ]
        })
        .collect();
    (0..n)
        .map(|i| {
            let c = centres[i % n_blobs];
            [0, 1, 2].map(|a| c[a] + (rng.random::<f64>() - 0.5) * 0.6)
        })
        .collect()
}

fn opts(branching: &[usize], q: usize, seed: u64) -> BuildOptions {
    BuildOptions {
        branching: branching.to_vec(),
        leaf_centers: q,
        seed,
        ..BuildOptions::default()
    }
}

fn d2(a: &Point, b: &Point) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum()
}

/// Child index of the nearest present child, first on ties.
fn brute_child(p: &Point, kids: &[Point]) -> u32 {
    let mut best = (0, f64::INFINITY);
    for (c, k) in kids.iter().enumerate().filter(|(_, k)| k[0].is_finite()) {
        if d2(p, k) < best.1 {
            best = (c as u32, d2(p, k));
        }
    }
    best.0
}

/// Checks every structural promise of the tree on its own build points.
fn check_tree(tree: &PartitionTree, points: &[Point]) {
    let n_levels = tree.n_levels();
    let path = tree.path_of(points).unwrap();
    let leaf = tree.leaf_of(points, false).unwrap();
    let table = tree.leaf_id_table();
    // Path = brute-force nearest child at every level, and leaf = table[path].
    for (i, p) in points.iter().enumerate() {
        let mut slot = 0;
        for l in 0..n_levels {
            let m = tree.branching()[l];
            let kids = &tree.level_centres(l).unwrap()[slot * m..(slot + 1) * m];
            let c = brute_child(p, kids);
            assert_eq!(path[i * n_levels + l], c, "point {i} level {l}");
            slot = slot * m + c as usize;
        }
        assert_eq!(table[slot], leaf[i] as i64);
    }
    // The leaves partition the build points.
    let mut counts = vec![0u64; tree.n_leaves()];
    for &l in &leaf {
        counts[l as usize] += 1;
    }
    assert_eq!(counts, tree.leaf_point_counts());
    assert_eq!(counts.iter().sum::<u64>(), points.len() as u64);
    // Leaf ids are dense and the table holds each exactly once.
    let mut ids: Vec<i64> = table.iter().copied().filter(|&t| t >= 0).collect();
    ids.sort_unstable();
    assert_eq!(ids, (0..tree.n_leaves() as i64).collect::<Vec<_>>());
    // Candidate blocks: count finite rows, NaN after, never more than the leaf's points.
    let q = tree.leaf_centers_per_leaf();
    for (l, &c) in tree.candidate_counts().iter().enumerate() {
        let block = &tree.candidates()[l * q..(l + 1) * q];
        assert!(c >= 1 && c as usize <= q && c as u64 <= counts[l]);
        assert!(block[..c as usize].iter().flatten().all(|v| v.is_finite()));
        assert!(block[c as usize..].iter().flatten().all(|v| v.is_nan()));
    }
}

#[test]
fn two_level_tree_on_blobs() {
    let points = blobs(20_000, 40, 1);
    let tree = PartitionTree::build(&points, None, &opts(&[16, 8], 5, 0)).unwrap();
    assert_eq!(tree.n_leaves(), 128);
    check_tree(&tree, &points);
    // Level inertia is the summed squared distance to the node centre.
    let path = tree.path_of(&points).unwrap();
    let l1 = tree.level_centres(0).unwrap();
    let inertia: f64 = points
        .iter()
        .enumerate()
        .map(|(i, p)| d2(p, &l1[path[i * 2] as usize]))
        .sum();
    assert!((inertia - tree.level_inertia()[0]).abs() < 1e-9 * inertia);
    assert!(tree.level_inertia()[1] < tree.level_inertia()[0]);
}

#[test]
fn exact_leaf_is_the_nearest_leaf_centre() {
    let points = blobs(5_000, 10, 2);
    let tree = PartitionTree::build(&points, None, &opts(&[8, 8], 3, 0)).unwrap();
    let queries = blobs(2_000, 7, 9);
    let exact = tree.leaf_of(&queries, true).unwrap();
    let centres = tree.leaf_centres();
    for (q, &e) in queries.iter().zip(&exact) {
        let best = centres
            .iter()
            .map(|c| d2(q, c))
            .fold(f64::INFINITY, f64::min);
        assert_eq!(d2(q, &centres[e as usize]), best);
    }
}

#[test]
fn same_tree_for_any_thread_count() {
    let points = blobs(30_000, 30, 3);
    let build = |threads| {
        let o = BuildOptions {
            num_threads: Some(threads),
            ..opts(&[12, 6], 4, 7)
        };
        PartitionTree::build(&points, None, &o).unwrap()
    };
    let one = build(1);
    assert_eq!(one, build(2));
    assert_eq!(one, build(3));
}

#[test]
fn fewer_points_than_branches_give_fewer_dense_children() {
    let points = vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [5.0, 0.0, 0.0],
        [5.0, 0.0, 0.0],
    ];
    let tree = PartitionTree::build(&points, None, &opts(&[8, 4], 10, 0)).unwrap();
    // Three distinct points: three level-1 nodes, each a single leaf, one candidate each.
    assert_eq!(tree.n_leaves(), 3);
    assert_eq!(tree.candidate_counts(), &[1, 1, 1]);
    assert_eq!(tree.leaf_id_table().iter().filter(|&&t| t >= 0).count(), 3);
    check_tree(&tree, &points);
}

#[test]
fn all_identical_points_terminate_with_one_leaf() {
    let points = vec![[2.0, 2.0, 2.0]; 1000];
    let tree = PartitionTree::build(&points, None, &opts(&[64, 64], 10, 0)).unwrap();
    assert_eq!(tree.n_leaves(), 1);
    assert_eq!(tree.level_inertia(), &[0.0, 0.0]);
    check_tree(&tree, &points);
}

#[test]
fn weights_and_voxels() {
    let points = blobs(4_000, 5, 4);
    let weights: Vec<f64> = (0..points.len()).map(|i| 1.0 + (i % 3) as f64).collect();
    let o = opts(&[4, 4], 3, 0);
    let weighted = PartitionTree::build(&points, Some(&weights), &o).unwrap();
    check_tree(&weighted, &points);
    let voxel = BuildOptions {
        voxel_m: Some(0.05),
        ..o
    };
    let tree = PartitionTree::build(&points, None, &voxel).unwrap();
    let n_voxels: u64 = tree.leaf_point_counts().iter().sum();
    assert!(n_voxels < points.len() as u64 && n_voxels > 100);
}

#[test]
fn bad_input_names_the_argument_and_row() {
    let mut points = blobs(100, 2, 5);
    points[17][1] = f64::NAN;
    let err = PartitionTree::build(&points, None, &BuildOptions::default()).unwrap_err();
    assert!(
        matches!(&err, KmeansError::InvalidInput { arg, reason } if arg == "points" && reason.contains("row 17"))
    );
    let ok = blobs(100, 2, 5);
    let err = PartitionTree::build(&ok, Some(&[1.0; 99]), &BuildOptions::default()).unwrap_err();
    assert!(err.to_string().starts_with("weights:"));
    let mut w = vec![1.0; 100];
    w[3] = 0.0;
    let err = PartitionTree::build(&ok, Some(&w), &BuildOptions::default()).unwrap_err();
    assert!(err.to_string().contains("row 3"));
    for bad in [
        opts(&[], 1, 0),
        opts(&[4, 0], 1, 0),
        opts(&[4], 0, 0),
        opts(&[1 << 16, 1 << 16], 1, 0),
        BuildOptions {
            voxel_m: Some(-1.0),
            ..BuildOptions::default()
        },
    ] {
        assert!(PartitionTree::build(&ok, None, &bad).is_err(), "{bad:?}");
    }
    assert!(PartitionTree::build(&[], None, &BuildOptions::default()).is_err());
    let tree = PartitionTree::build(&ok, None, &opts(&[2], 1, 0)).unwrap();
    assert!(tree.leaf_of(&[[f64::INFINITY, 0.0, 0.0]], true).is_err());
}

#[test]
fn file_round_trip_is_exact_and_corruption_is_rejected() {
    let points = blobs(3_000, 6, 6);
    let tree = PartitionTree::build(&points, None, &opts(&[5, 3], 4, 11)).unwrap();
    let dir = std::env::temp_dir().join(format!("kmeans_tree_io_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tree.bin");
    tree.save(&path).unwrap();
    let loaded = PartitionTree::load(&path).unwrap();
    assert_eq!(loaded, tree);
    assert_eq!(
        loaded.leaf_of(&points, false).unwrap(),
        tree.leaf_of(&points, false).unwrap()
    );
    let bytes = std::fs::read(&path).unwrap();
    let reject = |b: &[u8], needle: &str| {
        let err = PartitionTree::from_bytes(b).unwrap_err();
        assert!(err.contains(needle), "{err}");
    };
    reject(&bytes[..bytes.len() - 1], "checksum");
    reject(&bytes[..10], "truncated");
    reject(b"PK\x03\x04 not a tree", "magic");
    let mut newer = bytes.clone();
    newer[8] = 2;
    reject(&newer, "version 2");
    let mut flipped = bytes.clone();
    flipped[100] ^= 1;
    reject(&flipped, "checksum");
    std::fs::remove_dir_all(&dir).unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn small_clouds_with_duplicates(
        base in prop::collection::vec((0u8..6, 0u8..6, 0u8..3), 1..60),
        dup in 1usize..4,
        m1 in 1usize..6,
        m2 in 1usize..5,
        q in 1usize..4,
        seed in 0u64..1000,
    ) {
        // Coarse integer grid: many exact duplicates and tiny clusters.
        let points: Vec<Point> = base
            .iter()
            .flat_map(|&(x, y, z)| std::iter::repeat_n([x as f64, y as f64 * 0.5, z as f64], dup))
            .collect();
        let o = opts(&[m1, m2], q, seed);
        let tree = PartitionTree::build(&points, None, &o).unwrap();
        check_tree(&tree, &points);
        let two = PartitionTree::build(&points, None, &BuildOptions { num_threads: Some(2), ..o }).unwrap();
        prop_assert_eq!(&tree, &two);
        let round = PartitionTree::from_bytes(&tree.to_bytes()).unwrap();
        prop_assert_eq!(&tree, &round);
    }
}
