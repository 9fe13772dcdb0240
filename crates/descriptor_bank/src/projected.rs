//! Matching guided by a pose: each query grid cell against the bank cells whose world
//! points the pose projects near it, whatever their leaf.
//!
//! The leaf match ([`crate::LeafBank`]) loses every pixel whose leaf the classifier got
//! wrong, which on views far from the mapping frames is most of them. Once a pose is
//! known to within a few pixels, where a bank cell's point lands in the query says which
//! query cells can see it; the most similar of those near candidates is the match. A
//! point hidden behind a nearer surface from the query's viewpoint would still project
//! into the image, so each grid cell keeps only the points within a depth slack of the
//! nearest point that lands in it (a z-buffer of the bank's own points).

use rayon::prelude::*;

use crate::dot::dot;
use crate::error::BankError;

/// A pinhole camera and its pose: a world point `X` lands at pixel `K (R X + t)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosedCamera {
    /// `K`, row-major (fx, 0, cx, 0, fy, cy, 0, 0, 1 for a pinhole).
    pub k_33: [f64; 9],
    /// `R` (row-major) and `t` of `cam_from_world`, as the first 3 rows of the 4 × 4.
    pub cam_from_world_34: [f64; 12],
}

impl PosedCamera {
    /// The camera-frame depth and the pixel of world point `p`, or `None` behind the camera.
    fn project(&self, p: [f64; 3]) -> Option<(f64, [f64; 2])> {
        let (r, k) = (&self.cam_from_world_34, &self.k_33);
        let [x, y, z] = p;
        let c = [
            r[0] * x + r[1] * y + r[2] * z + r[3],
            r[4] * x + r[5] * y + r[6] * z + r[7],
            r[8] * x + r[9] * y + r[10] * z + r[11],
        ];
        if c[2].partial_cmp(&MIN_DEPTH_M) != Some(std::cmp::Ordering::Greater) {
            return None;
        }
        let h = [
            k[0] * c[0] + k[1] * c[1] + k[2] * c[2],
            k[3] * c[0] + k[4] * c[1] + k[5] * c[2],
            k[6] * c[0] + k[7] * c[1] + k[8] * c[2],
        ];
        Some((c[2], [h[0] / h[2], h[1] / h[2]]))
    }
}

/// Points nearer the camera than this (metres) are not matched.
const MIN_DEPTH_M: f64 = 0.05;

/// Options of [`best_projected_cells`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectedOptions {
    /// Query cells searched around where a point lands: ±this many cells in x and y.
    pub radius_cells: usize,
    /// A point is hidden when it lies deeper than the nearest point of its grid cell by
    /// more than this fraction of that depth plus [`Self::depth_slack_m`].
    pub depth_slack: f64,
    /// The absolute part of the depth test, metres.
    pub depth_slack_m: f64,
}

impl Default for ProjectedOptions {
    fn default() -> Self {
        Self {
            radius_cells: 1,
            depth_slack: 0.1,
            depth_slack_m: 0.05,
        }
    }
}

/// A query's descriptors on its grid: `grid_hw` cells of `stride_px` pixels, row-major;
/// cell `(i, j)` covers pixels `[s·j, s·(j+1)) × [s·i, s·(i+1))`.
#[derive(Debug, Clone, Copy)]
pub struct QueryGrid<'a> {
    /// `grid_hw[0] · grid_hw[1]` descriptors, `channels` each, row-major.
    pub descriptors: &'a [f32],
    /// Rows and columns of the grid.
    pub grid_hw: [usize; 2],
    /// Pixels per cell side.
    pub stride_px: f64,
}

/// For each cell of `query`, the bank row with the largest dot product among those whose
/// point `camera` projects within `options.radius_cells` cells of it and that pass the
/// depth test, or `None` (the first row on ties).
///
/// `bank_rows`: `M × channels` row-major; `points_m3`: the `M` world points.
pub fn best_projected_cells(
    bank_rows: &[f32],
    points_m3: &[[f64; 3]],
    channels: usize,
    query: &QueryGrid,
    camera: &PosedCamera,
    options: &ProjectedOptions,
) -> Result<Vec<Option<usize>>, BankError> {
    let ([gh, gw], stride, queries) = (query.grid_hw, query.stride_px, query.descriptors);
    let c = channels;
    if c == 0 || bank_rows.len() != points_m3.len() * c {
        return Err(BankError::invalid(
            "bank_rows",
            format!(
                "{} values are not {} rows of {c} channels",
                bank_rows.len(),
                points_m3.len()
            ),
        ));
    }
    if queries.len() != gh * gw * c {
        return Err(BankError::invalid(
            "queries",
            format!(
                "{} values are not {gh} x {gw} cells of {c} channels",
                queries.len()
            ),
        ));
    }
    if !stride.is_finite()
        || stride <= 0.0
        || camera
            .k_33
            .iter()
            .chain(&camera.cam_from_world_34)
            .any(|v| !v.is_finite())
    {
        return Err(BankError::invalid(
            "camera",
            "K, the pose and the stride must be finite, the stride positive",
        ));
    }
    if !(options.depth_slack >= 0.0 && options.depth_slack_m >= 0.0) {
        return Err(BankError::invalid(
            "depth_slack",
            format!(
                "{} and {} m must be >= 0 (inf: no depth test)",
                options.depth_slack, options.depth_slack_m
            ),
        ));
    }
    let buckets = CellBuckets::visible(points_m3, query.grid_hw, query.stride_px, camera, options);
    Ok(buckets.best_rows(bank_rows, c, query, options.radius_cells))
}

/// The rows of `points_m3` that `camera` projects into a grid of `grid_hw` cells of
/// `stride_px` pixels and that pass `options`' depth test there, in row order: the points
/// [`best_projected_cells`] matches among, for a caller that compares them otherwise (the
/// tracked step's fine map).
pub fn visible_rows(
    points_m3: &[[f64; 3]],
    grid_hw: [usize; 2],
    stride_px: f64,
    camera: &PosedCamera,
    options: &ProjectedOptions,
) -> Vec<usize> {
    let mut rows = CellBuckets::visible(points_m3, grid_hw, stride_px, camera, options).rows;
    rows.sort_unstable();
    rows
}

/// The bank rows whose points pass the depth test, bucketed by the query grid cell their
/// point lands in, in row order: cell `n` holds `rows[starts[n]..starts[n + 1]]`.
struct CellBuckets {
    starts: Vec<usize>,
    rows: Vec<usize>,
}

impl CellBuckets {
    fn visible(
        points_m3: &[[f64; 3]],
        [gh, gw]: [usize; 2],
        stride: f64,
        camera: &PosedCamera,
        options: &ProjectedOptions,
    ) -> Self {
        // Each visible point's grid cell and depth; then the cells' nearest depth.
        let landed: Vec<Option<(usize, f64)>> = points_m3
            .par_iter()
            .with_min_len(1024)
            .map(|&p| {
                let (z, [u, v]) = camera.project(p)?;
                let (col, row) = ((u / stride).floor(), (v / stride).floor());
                let inside = col >= 0.0 && row >= 0.0 && col < gw as f64 && row < gh as f64;
                inside.then(|| (row as usize * gw + col as usize, z))
            })
            .collect();
        let mut nearest = vec![f64::INFINITY; gh * gw];
        for &(cell, z) in landed.iter().flatten() {
            nearest[cell] = nearest[cell].min(z);
        }
        // The visible rows bucketed by cell, in row order (a counting sort).
        let mut starts = vec![0usize; gh * gw + 1];
        let visible = |&(cell, z): &(usize, f64)| {
            z <= nearest[cell] * (1.0 + options.depth_slack) + options.depth_slack_m
        };
        for &(cell, _) in landed.iter().flatten().filter(|l| visible(l)) {
            starts[cell + 1] += 1;
        }
        for i in 0..gh * gw {
            starts[i + 1] += starts[i];
        }
        let mut fill = starts.clone();
        let mut rows = vec![0usize; starts[gh * gw]];
        for (row, landing) in landed.iter().enumerate() {
            if let Some(l) = landing.filter(|l| visible(l)) {
                rows[fill[l.0]] = row;
                fill[l.0] += 1;
            }
        }
        Self { starts, rows }
    }

    /// For each cell of `query`, the row of `bank_rows` (`channels` values each) with the
    /// largest dot product among the rows of the cells within ±`radius` cells of it, or
    /// `None` (the first row on ties).
    fn best_rows(
        &self,
        bank_rows: &[f32],
        channels: usize,
        query: &QueryGrid,
        radius: usize,
    ) -> Vec<Option<usize>> {
        let ([gh, gw], c, r) = (query.grid_hw, channels, radius);
        query
            .descriptors
            .par_chunks_exact(c)
            .enumerate()
            .with_min_len(64)
            .map(|(cell, query)| {
                let (i, j) = (cell / gw, cell % gw);
                let mut best: Option<(f32, usize)> = None;
                for ni in i.saturating_sub(r)..(i + r + 1).min(gh) {
                    for nj in j.saturating_sub(r)..(j + r + 1).min(gw) {
                        for &row in self.rows_of(ni * gw + nj) {
                            let s = dot(query, &bank_rows[row * c..(row + 1) * c]);
                            let first =
                                best.is_none_or(|(top, at)| s > top || (s == top && row < at));
                            if first {
                                best = Some((s, row));
                            }
                        }
                    }
                }
                best.map(|(_, row)| row)
            })
            .collect()
    }

    /// The visible rows of grid cell `n`.
    fn rows_of(&self, n: usize) -> &[usize] {
        &self.rows[self.starts[n]..self.starts[n + 1]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const CAMERA: PosedCamera = PosedCamera {
        k_33: [100.0, 0.0, 40.0, 0.0, 100.0, 30.0, 0.0, 0.0, 1.0],
        // A quarter turn about y, then 0.5 m along z: x_cam = -z_world, z_cam = x_world + 0.5.
        cam_from_world_34: [0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.5],
    };

    fn grid_of(descriptors: &[f32], grid_hw: [usize; 2], stride_px: f64) -> QueryGrid<'_> {
        QueryGrid {
            descriptors,
            grid_hw,
            stride_px,
        }
    }

    /// The rule of `best_projected_cells`, one query cell and one bank row at a time.
    fn brute_force(
        bank: &[f32],
        points: &[[f64; 3]],
        queries: &[f32],
        c: usize,
        [gh, gw]: [usize; 2],
        stride: f64,
        o: &ProjectedOptions,
    ) -> Vec<Option<usize>> {
        let cell_of = |p: [f64; 3]| {
            let (z, [u, v]) = CAMERA.project(p)?;
            let (col, row) = ((u / stride).floor() as i64, (v / stride).floor() as i64);
            (col >= 0 && row >= 0 && col < gw as i64 && row < gh as i64).then_some((row, col, z))
        };
        let nearest = |row: i64, col: i64| {
            points
                .iter()
                .filter_map(|&p| cell_of(p))
                .filter(|&(r, cc, _)| (r, cc) == (row, col))
                .map(|(_, _, z)| z)
                .fold(f64::INFINITY, f64::min)
        };
        (0..gh * gw)
            .map(|cell| {
                let (i, j) = ((cell / gw) as i64, (cell % gw) as i64);
                let q = &queries[cell * c..(cell + 1) * c];
                let mut best: Option<(f64, usize)> = None;
                for (m, &p) in points.iter().enumerate() {
                    let Some((row, col, z)) = cell_of(p) else {
                        continue;
                    };
                    let r = o.radius_cells as i64;
                    let near = (row - i).abs() <= r && (col - j).abs() <= r;
                    let shown = z <= nearest(row, col) * (1.0 + o.depth_slack) + o.depth_slack_m;
                    if near && shown {
                        let s: f64 = (0..c).map(|k| (q[k] * bank[m * c + k]) as f64).sum();
                        if best.is_none_or(|(top, _)| s > top) {
                            best = Some((s, m));
                        }
                    }
                }
                best.map(|(_, m)| m)
            })
            .collect()
    }

    #[test]
    fn matches_a_brute_force_search_with_occlusion() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (c, grid, stride) = (11, [6usize, 8usize], 10.0);
        // Points in front of the camera (world x ≈ camera depth − 0.5), some on a nearer
        // and some on a farther surface, a few behind the camera.
        let points: Vec<[f64; 3]> = (0..400)
            .map(|n| {
                let depth = match n % 3 {
                    0 => 1.0,
                    1 => 2.5,
                    _ => rng.random_range(-1.0..3.0),
                };
                let z_world = rng.random_range(-0.45..0.45) * depth;
                let y = rng.random_range(-0.35..0.35) * depth;
                [depth - 0.5, y, -z_world]
            })
            .collect();
        let bank: Vec<f32> = (0..points.len() * c)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let queries: Vec<f32> = (0..grid[0] * grid[1] * c)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        for options in [
            ProjectedOptions::default(),
            ProjectedOptions {
                radius_cells: 0,
                depth_slack: f64::INFINITY,
                depth_slack_m: 0.0,
            },
            ProjectedOptions {
                radius_cells: 2,
                depth_slack: 0.0,
                depth_slack_m: 0.01,
            },
        ] {
            let found = best_projected_cells(
                &bank,
                &points,
                c,
                &grid_of(&queries, grid, stride),
                &CAMERA,
                &options,
            )
            .unwrap();
            let expected = brute_force(&bank, &points, &queries, c, grid, stride, &options);
            assert_eq!(found, expected, "{options:?}");
            assert!(found.iter().filter(|f| f.is_some()).count() > grid[0] * grid[1] / 2);
        }
    }

    #[test]
    fn a_point_behind_a_nearer_one_is_hidden() {
        // Two points on the optical axis: only the nearer one can be matched.
        let points = [[1.5f64, 0.0, 0.0], [0.5, 0.0, 0.0]];
        let (c, grid) = (2, [6usize, 8usize]);
        let bank = [1.0f32, 0.0, 0.0, 1.0];
        let mut queries = vec![0f32; grid[0] * grid[1] * c];
        let centre = 3 * grid[1] + 4; // pixel (40, 30) lies in cell (3, 4)
        queries[centre * c] = 1.0; // most like the far point
        let query = grid_of(&queries, grid, 10.0);
        let found =
            best_projected_cells(&bank, &points, c, &query, &CAMERA, &Default::default()).unwrap();
        assert_eq!(found[centre], Some(1));
        let no_test = ProjectedOptions {
            depth_slack: f64::INFINITY,
            ..Default::default()
        };
        let found = best_projected_cells(&bank, &points, c, &query, &CAMERA, &no_test).unwrap();
        assert_eq!(found[centre], Some(0));
    }

    #[test]
    fn malformed_input_names_its_argument() {
        let o = ProjectedOptions::default();
        let err = |bank: &[f32], queries: &[f32], camera: &PosedCamera| {
            best_projected_cells(
                bank,
                &[[0.0; 3]],
                2,
                &grid_of(queries, [1, 1], 8.0),
                camera,
                &o,
            )
            .unwrap_err()
            .to_string()
        };
        assert!(err(&[0.0; 3], &[0.0; 2], &CAMERA).starts_with("bank_rows"));
        assert!(err(&[0.0; 2], &[0.0; 3], &CAMERA).starts_with("queries"));
        let mut bad = CAMERA;
        bad.k_33[0] = f64::NAN;
        assert!(err(&[0.0; 2], &[0.0; 2], &bad).starts_with("camera"));
        let nan = ProjectedOptions {
            depth_slack: f64::NAN,
            ..o
        };
        let query = grid_of(&[0.0; 2], [1, 1], 8.0);
        let found = best_projected_cells(&[0.0; 2], &[[0.0; 3]], 2, &query, &CAMERA, &nan);
        assert!(found.unwrap_err().to_string().starts_with("depth_slack"));
    }
}
