//! `vlngpt-actor`: CPU actors that run batches of environment slots
//! (`vlngpt_common::batch_env::BatchEnv`) with a policy snapshot synced from the learner
//! and stream finished trajectories to replay.
//!
//! Placeholder: implemented by the distributed-runtime work that follows the foundation.
