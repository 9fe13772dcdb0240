//! Voxel-grid down-sampling before clustering.

use crate::points::Point;

/// One point per occupied voxel of edge `voxel_m`: the (weighted) mean of its points, in
/// voxel-key order. Without weights every voxel then counts once, which evens out the
/// density of a fused cloud; with weights a voxel carries the sum of its points' weights.
pub(crate) fn voxel_downsample(
    points: &[Point],
    weights: Option<&[f64]>,
    voxel_m: f64,
) -> (Vec<Point>, Option<Vec<f64>>) {
    let key = |p: &Point| p.map(|v| (v / voxel_m).floor() as i64);
    let keys: Vec<[i64; 3]> = points.iter().map(key).collect();
    let mut order: Vec<u32> = (0..points.len() as u32).collect();
    // Index as the tie-break keeps the summation order (and so the result) deterministic.
    order.sort_unstable_by_key(|&i| (keys[i as usize], i));
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let mut out_points = Vec::new();
    let mut out_weights = Vec::new();
    for group in order.chunk_by(|&a, &b| keys[a as usize] == keys[b as usize]) {
        let mut sum = [0.0; 3];
        let mut total = 0.0;
        for &i in group {
            let i = i as usize;
            for a in 0..3 {
                sum[a] += w(i) * points[i][a];
            }
            total += w(i);
        }
        out_points.push(sum.map(|s| s / total));
        out_weights.push(total);
    }
    (out_points, weights.map(|_| out_weights))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn averages_per_voxel_in_key_order() {
        let points = [
            [0.15, 0.0, 0.0],
            [0.05, 0.0, 0.0],
            [-0.05, 0.0, 0.0],
            [0.11, 0.0, 0.0],
        ];
        let (p, w) = voxel_downsample(&points, None, 0.1);
        assert_eq!(w, None);
        assert_eq!(p.len(), 3);
        assert_eq!(p[0], [-0.05, 0.0, 0.0]);
        assert_eq!(p[1], [0.05, 0.0, 0.0]);
        assert!((p[2][0] - 0.13).abs() < 1e-12);
        let (_, w) = voxel_downsample(&points, Some(&[1.0, 2.0, 3.0, 4.0]), 0.1);
        assert_eq!(w, Some(vec![3.0, 2.0, 5.0]));
    }
}
