//! What a query is localized against: the leaves' candidate points, the descriptor bank and
//! the confidence calibrations — the arrays of a `SceneModel` or of an export, checked once
//! when they are read so that every query can trust them.

use descriptor_bank::LeafBank;

use crate::confidence::{Calibration, ProjectedCalibration};
use crate::error::QueryError;

/// The arrays one query reads, built once per scene.
#[derive(Debug, Clone)]
pub struct Scene {
    /// `(n_leaves, q, 3)` candidate world points per leaf, row-major, NaN-padded.
    pub leaf_candidates: Vec<[f64; 3]>,
    /// Candidates per leaf, q.
    pub candidates_per_leaf: usize,
    /// The descriptor bank, when the model has one (without one the match stages skip).
    pub bank: Option<Bank>,
    /// The match refinement's confidence calibration.
    pub calibration: Calibration,
    /// The projected match's calibration; `None` (an export of format 1) rescues no pose.
    pub projected_calibration: Option<ProjectedCalibration>,
}

impl Scene {
    /// A scene of `leaf_candidates` (`n_leaves · q` points), the `bank` and the calibrations;
    /// the error names what does not fit.
    pub fn new(
        leaf_candidates: Vec<[f64; 3]>,
        candidates_per_leaf: usize,
        bank: Option<Bank>,
        calibration: Calibration,
        projected_calibration: Option<ProjectedCalibration>,
    ) -> Result<Self, QueryError> {
        let q = candidates_per_leaf;
        if q == 0 || leaf_candidates.is_empty() || leaf_candidates.len() % q != 0 {
            return Err(QueryError::invalid(
                "leaf_candidates",
                format!(
                    "{} points are not (n_leaves, {q}, 3)",
                    leaf_candidates.len()
                ),
            ));
        }
        let n_leaves = leaf_candidates.len() / q;
        if let Some(bank) = &bank {
            if bank.leaf_starts.len() != n_leaves + 1 {
                return Err(QueryError::invalid(
                    "bank",
                    format!(
                        "leaf_starts has {} entries, not one per leaf of {n_leaves} and 1",
                        bank.leaf_starts.len()
                    ),
                ));
            }
        }
        if let Some(problem) = calibration.problem() {
            return Err(QueryError::invalid("confidence", problem));
        }
        if let Some(problem) = projected_calibration.as_ref().and_then(|p| p.problem()) {
            return Err(QueryError::invalid("projected_confidence", problem));
        }
        Ok(Self {
            leaf_candidates,
            candidates_per_leaf,
            bank,
            calibration,
            projected_calibration,
        })
    }

    /// Number of leaves.
    pub fn n_leaves(&self) -> usize {
        self.leaf_candidates.len() / self.candidates_per_leaf
    }

    /// The q candidate points of leaf `leaf`.
    pub(crate) fn candidates(&self, leaf: usize) -> &[[f64; 3]] {
        let q = self.candidates_per_leaf;
        &self.leaf_candidates[leaf * q..(leaf + 1) * q]
    }
}

/// The descriptor bank (`srcloc.matching.DescriptorBank`): mapping-frame grid cells sorted
/// by leaf, each a unit descriptor and a world point.
#[derive(Debug, Clone)]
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
    /// Descriptor channels C.
    pub channels: usize,
    /// Each row's fine descriptor, for the feature-metric refinement; `None` (a model or
    /// export written before it) skips that stage.
    pub fine: Option<FineRows>,
}

/// Each bank row's unit descriptor on the extractor's fine map (`srcloc.matching.
/// DescriptorBank.fine_codes`): the map at the row's own pixel in its mapping frame.
#[derive(Debug, Clone)]
pub struct FineRows {
    /// `(M, C)` unit rows.
    pub rows_mc: Vec<f32>,
    /// Channels C of the fine map.
    pub channels: usize,
    /// Image pixels per fine-map pixel.
    pub stride_px: usize,
}

impl FineRows {
    /// The unit row of bank row `row`.
    pub fn row(&self, row: usize) -> &[f32] {
        &self.rows_mc[row * self.channels..(row + 1) * self.channels]
    }

    /// The world points (of the bank's `points_m3`) and the `(N, C)` fine rows of bank rows
    /// `rows`, in their order: what the feature-metric refinement fits.
    pub fn gather(&self, points_m3: &[[f64; 3]], rows: &[usize]) -> (Vec<[f64; 3]>, Vec<f32>) {
        let points = rows.iter().map(|&row| points_m3[row]).collect();
        let descriptors = rows
            .iter()
            .flat_map(|&row| self.row(row))
            .copied()
            .collect();
        (points, descriptors)
    }
}

impl Bank {
    /// The bank of int8 `codes_mk` (M, K) in the orthonormal `basis_ck` (C, K), with the
    /// cells' `points_m3` and `leaf_starts` (non-decreasing from 0 to M, as
    /// `descriptor_bank::LeafBank` checks them); the error names the array that does not fit.
    pub fn decode(
        codes_mk: &[i8],
        basis_ck: Vec<f32>,
        channels: usize,
        points_m3: Vec<[f64; 3]>,
        leaf_starts: Vec<usize>,
    ) -> Result<Self, QueryError> {
        let (m, c) = (points_m3.len(), channels);
        let k = basis_ck.len().checked_div(c).unwrap_or(0);
        if c == 0 || k == 0 || basis_ck.len() != c * k || codes_mk.len() != m * k {
            return Err(QueryError::invalid(
                "bank",
                format!(
                    "{m} points / {} basis values / {} codes do not match {c} channels",
                    basis_ck.len(),
                    codes_mk.len()
                ),
            ));
        }
        let rows_mc = decode_rows(codes_mk, &basis_ck, c);
        // The search's own check of the leaf ranges, so that there is one.
        LeafBank::new(&rows_mc, &leaf_starts, c)?;
        Ok(Self {
            rows_mc,
            rows_mk: unit_rows(codes_mk, k),
            basis_ck,
            points_m3,
            leaf_starts,
            channels,
            fine: None,
        })
    }

    /// The bank with each row's fine descriptor: int8 `codes_mc` `(M, channels)`, each row
    /// a direction (normalised here), of the fine map of `stride_px`.
    pub fn with_fine(
        mut self,
        codes_mc: &[i8],
        channels: usize,
        stride_px: usize,
    ) -> Result<Self, QueryError> {
        let m = self.points_m3.len();
        if channels == 0 || stride_px == 0 || codes_mc.len() != m * channels {
            return Err(QueryError::invalid(
                "bank",
                format!(
                    "{} fine codes are not {m} rows of {channels} channels (stride {stride_px} px)",
                    codes_mc.len()
                ),
            ));
        }
        self.fine = Some(FineRows {
            rows_mc: unit_rows(codes_mc, channels),
            channels,
            stride_px,
        });
        Ok(self)
    }

    /// The basis' width K.
    pub fn basis_width(&self) -> usize {
        self.basis_ck.len() / self.channels
    }

    /// The unit descriptor of row `row`.
    pub fn row(&self, row: usize) -> &[f32] {
        &self.rows_mc[row * self.channels..(row + 1) * self.channels]
    }
}

/// `(M, C)` unit rows `basis @ code`, normalised, accumulated in f64 so that the result is
/// the exact product rounded once.
pub fn decode_rows(codes_mk: &[i8], basis_ck: &[f32], channels: usize) -> Vec<f32> {
    let k = basis_ck.len() / channels.max(1);
    let m = codes_mk.len() / k.max(1);
    let mut rows_mc = vec![0f32; m * channels];
    let mut decoded = vec![0f64; channels];
    for (row, code) in rows_mc
        .chunks_exact_mut(channels)
        .zip(codes_mk.chunks_exact(k))
    {
        for (ch, value) in decoded.iter_mut().enumerate() {
            let b = &basis_ck[ch * k..(ch + 1) * k];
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
    rows_mc
}

/// `(M, K)` the codes as unit float rows.
fn unit_rows(codes_mk: &[i8], k: usize) -> Vec<f32> {
    let mut rows: Vec<f32> = codes_mk.iter().map(|&v| f32::from(v)).collect();
    for row in rows.chunks_exact_mut(k) {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|v| *v /= norm);
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_decodes_to_the_unit_product_of_basis_and_code() {
        // Basis: the first two of three axes, scaled rows only by the normalisation.
        let basis = vec![1.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let bank =
            Bank::decode(&[3, 4, -127, 0], basis, 3, vec![[0.0; 3]; 2], vec![0, 1, 2]).unwrap();
        assert_eq!(bank.row(0), &[0.6, 0.8, 0.0]);
        assert_eq!(bank.row(1), &[-1.0, 0.0, 0.0]);
        assert_eq!(&bank.rows_mk[..2], &[0.6, 0.8]);
        assert_eq!(bank.basis_width(), 2);
    }

    #[test]
    fn a_bank_that_does_not_fit_is_named() {
        let basis = vec![1.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let unsorted = Bank::decode(
            &[1, 0, 0, 1],
            basis.clone(),
            3,
            vec![[0.0; 3]; 2],
            vec![0, 2, 1],
        );
        assert!(
            unsorted
                .unwrap_err()
                .to_string()
                .starts_with("leaf_starts: must run from 0")
        );
        let short = Bank::decode(&[1, 0], basis, 3, vec![[0.0; 3]; 2], vec![0, 2]);
        assert!(short.unwrap_err().to_string().starts_with("bank: 2 points"));
    }
}
