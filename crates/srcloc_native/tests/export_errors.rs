//! `Export::open` on a well-formed export and on each way one can be broken: every failure
//! is one line naming the folder and what is wrong.

use std::fs;
use std::path::Path;

use serde_json::{Value, json};
use sha2::{Digest, Sha256};
use srcloc_native::export::EXPORT_FORMAT_VERSION;
use srcloc_native::{Export, NativeError};

fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A small export: 2 leaves of q = 2 candidates, a 3-cell bank of 2-channel rows coded in
/// a 2-direction basis, placeholder network bytes (`Export::open` does not parse them).
fn write_export(dir: &Path) -> Value {
    let f64s = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let i64s = |v: &[i64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let nan = f64::NAN;
    let files: Vec<(&str, Vec<u8>)> = vec![
        ("extractor.onnx", b"not parsed here".to_vec()),
        ("classifier.onnx", b"nor this".to_vec()),
        ("leaf_id_table.bin", i64s(&[0, 1])),
        (
            "leaf_candidates.bin",
            f64s(&[0.0, 0.0, 1.0, 0.1, 0.0, 1.0, 1.0, 1.0, 2.0, nan, nan, nan]),
        ),
        ("bank_codes.bin", vec![127u8, 0, 0, 127, 90, 90]),
        ("bank_basis.bin", f32s(&[1.0, 0.0, 0.0, 1.0])),
        (
            "bank_points.bin",
            f32s(&[0.0, 0.0, 1.0, 0.1, 0.0, 1.0, 1.0, 1.0, 2.0]),
        ),
        ("bank_leaf_starts.bin", i64s(&[0, 2, 3])),
    ];
    let mut entries = serde_json::Map::new();
    for (name, bytes) in &files {
        fs::write(dir.join(name), bytes).unwrap();
        entries.insert(
            (*name).into(),
            json!({"bytes": bytes.len(), "sha256": sha256(bytes)}),
        );
    }
    let array = |file: &str, dtype: &str, shape: Value| json!({"file": file, "dtype": dtype, "shape": shape});
    let manifest = json!({
        "magic": "srcloc-native-export",
        "format_version": 2,
        "srcloc_version": "0.1.0",
        "onnx_opset": 18,
        "image_size": [32, 48],
        "channels": 2,
        "arrays": {
            "leaf_id_table": array("leaf_id_table.bin", "int64", json!([2])),
            "leaf_candidates": array("leaf_candidates.bin", "float64", json!([2, 2, 3])),
            "bank_codes": array("bank_codes.bin", "int8", json!([3, 2])),
            "bank_basis": array("bank_basis.bin", "float32", json!([2, 2])),
            "bank_points": array("bank_points.bin", "float32", json!([3, 3])),
            "bank_leaf_starts": array("bank_leaf_starts.bin", "int64", json!([3])),
        },
        "confidence": {
            "features": ["log_match_inliers", "inlier_spread"],
            "coefficients": {"log_match_inliers": 0.5, "inlier_spread": 1.0, "intercept": -2.0},
            "spread_blocks": [6, 8],
        },
        "projected_confidence": {
            "features": ["log_projected_inliers", "projected_spread"],
            "coefficients": {"log_projected_inliers": 0.7, "projected_spread": 2.0, "intercept": -3.0},
        },
        "files": entries,
    });
    fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
    manifest
}

fn open_error(dir: &Path) -> String {
    let message = Export::open(dir).unwrap_err().to_string();
    assert!(!message.contains('\n'), "{message}");
    assert!(message.starts_with(&dir.display().to_string()), "{message}");
    message
}

#[test]
fn a_well_formed_export_opens_with_its_bank_decoded() {
    let tmp = tempfile::tempdir().unwrap();
    write_export(tmp.path());
    let export = Export::open(tmp.path()).unwrap();
    assert_eq!(export.image_size, [32, 48]);
    assert_eq!(export.n_leaves(), 2);
    assert_eq!(export.scene.candidates_per_leaf, 2);
    assert!(export.scene.leaf_candidates[3][0].is_nan());
    let bank = export.scene.bank.as_ref().unwrap();
    assert_eq!(bank.leaf_starts, [0, 2, 3]);
    // Codes (90, 90) in the identity basis decode to the unit diagonal.
    let s = std::f32::consts::FRAC_1_SQRT_2;
    assert_eq!(bank.rows_mc, [1.0, 0.0, 0.0, 1.0, s, s]);
    assert_eq!(bank.points_m3[1], [f64::from(0.1f32), 0.0, 1.0]);
    assert_eq!(export.network("classifier.onnx"), b"nor this");
    let projected = export.scene.projected_calibration.as_ref().unwrap();
    assert_eq!(
        projected.features,
        ["log_projected_inliers", "projected_spread"]
    );
    assert_eq!(projected.coefficients["intercept"], -3.0);
}

#[test]
fn a_format_1_export_opens_without_a_projected_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    let mut manifest = write_export(tmp.path());
    manifest["format_version"] = json!(1);
    manifest
        .as_object_mut()
        .unwrap()
        .remove("projected_confidence");
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    let export = Export::open(tmp.path()).unwrap();
    assert!(export.scene.projected_calibration.is_none());
    // From format 2 on it is required.
    manifest["format_version"] = json!(2);
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    assert!(open_error(tmp.path()).contains("projected_confidence is missing (format version 2)"));
}

#[test]
fn a_format_3_export_opens_with_its_fine_rows_and_refuses_ones_that_do_not_fit() {
    // Fine codes for the three bank cells, two channels: decoded to their directions.
    let tmp = tempfile::tempdir().unwrap();
    let mut manifest = write_export(tmp.path());
    let fine = vec![3u8, 4, 0, 127, 0x81, 0];
    fs::write(tmp.path().join("bank_fine.bin"), &fine).unwrap();
    manifest["format_version"] = json!(3);
    manifest["fine_stride_px"] = json!(2);
    manifest["arrays"]["bank_fine"] =
        json!({"file": "bank_fine.bin", "dtype": "int8", "shape": [3, 2]});
    manifest["files"]["bank_fine.bin"] = json!({"bytes": fine.len(), "sha256": sha256(&fine)});
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    let export = Export::open(tmp.path()).unwrap();
    assert_eq!(export.fine_stride_px, 2);
    let rows = export.scene.bank.as_ref().unwrap().fine.as_ref().unwrap();
    assert_eq!((rows.channels, rows.stride_px), (2, 2));
    assert_eq!(rows.rows_mc, [0.6, 0.8, 0.0, 1.0, -1.0, 0.0]);
    // Fine rows for two of the three cells: named.
    let short = open_edited(tmp.path(), &manifest, |m| {
        m["arrays"]["bank_fine"]["shape"] = json!([2, 3]);
    });
    assert!(short.contains("bank_fine [2, 3] at stride 2 px"), "{short}");
}

/// The open error of the export in `dir` once `edit` changes its `manifest`.
fn open_edited(dir: &Path, manifest: &Value, edit: impl FnOnce(&mut Value)) -> String {
    let mut edited = manifest.clone();
    edit(&mut edited);
    fs::write(dir.join("manifest.json"), edited.to_string()).unwrap();
    open_error(dir)
}

#[test]
fn a_calibration_with_an_unknown_feature_or_no_coefficient_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let manifest = write_export(tmp.path());
    let message = open_edited(tmp.path(), &manifest, |m| {
        m["confidence"]["features"][0] = json!("log_projected_inliers");
    });
    assert!(
        message.contains("confidence: no coefficient for log_projected_inliers"),
        "{message}"
    );
    let message = open_edited(tmp.path(), &manifest, |m| {
        m["projected_confidence"]["features"][1] = json!("match_similarity");
        m["projected_confidence"]["coefficients"]["match_similarity"] = json!(1.0);
    });
    assert!(
        message.contains("projected_confidence: unknown feature match_similarity"),
        "{message}"
    );
    let message = open_edited(tmp.path(), &manifest, |m| {
        let coefficients = m["projected_confidence"]["coefficients"].as_object_mut();
        coefficients.unwrap().remove("intercept");
    });
    assert!(
        message.contains("projected_confidence: no coefficient for intercept"),
        "{message}"
    );
    let message = open_edited(tmp.path(), &manifest, |m| {
        m["projected_confidence"]["coefficients"]["projected_spread"] = json!("high");
    });
    assert!(
        message.contains("incomplete or inconsistent export"),
        "{message}"
    );
}

#[test]
fn a_missing_or_foreign_export_is_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    assert!(open_error(tmp.path()).contains("not a srcloc native export (no manifest.json)"));
    fs::write(tmp.path().join("manifest.json"), b"{\"magic\": \"other\"}").unwrap();
    assert!(open_error(tmp.path()).contains("magic mismatch"));
    fs::write(tmp.path().join("manifest.json"), b"{\"magic\": ").unwrap();
    assert!(open_error(tmp.path()).contains("corrupt manifest.json"));
}

#[test]
fn a_newer_format_names_the_writer() {
    let tmp = tempfile::tempdir().unwrap();
    let mut manifest = write_export(tmp.path());
    let newer = EXPORT_FORMAT_VERSION + 1;
    manifest["format_version"] = json!(newer);
    manifest["srcloc_version"] = json!("9.9.9");
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    let message = open_error(tmp.path());
    assert!(
        message.contains(&format!("format version {newer} is newer")),
        "{message}"
    );
    assert!(message.contains("written by srcloc 9.9.9"), "{message}");
}

#[test]
fn a_truncated_corrupt_or_missing_file_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    write_export(tmp.path());
    let file = tmp.path().join("leaf_candidates.bin");
    let bytes = fs::read(&file).unwrap();
    fs::write(&file, &bytes[..bytes.len() - 8]).unwrap();
    assert!(
        open_error(tmp.path())
            .contains("leaf_candidates.bin has 88 bytes, the manifest says 96 (truncated?)")
    );
    let mut flipped = bytes.clone();
    flipped[3] ^= 1;
    fs::write(&file, &flipped).unwrap();
    assert!(open_error(tmp.path()).contains("leaf_candidates.bin is corrupt (sha256 mismatch)"));
    fs::remove_file(&file).unwrap();
    assert!(open_error(tmp.path()).contains("leaf_candidates.bin is missing"));
}

#[test]
fn arrays_that_do_not_fit_their_shapes_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let mut manifest = write_export(tmp.path());
    manifest["arrays"]["leaf_candidates"]["shape"] = json!([2, 3, 3]);
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    assert!(open_error(tmp.path()).contains("do not hold shape [2, 3, 3]"));
    manifest["arrays"]["leaf_candidates"]["shape"] = json!([2, 2, 3]);
    manifest["arrays"]["bank_leaf_starts"]["file"] = json!("leaf_id_table.bin");
    manifest["arrays"]["bank_leaf_starts"]["shape"] = json!([2]);
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    assert!(open_error(tmp.path()).contains("bank leaf_starts does not cover"));
    manifest["files"]["../escape"] = json!({"bytes": 0, "sha256": ""});
    fs::write(tmp.path().join("manifest.json"), manifest.to_string()).unwrap();
    assert!(open_error(tmp.path()).contains("leaves the export folder"));
}

#[test]
fn localizer_errors_are_an_enum_not_a_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let err = srcloc_native::Localizer::open(tmp.path()).unwrap_err();
    assert!(matches!(err, NativeError::BadExport { .. }), "{err}");
    let pixels = [0u8; 10];
    let err = srcloc_native::RgbImage::new(&pixels, 2, 5).unwrap_err();
    assert!(
        err.to_string()
            .starts_with("image: 10 bytes are not a 2x5 RGB image")
    );
    let pixels = vec![0u8; 16 * 64 * 3];
    let err = srcloc_native::RgbImage::new(&pixels, 16, 64).unwrap_err();
    assert!(err.to_string().contains("too small"), "{err}");
}

#[test]
fn a_localizer_can_be_shared_between_threads() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<srcloc_native::Localizer>();
}
