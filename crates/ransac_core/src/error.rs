use thiserror::Error;

/// Everything that can go wrong in `ransac_core`. "No pose found" is not an error.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RansacError {
    /// An argument is malformed; `arg` names it as the public API spells it.
    #[error("{arg}: {reason}")]
    InvalidInput { arg: &'static str, reason: String },
}

impl RansacError {
    pub fn invalid(arg: &'static str, reason: impl Into<String>) -> Self {
        RansacError::InvalidInput {
            arg,
            reason: reason.into(),
        }
    }
}
