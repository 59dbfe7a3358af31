//! The error type of `vlngpt-replay`.

use std::path::PathBuf;

/// Replay errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A segment that cannot be read at some offset.
    #[error("{path} at byte {offset}: {reason}")]
    Corrupt {
        /// The segment file.
        path: PathBuf,
        /// Where the bad record starts.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// Invalid configuration.
    #[error("invalid replay configuration: {0}")]
    Config(String),
    /// A received message that is not acceptable.
    #[error(transparent)]
    Wire(#[from] vlngpt_proto::WireError),
    /// The server or a connection failed.
    #[error("transport: {0}")]
    Transport(String),
    /// A peer failed.
    #[error("replay shard {endpoint}: {status}")]
    Peer {
        /// The shard.
        endpoint: String,
        /// The status it returned.
        status: Box<tonic::Status>,
    },
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
