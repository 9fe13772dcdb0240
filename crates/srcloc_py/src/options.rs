//! Options objects → Rust option structs: one Python object per call (a `LocalizeConfig`'s
//! attributes, or a dict's items), each field read by name with an error that names it.

use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict};
use query_core::{LocalizeOptions, OptionError, ProjectedMatch};

use crate::errors::input_error;

/// The typed fields of one options object.
pub struct Fields<'a, 'py> {
    obj: &'a Bound<'py, PyAny>,
    /// Prefixes each field in an error: `LocalizeConfig.` or nothing.
    prefix: &'static str,
    /// What each field must be, in the Python API's words.
    expected: fn(&str) -> String,
}

impl<'a, 'py> Fields<'a, 'py> {
    pub fn new(
        obj: &'a Bound<'py, PyAny>,
        prefix: &'static str,
        expected: fn(&str) -> String,
    ) -> Self {
        Self {
            obj,
            prefix,
            expected,
        }
    }

    fn get(&self, name: &str) -> PyResult<Bound<'py, PyAny>> {
        let value = match self.obj.cast::<PyDict>() {
            Ok(dict) => dict.get_item(name)?,
            Err(_) => self.obj.getattr(name).ok(),
        };
        value.ok_or_else(|| input_error(&format!("{}{name}", self.prefix), "is missing"))
    }

    /// `{prefix}{name}: {expected}, got {repr}`.
    pub fn error(&self, name: &str) -> PyErr {
        let got = self
            .get(name)
            .and_then(|v| v.repr().map(|r| r.to_string()))
            .unwrap_or_else(|_| "?".into());
        let expected = (self.expected)(name);
        input_error(
            &format!("{}{name}", self.prefix),
            format!("{expected}, got {got}"),
        )
    }

    /// The field as a Rust number `T`, refusing a bool (Python's `True` is an int).
    fn scalar<T: for<'b> FromPyObject<'b, 'py>>(&self, name: &str) -> PyResult<T> {
        let value = self.get(name)?;
        if value.is_instance_of::<PyBool>() {
            return Err(self.error(name));
        }
        value.extract::<T>().map_err(|_| self.error(name))
    }

    /// A Python int (numpy's too), not a bool.
    pub fn uint(&self, name: &str) -> PyResult<u64> {
        self.scalar(name)
    }

    /// [`Self::uint`] as a count: the options' `validate` bounds counts far below
    /// `usize::MAX`, so saturating leaves it to say so.
    pub fn count(&self, name: &str) -> PyResult<usize> {
        Ok(usize::try_from(self.uint(name)?).unwrap_or(usize::MAX))
    }

    /// None, or [`Self::count`].
    pub fn optional_count(&self, name: &str) -> PyResult<Option<usize>> {
        if self.get(name)?.is_none() {
            return Ok(None);
        }
        self.count(name).map(Some)
    }

    /// A Python int or float (numpy's too), not a bool.
    pub fn number(&self, name: &str) -> PyResult<f64> {
        self.scalar(name)
    }

    /// True or False, nothing else.
    pub fn flag(&self, name: &str) -> PyResult<bool> {
        let value = self.get(name)?;
        value
            .cast::<PyBool>()
            .map(|b| b.is_true())
            .map_err(|_| self.error(name))
    }

    /// None, True or False.
    pub fn optional_flag(&self, name: &str) -> PyResult<Option<bool>> {
        if self.get(name)?.is_none() {
            return Ok(None);
        }
        self.flag(name).map(Some)
    }
}

/// The `query_core` options of a `LocalizeConfig` (its `bf16` is the torch classifier's,
/// not read here), validated by Rust: every error is `LocalizeConfig.<field>: <what it must
/// be>, got <its repr>`.
pub fn localize_options(config: &Bound<'_, PyAny>) -> PyResult<LocalizeOptions> {
    let f = Fields::new(config, "LocalizeConfig.", query_core::options::expected);
    let options = LocalizeOptions {
        hypotheses: f.count("hypotheses")?,
        threshold_px: f.number("threshold_px")?,
        refine_iters: f.count("refine_iters")?,
        max_pixels: f.optional_count("max_pixels")?,
        match_refine: f.flag("match_refine")?,
        match_threshold_px: f.number("match_threshold_px")?,
        match_subcell: f.flag("match_subcell")?,
        match_cauchy_px: f.number("match_cauchy_px")?,
        match_projected: match f.optional_flag("match_projected")? {
            None => ProjectedMatch::Rescue,
            Some(true) => ProjectedMatch::Always,
            Some(false) => ProjectedMatch::Never,
        },
        projected_radius_cells: f.count("projected_radius_cells")?,
        projected_threshold_px: f.number("projected_threshold_px")?,
        featuremetric: f.flag("featuremetric")?,
        check_intrinsics: f.flag("check_intrinsics")?,
        min_confidence: f.number("min_confidence")?,
        seed: f.uint("seed")?,
        num_threads: f.optional_count("num_threads")?,
    };
    options
        .validate()
        .map_err(|OptionError { field, .. }| f.error(field))?;
    Ok(options)
}

/// `_core.localize_defaults() -> dict`: `query_core::LocalizeOptions::default()` under
/// `LocalizeConfig`'s field names (`match_projected` None: rescue), the one source of
/// `LocalizeConfig`'s defaults.
#[pyfunction]
fn localize_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
    Ok(pythonize::pythonize(py, &LocalizeOptions::default())?)
}

/// `_core.check_localize_config(config) -> None`: raises the `InputError` of the first bad
/// field of a `LocalizeConfig` (`LocalizeConfig.validate`).
#[pyfunction]
fn check_localize_config(config: &Bound<'_, PyAny>) -> PyResult<()> {
    localize_options(config).map(drop)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(localize_defaults, m)?)?;
    m.add_function(wrap_pyfunction!(check_localize_config, m)?)
}
