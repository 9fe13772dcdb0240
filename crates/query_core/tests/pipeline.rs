//! `localize` on a synthetic room whose true pose is known: each grid pixel is its own leaf,
//! half of them given a wrong leaf's candidates, and the bank holds each pixel's true surface
//! point under a descriptor equal to the pixel's own, so that the match refinement sees exact
//! correspondences.

use nalgebra::Matrix4;
use query_core::confidence::FITTED;
use query_core::{
    Bank, Calibration, LocalizeOptions, NetworkOutputs, ProjectedCalibration, QueryError, Scene,
    localize,
};
use ransac_core::synthetic::{SyntheticOptions, SyntheticProblem, synthetic_problem};

const CHANNELS: usize = 8;
const GRID: [usize; 2] = [60, 80];

/// Deterministic int8 codes, none all zero.
fn codes(n: usize) -> Vec<i8> {
    let mut state = 12345u64;
    (0..n * CHANNELS)
        .map(|i| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let v = ((state >> 33) % 255) as i64 - 127;
            if i % CHANNELS == 0 && v == 0 {
                1
            } else {
                v as i8
            }
        })
        .collect()
}

struct Room {
    problem: SyntheticProblem,
    scene: Scene,
    features_chw: Vec<f32>,
    leaf: Vec<i64>,
    prob: Vec<f32>,
}

fn room() -> Room {
    let problem = synthetic_problem(&SyntheticOptions {
        seed: 3,
        inlier_ratio: 0.5,
        q: 10,
        noise_px: 0.0,
        ..SyntheticOptions::default()
    })
    .unwrap();
    let n = problem.pixels.len();
    assert_eq!(n, GRID[0] * GRID[1]);
    let identity: Vec<f32> = (0..CHANNELS * CHANNELS)
        .map(|i| f32::from(u8::from(i % (CHANNELS + 1) == 0)))
        .collect();
    let codes = codes(n);
    let leaf_starts = (0..=n).collect();
    let bank = Bank::decode(
        &codes,
        identity,
        CHANNELS,
        problem.points_world.clone(),
        leaf_starts,
    )
    .unwrap();
    // Each cell's descriptor is its bank row: channel-major, as the extractor writes it.
    let mut features_chw = vec![0f32; CHANNELS * n];
    for cell in 0..n {
        for (ch, &v) in bank.row(cell).iter().enumerate() {
            features_chw[ch * n + cell] = v;
        }
    }
    let scene = Scene::new(
        problem.candidates.clone(),
        problem.q,
        Some(bank),
        Calibration::default(),
        Some(ProjectedCalibration::default()),
    )
    .unwrap();
    Room {
        problem,
        scene,
        features_chw,
        leaf: (0..n as i64).collect(),
        prob: vec![1.0; n],
    }
}

impl Room {
    fn outputs(&self) -> NetworkOutputs<'_> {
        NetworkOutputs {
            features_chw: &self.features_chw,
            grid_chw: [CHANNELS, GRID[0], GRID[1]],
            leaf: &self.leaf,
            prob: &self.prob,
            fine: None,
        }
    }

    fn truth_cam_to_world(&self) -> Matrix4<f64> {
        self.problem.cam_from_world.inverse().to_homogeneous()
    }
}

#[test]
fn exact_matches_give_the_true_pose_and_every_pixel_as_an_inlier() {
    let room = room();
    let options = LocalizeOptions {
        match_subcell: false, // random neighbours would move the exact pixels
        num_threads: Some(2),
        ..LocalizeOptions::default()
    };
    let found = localize(&room.scene, &room.outputs(), &room.problem.k, &options).unwrap();
    let pose = found.estimated_cam_to_world.expect("a pose");
    assert!(
        (pose - room.truth_cam_to_world()).abs().max() < 1e-9,
        "{pose}"
    );
    let n = room.leaf.len();
    assert_eq!(found.evidence.match_pixels, n);
    assert_eq!(found.evidence.match_inliers, n);
    assert_eq!(found.n_inliers, n);
    assert!((found.evidence.match_similarity - 1.0).abs() < 1e-5);
    assert_eq!(found.evidence.inlier_spread, 1.0);
    assert_eq!(found.evidence.ransac_pixels, 2000); // max_pixels of the default
    // The logistic of the fitted weights over this evidence, written out.
    let ev = &found.evidence;
    let w = |name: &str| FITTED.iter().find(|(n, _)| *n == name).unwrap().1;
    let z = w("log_match_inliers") * (n as f64 + 1.0).ln()
        + w("match_inlier_fraction")
        + w("match_similarity") * ev.match_similarity
        + w("inlier_spread")
        + w("log_ransac_inliers") * (ev.ransac_inliers as f64 + 1.0).ln()
        + w("ransac_inlier_fraction") * ev.ransac_inliers as f64 / 2000.0
        + w("intercept");
    assert!((found.confidence - 1.0 / (1.0 + (-z).exp())).abs() < 1e-12);
    assert!(found.confidence > 0.5 && found.cam_to_world == Some(pose));
    // The rescue did not run: the first confidence passed.
    assert_eq!(found.evidence.projected_pixels, 0);
}

#[test]
fn the_ransac_alone_finds_the_pose_to_within_its_leaves_and_is_deterministic() {
    let room = room();
    let options = LocalizeOptions {
        match_refine: false,
        match_projected: query_core::ProjectedMatch::Never,
        min_confidence: 0.0,
        ..LocalizeOptions::default()
    };
    let found = localize(&room.scene, &room.outputs(), &room.problem.k, &options).unwrap();
    let pose = found.estimated_cam_to_world.expect("a pose");
    let truth = room.truth_cam_to_world();
    let centre_m = (pose.fixed_view::<3, 1>(0, 3) - truth.fixed_view::<3, 1>(0, 3)).norm();
    assert!(centre_m < 0.05, "{centre_m} m");
    assert_eq!(found.evidence.match_pixels, 0);
    let threads = LocalizeOptions {
        num_threads: Some(1),
        ..options
    };
    let again = localize(&room.scene, &room.outputs(), &room.problem.k, &threads).unwrap();
    assert_eq!(again.estimated_cam_to_world, found.estimated_cam_to_world);
}

#[test]
fn bad_outputs_and_options_are_named() {
    let room = room();
    let k = room.problem.k;
    let mut outputs = room.outputs();
    let short = &room.leaf[..10];
    outputs.leaf = short;
    let message = |e: QueryError| e.to_string();
    let err = localize(&room.scene, &outputs, &k, &LocalizeOptions::default()).unwrap_err();
    assert!(message(err).starts_with("leaf: has 10 values"));
    let options = LocalizeOptions {
        max_pixels: Some(3),
        ..LocalizeOptions::default()
    };
    let err = localize(&room.scene, &room.outputs(), &k, &options).unwrap_err();
    assert!(message(err).starts_with("max_pixels: must be an int >= 4 or None"));
    let too_far: Vec<i64> = (0..room.leaf.len() as i64).map(|i| i + 1).collect();
    let outputs = NetworkOutputs {
        leaf: &too_far,
        ..room.outputs()
    };
    let err = localize(&room.scene, &outputs, &k, &LocalizeOptions::default()).unwrap_err();
    assert!(message(err).contains("is not below the scene's 4800 leaves"));
}
