//! Reading an export folder written by `srcloc export` (`python/srcloc/export.py`): the
//! manifest, the checksums of every file, and the arrays.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::NativeError;
use crate::confidence::{FEATURES, PROJECTED_FEATURES};

/// The newest export format this crate reads (`srcloc.export.EXPORT_FORMAT_VERSION`); it
/// reads every older one too. 2 added the projected match's calibration,
/// `projected_confidence`.
pub const EXPORT_FORMAT_VERSION: u32 = 2;
/// `manifest.json`'s `magic`.
pub const EXPORT_MAGIC: &str = "srcloc-native-export";
const MANIFEST: &str = "manifest.json";

#[derive(Debug, Deserialize)]
struct FileEntry {
    bytes: u64,
    sha256: String,
}

#[derive(Debug, Deserialize)]
struct ArrayEntry {
    file: String,
    dtype: String,
    shape: Vec<usize>,
}

/// The confidence calibration of `srcloc.confidence`: a logistic model over named features.
#[derive(Debug, Clone, Deserialize)]
pub struct Calibration {
    /// The feature names, in `srcloc.confidence.FEATURES` order.
    pub features: Vec<String>,
    /// One weight per feature, and `intercept`.
    pub coefficients: BTreeMap<String, f64>,
    /// Image blocks (rows, columns) whose coverage by inliers is the spread.
    pub spread_blocks: [usize; 2],
}

/// The projected match's calibration (`srcloc.confidence.PROJECTED_FEATURES` and
/// `PROJECTED_COEFFICIENTS`): a logistic model over that stage's evidence, whose spread is
/// over the [`Calibration`]'s `spread_blocks`.
#[derive(Debug, Clone, Deserialize)]
pub struct ProjectedCalibration {
    /// The feature names, in `srcloc.confidence.PROJECTED_FEATURES` order.
    pub features: Vec<String>,
    /// One weight per feature, and `intercept`.
    pub coefficients: BTreeMap<String, f64>,
}

#[derive(Debug, Deserialize)]
struct Manifest {
    magic: String,
    format_version: u32,
    srcloc_version: String,
    image_size: [usize; 2],
    channels: usize,
    arrays: BTreeMap<String, ArrayEntry>,
    confidence: Calibration,
    // Absent before format 2.
    projected_confidence: Option<ProjectedCalibration>,
    files: BTreeMap<String, FileEntry>,
}

/// A typed array of the export: its shape and its values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Array<T> {
    /// The shape.
    pub shape: Vec<usize>,
    /// The values, row-major.
    pub data: Vec<T>,
}

/// A verified export: every file's size and SHA-256 match the manifest.
#[derive(Debug)]
pub struct Export {
    /// The export folder.
    pub path: PathBuf,
    /// The srcloc version that wrote it.
    pub srcloc_version: String,
    /// The working size `[H, W]` in pixels that the networks take.
    pub image_size: [usize; 2],
    /// Descriptor channels C.
    pub channels: usize,
    /// The confidence calibration of the match refinement.
    pub calibration: Calibration,
    /// The projected match's calibration; `None` in a format-1 export, whose projected
    /// match can then rescue no pose (its confidence is 0).
    pub projected_calibration: Option<ProjectedCalibration>,
    /// `(n_leaves, q, 3)` candidate world points per leaf, NaN-padded.
    pub leaf_candidates: Array<f64>,
    /// The descriptor bank, when the model has one.
    pub bank: Option<Bank>,
    arrays: BTreeMap<String, ArrayEntry>,
    /// Every file's bytes, as verified against the manifest.
    files: BTreeMap<String, Vec<u8>>,
}

/// The descriptor bank (`srcloc.matching.DescriptorBank`), rows decoded to unit float32.
#[derive(Debug)]
pub struct Bank {
    /// `(M, C)` unit descriptors, row-major: `basis_CK @ codes_MK[i]`, normalised.
    pub rows_mc: Vec<f32>,
    /// `(M, K)` the same rows in the basis' coordinates: `codes_MK[i]`, normalised.
    pub rows_mk: Vec<f32>,
    /// `(C, K)` the orthonormal basis, row-major: a query's `basisᵀ q` dotted with a row of
    /// `rows_mk` is its dot with the row of `rows_mc`, at the basis' width.
    pub basis_ck: Vec<f32>,
    /// `(M, 3)` world points.
    pub points_m3: Vec<[f64; 3]>,
    /// Cells `leaf_starts[l]..leaf_starts[l + 1]` lie in leaf `l`.
    pub leaf_starts: Vec<usize>,
}

/// Element types an export stores, read little-endian.
trait Element: Sized + Copy {
    const DTYPE: &'static str;
    const SIZE: usize;
    fn from_le(bytes: &[u8]) -> Self;
}

macro_rules! element {
    ($t:ty, $name:literal) => {
        impl Element for $t {
            const DTYPE: &'static str = $name;
            const SIZE: usize = std::mem::size_of::<$t>();
            fn from_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(bytes.try_into().expect("chunks of SIZE"))
            }
        }
    };
}
element!(i8, "int8");
element!(i64, "int64");
element!(f32, "float32");
element!(f64, "float64");

impl Export {
    /// Reads and verifies the export at `path`.
    pub fn open(path: &Path) -> Result<Self, NativeError> {
        let bad = |reason: String| NativeError::bad_export(path, reason);
        let text = match fs::read(path.join(MANIFEST)) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(bad(format!("not a srcloc native export (no {MANIFEST})")));
            }
            Err(source) => {
                return Err(NativeError::Io {
                    path: path.join(MANIFEST),
                    source,
                });
            }
        };
        let value: serde_json::Value =
            serde_json::from_slice(&text).map_err(|e| bad(format!("corrupt {MANIFEST} ({e})")))?;
        if value.get("magic").and_then(|m| m.as_str()) != Some(EXPORT_MAGIC) {
            return Err(bad("not a srcloc native export (magic mismatch)".into()));
        }
        match value.get("format_version").and_then(|v| v.as_u64()) {
            Some(v) if v > u64::from(EXPORT_FORMAT_VERSION) => {
                let by = value.get("srcloc_version").and_then(|s| s.as_str());
                return Err(bad(format!(
                    "export format version {v} is newer than this srcloc reads \
                     ({EXPORT_FORMAT_VERSION}); written by srcloc {}, upgrade srcloc",
                    by.unwrap_or("?")
                )));
            }
            Some(v) if v >= 1 => {}
            other => return Err(bad(format!("invalid export format version {other:?}"))),
        }
        let manifest: Manifest = serde_json::from_value(value)
            .map_err(|e| bad(format!("incomplete or inconsistent export ({e})")))?;
        debug_assert_eq!(manifest.magic, EXPORT_MAGIC);
        debug_assert!(manifest.format_version <= EXPORT_FORMAT_VERSION);
        if manifest.format_version >= 2 && manifest.projected_confidence.is_none() {
            return Err(bad(format!(
                "projected_confidence is missing (format version {})",
                manifest.format_version
            )));
        }
        let mut files = BTreeMap::new();
        for (name, entry) in &manifest.files {
            files.insert(name.clone(), verified_file(path, name, entry)?);
        }
        for required in ["extractor.onnx", "classifier.onnx"] {
            if !manifest.files.contains_key(required) {
                return Err(bad(format!("{required} is not in the manifest's files")));
            }
        }
        let mut export = Self {
            path: path.to_path_buf(),
            srcloc_version: manifest.srcloc_version,
            image_size: manifest.image_size,
            channels: manifest.channels,
            calibration: manifest.confidence,
            projected_calibration: manifest.projected_confidence,
            leaf_candidates: Array {
                shape: vec![],
                data: vec![],
            },
            bank: None,
            arrays: manifest.arrays,
            files,
        };
        export.check_calibration()?;
        let [h, w] = export.image_size;
        if h < 32 || w < 32 || h % 8 != 0 || w % 8 != 0 || export.channels == 0 {
            return Err(bad(format!(
                "image_size {h}x{w} / {} channels is not a working size of the networks",
                export.channels
            )));
        }
        export.leaf_candidates = export.array::<f64>("leaf_candidates")?;
        let shape = &export.leaf_candidates.shape;
        if shape.len() != 3 || shape[2] != 3 || shape[1] == 0 {
            return Err(bad(format!(
                "leaf_candidates has shape {shape:?}, not (n_leaves, q, 3)"
            )));
        }
        if export.arrays.contains_key("bank_codes") {
            export.bank = Some(export.read_bank()?);
        }
        Ok(export)
    }

    /// Number of leaves.
    pub fn n_leaves(&self) -> usize {
        self.leaf_candidates.shape[0]
    }

    /// The bytes of a network file of the export (`extractor.onnx`, `classifier.onnx`).
    pub fn network(&self, name: &str) -> &[u8] {
        self.files.get(name).map_or(&[], Vec::as_slice)
    }

    /// Drops the files' bytes once the networks are built from them (the arrays are
    /// parsed on open); [`Self::network`] is empty after.
    pub(crate) fn release_files(&mut self) {
        self.files = BTreeMap::new();
    }

    fn bad(&self, reason: String) -> NativeError {
        NativeError::bad_export(&self.path, reason)
    }

    fn check_calibration(&self) -> Result<(), NativeError> {
        let c = &self.calibration;
        self.check_logistic("confidence", &c.features, &c.coefficients, &FEATURES)?;
        if c.spread_blocks.contains(&0) {
            return Err(self.bad("confidence: spread_blocks must be positive".into()));
        }
        if let Some(p) = &self.projected_calibration {
            let known = &PROJECTED_FEATURES;
            self.check_logistic("projected_confidence", &p.features, &p.coefficients, known)?;
        }
        Ok(())
    }

    /// The manifest's `block` weighs only `known` features, each with a coefficient, and has
    /// an intercept.
    fn check_logistic(
        &self,
        block: &str,
        features: &[String],
        coefficients: &BTreeMap<String, f64>,
        known: &[&str],
    ) -> Result<(), NativeError> {
        for name in features.iter().map(String::as_str).chain(["intercept"]) {
            if !coefficients.contains_key(name) {
                return Err(self.bad(format!("{block}: no coefficient for {name}")));
            }
        }
        for name in features {
            if !known.contains(&name.as_str()) {
                return Err(self.bad(format!("{block}: unknown feature {name}")));
            }
        }
        Ok(())
    }

    fn array<T: Element>(&self, name: &str) -> Result<Array<T>, NativeError> {
        let entry = self
            .arrays
            .get(name)
            .ok_or_else(|| self.bad(format!("array {name} is missing")))?;
        if entry.dtype != T::DTYPE {
            return Err(self.bad(format!(
                "array {name} is {}, expected {}",
                entry.dtype,
                T::DTYPE
            )));
        }
        let bytes = self
            .files
            .get(&entry.file)
            .ok_or_else(|| self.bad(format!("array {name}: {} is not in the files", entry.file)))?;
        let count = entry
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d));
        if count.and_then(|n| n.checked_mul(T::SIZE)) != Some(bytes.len()) {
            return Err(self.bad(format!(
                "array {name}: {} bytes do not hold shape {:?} of {}",
                bytes.len(),
                entry.shape,
                T::DTYPE
            )));
        }
        Ok(Array {
            shape: entry.shape.clone(),
            data: bytes.chunks_exact(T::SIZE).map(T::from_le).collect(),
        })
    }

    fn read_bank(&self) -> Result<Bank, NativeError> {
        let codes = self.array::<i8>("bank_codes")?;
        let basis = self.array::<f32>("bank_basis")?;
        let points = self.array::<f32>("bank_points")?;
        let starts = self.array::<i64>("bank_leaf_starts")?;
        let (m, c) = (points.shape.first().copied().unwrap_or(0), self.channels);
        let k = basis.shape.get(1).copied().unwrap_or(0);
        if points.shape != [m, 3] || basis.shape != [c, k] || codes.shape != [m, k] {
            return Err(self.bad(format!(
                "bank points {:?} / basis {:?} / codes {:?} do not match {c} channels",
                points.shape, basis.shape, codes.shape
            )));
        }
        let leaf_starts: Vec<usize> = starts
            .data
            .iter()
            .map(|&s| usize::try_from(s).unwrap_or(usize::MAX))
            .collect();
        if leaf_starts.len() != self.n_leaves() + 1
            || leaf_starts.first() != Some(&0)
            || leaf_starts.last() != Some(&m)
            || leaf_starts.windows(2).any(|w| w[0] > w[1])
        {
            return Err(self.bad(format!(
                "bank leaf_starts does not cover {m} cells of {} leaves in order",
                self.n_leaves()
            )));
        }
        // Decoded as `srcloc.matching.DescriptorBank._rows_MC`: basis @ codes, normalised
        // (accumulated in f64, so a row equals torch's float32 one to rounding).
        let mut rows_mc = vec![0f32; m * c];
        for (row, code) in rows_mc.chunks_exact_mut(c).zip(codes.data.chunks_exact(k)) {
            let mut decoded = vec![0f64; c];
            for (ch, value) in decoded.iter_mut().enumerate() {
                let b = &basis.data[ch * k..(ch + 1) * k];
                *value = b
                    .iter()
                    .zip(code)
                    .map(|(&x, &y)| f64::from(x) * f64::from(y))
                    .sum();
            }
            let norm = decoded.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            for (out, v) in row.iter_mut().zip(&decoded) {
                *out = (v / norm) as f32;
            }
        }
        let mut rows_mk: Vec<f32> = codes.data.iter().map(|&v| f32::from(v)).collect();
        for row in rows_mk.chunks_exact_mut(k.max(1)) {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            row.iter_mut().for_each(|v| *v /= norm);
        }
        let points_m3 = points
            .data
            .chunks_exact(3)
            .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
            .collect();
        Ok(Bank {
            rows_mc,
            rows_mk,
            basis_ck: basis.data,
            points_m3,
            leaf_starts,
        })
    }
}

/// The bytes of file `name`, checked against its manifest entry.
fn verified_file(root: &Path, name: &str, entry: &FileEntry) -> Result<Vec<u8>, NativeError> {
    let bad = |reason: String| NativeError::bad_export(root, reason);
    if name.contains(['/', '\\']) || name.starts_with('.') {
        return Err(bad(format!("file name {name:?} leaves the export folder")));
    }
    let path = root.join(name);
    let bytes = match fs::read(&path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad(format!("{name} is missing")));
        }
        Err(source) => return Err(NativeError::Io { path, source }),
    };
    if bytes.len() as u64 != entry.bytes {
        return Err(bad(format!(
            "{name} has {} bytes, the manifest says {} (truncated?)",
            bytes.len(),
            entry.bytes
        )));
    }
    let digest = Sha256::digest(&bytes);
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    if hex != entry.sha256 {
        return Err(bad(format!("{name} is corrupt (sha256 mismatch)")));
    }
    Ok(bytes)
}
