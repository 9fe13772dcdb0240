//! Localizes binary PPM (P6) images with an export, one JSON line per image on stdout:
//! `{"image", "found", "rejected", "cam_to_world", "estimated_cam_to_world", "confidence",
//! "n_inliers", "inliers", "score", "evidence", "intrinsics_suspect", "timings_ms"}` (poses
//! 4 × 4 row-major, null when absent; `inliers` 0/1 per grid cell).
//!
//! `localize_images EXPORT --intrinsics K.txt [--threads N] [--warmup N]
//! [--projected never|rescue|always] [--min-confidence X] [--no-featuremetric] [--stdin]
//! [--network-outputs] [--prior POSE.txt] INPUT...` (each INPUT an image, or with
//! `--network-outputs` the prefix of the networks' raw outputs, see `localize_one`, so that
//! a test can feed Python's and this path the same arrays; `K.txt`:
//! the 9 values of K, row-major, whitespace-separated; `--prior`: 16 values, a 4 × 4
//! camera-to-world pose, row-major, from which every input is tracked
//! (`Localizer::track_with`) instead of localized; `--warmup` localizes the first image
//! N times first, unreported; `--projected` sets `LocalizeOptions::match_projected` and
//! `--min-confidence` its `min_confidence`, both else their defaults; `--no-featuremetric`
//! turns its `featuremetric` off; `--stdin`: then one
//! image path per line of stdin, each answered as it arrives, so that a bench can
//! interleave queries). The evidence object has the keys of Python's
//! `Localization.evidence`. `localize_images --defaults` prints `LocalizeOptions::default()`
//! as JSON instead, as `dataclasses.asdict(LocalizeConfig())` spells it (`match_projected`:
//! null for rescue, true for always, false for never).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde_json::{Value, json};
use srcloc_native::{
    FineMap, GRID_STRIDE, Localization, LocalizeOptions, Localizer, NativeError, NetworkOutputs,
    OpenOptions, ProjectedMatch, RgbImage,
};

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

fn print_defaults() {
    let defaults = serde_json::to_value(LocalizeOptions::default()).expect("plain fields");
    println!("{defaults}");
}

const USAGE: &str = "usage: localize_images EXPORT --intrinsics K.txt [--threads N] [--warmup N] \
                     [--projected never|rescue|always] [--min-confidence X] \
                     [--no-featuremetric] [--stdin] [--network-outputs] [--prior POSE.txt] \
                     INPUT...";

/// The command line: the export, K, the options and the inputs.
struct Args {
    export: PathBuf,
    k: Matrix3<f64>,
    threads: Option<usize>,
    warmup: usize,
    from_stdin: bool,
    network_outputs: bool,
    prior_cam_to_world: Option<Isometry3<f64>>,
    options: LocalizeOptions,
    inputs: Vec<PathBuf>,
}

fn parse_number<T: std::str::FromStr>(flag: &str, value: &str) -> Result<T, String>
where
    T::Err: std::fmt::Display,
{
    value.parse::<T>().map_err(|e| format!("{flag}: {e}"))
}

fn parse_projected(value: &str) -> Result<ProjectedMatch, String> {
    match value {
        "never" => Ok(ProjectedMatch::Never),
        "rescue" => Ok(ProjectedMatch::Rescue),
        "always" => Ok(ProjectedMatch::Always),
        other => Err(format!(
            "--projected: {other:?} is not never, rescue or always"
        )),
    }
}

/// The `n` whitespace-separated numbers of the text file `path`.
fn read_values(path: &Path, n: usize, what: &str) -> Result<Vec<f64>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|v| {
            v.parse::<f64>()
                .map_err(|e| format!("{}: {e}", path.display()))
        })
        .collect::<Result<_, _>>()?;
    if values.len() != n {
        return Err(format!(
            "{}: expected the {n} values of {what}",
            path.display()
        ));
    }
    Ok(values)
}

fn read_intrinsics(path: &Path) -> Result<Matrix3<f64>, String> {
    Ok(Matrix3::from_row_slice(&read_values(path, 9, "K")?))
}

/// A camera-to-world pose file, its rotation block taken as a rotation as it is (as
/// `srcloc._core` takes one after its checks, so that both read a pose file alike; the test
/// writes poses srcloc itself estimated).
fn read_pose(path: &Path) -> Result<Isometry3<f64>, String> {
    let m = Matrix4::from_row_slice(&read_values(path, 16, "a 4 x 4 pose")?);
    let r = Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&r),
    ))
}

fn parse_args(args: &[String]) -> Result<Args, String> {
    let (mut export, mut k_path, mut inputs) = (None, None, Vec::new());
    let (mut threads, mut warmup, mut from_stdin, mut network_outputs) = (None, 0, false, false);
    let mut prior_cam_to_world = None;
    let mut options = LocalizeOptions::default();
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{arg}: needs a value"));
        match arg.as_str() {
            "--intrinsics" => k_path = Some(PathBuf::from(value()?)),
            "--threads" => threads = Some(parse_number(arg, value()?)?),
            "--warmup" => warmup = parse_number(arg, value()?)?,
            "--stdin" => from_stdin = true,
            "--network-outputs" => network_outputs = true,
            "--prior" => prior_cam_to_world = Some(read_pose(Path::new(value()?))?),
            "--projected" => options.match_projected = parse_projected(value()?)?,
            "--min-confidence" => options.min_confidence = parse_number(arg, value()?)?,
            "--no-featuremetric" => options.featuremetric = false,
            _ if export.is_none() => export = Some(PathBuf::from(arg)),
            _ => inputs.push(PathBuf::from(arg)),
        }
    }
    let (Some(export), Some(k_path)) = (export, k_path) else {
        return Err(USAGE.into());
    };
    options.num_threads = threads;
    Ok(Args {
        export,
        k: read_intrinsics(&k_path)?,
        threads,
        warmup,
        from_stdin,
        network_outputs,
        prior_cam_to_world,
        options,
        inputs,
    })
}

/// The little-endian values of `{prefix}.{name}`, as `T::from_le_bytes` reads `N` bytes.
fn read_raw<T, const N: usize>(
    prefix: &Path,
    name: &str,
    from: fn([u8; N]) -> T,
) -> Result<Vec<T>, String> {
    let path = PathBuf::from(format!("{}.{name}", prefix.display()));
    let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    if bytes.len() % N != 0 {
        return Err(format!("{}: not whole {N}-byte values", path.display()));
    }
    Ok(bytes
        .chunks_exact(N)
        .map(|c| from(c.try_into().expect("chunks of N")))
        .collect())
}

/// The pose of one input: a PPM image, or with `--network-outputs` the prefix of the
/// networks' raw outputs at the export's working size (`PREFIX.features_CHW.f32`,
/// `PREFIX.leaf_N.i64`, `PREFIX.prob_N.f32`; with `--prior`, the fine map
/// `PREFIX.fine_HWC.f32` alone), K then at the working size too.
fn localize_one(
    localizer: &Localizer,
    args: &Args,
    path: &Path,
    warmup: usize,
) -> Result<Localization, String> {
    let at = |e: NativeError| format!("{}: {e}", path.display());
    if args.network_outputs {
        let export = localizer.export();
        let [h, w] = export.image_size;
        if let Some(prior) = &args.prior_cam_to_world {
            // Tracking reads the fine map alone, of the bank's channels.
            let fine = read_raw(path, "fine_HWC.f32", f32::from_le_bytes)?;
            let s = export.fine_stride_px.max(1);
            let map = FineMap {
                data_hwc: &fine,
                hwc: [h / s, w / s, fine.len() / ((h / s) * (w / s)).max(1)],
                stride_px: export.fine_stride_px,
            };
            return localizer
                .track_outputs(&map, &args.k, prior, &args.options)
                .map_err(at);
        }
        let features = read_raw(path, "features_CHW.f32", f32::from_le_bytes)?;
        let leaf = read_raw(path, "leaf_N.i64", i64::from_le_bytes)?;
        let prob = read_raw(path, "prob_N.f32", f32::from_le_bytes)?;
        let outputs = NetworkOutputs {
            features_chw: &features,
            grid_chw: [export.channels, h / GRID_STRIDE, w / GRID_STRIDE],
            leaf: &leaf,
            prob: &prob,
            fine: None,
        };
        return localizer
            .localize_outputs(&outputs, &args.k, &args.options)
            .map_err(at);
    }
    let (data, h, w) = read_ppm(path)?;
    let image = RgbImage::new(&data, h, w).map_err(at)?;
    let once = || match &args.prior_cam_to_world {
        Some(prior) => localizer.track_with(&image, &args.k, prior, &args.options),
        None => localizer.localize_with(&image, &args.k, &args.options),
    };
    for _ in 0..warmup {
        once().map_err(at)?;
    }
    once().map_err(at)
}

fn json_line(path: &Path, found: &Localization) -> Value {
    let t = &found.timings;
    json!({
        "image": path.display().to_string(),
        "found": found.cam_to_world.is_some(),
        "rejected": found.rejected(),
        "cam_to_world": pose(&found.cam_to_world),
        "estimated_cam_to_world": pose(&found.estimated_cam_to_world),
        "confidence": found.confidence,
        "n_inliers": found.n_inliers,
        "inliers": found.inliers.iter().map(|&v| u8::from(v)).collect::<Vec<_>>(),
        "score": found.score,
        "evidence": serde_json::to_value(found.evidence).expect("plain fields"),
        "intrinsics_suspect": found.intrinsics_suspect,
        "timings_ms": {
            "extractor": t.extractor_ms, "classifier": t.classifier_ms,
            "ransac": t.ransac_ms, "match": t.match_ms,
            "confidence": t.confidence_ms, "total": t.total_ms,
        },
    })
}

fn run(args: &[String]) -> Result<(), String> {
    if args.first().map(String::as_str) == Some("--defaults") {
        print_defaults();
        return Ok(());
    }
    let args = parse_args(args)?;
    let open = OpenOptions {
        num_threads: args.threads,
        onnxruntime_path: None,
    };
    let localizer = Localizer::open_with(&args.export, &open).map_err(|e| e.to_string())?;
    let stdin_inputs = std::io::stdin()
        .lines()
        .take_while(|_| args.from_stdin)
        .map_while(Result::ok)
        .map(PathBuf::from);
    for (n, path) in args.inputs.iter().cloned().chain(stdin_inputs).enumerate() {
        let warmup = if n == 0 { args.warmup } else { 0 };
        let found = localize_one(&localizer, &args, &path, warmup)?;
        let mut out = std::io::stdout().lock();
        writeln!(out, "{}", json_line(&path, &found))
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
