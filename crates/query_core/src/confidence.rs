//! The calibrated confidence of a localization: a logistic model over the evidence the
//! pipeline computes anyway, one for the match refinement and one for the projected match.
//! The fitted coefficients live here, once: Python reads them through `srcloc._core`
//! (`srcloc.confidence`), and `srcloc export` writes them into each export's manifest.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The features the match refinement's calibration may weigh.
pub const FEATURES: [&str; 6] = [
    "log_match_inliers",
    "match_inlier_fraction",
    "match_similarity",
    "inlier_spread",
    "log_ransac_inliers",
    "ransac_inlier_fraction",
];

/// The features the projected match's calibration may weigh.
pub const PROJECTED_FEATURES: [&str; 4] = [
    "log_projected_inliers",
    "projected_inlier_fraction",
    "projected_similarity",
    "projected_spread",
];

/// The features the tracked step's calibration weighs (`tracking`): the share of the bank
/// points in the image that agree with the fine map. The points' count, mean similarity and
/// the spread of the agreeing ones over the image added nothing on the held-out scenes, and
/// a spread is high even where only a tenth of the points agree (benches/fit_confidence.py
/// `--track`, docs/measurements.md "Sequences").
pub const TRACK_FEATURES: [&str; 1] = ["track_agreement"];

/// Image blocks (rows, columns) whose coverage by inliers is the spread: 6 × 8 of the grid.
pub const SPREAD_BLOCKS: [usize; 2] = [6, 8];

/// The weights of [`FEATURES`] and the intercept, fitted by `benches/fit_confidence.py` (a
/// logistic regression on scenes that `tests/test_confidence.py` never sees), times the
/// temperature 2.105 the same bench fitted on those scenes' own right and wrong poses (its
/// "as shipped ... times it" block; issue #34): the same decisions at 0.5, calibrated
/// probabilities elsewhere.
pub const FITTED: [(&str, f64); 7] = [
    ("log_match_inliers", 0.4401),
    ("match_inlier_fraction", 4.2798),
    ("match_similarity", 2.1264),
    ("inlier_spread", 3.3671),
    ("log_ransac_inliers", 0.7830),
    ("ransac_inlier_fraction", 3.0492),
    ("intercept", -13.9788),
];

/// The weights of [`PROJECTED_FEATURES`] and the intercept, fitted as [`FITTED`] and times
/// the same temperature.
pub const PROJECTED_FITTED: [(&str, f64); 5] = [
    ("log_projected_inliers", 1.1962),
    ("projected_inlier_fraction", 7.0975),
    ("projected_similarity", 19.6285),
    ("projected_spread", 6.6561),
    ("intercept", -32.2217),
];

/// The weight of [`TRACK_FEATURES`] and the intercept, fitted by
/// `benches/fit_confidence.py --track` on the tracked step's own rows (the fit scenes'
/// videos tracked from predicted and moved priors, and foreign frames), times its
/// temperature.
pub const TRACK_FITTED: [(&str, f64); 2] = [("track_agreement", 7.9104), ("intercept", -2.6738)];

/// The match refinement's calibration: a logistic model over named features (an export's
/// manifest holds it under these field names).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Calibration {
    /// The feature names, a subset of [`FEATURES`].
    pub features: Vec<String>,
    /// One weight per feature, and `intercept`.
    pub coefficients: BTreeMap<String, f64>,
    /// Image blocks (rows, columns) whose coverage by inliers is the spread.
    pub spread_blocks: [usize; 2],
}

impl Default for Calibration {
    /// The fitted one ([`FITTED`], [`SPREAD_BLOCKS`]).
    fn default() -> Self {
        Self {
            features: FEATURES.map(String::from).to_vec(),
            coefficients: coefficients(&FITTED),
            spread_blocks: SPREAD_BLOCKS,
        }
    }
}

/// The projected match's calibration: a logistic model over that stage's evidence, whose
/// spread is over the [`Calibration`]'s `spread_blocks`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ProjectedCalibration {
    /// The feature names, a subset of [`PROJECTED_FEATURES`].
    pub features: Vec<String>,
    /// One weight per feature, and `intercept`.
    pub coefficients: BTreeMap<String, f64>,
}

impl Default for ProjectedCalibration {
    /// The fitted one ([`PROJECTED_FITTED`]).
    fn default() -> Self {
        Self {
            features: PROJECTED_FEATURES.map(String::from).to_vec(),
            coefficients: coefficients(&PROJECTED_FITTED),
        }
    }
}

impl Calibration {
    /// Why the calibration cannot be used, if it cannot: an unknown feature, a missing
    /// coefficient, or an empty spread block.
    pub fn problem(&self) -> Option<String> {
        if self.spread_blocks.contains(&0) {
            return Some("spread_blocks must be positive".into());
        }
        logistic_problem(&self.features, &self.coefficients, &FEATURES)
    }
}

impl ProjectedCalibration {
    /// Why the calibration cannot be used, if it cannot (as [`Calibration::problem`]).
    pub fn problem(&self) -> Option<String> {
        logistic_problem(&self.features, &self.coefficients, &PROJECTED_FEATURES)
    }
}

fn logistic_problem(
    features: &[String],
    coefficients: &BTreeMap<String, f64>,
    known: &[&str],
) -> Option<String> {
    let names = features.iter().map(String::as_str);
    if let Some(name) = names
        .clone()
        .chain(["intercept"])
        .find(|n| !coefficients.contains_key(*n))
    {
        return Some(format!("no coefficient for {name}"));
    }
    names
        .into_iter()
        .find(|name| !known.contains(name))
        .map(|name| format!("unknown feature {name}"))
}

fn coefficients(fitted: &[(&str, f64)]) -> BTreeMap<String, f64> {
    fitted
        .iter()
        .map(|&(name, w)| (name.to_owned(), w))
        .collect()
}

/// What the confidence of one localization is computed from (`Localization.evidence`, whose
/// keys are these field names).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// The focal length the final matches fit over K's (`intrinsics::fit_intrinsics`); 0
    /// where the check did not run.
    pub focal_ratio: f64,
    /// The fitted principal point's distance from K's, as a fraction of the image
    /// diagonal; 0 where the check did not run.
    pub principal_offset: f64,
    /// How many standard errors more matches the fitted camera model explains than K
    /// (`intrinsics::IntrinsicsFit::gain_z`); 0 where the check did not run.
    pub intrinsics_gain_z: f64,
    /// Bank points inside the image at the tracked pose (`tracking::Tracked`); this and
    /// the next two are 0 where the frame was not tracked.
    pub track_points: usize,
    /// Their mean cosine with the fine map at their projections.
    pub track_similarity: f64,
    /// The fraction of them that agree with it (`tracking::MIN_FINE_COSINE`).
    pub track_agreement: f64,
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

/// The value of feature `name` (one of [`FEATURES`], [`PROJECTED_FEATURES`] or
/// [`TRACK_FEATURES`]) of `ev`.
pub fn feature(ev: &Evidence, name: &str) -> Option<f64> {
    let ln = |n: usize| (n as f64).ln_1p();
    let fraction = |n: usize, of: usize| n as f64 / of.max(1) as f64;
    Some(match name {
        "log_match_inliers" => ln(ev.match_inliers),
        "match_inlier_fraction" => fraction(ev.match_inliers, ev.match_pixels),
        "match_similarity" => ev.match_similarity,
        "inlier_spread" => ev.inlier_spread,
        "log_ransac_inliers" => ln(ev.ransac_inliers),
        "ransac_inlier_fraction" => fraction(ev.ransac_inliers, ev.ransac_pixels),
        "log_projected_inliers" => ln(ev.projected_inliers),
        "projected_inlier_fraction" => fraction(ev.projected_inliers, ev.projected_pixels),
        "projected_similarity" => ev.projected_similarity,
        "projected_spread" => ev.projected_spread,
        "track_agreement" => ev.track_agreement,
        _ => return None,
    })
}

/// Probability in [0, 1] that the pose behind `ev` is within 5 cm / 5°, judged by the
/// match refinement's evidence (before any projected match).
pub fn confidence(calibration: &Calibration, ev: &Evidence) -> f64 {
    logistic(&calibration.features, &calibration.coefficients, ev)
}

/// The same probability for the pose the projected match refined, judged by that stage's
/// evidence; 0 where it matched no pixel.
pub fn projected_confidence(calibration: &ProjectedCalibration, ev: &Evidence) -> f64 {
    if ev.projected_pixels == 0 {
        return 0.0;
    }
    logistic(&calibration.features, &calibration.coefficients, ev)
}

/// The same probability for a tracked pose ([`TRACK_FITTED`] over the tracked step's
/// evidence); 0 where no point was in the image.
pub fn track_confidence(ev: &Evidence) -> f64 {
    if ev.track_points == 0 {
        return 0.0;
    }
    let features = TRACK_FEATURES.map(String::from);
    logistic(&features, &coefficients(&TRACK_FITTED), ev)
}

/// `σ(Σ w·x + intercept)` over the named `features`, each known (a scene's calibration is
/// checked when it is read) and weighted by `coefficients`.
fn logistic(features: &[String], coefficients: &BTreeMap<String, f64>, ev: &Evidence) -> f64 {
    let z = features
        .iter()
        .map(|name| feature(ev, name).unwrap_or(f64::NAN) * coefficients[name])
        .sum::<f64>()
        + coefficients["intercept"];
    // exp(700) is near f64's limit, and σ there is 0 to double precision.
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
