//! Reading an export folder written by `srcloc export` (`python/srcloc/export.py`): the
//! manifest, the checksums of every file, and the arrays.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use query_core::{Bank, Calibration, ProjectedCalibration, QueryError, Scene};

use crate::NativeError;

/// The newest export format this crate reads (`srcloc.export.EXPORT_FORMAT_VERSION`); it
/// reads every older one too. 2 added the projected match's calibration,
/// `projected_confidence`; 3 the fine map of the feature-metric refinement (`fine_HWC`,
/// `bank_fine`, `fine_stride_px`); 4 `fine.onnx`, the fine map alone, which the tracked step
/// runs instead of the whole extractor (an older export tracks on the whole one's).
pub const EXPORT_FORMAT_VERSION: u32 = 4;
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
    // Absent before format 3; 0: no fine map.
    #[serde(default)]
    fine_stride_px: usize,
    files: BTreeMap<String, FileEntry>,
}

impl Manifest {
    /// The manifest of the export at `root`: its magic, a format version this crate reads,
    /// and every field that version has.
    fn read(root: &Path) -> Result<Self, NativeError> {
        let bad = |reason: String| NativeError::bad_export(root, reason);
        let text = read_file(&root.join(MANIFEST), || {
            bad(format!("not a srcloc native export (no {MANIFEST})"))
        })?;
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
        Ok(manifest)
    }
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
    /// Image pixels per pixel of the extractor's fine map, `fine_HWC`; 0: the export has
    /// none (written before format 3, or by an extractor without one).
    pub fine_stride_px: usize,
    /// What a query is localized against: the leaves' candidates (`(n_leaves, q, 3)`,
    /// NaN-padded), the descriptor bank when the model has one, and the calibrations (no
    /// projected one in a format-1 export, whose projected match can then rescue no pose).
    pub scene: Scene,
    arrays: BTreeMap<String, ArrayEntry>,
    /// Every file's bytes, as verified against the manifest.
    files: BTreeMap<String, Vec<u8>>,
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
        let manifest = Manifest::read(path)?;
        let mut files = BTreeMap::new();
        for (name, entry) in &manifest.files {
            files.insert(name.clone(), verified_file(path, name, entry)?);
        }
        for required in ["extractor.onnx", "classifier.onnx"] {
            if !manifest.files.contains_key(required) {
                return Err(NativeError::bad_export(
                    path,
                    format!("{required} is not in the manifest's files"),
                ));
            }
        }
        let mut export = Self {
            path: path.to_path_buf(),
            srcloc_version: manifest.srcloc_version,
            image_size: manifest.image_size,
            channels: manifest.channels,
            fine_stride_px: manifest.fine_stride_px,
            scene: Scene {
                leaf_candidates: Vec::new(),
                candidates_per_leaf: 1,
                bank: None,
                calibration: Calibration::default(),
                projected_calibration: None,
            },
            arrays: manifest.arrays,
            files,
        };
        let [h, w] = export.image_size;
        if h < 32 || w < 32 || h % 8 != 0 || w % 8 != 0 || export.channels == 0 {
            return Err(export.bad(format!(
                "image_size {h}x{w} / {} channels is not a working size of the networks",
                export.channels
            )));
        }
        export.scene = export.read_scene(manifest.confidence, manifest.projected_confidence)?;
        Ok(export)
    }

    /// The scene of the export's arrays and the manifest's calibrations.
    fn read_scene(
        &self,
        calibration: Calibration,
        projected_calibration: Option<ProjectedCalibration>,
    ) -> Result<Scene, NativeError> {
        let candidates = self.array::<f64>("leaf_candidates")?;
        let shape = &candidates.shape;
        if shape.len() != 3 || shape[2] != 3 || shape[1] == 0 || shape[0] == 0 {
            return Err(self.bad(format!(
                "leaf_candidates has shape {shape:?}, not (n_leaves, q, 3)"
            )));
        }
        let (n_leaves, q) = (shape[0], shape[1]);
        let leaf_candidates = candidates.data.chunks_exact(3).map(|p| [p[0], p[1], p[2]]);
        let bank = if self.arrays.contains_key("bank_codes") {
            Some(self.read_bank(n_leaves)?)
        } else {
            None
        };
        Scene::new(
            leaf_candidates.collect(),
            q,
            bank,
            calibration,
            projected_calibration,
        )
        .map_err(|e| self.bad_scene(e))
    }

    /// Number of leaves.
    pub fn n_leaves(&self) -> usize {
        self.scene.n_leaves()
    }

    /// Whether the export holds the network file `name` (before [`Self::release_files`]).
    pub fn has_network(&self, name: &str) -> bool {
        self.files.contains_key(name)
    }

    /// The bytes of a network file of the export (`extractor.onnx`, `fine.onnx`,
    /// `classifier.onnx`).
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

    /// The scene's refusal as the export's: the arrays and calibrations are its content.
    fn bad_scene(&self, e: QueryError) -> NativeError {
        self.bad(e.to_string())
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

    fn read_bank(&self, n_leaves: usize) -> Result<Bank, NativeError> {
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
        if leaf_starts.len() != n_leaves + 1 {
            return Err(self.bad(format!(
                "bank leaf_starts does not cover {m} cells of {n_leaves} leaves in order"
            )));
        }
        let points_m3 = points
            .data
            .chunks_exact(3)
            .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
            .collect();
        let bank = Bank::decode(&codes.data, basis.data, c, points_m3, leaf_starts)
            .map_err(|e| self.bad_scene(e))?;
        if !self.arrays.contains_key("bank_fine") {
            return Ok(bank);
        }
        let fine = self.array::<i8>("bank_fine")?;
        if fine.shape.len() != 2 || fine.shape[0] != m || self.fine_stride_px == 0 {
            return Err(self.bad(format!(
                "bank_fine {:?} at stride {} px is not a fine row for each of {m} cells",
                fine.shape, self.fine_stride_px
            )));
        }
        bank.with_fine(&fine.data, fine.shape[1], self.fine_stride_px)
            .map_err(|e| self.bad_scene(e))
    }
}

/// The bytes of file `name`, checked against its manifest entry.
fn verified_file(root: &Path, name: &str, entry: &FileEntry) -> Result<Vec<u8>, NativeError> {
    let bad = |reason: String| NativeError::bad_export(root, reason);
    if name.contains(['/', '\\']) || name.starts_with('.') {
        return Err(bad(format!("file name {name:?} leaves the export folder")));
    }
    let bytes = read_file(&root.join(name), || bad(format!("{name} is missing")))?;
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

/// The bytes of the file at `path`; `missing()` when there is none.
fn read_file(path: &Path, missing: impl FnOnce() -> NativeError) -> Result<Vec<u8>, NativeError> {
    match fs::read(path) {
        Ok(bytes) => Ok(bytes),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(missing()),
        Err(source) => Err(NativeError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}
