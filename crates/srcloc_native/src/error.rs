//! The one error type of the crate.

use std::path::PathBuf;

use thiserror::Error;

/// Everything that can go wrong in `srcloc_native`; every message is one line.
#[derive(Debug, Error)]
pub enum NativeError {
    /// An argument is malformed; `arg` names it as the public API spells it.
    #[error("{arg}: {reason}")]
    InvalidInput {
        /// The argument, as the public API spells it.
        arg: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The export is missing, foreign, newer than this crate reads, truncated or corrupt.
    #[error("{}: {reason}", path.display())]
    BadExport {
        /// The export folder.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The operating system refused to read a file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// ONNX Runtime could not be loaded, or failed to load or run a network.
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    /// An option, or the networks' outputs, refused by the query after the networks.
    #[error(transparent)]
    Query(#[from] query_core::QueryError),
}

impl NativeError {
    pub(crate) fn invalid(arg: &'static str, reason: impl Into<String>) -> Self {
        Self::InvalidInput {
            arg,
            reason: reason.into(),
        }
    }

    pub(crate) fn bad_export(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::BadExport {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

impl From<ort::Error> for NativeError {
    fn from(e: ort::Error) -> Self {
        // ONNX Runtime's messages may span lines; the crate promises one.
        Self::Runtime(e.to_string().replace('\n', " "))
    }
}
