//! The tree file: `SRCLKMT\0`, a little-endian `u32` format version, then the tree as
//! little-endian arrays, then an FNV-1a 64 checksum of everything before it.
//!
//! ```text
//! n_levels u32 · branching u32×n_levels · q u32 · seed u64
//! per level: slot centres f64×3×slots (NaN where absent)
//! level_inertia f64×n_levels
//! n_leaves u32 · candidate_counts u32×n_leaves · candidates f64×3×q×n_leaves
//! leaf_point_counts u64×n_leaves · checksum u64
//! ```

use std::io::Write;
use std::path::Path;

use crate::error::KmeansError;
use crate::points::Point;
use crate::tree::{PartitionTree, Parts, slot_counts};

const MAGIC: &[u8; 8] = b"SRCLKMT\0";
/// The file format version this build writes and the newest it reads.
pub const FORMAT_VERSION: u32 = 1;

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| format!("truncated (file ends inside {what})"))?;
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn f64s(&mut self, n: usize, what: &str) -> Result<Vec<f64>, String> {
        let len = n
            .checked_mul(8)
            .ok_or_else(|| format!("{what}: absurd size"))?;
        Ok(self
            .take(len, what)?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn points(&mut self, n: usize, what: &str) -> Result<Vec<Point>, String> {
        let flat = self.f64s(n.checked_mul(3).ok_or("absurd size")?, what)?;
        Ok(flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
    }
}

impl PartitionTree {
    /// The file's bytes (see the module docs).
    pub fn to_bytes(&self) -> Vec<u8> {
        let parts = &self.parts;
        let mut b = Vec::new();
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        b.extend_from_slice(&(parts.branching.len() as u32).to_le_bytes());
        for &m in &parts.branching {
            b.extend_from_slice(&(m as u32).to_le_bytes());
        }
        b.extend_from_slice(&(parts.leaf_centers as u32).to_le_bytes());
        b.extend_from_slice(&parts.seed.to_le_bytes());
        let put_points = |b: &mut Vec<u8>, pts: &[Point]| {
            for v in pts.iter().flatten() {
                b.extend_from_slice(&v.to_le_bytes());
            }
        };
        for level in &parts.level_centres {
            put_points(&mut b, level);
        }
        for v in &parts.level_inertia {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&(parts.candidate_counts.len() as u32).to_le_bytes());
        for c in &parts.candidate_counts {
            b.extend_from_slice(&c.to_le_bytes());
        }
        put_points(&mut b, &parts.candidates);
        for c in &parts.leaf_point_counts {
            b.extend_from_slice(&c.to_le_bytes());
        }
        let checksum = fnv1a(&b);
        b.extend_from_slice(&checksum.to_le_bytes());
        b
    }

    /// Parses a tree file's bytes; the error says what is wrong with them.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err("not a srcloc partition-tree file (wrong magic bytes)".into());
        }
        let mut r = Reader { bytes, at: 8 };
        let version = r.u32("the version")?;
        if version != FORMAT_VERSION {
            return Err(format!(
                "format version {version}; this build of srcloc reads version {FORMAT_VERSION}"
            ));
        }
        if bytes.len() < 8 + 4 + 8 {
            return Err("truncated (no checksum)".into());
        }
        let (body, tail) = bytes.split_at(bytes.len() - 8);
        if fnv1a(body) != u64::from_le_bytes(tail.try_into().unwrap()) {
            return Err("corrupt or truncated (checksum mismatch)".into());
        }
        let mut r = Reader {
            bytes: body,
            at: r.at,
        };
        let n_levels = r.u32("the header")? as usize;
        if n_levels == 0 || n_levels > 64 {
            return Err(format!("implausible level count {n_levels}"));
        }
        let branching = (0..n_levels)
            .map(|_| r.u32("the header").map(|m| m as usize))
            .collect::<Result<Vec<_>, _>>()?;
        let slots = slot_counts(&branching).ok_or("implausible branching")?;
        let q = r.u32("the header")? as usize;
        let seed = r.u64("the header")?;
        let level_centres = slots
            .iter()
            .map(|&n| r.points(n, "the level centres"))
            .collect::<Result<Vec<_>, _>>()?;
        let level_inertia = r.f64s(n_levels, "the level inertia")?;
        let n_leaves = r.u32("the leaf count")? as usize;
        let candidate_counts = (0..n_leaves)
            .map(|_| r.u32("the candidate counts"))
            .collect::<Result<Vec<_>, _>>()?;
        let candidates = r.points(
            n_leaves.checked_mul(q).ok_or("absurd size")?,
            "the candidates",
        )?;
        let leaf_point_counts = (0..n_leaves)
            .map(|_| r.u64("the leaf point counts"))
            .collect::<Result<Vec<_>, _>>()?;
        if r.at != body.len() {
            return Err(format!(
                "{} unexpected bytes after the tree",
                body.len() - r.at
            ));
        }
        PartitionTree::from_parts(Parts {
            branching,
            leaf_centers: q,
            seed,
            level_centres,
            level_inertia,
            candidates,
            candidate_counts,
            leaf_point_counts,
        })
        .map_err(|e| format!("inconsistent tree: {e}"))
    }

    /// Writes the tree atomically: a temporary file in the same folder, then a rename.
    pub fn save(&self, path: &Path) -> Result<(), KmeansError> {
        let name = path
            .file_name()
            .ok_or_else(|| KmeansError::invalid("path", "has no file name"))?;
        let mut tmp_name = name.to_os_string();
        tmp_name.push(format!(".tmp-{}", std::process::id()));
        let tmp = path.with_file_name(tmp_name);
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(&self.to_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, path)
        };
        write().map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            KmeansError::io(path, &e)
        })
    }

    /// Reads a tree written by [`PartitionTree::save`]: `BadFile` for a corrupt, truncated or
    /// newer file, `Io` when it cannot be read.
    pub fn load(path: &Path) -> Result<Self, KmeansError> {
        let bytes = std::fs::read(path).map_err(|e| KmeansError::io(path, &e))?;
        Self::from_bytes(&bytes).map_err(|reason| KmeansError::bad_file(path, reason))
    }
}
