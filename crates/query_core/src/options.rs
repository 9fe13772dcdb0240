//! The options of one query, their defaults and their bounds: the one source that Python's
//! `LocalizeConfig`, the native `Localizer` and the C ABI read.

use ransac_core::options::{MAX_HYPOTHESES, MAX_REFINE_ITERS, MAX_THREADS};
use ransac_core::{RansacOptions, RefineOptions};
use serde::{Serialize, Serializer};
use thiserror::Error;

/// When the projected match runs (`LocalizeConfig.match_projected`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProjectedMatch {
    /// Never (Python's `False`).
    Never,
    /// Only to rescue a pose whose match-refinement confidence is below
    /// [`LocalizeOptions::min_confidence`] (Python's `None`, the default). A scene without
    /// a projected calibration can rescue none, so it never runs there.
    #[default]
    Rescue,
    /// On every pose (Python's `True`).
    Always,
}

/// As Python spells it: None (rescue), True (always), False (never).
impl Serialize for ProjectedMatch {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Self::Rescue => serializer.serialize_none(),
            Self::Always => serializer.serialize_bool(true),
            Self::Never => serializer.serialize_bool(false),
        }
    }
}

/// Options of one query: those of `srcloc.localize.LocalizeConfig` but `bf16` (the
/// classifier's precision, which the networks' caller chooses). Serialized under these
/// field names, `LocalizeConfig`'s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LocalizeOptions {
    /// Minimal sets the RANSAC scores.
    pub hypotheses: usize,
    /// τ in pixels of the RANSAC.
    pub threshold_px: f64,
    /// Most refinement rounds, of the RANSAC winner and of the match refinements.
    pub refine_iters: usize,
    /// The RANSAC sees only this many most confident grid pixels (`None`: all), since the
    /// match refinement afterwards uses every pixel.
    pub max_pixels: Option<usize>,
    /// Refine the RANSAC pose on descriptor matches (scenes without a bank skip it).
    pub match_refine: bool,
    /// τ in pixels of the match refinement.
    pub match_threshold_px: f64,
    /// Move each matched pixel to the sub-cell peak of its similarity first.
    pub match_subcell: bool,
    /// Scale in pixels of the Cauchy loss both match refinements fit; 0: squared errors.
    pub match_cauchy_px: f64,
    /// When to match every grid pixel again to the bank cells the refined pose projects
    /// near it, whatever its leaf, and refine on those matches; the confidence is then the
    /// larger of the two stages'.
    pub match_projected: ProjectedMatch,
    /// Query cells searched around where a bank point lands: ±this many.
    pub projected_radius_cells: usize,
    /// τ in pixels of the projected refinement.
    pub projected_threshold_px: f64,
    /// Refine the final pose on the extractor's fine feature map (`featuremetric`): scenes
    /// without fine descriptors, or queries without the map, skip it.
    pub featuremetric: bool,
    /// Fit the focal length and principal point to the final matches and lower the
    /// confidence of a pose whose fit disagrees with K (`query_core::intrinsics`).
    pub check_intrinsics: bool,
    /// A pose whose confidence is below this is rejected; chosen on the scenes the
    /// confidence was fitted on (`benches/fit_confidence.py`).
    pub min_confidence: f64,
    /// Seed of the RANSAC.
    pub seed: u64,
    /// Threads of the RANSAC and the refinements; `None`: rayon's global pool.
    pub num_threads: Option<usize>,
}

impl Default for LocalizeOptions {
    fn default() -> Self {
        let ransac = RansacOptions::default();
        Self {
            hypotheses: ransac.hypotheses,
            threshold_px: ransac.refine.threshold_px,
            refine_iters: ransac.refine.refine_iters,
            max_pixels: Some(2000),
            match_refine: true,
            match_threshold_px: 4.0,
            match_subcell: true,
            match_cauchy_px: 2.0,
            match_projected: ProjectedMatch::Rescue,
            projected_radius_cells: 1,
            projected_threshold_px: 2.0,
            featuremetric: true,
            check_intrinsics: true,
            min_confidence: 0.5,
            seed: ransac.seed,
            num_threads: None,
        }
    }
}

/// Most `projected_radius_cells` accepted: the search window grows as its square.
pub const MAX_PROJECTED_RADIUS_CELLS: usize = 4;
/// Fewest `max_pixels` accepted: a minimal set of the RANSAC is 4 pixels.
pub const MIN_MAX_PIXELS: usize = 4;

/// The option fields, as `LocalizeConfig` spells them.
pub const FIELDS: [&str; 16] = [
    "hypotheses",
    "threshold_px",
    "refine_iters",
    "max_pixels",
    "match_refine",
    "match_threshold_px",
    "match_subcell",
    "match_cauchy_px",
    "match_projected",
    "projected_radius_cells",
    "projected_threshold_px",
    "featuremetric",
    "check_intrinsics",
    "min_confidence",
    "seed",
    "num_threads",
];

/// What field `field` of [`FIELDS`] must be, in the words of the Python API (for a value of
/// the wrong type as much as one out of bounds).
pub fn expected(field: &str) -> String {
    match field {
        "hypotheses" => format!("an int in [1, {MAX_HYPOTHESES}]"),
        "refine_iters" => format!("an int in [0, {MAX_REFINE_ITERS}]"),
        "max_pixels" => format!("an int >= {MIN_MAX_PIXELS} or None"),
        "projected_radius_cells" => format!("an int in [0, {MAX_PROJECTED_RADIUS_CELLS}]"),
        "seed" => "an int >= 0".into(),
        "num_threads" => format!("an int in [1, {MAX_THREADS}] or None"),
        "threshold_px" | "match_threshold_px" | "projected_threshold_px" => {
            "a finite number > 0".into()
        }
        "match_cauchy_px" => "a finite number >= 0".into(),
        "min_confidence" => "a number in [0, 1]".into(),
        "match_refine" | "match_subcell" | "featuremetric" | "check_intrinsics" => {
            "True or False".into()
        }
        "match_projected" => "True, False or None".into(),
        _ => "not an option".into(),
    }
}

/// An option outside its bounds.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: must be {}, got {got}", expected(field))]
pub struct OptionError {
    /// The field, as [`FIELDS`] spells it.
    pub field: &'static str,
    /// Its value, as Rust prints it.
    pub got: String,
}

impl LocalizeOptions {
    /// Checks every option; the error names the first bad one.
    pub fn validate(&self) -> Result<(), OptionError> {
        let bad = |field: &'static str, got: String| Err(OptionError { field, got });
        if !(1..=MAX_HYPOTHESES).contains(&self.hypotheses) {
            return bad("hypotheses", self.hypotheses.to_string());
        }
        if self.refine_iters > MAX_REFINE_ITERS {
            return bad("refine_iters", self.refine_iters.to_string());
        }
        if self.max_pixels.is_some_and(|n| n < MIN_MAX_PIXELS) {
            return bad("max_pixels", format!("{:?}", self.max_pixels));
        }
        if self.projected_radius_cells > MAX_PROJECTED_RADIUS_CELLS {
            return bad(
                "projected_radius_cells",
                self.projected_radius_cells.to_string(),
            );
        }
        if self
            .num_threads
            .is_some_and(|n| !(1..=MAX_THREADS).contains(&n))
        {
            return bad("num_threads", format!("{:?}", self.num_threads));
        }
        for (field, value) in [
            ("threshold_px", self.threshold_px),
            ("match_threshold_px", self.match_threshold_px),
            ("projected_threshold_px", self.projected_threshold_px),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return bad(field, value.to_string());
            }
        }
        if !(self.match_cauchy_px.is_finite() && self.match_cauchy_px >= 0.0) {
            return bad("match_cauchy_px", self.match_cauchy_px.to_string());
        }
        if !(0.0..=1.0).contains(&self.min_confidence) {
            return bad("min_confidence", self.min_confidence.to_string());
        }
        Ok(())
    }

    /// The RANSAC's options.
    pub(crate) fn ransac(&self) -> RansacOptions {
        RansacOptions {
            hypotheses: self.hypotheses,
            seed: self.seed,
            num_threads: self.num_threads,
            refine: RefineOptions {
                threshold_px: self.threshold_px,
                refine_iters: self.refine_iters,
                ..RefineOptions::default()
            },
            ..RansacOptions::default()
        }
    }

    /// The options of a match refinement of gate `threshold_px`.
    pub(crate) fn match_refine(&self, threshold_px: f64) -> RefineOptions {
        RefineOptions {
            threshold_px,
            refine_iters: self.refine_iters,
            cauchy_px: self.match_cauchy_px,
            ..RefineOptions::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_each_bad_option_is_named() {
        let d = LocalizeOptions::default();
        assert_eq!(d.validate(), Ok(()));
        let field = |o: LocalizeOptions| o.validate().unwrap_err().field;
        assert_eq!(field(LocalizeOptions { hypotheses: 0, ..d }), "hypotheses");
        let many = MAX_HYPOTHESES + 1;
        assert_eq!(
            field(LocalizeOptions {
                hypotheses: many,
                ..d
            }),
            "hypotheses"
        );
        let nan = f64::NAN;
        assert_eq!(
            field(LocalizeOptions {
                threshold_px: nan,
                ..d
            }),
            "threshold_px"
        );
        let few = Some(MIN_MAX_PIXELS - 1);
        assert_eq!(
            field(LocalizeOptions {
                max_pixels: few,
                ..d
            }),
            "max_pixels"
        );
        let far = MAX_PROJECTED_RADIUS_CELLS + 1;
        let o = LocalizeOptions {
            projected_radius_cells: far,
            ..d
        };
        assert_eq!(field(o), "projected_radius_cells");
        let o = LocalizeOptions {
            match_cauchy_px: -1.0,
            ..d
        };
        assert_eq!(field(o), "match_cauchy_px");
        let o = LocalizeOptions {
            min_confidence: 1.5,
            ..d
        };
        assert_eq!(field(o), "min_confidence");
        let o = LocalizeOptions {
            num_threads: Some(0),
            ..d
        };
        assert_eq!(field(o), "num_threads");
        let message = field_message(LocalizeOptions { hypotheses: 0, ..d });
        assert_eq!(
            message,
            format!("hypotheses: must be an int in [1, {MAX_HYPOTHESES}], got 0")
        );
        assert!(FIELDS.iter().all(|f| expected(f) != "not an option"));
    }

    fn field_message(o: LocalizeOptions) -> String {
        o.validate().unwrap_err().to_string()
    }
}
