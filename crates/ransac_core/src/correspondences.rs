//! One-to-many 2D–3D correspondences: pixels with NaN-padded candidate world points.

use crate::RansacError;
use crate::error::check_finite_rows;

/// Most candidates one pixel may carry (the paper's q is 10).
pub const MAX_CANDIDATES: usize = 64;

/// Validated one-to-many 2D–3D correspondences.
///
/// Input is a padded `N × q` table of candidate world points per pixel, rows with a NaN
/// being padding. Pixels without any finite candidate are dropped here (and reported as
/// outliers); for the others the finite candidates come first and the padding slots
/// repeat the first candidate, so that a min over all `q` slots needs no mask.
#[derive(Debug, Clone)]
pub struct Correspondences {
    n_rows: usize,
    q: usize,
    rows: Vec<usize>,
    pixels: Vec<[f64; 2]>,
    counts: Vec<u8>,
    slots: Vec<[f64; 3]>,
}

impl Correspondences {
    /// `pixels_n2[i]` is observed in pixels, `candidates[i * q..(i + 1) * q]` are its
    /// candidate world points. Needs at least four pixels with a finite candidate.
    pub fn new(
        pixels_n2: &[[f64; 2]],
        candidates: &[[f64; 3]],
        q: usize,
    ) -> Result<Self, RansacError> {
        if q == 0 || q > MAX_CANDIDATES {
            return Err(RansacError::invalid(
                "candidates",
                format!("must have 1..={MAX_CANDIDATES} candidates per pixel, got {q}"),
            ));
        }
        let n_rows = pixels_n2.len();
        if candidates.len() != n_rows * q {
            return Err(RansacError::invalid(
                "candidates",
                format!(
                    "has {} rows for {n_rows} pixels × {q} candidates",
                    candidates.len()
                ),
            ));
        }
        check_finite_rows(pixels_n2, "pixels")?;
        let mut out = Self {
            n_rows,
            q,
            rows: Vec::with_capacity(n_rows),
            pixels: Vec::with_capacity(n_rows),
            counts: Vec::with_capacity(n_rows),
            slots: Vec::with_capacity(n_rows * q),
        };
        for (row, (pixel, cands)) in pixels_n2.iter().zip(candidates.chunks_exact(q)).enumerate() {
            let start = out.slots.len();
            for (slot, c) in cands.iter().enumerate() {
                if c.iter().any(|v| v.is_nan()) {
                    continue;
                }
                if c.iter().any(|v| v.is_infinite()) {
                    return Err(RansacError::invalid(
                        "candidates",
                        format!("[{row}, {slot}] is infinite (use NaN for padding)"),
                    ));
                }
                out.slots.push(*c);
            }
            let count = out.slots.len() - start;
            if count == 0 {
                continue;
            }
            let first = out.slots[start];
            out.slots.resize(start + q, first);
            out.rows.push(row);
            out.pixels.push(*pixel);
            out.counts.push(count as u8);
        }
        if out.pixels.len() < 4 {
            return Err(RansacError::invalid(
                "candidates",
                format!(
                    "need at least 4 pixels with a finite candidate, got {}",
                    out.pixels.len()
                ),
            ));
        }
        Ok(out)
    }

    /// Pixels given, usable or not.
    pub fn n_rows(&self) -> usize {
        self.n_rows
    }

    /// Pixels with at least one finite candidate.
    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    /// True when no pixel is usable (never, for a value built by [`Correspondences::new`]).
    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Candidate slots per pixel (padding included).
    pub fn q(&self) -> usize {
        self.q
    }

    /// Input row of usable pixel `i`.
    pub fn row(&self, i: usize) -> usize {
        self.rows[i]
    }

    /// Observed pixel of usable pixel `i`.
    pub fn pixel(&self, i: usize) -> [f64; 2] {
        self.pixels[i]
    }

    /// Observed pixels of all usable pixels, in usable order.
    pub fn pixels(&self) -> &[[f64; 2]] {
        &self.pixels
    }

    /// The finite candidates of usable pixel `i`.
    pub fn candidates(&self, i: usize) -> &[[f64; 3]] {
        &self.slots[i * self.q..i * self.q + self.counts[i] as usize]
    }

    /// All `q` slots of usable pixel `i`, padding repeating the first candidate.
    pub fn slots(&self, i: usize) -> &[[f64; 3]] {
        &self.slots[i * self.q..(i + 1) * self.q]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAN3: [f64; 3] = [f64::NAN; 3];

    #[test]
    fn padding_is_dropped_and_refilled() {
        let pixels = [[1.0, 2.0]; 5];
        let candidates = [
            [1.0, 1.0, 1.0],
            NAN3,
            NAN3,
            NAN3,
            [2.0, 2.0, 2.0],
            [3.0, 3.0, 3.0],
            NAN3,
            [4.0, 4.0, 4.0],
            [5.0, 5.0, 5.0],
            [6.0, 6.0, 6.0],
        ];
        let c = Correspondences::new(&pixels, &candidates, 2).unwrap();
        assert_eq!((c.n_rows(), c.len()), (5, 4));
        assert_eq!(c.row(1), 2);
        assert_eq!(c.candidates(0), &[[1.0; 3]]);
        assert_eq!(c.slots(0), &[[1.0; 3], [1.0; 3]]);
        assert_eq!(c.candidates(2), &[[4.0; 3]]);
        assert_eq!(c.candidates(3), &[[5.0; 3], [6.0; 3]]);
    }

    #[test]
    fn rejects_bad_input_by_name() {
        let pixels = [[0.0, 0.0]; 4];
        let ok = [[1.0; 3]; 4];
        let arg = |r: Result<Correspondences, RansacError>| match r.unwrap_err() {
            RansacError::InvalidInput { arg, .. } => arg,
        };
        assert_eq!(arg(Correspondences::new(&pixels, &ok, 0)), "candidates");
        assert_eq!(arg(Correspondences::new(&pixels, &ok, 65)), "candidates");
        assert_eq!(
            arg(Correspondences::new(&pixels, &ok[..3], 1)),
            "candidates"
        );
        let mut bad_pixels = pixels;
        bad_pixels[2][1] = f64::INFINITY;
        assert_eq!(arg(Correspondences::new(&bad_pixels, &ok, 1)), "pixels");
        let mut padded = ok;
        padded[0] = NAN3;
        assert_eq!(arg(Correspondences::new(&pixels, &padded, 1)), "candidates");
        let mut infinite = ok;
        infinite[3][0] = f64::NEG_INFINITY;
        assert_eq!(
            arg(Correspondences::new(&pixels, &infinite, 1)),
            "candidates"
        );
    }
}
