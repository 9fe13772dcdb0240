//! The sub-cell step of the match refinement (`srcloc.matching.subcell_shift_cells`).

/// `(N, 2)` shift (x, y), in cells, from each query cell to the sub-cell peak of its cosine
/// similarity with the bank descriptor it was matched to: a parabola through the similarity
/// at the cell and its two neighbours per axis (the border cell repeated), no shift for a
/// flat or convex triple, clamped to half a cell.
///
/// `features_chw`: the query's `(C, H, W)` descriptor map, row-major; `cells`: row-major
/// indices into its `(H, W)` grid; `descriptors_nc`: the `(N, C)` unit bank rows matched.
pub fn subcell_shift_cells(
    features_chw: &[f32],
    [channels, height, width]: [usize; 3],
    cells: &[usize],
    descriptors_nc: &[f32],
) -> Vec<[f64; 2]> {
    let hw = height * width;
    // Unit cells as contiguous rows.
    let mut table = vec![0f32; hw * channels];
    for (cell, row) in table.chunks_exact_mut(channels).enumerate() {
        for (ch, value) in row.iter_mut().enumerate() {
            *value = features_chw[ch * hw + cell];
        }
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|v| *v /= norm);
    }
    let similarity = |cell: usize, desc: &[f32], dr: isize, dc: isize| {
        let r = (cell / width) as isize + dr;
        let c = (cell % width) as isize + dc;
        let r = r.clamp(0, height as isize - 1) as usize;
        let c = c.clamp(0, width as isize - 1) as usize;
        let row = &table[(r * width + c) * channels..][..channels];
        f64::from(row.iter().zip(desc).map(|(a, b)| a * b).sum::<f32>())
    };
    cells
        .iter()
        .zip(descriptors_nc.chunks_exact(channels))
        .map(|(&cell, desc)| {
            let centre = similarity(cell, desc, 0, 0);
            let offset = |minus: f64, plus: f64| {
                let curvature = minus - 2.0 * centre + plus;
                if curvature < -1e-6 {
                    (0.5 * (minus - plus) / curvature).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            };
            [
                offset(similarity(cell, desc, 0, -1), similarity(cell, desc, 0, 1)),
                offset(similarity(cell, desc, -1, 0), similarity(cell, desc, 1, 0)),
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_parabola_peak_between_cells_is_found() {
        // One channel pair whose similarity to the descriptor (1, 0) peaks at x = 2.25.
        let (h, w) = (3, 5);
        let mut features = vec![0f32; 2 * h * w];
        for r in 0..h {
            for c in 0..w {
                let s = 1.0 - 0.1 * (c as f32 - 2.25).powi(2);
                features[r * w + c] = s;
                features[h * w + r * w + c] = (1.0 - s * s).max(0.0).sqrt();
            }
        }
        let shift = subcell_shift_cells(&features, [2, h, w], &[w + 2], &[1.0, 0.0]);
        assert!((shift[0][0] - 0.25).abs() < 0.05, "{shift:?}");
        assert_eq!(shift[0][1], 0.0); // flat along y
    }
}
