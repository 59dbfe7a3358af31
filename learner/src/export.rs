//! Portable export of a checkpoint's policy: a bundle directory that needs nothing of
//! vlngpt to be used.
//!
//! - `model.safetensors`: the weights (f32 or f16). The transformer keeps HF GPT-2 names
//!   (`transformer.h.<i>.*`, `transformer.ln_f.*`, Conv1D weights `[in, out]`); our
//!   embeddings and heads keep the documented names of the model module.
//! - `config.json`: the policy shape, the training step, the identity of data, features and
//!   encoder, the evaluation target return, and the layout of the model's inputs.
//! - `tensors.json`: name, shape, dtype and a description of every tensor.
//! - `vlngpt_policy.py`: the forward pass in plain PyTorch, reading the bundle.

use std::path::{Path, PathBuf};

use serde::Serialize;
use tch::{Kind, Tensor};
use vlngpt_policy::config::PolicyConfig;

use crate::checkpoint::{self, RunIdentity};
use crate::error::{Error, Result};

/// Version of the bundle layout.
pub const BUNDLE_VERSION: u32 = 1;

/// The PyTorch reference implementation shipped in every bundle.
pub const PYTHON_POLICY: &str = include_str!("../python/vlngpt_policy.py");

/// Weight precision of an export.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportDtype {
    /// 32-bit floats, exactly the trained weights.
    F32,
    /// 16-bit floats (half the size; logits differ by rounding).
    F16,
}

/// `config.json` of a bundle.
#[derive(Debug, Serialize)]
pub struct BundleConfig {
    /// Always `vlngpt-policy`.
    pub format: &'static str,
    /// [`BUNDLE_VERSION`].
    pub format_version: u32,
    /// The policy shape.
    pub policy: PolicyConfig,
    /// Optimizer steps of the exported checkpoint.
    pub step: i64,
    /// What the policy was trained on.
    pub identity: RunIdentity,
    /// The return-to-go evaluation conditions on.
    pub target_return: f32,
    /// `float32` or `float16`.
    pub dtype: &'static str,
    /// The model's inputs, name → shape and meaning.
    pub inputs: Vec<(&'static str, &'static str)>,
    /// How the output is laid out.
    pub output: &'static str,
}

/// One entry of `tensors.json`.
#[derive(Debug, Serialize)]
pub struct TensorEntry {
    /// Tensor name in `model.safetensors`.
    pub name: String,
    /// Its shape.
    pub shape: Vec<i64>,
    /// Its dtype.
    pub dtype: &'static str,
    /// What it is.
    pub description: String,
}

/// What an export wrote.
#[derive(Debug)]
pub struct ExportSummary {
    /// The bundle directory.
    pub dir: PathBuf,
    /// Number of tensors.
    pub tensors: usize,
    /// Number of parameters.
    pub parameters: i64,
    /// Size of `model.safetensors` in bytes.
    pub weight_bytes: u64,
}

/// The inputs of the forward pass (B episodes, T steps, C candidates, 36 views).
pub const INPUTS: [(&str, &str); 10] = [
    ("text", "[B, text_dim] float32: instruction embedding"),
    ("views", "[B, T, 36, view_dim] float32: the panorama's view features at each step"),
    (
        "view_angles",
        "[B, T, 36, 4*angle_repeat] float32: (sin h, cos h, sin e, cos e) of each view relative to the agent, repeated",
    ),
    ("cand_feats", "[B, T, C, view_dim] float32: view feature of each navigable candidate"),
    ("cand_angles", "[B, T, C, 4*angle_repeat] float32: each candidate's direction relative to the agent"),
    ("cand_mask", "[B, T, C+1] bool: valid choices; index 0 is STOP"),
    ("actions", "[B, T] int64: action taken at each step (0 = STOP, i+1 = candidate i); used for the action tokens"),
    ("returns", "[B, T] float32: return-to-go conditioning each step"),
    ("timesteps", "[B, T] int64: episode step index"),
    ("step_mask", "[B, T] bool: real steps (left padding is false)"),
];

/// A description of a tensor of the model.
pub fn describe(name: &str) -> String {
    let (stem, leaf) = name.rsplit_once('.').unwrap_or((name, ""));
    let what = match leaf {
        "weight" => "weight",
        "bias" => "bias",
        _ => "",
    };
    if let Some(rest) = stem.strip_prefix("transformer.h.") {
        let (layer, part) = rest.split_once('.').unwrap_or((rest, ""));
        let role = match part {
            "ln_1" => "LayerNorm before attention",
            "ln_2" => "LayerNorm before the MLP",
            "attn.c_attn" => "attention query/key/value projection (Conv1D, [in, out])",
            "attn.c_proj" => "attention output projection (Conv1D, [in, out])",
            "mlp.c_fc" => "MLP expansion to 4x width (Conv1D, [in, out]), gelu_new after it",
            "mlp.c_proj" => "MLP projection back to the model width (Conv1D, [in, out])",
            _ => "GPT-2 block tensor",
        };
        return format!("GPT-2 block {layer}: {role}, {what} (HF GPT-2 name)");
    }
    let role = match stem {
        "transformer.ln_f" => "final LayerNorm of the transformer (HF GPT-2 name)",
        "text_proj" => "projects the instruction embedding to the view width before x ⊙ o (Linear)",
        "view_pool" => "attention score of each fused view (x ⊙ o_i ⊕ angle_i) for pooling the panorama (Linear)",
        "embed_state" => "state token from [attention pool ⊕ mean] of the fused views (Linear)",
        "embed_action" => "action token from the chosen candidate's fused feature (Linear)",
        "embed_return" => "return-to-go token from R / return_scale (Linear)",
        "embed_timestep" => "timestep embedding added to the return, state and action tokens (Embedding)",
        "embed_ln" => "LayerNorm on the interleaved tokens",
        "stop_feature" => "learned fused feature of the STOP candidate",
        "cand_proj" => "projects fused candidates (x ⊙ c_i ⊕ angle_i) to the model width (Linear)",
        "sap_head.fc1" => "f_SAP first Linear, on h_t ⊙ candidate",
        "sap_head.ln" => "f_SAP LayerNorm after the ReLU",
        "sap_head.fc2" => "f_SAP output Linear: one score per candidate",
        _ => "model tensor",
    };
    if stem == "stop_feature" || what.is_empty() {
        role.to_string()
    } else {
        format!("{role}, {what}")
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.to_path_buf(), source }
}

fn json_error(path: &Path, e: serde_json::Error) -> Error {
    Error::Checkpoint { path: path.to_path_buf(), message: e.to_string() }
}

/// Exports the checkpoint at `checkpoint_dir` as a bundle in `out_dir` (created; an
/// existing bundle there is replaced).
pub fn export_checkpoint(checkpoint_dir: &Path, out_dir: &Path, dtype: ExportDtype) -> Result<ExportSummary> {
    let (state, vs, _model) = checkpoint::load_policy(checkpoint_dir, tch::Device::Cpu)?;
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let (kind, dtype_name) = match dtype {
        ExportDtype::F32 => (Kind::Float, "float32"),
        ExportDtype::F16 => (Kind::Half, "float16"),
    };
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    let converted: Vec<(String, Tensor)> =
        variables.iter().map(|(n, t)| (n.clone(), t.to_kind(kind).contiguous())).collect();
    let named: Vec<(&str, &Tensor)> = converted.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let weights = out_dir.join("model.safetensors");
    Tensor::write_safetensors(&named, &weights)?;

    let config = BundleConfig {
        format: "vlngpt-policy",
        format_version: BUNDLE_VERSION,
        policy: state.policy.clone(),
        step: state.step,
        identity: state.identity.clone(),
        target_return: state.target_return,
        dtype: dtype_name,
        inputs: INPUTS.to_vec(),
        output: "[B, T, C+1] float32 logits at each state token; index 0 is STOP; invalid choices are -1e9",
    };
    let config_path = out_dir.join("config.json");
    let text = serde_json::to_vec_pretty(&config).map_err(|e| json_error(&config_path, e))?;
    std::fs::write(&config_path, text).map_err(io(&config_path))?;

    let entries: Vec<TensorEntry> = converted
        .iter()
        .map(|(name, t)| TensorEntry {
            name: name.clone(),
            shape: t.size(),
            dtype: dtype_name,
            description: describe(name),
        })
        .collect();
    let tensors_path = out_dir.join("tensors.json");
    let text = serde_json::to_vec_pretty(&entries).map_err(|e| json_error(&tensors_path, e))?;
    std::fs::write(&tensors_path, text).map_err(io(&tensors_path))?;

    let python = out_dir.join("vlngpt_policy.py");
    std::fs::write(&python, PYTHON_POLICY).map_err(io(&python))?;

    let weight_bytes = std::fs::metadata(&weights).map_err(io(&weights))?.len();
    Ok(ExportSummary {
        dir: out_dir.to_path_buf(),
        tensors: entries.len(),
        parameters: variables.iter().map(|(_, t)| t.numel() as i64).sum(),
        weight_bytes,
    })
}
