//! Errors of the core crate.
//!
//! Every error that comes from an outside file names that file, so a user who
//! passes ten rasters to one command knows which one is broken. Readers build
//! a [`Error::Format`] with a one-line reason; I/O failures keep their source.

use std::path::{Path, PathBuf};

/// Result alias used throughout `marsloc-core`.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in `marsloc-core`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused to read or write a file.
    #[error("{path}: {source}")]
    Io {
        /// The file being read or written.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A file was read but its content is not valid for its format.
    #[error("{path}: {format}: {reason}")]
    Format {
        /// The offending file.
        path: PathBuf,
        /// The format it was read as (`GeoTIFF`, `PDS3`, `PLY`, `NPY`).
        format: &'static str,
        /// One line saying what is wrong.
        reason: String,
    },
    /// An argument or a value computed from the data is out of its valid range.
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// Builds a format error for `path`.
    pub fn format(path: impl AsRef<Path>, format: &'static str, reason: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            format,
            reason: reason.into(),
        }
    }

    /// Builds an invalid-argument error.
    pub fn invalid(reason: impl Into<String>) -> Self {
        Error::Invalid(reason.into())
    }
}

/// A format error without its path yet: parsers that work on bytes return this,
/// and the file-level reader attaches the path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParseError(pub String);

impl ParseError {
    /// Attaches the file path and format name.
    pub fn at(self, path: impl AsRef<Path>, format: &'static str) -> Error {
        Error::format(path, format, self.0)
    }
}

impl std::fmt::Display for ParseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ParseError {}

/// Shorthand for returning a [`ParseError`] with a formatted message.
macro_rules! parse_bail {
    ($($arg:tt)*) => {
        return Err($crate::error::ParseError(format!($($arg)*)))
    };
}
pub(crate) use parse_bail;
