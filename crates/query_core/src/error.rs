//! The one error type of the crate.

use thiserror::Error;

use crate::options::OptionError;

/// Everything that can go wrong in a query after the networks; every message is one line.
#[derive(Debug, Error)]
pub enum QueryError {
    /// An option is out of its bounds (`LocalizeOptions::validate`).
    #[error(transparent)]
    Option(#[from] OptionError),
    /// An input array or the scene is malformed; `arg` names it.
    #[error("{arg}: {reason}")]
    InvalidInput {
        /// The argument, as the public API spells it.
        arg: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The RANSAC or the refinement refused its input.
    #[error(transparent)]
    Ransac(#[from] ransac_core::RansacError),
    /// The descriptor bank refused its input.
    #[error(transparent)]
    Bank(#[from] descriptor_bank::BankError),
}

impl QueryError {
    pub(crate) fn invalid(arg: &'static str, reason: impl Into<String>) -> Self {
        Self::InvalidInput {
            arg,
            reason: reason.into(),
        }
    }
}
