//! Fixtures shared by the unit tests of several modules.

use nalgebra::Matrix3;

use crate::synthetic::{SyntheticOptions, SyntheticProblem, synthetic_problem};
use crate::{Correspondences, Intrinsics};

/// The intrinsics of a 640 × 480 camera with f = 525 px, as in the synthetic room.
pub(crate) fn k_525() -> Matrix3<f64> {
    Matrix3::new(525.0, 0.0, 320.0, 0.0, 525.0, 240.0, 0.0, 0.0, 1.0)
}

/// The synthetic problem of `seed` (other options default), its correspondences and its
/// intrinsics.
pub(crate) fn synthetic_case(seed: u64) -> (SyntheticProblem, Correspondences, Intrinsics) {
    let problem = synthetic_problem(&SyntheticOptions {
        seed,
        ..Default::default()
    })
    .unwrap();
    let corr = problem.correspondences().unwrap();
    let k = problem.intrinsics();
    (problem, corr, k)
}
