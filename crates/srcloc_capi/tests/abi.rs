//! The C ABI against the Rust API it wraps, and every bad input it must refuse.

use std::ffi::{CStr, CString};
use std::ptr;

use kmeans_tree::{BuildOptions, PartitionTree};
use ransac_core::synthetic::{SyntheticOptions, SyntheticProblem, synthetic_problem};
use ransac_core::{RansacOptions, RefineOptions};
use srcloc_capi::*;

fn problem(seed: u64) -> SyntheticProblem {
    synthetic_problem(&SyntheticOptions {
        seed,
        ..Default::default()
    })
    .unwrap()
}

/// The problem as the flat row-major buffers a C caller passes.
struct Flat {
    pixels: Vec<f64>,
    candidates: Vec<f64>,
    q: usize,
    k: [f64; 9],
}

fn flat(p: &SyntheticProblem) -> Flat {
    Flat {
        pixels: p.pixels.iter().flatten().copied().collect(),
        candidates: p.candidates.iter().flatten().copied().collect(),
        q: p.q,
        k: std::array::from_fn(|i| p.k[(i / 3, i % 3)]),
    }
}

fn last_error() -> String {
    // SAFETY: never null, NUL-terminated.
    unsafe { CStr::from_ptr(srcloc_last_error_message()) }
        .to_str()
        .unwrap()
        .to_owned()
}

/// Calls `$entry` (`srcloc_ransac` or `srcloc_refine`) on the problem `$f`'s buffers, then
/// the `$arg`s of that entry, then a fresh out-pointer: the status and the handle. A macro
/// because the two entries take different arguments between the problem and the handle.
macro_rules! c_estimate {
    ($entry:ident, $f:expr $(, $arg:expr)*) => {{
        let f: &Flat = $f;
        let mut out = ptr::null_mut();
        // SAFETY: every buffer holds the length passed with it.
        let status = unsafe {
            $entry(
                f.pixels.as_ptr(),
                f.pixels.len(),
                f.candidates.as_ptr(),
                f.candidates.len(),
                f.q,
                f.k.as_ptr(),
                $($arg,)*
                &mut out,
            )
        };
        (status, out)
    }};
}

fn c_ransac(
    f: &Flat,
    options: Option<&SrclocRansacOptions>,
) -> (SrclocStatus, *mut SrclocEstimate) {
    let options = options.map_or(ptr::null(), |o| o as *const _);
    c_estimate!(srcloc_ransac, f, options)
}

fn c_refine(
    f: &Flat,
    cam_from_world_44: &[f64; 16],
    options: Option<&SrclocRefineOptions>,
) -> (SrclocStatus, *mut SrclocEstimate) {
    let options = options.map_or(ptr::null(), |o| o as *const _);
    c_estimate!(srcloc_refine, f, cam_from_world_44.as_ptr(), options)
}

fn summary(e: *const SrclocEstimate) -> SrclocEstimateSummary {
    let mut s = std::mem::MaybeUninit::<SrclocEstimateSummary>::uninit();
    // SAFETY: a live handle and a writable summary.
    assert_eq!(
        unsafe { srcloc_estimate_summary(e, s.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: written on success.
    unsafe { s.assume_init() }
}

fn default_options() -> SrclocRansacOptions {
    let mut o = std::mem::MaybeUninit::uninit();
    // SAFETY: writable.
    assert_eq!(
        unsafe { srcloc_ransac_options_default(o.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: written on success.
    unsafe { o.assume_init() }
}

fn errors_cm_deg(cam_from_world_44: &[f64; 16], truth: &nalgebra::Isometry3<f64>) -> (f64, f64) {
    let m = nalgebra::Matrix4::from_row_slice(cam_from_world_44);
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let t = m.fixed_view::<3, 1>(0, 3).into_owned();
    let centre = -(r.transpose() * t);
    let truth_centre = truth.inverse().translation.vector;
    let truth_r = truth.rotation.to_rotation_matrix();
    let cos = (((truth_r.matrix().transpose() * r).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    (
        (centre - truth_centre).norm() * 100.0,
        cos.acos().to_degrees(),
    )
}

#[test]
fn version_matches_the_header_macro() {
    assert_eq!(srcloc_capi_version(), SRCLOC_CAPI_VERSION);
    let header = include_str!("../include/srcloc.h");
    assert!(header.contains(&format!(
        "#define SRCLOC_CAPI_VERSION {SRCLOC_CAPI_VERSION}\n"
    )));
}

#[test]
fn ransac_is_bit_identical_to_the_rust_api() {
    let p = problem(3);
    let f = flat(&p);
    let rust_options = RansacOptions {
        seed: 11,
        num_threads: Some(2),
        ..Default::default()
    };
    let rust = ransac_core::ransac(
        &p.correspondences().unwrap(),
        &p.intrinsics(),
        &rust_options,
    )
    .unwrap();
    let c_options = SrclocRansacOptions::from(rust_options);
    let (status, e) = c_ransac(&f, Some(&c_options));
    assert_eq!(status, SRCLOC_OK, "{}", last_error());
    assert_eq!(last_error(), "");
    let s = summary(e);
    let rust_pose = rust.cam_from_world.expect("the Rust API finds a pose");
    assert_eq!(s.found, 1);
    let bits = |v: &[f64; 16]| v.map(f64::to_bits);
    assert_eq!(bits(&s.cam_from_world), bits(&pose_rows(&rust_pose)));
    assert_eq!(s.score.to_bits(), rust.score.to_bits());
    assert_eq!(s.n_inliers, rust.n_inliers);
    assert_eq!(s.n_rows, p.pixels.len());
    assert_eq!(s.samples_drawn, rust.stats.samples_drawn);
    assert_eq!(s.refine_iterations, rust.stats.refine_iterations);
    let mut inliers = vec![7u8; s.n_rows];
    let mut best = vec![7i64; s.n_rows];
    // SAFETY: buffers of the lengths passed.
    unsafe {
        assert_eq!(
            srcloc_estimate_inliers(e, inliers.as_mut_ptr(), inliers.len()),
            SRCLOC_OK
        );
        assert_eq!(
            srcloc_estimate_best_candidates(e, best.as_mut_ptr(), best.len()),
            SRCLOC_OK
        );
    }
    let rust_inliers: Vec<u8> = rust.inliers.iter().map(|&b| u8::from(b)).collect();
    assert_eq!(inliers, rust_inliers);
    assert_eq!(best, rust.best_candidate);
    let mut t = std::mem::MaybeUninit::<SrclocStageTimes>::uninit();
    // SAFETY: a live handle and a writable struct.
    assert_eq!(
        unsafe { srcloc_estimate_stage_times(e, t.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: written on success.
    let t = unsafe { t.assume_init() };
    assert_eq!(t.time_ms.to_bits(), s.time_ms.to_bits());
    let stages = [t.sample_ms, t.score_ms, t.polish_ms, t.refine_ms];
    assert!(stages.iter().all(|&ms| ms > 0.0), "{t:?}");
    assert!(stages.iter().sum::<f64>() <= t.time_ms, "{t:?}");
    // SAFETY: a live handle, freed once.
    unsafe { srcloc_estimate_free(e) };

    // Null options are the defaults, which are RansacOptions::default().
    assert_eq!(
        default_options(),
        SrclocRansacOptions::from(RansacOptions::default())
    );
    let rust = ransac_core::ransac(
        &p.correspondences().unwrap(),
        &p.intrinsics(),
        &RansacOptions::default(),
    )
    .unwrap();
    let (status, e) = c_ransac(&f, None);
    assert_eq!(status, SRCLOC_OK);
    assert_eq!(summary(e).score.to_bits(), rust.score.to_bits());
    // SAFETY: as above.
    unsafe { srcloc_estimate_free(e) };
}

#[test]
fn the_c_example_problem_is_solved_within_its_bounds() {
    // examples/c/localize.c checks 5 cm / 1.5 degrees on seed 0 with default options; the
    // Rust API (through the ABI, bit-identical as tested above) meets them on that problem.
    let p = problem(0);
    let (status, e) = c_ransac(&flat(&p), None);
    assert_eq!(status, SRCLOC_OK);
    let s = summary(e);
    // SAFETY: a live handle, freed once.
    unsafe { srcloc_estimate_free(e) };
    let (cm, deg) = errors_cm_deg(&s.cam_from_world, &p.cam_from_world);
    assert!(cm < 5.0 && deg < 1.5, "{cm} cm, {deg} deg");
    assert!(s.n_inliers > 1000, "{} inliers", s.n_inliers);
}

#[test]
fn refine_is_bit_identical_to_the_rust_api() {
    let p = problem(5);
    let f = flat(&p);
    // The ABI takes a 4 x 4 matrix; the Rust call gets the isometry made from that matrix
    // the documented way, so that both start from the same bits.
    let m = p.cam_from_world.to_homogeneous();
    let init = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        nalgebra::UnitQuaternion::from_rotation_matrix(
            &nalgebra::Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned()),
        ),
    );
    let rust = ransac_core::refine(
        &p.correspondences().unwrap(),
        &p.intrinsics(),
        &init,
        &RefineOptions::default(),
        Some(1),
    )
    .unwrap();
    let mut o = std::mem::MaybeUninit::uninit();
    // SAFETY: writable.
    assert_eq!(
        unsafe { srcloc_refine_options_default(o.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: written on success.
    let mut o = unsafe { o.assume_init() };
    o.num_threads = 1;
    let pose = pose_rows(&init);
    let (status, e) = c_refine(&f, &pose, Some(&o));
    assert_eq!(status, SRCLOC_OK, "{}", last_error());
    let s = summary(e);
    assert_eq!(
        s.cam_from_world.map(f64::to_bits),
        pose_rows(&rust.cam_from_world.unwrap()).map(f64::to_bits)
    );
    assert_eq!(s.score.to_bits(), rust.score.to_bits());
    // SAFETY: a live handle, freed once.
    unsafe { srcloc_estimate_free(e) };
}

/// Calls srcloc_ransac on buffers edited by `edit`; returns the status and the message.
fn ransac_with(edit: impl FnOnce(&mut Flat, &mut SrclocRansacOptions)) -> (SrclocStatus, String) {
    // A small exact problem: enough for validation, no K-Means room needed.
    let mut f = Flat {
        pixels: vec![
            320.0, 240.0, 400.0, 250.0, 300.0, 100.0, 200.0, 300.0, 350.0, 350.0,
        ],
        candidates: vec![
            0.0, 0.0, 2.0, 0.3, 0.02, 2.0, -0.04, -0.5, 2.0, -0.4, 0.2, 2.0, 0.1, 0.3, 2.0,
        ],
        q: 1,
        k: [525.0, 0.0, 320.0, 0.0, 525.0, 240.0, 0.0, 0.0, 1.0],
    };
    let mut o = default_options();
    o.hypotheses = 4;
    edit(&mut f, &mut o);
    let (status, e) = c_ransac(&f, Some(&o));
    if status == SRCLOC_OK {
        assert!(!e.is_null());
    } else {
        assert!(e.is_null(), "no handle on failure");
    }
    // SAFETY: null or a live handle.
    unsafe { srcloc_estimate_free(e) };
    (status, last_error())
}

/// A change to a valid problem that makes it invalid.
type Edit = Box<dyn FnOnce(&mut Flat, &mut SrclocRansacOptions)>;

#[test]
fn ransac_refuses_bad_input_with_codes_not_crashes() {
    assert_eq!(ransac_with(|_, _| {}).0, SRCLOC_OK);
    let cases: Vec<(Edit, i32, &str)> = vec![
        (
            Box::new(|f, _| f.pixels.pop().map(drop).unwrap()),
            SRCLOC_ERR_INVALID_INPUT,
            "pixels_len",
        ),
        (
            Box::new(|f, _| f.candidates.truncate(12)),
            SRCLOC_ERR_INVALID_INPUT,
            "candidates_len",
        ),
        (Box::new(|f, _| f.q = 0), SRCLOC_ERR_INVALID_INPUT, "q:"),
        (
            Box::new(|f, _| f.q = 2),
            SRCLOC_ERR_INVALID_INPUT,
            "candidates_len",
        ),
        (
            Box::new(|f, _| f.pixels[3] = f64::NAN),
            SRCLOC_ERR_INVALID_INPUT,
            "pixels: row 1",
        ),
        (
            Box::new(|f, _| f.candidates[4] = f64::INFINITY),
            SRCLOC_ERR_INVALID_INPUT,
            "candidates",
        ),
        (
            Box::new(|f, _| f.k[0] = f64::NAN),
            SRCLOC_ERR_INVALID_INPUT,
            "K:",
        ),
        (
            Box::new(|f, _| f.k[3] = 1.0),
            SRCLOC_ERR_INVALID_INPUT,
            "K:",
        ),
        (
            Box::new(|_, o| o.threshold_px = f64::NAN),
            SRCLOC_ERR_INVALID_INPUT,
            "threshold_px",
        ),
        (
            Box::new(|_, o| o.hypotheses = 0),
            SRCLOC_ERR_INVALID_INPUT,
            "hypotheses",
        ),
        (
            Box::new(|_, o| o.num_threads = 1 << 20),
            SRCLOC_ERR_INVALID_INPUT,
            "num_threads",
        ),
        // NaN rows are padding: with all but three padded, too few pixels remain.
        (
            Box::new(|f, _| f.candidates[..6].fill(f64::NAN)),
            SRCLOC_ERR_INVALID_INPUT,
            "at least 4 pixels",
        ),
    ];
    for (edit, code, needle) in cases {
        let (status, message) = ransac_with(edit);
        assert_eq!(status, code, "{message}");
        assert!(
            message.contains(needle),
            "{message:?} should name {needle:?}"
        );
    }
}

#[test]
fn null_pointers_are_refused_by_name() {
    let f = flat(&problem(1));
    let mut out = ptr::null_mut();
    let o = default_options();
    let call =
        |pixels: *const f64, cands: *const f64, k: *const f64, out: *mut *mut SrclocEstimate| {
            // SAFETY: non-null buffers hold the lengths passed.
            unsafe {
                srcloc_ransac(
                    pixels,
                    f.pixels.len(),
                    cands,
                    f.candidates.len(),
                    f.q,
                    k,
                    &o,
                    out,
                )
            }
        };
    let null = ptr::null::<f64>();
    let (p, c, k) = (f.pixels.as_ptr(), f.candidates.as_ptr(), f.k.as_ptr());
    let out_ptr: *mut *mut SrclocEstimate = &mut out;
    for ((pixels, cands, k, out_estimate), arg) in [
        ((null, c, k, out_ptr), "pixels"),
        ((p, null, k, out_ptr), "candidates"),
        ((p, c, null, out_ptr), "K"),
        ((p, c, k, ptr::null_mut()), "out_estimate"),
    ] {
        assert_eq!(
            call(pixels, cands, k, out_estimate),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(last_error(), format!("{arg}: is a null pointer"));
        assert!(out.is_null());
    }
    // SAFETY: null handles and null outputs only.
    unsafe {
        let mut s = std::mem::MaybeUninit::uninit();
        assert_eq!(
            srcloc_estimate_summary(ptr::null(), s.as_mut_ptr()),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(
            srcloc_ransac_options_default(ptr::null_mut()),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(
            srcloc_refine_options_default(ptr::null_mut()),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(
            srcloc_build_options_default(ptr::null_mut()),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(
            srcloc_estimate_inliers(ptr::null(), ptr::null_mut(), 0),
            SRCLOC_ERR_NULL_POINTER
        );
        let mut t = std::mem::MaybeUninit::uninit();
        assert_eq!(
            srcloc_estimate_stage_times(ptr::null(), t.as_mut_ptr()),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(
            srcloc_partition_load(ptr::null(), &mut ptr::null_mut()),
            SRCLOC_ERR_NULL_POINTER
        );
        assert_eq!(
            srcloc_partition_save(ptr::null(), c"x".as_ptr()),
            SRCLOC_ERR_NULL_POINTER
        );
        srcloc_estimate_free(ptr::null_mut());
        srcloc_partition_free(ptr::null_mut());
    }
    // Misaligned doubles are refused too (a C caller casting a byte buffer).
    let bytes = vec![0u8; 8 * f.pixels.len() + 8];
    // SAFETY: only the address is formed; the library refuses before reading.
    let misaligned = unsafe { bytes.as_ptr().add(1) }.cast::<f64>();
    assert_eq!(
        call(misaligned, f.candidates.as_ptr(), f.k.as_ptr(), &mut out),
        SRCLOC_ERR_INVALID_INPUT
    );
    assert!(last_error().starts_with("pixels: "));
}

#[test]
fn estimate_outputs_check_their_lengths() {
    let (status, e) = c_ransac(&flat(&problem(2)), None);
    assert_eq!(status, SRCLOC_OK);
    let n = summary(e).n_rows;
    let mut inliers = vec![0u8; n + 1];
    let mut best = vec![0i64; n - 1];
    // SAFETY: buffers at least as long as the lengths passed.
    unsafe {
        assert_eq!(
            srcloc_estimate_inliers(e, inliers.as_mut_ptr(), n + 1),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert!(last_error().starts_with("inliers_len: "));
        assert_eq!(
            srcloc_estimate_best_candidates(e, best.as_mut_ptr(), n - 1),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert!(last_error().starts_with("best_len: "));
        assert_eq!(
            srcloc_estimate_inliers(e, ptr::null_mut(), n),
            SRCLOC_ERR_NULL_POINTER
        );
        srcloc_estimate_free(e);
    }
}

#[test]
fn refine_refuses_a_non_rigid_or_nan_pose() {
    let f = flat(&problem(1));
    let mut pose = [0.0; 16];
    for i in 0..4 {
        pose[i * 5] = 1.0;
    }
    pose[0] = 2.0;
    for bad in [pose, [f64::NAN; 16]] {
        let (status, e) = c_refine(&f, &bad, None);
        assert_eq!(status, SRCLOC_ERR_INVALID_INPUT);
        assert!(last_error().starts_with("cam_from_world_44: "));
        assert!(e.is_null());
    }
}

fn cloud(n: usize) -> Vec<[f64; 3]> {
    // A deterministic spread of points over a 4 x 3 x 3 m box.
    (0..n)
        .map(|i| {
            let h = |s: u64| ((i as u64 + 1).wrapping_mul(s) >> 11) as f64 / (1u64 << 53) as f64;
            [
                4.0 * h(0x9E37_79B9_7F4A_7C15),
                3.0 * h(0xBF58_476D_1CE4_E5B9),
                3.0 * h(0x94D0_49BB_1331_11EB),
            ]
        })
        .collect()
}

fn tree_options() -> SrclocBuildOptions {
    let mut o = std::mem::MaybeUninit::uninit();
    // SAFETY: writable.
    assert_eq!(
        unsafe { srcloc_build_options_default(o.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: written on success.
    let mut o = unsafe { o.assume_init() };
    o.branching[..2].copy_from_slice(&[8, 4]);
    o.leaf_centers = 3;
    o.seed = 5;
    o
}

#[test]
fn partition_tree_matches_the_rust_api_and_round_trips_a_file() {
    let points = cloud(3000);
    let flat_points: Vec<f64> = points.iter().flatten().copied().collect();
    let rust = PartitionTree::build(
        &points,
        None,
        &BuildOptions {
            branching: vec![8, 4],
            leaf_centers: 3,
            seed: 5,
            ..Default::default()
        },
    )
    .unwrap();
    let o = tree_options();
    let mut tree = ptr::null_mut();
    // SAFETY: buffers of the lengths passed.
    let status = unsafe {
        srcloc_partition_build(
            flat_points.as_ptr(),
            flat_points.len(),
            ptr::null(),
            0,
            &o,
            &mut tree,
        )
    };
    assert_eq!(status, SRCLOC_OK, "{}", last_error());
    let mut info = std::mem::MaybeUninit::uninit();
    // SAFETY: a live handle, writable info.
    assert_eq!(
        unsafe { srcloc_partition_info(tree, info.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: written on success.
    let info = unsafe { info.assume_init() };
    assert_eq!(
        (info.n_levels, info.n_leaves, info.leaf_centers),
        (2, rust.n_leaves(), 3)
    );
    assert_eq!(&info.branching[..3], &[8, 4, 0]);

    let queries = &flat_points[..300];
    let mut leaf_ids = vec![0i64; 100];
    let mut path = vec![0i64; 200];
    let mut table = vec![0.0; rust.n_leaves() * 3 * 3];
    // SAFETY: buffers of the lengths passed.
    unsafe {
        assert_eq!(
            srcloc_partition_leaf_of(tree, queries.as_ptr(), 300, 0, leaf_ids.as_mut_ptr(), 100),
            SRCLOC_OK
        );
        assert_eq!(
            srcloc_partition_path_of(tree, queries.as_ptr(), 300, path.as_mut_ptr(), 200),
            SRCLOC_OK
        );
        assert_eq!(
            srcloc_partition_candidates(tree, table.as_mut_ptr(), table.len()),
            SRCLOC_OK
        );
    }
    let rust_ids: Vec<i64> = rust
        .leaf_of(&points[..100], false)
        .unwrap()
        .into_iter()
        .map(i64::from)
        .collect();
    let rust_path: Vec<i64> = rust
        .path_of(&points[..100])
        .unwrap()
        .into_iter()
        .map(i64::from)
        .collect();
    let rust_table: Vec<u64> = rust
        .candidates()
        .iter()
        .flatten()
        .map(|v| v.to_bits())
        .collect();
    assert_eq!(leaf_ids, rust_ids);
    assert_eq!(path, rust_path);
    assert_eq!(
        table.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        rust_table
    );

    // Wrong lengths and NaN points.
    let mut nan_points = queries.to_vec();
    nan_points[4] = f64::NAN;
    // SAFETY: buffers at least as long as the lengths passed.
    unsafe {
        assert_eq!(
            srcloc_partition_leaf_of(tree, queries.as_ptr(), 300, 0, leaf_ids.as_mut_ptr(), 99),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert!(last_error().starts_with("leaf_ids_len: "));
        assert_eq!(
            srcloc_partition_leaf_of(tree, queries.as_ptr(), 299, 0, leaf_ids.as_mut_ptr(), 99),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert!(last_error().starts_with("points_len: "));
        assert_eq!(
            srcloc_partition_path_of(tree, queries.as_ptr(), 300, path.as_mut_ptr(), 100),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert_eq!(
            srcloc_partition_candidates(tree, table.as_mut_ptr(), 3),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert_eq!(
            srcloc_partition_leaf_of(
                tree,
                nan_points.as_ptr(),
                300,
                1,
                leaf_ids.as_mut_ptr(),
                100
            ),
            SRCLOC_ERR_INVALID_INPUT
        );
        assert!(last_error().starts_with("points"), "{}", last_error());
    }

    // Save, load, same answers; a corrupt file is BAD_FILE, a missing one IO.
    let dir = std::env::temp_dir().join(format!("srcloc_capi_test_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = CString::new(dir.join("tree.bin").to_str().unwrap()).unwrap();
    let mut loaded = ptr::null_mut();
    let mut again = vec![0i64; 100];
    // SAFETY: live handles, NUL-terminated paths, buffers of the lengths passed.
    unsafe {
        assert_eq!(srcloc_partition_save(tree, file.as_ptr()), SRCLOC_OK);
        assert_eq!(srcloc_partition_load(file.as_ptr(), &mut loaded), SRCLOC_OK);
        assert_eq!(
            srcloc_partition_leaf_of(loaded, queries.as_ptr(), 300, 0, again.as_mut_ptr(), 100),
            SRCLOC_OK
        );
        srcloc_partition_free(loaded);
    }
    assert_eq!(again, leaf_ids);
    std::fs::write(dir.join("bad.bin"), b"not a tree").unwrap();
    let bad = CString::new(dir.join("bad.bin").to_str().unwrap()).unwrap();
    let missing = CString::new(dir.join("missing.bin").to_str().unwrap()).unwrap();
    // SAFETY: NUL-terminated paths, a writable out pointer.
    unsafe {
        assert_eq!(
            srcloc_partition_load(bad.as_ptr(), &mut loaded),
            SRCLOC_ERR_BAD_FILE
        );
        assert!(loaded.is_null());
        assert_eq!(
            srcloc_partition_load(missing.as_ptr(), &mut loaded),
            SRCLOC_ERR_IO
        );
        assert!(last_error().contains("missing.bin"));
        srcloc_partition_free(tree);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn partition_build_refuses_bad_options_and_points() {
    let points: Vec<f64> = cloud(200).iter().flatten().copied().collect();
    let build = |points: &[f64], o: &SrclocBuildOptions| {
        let mut tree = ptr::null_mut();
        // SAFETY: buffers of the lengths passed.
        let status = unsafe {
            srcloc_partition_build(points.as_ptr(), points.len(), ptr::null(), 0, o, &mut tree)
        };
        assert!(tree.is_null() == (status != SRCLOC_OK));
        // SAFETY: null or a live handle.
        unsafe { srcloc_partition_free(tree) };
        (status, last_error())
    };
    let ok = tree_options();
    assert_eq!(build(&points, &ok).0, SRCLOC_OK);
    for (o, needle) in [
        (SrclocBuildOptions { n_levels: 0, ..ok }, "n_levels"),
        (
            SrclocBuildOptions {
                n_levels: SRCLOC_MAX_LEVELS + 1,
                ..ok
            },
            "n_levels",
        ),
        (
            SrclocBuildOptions {
                leaf_centers: 0,
                ..ok
            },
            "leaf_centers",
        ),
        (
            SrclocBuildOptions {
                voxel_m: f64::NAN,
                ..ok
            },
            "voxel_m",
        ),
        (
            SrclocBuildOptions {
                tol: f64::NAN,
                ..ok
            },
            "tol",
        ),
    ] {
        let (status, message) = build(&points, &o);
        assert_eq!(status, SRCLOC_ERR_INVALID_INPUT);
        assert!(message.starts_with(needle), "{message}");
    }
    let mut nan = points.clone();
    nan[7] = f64::NAN;
    assert_eq!(build(&nan, &ok).0, SRCLOC_ERR_INVALID_INPUT);
    assert_eq!(
        build(&points[..10], &ok).1.split(':').next(),
        Some("points_len")
    );
    let w = [1.0; 5];
    let mut tree = ptr::null_mut();
    // SAFETY: buffers of the lengths passed.
    let status = unsafe {
        srcloc_partition_build(
            points.as_ptr(),
            points.len(),
            w.as_ptr(),
            w.len(),
            &ok,
            &mut tree,
        )
    };
    assert_eq!(status, SRCLOC_ERR_INVALID_INPUT);
    assert!(last_error().starts_with("weights"), "{}", last_error());
}

#[test]
fn status_names_are_the_header_macros() {
    let header = include_str!("../include/srcloc.h");
    for code in [
        SRCLOC_OK,
        SRCLOC_ERR_NULL_POINTER,
        SRCLOC_ERR_INVALID_INPUT,
        SRCLOC_ERR_BAD_FILE,
        SRCLOC_ERR_IO,
        SRCLOC_ERR_PANIC,
        SRCLOC_ERR_RUNTIME,
    ] {
        // SAFETY: a static NUL-terminated string.
        let name = unsafe { CStr::from_ptr(srcloc_status_name(code)) }
            .to_str()
            .unwrap();
        assert!(
            header.contains(&format!("#define {name} {code}\n")),
            "{name}"
        );
    }
}

#[test]
fn localizer_refuses_a_missing_export_and_null_handles() {
    let mut options = SrclocLocalizerOptions {
        num_threads: 7,
        onnxruntime_path: std::ptr::null(),
    };
    // SAFETY: a writable struct.
    assert_eq!(
        unsafe { srcloc_localizer_options_default(&mut options) },
        SRCLOC_OK
    );
    assert_eq!(options.num_threads, 0);
    let mut localizer: *mut SrclocLocalizer = std::ptr::NonNull::dangling().as_ptr();
    let dir = std::env::temp_dir().join(format!("srcloc-capi-no-export-{}", std::process::id()));
    let path = std::ffi::CString::new(dir.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path and a writable out pointer.
    let status = unsafe { srcloc_localizer_open(path.as_ptr(), &options, &mut localizer) };
    assert_eq!(status, SRCLOC_ERR_BAD_FILE);
    assert!(localizer.is_null());
    assert!(
        last_error().contains("not a srcloc native export"),
        "{}",
        last_error()
    );
    // SAFETY: null pointers are what is tested.
    let status = unsafe { srcloc_localizer_open(std::ptr::null(), &options, &mut localizer) };
    assert_eq!(status, SRCLOC_ERR_NULL_POINTER);
    let k = [500.0, 0.0, 16.0, 0.0, 500.0, 16.0, 0.0, 0.0, 1.0];
    let pixels = [0u8; 32 * 32 * 3];
    let mut out = std::mem::MaybeUninit::<SrclocLocalization>::uninit();
    // SAFETY: as above; `out` is writable.
    let status = unsafe {
        srcloc_localizer_localize(
            std::ptr::null(),
            pixels.as_ptr(),
            pixels.len(),
            32,
            32,
            k.as_ptr(),
            std::ptr::null(),
            out.as_mut_ptr(),
        )
    };
    assert_eq!(status, SRCLOC_ERR_NULL_POINTER);
    assert!(last_error().starts_with("localizer"), "{}", last_error());
    // SAFETY: null is accepted.
    unsafe { srcloc_localizer_free(std::ptr::null_mut()) };
}

#[test]
fn localize_options_default_to_the_native_defaults() {
    let mut options = std::mem::MaybeUninit::<SrclocLocalizeOptions>::uninit();
    // SAFETY: writable.
    assert_eq!(
        unsafe { srcloc_localize_options_default(options.as_mut_ptr()) },
        SRCLOC_OK
    );
    // SAFETY: filled above.
    let options = unsafe { options.assume_init() };
    let native = srcloc_native::LocalizeOptions::default();
    assert_eq!(options.hypotheses, native.hypotheses);
    assert_eq!(options.max_pixels, native.max_pixels.unwrap());
    assert_eq!(options.match_threshold_px, native.match_threshold_px);
    assert_eq!(options.min_confidence, native.min_confidence);
    assert_eq!((options.match_refine, options.match_subcell), (1, 1));
    assert_eq!(
        native.match_projected,
        srcloc_native::ProjectedMatch::Rescue
    );
    assert_eq!(options.match_projected, SRCLOC_PROJECTED_RESCUE);
}
