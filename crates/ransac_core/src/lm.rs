//! Levenberg–Marquardt on the reprojection error over SE(3): residuals, their Jacobian,
//! and the damped Gauss–Newton loop that [`mod@crate::refine`] runs on each round's targets.

use nalgebra::{Isometry3, Matrix2x6, Matrix3, Matrix6, Vector2, Vector3, Vector6};

use crate::Intrinsics;
use crate::score::Projector;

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

/// [`residual_jacobian`] with `cam_from_world`'s rotation as a matrix, for a caller that
/// evaluates many points at one pose and converts the quaternion once.
#[inline]
pub fn residual_jacobian_rt(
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

/// ρ(e²) of a squared residual e² (px² for a reprojection error; `cauchy_px` in the
/// residual's unit): e² itself for `cauchy_px` = 0, else the Cauchy loss c² ln(1 + e²/c²)
/// with c = `cauchy_px`.
pub fn loss(e2: f64, cauchy_px: f64) -> f64 {
    if cauchy_px > 0.0 {
        let c2 = cauchy_px * cauchy_px;
        c2 * (e2 / c2).ln_1p()
    } else {
        e2
    }
}

/// dρ/d(e²) of [`loss`]: each residual's weight in the reweighted normal equations.
pub fn loss_weight(e2: f64, cauchy_px: f64) -> f64 {
    if cauchy_px > 0.0 {
        1.0 / (1.0 + e2 / (cauchy_px * cauchy_px))
    } else {
        1.0
    }
}

/// Σ [`loss`] of the reprojection errors of `points` (world) against `pixels` under `k` and
/// `pose` (`cam_from_world`).
pub fn cost(
    k: &Intrinsics,
    pose: &Isometry3<f64>,
    points: &[[f64; 3]],
    pixels: &[[f64; 2]],
    cauchy_px: f64,
) -> f64 {
    let projector = Projector::new(k, pose);
    // A point that crosses behind the camera costs as much as a far miss.
    points
        .iter()
        .zip(pixels)
        .map(|(x, px)| loss(projector.error2(x, px).min(1e12), cauchy_px))
        .sum()
}

/// Up to `iterations` of Levenberg–Marquardt on Σ ρ(|project(pose · x_i) − pixel_i|²) from
/// `init`, ρ as `loss` computes it: the squared error for `cauchy_px` = 0, else the Cauchy loss of
/// scale `cauchy_px` (px), fitted by reweighting each residual with dρ/d(e²) at the
/// iteration's pose.
pub fn levenberg_marquardt(
    k: &Intrinsics,
    init: &Isometry3<f64>,
    points: &[[f64; 3]],
    pixels: &[[f64; 2]],
    iterations: usize,
    cauchy_px: f64,
) -> Isometry3<f64> {
    let mut pose = *init;
    let mut current = cost(k, &pose, points, pixels, cauchy_px);
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        let rotation = *pose.rotation.to_rotation_matrix().matrix();
        let translation = pose.translation.vector;
        let mut jtj = Matrix6::zeros();
        let mut jtr = Vector6::zeros();
        for (x, px) in points.iter().zip(pixels) {
            if let Some((r, j)) = residual_jacobian_rt(k, &rotation, &translation, x, px) {
                let w = loss_weight(r.norm_squared(), cauchy_px);
                let jt = j.transpose() * w;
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
            let next = cost(k, &candidate, points, pixels, cauchy_px);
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

#[cfg(test)]
mod tests {
    use super::*;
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

    /// 50 points in front of `truth` and their exact pixels.
    fn exact_problem(truth: &Isometry3<f64>) -> (Vec<[f64; 3]>, Vec<[f64; 2]>) {
        let k = k_skewed();
        let points: Vec<[f64; 3]> = (0..50)
            .map(|i| {
                let a = i as f64;
                [(a * 0.37).sin(), (a * 0.91).cos(), (a * 0.13).sin() * 0.5]
            })
            .collect();
        let pixels = points
            .iter()
            .map(|x| {
                let uv = k.project(&(truth * Point3::from(*x))).unwrap();
                [uv.x, uv.y]
            })
            .collect();
        (points, pixels)
    }

    fn start_near(truth: &Isometry3<f64>) -> Isometry3<f64> {
        Isometry3::new(
            Vector3::new(0.05, -0.05, 0.1),
            Vector3::new(0.03, -0.02, 0.04),
        ) * truth
    }

    #[test]
    fn lm_recovers_the_pose_from_exact_correspondences() {
        let truth = Isometry3::new(Vector3::new(0.2, 0.1, 3.0), Vector3::new(-0.1, 0.3, 0.05));
        let (points, pixels) = exact_problem(&truth);
        for cauchy_px in [0.0, 1.0] {
            let found = levenberg_marquardt(
                &k_skewed(),
                &start_near(&truth),
                &points,
                &pixels,
                20,
                cauchy_px,
            );
            assert!(pose_change(&found, &truth) < 1e-9, "cauchy_px {cauchy_px}");
        }
    }

    #[test]
    fn cauchy_loss_discounts_a_biased_minority() {
        // A fifth of the pixels shifted by 6 px the same way: the squared fit moves
        // toward them, the Cauchy fit (c = 1 px) barely.
        let truth = Isometry3::new(Vector3::new(0.2, 0.1, 3.0), Vector3::new(-0.1, 0.3, 0.05));
        let (points, mut pixels) = exact_problem(&truth);
        for px in pixels.iter_mut().step_by(5) {
            px[0] += 6.0;
        }
        let fit = |cauchy_px| {
            let found = levenberg_marquardt(
                &k_skewed(),
                &start_near(&truth),
                &points,
                &pixels,
                50,
                cauchy_px,
            );
            pose_change(&found, &truth)
        };
        let (squared, cauchy) = (fit(0.0), fit(1.0));
        assert!(
            cauchy < squared / 10.0,
            "cauchy {cauchy:e}, squared {squared:e}"
        );
    }
}
