//! The calibrated confidence of a localization (`srcloc.confidence`): a logistic model over
//! the evidence the pipeline computes anyway.

use crate::export::Calibration;

/// The features a calibration may weigh, as `srcloc.confidence.FEATURES` names them.
pub const FEATURES: [&str; 6] = [
    "log_match_inliers",
    "match_inlier_fraction",
    "match_similarity",
    "inlier_spread",
    "log_ransac_inliers",
    "ransac_inlier_fraction",
];

/// What the confidence of one localization is computed from (`Localization.evidence`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Evidence {
    /// Inliers of the RANSAC pose among the pixels it saw (0 without a pose).
    pub ransac_inliers: usize,
    /// Pixels the RANSAC saw.
    pub ransac_pixels: usize,
    /// Inliers of the match refinement (0 without one).
    pub match_inliers: usize,
    /// Matched pixels the refinement saw.
    pub match_pixels: usize,
    /// Mean cosine similarity of the refinement's inliers to their bank cells.
    pub match_similarity: f64,
    /// Fraction of the calibration's image blocks that hold a final inlier.
    pub inlier_spread: f64,
}

/// Fraction of `blocks` (rows, columns) image blocks holding at least one of the
/// `inliers_hw` (row-major over the `height × width` grid).
pub fn spread(inliers_hw: &[bool], height: usize, width: usize, blocks: [usize; 2]) -> f64 {
    let block = |i: usize, n: usize, b: usize| (i * b / n.max(1)).min(b - 1);
    let mut occupied = vec![false; blocks[0] * blocks[1]];
    for (cell, _) in inliers_hw.iter().enumerate().filter(|(_, inlier)| **inlier) {
        let (r, c) = (cell / width, cell % width);
        occupied[block(r, height, blocks[0]) * blocks[1] + block(c, width, blocks[1])] = true;
    }
    occupied.iter().filter(|o| **o).count() as f64 / occupied.len() as f64
}

/// Probability in [0, 1] that the pose behind `ev` is within 5 cm / 5°.
pub fn confidence(calibration: &Calibration, ev: &Evidence) -> f64 {
    let feature = |name: &str| match name {
        "log_match_inliers" => (ev.match_inliers as f64).ln_1p(),
        "match_inlier_fraction" => ev.match_inliers as f64 / ev.match_pixels.max(1) as f64,
        "match_similarity" => ev.match_similarity,
        "inlier_spread" => ev.inlier_spread,
        "log_ransac_inliers" => (ev.ransac_inliers as f64).ln_1p(),
        "ransac_inlier_fraction" => ev.ransac_inliers as f64 / ev.ransac_pixels.max(1) as f64,
        _ => unreachable!("the export's features are checked on open"),
    };
    let z = calibration
        .features
        .iter()
        .map(|name| feature(name) * calibration.coefficients[name])
        .sum::<f64>()
        + calibration.coefficients["intercept"];
    if z > -700.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_counts_the_blocks_with_an_inlier() {
        let (h, w) = (60, 80);
        let mut inliers = vec![false; h * w];
        assert_eq!(spread(&inliers, h, w, [6, 8]), 0.0);
        inliers[0] = true; // block (0, 0)
        inliers[9] = true; // block (0, 0): cells 0..10 of a row are its first column
        inliers[(h - 1) * w + w - 1] = true; // block (5, 7)
        assert_eq!(spread(&inliers, h, w, [6, 8]), 2.0 / 48.0);
    }
}
