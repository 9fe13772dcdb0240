//! The tracked step of a sequence (docs/design.md §1 step 8): a frame's pose from a prior
//! (the motion model's prediction) on the extractor's fine map alone.
//!
//! Between two video frames the camera moves by centimetres, so a prior is within a few
//! pixels of the pose: no classifier, RANSAC or grid match is needed to find it, only the
//! feature-metric refinement (`featuremetric`) from the prior, and the fine map is the
//! cheapest part of the extractor (its first level). The prior's error can exceed that
//! refinement's basin of a pixel or two, so it runs coarse to fine (as PixLoc does): first on
//! the map averaged over 4 × 4 and 2 × 2 of its pixels (each renormalised), whose
//! bilinear cost is the fine cost smoothed over 8 and 4 image pixels, then on the map itself.
//! Which bank points it fits is the projected match's z-buffer of the bank's own points
//! under the prior (`descriptor_bank::visible_rows`); how well the final pose explains them
//! is the evidence of its calibrated confidence.

use descriptor_bank::{PosedCamera, ProjectedOptions, visible_rows};
use nalgebra::{Isometry3, Matrix3};
use ransac_core::Intrinsics;
use ransac_core::score::Projector;

use crate::featuremetric::{FineMap, MAX_POINTS, MIN_POINTS, refine_featuremetric, sample_map};
use crate::grid::GRID_STRIDE;
use crate::scene::{Bank, FineRows};

/// The coarse levels, coarsest first: the map averaged over `factor × factor` of its pixels,
/// fitted on every `step`-th point (a coarser map needs fewer points to fix six parameters,
/// and each costs as much to sample). The fine map itself follows on all points.
const COARSE_LEVELS: [(usize, usize); 2] = [(4, 4), (2, 2)];
/// The height of the image bands the points are sorted by (see [`track_fine`]).
const SORT_BAND_PX: f64 = 4.0;
/// A point agrees with the final pose where the fine map sampled at its projection has this
/// cosine with its descriptor or more.
pub const MIN_FINE_COSINE: f32 = 0.8;

/// What the tracked step found: the pose and its evidence.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracked {
    /// The refined `cam_from_world`.
    pub pose: Isometry3<f64>,
    /// Bank points inside the image at the final pose.
    pub points: usize,
    /// Their mean cosine with the fine map at their projections.
    pub similarity: f64,
    /// The fraction of them that agree ([`MIN_FINE_COSINE`]).
    pub agreement: f64,
    /// `(H/8 · W/8)` the grid cells holding an agreeing point's projection.
    pub agreeing_cells: Vec<bool>,
}

/// The pose of a frame from `prior` (`cam_from_world`) on its fine `map`, whose image is the
/// `grid_hw` grid's; `None` with fewer than [`MIN_POINTS`] visible bank points.
pub fn track_fine(
    k: &Intrinsics,
    k_33: &Matrix3<f64>,
    prior: &Isometry3<f64>,
    bank: &Bank,
    fine_rows: &FineRows,
    map: &FineMap<'_>,
    grid_hw: [usize; 2],
) -> Option<Tracked> {
    let pose_44 = prior.to_homogeneous();
    let camera = PosedCamera {
        k_33: std::array::from_fn(|i| k_33[(i / 3, i % 3)]),
        cam_from_world_34: std::array::from_fn(|i| pose_44[(i / 4, i % 4)]),
    };
    let visible = visible_rows(
        &bank.points_m3,
        grid_hw,
        GRID_STRIDE as f64,
        &camera,
        &ProjectedOptions::default(),
    );
    let every = visible.len().div_ceil(MAX_POINTS).max(1);
    let mut rows: Vec<usize> = visible.into_iter().step_by(every).collect();
    if rows.len() < MIN_POINTS {
        return None;
    }
    // In the order of their landing rows of 4 px: the samplers' reads of the maps then
    // follow each other in memory (bank order jumps across the image).
    let projector = Projector::new(k, prior);
    let (width, height) = (
        (grid_hw[1] * GRID_STRIDE) as f64,
        (grid_hw[0] * GRID_STRIDE) as f64,
    );
    rows.sort_by_cached_key(|&row| {
        let [u, v] = projector.pixel(&bank.points_m3[row]).unwrap_or([0.0, 0.0]);
        let band = |x: f64, size: f64| (x.clamp(0.0, size) / SORT_BAND_PX) as usize;
        (band(v, height), band(u, width))
    });
    let (points, descriptors) = fine_rows.gather(&bank.points_m3, &rows);
    let mut pose = *prior;
    for (factor, step) in COARSE_LEVELS {
        let (data, hwc) = averaged(map, factor);
        let level = FineMap {
            data_hwc: &data,
            hwc,
            stride_px: map.stride_px * factor,
        };
        let level_rows: Vec<usize> = rows.iter().step_by(step).copied().collect();
        let (p, d) = fine_rows.gather(&bank.points_m3, &level_rows);
        if let Some(refined) = refine_featuremetric(k, &pose, &p, &d, &level) {
            pose = refined.pose;
        }
    }
    // The fine level on the points that agree: those hidden, moved or changed since their
    // mapping view would only pull (the match stages' refinement keeps the points whose
    // grid descriptor agrees, for the same reason). The evidence is of all of them.
    let (coarse, agreeing) = evidence(k, pose, &points, &descriptors, map, grid_hw);
    let agreeing_rows: Vec<usize> = agreeing.into_iter().map(|n| rows[n]).collect();
    let (agreeing_points, agreeing_descriptors) = fine_rows.gather(&bank.points_m3, &agreeing_rows);
    let refined = refine_featuremetric(k, &pose, &agreeing_points, &agreeing_descriptors, map);
    Some(match refined {
        Some(refined) => evidence(k, refined.pose, &points, &descriptors, map, grid_hw).0,
        None => coarse,
    })
}

/// `map` averaged over `factor × factor` pixels (the last partial block dropped), each
/// pixel renormalised: `(data, [H / factor, W / factor, C])`.
fn averaged(map: &FineMap<'_>, factor: usize) -> (Vec<f32>, [usize; 3]) {
    use rayon::prelude::*;
    let [_, w, c] = map.hwc;
    let (ph, pw) = (map.hwc[0] / factor, w / factor);
    let mut out = vec![0f32; ph * pw * c];
    out.par_chunks_exact_mut(pw * c)
        .enumerate()
        .for_each(|(i, out_row)| {
            for di in 0..factor {
                let src = &map.data_hwc[((i * factor + di) * w) * c..][..pw * factor * c];
                for (o, block) in out_row
                    .chunks_exact_mut(c)
                    .zip(src.chunks_exact(factor * c))
                {
                    for px in block.chunks_exact(c) {
                        for (o, &v) in o.iter_mut().zip(px) {
                            *o += v;
                        }
                    }
                }
            }
            for px in out_row.chunks_exact_mut(c) {
                let norm = px.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
                px.iter_mut().for_each(|v| *v /= norm);
            }
        });
    (out, [ph, pw, c])
}

/// How well `pose` explains the points: each one inside the image compared with the fine
/// map at its projection; with the indices of those that agree.
fn evidence(
    k: &Intrinsics,
    pose: Isometry3<f64>,
    points: &[[f64; 3]],
    descriptors: &[f32],
    map: &FineMap<'_>,
    [gh, gw]: [usize; 2],
) -> (Tracked, Vec<usize>) {
    let c = map.hwc[2];
    let (width, height) = ((gw * GRID_STRIDE) as f64, (gh * GRID_STRIDE) as f64);
    let projector = Projector::new(k, &pose);
    let (inside, pixels): (Vec<usize>, Vec<[f64; 2]>) = points
        .iter()
        .enumerate()
        .filter_map(|(n, x)| {
            let [u, v] = projector.pixel(x)?;
            let inside = (0.0..width).contains(&u) && (0.0..height).contains(&v);
            inside.then_some((n, [u, v]))
        })
        .unzip();
    let samples = sample_map(map, &pixels);
    let mut agreeing_cells = vec![false; gh * gw];
    let (mut sum, mut agreeing) = (0f64, Vec::new());
    for ((&n, sample), [u, v]) in inside.iter().zip(samples.chunks_exact(c)).zip(&pixels) {
        let d = &descriptors[n * c..][..c];
        let dot: f32 = sample.iter().zip(d).map(|(a, b)| a * b).sum();
        let norm = sample.iter().map(|a| a * a).sum::<f32>().sqrt().max(1e-12);
        let cosine = dot / norm;
        sum += f64::from(cosine);
        if cosine >= MIN_FINE_COSINE {
            agreeing.push(n);
            let cell = (*v as usize / GRID_STRIDE).min(gh - 1) * gw
                + (*u as usize / GRID_STRIDE).min(gw - 1);
            agreeing_cells[cell] = true;
        }
    }
    let n = inside.len().max(1) as f64;
    let tracked = Tracked {
        pose,
        points: inside.len(),
        similarity: sum / n,
        agreement: agreeing.len() as f64 / n,
        agreeing_cells,
    };
    (tracked, agreeing)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::featuremetric::tests::sinusoid_field;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A field with the two scales of a real fine map: half the channels vary over tens of
    /// its pixels, half over three to six, whose many local minima trap a refinement on
    /// this map alone.
    fn two_scale_field(c: usize, h: usize, w: usize) -> Vec<f32> {
        sinusoid_field(c, h, w, |ch| {
            let base = if ch % 2 == 0 { 0.06 } else { 1.1 };
            (
                base * (1.0 + 0.13 * ch as f32),
                base * (1.0 + 0.11 * ((ch * 7) % 5) as f32),
            )
        })
    }

    /// A bank of points on a wall 2-3 m in front of `truth`'s camera, one per 6 px, each
    /// with the fine map's value at its projection as its fine row; the bank's grid rows are
    /// not read by the tracked step.
    fn wall_bank(k: &Intrinsics, truth: &Isometry3<f64>, map: &FineMap<'_>) -> (Bank, FineRows) {
        let c = map.hwc[2];
        let mut points_m3 = Vec::new();
        let mut pixels = Vec::new();
        for i in 0..78 {
            for j in 0..105 {
                let (u, v) = (6.0 + 6.0 * j as f64, 6.0 + 6.0 * i as f64);
                let cam = (k.k_inv * Vector3::new(u, v, 1.0)) * (2.0 + 0.0015 * u);
                let world = truth.inverse_transform_point(&cam.into());
                points_m3.push([world.x, world.y, world.z]);
                pixels.push([u, v]);
            }
        }
        let mut rows_mc = sample_map(map, &pixels);
        for row in rows_mc.chunks_exact_mut(c) {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= norm);
        }
        let fine = FineRows {
            rows_mc,
            channels: c,
            stride_px: map.stride_px,
        };
        let bank = Bank {
            rows_mc: Vec::new(),
            rows_mk: Vec::new(),
            basis_ck: Vec::new(),
            points_m3,
            leaf_starts: vec![0],
            channels: c,
            fine: None,
        };
        (bank, fine)
    }

    #[test]
    fn a_prior_centimetres_off_returns_to_the_pose_and_a_wrong_one_disagrees() {
        // 2 cm and 1 deg off is ~5 px at 2 m: outside the fine map's basin of a pixel or two,
        // inside the 4 x 4 level's.
        let k_33 = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let k = Intrinsics::new(k_33).unwrap();
        let (c, h, w) = (16, 240, 320);
        let data = two_scale_field(c, h, w);
        let map = FineMap {
            data_hwc: &data,
            hwc: [h, w, c],
            stride_px: 2,
        };
        let truth = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 0.2),
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.01),
        );
        let (bank, fine) = wall_bank(&k, &truth, &map);
        let off = |t: [f64; 3], r: [f64; 3]| {
            Isometry3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
            ) * truth
        };
        let error = |p: &Isometry3<f64>| {
            let d = p * truth.inverse();
            (d.translation.vector.norm(), d.rotation.angle().to_degrees())
        };
        let prior = off([0.012, -0.01, 0.012], [0.01, -0.01, 0.008]);
        let (t0, r0) = error(&prior);
        assert!(t0 > 0.019 && r0 > 0.9, "{t0} m, {r0} deg");
        let tracked = track_fine(&k, &k_33, &prior, &bank, &fine, &map, [60, 80]).unwrap();
        let (t1, r1) = error(&tracked.pose);
        assert!(t1 < 1e-3 && r1 < 0.02, "{t1} m, {r1} deg");
        let (agreement, similarity) = (tracked.agreement, tracked.similarity);
        assert!(
            agreement > 0.99 && similarity > 0.99,
            "{agreement}, {similarity}"
        );
        let cells = tracked.agreeing_cells.iter().filter(|a| **a).count();
        assert!(
            tracked.points > 3000 && cells > 2000,
            "{} points, {cells}",
            tracked.points
        );

        // 30 cm and 10 deg off is outside every level's basin: the points land on other
        // values of the field.
        let wrong = off([0.2, 0.15, -0.15], [0.1, 0.12, -0.08]);
        let lost = track_fine(&k, &k_33, &wrong, &bank, &fine, &map, [60, 80]).unwrap();
        assert!(error(&lost.pose).0 > 0.05);
        assert!(lost.agreement < 0.5, "{:?}", lost.agreement);
    }

    #[test]
    fn a_prior_that_sees_too_few_bank_points_tracks_nothing() {
        let k_33 = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let k = Intrinsics::new(k_33).unwrap();
        let data = two_scale_field(4, 240, 320);
        let map = FineMap {
            data_hwc: &data,
            hwc: [240, 320, 4],
            stride_px: 2,
        };
        let truth = Isometry3::identity();
        let (bank, fine) = wall_bank(&k, &truth, &map);
        // Turned around: the wall is behind the camera.
        let away = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI, 0.0),
        );
        assert!(track_fine(&k, &k_33, &away, &bank, &fine, &map, [60, 80]).is_none());
    }
}
