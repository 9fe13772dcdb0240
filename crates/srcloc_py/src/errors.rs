//! Core error → Python exception. The classes live in `srcloc/errors.py` so that input
//! errors can subclass both `SrclocError` and `ValueError`. The orphan rule forbids
//! `From<CoreError> for PyErr` here, so each core has one mapping function used with
//! `.map_err(..)?`; every variant of its error enum is matched, so a new variant cannot
//! be left unmapped.

use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyType;

fn srcloc_exception(py: Python<'_>, name: &str, message: String) -> PyErr {
    static ERRORS_MODULE: PyOnceLock<Py<PyModule>> = PyOnceLock::new();
    let class = ERRORS_MODULE
        .get_or_try_init(py, || py.import("srcloc.errors").map(Bound::unbind))
        .and_then(|module| module.bind(py).getattr(name))
        .and_then(|class| class.cast_into::<PyType>().map_err(PyErr::from));
    match class {
        Ok(class) => PyErr::from_type(class, message),
        Err(import_failure) => import_failure,
    }
}

/// An argument is malformed: `srcloc.InputError` (a `ValueError`); the message starts with it.
pub fn input_error(arg: &str, reason: impl std::fmt::Display) -> PyErr {
    Python::attach(|py| srcloc_exception(py, "InputError", format!("{arg}: {reason}")))
}

/// A file could not be read as what it claims to be: `srcloc.ModelFileError`.
pub fn model_file_error(message: impl std::fmt::Display) -> PyErr {
    Python::attach(|py| srcloc_exception(py, "ModelFileError", message.to_string()))
}

pub fn from_ransac(e: ransac_core::RansacError) -> PyErr {
    match e {
        ransac_core::RansacError::InvalidInput { arg, reason } => input_error(arg, reason),
    }
}

pub fn from_bank(e: descriptor_bank::BankError) -> PyErr {
    match e {
        descriptor_bank::BankError::InvalidInput { arg, reason } => input_error(arg, reason),
    }
}

pub fn from_kmeans(e: kmeans_tree::KmeansError) -> PyErr {
    use kmeans_tree::KmeansError;
    use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyPermissionError};
    let message = e.to_string();
    match e {
        KmeansError::InvalidInput { arg, reason } => input_error(&arg, reason),
        KmeansError::BadFile { .. } => model_file_error(message),
        KmeansError::Io { kind, .. } => match kind {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(message),
            _ => PyOSError::new_err(message),
        },
    }
}
