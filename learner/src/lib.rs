//! `vlngpt-learner`: training of the VLN-GPT policy. Offline Sequence-Action-Prediction
//! pre-training on expert trajectories ([`pretrain`]) with an AdamW whose state is
//! checkpointed ([`optim`], [`checkpoint`]); online ODT fine-tuning from replay
//! ([`online`]) in the learner process ([`server`]), which broadcasts versioned weight
//! snapshots ([`weights`], [`service`]; actors receive them with [`subscriber`]); and the
//! portable export bundle ([`export`]).

pub mod checkpoint;
pub mod curves;
pub mod error;
pub mod export;
pub mod identity;
pub mod jsonl;
pub mod metrics;
pub mod online;
pub mod optim;
pub mod pretrain;
pub mod pretrain_config;
pub mod server;
pub mod service;
pub mod tensorboard;

pub use error::{Error, Result};
