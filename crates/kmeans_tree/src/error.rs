//! Errors of the partition-tree core. Bad arguments and unreadable files are distinct
//! variants so that the glue can raise `InputError` and `ModelFileError` respectively.

use thiserror::Error;

/// Everything that can go wrong in `kmeans_tree`.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum KmeansError {
    /// An argument is malformed; `arg` names it (with the row for bad values).
    #[error("{arg}: {reason}")]
    InvalidInput {
        /// The argument (with the row for bad values).
        arg: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A tree file is not a partition tree this version can read.
    #[error("{path}: {reason}")]
    BadFile {
        /// The file.
        path: String,
        /// Why it cannot be read.
        reason: String,
    },
    /// The operating system refused to read or write a file.
    #[error("{path}: {reason}")]
    Io {
        /// The file.
        path: String,
        /// What the operating system reported, as a kind.
        kind: std::io::ErrorKind,
        /// The operating system's message.
        reason: String,
    },
}

impl KmeansError {
    /// An [`KmeansError::InvalidInput`] for `arg`.
    pub fn invalid(arg: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidInput {
            arg: arg.into(),
            reason: reason.into(),
        }
    }

    /// A [`KmeansError::BadFile`] for `path`.
    pub fn bad_file(path: &std::path::Path, reason: impl Into<String>) -> Self {
        Self::BadFile {
            path: path.display().to_string(),
            reason: reason.into(),
        }
    }

    /// A [`KmeansError::Io`] for `path` from `err`.
    pub fn io(path: &std::path::Path, err: &std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            kind: err.kind(),
            reason: err.to_string(),
        }
    }
}
