//! Errors of the partition-tree core. Bad arguments and unreadable files are distinct
//! variants so that the glue can raise `InputError` and `ModelFileError` respectively.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum KmeansError {
    /// An argument is malformed; `arg` names it (with the row for bad values).
    #[error("{arg}: {reason}")]
    InvalidInput { arg: String, reason: String },
    /// A tree file is not a partition tree this version can read.
    #[error("{path}: {reason}")]
    BadFile { path: String, reason: String },
    /// The operating system refused to read or write a file.
    #[error("{path}: {reason}")]
    Io {
        path: String,
        kind: std::io::ErrorKind,
        reason: String,
    },
}

impl KmeansError {
    pub fn invalid(arg: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidInput {
            arg: arg.into(),
            reason: reason.into(),
        }
    }

    pub fn bad_file(path: &std::path::Path, reason: impl Into<String>) -> Self {
        Self::BadFile {
            path: path.display().to_string(),
            reason: reason.into(),
        }
    }

    pub fn io(path: &std::path::Path, err: &std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            kind: err.kind(),
            reason: err.to_string(),
        }
    }
}
