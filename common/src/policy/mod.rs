//! The VLN-GPT policy: configuration and presets, GPT-2 blocks, the decision-transformer
//! model with f_SAP, and batched incremental inference with a key/value cache.

pub mod config;
pub mod gpt2;
pub mod hf_init;
pub mod inference;
pub mod model;
pub mod observation;
pub mod rollout;
pub mod weights;
