//! The sub-cell step of the match refinements: where in its cell a matched pixel sees the
//! bank cell's surface point.

/// `(N, 2)` shift (x, y), in cells, from each query cell to the sub-cell peak of its cosine
/// similarity with the bank descriptor it was matched to: a parabola through the similarity
/// at the cell and its two neighbours per axis (the border cell repeated), no shift for a
/// flat or convex triple, clamped to half a cell.
///
/// `unit_hwc`: the query's `(H · W, C)` unit cell descriptors (`grid::unit_cells` of its
/// `(C, H, W)` map); `cells`: row-major indices into its `(H, W)` grid; `descriptors_nc`:
/// the `(N, C)` unit bank rows matched.
pub fn subcell_shift_cells(
    unit_hwc: &[f32],
    [channels, height, width]: [usize; 3],
    cells: &[usize],
    descriptors_nc: &[f32],
) -> Vec<[f64; 2]> {
    let table = unit_hwc;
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
    use crate::grid::unit_cells;

    /// [`subcell_shift_cells`] of a `(C, H, W)` map.
    fn shift_of(
        features_chw: &[f32],
        grid: [usize; 3],
        cells: &[usize],
        descriptors_nc: &[f32],
    ) -> Vec<[f64; 2]> {
        let unit = unit_cells(features_chw, grid[0], grid[1] * grid[2]);
        subcell_shift_cells(&unit, grid, cells, descriptors_nc)
    }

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
        let shift = shift_of(&features, [2, h, w], &[w + 2], &[1.0, 0.0]);
        assert!((shift[0][0] - 0.25).abs() < 0.05, "{shift:?}");
        assert_eq!(shift[0][1], 0.0); // flat along y
    }

    #[test]
    fn a_flat_map_gives_no_shift_and_a_far_peak_is_clamped_to_half_a_cell() {
        let (h, w) = (3, 5);
        let flat = vec![1f32; h * w];
        let shift = shift_of(&flat, [1, h, w], &[0, 7, 14], &[1.0; 3]);
        assert!(shift.iter().all(|s| *s == [0.0, 0.0]), "{shift:?}");
        // Similarities 0.0, 0.5, 0.9 across cells (1, 0), (1, 1), (1, 2) to the descriptor
        // (1, 0): the parabola's vertex is 4.5 cells right of (1, 1), clamped to 0.5.
        let mut features = vec![0f32; 2 * h * w];
        for r in 0..h {
            for (c, s) in [0.0f32, 0.5, 0.9, 0.9, 0.9].into_iter().enumerate() {
                features[r * w + c] = s;
                features[h * w + r * w + c] = (1.0 - s * s).sqrt();
            }
        }
        let shift = shift_of(&features, [2, h, w], &[w + 1], &[1.0, 0.0]);
        assert_eq!(shift[0], [0.5, 0.0]);
    }

    /// `(4, h, w)` unit features whose similarity to the descriptor of a point (x, y) is
    /// `(cos(a (c − x)) + cos(b (r − y))) / 2` at cell (r, c).
    fn circle_features(h: usize, w: usize, a: f64, b: f64) -> Vec<f32> {
        let mut f = vec![0f32; 4 * h * w];
        for r in 0..h {
            for c in 0..w {
                let (x, y) = (a * c as f64, b * r as f64);
                for (ch, v) in [x.cos(), x.sin(), y.cos(), y.sin()].into_iter().enumerate() {
                    f[ch * h * w + r * w + c] = (v / 2f64.sqrt()) as f32;
                }
            }
        }
        f
    }

    fn descriptor_at(x: f64, y: f64, a: f64, b: f64) -> [f32; 4] {
        let (x, y) = (a * x, b * y);
        [x.cos(), x.sin(), y.cos(), y.sin()].map(|v| (v / 2f64.sqrt()) as f32)
    }

    #[test]
    fn the_shift_is_the_closed_form_peak_of_the_parabola() {
        // For s(k) = cos(a (k − δ)), the parabola through k = −1, 0, 1 peaks at
        // tan(a δ) / (2 tan(a / 2)), which is δ to first order.
        let (a, b, h, w) = (0.2, 0.3, 6, 8);
        let features = circle_features(h, w, a, b);
        for (r0, c0, dy, dx) in [(2, 3, 0.25, -0.4), (3, 5, -0.3, 0.0), (1, 1, 0.0, 0.45)] {
            let desc = descriptor_at(c0 as f64 + dx, r0 as f64 + dy, a, b);
            let shift = shift_of(&features, [4, h, w], &[r0 * w + c0], &desc)[0];
            let want = [
                (a * dx).tan() / (2.0 * (a / 2.0).tan()),
                (b * dy).tan() / (2.0 * (b / 2.0).tan()),
            ];
            assert!((shift[0] - want[0]).abs() < 1e-4, "{shift:?} {want:?}");
            assert!((shift[1] - want[1]).abs() < 1e-4, "{shift:?} {want:?}");
        }
    }

    #[test]
    fn at_the_border_the_edge_cell_repeats() {
        // Matched to a point 3 cells left of the first column: the clamped left neighbour
        // equals the centre, so the parabola peaks exactly half a cell left, at the edge.
        let (a, h, w) = (0.3, 5, 5);
        let features = circle_features(h, w, a, a);
        let desc = descriptor_at(-3.0, 2.0, a, a);
        let shift = shift_of(&features, [4, h, w], &[2 * w], &desc)[0];
        assert!(
            (shift[0] + 0.5).abs() < 1e-6 && shift[1].abs() < 1e-6,
            "{shift:?}"
        );
    }
}
