//! The trainer crate's one error type: every failure names the field, file or URL it is about.

use std::path::PathBuf;

/// Result alias used throughout the trainer library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in the trainer library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of range or inconsistent; `field` is its dotted TOML path.
    #[error("{field} {message}")]
    Config { field: String, message: String },

    /// A file or object exists but its contents are not what the format says.
    #[error("{location}: {message}")]
    Format { location: String, message: String },

    /// Local file-system I/O failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// An object-store operation failed; `url` is the object it was about.
    #[error("{url}: {source}")]
    Storage {
        url: String,
        #[source]
        source: object_store::Error,
    },

    /// The run was stopped from outside (the coordinator ended the generation).
    #[error("aborted: {0}")]
    Aborted(String),

    /// A request that cannot be carried out as asked (bad argument, missing prerequisite).
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    /// A configuration error naming the dotted field path.
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config { field: field.into(), message: message.into() }
    }

    /// A format error naming the file, object or tensor that is malformed.
    pub fn format(location: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Format { location: location.into(), message: message.into() }
    }

    /// An I/O error on a local path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
