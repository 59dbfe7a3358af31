//! `vlngpt-common`: what every vlngpt process shares — the R2R navigation simulator
//! (graphs, shortest paths, panoramic candidates, rewards, batched environments), R2R data
//! and the official metrics, the embedded environment, and the feature store.
//!
//! It is libtorch-free: the policy, the text encoders and rollouts are `vlngpt-policy`,
//! the plain trajectory records `vlngpt-proto`. It also holds charts ([`plot`]).

pub mod agents;
pub mod batch_env;
pub mod candidates;
pub mod check;
pub mod connectivity;
pub mod dataset;
pub mod embedded;
pub mod error;
pub mod f32_safetensors;
pub mod features;
pub mod floorplan;
pub mod geometry;
pub mod graph;
pub mod metrics;
pub mod plot;
pub mod predictions;
pub mod progress;
pub mod r2r;
pub mod reward;
pub mod scene;
pub mod shortest_paths;
pub mod sim;
pub mod stats;

pub use error::{Error, Result};
/// For [`progress_println!`], so its callers need no `tracing` dependency of their own.
#[doc(hidden)]
pub use tracing as __tracing;
/// The plain trajectory model and its return formula live in the wire crate.
pub use vlngpt_proto::{fingerprint, returns};
