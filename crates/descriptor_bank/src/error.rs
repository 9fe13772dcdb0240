//! The one error type of the crate.

use thiserror::Error;

/// Everything that can go wrong in `descriptor_bank`.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BankError {
    /// An argument is malformed; `arg` names it as the public API spells it.
    #[error("{arg}: {reason}")]
    InvalidInput {
        /// The argument, as the public API spells it.
        arg: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

impl BankError {
    pub(crate) fn invalid(arg: &'static str, reason: impl Into<String>) -> Self {
        BankError::InvalidInput {
            arg,
            reason: reason.into(),
        }
    }
}
