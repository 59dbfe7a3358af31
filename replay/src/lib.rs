//! `vlngpt-replay`: the sharded replay service (durable zstd segments, FIFO eviction,
//! uniform and length-weighted samplers, rate limiting and a policy-lag bound).
//!
//! Placeholder: implemented by the distributed-runtime work that follows the foundation.
//! It will store trajectories produced by `vlngpt_common::batch_env` rollouts.
