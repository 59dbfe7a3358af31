//! `vlngpt-replay`: the replay service of vlngpt.
//!
//! A shard ([`store::Store`]) keeps trajectories in memory in FIFO order under item and
//! byte capacities, writes every accepted insert to an append-only log of zstd segment
//! files before acknowledging it ([`wal`]), and recovers them after a crash, salvaging what
//! damaged segments still hold ([`recovery`]). Inserts are
//! idempotent by (actor id, sequence number) ([`watermark`]). Sampling is uniform, length-weighted (ODT) or
//! return-prioritized ([`sampler`]), gated by a Reverb-style rate limiter ([`rate_limiter`])
//! and a policy-lag bound. [`service`] serves a shard over gRPC; [`client`] routes inserts
//! over several shards by episode id and samples from all of them in proportion to their
//! sizes.

pub mod cli;
pub mod client;
pub mod client_limits;
pub mod config;
pub mod error;
pub mod faults;
pub mod index;
pub mod inspect;
pub mod latency;
pub mod load;
pub mod metrics;
pub mod rate_limiter;
pub mod recovery;
pub mod sampler;
pub mod server;
pub mod service;
pub mod store;
pub mod wal;
pub mod watermark;

pub use error::{Error, Result};
