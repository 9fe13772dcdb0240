//! Localizes binary PPM (P6) images with an export, one JSON line per image on stdout:
//! `{"image", "found", "rejected", "cam_to_world", "estimated_cam_to_world", "confidence",
//! "n_inliers", "evidence", "timings_ms"}` (poses 4 × 4 row-major, null when absent).
//!
//! `localize_images EXPORT --intrinsics K.txt [--threads N] [--warmup N]
//! [--projected never|rescue|always] [--min-confidence X] [--stdin] IMAGE.ppm...` (`K.txt`:
//! the 9 values of K, row-major, whitespace-separated; `--warmup` localizes the first image
//! N times first, unreported; `--projected` sets `LocalizeOptions::match_projected` and
//! `--min-confidence` its `min_confidence`, both else their defaults; `--stdin`: then one
//! image path per line of stdin, each answered as it arrives, so that a bench can
//! interleave queries). The evidence object has the keys of Python's
//! `Localization.evidence`. `localize_images --defaults` prints `LocalizeOptions::default()`
//! as JSON instead, as `dataclasses.asdict(LocalizeConfig())` spells it (`match_projected`:
//! null for rescue, true for always, false for never).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use nalgebra::{Matrix3, Matrix4};
use serde_json::{Value, json};
use srcloc_native::{LocalizeOptions, Localizer, OpenOptions, ProjectedMatch, RgbImage};

fn read_ppm(path: &Path) -> Result<(Vec<u8>, usize, usize), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    // Header: "P6", width, height, maxval, each after whitespace, then one whitespace byte.
    let mut fields = Vec::new();
    let mut at = 0;
    while fields.len() < 4 {
        while at < bytes.len() && bytes[at].is_ascii_whitespace() {
            at += 1;
        }
        let start = at;
        while at < bytes.len() && !bytes[at].is_ascii_whitespace() {
            at += 1;
        }
        if start == at {
            return Err(format!("{}: truncated PPM header", path.display()));
        }
        fields.push(String::from_utf8_lossy(&bytes[start..at]).into_owned());
    }
    let parse = |s: &str| {
        s.parse::<usize>()
            .map_err(|_| format!("{}: bad PPM header", path.display()))
    };
    let (w, h, max) = (parse(&fields[1])?, parse(&fields[2])?, parse(&fields[3])?);
    if fields[0] != "P6" || max != 255 {
        return Err(format!("{}: not an 8-bit binary PPM (P6)", path.display()));
    }
    let data = bytes.get(at + 1..).unwrap_or_default().to_vec();
    Ok((data, h, w))
}

fn pose(m: &Option<Matrix4<f64>>) -> Value {
    m.map_or(Value::Null, |m| {
        json!(
            (0..4)
                .map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<_>>())
                .collect::<Vec<_>>()
        )
    })
}

/// `LocalizeConfig.match_projected` of a mode: None, True or False.
fn projected_json(mode: ProjectedMatch) -> Value {
    match mode {
        ProjectedMatch::Never => json!(false),
        ProjectedMatch::Rescue => Value::Null,
        ProjectedMatch::Always => json!(true),
    }
}

fn run(args: &[String]) -> Result<(), String> {
    if args.first().map(String::as_str) == Some("--defaults") {
        let d = LocalizeOptions::default();
        let out = json!({
            "hypotheses": d.hypotheses, "threshold_px": d.threshold_px,
            "refine_iters": d.refine_iters, "max_pixels": d.max_pixels,
            "match_refine": d.match_refine, "match_threshold_px": d.match_threshold_px,
            "match_subcell": d.match_subcell, "match_cauchy_px": d.match_cauchy_px,
            "match_projected": projected_json(d.match_projected),
            "projected_radius_cells": d.projected_radius_cells,
            "projected_threshold_px": d.projected_threshold_px,
            "min_confidence": d.min_confidence,
            "seed": d.seed, "num_threads": d.num_threads,
        });
        println!("{out}");
        return Ok(());
    }
    let usage = "usage: localize_images EXPORT --intrinsics K.txt [--threads N] [--warmup N] \
                 [--projected never|rescue|always] [--min-confidence X] [--stdin] IMAGE.ppm...";
    let (mut export, mut k_path, mut threads, mut warmup, mut images) =
        (None, None, None, 0, Vec::new());
    let mut from_stdin = false;
    let mut options = LocalizeOptions::default();
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{arg}: needs a value"));
        match arg.as_str() {
            "--intrinsics" => k_path = Some(PathBuf::from(value()?)),
            "--threads" => {
                threads = Some(
                    value()?
                        .parse::<usize>()
                        .map_err(|e| format!("--threads: {e}"))?,
                )
            }
            "--warmup" => {
                warmup = value()?
                    .parse::<usize>()
                    .map_err(|e| format!("--warmup: {e}"))?
            }
            "--stdin" => from_stdin = true,
            "--projected" => {
                options.match_projected = match value()?.as_str() {
                    "never" => ProjectedMatch::Never,
                    "rescue" => ProjectedMatch::Rescue,
                    "always" => ProjectedMatch::Always,
                    other => {
                        return Err(format!(
                            "--projected: {other:?} is not never, rescue or always"
                        ));
                    }
                }
            }
            "--min-confidence" => {
                options.min_confidence = value()?
                    .parse::<f64>()
                    .map_err(|e| format!("--min-confidence: {e}"))?
            }
            _ if export.is_none() => export = Some(PathBuf::from(arg)),
            _ => images.push(PathBuf::from(arg)),
        }
    }
    let (Some(export), Some(k_path)) = (export, k_path) else {
        return Err(usage.into());
    };
    let text =
        std::fs::read_to_string(&k_path).map_err(|e| format!("{}: {e}", k_path.display()))?;
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|v| {
            v.parse::<f64>()
                .map_err(|e| format!("{}: {e}", k_path.display()))
        })
        .collect::<Result<_, _>>()?;
    if values.len() != 9 {
        return Err(format!("{}: expected the 9 values of K", k_path.display()));
    }
    let k = Matrix3::from_row_slice(&values);
    let open = OpenOptions {
        num_threads: threads,
        onnxruntime_path: None,
    };
    let localizer = Localizer::open_with(&export, &open).map_err(|e| e.to_string())?;
    options.num_threads = threads;
    let stdin_images = std::io::stdin()
        .lines()
        .take_while(|_| from_stdin)
        .map_while(Result::ok)
        .map(PathBuf::from);
    for (n, path) in images.into_iter().chain(stdin_images).enumerate() {
        let path = path.as_path();
        let (data, h, w) = read_ppm(path)?;
        let image = RgbImage::new(&data, h, w).map_err(|e| format!("{}: {e}", path.display()))?;
        for _ in 0..if n == 0 { warmup } else { 0 } {
            localizer
                .localize_with(&image, &k, &options)
                .map_err(|e| e.to_string())?;
        }
        let found = localizer
            .localize_with(&image, &k, &options)
            .map_err(|e| e.to_string())?;
        let (e, t) = (&found.evidence, &found.timings);
        let line = json!({
            "image": path.display().to_string(),
            "found": found.cam_to_world.is_some(),
            "rejected": found.rejected(),
            "cam_to_world": pose(&found.cam_to_world),
            "estimated_cam_to_world": pose(&found.estimated_cam_to_world),
            "confidence": found.confidence,
            "n_inliers": found.n_inliers,
            "evidence": {
                "ransac_inliers": e.ransac_inliers, "ransac_pixels": e.ransac_pixels,
                "match_inliers": e.match_inliers, "match_pixels": e.match_pixels,
                "match_similarity": e.match_similarity, "inlier_spread": e.inlier_spread,
                "projected_inliers": e.projected_inliers,
                "projected_pixels": e.projected_pixels,
                "projected_similarity": e.projected_similarity,
                "projected_spread": e.projected_spread,
            },
            "timings_ms": {
                "extractor": t.extractor_ms, "classifier": t.classifier_ms,
                "ransac": t.ransac_ms, "match": t.match_ms,
                "confidence": t.confidence_ms, "total": t.total_ms,
            },
        });
        let mut out = std::io::stdout().lock();
        writeln!(out, "{line}")
            .and_then(|()| out.flush())
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("localize_images: error: {e}");
            ExitCode::FAILURE
        }
    }
}
