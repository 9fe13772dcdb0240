//! What [`crate::ransac()`] and [`crate::refine()`] return: the pose, its inliers and the
//! counters of the run.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use nalgebra::Isometry3;
use rayon::ThreadPool;

use crate::score::{best_candidates, exact_score};
use crate::{Correspondences, Intrinsics, RansacError};

/// Counters of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stats {
    /// Hypotheses that passed the 4-point check and were scored.
    pub hypotheses_scored: usize,
    /// Hypotheses given up after `max_sample_tries` failing minimal sets.
    pub hypotheses_failed: usize,
    /// Minimal sets drawn in all.
    pub samples_drawn: usize,
    /// Minimal sets rejected (no P3P solution, or a point off by τ or behind the camera).
    pub samples_rejected: usize,
    /// Refinement rounds run.
    pub refine_iterations: usize,
    /// Wall time of the call in milliseconds.
    pub time_ms: f64,
    /// Of which: drawing minimal sets and solving P3P.
    pub sample_ms: f64,
    /// Scoring the hypotheses.
    pub score_ms: f64,
    /// Polishing the leading hypotheses (local optimisation).
    pub polish_ms: f64,
    /// Refining the winner.
    pub refine_ms: f64,
}

/// `[("field", stats.field), …]`: each field is named once, so its key cannot drift from it.
macro_rules! by_name {
    ($stats:expr, $($field:ident),+) => {
        [$((stringify!($field), $stats.$field)),+]
    };
}

impl Stats {
    /// The counters by name: the one list the bindings publish (Python's `stats` keys).
    pub fn counts(&self) -> [(&'static str, usize); 5] {
        by_name!(
            self,
            hypotheses_scored,
            hypotheses_failed,
            samples_drawn,
            samples_rejected,
            refine_iterations
        )
    }

    /// The wall times in milliseconds by name, the call's total first.
    pub fn times_ms(&self) -> [(&'static str, f64); 5] {
        by_name!(self, time_ms, sample_ms, score_ms, polish_ms, refine_ms)
    }
}

pub(crate) fn ms_since(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1e3
}

/// A pose estimate. `cam_from_world` is `None` when no pose has four inliers.
#[derive(Debug, Clone)]
pub struct Estimate {
    /// world → camera, or `None` when no pose has four inliers.
    pub cam_from_world: Option<Isometry3<f64>>,
    /// Per input row: the best candidate reprojects within τ (all false without a pose).
    pub inliers: Vec<bool>,
    /// True entries of `inliers`.
    pub n_inliers: usize,
    /// Σ sigmoid(0.5 (e_j − τ)) at the returned pose (f64); NaN without a pose.
    pub score: f64,
    /// Per input row: the slot of the best candidate at the returned pose, or −1.
    pub best_candidate: Vec<i64>,
    /// Counters of the run.
    pub stats: Stats,
}

impl Estimate {
    /// The estimate at `pose` (inliers, score), or the empty one.
    pub(crate) fn at(
        corr: &Correspondences,
        k: &Intrinsics,
        pose: Option<Isometry3<f64>>,
        tau: f64,
    ) -> Self {
        let mut inliers = vec![false; corr.n_rows()];
        let mut best_candidate = vec![-1; corr.n_rows()];
        let (mut n_inliers, mut score) = (0, f64::NAN);
        if let Some(pose) = pose {
            let best = best_candidates(corr, k, &pose);
            for (i, &(e2, slot)) in best.iter().enumerate() {
                best_candidate[corr.row(i)] = slot as i64;
                if e2 < tau * tau {
                    inliers[corr.row(i)] = true;
                    n_inliers += 1;
                }
            }
            score = exact_score(&best, tau);
        }
        let found = n_inliers >= 4;
        if !found {
            inliers.fill(false);
            n_inliers = 0;
            score = f64::NAN;
        }
        Self {
            cam_from_world: pose.filter(|_| found),
            inliers,
            n_inliers,
            score,
            best_candidate,
            stats: Stats::default(),
        }
    }
}

/// Runs `f` on the pool of `num_threads` threads, or on the global pool. A pool is built
/// on the first call for its thread count and kept: building one per call (thread start
/// and join) cost about as much as a query's refinement step.
pub fn in_pool<T: Send>(
    num_threads: Option<usize>,
    f: impl FnOnce() -> T + Send,
) -> Result<T, RansacError> {
    let Some(n) = num_threads else {
        return Ok(f());
    };
    static POOLS: OnceLock<Mutex<HashMap<usize, Arc<ThreadPool>>>> = OnceLock::new();
    let pool = {
        // A panic elsewhere while the lock was held leaves the map itself intact.
        let mut pools = POOLS
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        match pools.get(&n) {
            Some(pool) => Arc::clone(pool),
            None => {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| {
                        RansacError::invalid(
                            "num_threads",
                            format!("cannot start a thread pool: {e}"),
                        )
                    })?;
                Arc::clone(pools.entry(n).or_insert(Arc::new(pool)))
            }
        }
    };
    Ok(pool.install(f))
}

/// `pose` with its rotation quaternion renormalised (LM and P3P leave it off by rounding).
pub(crate) fn orthonormalized(pose: &Isometry3<f64>) -> Isometry3<f64> {
    let mut pose = *pose;
    pose.rotation.renormalize();
    pose
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_named_stats_are_every_field() {
        let stats = Stats::default();
        let debug = format!("{stats:?}");
        let names: Vec<&str> = stats
            .counts()
            .iter()
            .map(|(n, _)| *n)
            .chain(stats.times_ms().iter().map(|(n, _)| *n))
            .collect();
        // Every field of the struct is published under its own name, once.
        assert_eq!(debug.matches(": ").count(), names.len());
        for name in names {
            assert!(debug.contains(&format!("{name}: ")), "{name}");
        }
    }
}
