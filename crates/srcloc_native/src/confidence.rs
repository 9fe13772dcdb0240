//! The calibrated confidence of a localization (`srcloc.confidence`): a logistic model over
//! the evidence the pipeline computes anyway, one for the match refinement and one for the
//! projected match.

use std::collections::BTreeMap;

use crate::export::{Calibration, ProjectedCalibration};

/// The features a calibration may weigh, as `srcloc.confidence.FEATURES` names them.
pub const FEATURES: [&str; 6] = [
    "log_match_inliers",
    "match_inlier_fraction",
    "match_similarity",
    "inlier_spread",
    "log_ransac_inliers",
    "ransac_inlier_fraction",
];

/// The features a projected calibration may weigh, as `srcloc.confidence.PROJECTED_FEATURES`
/// names them.
pub const PROJECTED_FEATURES: [&str; 4] = [
    "log_projected_inliers",
    "projected_inlier_fraction",
    "projected_similarity",
    "projected_spread",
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
    /// Fraction of the calibration's image blocks that hold an inlier of the match
    /// refinement (of the RANSAC without one).
    pub inlier_spread: f64,
    /// Inliers of the projected refinement; this and the next three are 0 where the
    /// projected match did not run or its refinement found no pose.
    pub projected_inliers: usize,
    /// Matched pixels the projected refinement saw.
    pub projected_pixels: usize,
    /// Mean cosine similarity of the projected refinement's inliers to their bank cells.
    pub projected_similarity: f64,
    /// Fraction of the calibration's image blocks that hold a projected inlier.
    pub projected_spread: f64,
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

/// Probability in [0, 1] that the pose behind `ev` is within 5 cm / 5°, judged by the
/// match refinement's evidence (`srcloc.confidence.confidence_of`).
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
    logistic(&calibration.features, &calibration.coefficients, feature)
}

/// The same probability for the pose the projected match refined, judged by that stage's
/// evidence (`srcloc.confidence.projected_confidence_of`); 0 where it matched no pixel.
pub fn projected_confidence(calibration: &ProjectedCalibration, ev: &Evidence) -> f64 {
    if ev.projected_pixels == 0 {
        return 0.0;
    }
    let feature = |name: &str| match name {
        "log_projected_inliers" => (ev.projected_inliers as f64).ln_1p(),
        "projected_inlier_fraction" => ev.projected_inliers as f64 / ev.projected_pixels as f64,
        "projected_similarity" => ev.projected_similarity,
        "projected_spread" => ev.projected_spread,
        _ => unreachable!("the export's projected features are checked on open"),
    };
    logistic(&calibration.features, &calibration.coefficients, feature)
}

/// `σ(Σ w·x + intercept)` over the named `features` (`confidence._logistic`).
fn logistic(
    features: &[String],
    coefficients: &BTreeMap<String, f64>,
    feature: impl Fn(&str) -> f64,
) -> f64 {
    let z = features
        .iter()
        .map(|name| feature(name) * coefficients[name])
        .sum::<f64>()
        + coefficients["intercept"];
    // As Python: exp(700) is near f64's limit, and σ there is 0 to double precision.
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

    #[test]
    fn projected_confidence_is_the_logistic_of_its_evidence_and_0_without_pixels() {
        let calibration = ProjectedCalibration {
            features: PROJECTED_FEATURES.map(String::from).to_vec(),
            coefficients: BTreeMap::from(
                [
                    ("log_projected_inliers", 0.5),
                    ("projected_inlier_fraction", 2.0),
                    ("projected_similarity", -1.0),
                    ("projected_spread", 3.0),
                    ("intercept", -4.0),
                ]
                .map(|(name, w)| (name.to_owned(), w)),
            ),
        };
        let mut ev = Evidence {
            projected_inliers: 99,
            projected_pixels: 200,
            projected_similarity: 0.8,
            projected_spread: 0.25,
            ..Evidence::default()
        };
        let z = 0.5 * 100f64.ln() + 2.0 * 99.0 / 200.0 - 0.8 + 3.0 * 0.25 - 4.0;
        let want = 1.0 / (1.0 + (-z).exp());
        assert!((projected_confidence(&calibration, &ev) - want).abs() < 1e-12);
        // The match refinement's evidence does not enter it.
        ev.match_inliers = 500;
        assert!((projected_confidence(&calibration, &ev) - want).abs() < 1e-12);
        ev.projected_pixels = 0;
        assert_eq!(projected_confidence(&calibration, &ev), 0.0);
    }
}
