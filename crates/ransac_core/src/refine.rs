//! Refinement of one pose: rounds of {select each inlier's 3D target, a few
//! Levenberg–Marquardt iterations ([`crate::lm`])}, and [`refine()`], the entry point that
//! refines a caller's pose on its own.

use std::time::Instant;

use nalgebra::{Isometry3, Vector3};

use crate::estimate::{Estimate, in_pool, ms_since, orthonormalized};
use crate::lm::{levenberg_marquardt, pose_change};
use crate::options::validate_threads;
use crate::score::{PackedScene, Projector, exp_clamped};
use crate::{Correspondences, Intrinsics, MAX_CANDIDATES, RansacError, RefineOptions};

/// Refinement stops once a round moves the pose by less than this (rad and scene units).
pub const POSE_CHANGE_TOLERANCE: f64 = 1e-4;
/// LM iterations per round of {select targets, LM}: the targets change every round, so
/// converging each round's fit wastes work; 2 iterations are as accurate as 4 and faster,
/// 1 loses accuracy (docs/measurements-rust.md).
const ROUND_LM_ITERATIONS: usize = 2;
/// Refinement fits the pixels whose best candidate reprojects within this many τ.
///
/// The best candidate is chosen at the current pose, so a pose that is off selects the
/// pixels that agree with it, and those just beyond τ are the ones that would pull it
/// back; a wider gate admits more outliers (the gates compared: docs/measurements-rust.md).
const REFINE_GATE: f64 = 2.0;

/// Refines `cam_from_world` on its own, as [`crate::ransac()`] refines its winner (see
/// [`refine_pose`]); `num_threads` as [`crate::RansacOptions::num_threads`].
pub fn refine(
    corr: &Correspondences,
    k: &Intrinsics,
    cam_from_world: &Isometry3<f64>,
    options: &RefineOptions,
    num_threads: Option<usize>,
) -> Result<Estimate, RansacError> {
    options.validate()?;
    validate_threads(num_threads)?;
    let start = Instant::now();
    let mut estimate = in_pool(num_threads, || {
        let packed = PackedScene::new(corr);
        let refined = refine_pose(corr, &packed, k, cam_from_world, options);
        let rounds = refined.as_ref().map_or(0, |r| r.rounds);
        let pose = refined.map(|r| orthonormalized(&r.cam_from_world));
        let mut estimate = Estimate::at(corr, k, pose, options.threshold_px);
        estimate.stats.refine_iterations = rounds;
        estimate
    })?;
    estimate.stats.time_ms = ms_since(start);
    estimate.stats.refine_ms = estimate.stats.time_ms;
    Ok(estimate)
}

/// The outcome of [`refine_pose`].
#[derive(Debug, Clone)]
pub struct Refined {
    /// The refined world → camera pose.
    pub cam_from_world: Isometry3<f64>,
    /// Rounds of {select inliers, LM} run.
    pub rounds: usize,
}

/// What each inlier pixel is matched to in a round.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// The mean of its candidates: unbiased by the current pose, so it pulls a rough pose
    /// into the right basin.
    Centroid,
    /// The candidates averaged with weights exp(−(e_k² − e_min²) / 2σ²).
    Soft(f64),
    /// The best candidate (the paper's rule).
    Best,
}

/// Rounds of {inliers = pixels whose best candidate reprojects within τ; LM from the
/// current pose on one 3D target per inlier} until a round moves the pose by less than
/// [`POSE_CHANGE_TOLERANCE`] or `refine_iters` rounds have run. `None` when `init` has
/// fewer than four inliers.
///
/// The targets are averages, not the candidates the score takes the minimum over, so a
/// round can leave the pose worse than it found it: candidates far apart put the centroid
/// far from every candidate, and an exact pose is fitted away from its inliers. The
/// refined pose is therefore kept only when its soft score (that of the hypotheses) is no
/// worse than that of `init`, and `init` is returned when a round loses the inliers.
///
/// With `soft_px = 0` the target is the best candidate, as in the paper. That rule drifts:
/// from the true pose, re-selecting the best candidates and refitting walks away
/// (docs/measurements-rust.md), because the min over candidates makes the cost nearly flat
/// around the truth. The default therefore spends up to a
/// quarter of the rounds matching inliers to their candidates' centroid, then matches
/// them to a soft (σ = `soft_px`) average of their candidates.
pub fn refine_pose(
    corr: &Correspondences,
    packed: &PackedScene,
    k: &Intrinsics,
    init: &Isometry3<f64>,
    options: &RefineOptions,
) -> Option<Refined> {
    refine_pose_after(corr, packed, k, init, options, options.refine_iters / 4)
}

/// [`refine_pose`] with at most `centroid_rounds` centroid rounds: none for a start that
/// [`coarse_refine`] has already pulled into its basin: as accurate, and faster
/// (docs/measurements-rust.md).
pub(crate) fn refine_pose_after(
    corr: &Correspondences,
    packed: &PackedScene,
    k: &Intrinsics,
    init: &Isometry3<f64>,
    options: &RefineOptions,
    centroid_rounds: usize,
) -> Option<Refined> {
    let mut pose = *init;
    let mut rounds = 0;
    let mut stages = Vec::with_capacity(2);
    if options.soft_px > 0.0 {
        if corr.q() > 1 && centroid_rounds > 0 {
            stages.push((Target::Centroid, centroid_rounds));
        }
        stages.push((Target::Soft(options.soft_px), options.refine_iters));
    } else {
        stages.push((Target::Best, options.refine_iters));
    }
    let mut points = Vec::with_capacity(corr.len());
    let mut pixels = Vec::with_capacity(corr.len());
    'stages: for (target, max_rounds) in stages {
        let mut stage_rounds = 0;
        while stage_rounds < max_rounds && rounds < options.refine_iters {
            select_targets(
                corr,
                packed,
                k,
                &pose,
                options.threshold_px * REFINE_GATE,
                target,
                &mut points,
                &mut pixels,
            );
            if points.len() < 4 {
                if rounds == 0 {
                    return None;
                }
                pose = *init;
                break 'stages;
            }
            let next = levenberg_marquardt(
                k,
                &pose,
                &points,
                &pixels,
                ROUND_LM_ITERATIONS,
                options.cauchy_px,
            );
            let change = pose_change(&pose, &next);
            pose = next;
            rounds += 1;
            stage_rounds += 1;
            if change < POSE_CHANGE_TOLERANCE {
                break;
            }
        }
    }
    let tau = options.threshold_px;
    if packed.pose_score(k, &pose, tau) > packed.pose_score(k, init, tau) {
        pose = *init;
    }
    Some(Refined {
        cam_from_world: pose,
        rounds,
    })
}

/// A few rounds matched to candidate centroids: cheap, and it pulls a rough hypothesis
/// into its basin, so that competing hypotheses can be compared after it. Returns the
/// polished pose and its soft score, or `init` and its score when polishing made the
/// score worse (see [`refine_pose`]).
pub(crate) fn coarse_refine(
    corr: &Correspondences,
    packed: &PackedScene,
    k: &Intrinsics,
    init: &Isometry3<f64>,
    threshold_px: f64,
    rounds: usize,
) -> (f64, Isometry3<f64>) {
    let (mut points, mut pixels) = (Vec::new(), Vec::new());
    let mut pose = *init;
    for _ in 0..rounds {
        select_targets(
            corr,
            packed,
            k,
            &pose,
            threshold_px,
            Target::Centroid,
            &mut points,
            &mut pixels,
        );
        if points.len() < 4 {
            break;
        }
        // Squared errors: a hypothesis' polish pulls it into its basin, where every
        // pixel near the gate should count.
        pose = levenberg_marquardt(k, &pose, &points, &pixels, ROUND_LM_ITERATIONS, 0.0);
    }
    let polished = packed.pose_score(k, &pose, threshold_px);
    let start = packed.pose_score(k, init, threshold_px);
    if polished <= start {
        (polished, pose)
    } else {
        (start, *init)
    }
}

#[allow(clippy::too_many_arguments)] // internal; the buffers are reused across rounds
fn select_targets(
    corr: &Correspondences,
    packed: &PackedScene,
    k: &Intrinsics,
    pose: &Isometry3<f64>,
    threshold_px: f64,
    target: Target,
    points: &mut Vec<[f64; 3]>,
    pixels: &mut Vec<[f64; 2]>,
) {
    let projector = Projector::new(k, pose);
    let tau2 = threshold_px * threshold_px;
    // The f32 screen keeps every pixel that can be an inlier in exact f64 arithmetic.
    let screen = (tau2 * (1.0 + 1e-3) + 1e-2) as f32;
    points.clear();
    pixels.clear();
    // After the screen this is little work, so it runs on this thread: a parallel join per
    // round costs more than it saves, and on a shared host it can stall on a descheduled
    // worker (docs/measurements-rust.md).
    let mut e2s = [0.0; MAX_CANDIDATES];
    for (i, &screened) in packed.min_errors2(k, pose).iter().enumerate() {
        if screened >= screen {
            continue;
        }
        let pixel = corr.pixel(i);
        let cands = corr.candidates(i);
        let (mut e2_min, mut slot) = (f64::INFINITY, 0);
        for (s, x) in cands.iter().enumerate() {
            e2s[s] = projector.error2(x, &pixel);
            if e2s[s] < e2_min {
                (e2_min, slot) = (e2s[s], s);
            }
        }
        if e2_min >= tau2 {
            continue;
        }
        let point = match target {
            Target::Best => cands[slot],
            Target::Centroid => {
                let sum: Vector3<f64> = cands.iter().map(|c| Vector3::from(*c)).sum();
                (sum / cands.len() as f64).into()
            }
            Target::Soft(sigma) => {
                let (mut sum, mut total) = (Vector3::zeros(), 0.0);
                // Weights below e^-30 change nothing; skipping them saves the exp.
                let cutoff = e2_min + 60.0 * sigma * sigma;
                for (x, e2) in cands.iter().zip(&e2s) {
                    if *e2 < cutoff {
                        // The scores' f32 exp: libm's is slow here (a large share of a
                        // round, docs/measurements-rust.md), and a weight needs nowhere
                        // near its last bit.
                        let w = exp_clamped((-(e2 - e2_min) / (2.0 * sigma * sigma)) as f32);
                        let w = f64::from(w);
                        sum += Vector3::from(*x) * w;
                        total += w;
                    }
                }
                (sum / total).into()
            }
        };
        points.push(point);
        pixels.push(pixel);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::synthetic_case;

    #[test]
    fn refinement_from_a_perturbed_pose_returns_to_the_truth() {
        let (problem, corr, k) = synthetic_case(3);
        let truth = problem.cam_from_world;
        let start = Isometry3::new(
            Vector3::new(0.03, -0.02, 0.04),
            Vector3::new(0.01, 0.015, -0.01),
        ) * truth;
        let packed = PackedScene::new(&corr);
        let refined = refine_pose(&corr, &packed, &k, &start, &RefineOptions::default()).unwrap();
        let angle = refined.cam_from_world.rotation.angle_to(&truth.rotation);
        let centre = |p: &Isometry3<f64>| p.inverse().translation.vector;
        let shift = (centre(&refined.cam_from_world) - centre(&truth)).norm();
        assert!(
            angle < 0.2f64.to_radians() && shift < 0.01,
            "{angle} rad, {shift} m"
        );
        assert!(refined.rounds < RefineOptions::default().refine_iters);
    }
}
