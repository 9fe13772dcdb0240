//! `srcloc.models.extractors` glue: the extractor's SELU in place (`nn_kernels`).

use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{from_ransac, input_error};

/// `_core.selu_(values, num_threads)`: SELU in place over a C-contiguous, writeable float32
/// array of any shape, on `num_threads` threads (`nn_kernels::selu_in_place`). Unlike the
/// other entries it writes into its argument: it is the activation of a network's own
/// buffers, which a copy would double.
#[pyfunction]
#[pyo3(signature = (values, num_threads))]
fn selu_(py: Python<'_>, values: &Bound<'_, PyAny>, num_threads: usize) -> PyResult<()> {
    let array = values
        .cast::<PyArrayDyn<f32>>()
        .map_err(|_| input_error("values", "must be a float32 numpy array"))?;
    if !array.is_c_contiguous() {
        return Err(input_error("values", "must be C-contiguous"));
    }
    let mut view = array.try_readwrite().map_err(|e| {
        input_error(
            "values",
            format!("must be writeable and not borrowed ({e})"),
        )
    })?;
    let slice = view.as_slice_mut().map_err(|e| input_error("values", e))?;
    if num_threads == 0 {
        return Err(input_error("num_threads", "must be at least 1"));
    }
    py.detach(|| ransac_core::in_pool(Some(num_threads), || nn_kernels::selu_in_place(slice)))
        .map_err(from_ransac)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(selu_, m)?)
}
