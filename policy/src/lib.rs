//! `vlngpt-policy`: the VLN-GPT policy and what runs it, on libtorch. The decision
//! transformer (configuration and presets, GPT-2 blocks, the model with f_SAP, batched
//! incremental inference with a key/value cache), observations and goal-blind rollouts in
//! the simulator of `vlngpt-common`, the instruction encoders ([`text`]), observation
//! features from annotations ([`semantic_features`]), weight snapshots ([`weights`]) and
//! the conversion of rollouts into the trajectory records of `vlngpt-proto`
//! ([`trajectory`]).

pub mod config;
pub mod error;
pub mod gpt2;
pub mod hf_init;
pub mod inference;
pub mod model;
pub mod observation;
pub mod rollout;
pub mod semantic_features;
pub mod text;
pub mod torch_check;
pub mod trajectory;
pub mod weights;

pub use error::{Error, Result};
