//! Options of [`crate::refine()`] and [`crate::ransac()`], their defaults and their bounds:
//! the one place every binding (Python, C) reads them from.

use serde::Serialize;

use crate::RansacError;

/// Most hypotheses accepted.
pub const MAX_HYPOTHESES: usize = 1 << 20;
/// Most minimal sets per hypothesis accepted.
pub const MAX_SAMPLE_TRIES: usize = 1 << 20;
/// Most worker threads accepted.
pub const MAX_THREADS: usize = 1024;
/// Most refinement rounds accepted.
pub const MAX_REFINE_ITERS: usize = 10_000;

/// Options of [`crate::refine()`], and the refinement part of [`RansacOptions`]. Serialized
/// under these field names, those of `srcloc.pnp`'s keyword arguments.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RefineOptions {
    /// τ in pixels: a pixel is an inlier when its best candidate reprojects closer than
    /// this. RANSAC uses the same τ for its 4-point check and its score.
    pub threshold_px: f64,
    /// Most rounds of {select inliers, LM} (0: no refinement).
    pub refine_iters: usize,
    /// σ in pixels of the soft candidate average each inlier is matched to; 0 matches
    /// it to its best candidate (see [`crate::refine::refine_pose`]).
    pub soft_px: f64,
    /// Scale c in pixels of a Cauchy loss c² ln(1 + e²/c²) on each inlier's reprojection
    /// error e in the Levenberg–Marquardt fits; 0 fits the squared errors. A small c lets
    /// the inliers near the gate, whose targets are the least sure, pull the pose less.
    pub cauchy_px: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            threshold_px: 10.0,
            refine_iters: 20,
            soft_px: 10.0,
            cauchy_px: 0.0,
        }
    }
}

impl RefineOptions {
    /// Checks every option; the error names the first bad one.
    pub fn validate(&self) -> Result<(), RansacError> {
        in_range("refine_iters", self.refine_iters, 0, MAX_REFINE_ITERS)?;
        if !(self.threshold_px.is_finite() && self.threshold_px > 0.0) {
            return Err(RansacError::invalid(
                "threshold_px",
                format!("must be a finite number > 0, got {}", self.threshold_px),
            ));
        }
        for (name, value) in [("soft_px", self.soft_px), ("cauchy_px", self.cauchy_px)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(RansacError::invalid(
                    name,
                    format!("must be a finite number >= 0, got {value}"),
                ));
            }
        }
        Ok(())
    }
}

/// Options of [`crate::ransac()`]; serialized flat (the refinement's fields beside the
/// others), as `srcloc.pnp.ransac` takes them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RansacOptions {
    /// h: minimal sets that pass the 4-point check and get scored.
    pub hypotheses: usize,
    /// Seed of the hypothesis streams; the result is identical for a seed whatever the
    /// thread count.
    pub seed: u64,
    /// Minimal sets drawn per hypothesis before it is given up: most hypotheses at a low
    /// inlier ratio are given up, and more tries cost time without adding accuracy
    /// (docs/measurements-rust.md).
    pub max_sample_tries: usize,
    /// Leading hypotheses polished and re-scored before the winner is refined (0 or 1:
    /// the best raw score wins, as in the paper).
    pub local_optimization: usize,
    /// Threads of a local pool; `None` runs on rayon's global pool.
    pub num_threads: Option<usize>,
    /// τ for the 4-point check, the score and the inlier set, and the refinement of the
    /// winner (`refine.refine_iters == 0`: none).
    #[serde(flatten)]
    pub refine: RefineOptions,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            hypotheses: 256,
            seed: 0,
            max_sample_tries: 30,
            local_optimization: 4,
            num_threads: None,
            refine: RefineOptions::default(),
        }
    }
}

impl RansacOptions {
    /// Checks every option; the error names the first bad one.
    pub fn validate(&self) -> Result<(), RansacError> {
        // Upper bounds keep a typo from allocating or spinning without end.
        in_range("hypotheses", self.hypotheses, 1, MAX_HYPOTHESES)?;
        in_range(
            "max_sample_tries",
            self.max_sample_tries,
            1,
            MAX_SAMPLE_TRIES,
        )?;
        validate_threads(self.num_threads)?;
        self.refine.validate()
    }

    /// τ in pixels (that of [`RefineOptions::threshold_px`]).
    pub fn threshold_px(&self) -> f64 {
        self.refine.threshold_px
    }
}

/// Checks a thread count (`None`: the global pool).
pub fn validate_threads(num_threads: Option<usize>) -> Result<(), RansacError> {
    match num_threads {
        Some(n) => in_range("num_threads", n, 1, MAX_THREADS),
        None => Ok(()),
    }
}

fn in_range(arg: &'static str, value: usize, min: usize, max: usize) -> Result<(), RansacError> {
    if value < min || value > max {
        return Err(RansacError::invalid(
            arg,
            format!("must be in {min}..={max}, got {value}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_options_by_name() {
        let arg = |o: RansacOptions| match o.validate().unwrap_err() {
            RansacError::InvalidInput { arg, .. } => arg,
        };
        let d = RansacOptions::default();
        let refine = |r: RefineOptions| RansacOptions { refine: r, ..d };
        let dr = d.refine;
        assert_eq!(arg(RansacOptions { hypotheses: 0, ..d }), "hypotheses");
        assert_eq!(
            arg(refine(RefineOptions {
                threshold_px: 0.0,
                ..dr
            })),
            "threshold_px"
        );
        assert_eq!(
            arg(refine(RefineOptions {
                threshold_px: f64::NAN,
                ..dr
            })),
            "threshold_px"
        );
        assert_eq!(
            arg(RansacOptions {
                num_threads: Some(0),
                ..d
            }),
            "num_threads"
        );
        assert_eq!(
            arg(RansacOptions {
                max_sample_tries: 0,
                ..d
            }),
            "max_sample_tries"
        );
        assert_eq!(
            arg(RansacOptions {
                hypotheses: MAX_HYPOTHESES + 1,
                ..d
            }),
            "hypotheses"
        );
        assert_eq!(
            arg(RansacOptions {
                num_threads: Some(MAX_THREADS + 1),
                ..d
            }),
            "num_threads"
        );
        assert_eq!(
            arg(refine(RefineOptions {
                refine_iters: MAX_REFINE_ITERS + 1,
                ..dr
            })),
            "refine_iters"
        );
        assert_eq!(
            arg(refine(RefineOptions {
                soft_px: -1.0,
                ..dr
            })),
            "soft_px"
        );
        assert_eq!(
            arg(refine(RefineOptions {
                cauchy_px: f64::NAN,
                ..dr
            })),
            "cauchy_px"
        );
    }
}
