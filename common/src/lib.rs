//! `vlngpt-common`: what every vlngpt process shares — the R2R navigation simulator
//! (graphs, shortest paths, panoramic candidates, rewards, batched environments), R2R data
//! and the official metrics, the embedded environment, and the feature store.
//!
//! The policy model and text encoders will join this crate (they are used by both actors
//! and the learner).

pub mod agents;
pub mod batch_env;
pub mod candidates;
pub mod check;
pub mod connectivity;
pub mod dataset;
pub mod embedded;
pub mod error;
pub mod features;
pub mod fingerprint;
pub mod geometry;
pub mod graph;
pub mod metrics;
pub mod plot;
pub mod policy;
pub mod predictions;
pub mod r2r;
pub mod reward;
pub mod scene;
pub mod semantic_features;
pub mod shortest_paths;
pub mod sim;
pub mod text;
pub mod torch_check;

pub use error::{Error, Result};
