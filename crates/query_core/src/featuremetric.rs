//! The feature-metric refinement, the query's last stage (docs/design.md §1 step 7): the
//! pose moved so that the query's fine feature map, sampled bilinearly where each visible
//! bank point projects, agrees with that point's fine descriptor from its own mapping view.
//!
//! The match stages pair each 8 px grid cell with one bank cell, so their pose inherits
//! where inside the cell the descriptors peak; here every visible bank point speaks at a
//! sub-pixel position of a map at twice that resolution. Like PixLoc's last level, but on
//! the frozen extractor's own fine level: Levenberg–Marquardt over the pose on a Cauchy loss
//! of the descriptor residuals, from the match stages' pose (within a pixel or two).

use nalgebra::{Isometry3, Matrix2, Matrix2x6, Matrix3, Matrix6, Vector2, Vector3, Vector6};
use ransac_core::Intrinsics;
use ransac_core::lm::{loss, loss_weight, perturb, residual_jacobian_rt};
use ransac_core::score::{Kernel, Projector, run_widest};
use rayon::prelude::*;

use crate::error::QueryError;
use crate::grid::GRID_STRIDE;

/// A bank point is used where the query's grid descriptor at its projection agrees with the
/// point's own this well (cosine): the projected match's visibility test, without depth.
pub const MIN_GRID_COSINE: f32 = 0.8;
/// Scale of the Cauchy loss on a point's squared residual (both descriptors unit vectors,
/// so 0 … 4): a point whose residual is this large counts half.
pub const CAUCHY_SCALE: f64 = 0.5;
/// Most Levenberg–Marquardt iterations.
pub const MAX_ITERATIONS: usize = 10;
/// Points per task of a cost evaluation: a few per thread at `MAX_POINTS`.
const EVALUATE_CHUNK: usize = 512;
/// A step that lowers the mean cost by less than this fraction ends the iterations.
pub const CONVERGED_GAIN: f64 = 1e-4;
/// At most this many points (every k-th of the visible ones): the pose has 6 degrees of
/// freedom, and the cost grows with the points.
pub const MAX_POINTS: usize = 6000;
/// Fewest visible points to refine on.
pub const MIN_POINTS: usize = 50;
/// Points project at least this far (px) inside the image: a bilinear sample needs its
/// four neighbours.
const MARGIN_PX: f64 = 4.0;

/// A fine feature map: `(H, W, C)` float32 row-major, each pixel's C values a unit vector
/// (the extractor normalises them), pixel `(i, j)` covering image pixels
/// `[s·j, s·(j + 1)) × [s·i, s·(i + 1))` for stride `s`, so its centre is image pixel
/// `s·(j + ½) − ½`.
#[derive(Debug, Clone, Copy)]
pub struct FineMap<'a> {
    /// `(H, W, C)` unit vectors, row-major.
    pub data_hwc: &'a [f32],
    /// `[H, W, C]`.
    pub hwc: [usize; 3],
    /// Image pixels per map pixel.
    pub stride_px: usize,
}

impl FineMap<'_> {
    /// The checks a map must pass against the bank's `channels` and `stride_px` and the
    /// grid's `[gh, gw]`: the map covers the same image.
    pub fn check(
        &self,
        channels: usize,
        stride_px: usize,
        grid_hw: [usize; 2],
    ) -> Result<(), QueryError> {
        let [h, w, c] = self.hwc;
        let problem = if let Some(p) = self.shape_problem() {
            Some(p)
        } else if c != channels || self.stride_px != stride_px {
            Some(format!(
                "{c} channels at stride {} px, the bank's {channels} at {stride_px} px",
                self.stride_px
            ))
        } else if h * self.stride_px != grid_hw[0] * GRID_STRIDE
            || w * self.stride_px != grid_hw[1] * GRID_STRIDE
        {
            Some(format!(
                "{h}x{w} at stride {} px is not the {}x{} grid's image",
                self.stride_px, grid_hw[0], grid_hw[1]
            ))
        } else {
            None
        };
        problem.map_or(Ok(()), |p| Err(QueryError::invalid("fine", p)))
    }

    /// What is wrong with the map's own shape, if anything.
    pub fn shape_problem(&self) -> Option<String> {
        let [h, w, c] = self.hwc;
        (self.data_hwc.len() != h * w * c || c == 0 || h < 2 || w < 2 || self.stride_px == 0).then(
            || {
                format!(
                    "{} values at stride {} px are not {:?} (H, W, C), H and W >= 2",
                    self.data_hwc.len(),
                    self.stride_px,
                    self.hwc
                )
            },
        )
    }

    /// The four map pixels around image pixel `(u, v)` (clamped to the map) and the
    /// bilinear weights: rows `[f00, f01, f10, f11]` (row-major neighbours) and `(ax, ay)`.
    #[inline(always)]
    fn corners(&self, u: f64, v: f64) -> ([&[f32]; 4], f32, f32) {
        let [h, w, c] = self.hwc;
        let stride = self.stride_px as f64;
        let x = (u + 0.5) / stride - 0.5;
        let y = (v + 0.5) / stride - 0.5;
        let x0 = (x.floor().max(0.0) as usize).min(w - 2);
        let y0 = (y.floor().max(0.0) as usize).min(h - 2);
        let (ax, ay) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let at = |r: usize, col: usize| &self.data_hwc[(r * w + col) * c..][..c];
        let rows = [
            at(y0, x0),
            at(y0, x0 + 1),
            at(y0 + 1, x0),
            at(y0 + 1, x0 + 1),
        ];
        (rows, ax, ay)
    }

    /// The map at image pixel `(u, v)` (clamped to it) into `value`, and its derivatives
    /// along u and v (per image pixel) into `du`, `dv`.
    fn sample(&self, u: f64, v: f64, value: &mut [f32], du: &mut [f32], dv: &mut [f32]) {
        let ([f00, f01, f10, f11], ax, ay) = self.corners(u, v);
        let inv = (1.0 / self.stride_px as f64) as f32;
        for ch in 0..self.hwc[2] {
            (value[ch], du[ch], dv[ch]) =
                bilinear([f00[ch], f01[ch], f10[ch], f11[ch]], ax, ay, inv);
        }
    }
}

/// One channel's bilinear value at weights `(ax, ay)` of its four corners `[a, b, d, e]`
/// (`FineMap::corners`' order) and its derivatives along u and v, `inv` the map's pixels
/// per image pixel.
#[inline(always)]
fn bilinear([a, b, d, e]: [f32; 4], ax: f32, ay: f32, inv: f32) -> (f32, f32, f32) {
    let top = a + ax * (b - a);
    let bottom = d + ax * (e - d);
    let value = top + ay * (bottom - top);
    let du = ((1.0 - ay) * (b - a) + ay * (e - d)) * inv;
    let dv = ((1.0 - ax) * (d - a) + ax * (e - b)) * inv;
    (value, du, dv)
}

/// Channels summed side by side in a point's residual sums (the f32 width of AVX2): channel
/// `ch` goes to lane `ch % LANES` and the lanes are then added in one fixed order, so the
/// sums are the same on every instruction set.
const LANES: usize = 8;

/// A point's sums over the channels, at the map's bilinear sample of `corners` against its
/// descriptor `desc`: `[|r|², Σ du², Σ du·dv, Σ dv², Σ du·r, Σ dv·r]` with `r` the residual.
/// One pass, without storing the sample.
#[inline(always)]
fn residual_sums(corners: [&[f32]; 4], ax: f32, ay: f32, inv: f32, desc: &[f32]) -> [f32; 6] {
    let mut acc = [[0f32; LANES]; 6];
    let mut add = |lane: usize, corner: [f32; 4], want: f32| {
        let (value, du, dv) = bilinear(corner, ax, ay, inv);
        let r = value - want;
        acc[0][lane] += r * r;
        acc[1][lane] += du * du;
        acc[2][lane] += du * dv;
        acc[3][lane] += dv * dv;
        acc[4][lane] += du * r;
        acc[5][lane] += dv * r;
    };
    let [f00, f01, f10, f11] = corners;
    let blocks = desc.len() / LANES * LANES;
    for o in (0..blocks).step_by(LANES) {
        // Fixed-size blocks: no bounds checks in the lane loop, so it vectorises.
        let block = |row: &[f32]| -> [f32; LANES] { row[o..o + LANES].try_into().unwrap() };
        let (a, b, d, e, want) = (block(f00), block(f01), block(f10), block(f11), block(desc));
        for lane in 0..LANES {
            add(lane, [a[lane], b[lane], d[lane], e[lane]], want[lane]);
        }
    }
    for ch in blocks..desc.len() {
        add(ch - blocks, [f00[ch], f01[ch], f10[ch], f11[ch]], desc[ch]);
    }
    acc.map(|a| ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7])))
}

/// `(N, C)` the map's unit vectors bilinearly sampled at image pixels `pixels_n2` (u, v;
/// clamped to the map): what the refinement compares, and how the bank's fine descriptors
/// are taken from a mapping frame's map at its grid pixels.
pub fn sample_map(map: &FineMap<'_>, pixels_n2: &[[f64; 2]]) -> Vec<f32> {
    let c = map.hwc[2];
    let mut out = vec![0f32; pixels_n2.len() * c];
    let (mut du, mut dv) = (vec![0f32; c], vec![0f32; c]);
    for (row, p) in out.chunks_exact_mut(c).zip(pixels_n2) {
        map.sample(p[0], p[1], row, &mut du, &mut dv);
    }
    out
}

/// What the refinement did.
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    /// The refined `cam_from_world`.
    pub pose: Isometry3<f64>,
    /// Points it fitted.
    pub points: usize,
    /// Mean Cauchy cost per point at the start and at the end.
    pub cost_before: f64,
    /// See `cost_before`.
    pub cost_after: f64,
}

/// `pose` (`cam_from_world`) refined on `points_n3` whose unit fine descriptors are
/// `descriptors_nc` (`(N, C)`, the map's channels), by Levenberg–Marquardt on
/// Σ ρ(|F(π(pose · X)) − d|²) with ρ the Cauchy loss of scale [`CAUCHY_SCALE`]; `None` with
/// fewer than [`MIN_POINTS`] points in the image or when no step lowers the cost.
pub fn refine_featuremetric(
    k: &Intrinsics,
    pose: &Isometry3<f64>,
    points_n3: &[[f64; 3]],
    descriptors_nc: &[f32],
    map: &FineMap<'_>,
) -> Option<Refinement> {
    let size = [
        (map.hwc[1] * map.stride_px) as f64,
        (map.hwc[0] * map.stride_px) as f64,
    ];
    let problem = Problem {
        k,
        points: points_n3,
        descriptors: descriptors_nc,
        map,
        size,
    };
    let (mut cost, (mut h, mut g), used) = problem.evaluate(pose);
    if used < MIN_POINTS {
        return None;
    }
    let cost_before = cost;
    let mut current = *pose;
    let mut lambda = 1e-3;
    let mut moved = false;
    for _ in 0..MAX_ITERATIONS {
        let damped = h + Matrix6::from_diagonal(&h.diagonal()) * lambda;
        let Some(delta) = damped.cholesky().map(|c| -c.solve(&g)) else {
            break;
        };
        // One evaluation per iteration: the candidate's cost and, kept if it is taken, its
        // normal equations; a refused step only raises the damping.
        let candidate = perturb(&current, &delta);
        let (new_cost, normal, new_used) = problem.evaluate(&candidate);
        if new_used >= MIN_POINTS && new_cost < cost {
            let gain = (cost - new_cost) / cost.max(1e-12);
            (current, cost, (h, g), moved) = (candidate, new_cost, normal, true);
            lambda = (lambda / 10.0).max(1e-9);
            if gain < CONVERGED_GAIN {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e4 {
                break;
            }
        }
    }
    moved.then_some(Refinement {
        pose: current,
        points: used,
        cost_before,
        cost_after: cost,
    })
}

/// One refinement's fixed inputs.
struct Problem<'a> {
    k: &'a Intrinsics,
    points: &'a [[f64; 3]],
    descriptors: &'a [f32],
    map: &'a FineMap<'a>,
    size: [f64; 2],
}

impl Problem<'_> {
    /// Mean Cauchy cost over the points inside the image at `pose`, the Gauss–Newton normal
    /// equations `(JᵀWJ, JᵀWr)` of the sum, and how many points. Per point the residual's
    /// Jacobian is `G · J_uv` (G: the map's `C × 2` derivatives, J_uv: the pixel's
    /// `2 × 6`), so `JᵀJ = J_uvᵀ (GᵀG) J_uv` costs a 2 × 2 per point.
    fn evaluate(&self, pose: &Isometry3<f64>) -> (f64, (Matrix6<f64>, Vector6<f64>), usize) {
        // The quaternion as a matrix once, not once per point.
        let rotation = *pose.rotation.to_rotation_matrix().matrix();
        let translation = pose.translation.vector;
        // Fixed chunks summed in their order: the same sums at any thread count.
        let parts: Vec<Part> = (0..self.points.len().div_ceil(EVALUATE_CHUNK))
            .into_par_iter()
            .map(|i| {
                let end = (i * EVALUATE_CHUNK + EVALUATE_CHUNK).min(self.points.len());
                self.evaluate_range(&rotation, &translation, i * EVALUATE_CHUNK..end)
            })
            .collect();
        let (mut h, mut g) = (Matrix6::zeros(), Vector6::zeros());
        let (mut cost, mut used) = (0.0, 0usize);
        for part in &parts {
            h += part.h;
            g += part.g;
            cost += part.cost;
            used += part.used;
        }
        let mean = if used > 0 {
            cost / used as f64
        } else {
            f64::INFINITY
        };
        (mean, (h, g), used)
    }

    /// [`Problem::evaluate`]'s sums over the points of `range`, compiled for the widest
    /// instruction set the CPU has (`ransac_core::score::run_widest`; the same IEEE
    /// arithmetic on every path: Rust never contracts to FMA by itself, and
    /// [`residual_sums`] fixes the order of its sums).
    fn evaluate_range(
        &self,
        rotation: &Matrix3<f64>,
        translation: &Vector3<f64>,
        range: std::ops::Range<usize>,
    ) -> Part {
        run_widest(EvaluateRange {
            problem: self,
            rotation,
            translation,
            range,
        })
    }

    #[inline(always)]
    fn evaluate_range_portable(
        &self,
        rotation: &Matrix3<f64>,
        translation: &Vector3<f64>,
        range: std::ops::Range<usize>,
    ) -> Part {
        let c = self.map.hwc[2];
        let inv = (1.0 / self.map.stride_px as f64) as f32;
        let (mut h, mut g) = (Matrix6::zeros(), Vector6::zeros());
        let (mut cost, mut used) = (0.0, 0usize);
        let descriptors = &self.descriptors[range.start * c..range.end * c];
        for (x, desc) in self.points[range].iter().zip(descriptors.chunks_exact(c)) {
            let Some((uv, j_uv)) =
                residual_jacobian_rt(self.k, rotation, translation, x, &[0.0, 0.0])
            else {
                continue;
            };
            let (u, v) = (uv[0], uv[1]);
            if !(MARGIN_PX..self.size[0] - MARGIN_PX).contains(&u)
                || !(MARGIN_PX..self.size[1] - MARGIN_PX).contains(&v)
            {
                continue;
            }
            let (corners, ax, ay) = self.map.corners(u, v);
            let [e2, guu, guv, gvv, bu, bv] = residual_sums(corners, ax, ay, inv, desc);
            let e2 = f64::from(e2);
            cost += loss(e2, CAUCHY_SCALE);
            used += 1;
            let weight = loss_weight(e2, CAUCHY_SCALE);
            let a = Matrix2::new(
                f64::from(guu),
                f64::from(guv),
                f64::from(guv),
                f64::from(gvv),
            );
            let b = Vector2::new(f64::from(bu), f64::from(bv));
            let j: Matrix2x6<f64> = j_uv;
            h += (j.transpose() * a * j) * weight;
            g += (j.transpose() * b) * weight;
        }
        Part { h, g, cost, used }
    }
}

/// [`Problem::evaluate_range`] as a kernel of `run_widest`.
struct EvaluateRange<'a> {
    problem: &'a Problem<'a>,
    rotation: &'a Matrix3<f64>,
    translation: &'a Vector3<f64>,
    range: std::ops::Range<usize>,
}

impl Kernel for EvaluateRange<'_> {
    type Output = Part;
    #[inline(always)]
    fn run(self) -> Part {
        self.problem
            .evaluate_range_portable(self.rotation, self.translation, self.range)
    }
}

/// The sums of [`Problem::evaluate`] over some points.
struct Part {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    cost: f64,
    used: usize,
}

/// The bank rows worth refining on: those whose point `pose` projects inside the image
/// where the query's grid descriptor of the nearest cell agrees with the row's (cosine ≥
/// [`MIN_GRID_COSINE`]), at most [`MAX_POINTS`]: of the rows inside the image every k-th is
/// tested, for about twice that many, and every k-th of those that pass kept.
/// `unit_hwc`: the query's `(gh · gw, C)` unit grid descriptors (`grid::unit_cells`);
/// `rows_mc`: the bank's `(M, C)` unit rows.
pub fn visible_rows(
    k: &Intrinsics,
    pose: &Isometry3<f64>,
    points_m3: &[[f64; 3]],
    rows_mc: &[f32],
    unit_hwc: &[f32],
    [c, gh, gw]: [usize; 3],
) -> Vec<usize> {
    let (width, height) = ((gw * GRID_STRIDE) as f64, (gh * GRID_STRIDE) as f64);
    let projector = Projector::new(k, pose);
    let inside: Vec<(usize, usize)> = points_m3
        .iter()
        .enumerate()
        .filter_map(|(row, x)| {
            let [u, v] = projector.pixel(x)?;
            let inside = (MARGIN_PX..width - MARGIN_PX).contains(&u)
                && (MARGIN_PX..height - MARGIN_PX).contains(&v);
            // Cell (i, j) spans image pixels [8 j, 8 j + 8) × [8 i, 8 i + 8).
            let cell = ((v / GRID_STRIDE as f64) as usize).min(gh - 1) * gw
                + ((u / GRID_STRIDE as f64) as usize).min(gw - 1);
            inside.then_some((row, cell))
        })
        .collect();
    if inside.is_empty() {
        return Vec::new();
    }
    let cells = unit_hwc;
    let tested = inside.len().div_ceil(2 * MAX_POINTS).max(1);
    let rows: Vec<usize> = inside
        .into_iter()
        .step_by(tested)
        .filter(|&(row, cell)| {
            let (a, b) = (&cells[cell * c..][..c], &rows_mc[row * c..][..c]);
            a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() >= MIN_GRID_COSINE
        })
        .map(|(row, _)| row)
        .collect();
    let every = rows.len().div_ceil(MAX_POINTS).max(1);
    rows.into_iter().step_by(every).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{Matrix3, Translation3, UnitQuaternion, Vector3};

    /// A field of `c` channels over a `(h, w)` map, `(H, W, C)` unit vectors: channel `ch`
    /// is sin(fx · j + ch) + cos(fy · i − ch) with `(fx, fy) = frequencies(ch)` (radians per
    /// map pixel), normalised per pixel (the tracked step's tests use it too).
    pub(crate) fn sinusoid_field(
        c: usize,
        h: usize,
        w: usize,
        frequencies: impl Fn(usize) -> (f32, f32),
    ) -> Vec<f32> {
        let mut out = vec![0f32; h * w * c];
        for (pixel, row) in out.chunks_exact_mut(c).enumerate() {
            let (i, j) = ((pixel / w) as f32, (pixel % w) as f32);
            for (ch, v) in row.iter_mut().enumerate() {
                let (fx, fy) = frequencies(ch);
                let ph = ch as f32;
                *v = (fx * j + ph).sin() + (fy * i - ph).cos();
            }
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= norm);
        }
        out
    }

    /// A smooth field: sums of a few sinusoids of 5-60 map pixels.
    fn field(c: usize, h: usize, w: usize) -> Vec<f32> {
        sinusoid_field(c, h, w, |ch| {
            (0.11 + 0.07 * ch as f32, 0.09 + 0.05 * ((ch * 7) % 5) as f32)
        })
    }

    #[test]
    fn a_perturbed_pose_returns_to_the_one_the_descriptors_were_sampled_at() {
        // Points on a tilted plane 2-3 m away; their descriptors sampled from the map at
        // their projections under the true pose: the refinement from a pose off by ~1 px
        // (5 mm, 0.1 deg) must come back to it.
        let k = Intrinsics::new(Matrix3::new(
            500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0,
        ))
        .unwrap();
        let (c, h, w) = (16, 240, 320);
        let data = field(c, h, w);
        let map = FineMap {
            data_hwc: &data,
            hwc: [h, w, c],
            stride_px: 2,
        };
        let truth = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 0.2),
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.01),
        );
        let mut points = Vec::new();
        let mut descriptors = Vec::new();
        let (mut value, mut du, mut dv) = (vec![0f32; c], vec![0f32; c], vec![0f32; c]);
        for i in 0..40 {
            for j in 0..50 {
                let (u, v) = (20.0 + 12.0 * j as f64, 10.0 + 11.5 * i as f64);
                let z = 2.0 + 0.002 * u;
                let ray = k.k_inv * Vector3::new(u, v, 1.0);
                let cam = ray * z;
                let world = truth.inverse_transform_point(&cam.into());
                map.sample(u, v, &mut value, &mut du, &mut dv);
                points.push([world.x, world.y, world.z]);
                descriptors.extend_from_slice(&value);
            }
        }
        let start = perturb(
            &truth,
            &Vector6::new(0.001, -0.0015, 0.0005, 0.005, -0.003, 0.004),
        );
        let refined = refine_featuremetric(&k, &start, &points, &descriptors, &map).unwrap();
        let error = |p: &Isometry3<f64>| {
            let d = p * truth.inverse();
            (d.translation.vector.norm(), d.rotation.angle())
        };
        let (t0, r0) = error(&start);
        let (t1, r1) = error(&refined.pose);
        assert!(t0 > 4e-3 && r0 > 1e-3);
        assert!(t1 < 2e-4 && r1 < 5e-5, "{t1} m, {r1} rad");
        assert!(refined.cost_after < 0.01 * refined.cost_before);
        assert_eq!(refined.points, 2000);
    }

    #[test]
    fn too_few_points_refine_nothing_and_a_map_of_another_image_is_named() {
        let k = Intrinsics::new(Matrix3::new(
            500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0,
        ))
        .unwrap();
        let data = field(4, 240, 320);
        let map = FineMap {
            data_hwc: &data,
            hwc: [240, 320, 4],
            stride_px: 2,
        };
        let points = vec![[0.0, 0.0, 2.0]; MIN_POINTS - 1];
        let descriptors = vec![0.5f32; 4 * points.len()];
        assert!(
            refine_featuremetric(&k, &Isometry3::identity(), &points, &descriptors, &map).is_none()
        );
        assert!(map.check(4, 2, [60, 80]).is_ok());
        let other = map.check(4, 2, [30, 40]).unwrap_err().to_string();
        assert!(other.starts_with("fine: 240x320 at stride 2 px"), "{other}");
        let channels = map.check(32, 2, [60, 80]).unwrap_err().to_string();
        assert!(channels.contains("the bank's 32"), "{channels}");
    }
}
