//! Errors of the network crate: a bad config, a model on disk that does not
//! match its config, a training run that cannot go on. Each message names
//! the file or field at fault.

use std::path::PathBuf;

/// Result alias of `marsloc-nn`.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in `marsloc-nn`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A config field is missing, unknown or out of range.
    #[error("config: {0}")]
    Config(String),
    /// A model directory or weights file is unreadable or disagrees with its config.
    #[error("{path}: {reason}")]
    Model {
        /// The offending file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Training stopped: non-finite weights or loss, or data that cannot be made.
    #[error("training: {0}")]
    Training(String),
    /// An error from the core crate (reading a DEM, making pairs).
    #[error(transparent)]
    Core(#[from] marsloc_core::Error),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
}

impl Error {
    /// A model-file error.
    pub fn model(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Model {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
