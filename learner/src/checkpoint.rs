//! Checkpoints: a directory with the model weights (`model.safetensors`, the variable
//! names of the model), the optimizer moments (`optimizer.safetensors`) and `state.json`
//! (step, sampling RNG, policy and training configuration, and the identity of the data,
//! features and text encoder). Resuming with different data, features or encoder is
//! refused with an error naming what differs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Tensor;
use vlngpt_common::policy::config::PolicyConfig;

use crate::error::{Error, Result};
use crate::optim::AdamW;
use crate::pretrain::PretrainConfig;

/// Version of the checkpoint layout.
/// Version 2: returns-to-go are the episode's outcome held fixed (`vlngpt_common::returns`);
/// version-1 checkpoints were conditioned on reward-decremented returns and are refused.
pub const CHECKPOINT_VERSION: u32 = 2;

/// What a run was trained on; all three must match to resume.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunIdentity {
    /// Data source and a hash of its task files.
    pub data: String,
    /// Feature source, width and count.
    pub features: String,
    /// Text encoder identity.
    pub encoder: String,
}

/// `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Layout version.
    pub version: u32,
    /// Optimizer steps taken.
    pub step: i64,
    /// Policy shape.
    pub policy: PolicyConfig,
    /// Training settings.
    pub train: PretrainConfig,
    /// What the run trains on.
    pub identity: RunIdentity,
    /// The batch-sampling generator.
    pub rng: Pcg64Mcg,
    /// Return that evaluation rollouts condition on (held fixed; see `vlngpt_common::returns`).
    pub target_return: f32,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.to_path_buf(), source }
}

/// Writes a checkpoint directory (replacing an existing one atomically by rename).
pub fn save(dir: &Path, vs: &VarStore, optimizer: &AdamW, state: &CheckpointState) -> Result<()> {
    let tmp = dir.with_extension("partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    vs.save(tmp.join("model.safetensors"))?;
    let moments = optimizer.state();
    let named: Vec<(&str, &Tensor)> = moments.iter().map(|(n, t)| (n.as_str(), t)).collect();
    Tensor::write_safetensors(&named, tmp.join("optimizer.safetensors"))?;
    let json = serde_json::to_vec_pretty(state)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: e.to_string() })?;
    std::fs::write(tmp.join("state.json"), json).map_err(io(&tmp))?;
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(io(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(io(dir))?;
    Ok(())
}

/// Reads `state.json` of a checkpoint.
pub fn read_state(dir: &Path) -> Result<CheckpointState> {
    let path = dir.join("state.json");
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let state: CheckpointState = serde_json::from_slice(&bytes)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("state.json: {e}") })?;
    if state.version != CHECKPOINT_VERSION {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            message: format!(
                "layout version {} (expected {CHECKPOINT_VERSION}; version 1 conditioned on reward-decremented \
                 returns that leak the goal at test time: retrain)",
                state.version
            ),
        });
    }
    Ok(state)
}

/// Loads model weights into `vs` (whose variables must match).
pub fn load_model(dir: &Path, vs: &mut VarStore) -> Result<()> {
    let path = dir.join("model.safetensors");
    vs.load(&path)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("model.safetensors: {e}") })
}

/// Loads optimizer moments.
pub fn load_optimizer(dir: &Path, optimizer: &mut AdamW) -> Result<()> {
    let path = dir.join("optimizer.safetensors");
    let tensors: BTreeMap<String, Tensor> = Tensor::read_safetensors(&path)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("optimizer.safetensors: {e}") })?
        .into_iter()
        .collect();
    let missing = optimizer.load_state(&tensors);
    if !missing.is_empty() {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            message: format!("optimizer state lacks {} parameter(s), e.g. {}", missing.len(), missing[0]),
        });
    }
    Ok(())
}

/// Refuses to resume on different data, features or encoder.
pub fn check_identity(dir: &Path, saved: &RunIdentity, current: &RunIdentity) -> Result<()> {
    let mut diffs = Vec::new();
    if saved.data != current.data {
        diffs.push(format!("data: checkpoint '{}', now '{}'", saved.data, current.data));
    }
    if saved.features != current.features {
        diffs.push(format!("features: checkpoint '{}', now '{}'", saved.features, current.features));
    }
    if saved.encoder != current.encoder {
        diffs.push(format!("encoder: checkpoint '{}', now '{}'", saved.encoder, current.encoder));
    }
    if diffs.is_empty() {
        Ok(())
    } else {
        Err(Error::Checkpoint { path: dir.to_path_buf(), message: format!("cannot resume: {}", diffs.join("; ")) })
    }
}

/// The checkpoint directory for `step` under a run directory.
pub fn step_dir(run_dir: &Path, step: i64) -> PathBuf {
    run_dir.join("checkpoints").join(format!("step-{step:07}"))
}

/// Loads a checkpoint's policy for inference: its state and the model (frozen) on `device`.
pub fn load_policy(
    dir: &Path,
    device: tch::Device,
) -> Result<(CheckpointState, VarStore, vlngpt_common::policy::model::VlnGpt)> {
    let state = read_state(dir)?;
    let mut vs = VarStore::new(device);
    let model = vlngpt_common::policy::model::VlnGpt::new(&vs.root(), &state.policy);
    load_model(dir, &mut vs)?;
    vs.freeze();
    Ok((state, vs, model))
}
