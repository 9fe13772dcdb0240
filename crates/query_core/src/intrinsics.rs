//! The camera-model check (docs/design.md §1 step 7): the focal length and principal point
//! that the final matches themselves imply, fitted together with the pose, against the
//! user's `K`. A focal length 1.3× too large (an image resized, K kept) still gives a
//! RANSAC pose with many inliers near the image centre, and a confident wrong pose; the
//! matches far from the centre disagree with that `K` by tens of pixels, which this fit
//! reads.

use nalgebra::{Isometry3, Matrix3, Point3, SMatrix, SVector, Translation3, Vector6};
use ransac_core::Intrinsics;
use ransac_core::lm::{self, levenberg_marquardt, perturb, residual_jacobian_rt};
use ransac_core::score::Projector;

/// Fewest matches the fit needs; with fewer the check is skipped.
pub const MIN_MATCHES: usize = 50;
/// Most matches the fit uses (every k-th of more): its 9 parameters need far fewer, and
/// its time grows with them.
pub const MAX_MATCHES: usize = 500;
/// How many standard errors more matches within the gate the fitted model must explain than
/// K does before a disagreement counts ([`IntrinsicsFit::gain_z`]): many wrong matches can
/// pull a fit of 9 parameters astray without explaining more of them, and only a wrong K
/// leaves many right matches unexplained.
pub const MIN_GAIN_Z: f64 = 3.0;
/// The fitted focal length over K's beyond which (or below whose inverse) K is suspect.
pub const MAX_FOCAL_RATIO: f64 = 1.1;
/// The fitted principal point's distance from K's, as a fraction of the image diagonal,
/// beyond which K is suspect.
pub const MAX_PRINCIPAL_OFFSET: f64 = 0.05;
/// The search's step in focal length, and its steps each way: 0.51 to 1.95 times K's.
const SCAN_STEP: f64 = 1.1;
const SCAN_STEPS: usize = 7;
/// Pose-only Levenberg–Marquardt iterations at each scale of the search.
const SCAN_ITERATIONS: usize = 3;
/// The Cauchy scale of the search's pose fits, in units of the gate.
const SCAN_CAUCHY_GATES: f64 = 4.0;
/// The Cauchy scales of the 9-parameter fit after the search, in units of the gate, wide to
/// narrow: the wider one lets the matches that the search's scale left beyond the gate pull
/// the principal point before the narrow one discounts the wrong matches.
const CAUCHY_SCHEDULE_GATES: [f64; 2] = [2.0, 1.0];
/// Levenberg–Marquardt iterations at each scale.
const ITERATIONS_PER_SCALE: usize = 5;

/// What the matches say of the camera model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntrinsicsFit {
    /// The fitted focal length over K's (both focal lengths scale together).
    pub focal_ratio: f64,
    /// The fitted principal point minus K's, px.
    pub principal_offset_px: [f64; 2],
    /// McNemar's statistic of the two models' inliers (matches within the gate): with
    /// `gained` the matches within it under the fitted model only and `lost` those under K
    /// and the given pose only, (gained − lost) / √(gained + lost); 0 where both agree.
    pub gain_z: f64,
}

impl IntrinsicsFit {
    /// Whether the fit disagrees with K beyond [`MAX_FOCAL_RATIO`] or
    /// [`MAX_PRINCIPAL_OFFSET`] of the `image_diagonal_px`.
    pub fn suspect(&self, image_diagonal_px: f64) -> bool {
        let focal_off = self.focal_ratio.ln().abs() > MAX_FOCAL_RATIO.ln();
        let [dx, dy] = self.principal_offset_px;
        let off = focal_off || dx.hypot(dy) > MAX_PRINCIPAL_OFFSET * image_diagonal_px;
        off && self.gain_z >= MIN_GAIN_Z
    }
}

/// 9 parameters: the pose's left perturbation (6), the log of the focal scale, and the
/// principal point's shift (2).
type Params = SVector<f64, 9>;

/// The focal scale and principal point that, with a pose near `cam_from_world`, best
/// explain the matches of `points` (world, m) to `pixels` (px) under `k`'s skew and aspect.
/// Most matches may be wrong (views far from the mapping frames predict many wrong leaves),
/// so the fit starts as a search: for focal scales `SCAN_STEP`ⁱ, i = ±1 … ±`SCAN_STEPS`,
/// the pose alone is fitted (Levenberg–Marquardt on a Cauchy loss) from the previous
/// scale's pose moved along its axis by as much as the step moves the matches' median
/// depth, and the scale with most matches within `gate_px` wins (K's own if none beats
/// it); then all 9 parameters are fitted from there over `CAUCHY_SCHEDULE_GATES`. `None` with fewer than [`MIN_MATCHES`] matches.
pub fn fit_intrinsics(
    k: &Intrinsics,
    cam_from_world: &Isometry3<f64>,
    points: &[[f64; 3]],
    pixels: &[[f64; 2]],
    gate_px: f64,
) -> Option<IntrinsicsFit> {
    if points.len() < MIN_MATCHES || points.len() != pixels.len() {
        return None;
    }
    let every = points.len().div_ceil(MAX_MATCHES);
    let points: Vec<[f64; 3]> = points.iter().step_by(every).copied().collect();
    let pixels: Vec<[f64; 2]> = pixels.iter().step_by(every).copied().collect();
    let (points, pixels) = (points.as_slice(), pixels.as_slice());
    let given = Model {
        pose: *cam_from_world,
        log_scale: 0.0,
        shift: [0.0, 0.0],
    };
    let before = given.inlier_mask(k, points, pixels, gate_px);
    let mut best = (count(&before), given);
    // Two sweeps away from K's focal length, each scale's fit starting from its neighbour's
    // (a wrong focal length can put the pose tens of centimetres off, too far for one fit
    // from the given pose to reach).
    for sweep in [SCAN_STEP, 1.0 / SCAN_STEP] {
        let mut model = given;
        for _ in 0..SCAN_STEPS {
            // Under a focal length `sweep` times longer, the matches' pixels near the centre
            // stay where they are if the camera moves back by (sweep − 1) times their depth.
            let depth_m = median_depth_m(&model.pose, points)?;
            let back = Translation3::new(0.0, 0.0, (sweep - 1.0) * depth_m);
            model.pose = back * model.pose;
            model.log_scale += sweep.ln();
            let kk = model.intrinsics(k)?;
            let cauchy_px = SCAN_CAUCHY_GATES * gate_px;
            model.pose =
                levenberg_marquardt(&kk, &model.pose, points, pixels, SCAN_ITERATIONS, cauchy_px);
            let inliers = count(&model.inlier_mask(k, points, pixels, gate_px));
            if inliers > best.0 {
                best = (inliers, model);
            }
        }
    }
    let mut model = best.1;
    for cauchy_px in CAUCHY_SCHEDULE_GATES.map(|f| f * gate_px) {
        model = model.refined(k, points, pixels, cauchy_px);
    }
    // The refinement fits the loss, not the count: keep the search's model where it
    // explains more matches.
    let mut after = model.inlier_mask(k, points, pixels, gate_px);
    if count(&after) < best.0 {
        model = best.1;
        after = model.inlier_mask(k, points, pixels, gate_px);
    }
    let changed = |a: &[bool], b: &[bool]| a.iter().zip(b).filter(|(x, y)| **x && !**y).count();
    let (gained, lost) = (changed(&after, &before), changed(&before, &after));
    model.log_scale.is_finite().then(|| IntrinsicsFit {
        focal_ratio: model.log_scale.exp(),
        principal_offset_px: model.shift,
        gain_z: if gained + lost == 0 {
            0.0
        } else {
            (gained as f64 - lost as f64) / ((gained + lost) as f64).sqrt()
        },
    })
}

/// How many of `mask` are set.
fn count(mask: &[bool]) -> usize {
    mask.iter().filter(|v| **v).count()
}

/// The median depth (m) of `points` in front of `cam_from_world`; `None` without any.
fn median_depth_m(cam_from_world: &Isometry3<f64>, points: &[[f64; 3]]) -> Option<f64> {
    let mut depths: Vec<f64> = points
        .iter()
        .map(|x| (cam_from_world * Point3::from(*x)).z)
        .filter(|z| *z > 0.0)
        .collect();
    if depths.is_empty() {
        return None;
    }
    let mid = depths.len() / 2;
    Some(*depths.select_nth_unstable_by(mid, f64::total_cmp).1)
}

/// A pose with a focal scale and principal-point shift of K.
#[derive(Debug, Clone, Copy)]
struct Model {
    pose: Isometry3<f64>,
    log_scale: f64,
    shift: [f64; 2],
}

impl Model {
    /// `k` with this model's focal scale and principal point.
    fn intrinsics(&self, k: &Intrinsics) -> Option<Intrinsics> {
        let s = self.log_scale.exp();
        let m = k.k;
        let k_33 = Matrix3::new(
            s * m[(0, 0)],
            s * m[(0, 1)],
            m[(0, 2)] + self.shift[0],
            0.0,
            s * m[(1, 1)],
            m[(1, 2)] + self.shift[1],
            0.0,
            0.0,
            1.0,
        );
        Intrinsics::new(k_33).ok()
    }

    /// Up to `ITERATIONS_PER_SCALE` Levenberg–Marquardt steps over all 9 parameters on the
    /// Cauchy loss of scale `cauchy_px`.
    fn refined(
        &self,
        k: &Intrinsics,
        points: &[[f64; 3]],
        pixels: &[[f64; 2]],
        cauchy_px: f64,
    ) -> Self {
        let mut model = *self;
        let mut current = model.cost(k, points, pixels, cauchy_px);
        let mut lambda = 1e-3;
        for _ in 0..ITERATIONS_PER_SCALE {
            let (jtj, jtr) = model.normal_equations(k, points, pixels, cauchy_px);
            let mut improved = false;
            for _ in 0..6 {
                let mut damped = jtj;
                for d in 0..9 {
                    damped[(d, d)] += lambda * jtj[(d, d)].max(1e-9);
                }
                let Some(chol) = damped.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let candidate = model.step(&-chol.solve(&jtr));
                let next = candidate.cost(k, points, pixels, cauchy_px);
                if next < current {
                    (model, current, improved) = (candidate, next, true);
                    lambda = (lambda * 0.1).max(1e-12);
                    break;
                }
                lambda *= 10.0;
            }
            if !improved {
                break;
            }
        }
        model
    }

    /// Which matches are within `gate_px`.
    fn inlier_mask(
        &self,
        k: &Intrinsics,
        points: &[[f64; 3]],
        pixels: &[[f64; 2]],
        gate_px: f64,
    ) -> Vec<bool> {
        let Some(kk) = self.intrinsics(k) else {
            return vec![false; points.len()];
        };
        let projector = Projector::new(&kk, &self.pose);
        points
            .iter()
            .zip(pixels)
            .map(|(x, px)| projector.error2(x, px) <= gate_px * gate_px)
            .collect()
    }

    fn step(&self, delta: &Params) -> Self {
        let pose_delta = Vector6::from_fn(|i, _| delta[i]);
        Self {
            pose: perturb(&self.pose, &pose_delta),
            log_scale: self.log_scale + delta[6],
            shift: [self.shift[0] + delta[7], self.shift[1] + delta[8]],
        }
    }

    /// [`lm::cost`] (the Cauchy loss of scale `c`) under this model's intrinsics and pose.
    fn cost(&self, k: &Intrinsics, points: &[[f64; 3]], pixels: &[[f64; 2]], c: f64) -> f64 {
        self.intrinsics(k).map_or(f64::INFINITY, |kk| {
            lm::cost(&kk, &self.pose, points, pixels, c)
        })
    }

    /// `(JᵀWJ, JᵀWr)` over the 9 parameters, W the Cauchy weights at this model.
    fn normal_equations(
        &self,
        k: &Intrinsics,
        points: &[[f64; 3]],
        pixels: &[[f64; 2]],
        c: f64,
    ) -> (SMatrix<f64, 9, 9>, Params) {
        let mut jtj = SMatrix::<f64, 9, 9>::zeros();
        let mut jtr = Params::zeros();
        let Some(kk) = self.intrinsics(k) else {
            return (jtj, jtr);
        };
        let rotation = *self.pose.rotation.to_rotation_matrix().matrix();
        let translation = self.pose.translation.vector;
        let (cx, cy) = (kk.k[(0, 2)], kk.k[(1, 2)]);
        for (x, px) in points.iter().zip(pixels) {
            let Some((r, j_pose)) = residual_jacobian_rt(&kk, &rotation, &translation, x, px)
            else {
                continue;
            };
            // The projection minus the principal point scales with the focal length.
            let (u, v) = (r[0] + px[0] - cx, r[1] + px[1] - cy);
            let mut j = SMatrix::<f64, 2, 9>::zeros();
            j.fixed_view_mut::<2, 6>(0, 0).copy_from(&j_pose);
            j[(0, 6)] = u;
            j[(1, 6)] = v;
            j[(0, 7)] = 1.0;
            j[(1, 8)] = 1.0;
            let w = lm::loss_weight(r.norm_squared(), c);
            let jt = j.transpose() * w;
            jtj += jt * j;
            jtr += jt * r;
        }
        (jtj, jtr)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn k_true() -> Matrix3<f64> {
        Matrix3::new(585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0)
    }

    /// A room-like scene: 3000 points at 1–4 m over the whole 640 × 480 image of `truth`,
    /// their pixels rounded to a 1 px grid, and every fifth match wrong (a random point).
    fn room(truth: &Isometry3<f64>) -> (Vec<[f64; 3]>, Vec<[f64; 2]>) {
        let k = Intrinsics::new(k_true()).unwrap();
        let world_from_cam = truth.inverse();
        let mut state = 12345u64;
        let mut uniform = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut points, mut pixels) = (Vec::new(), Vec::new());
        for i in 0..3000 {
            let (u, v, z) = (640.0 * uniform(), 480.0 * uniform(), 1.0 + 3.0 * uniform());
            let p_cam = k.k_inv * Vector3::new(u, v, 1.0) * z;
            let x = world_from_cam * Point3::from(p_cam);
            points.push([x.x, x.y, x.z]);
            let (u, v) = if i % 5 == 0 {
                (640.0 * uniform(), 480.0 * uniform())
            } else {
                (u.round(), v.round())
            };
            pixels.push([u, v]);
        }
        (points, pixels)
    }

    /// The pose that the matches give under a wrong `k` (what the match stages hand over).
    fn pose_under(
        k: &Intrinsics,
        truth: &Isometry3<f64>,
        points: &[[f64; 3]],
        pixels: &[[f64; 2]],
    ) -> Isometry3<f64> {
        ransac_core::lm::levenberg_marquardt(k, truth, points, pixels, 30, 2.0)
    }

    #[test]
    fn recovers_a_wrong_focal_length_and_leaves_the_right_one() {
        let truth = Isometry3::new(Vector3::new(0.2, -0.1, 0.5), Vector3::new(0.1, 0.3, -0.05));
        let (points, pixels) = room(&truth);
        for given in [0.8, 1.0, 1.3] {
            let mut k_33 = k_true();
            k_33[(0, 0)] *= given;
            k_33[(1, 1)] *= given;
            let k = Intrinsics::new(k_33).unwrap();
            let pose = pose_under(&k, &truth, &points, &pixels);
            let fit = fit_intrinsics(&k, &pose, &points, &pixels, 4.0).unwrap();
            let want = 1.0 / given;
            assert!(
                (fit.focal_ratio / want - 1.0).abs() < 0.01,
                "given {given}: ratio {} (want {want})",
                fit.focal_ratio
            );
            let [dx, dy] = fit.principal_offset_px;
            assert!(dx.hypot(dy) < 3.0, "given {given}: offset {dx}, {dy}");
            assert_eq!(fit.suspect(800.0), given != 1.0, "given {given}");
        }
    }

    #[test]
    fn finds_a_principal_point_far_off() {
        let truth = Isometry3::new(Vector3::new(0.2, -0.1, 0.5), Vector3::new(0.1, 0.3, -0.05));
        let (points, pixels) = room(&truth);
        let mut k_33 = k_true();
        k_33[(0, 2)] += 120.0;
        let k = Intrinsics::new(k_33).unwrap();
        let pose = pose_under(&k, &truth, &points, &pixels);
        let fit = fit_intrinsics(&k, &pose, &points, &pixels, 4.0).unwrap();
        let [dx, dy] = fit.principal_offset_px;
        assert!(
            (dx + 120.0).abs() < 10.0 && dy.abs() < 10.0,
            "offset {dx}, {dy}"
        );
        assert!(fit.suspect(800.0));
    }

    #[test]
    fn needs_enough_matches() {
        let truth = Isometry3::identity();
        let (points, pixels) = room(&truth);
        let k = Intrinsics::new(k_true()).unwrap();
        let n = MIN_MATCHES - 1;
        assert!(fit_intrinsics(&k, &truth, &points[..n], &pixels[..n], 4.0).is_none());
        assert!(fit_intrinsics(&k, &truth, &points[..n + 1], &pixels[..n + 1], 4.0).is_some());
    }
}
