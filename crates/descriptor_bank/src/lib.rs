//! Descriptor matching restricted to a pixel's predicted leaf (`srcloc.matching`), and
//! matching guided by a pose ([`best_projected_cells`]).
//!
//! A leaf's K-Means centres place a pixel's 3D point only to within the leaf. The mapping
//! frames' grid cells carry exact 3D points and descriptors; grouped by leaf, each query
//! pixel is matched to the most similar cell of its leaf, which gives the one-to-one
//! correspondences of a final refinement. The bank rows are unit length, so the largest dot
//! product is the largest cosine whatever the query's scale.

#![warn(missing_docs)]

use rayon::prelude::*;

mod dot;
mod error;
mod projected;
pub use error::BankError;
pub use projected::{PosedCamera, ProjectedOptions, QueryGrid, best_projected_cells, visible_rows};

use dot::dot;

/// The cells of a descriptor bank, sorted by leaf.
#[derive(Debug, Clone, Copy)]
pub struct LeafBank<'a> {
    descriptors: &'a [f32],
    leaf_starts: &'a [usize],
    channels: usize,
}

impl<'a> LeafBank<'a> {
    /// `descriptors`: `M × channels` row-major; cells `leaf_starts[l]..leaf_starts[l + 1]`
    /// lie in leaf `l`, so `leaf_starts` runs from 0 to `M` without decreasing.
    pub fn new(
        descriptors: &'a [f32],
        leaf_starts: &'a [usize],
        channels: usize,
    ) -> Result<Self, BankError> {
        if channels == 0 || descriptors.len() % channels != 0 {
            return Err(BankError::invalid(
                "bank_descriptors",
                format!(
                    "{} values do not make rows of {channels} channels",
                    descriptors.len()
                ),
            ));
        }
        let m = descriptors.len() / channels;
        if leaf_starts.first() != Some(&0)
            || leaf_starts.last() != Some(&m)
            || leaf_starts.windows(2).any(|w| w[0] > w[1])
        {
            return Err(BankError::invalid(
                "leaf_starts",
                format!("must run from 0 to the {m} bank cells without decreasing"),
            ));
        }
        Ok(Self {
            descriptors,
            leaf_starts,
            channels,
        })
    }

    /// Number of leaves.
    pub fn n_leaves(&self) -> usize {
        self.leaf_starts.len() - 1
    }

    /// For each query row (`N × channels`), the bank cell of its leaf with the largest dot
    /// product (the first on ties), or `None` when the leaf is negative or empty.
    pub fn best_cells(
        &self,
        queries: &[f32],
        leaves: &[i64],
    ) -> Result<Vec<Option<usize>>, BankError> {
        let c = self.channels;
        if queries.len() != leaves.len() * c {
            return Err(BankError::invalid(
                "query",
                format!(
                    "{} values are not {} rows of {c} channels",
                    queries.len(),
                    leaves.len()
                ),
            ));
        }
        if let Some(&bad) = leaves.iter().find(|&&l| l >= self.n_leaves() as i64) {
            return Err(BankError::invalid(
                "leaf",
                format!("{bad} is not below the bank's {} leaves", self.n_leaves()),
            ));
        }
        Ok(queries
            .par_chunks_exact(c)
            .zip(leaves.par_iter())
            .with_min_len(64)
            .map(|(query, &leaf)| {
                let leaf = usize::try_from(leaf).ok()?;
                let (a, b) = (self.leaf_starts[leaf], self.leaf_starts[leaf + 1]);
                let mut best: Option<(f32, usize)> = None;
                for (cell, row) in (a..b).zip(self.descriptors[a * c..b * c].chunks_exact(c)) {
                    let s = dot(query, row);
                    if best.is_none_or(|(top, _)| s > top) {
                        best = Some((s, cell));
                    }
                }
                best.map(|(_, cell)| cell)
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn best_cells_equal_a_brute_force_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let c = 19; // not a multiple of 8: the tail is summed too
        let sizes = [3usize, 0, 7, 1, 12];
        let mut starts = vec![0];
        for s in sizes {
            starts.push(starts.last().unwrap() + s);
        }
        let m = *starts.last().unwrap();
        let bank: Vec<f32> = (0..m * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let leaves: Vec<i64> = (0..200).map(|_| rng.random_range(-1..5)).collect();
        let queries: Vec<f32> = (0..200 * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let found = LeafBank::new(&bank, &starts, c)
            .unwrap()
            .best_cells(&queries, &leaves)
            .unwrap();
        for (j, &leaf) in leaves.iter().enumerate() {
            let q = &queries[j * c..(j + 1) * c];
            let expected = (leaf >= 0)
                .then(|| starts[leaf as usize]..starts[leaf as usize + 1])
                .and_then(|cells| {
                    cells.max_by(|&x, &y| {
                        let sx: f64 = (0..c).map(|k| (q[k] * bank[x * c + k]) as f64).sum();
                        let sy: f64 = (0..c).map(|k| (q[k] * bank[y * c + k]) as f64).sum();
                        sx.total_cmp(&sy).then(y.cmp(&x))
                    })
                });
            assert_eq!(found[j], expected, "pixel {j} in leaf {leaf}");
        }
    }

    #[test]
    fn malformed_input_names_its_argument() {
        let bank = [0f32; 12];
        let err = |r: Result<LeafBank, BankError>| r.unwrap_err().to_string();
        assert!(err(LeafBank::new(&bank, &[0, 2, 3], 5)).starts_with("bank_descriptors"));
        assert!(err(LeafBank::new(&bank, &[0, 2, 1, 3], 4)).starts_with("leaf_starts"));
        assert!(err(LeafBank::new(&bank, &[0, 2], 4)).starts_with("leaf_starts"));
        let ok = LeafBank::new(&bank, &[0, 2, 3], 4).unwrap();
        assert!(
            ok.best_cells(&[0.0; 7], &[0, 1])
                .unwrap_err()
                .to_string()
                .starts_with("query")
        );
        assert!(
            ok.best_cells(&[0.0; 4], &[2])
                .unwrap_err()
                .to_string()
                .starts_with("leaf")
        );
    }
}
