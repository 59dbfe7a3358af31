//! The error type of `vlngpt-policy`.

use std::path::PathBuf;

/// Policy, encoder and rollout errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Data, simulator or feature errors.
    #[error(transparent)]
    Env(#[from] vlngpt_common::Error),
    /// A weight snapshot that cannot be made or loaded.
    #[error("weights: {0}")]
    Weights(String),
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        vlngpt_common::Error::io(path, source).into()
    }

    /// A JSON error in `path`.
    pub fn json(path: impl Into<PathBuf>, source: serde_json::Error) -> Self {
        vlngpt_common::Error::json(path, source).into()
    }

    /// Inconsistent content of `path`.
    pub fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        vlngpt_common::Error::invalid(path, message).into()
    }

    /// An action the current state does not allow.
    pub fn invalid_action(message: impl Into<String>) -> Self {
        vlngpt_common::Error::InvalidAction(message.into()).into()
    }

    /// A feature-file problem.
    pub fn features(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        vlngpt_common::Error::features(path, message).into()
    }
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
