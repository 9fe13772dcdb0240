//! One query after the networks (docs/design.md §1 "Localization"): the `max_pixels` most
//! confident grid pixels, the one-to-many RANSAC over their leaves' candidates, the
//! descriptor match of every pixel in its leaf with the sub-cell step and the refinement on
//! those matches, its calibrated confidence, the projected match and its refinement (by
//! default only to rescue a pose below `min_confidence`) with that stage's confidence, the
//! larger of the two kept, the camera-model check on the final matches, the feature-metric
//! refinement of the final pose on the extractor's fine map, and the `min_confidence`
//! rejection. [`track`] is a video frame's pose from a prior (`tracking`): the
//! feature-metric refinement alone, from that pose, on the fine map alone.

use std::time::{Duration, Instant};

use rayon::prelude::*;

use descriptor_bank::{LeafBank, PosedCamera, ProjectedOptions, QueryGrid, best_projected_cells};
use nalgebra::{Isometry3, Matrix3, Matrix4};
use ransac_core::{Correspondences, Estimate, Intrinsics};

use crate::confidence::{self, Evidence};
use crate::error::QueryError;
use crate::featuremetric::{FineMap, Refinement, refine_featuremetric, visible_rows};
use crate::grid::{GRID_STRIDE, unit_cells};
use crate::intrinsics::fit_intrinsics;
use crate::options::{LocalizeOptions, ProjectedMatch};
use crate::scene::{Bank, Scene};
use crate::subcell::subcell_shift_cells;
use crate::tracking::track_fine;

/// The networks' outputs for one query at the working size.
#[derive(Debug, Clone, Copy)]
pub struct NetworkOutputs<'a> {
    /// `(C, H/8, W/8)` dense descriptors, row-major, of any scale (matching is by cosine).
    pub features_chw: &'a [f32],
    /// `[C, H/8, W/8]`.
    pub grid_chw: [usize; 3],
    /// `(H/8 · W/8)` leaf of each grid pixel, row-major; negative: none.
    pub leaf: &'a [i64],
    /// `(H/8 · W/8)` the classifier's probability of that leaf.
    pub prob: &'a [f32],
    /// The extractor's fine map, `(H/s, W/s, c)` unit vectors, for the feature-metric
    /// refinement (`None`: skipped).
    pub fine: Option<FineMap<'a>>,
}

impl NetworkOutputs<'_> {
    /// The checks of [`localize`]: the features' and the classifier's outputs.
    fn check(&self, scene: &Scene) -> Result<(), QueryError> {
        let [c, gh, gw] = self.grid_chw;
        let cells = gh * gw;
        if c == 0 || cells == 0 || self.features_chw.len() != c * cells {
            return Err(QueryError::invalid(
                "features",
                format!(
                    "{} values are not {:?}",
                    self.features_chw.len(),
                    self.grid_chw
                ),
            ));
        }
        if let Some(bank) = scene.bank.as_ref().filter(|b| b.channels != c) {
            let reason = format!("{c} channels, the bank's descriptors {}", bank.channels);
            return Err(QueryError::invalid("features", reason));
        }
        let fine_rows = scene.bank.as_ref().and_then(|b| b.fine.as_ref());
        if let (Some(map), Some(rows)) = (self.fine.as_ref(), fine_rows) {
            map.check(rows.channels, rows.stride_px, [gh, gw])?;
        }
        for (arg, len) in [("leaf", self.leaf.len()), ("prob", self.prob.len())] {
            if len != cells {
                let reason = format!("has {len} values, the {gh}x{gw} grid {cells}");
                return Err(QueryError::invalid(arg, reason));
            }
        }
        let n_leaves = scene.n_leaves() as i64;
        if let Some(bad) = self.leaf.iter().find(|&&l| l >= n_leaves) {
            let reason = format!("leaf {bad} is not below the scene's {n_leaves} leaves");
            return Err(QueryError::invalid("leaf", reason));
        }
        Ok(())
    }
}

/// Milliseconds of each stage of one query. [`localize`] fills the stages after the
/// networks and their `total_ms`; the networks' caller adds its own.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timings {
    /// Resize and extractor (the caller's).
    pub extractor_ms: f64,
    /// Classifier decoding (the caller's).
    pub classifier_ms: f64,
    /// Pixel selection and RANSAC.
    pub ransac_ms: f64,
    /// Both match stages: descriptor matching, sub-cell steps and refinements.
    pub match_ms: f64,
    /// Evidence and confidence of both stages, and the rejection.
    pub confidence_ms: f64,
    /// The whole query.
    pub total_ms: f64,
}

/// The pose of one query (`srcloc.localize.Localization`).
#[derive(Debug, Clone, PartialEq)]
pub struct Localization {
    /// camera → world, 4 × 4; `None` when no pose was found or it was rejected.
    pub cam_to_world: Option<Matrix4<f64>>,
    /// The pose found, accepted or not.
    pub estimated_cam_to_world: Option<Matrix4<f64>>,
    /// `(H/8 · W/8)` final inliers over the grid pixels, row-major.
    pub inliers: Vec<bool>,
    /// Number of final inliers.
    pub n_inliers: usize,
    /// The RANSAC's soft outlier score at its pose (NaN without one).
    pub score: f64,
    /// Probability in [0, 1] that the pose is within 5 cm / 5° (0 without a pose).
    pub confidence: f64,
    /// What the confidence was computed from.
    pub evidence: Evidence,
    /// The final matches fit a focal length or principal point that disagrees with K
    /// (`intrinsics::IntrinsicsFit::suspect`); the confidence is then 0.
    pub intrinsics_suspect: bool,
    /// Time per stage.
    pub timings: Timings,
}

impl Localization {
    /// A pose was found but its confidence was below `min_confidence`.
    pub fn rejected(&self) -> bool {
        self.estimated_cam_to_world.is_some() && self.cam_to_world.is_none()
    }
}

/// The pose of one query from its network `outputs` and `k_33`, the intrinsics at the
/// working size (pixels); poses are `cam_from_world` inside (`x ≃ K (R X + t)`), reported as
/// `cam_to_world`. Deterministic for `options.seed` whatever the thread count.
pub fn localize(
    scene: &Scene,
    outputs: &NetworkOutputs<'_>,
    k_33: &Matrix3<f64>,
    options: &LocalizeOptions,
) -> Result<Localization, QueryError> {
    check_request(k_33, options)?;
    outputs.check(scene)?;
    let started = Instant::now();
    let query = Query::new(scene, outputs, k_33, options)?;
    let valid: Vec<usize> = (0..outputs.leaf.len())
        .filter(|&i| outputs.leaf[i] >= 0)
        .collect();
    let keep = query.most_confident(&valid);
    let estimate = query.ransac(&keep)?;
    let ransac_done = Instant::now();
    let mut state = State::after_ransac(&estimate, &keep, outputs.leaf.len());
    let (mut evidence, mut confidence, mut evidence_time) =
        query.match_stages(&estimate, &keep, &valid, &mut state)?;
    let t = Instant::now();
    let intrinsics_suspect = query.check_intrinsics(&state, &mut evidence);
    if intrinsics_suspect {
        confidence = 0.0;
    }
    evidence_time += t.elapsed();
    let clock = Clock {
        started,
        matching: ransac_done,
        evidence_time,
    };
    let found = Found {
        evidence,
        confidence,
        intrinsics_suspect,
        score: estimate.score,
    };
    Ok(query.finish(state, found, clock))
}

/// The pose of one frame of a sequence from `prior_cam_to_world` (camera → world: the
/// previous frame's pose, or a motion model's prediction of this one) and the frame's fine
/// map alone, in place of the whole query: the feature-metric refinement from the prior,
/// coarse to fine, on the bank points visible from it (`tracking::track_fine`), judged by the
/// tracked step's calibrated confidence and rejected below `min_confidence`. Neither the
/// grid descriptors nor the classifier are read, so a caller can skip all of the extractor
/// but its first level, and run the rest only for a frame it must relocalize. K is the one
/// the sequence was localized with (there is no camera-model check). The scene needs a
/// descriptor bank with fine descriptors.
pub fn track(
    scene: &Scene,
    fine: &FineMap<'_>,
    k_33: &Matrix3<f64>,
    prior_cam_to_world: &Isometry3<f64>,
    options: &LocalizeOptions,
) -> Result<Localization, QueryError> {
    check_request(k_33, options)?;
    let Some((bank, fine_rows)) = scene
        .bank
        .as_ref()
        .and_then(|bank| Some((bank, bank.fine.as_ref()?)))
    else {
        return Err(QueryError::invalid(
            "scene",
            "has no descriptor bank with fine descriptors to track with: localize each frame",
        ));
    };
    if let Some(problem) = fine.shape_problem() {
        return Err(QueryError::invalid("fine", problem));
    }
    let [h, w, _] = fine.hwc;
    let (height_px, width_px) = (h * fine.stride_px, w * fine.stride_px);
    if height_px % GRID_STRIDE != 0 || width_px % GRID_STRIDE != 0 {
        let reason = format!(
            "{h}x{w} at stride {} px is not an image of whole {GRID_STRIDE} px cells",
            fine.stride_px
        );
        return Err(QueryError::invalid("fine", reason));
    }
    let grid_hw = [height_px / GRID_STRIDE, width_px / GRID_STRIDE];
    fine.check(fine_rows.channels, fine_rows.stride_px, grid_hw)?;
    let k = Intrinsics::new(*k_33)?;
    let started = Instant::now();
    let prior = prior_cam_to_world.inverse();
    let tracked = ransac_core::in_pool(options.num_threads, || {
        track_fine(&k, k_33, &prior, bank, fine_rows, fine, grid_hw)
    })?;
    let matched = Instant::now();
    let mut evidence = Evidence::default();
    let (mut pose, mut inliers) = (None, vec![false; grid_hw[0] * grid_hw[1]]);
    if let Some(tracked) = tracked {
        evidence.track_points = tracked.points;
        evidence.track_similarity = tracked.similarity;
        evidence.track_agreement = tracked.agreement;
        (pose, inliers) = (Some(tracked.pose), tracked.agreeing_cells);
    }
    let confidence = confidence::track_confidence(&evidence);
    let estimated = pose.map(|pose: Isometry3<f64>| pose.inverse().to_homogeneous());
    let accepted = estimated.is_some() && confidence >= options.min_confidence;
    let done = Instant::now();
    let ms = |a: Instant, b: Instant| 1e3 * (b - a).as_secs_f64();
    Ok(Localization {
        cam_to_world: if accepted { estimated } else { None },
        estimated_cam_to_world: estimated,
        n_inliers: inliers.iter().filter(|v| **v).count(),
        inliers,
        score: f64::NAN,
        confidence,
        evidence,
        intrinsics_suspect: false,
        timings: Timings {
            match_ms: ms(started, matched),
            confidence_ms: ms(matched, done),
            total_ms: ms(started, done),
            ..Timings::default()
        },
    })
}

/// What a query found before the feature-metric refinement: the evidence and confidence of
/// its last stage, the camera-model check's verdict, the RANSAC's score (NaN without one).
struct Found {
    evidence: Evidence,
    confidence: f64,
    intrinsics_suspect: bool,
    score: f64,
}

/// When a query started and its matching began (after the RANSAC, if one ran), and the
/// time its evidence took (reported as `confidence_ms`, not `match_ms`).
struct Clock {
    started: Instant,
    matching: Instant,
    evidence_time: Duration,
}

/// The checks of [`localize`] that need no network outputs, so that a caller can make them
/// before it runs its networks: every option in bounds, and `k_33` finite.
pub fn check_request(k_33: &Matrix3<f64>, options: &LocalizeOptions) -> Result<(), QueryError> {
    options.validate()?;
    if k_33.iter().any(|v| !v.is_finite()) {
        return Err(QueryError::invalid("K", "must be finite"));
    }
    Ok(())
}

/// One query's inputs, borrowed by its stages.
struct Query<'a> {
    scene: &'a Scene,
    outputs: &'a NetworkOutputs<'a>,
    /// `(H/8 · W/8, C)` the outputs' descriptors as contiguous unit rows, made once: every
    /// match stage reads thousands of them (and a fresh 2.4 MB table per stage cost ~2 ms
    /// of page faults and strided reads each).
    unit_hwc: Vec<f32>,
    k: Intrinsics,
    k_33: Matrix3<f64>,
    options: &'a LocalizeOptions,
}

/// A refinement on matches of grid `cells` at `pixels` (after the sub-cell step) to bank
/// `rows`: its pose and which matches are its inliers.
struct Stage {
    pose: Isometry3<f64>,
    cells: Vec<usize>,
    pixels: Vec<[f64; 2]>,
    rows: Vec<usize>,
    inliers: Vec<bool>,
}

impl Stage {
    fn n_inliers(&self) -> usize {
        self.inliers.iter().filter(|v| **v).count()
    }

    /// The `(cell, row)` pairs of its inliers.
    fn inlier_pairs(&self) -> (Vec<usize>, Vec<usize>) {
        (0..self.cells.len())
            .filter(|&j| self.inliers[j])
            .map(|j| (self.cells[j], self.rows[j]))
            .unzip()
    }
}

/// The pose so far, its inliers over the grid, and the descriptor matches in the leaves
/// (pixels, bank rows) where the match refinement ran.
struct State {
    pose: Option<Isometry3<f64>>,
    inliers: Vec<bool>,
    leaf_matches: Option<(Vec<[f64; 2]>, Vec<usize>)>,
}

impl State {
    fn after_ransac(estimate: &Estimate, keep: &[usize], cells: usize) -> Self {
        let mut inliers = vec![false; cells];
        for (&i, &inlier) in keep.iter().zip(&estimate.inliers) {
            inliers[i] = inlier;
        }
        Self {
            pose: estimate.cam_from_world,
            inliers,
            leaf_matches: None,
        }
    }

    /// The stage's pose, and its inliers as the grid's.
    fn adopt(&mut self, stage: &Stage) {
        self.pose = Some(stage.pose);
        self.inliers.iter_mut().for_each(|v| *v = false);
        for (&cell, &inlier) in stage.cells.iter().zip(&stage.inliers) {
            self.inliers[cell] = inlier;
        }
    }
}

impl<'a> Query<'a> {
    /// The query's inputs, with its descriptors made unit rows once and K checked.
    fn new(
        scene: &'a Scene,
        outputs: &'a NetworkOutputs<'a>,
        k_33: &Matrix3<f64>,
        options: &'a LocalizeOptions,
    ) -> Result<Self, QueryError> {
        let [c, gh, gw] = outputs.grid_chw;
        Ok(Self {
            scene,
            outputs,
            unit_hwc: unit_cells(outputs.features_chw, c, gh * gw),
            k: Intrinsics::new(*k_33)?,
            k_33: *k_33,
            options,
        })
    }
}

impl Query<'_> {
    /// The feature-metric refinement of the `state`'s pose, the `min_confidence` rejection
    /// and the result, its stage times from the `clock`.
    fn finish(&self, mut state: State, found: Found, clock: Clock) -> Localization {
        if let Some(refined) = state.pose.and_then(|pose| self.featuremetric(&pose)) {
            state.pose = Some(refined.pose);
        }
        let matched = Instant::now();
        let estimated = state.pose.map(|pose| pose.inverse().to_homogeneous());
        let accepted = estimated.is_some() && found.confidence >= self.options.min_confidence;
        let done = Instant::now();
        let ms = |a: Instant, b: Instant| 1e3 * (b - a).as_secs_f64();
        let evidence_ms = 1e3 * clock.evidence_time.as_secs_f64();
        Localization {
            cam_to_world: if accepted { estimated } else { None },
            estimated_cam_to_world: estimated,
            n_inliers: state.inliers.iter().filter(|v| **v).count(),
            inliers: state.inliers,
            score: found.score,
            confidence: found.confidence,
            evidence: found.evidence,
            intrinsics_suspect: found.intrinsics_suspect,
            timings: Timings {
                ransac_ms: ms(clock.started, clock.matching),
                match_ms: ms(clock.matching, matched) - evidence_ms,
                confidence_ms: ms(matched, done) + evidence_ms,
                total_ms: ms(clock.started, done),
                ..Timings::default()
            },
        }
    }

    /// The match refinement and, where it runs, the projected match after the RANSAC's
    /// `estimate` over the `keep` pixels, moving `state` to each stage's pose: the evidence,
    /// the confidence, and the time spent on the evidence (reported as `confidence_ms`).
    fn match_stages(
        &self,
        estimate: &Estimate,
        keep: &[usize],
        valid: &[usize],
        state: &mut State,
    ) -> Result<(Evidence, f64, Duration), QueryError> {
        let mut evidence = Evidence {
            ransac_pixels: keep.len(),
            ..Evidence::default()
        };
        let mut evidence_time = Duration::ZERO;
        let bank = self.scene.bank.as_ref();
        if let (true, Some(bank), Some(pose)) = (self.options.match_refine, bank, state.pose) {
            if let Some(stage) = self.match_in_leaves(bank, &pose, valid)? {
                state.adopt(&stage);
                state.leaf_matches = Some((stage.pixels.clone(), stage.rows.clone()));
                let t = Instant::now();
                evidence.match_pixels = stage.cells.len();
                evidence.match_inliers = stage.n_inliers();
                evidence.match_similarity = self.inlier_similarity(bank, &stage);
                evidence_time += t.elapsed();
            }
        }
        // The match refinement's confidence is calibrated on the evidence up to here (docs/
        // design.md §1 step 6); the projected match, if it runs, adds its own.
        let t = Instant::now();
        let found = state.pose.is_some();
        evidence.ransac_inliers = if found { estimate.n_inliers } else { 0 };
        evidence.inlier_spread = self.spread(&state.inliers);
        let mut confidence = if found {
            confidence::confidence(&self.scene.calibration, &evidence)
        } else {
            0.0
        };
        evidence_time += t.elapsed();
        if let (true, Some(bank), Some(pose)) = (self.run_projected(confidence), bank, state.pose) {
            if let Some(stage) = self.match_projected(bank, &pose)? {
                state.adopt(&stage);
                let t = Instant::now();
                let projected = self.projected_evidence(bank, &stage, state, &mut evidence);
                confidence = confidence.max(projected);
                evidence_time += t.elapsed();
            }
        }
        Ok((evidence, confidence, evidence_time))
    }

    /// The camera-model check of the final pose on all the descriptor matches in the
    /// leaves (where the options allow it and the match refinement ran), which, unlike the
    /// projected match's, were found without a pose and so without K: its fit into
    /// `evidence`, and whether K is suspect.
    fn check_intrinsics(&self, state: &State, evidence: &mut Evidence) -> bool {
        let (Some(pose), Some((pixels, rows)), Some(bank)) = (
            state.pose,
            state.leaf_matches.as_ref(),
            self.scene.bank.as_ref(),
        ) else {
            return false;
        };
        if !self.options.check_intrinsics {
            return false;
        }
        let points: Vec<[f64; 3]> = rows.iter().map(|&row| bank.points_m3[row]).collect();
        let Some(fit) = fit_intrinsics(
            &self.k,
            &pose,
            &points,
            pixels,
            self.options.match_threshold_px,
        ) else {
            return false;
        };
        let [_, gh, gw] = self.outputs.grid_chw;
        let diagonal_px = (GRID_STRIDE as f64) * (gh as f64).hypot(gw as f64);
        let [dx, dy] = fit.principal_offset_px;
        evidence.focal_ratio = fit.focal_ratio;
        evidence.principal_offset = dx.hypot(dy) / diagonal_px;
        evidence.intrinsics_gain_z = fit.gain_z;
        fit.suspect(diagonal_px)
    }

    /// The feature-metric refinement of `pose` (`featuremetric::refine_featuremetric`) on
    /// the bank rows it sees, where the options, the scene and the query allow it.
    fn featuremetric(&self, pose: &Isometry3<f64>) -> Option<Refinement> {
        let bank = self.scene.bank.as_ref()?;
        let (fine, map) = (bank.fine.as_ref()?, self.outputs.fine.as_ref()?);
        if !self.options.featuremetric {
            return None;
        }
        let outputs = self.outputs;
        let rows = visible_rows(
            &self.k,
            pose,
            &bank.points_m3,
            &bank.rows_mc,
            &self.unit_hwc,
            outputs.grid_chw,
        );
        let (points, descriptors) = fine.gather(&bank.points_m3, &rows);
        // The pool is the one the RANSAC already started for this thread count.
        ransac_core::in_pool(self.options.num_threads, || {
            refine_featuremetric(&self.k, pose, &points, &descriptors, map)
        })
        .ok()
        .flatten()
    }

    /// The pixel centre of row-major grid cell `cell`.
    fn grid_pixel(&self, cell: usize) -> [f64; 2] {
        let gw = self.outputs.grid_chw[2];
        let (i, j) = (cell / gw, cell % gw);
        let half = GRID_STRIDE as f64 / 2.0;
        [
            (GRID_STRIDE * j) as f64 + half,
            (GRID_STRIDE * i) as f64 + half,
        ]
    }

    /// The `max_pixels` cells of `valid` of highest probability, in grid order.
    fn most_confident(&self, valid: &[usize]) -> Vec<usize> {
        let mut keep = valid.to_vec();
        let prob = self.outputs.prob;
        if let Some(max_pixels) = self.options.max_pixels.filter(|&m| keep.len() > m) {
            // A stable sort of −prob: ties keep their grid order.
            keep.sort_by(|&a, &b| {
                prob[b]
                    .partial_cmp(&prob[a])
                    .unwrap_or(std::cmp::Ordering::Equal)
            });
            keep.truncate(max_pixels);
            keep.sort_unstable();
        }
        keep
    }

    /// The one-to-many RANSAC over the `keep` pixels' leaf candidates.
    fn ransac(&self, keep: &[usize]) -> Result<Estimate, QueryError> {
        let pixels: Vec<[f64; 2]> = keep.iter().map(|&i| self.grid_pixel(i)).collect();
        let candidates: Vec<[f64; 3]> = keep
            .iter()
            .flat_map(|&i| self.scene.candidates(self.outputs.leaf[i] as usize))
            .copied()
            .collect();
        let q = self.scene.candidates_per_leaf;
        let corr = Correspondences::new(&pixels, &candidates, q)?;
        Ok(ransac_core::ransac(&corr, &self.k, &self.options.ransac())?)
    }

    /// Every `valid` pixel matched to the most similar bank cell of its leaf — a wrong leaf
    /// gives a far match, which the gate drops — and `pose` refined on those matches.
    fn match_in_leaves(
        &self,
        bank: &Bank,
        pose: &Isometry3<f64>,
        valid: &[usize],
    ) -> Result<Option<Stage>, QueryError> {
        // Every cell at once (a cell without a leaf has none): the cells of `valid`, in order.
        let best = LeafBank::new(&bank.rows_mc, &bank.leaf_starts, bank.channels)?
            .best_cells(&self.unit_hwc, self.outputs.leaf)?;
        let (cells, rows): (Vec<usize>, Vec<usize>) = valid
            .iter()
            .filter_map(|&cell| best[cell].map(|row| (cell, row)))
            .unzip();
        self.refine_on_matches(bank, pose, cells, rows, self.options.match_threshold_px)
    }

    /// Whether the projected match runs after a match-refinement `confidence`.
    fn run_projected(&self, confidence: f64) -> bool {
        match self.options.match_projected {
            ProjectedMatch::Never => false,
            ProjectedMatch::Rescue => {
                self.scene.projected_calibration.is_some()
                    && confidence < self.options.min_confidence
            }
            ProjectedMatch::Always => true,
        }
    }

    /// Every grid pixel matched to the most similar bank cell that `pose` projects near it,
    /// whatever its leaf (`descriptor_bank::best_projected_cells`), and `pose` refined on
    /// those matches.
    fn match_projected(
        &self,
        bank: &Bank,
        pose: &Isometry3<f64>,
    ) -> Result<Option<Stage>, QueryError> {
        let [_, gh, gw] = self.outputs.grid_chw;
        let query_hwk = self.in_bank_basis(bank)?;
        let pose_44 = pose.to_homogeneous();
        let camera = PosedCamera {
            k_33: std::array::from_fn(|i| self.k_33[(i / 3, i % 3)]),
            cam_from_world_34: std::array::from_fn(|i| pose_44[(i / 4, i % 4)]),
        };
        let projected = ProjectedOptions {
            radius_cells: self.options.projected_radius_cells,
            ..ProjectedOptions::default()
        };
        let grid = QueryGrid {
            descriptors: &query_hwk,
            grid_hw: [gh, gw],
            stride_px: GRID_STRIDE as f64,
        };
        let k = bank.basis_width();
        let best = best_projected_cells(
            &bank.rows_mk,
            &bank.points_m3,
            k,
            &grid,
            &camera,
            &projected,
        )?;
        let (cells, rows): (Vec<usize>, Vec<usize>) = best
            .iter()
            .enumerate()
            .filter_map(|(cell, b)| b.map(|row| (cell, row)))
            .unzip();
        self.refine_on_matches(bank, pose, cells, rows, self.options.projected_threshold_px)
    }

    /// `(H/8 · W/8, K)` each cell's unit descriptor in the bank's basis, `basisᵀ q`, in
    /// fixed chunks of cells on the query's pool. Cell-major with the basis row innermost,
    /// it reads both tables in order, where a loop over the `(C, H, W)` features' channels
    /// strode through the output once per channel.
    fn in_bank_basis(&self, bank: &Bank) -> Result<Vec<f32>, QueryError> {
        const CHUNK_CELLS: usize = 256;
        let (c, k) = (bank.channels, bank.basis_width());
        let mut query_hwk = vec![0f32; self.unit_hwc.len() / c * k];
        let project = |(out, unit): (&mut [f32], &[f32])| {
            for (o, q) in out.chunks_exact_mut(k).zip(unit.chunks_exact(c)) {
                for (&v, basis_row) in q.iter().zip(bank.basis_ck.chunks_exact(k)) {
                    for (o, &b) in o.iter_mut().zip(basis_row) {
                        *o += v * b;
                    }
                }
            }
        };
        ransac_core::in_pool(self.options.num_threads, || {
            query_hwk
                .par_chunks_mut(k * CHUNK_CELLS)
                .zip(self.unit_hwc.par_chunks(c * CHUNK_CELLS))
                .for_each(project)
        })?;
        Ok(query_hwk)
    }

    /// `pose` refined on one-to-one matches of grid `cells` to bank `rows` (each pixel moved
    /// to its sub-cell peak first with `match_subcell`); `None` with fewer than 4 matches or
    /// inliers.
    fn refine_on_matches(
        &self,
        bank: &Bank,
        pose: &Isometry3<f64>,
        cells: Vec<usize>,
        rows: Vec<usize>,
        threshold_px: f64,
    ) -> Result<Option<Stage>, QueryError> {
        if cells.len() < 4 {
            return Ok(None);
        }
        let mut pixels: Vec<[f64; 2]> = cells.iter().map(|&i| self.grid_pixel(i)).collect();
        if self.options.match_subcell {
            let bank_nc: Vec<f32> = rows
                .iter()
                .flat_map(|&row| bank.row(row))
                .copied()
                .collect();
            let outputs = self.outputs;
            let shift = subcell_shift_cells(&self.unit_hwc, outputs.grid_chw, &cells, &bank_nc);
            for (p, s) in pixels.iter_mut().zip(&shift) {
                p[0] += GRID_STRIDE as f64 * s[0];
                p[1] += GRID_STRIDE as f64 * s[1];
            }
        }
        let points: Vec<[f64; 3]> = rows.iter().map(|&row| bank.points_m3[row]).collect();
        let corr = Correspondences::new(&pixels, &points, 1)?;
        let refine = self.options.match_refine(threshold_px);
        let refined = ransac_core::refine(&corr, &self.k, pose, &refine, self.options.num_threads)?;
        Ok(refined.cam_from_world.map(|pose| Stage {
            pose,
            cells,
            pixels,
            rows,
            inliers: refined.inliers,
        }))
    }

    /// The projected stage's evidence into `evidence`, and its confidence.
    fn projected_evidence(
        &self,
        bank: &Bank,
        stage: &Stage,
        state: &State,
        evidence: &mut Evidence,
    ) -> f64 {
        evidence.projected_inliers = stage.n_inliers();
        evidence.projected_pixels = stage.cells.len();
        evidence.projected_similarity = self.inlier_similarity(bank, stage);
        evidence.projected_spread = self.spread(&state.inliers);
        self.scene
            .projected_calibration
            .as_ref()
            .map_or(0.0, |calibration| {
                confidence::projected_confidence(calibration, evidence)
            })
    }

    /// The fraction of the calibration's image blocks that hold an inlier.
    fn spread(&self, inliers: &[bool]) -> f64 {
        let [_, gh, gw] = self.outputs.grid_chw;
        confidence::spread(inliers, gh, gw, self.scene.calibration.spread_blocks)
    }

    /// Mean cosine similarity of the stage's inlier cells to their bank rows; 0 without any.
    fn inlier_similarity(&self, bank: &Bank, stage: &Stage) -> f64 {
        let (cells, rows) = stage.inlier_pairs();
        let c = bank.channels;
        let (mut sum, mut n) = (0f64, 0usize);
        for (&cell, &row) in cells.iter().zip(&rows) {
            let q = &self.unit_hwc[cell * c..(cell + 1) * c];
            let dot = q.iter().zip(bank.row(row)).map(|(x, y)| x * y).sum::<f32>();
            sum += f64::from(dot);
            n += 1;
        }
        if n == 0 { 0.0 } else { sum / n as f64 }
    }
}
