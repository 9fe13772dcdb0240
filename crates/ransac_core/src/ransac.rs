//! One-to-many PnP-RANSAC: P3P hypotheses from random candidates, soft inlier scoring,
//! refinement of the winner.

use std::time::Instant;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::estimate::{Estimate, Stats, in_pool, ms_since, orthonormalized};
use crate::p3p::{P3pPose, p3p_with};
use crate::refine::{coarse_refine, refine_pose_after};
use crate::score::PackedScene;
use crate::{Correspondences, Intrinsics, RansacError, RansacOptions};

/// Robust pose from one-to-many correspondences. Deterministic for a seed whatever the
/// thread count: hypothesis `i` draws from its own ChaCha stream `(seed, i)` and the winner
/// is the lowest score, ties to the lowest index.
pub fn ransac(
    corr: &Correspondences,
    k: &Intrinsics,
    options: &RansacOptions,
) -> Result<Estimate, RansacError> {
    options.validate()?;
    let start = Instant::now();
    let mut estimate = in_pool(options.num_threads, || run(corr, k, options))?;
    estimate.stats.time_ms = ms_since(start);
    Ok(estimate)
}

fn run(corr: &Correspondences, k: &Intrinsics, options: &RansacOptions) -> Estimate {
    let mut stats = Stats::default();
    let start = Instant::now();
    let sampler = Sampler::new(corr, k, options);
    let samples: Vec<(Option<P3pPose>, usize)> = (0..options.hypotheses)
        .into_par_iter()
        .map(|i| sampler.sample(i as u64))
        .collect();
    stats.sample_ms = ms_since(start);
    for (h, tries) in &samples {
        stats.samples_drawn += tries;
        stats.samples_rejected += tries - usize::from(h.is_some());
        stats.hypotheses_scored += usize::from(h.is_some());
        stats.hypotheses_failed += usize::from(h.is_none());
    }

    let start = Instant::now();
    let packed = PackedScene::new(corr);
    let ranked = ranked_by_score(&score_hypotheses(&samples, &packed, k, options));
    stats.score_ms = ms_since(start);
    let to_pose = |i: usize| {
        let h = samples[i].0.as_ref().expect("scored hypotheses exist");
        orthonormalized(&Isometry3::from_parts(
            Translation3::from(h.translation),
            UnitQuaternion::from_matrix(&h.rotation),
        ))
    };
    let mut pose = ranked.first().map(|&(i, _)| to_pose(i));
    let polished =
        options.refine.refine_iters > 0 && options.local_optimization > 1 && ranked.len() > 1;
    let start = Instant::now();
    if polished {
        // Minimal sets from quantised candidates are rough: the best raw score is not
        // always the best basin. Polish the leading few briefly and keep the best.
        let leaders: Vec<(f64, Isometry3<f64>)> = ranked
            .par_iter()
            .take(options.local_optimization)
            .map(|&(i, _)| coarse_refine(corr, &packed, k, &to_pose(i), options.threshold_px(), 2))
            .collect();
        pose = leaders
            .iter()
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|&(_, p)| p);
    }
    stats.polish_ms = ms_since(start);
    let start = Instant::now();
    if let Some(p) = pose.filter(|_| options.refine.refine_iters > 0) {
        let refine = &options.refine;
        let centroid_rounds = if polished { 0 } else { refine.refine_iters / 4 };
        let refined = refine_pose_after(corr, &packed, k, &p, refine, centroid_rounds);
        stats.refine_iterations = refined.as_ref().map_or(0, |r| r.rounds);
        // Refinement never returns a pose scoring worse than its start; it returns none
        // only when the start has fewer than four inliers, and the start is kept then.
        if let Some(r) = refined {
            pose = Some(orthonormalized(&r.cam_from_world));
        }
    }
    stats.refine_ms = ms_since(start);
    let mut estimate = Estimate::at(corr, k, pose, options.threshold_px());
    estimate.stats = stats;
    estimate
}

/// (hypothesis index, score) of the scored hypotheses, best (lowest) first, ties by index.
fn ranked_by_score(scores: &[Option<f64>]) -> Vec<(usize, f64)> {
    let mut ranked: Vec<(usize, f64)> = scores
        .iter()
        .enumerate()
        .filter_map(|(i, s)| s.map(|s| (i, s)))
        .collect();
    ranked.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    ranked
}

/// Hypotheses scored in fixed chunks; a chunk may abandon a hypothesis once its partial
/// score exceeds the `local_optimization`-th best complete score of the chunks before it.
/// That bound depends only on the chunk order, never on thread scheduling, and it can only
/// abandon hypotheses outside the overall top `local_optimization`, so the ranked leaders
/// that local optimisation polishes are the same at any thread count.
fn score_hypotheses(
    samples: &[(Option<P3pPose>, usize)],
    packed: &PackedScene,
    k: &Intrinsics,
    options: &RansacOptions,
) -> Vec<Option<f64>> {
    const CHUNK: usize = 32;
    let keep = options.local_optimization.max(1);
    let mut scores: Vec<Option<f64>> = Vec::with_capacity(samples.len());
    let mut bound = f64::INFINITY;
    for chunk in samples.chunks(CHUNK) {
        let chunk_scores: Vec<Option<f64>> = chunk
            .par_iter()
            .map(|(h, _)| {
                let h = h.as_ref()?;
                packed.score(
                    k,
                    &h.rotation,
                    &h.translation,
                    options.threshold_px(),
                    bound,
                )
            })
            .collect();
        scores.extend(chunk_scores);
        let mut complete: Vec<f64> = scores.iter().flatten().copied().collect();
        if complete.len() >= keep {
            let (_, kth, _) = complete.select_nth_unstable_by(keep - 1, f64::total_cmp);
            bound = *kth;
        }
    }
    scores
}

/// What every hypothesis draws its minimal sets from.
struct Sampler<'a> {
    corr: &'a Correspondences,
    k: &'a Intrinsics,
    /// Each pixel's unit viewing ray in the camera frame.
    bearings: Vec<Vector3<f64>>,
    options: &'a RansacOptions,
}

impl<'a> Sampler<'a> {
    fn new(corr: &'a Correspondences, k: &'a Intrinsics, options: &'a RansacOptions) -> Self {
        let bearings = corr
            .pixels()
            .iter()
            .map(|&[u, v]| (k.k_inv * Vector3::new(u, v, 1.0)).normalize())
            .collect();
        Self {
            corr,
            k,
            bearings,
            options,
        }
    }

    /// [`Self::sample_portable`] compiled for AVX2 where the CPU has it. Rust never
    /// contracts to FMA by itself and the math functions are the same, so both paths give
    /// identical bits.
    fn sample(&self, index: u64) -> (Option<P3pPose>, usize) {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            fn avx2(sampler: &Sampler<'_>, index: u64) -> (Option<P3pPose>, usize) {
                sampler.sample_portable(index)
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                return unsafe { avx2(self, index) };
            }
        }
        self.sample_portable(index)
    }

    /// Draws minimal sets for hypothesis `index` until one passes the 4-point check: P3P
    /// on a random candidate of each of three pixels, the fourth pixel within τ through its
    /// best candidate, as the score takes it: checking only a random one of its candidates
    /// passes far fewer sets per P3P solve (docs/measurements-rust.md), and P3P is most of
    /// the sampling time.
    /// Returns the pose (if any) and the number of sets drawn.
    #[inline(always)]
    fn sample_portable(&self, index: u64) -> (Option<P3pPose>, usize) {
        let (corr, k, bearings, options) = (self.corr, self.k, &self.bearings, self.options);
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        rng.set_stream(index);
        let n = corr.len();
        let tau2 = options.threshold_px() * options.threshold_px();
        for tries in 1..=options.max_sample_tries {
            let mut pick = [0usize; 4];
            for j in 0..4 {
                pick[j] = loop {
                    let c = rng.random_range(0..n);
                    if !pick[..j].contains(&c) {
                        break c;
                    }
                };
            }
            let points = [0, 1, 2].map(|j| {
                let cands = corr.candidates(pick[j]);
                Vector3::from(cands[rng.random_range(0..cands.len())])
            });
            let rays = [bearings[pick[0]], bearings[pick[1]], bearings[pick[2]]];
            let solutions = p3p_with(&rays, &points, false);
            let [u4, v4] = corr.pixel(pick[3]);
            let mut best: Option<(f64, usize)> = None;
            for (s, sol) in solutions.as_slice().iter().enumerate() {
                let e2_of = |x: &Vector3<f64>, [u, v]: [f64; 2]| {
                    let p_cam = Point3::from(sol.rotation * x + sol.translation);
                    k.project(&p_cam)
                        .map_or(f64::INFINITY, |uv| (uv.x - u).powi(2) + (uv.y - v).powi(2))
                };
                // The fourth pixel first, through the best of its candidates (as the score
                // takes it): the other three fit by construction, up to rounding.
                let mut worst = corr.candidates(pick[3]).iter().fold(f64::INFINITY, |m, x| {
                    m.min(e2_of(&Vector3::from(*x), [u4, v4]))
                });
                if worst >= tau2 {
                    continue;
                }
                for j in 0..3 {
                    worst = worst.max(e2_of(&points[j], corr.pixel(pick[j])));
                    if worst >= tau2 {
                        break;
                    }
                }
                if worst < tau2 && best.is_none_or(|(b, _)| worst < b) {
                    best = Some((worst, s));
                }
            }
            if let Some((_, s)) = best {
                let sol = solutions.as_slice()[s];
                // The P3P rotation is orthonormal to rounding; snap it so scores use a rotation.
                let rotation =
                    *Rotation3::from_matrix_eps(&sol.rotation, 1e-12, 20, Rotation3::identity())
                        .matrix();
                return (
                    Some(P3pPose {
                        rotation,
                        translation: sol.translation,
                    }),
                    tries,
                );
            }
        }
        (None, options.max_sample_tries)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RefineOptions;
    use crate::test_support::{k_525, synthetic_case};

    fn errors(found: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
        let centre = |p: &Isometry3<f64>| p.inverse().translation.vector;
        (
            (centre(found) - centre(truth)).norm(),
            found.rotation.angle_to(&truth.rotation).to_degrees(),
        )
    }

    #[test]
    fn early_abandonment_keeps_the_leaders_that_local_optimisation_polishes() {
        let (_, corr, k) = synthetic_case(0);
        let options = RansacOptions::default();
        let sampler = Sampler::new(&corr, &k, &options);
        let samples: Vec<(Option<P3pPose>, usize)> = (0..options.hypotheses)
            .map(|i| sampler.sample(i as u64))
            .collect();
        let packed = PackedScene::new(&corr);
        let leaders = |scores: Vec<Option<f64>>| {
            let mut ranked = ranked_by_score(&scores);
            ranked.truncate(options.local_optimization);
            ranked
        };
        let exhaustive: Vec<Option<f64>> = samples
            .iter()
            .map(|(h, _)| {
                let h = h.as_ref()?;
                packed.score(&k, &h.rotation, &h.translation, 10.0, f64::INFINITY)
            })
            .collect();
        let chunked = score_hypotheses(&samples, &packed, &k, &options);
        assert!(
            chunked.iter().filter(|s| s.is_none()).count()
                > exhaustive.iter().filter(|s| s.is_none()).count()
        );
        assert_eq!(leaders(chunked), leaders(exhaustive));
    }

    #[test]
    fn finds_the_pose_at_30_percent_inliers() {
        // The accuracy over 200 seeds is in docs/measurements-rust.md.
        let mut close = 0;
        for seed in 0..10 {
            let (problem, corr, k) = synthetic_case(seed);
            let est = ransac(&corr, &k, &RansacOptions::default()).unwrap();
            let (t, r) = errors(&est.cam_from_world.unwrap(), &problem.cam_from_world);
            close += usize::from(t < 0.05 && r < 1.5);
            if t > 0.05 {
                continue;
            }
            // The inlier set is nearly the one of the true pose, and nearly only true inliers.
            let at_truth = Estimate::at(&corr, &k, Some(problem.cam_from_world), 10.0);
            let both = |a: &[bool], b: &[bool]| a.iter().zip(b).filter(|(x, y)| **x && **y).count();
            let n = est.n_inliers as f64;
            assert!(both(&est.inliers, &at_truth.inliers) as f64 > 0.8 * at_truth.n_inliers as f64);
            assert!(both(&est.inliers, &problem.is_inlier) as f64 > 0.95 * n);
        }
        assert!(close >= 9, "only {close}/10 within 5 cm and 1.5°");
    }

    #[test]
    fn identical_whatever_the_thread_count() {
        let (_, corr, k) = synthetic_case(9);
        let run = |threads| {
            ransac(
                &corr,
                &k,
                &RansacOptions {
                    num_threads: Some(threads),
                    refine: RefineOptions {
                        refine_iters: 0,
                        ..Default::default()
                    },
                    ..Default::default()
                },
            )
            .unwrap()
        };
        let one = run(1);
        for threads in [2, 3, 7] {
            let other = run(threads);
            assert_eq!(one.cam_from_world, other.cam_from_world);
            assert_eq!(one.score.to_bits(), other.score.to_bits());
            assert_eq!(one.inliers, other.inliers);
            assert_eq!(one.stats.samples_drawn, other.stats.samples_drawn);
        }
    }

    #[test]
    fn no_consistent_minimal_set_gives_no_pose_not_an_error() {
        // Four pixels, the fourth 200 px off its point: every 4-point check fails.
        let k = Intrinsics::new(k_525()).unwrap();
        let points = [
            [0.0, 0.0, 2.0],
            [0.5, 0.1, 2.5],
            [-0.3, 0.4, 3.0],
            [0.2, -0.5, 2.2],
        ];
        let mut pixels: Vec<[f64; 2]> = points
            .iter()
            .map(|x| {
                let uv = k.project(&Point3::from(*x)).unwrap();
                [uv.x, uv.y]
            })
            .collect();
        pixels[3][0] += 200.0;
        let corr = Correspondences::new(&pixels, &points, 1).unwrap();
        let options = RansacOptions {
            hypotheses: 4,
            max_sample_tries: 50,
            ..Default::default()
        };
        let est = ransac(&corr, &k, &options).unwrap();
        assert!(est.cam_from_world.is_none());
        assert_eq!((est.n_inliers, est.stats.hypotheses_scored), (0, 0));
        assert_eq!(est.stats.samples_rejected, 4 * 50);
        assert!(est.score.is_nan() && est.inliers.iter().all(|&b| !b));
        // With the fourth pixel consistent again, the same call finds the pose.
        pixels[3][0] -= 200.0;
        let corr = Correspondences::new(&pixels, &points, 1).unwrap();
        let est = ransac(&corr, &k, &options).unwrap();
        assert!(pose_error(&est.cam_from_world.unwrap(), &Isometry3::identity()) < 1e-6);
        assert_eq!(est.n_inliers, 4);
    }

    /// 50 pixels seeing their points exactly, each with a decoy 1.1 m away, `x + sign_i ·
    /// (1, −0.5, 0)`: the centroid the polishing rounds match to is 0.56 m from both.
    fn exact_pixels_with_decoys(
        sign: impl Fn(usize) -> f64,
    ) -> (Correspondences, Intrinsics, Isometry3<f64>) {
        let k = Intrinsics::new(k_525()).unwrap();
        let truth = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.05, -0.1, 0.02));
        let world_from_cam = truth.inverse();
        let (mut pixels, mut candidates) = (Vec::new(), Vec::new());
        for i in 0..50 {
            let a = i as f64;
            let x_cam = Point3::new(
                (a * 0.37).sin(),
                0.7 * (a * 0.91).cos(),
                3.0 + (a * 0.13).sin(),
            );
            let uv = k.project(&x_cam).unwrap();
            pixels.push([uv.x, uv.y]);
            let x = world_from_cam * x_cam;
            let s = sign(i);
            candidates.push([x.x, x.y, x.z]);
            candidates.push([x.x + s, x.y - 0.5 * s, x.z]);
        }
        (
            Correspondences::new(&pixels, &candidates, 2).unwrap(),
            k,
            truth,
        )
    }

    #[test]
    fn polishing_never_loses_an_exact_pose_to_far_apart_candidates() {
        // Found by review: fitting candidate centroids moved an exact hypothesis off all
        // its inliers, and the default options returned no pose.
        let d = RansacOptions::default();
        let variants = [
            d,
            RansacOptions {
                num_threads: Some(3),
                ..d
            },
            RansacOptions {
                local_optimization: 0,
                ..d
            },
            RansacOptions {
                refine: RefineOptions {
                    refine_iters: 0,
                    ..d.refine
                },
                ..d
            },
        ];
        // Alternating decoys: only the true pose explains every pixel.
        let (corr, k, truth) = exact_pixels_with_decoys(|i| if i % 2 == 0 { 1.0 } else { -1.0 });
        for options in variants {
            let est = ransac(&corr, &k, &options).unwrap();
            let pose = est.cam_from_world.expect("the exact pose");
            let err = pose_error(&pose, &truth);
            assert!(err < 1e-9, "{options:?}: {err:e}");
            assert_eq!(est.n_inliers, 50);
            assert!(est.best_candidate.iter().all(|&s| s == 0));
        }
        let refined = crate::refine(&corr, &k, &truth, &RefineOptions::default(), None).unwrap();
        assert!(pose_error(&refined.cam_from_world.unwrap(), &truth) < 1e-9);
        assert_eq!(refined.n_inliers, 50);
        // The reported case, one shared offset: the decoys are the true points moved
        // rigidly, so the camera moved by the offset explains every pixel exactly too.
        let (corr, k, truth) = exact_pixels_with_decoys(|_| 1.0);
        let shift = Vector3::new(1.0, -0.5, 0.0);
        let decoy_pose = truth * Translation3::from(-shift);
        for options in variants {
            let est = ransac(&corr, &k, &options).unwrap();
            let pose = est.cam_from_world.expect("an exact pose");
            let err = pose_error(&pose, &truth).min(pose_error(&pose, &decoy_pose));
            assert!(err < 1e-9, "{options:?}: {err:e}");
            assert_eq!(est.n_inliers, 50);
            let slot = est.best_candidate[0];
            assert!(est.best_candidate.iter().all(|&s| s == slot));
        }
    }

    fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        crate::lm::pose_change(a, b)
    }
}
