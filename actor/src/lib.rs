//! `vlngpt-actor`: an actor process. It runs a batch of environment slots with a CPU copy
//! of the policy, sampling actions conditioned on the learner's exploration target return,
//! and streams every finished trajectory (tagged with the weight version that produced
//! it) to replay through a retrying, bounded writer. New weights from the learner's stream
//! are swapped in between rounds of episodes, so a trajectory never mixes versions; only
//! finished episodes are ever sent, so a killed actor leaves nothing partial behind.

pub mod error;
pub mod metrics;
pub mod runner;

pub use error::{Error, Result};
