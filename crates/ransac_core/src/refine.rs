//! Inlier re-selection + Levenberg–Marquardt on the reprojection error over SE(3).

use nalgebra::{Isometry3, Matrix2x6, Matrix3, Matrix6, Vector2, Vector3, Vector6};

use crate::score::{PackedScene, Projector, exp_clamped};
use crate::{Correspondences, Intrinsics, MAX_CANDIDATES, RansacError};

/// Refinement stops once a round moves the pose by less than this (rad and scene units).
pub const POSE_CHANGE_TOLERANCE: f64 = 1e-4;
/// LM iterations per round of {select targets, LM}: the targets change every round, so
/// converging each round's fit wastes work. Measured on 200 synthetic problems (2 threads):
/// 2 iterations give the accuracy of 4 (75.5 % within 2 cm / 0.5°) ~0.7 ms sooner; 1 needs
/// more rounds and loses accuracy (75.0 %, 95.5 % within 5 cm / 1.5° against 97 %).
const ROUND_LM_ITERATIONS: usize = 2;
/// Refinement fits the pixels whose best candidate reprojects within this many τ.
///
/// The best candidate is chosen at the current pose, so a pose that is off selects the
/// pixels that agree with it, and those just beyond τ are the ones that would pull it
/// back. Measured on 200 [`crate::synthetic`] problems (30 % inliers, q = 10): a gate of
/// 1 τ puts 61 % within 2 cm / 0.5°, 1.5 τ 70 %, 2 τ 74 %, 3 τ 72 % (more outliers).
const REFINE_GATE: f64 = 2.0;

/// Options of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// τ: a pixel is an inlier when its best candidate reprojects closer than this.
    pub threshold_px: f64,
    /// Most rounds of {select inliers, LM}.
    pub refine_iters: usize,
    /// σ in pixels of the soft candidate average each inlier is matched to; 0 matches
    /// it to its best candidate (see [`refine_pose`]).
    pub soft_px: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            threshold_px: 10.0,
            refine_iters: 20,
            soft_px: 10.0,
        }
    }
}

/// Most refinement rounds accepted.
pub const MAX_REFINE_ITERS: usize = 10_000;

impl RefineOptions {
    /// Checks every option; the error names the first bad one.
    pub fn validate(&self) -> Result<(), RansacError> {
        crate::ransac::in_range("refine_iters", self.refine_iters, 0, MAX_REFINE_ITERS)?;
        if !(self.threshold_px.is_finite() && self.threshold_px > 0.0) {
            return Err(RansacError::invalid(
                "threshold_px",
                format!("must be a finite number > 0, got {}", self.threshold_px),
            ));
        }
        if !(self.soft_px.is_finite() && self.soft_px >= 0.0) {
            return Err(RansacError::invalid(
                "soft_px",
                format!("must be a finite number >= 0, got {}", self.soft_px),
            ));
        }
        Ok(())
    }
}

/// Residual `project(cam_from_world · x) − pixel` and its Jacobian with respect to a left
/// perturbation `exp(δ) · cam_from_world`, δ = (ω, v): `x_cam ↦ R(ω) x_cam + v`.
/// `None` for a point behind the camera.
pub fn residual_jacobian(
    k: &Intrinsics,
    cam_from_world: &Isometry3<f64>,
    x_world: &[f64; 3],
    pixel: &[f64; 2],
) -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let rotation = *cam_from_world.rotation.to_rotation_matrix().matrix();
    residual_jacobian_rt(
        k,
        &rotation,
        &cam_from_world.translation.vector,
        x_world,
        pixel,
    )
}

#[inline]
fn residual_jacobian_rt(
    k: &Intrinsics,
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    x_world: &[f64; 3],
    pixel: &[f64; 2],
) -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let p = rotation * Vector3::from(*x_world) + translation;
    if p.z <= 0.0 {
        return None;
    }
    let (fx, s, cx, fy, cy) = (
        k.k[(0, 0)],
        k.k[(0, 1)],
        k.k[(0, 2)],
        k.k[(1, 1)],
        k.k[(1, 2)],
    );
    let iz = 1.0 / p.z;
    let residual = Vector2::new(
        (fx * p.x + s * p.y) * iz + cx - pixel[0],
        fy * p.y * iz + cy - pixel[1],
    );
    // ∂(u, v)/∂p_cam, then ∂p_cam/∂ω = −[p]×, ∂p_cam/∂v = I.
    let du = [fx * iz, s * iz, -(fx * p.x + s * p.y) * iz * iz];
    let dv = [0.0, fy * iz, -fy * p.y * iz * iz];
    let row = |d: [f64; 3]| {
        [
            d[2] * p.y - d[1] * p.z,
            d[0] * p.z - d[2] * p.x,
            d[1] * p.x - d[0] * p.y,
            d[0],
            d[1],
            d[2],
        ]
    };
    let (ru, rv) = (row(du), row(dv));
    let jacobian = Matrix2x6::from_row_slice(&[
        ru[0], ru[1], ru[2], ru[3], ru[4], ru[5], rv[0], rv[1], rv[2], rv[3], rv[4], rv[5],
    ]);
    Some((residual, jacobian))
}

/// `exp(δ) · pose` with δ = (ω, v) as in [`residual_jacobian`].
pub fn perturb(pose: &Isometry3<f64>, delta: &Vector6<f64>) -> Isometry3<f64> {
    let omega = Vector3::new(delta[0], delta[1], delta[2]);
    let v = Vector3::new(delta[3], delta[4], delta[5]);
    Isometry3::new(v, omega) * pose
}

fn cost(k: &Intrinsics, pose: &Isometry3<f64>, points: &[[f64; 3]], pixels: &[[f64; 2]]) -> f64 {
    let projector = Projector::new(k, pose);
    // A point that crosses behind the camera costs as much as a far miss.
    points
        .iter()
        .zip(pixels)
        .map(|(x, px)| projector.error2(x, px).min(1e12))
        .sum()
}

/// Up to `iterations` of Levenberg–Marquardt on Σ |project(pose · x_i) − pixel_i|² from
/// `init`.
pub fn levenberg_marquardt(
    k: &Intrinsics,
    init: &Isometry3<f64>,
    points: &[[f64; 3]],
    pixels: &[[f64; 2]],
    iterations: usize,
) -> Isometry3<f64> {
    let mut pose = *init;
    let mut current = cost(k, &pose, points, pixels);
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        let rotation = *pose.rotation.to_rotation_matrix().matrix();
        let translation = pose.translation.vector;
        let mut jtj = Matrix6::zeros();
        let mut jtr = Vector6::zeros();
        for (x, px) in points.iter().zip(pixels) {
            if let Some((r, j)) = residual_jacobian_rt(k, &rotation, &translation, x, px) {
                let jt = j.transpose();
                jtj += jt * j;
                jtr += jt * r;
            }
        }
        let mut step = None;
        for _ in 0..6 {
            let mut damped = jtj;
            for d in 0..6 {
                damped[(d, d)] += lambda * jtj[(d, d)].max(1e-9);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = -chol.solve(&jtr);
            let candidate = perturb(&pose, &delta);
            let next = cost(k, &candidate, points, pixels);
            if next < current {
                step = Some((candidate, next, delta.norm()));
                lambda = (lambda * 0.1).max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        let Some((candidate, next, norm)) = step else {
            break;
        };
        let decrease = (current - next) / current.max(f64::MIN_POSITIVE);
        pose = candidate;
        current = next;
        // Converged: further steps would move the pose by far less than the tolerance.
        if norm < 1e-9 || decrease < 1e-9 {
            break;
        }
    }
    pose
}

/// Rotation angle and translation distance between two poses.
pub fn pose_change(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let angle = a.rotation.angle_to(&b.rotation);
    let shift = (a.translation.vector - b.translation.vector).norm();
    angle.max(shift)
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
/// With `soft_px = 0` the target is the best candidate, as in the paper. Measured on
/// [`crate::synthetic`] problems that rule drifts: from the true pose, re-selecting the
/// best candidates and refitting walks away by 1–3 cm, because the min over candidates
/// makes the cost nearly flat around the truth. The default therefore spends up to a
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
/// [`coarse_refine`] has already pulled into its basin (measured on 200 synthetic problems:
/// the same accuracy, 75.5 % against 74.5 % within 2 cm / 0.5°, ~1 ms less).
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
            let next = levenberg_marquardt(k, &pose, &points, &pixels, ROUND_LM_ITERATIONS);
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
        pose = levenberg_marquardt(k, &pose, &points, &pixels, ROUND_LM_ITERATIONS);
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
    // After the screen this is ~10 µs of work, so it runs on this thread: a parallel join
    // per round costs more than it saves, and on a shared host it can stall on a
    // descheduled worker (measured: 2 threads twice as slow as 1).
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
                        // The scores' f32 exp: libm's was a fifth of a refinement
                        // round (perf), and a weight needs nowhere near its last bit.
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
    use crate::synthetic::{SyntheticOptions, synthetic_problem};
    use nalgebra::Point3;

    fn k_skewed() -> Intrinsics {
        Intrinsics::new(Matrix3::new(
            525.0, 0.7, 320.0, 0.0, 530.0, 240.0, 0.0, 0.0, 1.0,
        ))
        .unwrap()
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let k = k_skewed();
        let pose = Isometry3::new(Vector3::new(0.1, -0.3, 2.0), Vector3::new(0.2, -0.4, 0.1));
        let pixel = [300.0, 200.0];
        for x in [[0.3, 0.2, 1.0], [-1.0, 0.5, 2.5], [0.0, 0.0, 0.1]] {
            let (r0, j) = residual_jacobian(&k, &pose, &x, &pixel).unwrap();
            let h = 1e-6;
            for d in 0..6 {
                let mut delta = Vector6::zeros();
                delta[d] = h;
                let (rp, _) = residual_jacobian(&k, &perturb(&pose, &delta), &x, &pixel).unwrap();
                delta[d] = -h;
                let (rm, _) = residual_jacobian(&k, &perturb(&pose, &delta), &x, &pixel).unwrap();
                let numeric = (rp - rm) / (2.0 * h);
                let err = (numeric - j.column(d)).abs().max();
                let scale = j.column(d).abs().max().max(1.0);
                assert!(err < 1e-5 * scale, "column {d}: {err:e} (r0 = {r0:?})");
            }
        }
    }

    #[test]
    fn lm_recovers_the_pose_from_exact_correspondences() {
        let k = k_skewed();
        let truth = Isometry3::new(Vector3::new(0.2, 0.1, 3.0), Vector3::new(-0.1, 0.3, 0.05));
        let points: Vec<[f64; 3]> = (0..50)
            .map(|i| {
                let a = i as f64;
                [(a * 0.37).sin(), (a * 0.91).cos(), (a * 0.13).sin() * 0.5]
            })
            .collect();
        let pixels: Vec<[f64; 2]> = points
            .iter()
            .map(|x| {
                let uv = k.project(&(truth * Point3::from(*x))).unwrap();
                [uv.x, uv.y]
            })
            .collect();
        let start = Isometry3::new(
            Vector3::new(0.05, -0.05, 0.1),
            Vector3::new(0.03, -0.02, 0.04),
        ) * truth;
        let found = levenberg_marquardt(&k, &start, &points, &pixels, 10);
        assert!(pose_change(&found, &truth) < 1e-9);
    }

    #[test]
    fn refinement_from_a_perturbed_pose_returns_to_the_truth() {
        let problem = synthetic_problem(&SyntheticOptions {
            seed: 3,
            ..Default::default()
        })
        .unwrap();
        let corr = problem.correspondences().unwrap();
        let k = problem.intrinsics();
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
