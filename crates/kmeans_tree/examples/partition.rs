//! Builds a partition tree over a random box-room point cloud, saves and reloads it, and
//! prints its sizes and how far points lie from their leaf's candidates:
//! `cargo run --release -p kmeans_tree --example partition [POINTS]`.

use kmeans_tree::{BuildOptions, KmeansError, PartitionTree, Point};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Points on the six faces of a 4 × 3 × 3 m room.
fn room(n: usize, seed: u64) -> Vec<Point> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let size = [4.0, 3.0, 3.0];
    (0..n)
        .map(|_| {
            let axis = rng.random_range(0..3);
            let mut p: Point = std::array::from_fn(|d| rng.random_range(0.0..size[d]));
            p[axis] = if rng.random_bool(0.5) {
                0.0
            } else {
                size[axis]
            };
            p
        })
        .collect()
}

fn main() -> Result<(), KmeansError> {
    let n = match std::env::args().nth(1) {
        Some(s) => s
            .parse()
            .map_err(|_| KmeansError::invalid("POINTS", "not an integer"))?,
        None => 300_000,
    };
    let points = room(n, 0);
    let start = std::time::Instant::now();
    let tree = PartitionTree::build(&points, None, &BuildOptions::default())?;
    println!(
        "{n} points -> {} levels {:?}, {} leaves, q = {} in {:.1} s",
        tree.n_levels(),
        tree.branching(),
        tree.n_leaves(),
        tree.leaf_centers_per_leaf(),
        start.elapsed().as_secs_f64()
    );

    let path =
        std::env::temp_dir().join(format!("partition-example-{}.srcltree", std::process::id()));
    tree.save(&path)?;
    let loaded = PartitionTree::load(&path)?;
    std::fs::remove_file(&path).map_err(|e| KmeansError::io(&path, &e))?;
    let leaves = tree.leaf_of(&points, false)?;
    assert_eq!(
        leaves,
        loaded.leaf_of(&points, false)?,
        "a reloaded tree answers the same"
    );

    // A point's nearest candidate of its own leaf: how well q centres stand for a leaf.
    let q = tree.leaf_centers_per_leaf();
    let mut nearest_cm: Vec<f64> = points
        .iter()
        .zip(&leaves)
        .map(|(p, &leaf)| {
            let row = &tree.candidates()[leaf as usize * q..][..q];
            row.iter()
                .filter(|c| c[0].is_finite())
                .map(|c| (0..3).map(|d| (c[d] - p[d]).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min)
                * 100.0
        })
        .collect();
    nearest_cm.sort_by(f64::total_cmp);
    println!(
        "nearest own-leaf candidate: median {:.1} cm, 90th percentile {:.1} cm",
        nearest_cm[nearest_cm.len() / 2],
        nearest_cm[nearest_cm.len() * 9 / 10]
    );
    Ok(())
}
