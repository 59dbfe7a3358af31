//! The error type of `vlngpt-common`: every failure names the file, field or item at fault.

use std::path::PathBuf;

/// Errors raised while loading data, simulating or scoring.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A JSON file is not valid JSON or does not have the expected shape.
    #[error("{path}: malformed JSON: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error, with line and column.
        #[source]
        source: serde_json::Error,
    },
    /// A file parsed, but its content is inconsistent.
    #[error("{path}: {message}")]
    Invalid {
        /// The file (or data source) at fault.
        path: PathBuf,
        /// What is wrong, naming the record and field.
        message: String,
    },
    /// A scan is not part of the loaded world.
    #[error("unknown scan '{0}'")]
    UnknownScan(String),
    /// A viewpoint id is not part of its scan.
    #[error("scan {scan}: unknown viewpoint '{viewpoint}'")]
    UnknownViewpoint {
        /// The scan.
        scan: String,
        /// The viewpoint id.
        viewpoint: String,
    },
    /// A split name that the data source does not have.
    #[error("unknown split '{split}' (available: {available})")]
    UnknownSplit {
        /// The requested split.
        split: String,
        /// The splits there are, comma separated.
        available: String,
    },
    /// An action that the current state does not allow.
    #[error("invalid action: {0}")]
    InvalidAction(String),
    /// Feature file problems (safetensors or HDF5).
    #[error("{path}: {message}")]
    Features {
        /// The feature file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    /// A consistency error in `path`.
    pub fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Invalid { path: path.into(), message: message.into() }
    }

    /// A JSON syntax or shape error in `path`.
    pub fn json(path: impl Into<PathBuf>, source: serde_json::Error) -> Self {
        Error::Json { path: path.into(), source }
    }

    /// A feature-file error in `path`.
    pub fn features(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Features { path: path.into(), message: message.into() }
    }
}

/// Reads a whole file, naming it in the error.
pub fn read_file(path: &std::path::Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Writes a whole file (creating parent directories), naming it in the error.
pub fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
    }
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}
