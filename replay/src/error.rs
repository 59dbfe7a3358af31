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
    /// A segment that failed a write or sync: nothing more is appended to it.
    #[error("{path}: segment poisoned ({reason}); the batch was refused")]
    Poisoned {
        /// The segment file.
        path: PathBuf,
        /// The failure.
        reason: String,
    },
    /// No segment can be written (e.g. the disk is full): inserts are refused until one can.
    #[error("the replay log cannot be written: {0}")]
    LogUnavailable(String),
    /// A record that would exceed the log's record limit (never written).
    #[error("{what}: {bytes} bytes, over the {limit}-byte record limit", limit = crate::wal::MAX_RECORD_BYTES)]
    Oversized {
        /// What the record holds.
        what: String,
        /// Its size.
        bytes: usize,
    },
    /// A worker thread or task that panicked or was cancelled.
    #[error("{what} failed: {reason}")]
    Task {
        /// The worker.
        what: &'static str,
        /// The join error.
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

    /// The shard a peer error came from.
    pub fn endpoint(&self) -> Option<&str> {
        match self {
            Self::Peer { endpoint, .. } => Some(endpoint),
            _ => None,
        }
    }
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
