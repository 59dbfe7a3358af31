//! The error type of `vlngpt-learner`.

use std::path::PathBuf;

/// Errors of training and checkpointing.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Simulator, data or model errors.
    #[error(transparent)]
    Common(#[from] vlngpt_common::Error),
    /// Policy, encoder and rollout errors.
    #[error(transparent)]
    Policy(#[from] vlngpt_policy::Error),
    /// libtorch errors.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A checkpoint that cannot be used.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A weight snapshot that cannot be made or used.
    #[error("weights: {0}")]
    Weights(String),
    /// Replay failed.
    #[error(transparent)]
    Replay(#[from] vlngpt_replay::Error),
    /// A transport failure.
    #[error("transport: {0}")]
    Transport(String),
    /// A worker thread or task that panicked or was cancelled.
    #[error("{what} failed: {reason}")]
    Task {
        /// The worker.
        what: &'static str,
        /// The join error.
        reason: String,
    },
    /// Bad training settings.
    #[error("invalid training configuration: {0}")]
    Config(String),
    /// File errors.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
