//! The error type of `vlngpt-actor`.

/// Actor errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Simulator, data or model errors.
    #[error(transparent)]
    Common(#[from] vlngpt_common::Error),
    /// Policy, encoder and rollout errors.
    #[error(transparent)]
    Policy(#[from] vlngpt_policy::Error),
    /// Weights that cannot be used (a bad snapshot from the learner).
    #[error(transparent)]
    Weights(#[from] vlngpt_proto::WireError),
    /// Replay failed.
    #[error(transparent)]
    Replay(#[from] vlngpt_replay::Error),
    /// libtorch errors.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A worker thread or task that panicked or was cancelled.
    #[error("{what} failed: {reason}")]
    Task {
        /// The worker.
        what: &'static str,
        /// The join error.
        reason: String,
    },
    /// Bad settings or inputs.
    #[error("actor: {0}")]
    Config(String),
}

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
