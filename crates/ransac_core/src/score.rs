//! Soft inlier scoring: score = Σ_j sigmoid(0.5 (e_j − τ)), e_j the smallest
//! reprojection error over pixel j's candidates.
//!
//! This runs h × N × q times per query (256 × 4800 × 10), so hypotheses are scored by a
//! branch-free f32 kernel over blocks of 16 pixels laid out structure-of-arrays, which the
//! compiler vectorises; it is compiled for AVX-512 / AVX2 and picked at run time. The
//! world points are stored relative to their centroid, so f32 keeps sub-millipixel
//! precision even for large scene coordinates. The exact f64 path ([`best_candidates`])
//! serves refinement and the final inlier set.

use nalgebra::{Isometry3, Matrix3, Vector3};
use rayon::prelude::*;

use crate::{Correspondences, Intrinsics};

const LANES: usize = 16;
/// Blocks between checks of the running score against the best complete score.
const BLOCKS_PER_CHECK: usize = 16;
/// Depth below which a point counts as behind the camera.
const MIN_DEPTH: f32 = 1e-6;

#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct PixelBlock {
    u: [f32; LANES],
    v: [f32; LANES],
    /// 1 for a real pixel, 0 for the padding that fills the last block.
    weight: [f32; LANES],
}

#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct PointBlock {
    x: [f32; LANES],
    y: [f32; LANES],
    z: [f32; LANES],
}

/// The correspondences packed for [`PackedScene::score`].
#[derive(Debug, Clone)]
pub struct PackedScene {
    n: usize,
    origin: Vector3<f64>,
    q: usize,
    pixels: Vec<PixelBlock>,
    /// Block-major, then candidate slot.
    points: Vec<PointBlock>,
}

impl PackedScene {
    /// Packs `corr` (centred f32 structure-of-arrays blocks).
    pub fn new(corr: &Correspondences) -> Self {
        let n = corr.len();
        let q = corr.q();
        let mut origin = Vector3::zeros();
        for i in 0..n {
            origin += Vector3::from(corr.slots(i)[0]);
        }
        origin /= n.max(1) as f64;
        let n_blocks = n.div_ceil(LANES);
        let mut pixels = vec![
            PixelBlock {
                u: [0.0; LANES],
                v: [0.0; LANES],
                weight: [0.0; LANES],
            };
            n_blocks
        ];
        // Padding lanes sit at the origin with weight 0: finite, and they add nothing.
        let mut points = vec![
            PointBlock {
                x: [0.0; LANES],
                y: [0.0; LANES],
                z: [0.0; LANES],
            };
            n_blocks * q
        ];
        for i in 0..n {
            let (b, l) = (i / LANES, i % LANES);
            let [u, v] = corr.pixel(i);
            pixels[b].u[l] = u as f32;
            pixels[b].v[l] = v as f32;
            pixels[b].weight[l] = 1.0;
            for (s, p) in corr.slots(i).iter().enumerate() {
                let block = &mut points[b * q + s];
                block.x[l] = (p[0] - origin.x) as f32;
                block.y[l] = (p[1] - origin.y) as f32;
                block.z[l] = (p[2] - origin.z) as f32;
            }
        }
        Self {
            n,
            origin,
            q,
            pixels,
            points,
        }
    }

    /// What the kernels need for the pose `x_cam = rotation · x + translation`: its
    /// projection in f32 for origin-relative points, τ in pixels and the give-up bound.
    fn kernel_args(
        &self,
        k: &Intrinsics,
        rotation: &Matrix3<f64>,
        translation: &Vector3<f64>,
        threshold_px: f64,
        give_up_above: f64,
    ) -> KernelArgs<'_> {
        // P = K [R | t + R·origin] acts on origin-relative points.
        let t = translation + rotation * self.origin;
        KernelArgs {
            p: projection_rows(k, rotation, &t).map(|v| v as f32),
            threshold: threshold_px as f32,
            give_up_above,
            q: self.q,
            pixels: &self.pixels,
            points: &self.points,
        }
    }

    /// The soft outlier count of `x_cam = rotation · x + translation`, or `None` as soon
    /// as it is certain to exceed `give_up_above` (the score only grows pixel by pixel).
    pub fn score(
        &self,
        k: &Intrinsics,
        rotation: &Matrix3<f64>,
        translation: &Vector3<f64>,
        threshold_px: f64,
        give_up_above: f64,
    ) -> Option<f64> {
        let args = self.kernel_args(k, rotation, translation, threshold_px, give_up_above);
        run_widest(Score(&args))
    }

    /// [`Self::score`] of `cam_from_world`, complete; infinite when it is not finite.
    pub(crate) fn pose_score(
        &self,
        k: &Intrinsics,
        cam_from_world: &Isometry3<f64>,
        threshold_px: f64,
    ) -> f64 {
        let rotation = *cam_from_world.rotation.to_rotation_matrix().matrix();
        self.score(
            k,
            &rotation,
            &cam_from_world.translation.vector,
            threshold_px,
            f64::INFINITY,
        )
        .unwrap_or(f64::INFINITY)
    }

    /// Per usable pixel, the f32 squared reprojection error of its best candidate: a fast
    /// screen before exact f64 work (about 1e-4 px off for image-sized errors).
    pub fn min_errors2(&self, k: &Intrinsics, cam_from_world: &Isometry3<f64>) -> Vec<f32> {
        let rotation = *cam_from_world.rotation.to_rotation_matrix().matrix();
        let args = self.kernel_args(k, &rotation, &cam_from_world.translation.vector, 1.0, 0.0);
        let mut out = vec![f32::INFINITY; self.n];
        run_widest(MinErrors(&args, &mut out));
        out
    }
}

struct KernelArgs<'a> {
    p: [f32; 12],
    threshold: f32,
    give_up_above: f64,
    q: usize,
    pixels: &'a [PixelBlock],
    points: &'a [PointBlock],
}

/// A kernel [`run_widest`] compiles for each instruction set: the packed scene's here, and
/// the other cores' hot loops (`query_core`'s feature-metric cost).
pub trait Kernel {
    /// What the kernel returns.
    type Output;
    /// Implementations are `#[inline(always)]`, so that each instruction-set wrapper of
    /// [`run_widest`] gets the kernel compiled for its instruction set.
    fn run(self) -> Self::Output;
}

/// [`score_kernel`].
struct Score<'a>(&'a KernelArgs<'a>);

impl Kernel for Score<'_> {
    type Output = Option<f64>;
    #[inline(always)]
    fn run(self) -> Option<f64> {
        score_kernel(self.0)
    }
}

/// [`min_error_kernel`] into the slice, one value per pixel.
struct MinErrors<'a>(&'a KernelArgs<'a>, &'a mut [f32]);

impl Kernel for MinErrors<'_> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        min_error_kernel(self.0, self.1)
    }
}

/// Runs `kernel` compiled for AVX-512F, else AVX2 with FMA, where the CPU has it.
pub fn run_widest<K: Kernel>(kernel: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512<K: Kernel>(kernel: K) -> K::Output {
            kernel.run()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<K: Kernel>(kernel: K) -> K::Output {
            kernel.run()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F, checked just above.
            return unsafe { avx512(kernel) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { avx2(kernel) };
        }
    }
    kernel.run()
}

/// Every path runs this same IEEE arithmetic (Rust never contracts to FMA on its own),
/// so the score does not depend on which instruction set ran it.
// Lane-index loops over several arrays are what the auto-vectoriser handles best.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn score_kernel(args: &KernelArgs) -> Option<f64> {
    let p = &args.p;
    let tau = args.threshold;
    let mut acc = [0f32; LANES];
    for (b, (pix, pts)) in args
        .pixels
        .iter()
        .zip(args.points.chunks_exact(args.q))
        .enumerate()
    {
        let best = block_min(p, pix, pts);
        for l in 0..LANES {
            let x = 0.5 * (best[l].sqrt() - tau);
            acc[l] += pix.weight[l] * sigmoid(x);
        }
        if (b + 1) % BLOCKS_PER_CHECK == 0 && lane_sum(&acc) > args.give_up_above {
            return None;
        }
    }
    let total = lane_sum(&acc);
    (total <= args.give_up_above).then_some(total)
}

/// Per lane: the smallest squared reprojection error over the block's candidate slots.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn block_min(p: &[f32; 12], pix: &PixelBlock, pts: &[PointBlock]) -> [f32; LANES] {
    let mut best = [f32::INFINITY; LANES];
    for pt in pts {
        for l in 0..LANES {
            let (x, y, z) = (pt.x[l], pt.y[l], pt.z[l]);
            let u = p[0] * x + p[1] * y + p[2] * z + p[3];
            let v = p[4] * x + p[5] * y + p[6] * z + p[7];
            let w = p[8] * x + p[9] * y + p[10] * z + p[11];
            let du = u - pix.u[l] * w;
            let dv = v - pix.v[l] * w;
            let e2 = (du * du + dv * dv) / (w * w);
            let e2 = if w > MIN_DEPTH { e2 } else { f32::INFINITY };
            best[l] = if e2 < best[l] { e2 } else { best[l] };
        }
    }
    best
}

#[inline(always)]
fn min_error_kernel(args: &KernelArgs, out: &mut [f32]) {
    for ((pix, pts), o) in args
        .pixels
        .iter()
        .zip(args.points.chunks_exact(args.q))
        .zip(out.chunks_mut(LANES))
    {
        let best = block_min(&args.p, pix, pts);
        o.copy_from_slice(&best[..o.len()]);
    }
}

#[inline(always)]
fn lane_sum(acc: &[f32; LANES]) -> f64 {
    acc.iter().map(|&a| a as f64).sum()
}

/// 1 / (1 + e^−x) with a polynomial e^x (relative error ~1e-7), branch-free.
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    // Beyond ±80 the sigmoid is 0 or 1 in f32; the clamp also maps ±inf there.
    let x = if x > 80.0 { 80.0 } else { x };
    let x = if x < -80.0 { -80.0 } else { x };
    1.0 / (1.0 + exp_clamped(-x))
}

/// e^x for |x| ≤ 80: 2^n · 2^f with n = round(x log2 e) and |f| ≤ 1/2.
#[inline(always)]
pub(crate) fn exp_clamped(x: f32) -> f32 {
    // Adding 1.5·2^23 rounds to an integer, which then sits in the low mantissa bits.
    const ROUNDER: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E;
    let shifted = t + ROUNDER;
    let n = shifted - ROUNDER;
    let y = (t - n) * std::f32::consts::LN_2;
    let poly = 1.0
        + y * (1.0
            + y * (0.5
                + y * (1.0 / 6.0 + y * (1.0 / 24.0 + y * (1.0 / 120.0 + y * (1.0 / 720.0))))));
    let exponent = (shifted.to_bits() as i32 - 0x4B40_0000 + 127) as u32;
    poly * f32::from_bits(exponent << 23)
}

/// `K [rotation | translation]`, 3 × 4 row-major.
fn projection_rows(
    k: &Intrinsics,
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
) -> [f64; 12] {
    let kr = k.k * rotation;
    let kt = k.k * translation;
    let mut p = [0.0; 12];
    for row in 0..3 {
        for col in 0..3 {
            p[row * 4 + col] = kr[(row, col)];
        }
        p[row * 4 + 3] = kt[row];
    }
    p
}

/// `K [R | t]` as a 3×4 row-major matrix: squared reprojection errors in f64 without
/// per-point quaternion rotations.
#[derive(Debug, Clone, Copy)]
pub struct Projector {
    p: [f64; 12],
}

impl Projector {
    /// `K [R | t]` of `cam_from_world`.
    pub fn new(k: &Intrinsics, cam_from_world: &Isometry3<f64>) -> Self {
        let r = cam_from_world.rotation.to_rotation_matrix();
        Self {
            p: projection_rows(k, r.matrix(), &cam_from_world.translation.vector),
        }
    }

    /// Squared pixel distance of `x_world`'s projection to `pixel`; infinite behind the camera.
    #[inline]
    pub fn error2(&self, x: &[f64; 3], pixel: &[f64; 2]) -> f64 {
        self.pixel(x).map_or(f64::INFINITY, |[u, v]| {
            (u - pixel[0]) * (u - pixel[0]) + (v - pixel[1]) * (v - pixel[1])
        })
    }

    /// The pixel `(u, v)` of `x_world`; `None` behind the camera.
    #[inline]
    pub fn pixel(&self, x: &[f64; 3]) -> Option<[f64; 2]> {
        let p = &self.p;
        let w = p[8] * x[0] + p[9] * x[1] + p[10] * x[2] + p[11];
        if w <= 0.0 {
            return None;
        }
        let u = (p[0] * x[0] + p[1] * x[1] + p[2] * x[2] + p[3]) / w;
        let v = (p[4] * x[0] + p[5] * x[1] + p[6] * x[2] + p[7]) / w;
        Some([u, v])
    }
}

/// Pixels per parallel task of the f64 passes.
pub(crate) const CHUNK: usize = 256;

/// Squared reprojection error of each usable pixel's best candidate and that candidate's
/// slot; `f64::INFINITY` when every candidate is behind the camera. Exact (f64).
pub fn best_candidates(
    corr: &Correspondences,
    k: &Intrinsics,
    cam_from_world: &Isometry3<f64>,
) -> Vec<(f64, usize)> {
    let projector = Projector::new(k, cam_from_world);
    let mut out = vec![(f64::INFINITY, 0); corr.len()];
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, chunk)| {
            for (o, best) in chunk.iter_mut().enumerate() {
                let i = c * CHUNK + o;
                let pixel = corr.pixel(i);
                for (s, x) in corr.candidates(i).iter().enumerate() {
                    let e2 = projector.error2(x, &pixel);
                    if e2 < best.0 {
                        *best = (e2, s);
                    }
                }
            }
        });
    out
}

/// The exact f64 score from [`best_candidates`]' squared errors.
pub fn exact_score(best: &[(f64, usize)], threshold_px: f64) -> f64 {
    best.iter()
        .map(|&(e2, _)| 1.0 / (1.0 + (-0.5 * (e2.sqrt() - threshold_px)).exp()))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::synthetic_case;

    #[test]
    fn fast_exp_matches_std() {
        for i in -800..=800 {
            let x = i as f32 * 0.1;
            let rel = (exp_clamped(x) as f64 / (x as f64).exp() - 1.0).abs();
            // f32 rounding of x·log2(e) costs ~|x|·6e-8 of relative accuracy.
            let allowed = 3e-7 + 1e-7 * x.abs() as f64;
            assert!(rel < allowed, "exp({x}) off by {rel:e}");
        }
        assert_eq!(sigmoid(f32::INFINITY), 1.0);
        assert!(sigmoid(f32::NEG_INFINITY) < 1e-30);
    }

    #[test]
    fn packed_f32_score_matches_exact_f64_score() {
        let (problem, corr, k) = synthetic_case(5);
        let packed = PackedScene::new(&corr);
        let truth = problem.cam_from_world;
        let perturbed = Isometry3::new(
            Vector3::new(0.05, 0.0, -0.02),
            Vector3::new(0.0, 0.02, 0.01),
        ) * truth;
        for pose in [truth, perturbed] {
            let exact = exact_score(&best_candidates(&corr, &k, &pose), 10.0);
            let r = *pose.rotation.to_rotation_matrix().matrix();
            let fast = packed
                .score(&k, &r, &pose.translation.vector, 10.0, f64::INFINITY)
                .unwrap();
            assert!((fast - exact).abs() < 1e-3 * exact, "{fast} vs {exact}");
            assert!(
                packed
                    .score(&k, &r, &pose.translation.vector, 10.0, 0.5 * exact)
                    .is_none()
            );
        }
    }
}
