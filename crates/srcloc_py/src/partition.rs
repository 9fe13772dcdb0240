//! `_core.PartitionTree`: the hierarchical K-Means scene partition (crates/kmeans_tree),
//! wrapped by `srcloc.partition.PartitionTree`.

use std::path::PathBuf;

use kmeans_tree::{BuildOptions, Point};
use numpy::ndarray::{Array1, Array2, Array3, ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyReadonlyArray1};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::arrays::{as_f64_array, rows};
use crate::errors::{from_kmeans, input_error, model_file_error};

#[pyclass(frozen, module = "srcloc._core", name = "PartitionTree")]
pub struct PyPartitionTree {
    tree: kmeans_tree::PartitionTree,
}

fn weights_vec(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    let arr = as_f64_array(py, obj, "weights")?;
    let arr: PyReadonlyArray1<f64> = arr
        .extract()
        .map_err(|_| input_error("weights", "must be a 1-D array of shape (P,)"))?;
    Ok(arr.as_array().to_vec())
}

fn ids_out(py: Python<'_>, ids: Vec<u32>) -> Bound<'_, PyArray1<i64>> {
    Array1::from_iter(ids.into_iter().map(i64::from)).into_pyarray(py)
}

fn points_out<'py>(py: Python<'py>, points: &[Point]) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = points.iter().flatten().copied().collect();
    Array2::from_shape_vec((points.len(), 3), flat)
        .expect("three values per point")
        .into_pyarray(py)
}

#[pymethods]
impl PyPartitionTree {
    #[staticmethod]
    #[pyo3(signature = (points_P3, branching, leaf_centers, seed, weights=None, voxel_m=None, num_threads=None))]
    #[allow(clippy::too_many_arguments)]
    fn build(
        py: Python<'_>,
        points_P3: &Bound<'_, PyAny>,
        branching: Vec<usize>,
        leaf_centers: usize,
        seed: u64,
        weights: Option<&Bound<'_, PyAny>>,
        voxel_m: Option<f64>,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        let points = rows::<3>(py, points_P3, "points")?;
        let weights = weights.map(|w| weights_vec(py, w)).transpose()?;
        let opts = BuildOptions {
            branching,
            leaf_centers,
            seed,
            voxel_m,
            num_threads,
            ..BuildOptions::default()
        };
        let tree = py
            .detach(|| kmeans_tree::PartitionTree::build(&points, weights.as_deref(), &opts))
            .map_err(from_kmeans)?;
        Ok(Self { tree })
    }

    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let tree = py
            .detach(|| kmeans_tree::PartitionTree::load(&path))
            .map_err(from_kmeans)?;
        Ok(Self { tree })
    }

    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.tree.save(&path)).map_err(from_kmeans)
    }

    /// The bytes `save` writes (the same format), for containers that embed the tree.
    fn to_bytes<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.tree.to_bytes())
    }

    /// Parses bytes from `to_bytes` or a tree file; `ModelFileError` says what is wrong.
    #[staticmethod]
    fn from_bytes(data: &[u8]) -> PyResult<Self> {
        let tree = kmeans_tree::PartitionTree::from_bytes(data)
            .map_err(|reason| model_file_error(format!("partition tree bytes: {reason}")))?;
        Ok(Self { tree })
    }

    #[getter]
    fn branching(&self) -> Vec<usize> {
        self.tree.branching().to_vec()
    }

    #[getter]
    fn n_leaves(&self) -> usize {
        self.tree.n_leaves()
    }

    #[getter]
    fn q(&self) -> usize {
        self.tree.leaf_centers_per_leaf()
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.tree.seed()
    }

    #[getter]
    fn level_inertia(&self) -> Vec<f64> {
        self.tree.level_inertia().to_vec()
    }

    #[pyo3(signature = (points_P3, exact=false))]
    fn leaf_of<'py>(
        &self,
        py: Python<'py>,
        points_P3: &Bound<'py, PyAny>,
        exact: bool,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let points = rows::<3>(py, points_P3, "points")?;
        let ids = py
            .detach(|| self.tree.leaf_of(&points, exact))
            .map_err(from_kmeans)?;
        Ok(ids_out(py, ids))
    }

    fn path_of<'py>(
        &self,
        py: Python<'py>,
        points_P3: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let points = rows::<3>(py, points_P3, "points")?;
        let path = py
            .detach(|| self.tree.path_of(&points))
            .map_err(from_kmeans)?;
        let flat: Vec<i64> = path.into_iter().map(i64::from).collect();
        let out = Array2::from_shape_vec((points.len(), self.tree.n_levels()), flat)
            .expect("one id per level");
        Ok(out.into_pyarray(py))
    }

    #[getter]
    fn leaf_id_table<'py>(&self, py: Python<'py>) -> Bound<'py, PyArrayDyn<i64>> {
        ArrayD::from_shape_vec(
            IxDyn(self.tree.branching()),
            self.tree.leaf_id_table().to_vec(),
        )
        .expect("one id per leaf slot")
        .into_pyarray(py)
    }

    #[getter]
    fn leaf_candidates<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        let flat: Vec<f64> = self.tree.candidates().iter().flatten().copied().collect();
        Array3::from_shape_vec(
            (self.tree.n_leaves(), self.tree.leaf_centers_per_leaf(), 3),
            flat,
        )
        .expect("q candidates per leaf")
        .into_pyarray(py)
    }

    #[getter]
    fn candidate_counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        ids_out(py, self.tree.candidate_counts().to_vec())
    }

    #[getter]
    fn leaf_point_counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let counts = self.tree.leaf_point_counts().iter().map(|&c| c as i64);
        Array1::from_iter(counts).into_pyarray(py)
    }

    #[getter]
    fn leaf_centers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_out(py, &self.tree.leaf_centres())
    }

    /// Slot centres of one level, `(branching[0] * .. * branching[level], 3)`, NaN where absent.
    fn level_centers<'py>(
        &self,
        py: Python<'py>,
        level: usize,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let centres = self
            .tree
            .level_centres(level)
            .ok_or_else(|| input_error("level", format!("must be < {}", self.tree.n_levels())))?;
        Ok(points_out(py, centres))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPartitionTree>()
}
