//! Typed errors of the library; the CLI turns each into one line and an exit code.

use std::path::PathBuf;

/// Every failure dmc reports. `Invalid` is a usage problem (exit code 2), the rest exit 1.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An impossible parameter or combination of parameters (exit code 2).
    #[error("{0}")]
    Invalid(String),
    /// A model file that cannot be used: names the tensor or field at fault.
    #[error("model {0}")]
    Model(String),
    /// Bad user data (NaN, label out of range, mismatched lengths, ...).
    #[error("data: {0}")]
    Data(String),
    /// Sampling diverged: the chain produced values that are not finite (a guidance scale too
    /// large for the model, a broken model); nothing of it is written.
    #[error("data: {0}")]
    Diverged(String),
    /// A GPU / adapter problem.
    #[error("gpu: {0}")]
    Gpu(String),
    /// File system problems, with the path.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory the operation was on.
        path: PathBuf,
        #[source]
        /// The operating system's error.
        source: std::io::Error,
    },
}

impl Error {
    /// Shorthand for [`Error::Invalid`].
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
    /// Shorthand for [`Error::Model`].
    pub fn model(msg: impl Into<String>) -> Self {
        Error::Model(msg.into())
    }
    /// Shorthand for [`Error::Data`].
    pub fn data(msg: impl Into<String>) -> Self {
        Error::Data(msg.into())
    }
    /// Wrap an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    /// The process exit code for this error: 2 for usage, 1 otherwise.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Invalid(_) => 2,
            _ => 1,
        }
    }
}

/// Result with dmc's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
