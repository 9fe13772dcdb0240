//! The error type of `ransac_core`.

use thiserror::Error;

/// Everything that can go wrong in `ransac_core`. "No pose found" is not an error.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RansacError {
    /// An argument is malformed; `arg` names it as the public API spells it.
    #[error("{arg}: {reason}")]
    InvalidInput {
        /// The argument, as the public API spells it.
        arg: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

impl RansacError {
    /// An [`RansacError::InvalidInput`] for `arg`.
    pub fn invalid(arg: &'static str, reason: impl Into<String>) -> Self {
        RansacError::InvalidInput {
            arg,
            reason: reason.into(),
        }
    }
}

/// `Err` naming `arg` and the first of `rows` with a NaN or infinite value.
pub(crate) fn check_finite_rows<const W: usize>(
    rows: &[[f64; W]],
    arg: &'static str,
) -> Result<(), RansacError> {
    match rows.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        Some(row) => Err(RansacError::invalid(
            arg,
            format!("row {row} is not finite"),
        )),
        None => Ok(()),
    }
}
