//! Lambda Twist P3P (Persson & Nordberg, ECCV 2018), f64.
//!
//! The three depths λ_i along unit bearings y_i satisfy
//! |λ_i y_i − λ_j y_j|² = |x_i − x_j|². Lambda Twist writes two of these quadrics as
//! symmetric matrices D1, D2, finds one real root γ of det(D1 + γ D2) (a degenerate
//! conic, i.e. a pair of lines), and intersects the lines with a third quadric: at most
//! four real solutions, each refined by a few Gauss–Newton steps on the depths.

use nalgebra::{Matrix3, Vector3};

/// One camera pose `x_cam = rotation · x_world + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct P3pPose {
    /// World → camera rotation.
    pub rotation: Matrix3<f64>,
    /// World → camera translation.
    pub translation: Vector3<f64>,
}

/// Up to four solutions; no allocation, so it can run in the RANSAC inner loop.
#[derive(Debug, Clone, Copy)]
pub struct P3pSolutions {
    poses: [P3pPose; 4],
    len: usize,
}

impl P3pSolutions {
    fn empty() -> Self {
        let zero = P3pPose {
            rotation: Matrix3::zeros(),
            translation: Vector3::zeros(),
        };
        Self {
            poses: [zero; 4],
            len: 0,
        }
    }

    fn push(&mut self, pose: P3pPose) {
        if self.len < 4 {
            self.poses[self.len] = pose;
            self.len += 1;
        }
    }

    /// The solutions found.
    pub fn as_slice(&self) -> &[P3pPose] {
        &self.poses[..self.len]
    }

    /// Number of solutions (0..=4).
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when there is no solution.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Poses with `λ_i · bearing_i = R · point_i + t`, λ_i > 0, for unit `bearings`.
///
/// Degenerate input (collinear world points, coincident points or bearings) yields no
/// solution rather than NaN: every returned pose is finite.
pub fn p3p(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> P3pSolutions {
    p3p_with(bearings, points, true)
}

/// [`p3p`] with the Gauss–Newton polish of the depths optional: RANSAC hypotheses only
/// need pixel accuracy, which the closed form already has, and are refined later anyway.
/// Always inlined so that callers compiled for AVX2 get it compiled for AVX2 too (and so
/// are its helpers).
#[inline(always)]
pub fn p3p_with(
    bearings: &[Vector3<f64>; 3],
    points: &[Vector3<f64>; 3],
    polish: bool,
) -> P3pSolutions {
    let mut out = P3pSolutions::empty();
    let Some((world_basis_inv, [a12, a13, a23])) = world_frame(points) else {
        return out;
    };
    let [y1, y2, y3] = bearings;
    let q = Quadrics {
        a: [a12, a13, a23],
        b: [y1.dot(y2), y1.dot(y3), y2.dot(y3)],
    };
    let Some(lines) = line_pair(&q) else {
        return out;
    };
    for u in lines {
        let line = Line::solved(&u);
        let [qa, qb, qc] = line.quadratic(&q);
        for tau in quadratic_roots(qa, qb, qc).into_iter().flatten() {
            if tau <= 0.0 {
                continue;
            }
            let (l1, l2, l3) = line.depths(tau, &q);
            if !(l1 > 0.0 && l2 > 0.0 && l3 > 0.0) {
                continue;
            }
            let depths = if polish {
                refine_depths([l1, l2, l3], q.a, q.b)
            } else {
                (l1, l2, l3)
            };
            if let Some(pose) = pose_from_depths(bearings, &points[0], &world_basis_inv, depths) {
                out.push(pose);
            }
        }
    }
    out
}

/// The coefficients of the three distance quadrics |λ_i y_i − λ_j y_j|² = a_ij: the
/// squared world distances `a` = [a12, a13, a23], a_ij = |x_i − x_j|², and the bearing
/// cosines `b` = [b12, b13, b23], b_ij = y_i · y_j.
#[derive(Debug, Clone, Copy)]
struct Quadrics {
    a: [f64; 3],
    b: [f64; 3],
}

/// The inverse of the world basis [x1 − x2, x1 − x3, their cross product], which the
/// rotation maps onto the camera-frame differences, and the squared distances
/// [a12, a13, a23]; `None` for degenerate points.
#[inline(always)]
fn world_frame(points: &[Vector3<f64>; 3]) -> Option<(Matrix3<f64>, [f64; 3])> {
    let [x1, x2, x3] = points;
    let d12 = x1 - x2;
    let d13 = x1 - x3;
    let normal = d12.cross(&d13);
    let a12 = d12.norm_squared();
    let a13 = d13.norm_squared();
    let a23 = (x2 - x3).norm_squared();
    // Collinear or coincident points leave the rotation about their line undetermined;
    // the relative test keeps this scale-free.
    if normal.norm_squared() <= 1e-20 * a12 * a13 || a12 == 0.0 || a13 == 0.0 || a23 == 0.0 {
        return None;
    }
    let world_basis_inv = Matrix3::from_columns(&[d12, d13, normal]).try_inverse()?;
    Some((world_basis_inv, [a12, a13, a23]))
}

/// The two lines u · λ = 0 of the degenerate conic D1 + γ D2 (γ a real root of its
/// determinant): the a12- and a13-quadrics of Lambda Twist combined into a line pair;
/// `None` when the conic has no real lines.
#[inline(always)]
fn line_pair(q: &Quadrics) -> Option<[Vector3<f64>; 2]> {
    let ([a12, a13, a23], [b12, b13, b23]) = (q.a, q.b);
    let d1 = Matrix3::new(
        a23,
        -a23 * b12,
        0.0,
        -a23 * b12,
        a23 - a12,
        a12 * b23,
        0.0,
        a12 * b23,
        -a12,
    );
    let d2 = Matrix3::new(
        a23,
        0.0,
        -a23 * b13,
        0.0,
        -a13,
        a13 * b23,
        -a23 * b13,
        a13 * b23,
        a23 - a13,
    );
    let cof1 = cofactors(&d1);
    let cof2 = cofactors(&d2);
    // det(D1 + γ D2) = c3 γ³ + c2 γ² + c1 γ + c0, expanded with cofactors.
    let c3 = d2.column(0).dot(&cof2.column(0));
    let c2 = d1.component_mul(&cof2).sum();
    let c1 = d2.component_mul(&cof1).sum();
    let c0 = d1.column(0).dot(&cof1.column(0));
    if c3.abs() < 1e-300 || !c3.is_finite() {
        return None;
    }
    let gamma = cubic_real_root(c2 / c3, c1 / c3, c0 / c3)?;
    let d0 = d1 + d2 * gamma;
    let (e1, e2, sigma1, sigma2) = eigen_known_zero(&d0)?;
    let ratio = -sigma2 / sigma1;
    if ratio.is_nan() || ratio < 0.0 {
        return None;
    }
    let s = ratio.sqrt();
    // The degenerate conic is the line pair u · λ = 0 with u = e1 − (±s) e2.
    Some([1.0, -1.0].map(|sign| e1 - e2 * (sign * s)))
}

/// A line u · λ = 0 solved for whichever depth has the larger coefficient, to stay stable.
#[derive(Debug, Clone, Copy)]
enum Line {
    /// λ1 = w0 λ2 + w1 λ3.
    First { w0: f64, w1: f64 },
    /// λ2 = w0 λ1 + w1 λ3.
    Second { w0: f64, w1: f64 },
}

impl Line {
    #[inline(always)]
    fn solved(u: &Vector3<f64>) -> Self {
        if u.x.abs() >= u.y.abs() {
            Line::First {
                w0: -u.y / u.x,
                w1: -u.z / u.x,
            }
        } else {
            Line::Second {
                w0: -u.x / u.y,
                w1: -u.z / u.y,
            }
        }
    }

    /// [a, b, c] of the quadric left on the line in the depth ratio τ: the a23-quadric in
    /// τ = λ3 / λ2 for [`Line::First`], the a13-quadric in τ = λ3 / λ1 for [`Line::Second`].
    #[inline(always)]
    fn quadratic(&self, q: &Quadrics) -> [f64; 3] {
        let ([a12, a13, a23], [b12, b13, b23]) = (q.a, q.b);
        match *self {
            Line::First { w0, w1 } => [
                (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12,
                -2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0 - 2.0 * w0 * w1 * (a12 - a13),
                (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13,
            ],
            Line::Second { w0, w1 } => [
                -a13 * w1 * w1 + 2.0 * a13 * b23 * w1 - a13 + a23,
                2.0 * a13 * b23 * w0 - 2.0 * a23 * b13 - 2.0 * a13 * w0 * w1,
                -a13 * w0 * w0 + a23,
            ],
        }
    }

    /// The depths (λ1, λ2, λ3) at the root τ of [`Line::quadratic`]: the quadric fixes the
    /// scale, the line the remaining depth.
    #[inline(always)]
    fn depths(&self, tau: f64, q: &Quadrics) -> (f64, f64, f64) {
        match *self {
            Line::First { w0, w1 } => {
                let (a23, b23) = (q.a[2], q.b[2]);
                let l2 = (a23 / (tau * (tau - 2.0 * b23) + 1.0)).sqrt();
                let l3 = tau * l2;
                (w0 * l2 + w1 * l3, l2, l3)
            }
            Line::Second { w0, w1 } => {
                let (a13, b13) = (q.a[1], q.b[1]);
                let l1 = (a13 / (tau * (tau - 2.0 * b13) + 1.0)).sqrt();
                let l3 = tau * l1;
                (l1, w0 * l1 + w1 * l3, l3)
            }
        }
    }
}

/// The pose that puts `x1` at depth λ1 along `y1` and the world basis onto the
/// camera-frame differences of λ_i y_i; `None` unless every entry is finite.
#[inline(always)]
fn pose_from_depths(
    bearings: &[Vector3<f64>; 3],
    x1: &Vector3<f64>,
    world_basis_inv: &Matrix3<f64>,
    (l1, l2, l3): (f64, f64, f64),
) -> Option<P3pPose> {
    let [y1, y2, y3] = bearings;
    let v1 = y1 * l1 - y2 * l2;
    let v2 = y1 * l1 - y3 * l3;
    let rotation = Matrix3::from_columns(&[v1, v2, v1.cross(&v2)]) * world_basis_inv;
    let translation = y1 * l1 - rotation * x1;
    rotation
        .iter()
        .chain(translation.iter())
        .all(|v| v.is_finite())
        .then_some(P3pPose {
            rotation,
            translation,
        })
}

/// Column i is column (i+1) × column (i+2): the cofactor matrix of a 3×3 matrix.
#[inline(always)]
fn cofactors(m: &Matrix3<f64>) -> Matrix3<f64> {
    let (c0, c1, c2) = (m.column(0), m.column(1), m.column(2));
    Matrix3::from_columns(&[c1.cross(&c2), c2.cross(&c0), c0.cross(&c1)])
}

/// Cube root from an exponent-bit guess and Newton steps (std's is a slow soft-float
/// routine here); ~1e-13 relative, and the cubic root it seeds is Newton-polished anyway.
#[inline(always)]
fn fast_cbrt(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let a = x.abs();
    // Dividing the biased exponent by three: within ~6 % of the root.
    let mut y = f64::from_bits(a.to_bits() / 3 + 0x2A9F_7893_782D_A1CE);
    for _ in 0..4 {
        y -= (y - a / (y * y)) / 3.0;
    }
    y.copysign(x)
}

/// One real root of γ³ + b γ² + c γ + d, polished by Newton steps.
#[inline(always)]
fn cubic_real_root(b: f64, c: f64, d: f64) -> Option<f64> {
    let p = c - b * b / 3.0;
    let q = (2.0 * b * b * b - 9.0 * b * c) / 27.0 + d;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let mut x = if disc > 0.0 {
        let sq = disc.sqrt();
        fast_cbrt(-0.5 * q + sq) + fast_cbrt(-0.5 * q - sq) - b / 3.0
    } else {
        // Three real roots (p < 0): the trigonometric form; any root will do.
        let arg = (1.5 * q / p * (-3.0 / p).sqrt()).clamp(-1.0, 1.0);
        2.0 * (-p / 3.0).sqrt() * (arg.acos() / 3.0).cos() - b / 3.0
    };
    for _ in 0..2 {
        let f = ((x + b) * x + c) * x + d;
        let df = (3.0 * x + 2.0 * b) * x + c;
        if df == 0.0 {
            break;
        }
        x -= f / df;
    }
    x.is_finite().then_some(x)
}

/// The two eigenvectors of a symmetric 3×3 matrix of rank ≤ 2 for its non-zero
/// eigenvalues σ1, σ2 (|σ1| ≥ |σ2|).
#[inline(always)]
fn eigen_known_zero(m: &Matrix3<f64>) -> Option<(Vector3<f64>, Vector3<f64>, f64, f64)> {
    // Characteristic polynomial σ (σ² + p1 σ + p0) since one eigenvalue is zero.
    let p1 = -m.trace();
    let p0 = -m[(0, 1)] * m[(0, 1)] - m[(0, 2)] * m[(0, 2)] - m[(1, 2)] * m[(1, 2)]
        + m[(0, 0)] * (m[(1, 1)] + m[(2, 2)])
        + m[(1, 1)] * m[(2, 2)];
    let disc = (p1 * p1 / 4.0 - p0).max(0.0).sqrt();
    let (mut s1, mut s2) = (-p1 / 2.0 + disc, -p1 / 2.0 - disc);
    if s1.abs() < s2.abs() {
        std::mem::swap(&mut s1, &mut s2);
    }
    let eigenvector = |sigma: f64| {
        // Null vector of (M − σI) with its last component set to one, then normalised.
        let c = sigma * sigma + m[(0, 0)] * m[(1, 1)]
            - sigma * (m[(0, 0)] + m[(1, 1)])
            - m[(0, 1)] * m[(0, 1)];
        let a1 = (sigma * m[(0, 2)] + m[(0, 1)] * m[(1, 2)] - m[(0, 2)] * m[(1, 1)]) / c;
        let a2 = (sigma * m[(1, 2)] + m[(0, 1)] * m[(0, 2)] - m[(0, 0)] * m[(1, 2)]) / c;
        Vector3::new(a1, a2, 1.0).normalize()
    };
    let (e1, e2) = (eigenvector(s1), eigenvector(s2));
    (e1.iter().chain(e2.iter()).all(|v| v.is_finite()) && s1 != 0.0).then_some((e1, e2, s1, s2))
}

/// Roots of a τ² + b τ + c = 0 in the cancellation-free form; a double root once.
#[inline(always)]
fn quadratic_roots(a: f64, b: f64, c: f64) -> [Option<f64>; 2] {
    // Slightly negative discriminants are a double root blurred by rounding.
    const TOLERANCE: f64 = 1e-12;
    let disc = b * b - 4.0 * a * c;
    if disc < -TOLERANCE || a == 0.0 {
        return [None, None];
    }
    let sq = disc.max(0.0).sqrt();
    let r1 = if b > 0.0 {
        2.0 * c / (-b - sq)
    } else {
        2.0 * c / (-b + sq)
    };
    let r2 = c / (a * r1);
    let finite = |r: f64| r.is_finite().then_some(r);
    if disc < TOLERANCE {
        [finite(r1), None]
    } else {
        [finite(r1), finite(r2)]
    }
}

/// Gauss–Newton on the three distance equations in (λ1, λ2, λ3).
fn refine_depths(l: [f64; 3], a: [f64; 3], b: [f64; 3]) -> (f64, f64, f64) {
    let [mut l1, mut l2, mut l3] = l;
    let [a12, a13, a23] = a;
    let [b12, b13, b23] = b;
    for _ in 0..5 {
        let r1 = l1 * l1 - 2.0 * l1 * l2 * b12 + l2 * l2 - a12;
        let r2 = l1 * l1 - 2.0 * l1 * l3 * b13 + l3 * l3 - a13;
        let r3 = l2 * l2 - 2.0 * l2 * l3 * b23 + l3 * l3 - a23;
        if r1.abs() + r2.abs() + r3.abs() < 1e-15 * (a12 + a13 + a23) {
            break;
        }
        // Half the Jacobian: rows ∂r/∂λ / 2, with zeros where a depth is absent.
        let j11 = l1 - l2 * b12;
        let j12 = l2 - l1 * b12;
        let j21 = l1 - l3 * b13;
        let j23 = l3 - l1 * b13;
        let j32 = l2 - l3 * b23;
        let j33 = l3 - l2 * b23;
        let det = j11 * j23 * j32 + j12 * j21 * j33;
        if det == 0.0 || !det.is_finite() {
            break;
        }
        let h = 0.5 / det;
        let n1 = l1 + (-j23 * j32 * r1 - j12 * j33 * r2 + j12 * j23 * r3) * h;
        let n2 = l2 + (-j21 * j33 * r1 + j11 * j33 * r2 - j11 * j23 * r3) * h;
        let n3 = l3 + (j21 * j32 * r1 - j11 * j32 * r2 - j12 * j21 * r3) * h;
        if !(n1.is_finite() && n2.is_finite() && n3.is_finite()) {
            break;
        }
        (l1, l2, l3) = (n1, n2, n3);
    }
    (l1, l2, l3)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Rotation, translation, bearings, world points.
    type Problem = (
        Matrix3<f64>,
        Vector3<f64>,
        [Vector3<f64>; 3],
        [Vector3<f64>; 3],
    );

    /// The largest entry error of the solution closest to the true (r, t).
    fn closest(sols: &P3pSolutions, r: &Matrix3<f64>, t: &Vector3<f64>) -> f64 {
        sols.as_slice()
            .iter()
            .map(|s| {
                (s.rotation - r)
                    .abs()
                    .max()
                    .max((s.translation - t).abs().max())
            })
            .fold(f64::INFINITY, f64::min)
    }

    fn random_problem(rng: &mut ChaCha8Rng) -> Problem {
        let axis = Unit::new_normalize(Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ));
        let rotation = *Rotation3::from_axis_angle(&axis, rng.random_range(-3.0..3.0)).matrix();
        let translation = Vector3::new(
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
        );
        let mut points = [Vector3::zeros(); 3];
        let mut bearings = [Vector3::zeros(); 3];
        for i in 0..3 {
            // Points in front of the camera, in a frustum of ±45°.
            let depth = rng.random_range(1.0..8.0);
            let cam = Vector3::new(
                rng.random_range(-1.0..1.0) * depth,
                rng.random_range(-1.0..1.0) * depth,
                depth,
            );
            bearings[i] = cam.normalize();
            points[i] = rotation.transpose() * (cam - translation);
        }
        (rotation, translation, bearings, points)
    }

    #[test]
    fn true_pose_is_among_the_solutions() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..2000 {
            let (r, t, bearings, points) = random_problem(&mut rng);
            let sols = p3p(&bearings, &points);
            assert!(!sols.is_empty() && sols.len() <= 4);
            let best = closest(&sols, &r, &t);
            assert!(best < 1e-9, "closest solution is off by {best:e}");
            for s in sols.as_slice() {
                for i in 0..3 {
                    // Same direction, so the depth is positive.
                    let cam = s.rotation * points[i] + s.translation;
                    assert!((cam.normalize() - bearings[i]).norm() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn unpolished_solutions_are_within_a_micro_radian() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut worst = Vec::new();
        for _ in 0..2000 {
            let (r, t, bearings, points) = random_problem(&mut rng);
            let best = closest(&p3p_with(&bearings, &points, false), &r, &t);
            worst.push(best);
        }
        worst.sort_by(f64::total_cmp);
        // Median and 99th percentile: ill-conditioned random triangles exist.
        assert!(
            worst[1000] < 1e-9 && worst[1980] < 1e-6,
            "{} {}",
            worst[1000],
            worst[1980]
        );
    }

    #[test]
    fn fast_cbrt_matches_std() {
        for x in [1e-300, 1e-9, 0.3, 1.0, 2.0, 27.0, 1e12, 1e300] {
            for v in [x, -x] {
                let rel = (fast_cbrt(v) / v.cbrt() - 1.0).abs();
                assert!(rel < 1e-12, "cbrt({v}) off by {rel:e}");
            }
        }
        assert_eq!(fast_cbrt(0.0), 0.0);
    }

    #[test]
    fn collinear_or_coincident_points_give_no_solution() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (_, _, bearings, mut points) = random_problem(&mut rng);
        points[2] = points[0] + (points[1] - points[0]) * 0.37;
        assert!(p3p(&bearings, &points).is_empty());
        points[2] = points[0];
        assert!(p3p(&bearings, &points).is_empty());
        let same = [Vector3::new(1.0, 2.0, 3.0); 3];
        assert!(p3p(&bearings, &same).is_empty());
    }

    #[test]
    fn garbage_input_never_yields_nan() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..5000 {
            let mut v = || {
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                )
            };
            let bearings = [v().normalize(), v().normalize(), v().normalize()];
            let points = [v(), v(), v()];
            for s in p3p(&bearings, &points).as_slice() {
                assert!(
                    s.rotation
                        .iter()
                        .chain(s.translation.iter())
                        .all(|x| x.is_finite())
                );
            }
        }
    }
}
