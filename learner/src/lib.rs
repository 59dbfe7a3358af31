//! `vlngpt-learner`: training of the VLN-GPT policy. Today: offline Sequence-Action-
//! Prediction pre-training on expert trajectories ([`pretrain`]) with an AdamW whose
//! state is checkpointed ([`optim`], [`checkpoint`]). Online ODT fine-tuning and weight
//! publication arrive with the distributed runtime.

pub mod checkpoint;
pub mod curves;
pub mod error;
pub mod export;
pub mod metrics;
pub mod online;
pub mod optim;
pub mod pretrain;
pub mod server;
pub mod service;
pub mod subscriber;
pub mod weights;

pub use error::{Error, Result};
