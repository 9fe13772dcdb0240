//! `srcloc._core`: thin pyo3 glue over the pure Rust cores.
//!
//! Each function: read-only numpy views → shape check → `py.detach(|| core(..))` →
//! numpy out. Core errors become `srcloc.errors` exceptions (see `errors.rs`).

#![allow(non_snake_case)] // argument names mirror the Python API: points_N3, K_33

use pyo3::prelude::*;

mod arrays;
mod camera;
mod errors;
mod kernels;
mod matching;
mod options;
mod partition;
mod pnp;
mod query;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    camera::register(m)?;
    pnp::register(m)?;
    partition::register(m)?;
    matching::register(m)?;
    options::register(m)?;
    query::register(m)?;
    kernels::register(m)?;
    Ok(())
}
