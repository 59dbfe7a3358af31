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
//! - `hf-gpt2/`: the transformer alone as a Hugging Face GPT-2 checkpoint
//!   (`config.json` + `model.safetensors`): `transformers.GPT2Model.from_pretrained` loads
//!   it with no missing or unexpected keys. vlngpt feeds the transformer input embeddings
//!   (return, state and action tokens) with no positions and no vocabulary, so `wpe` is
//!   zero and `wte` a single zero row; call it with `inputs_embeds`.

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
    ("text", "[B, text_dim] float32: instruction embedding (K clause vectors side by side with clause_match or clause_attention K)"),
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
        "text_proj" => "projects the instruction embedding to the view width before x ⊙ o^E (Linear)",
        "obs_embed" => "observation embedding o^E of a view feature with its angle features, gated by x (Linear)",
        "view_pool" => "attention score of each fused view (x ⊙ o^E_i ⊕ angle_i) for pooling the panorama (Linear)",
        "embed_state" => "state token from [attention pool ⊕ mean] of the fused views (Linear)",
        "embed_action" => "action token from the chosen candidate's fused feature (Linear)",
        "embed_return" => "return-to-go token from R / return_scale (Linear)",
        "embed_timestep" => "timestep embedding added to the return, state and action tokens (Embedding)",
        "embed_ln" => "LayerNorm on the interleaved tokens",
        "stop_feature" => "learned fused feature of the STOP candidate",
        "cand_proj" => "projects fused candidates (x ⊙ c^E_i ⊕ angle_i) to the model width (Linear)",
        "sap_head.fc1" => "f_SAP first Linear, on h_t ⊙ candidate",
        "sap_head.ln" => "f_SAP LayerNorm after the ReLU",
        "sap_head.fc2" => "f_SAP output Linear: one score per candidate",
        "clause_match.state" => {
            "clause match: the max and mean over the views of each clause's cosine, added to the state token (Linear)"
        }
        "clause_match.cand" => {
            "clause match: each candidate's clause cosines and the same less their mean, added to its projection \
             (Linear)"
        }
        "clause_attention.query" => "clause attention: query of each state output over the clause vectors (Linear)",
        "clause_attention.key" => "clause attention: key of each clause vector (Linear)",
        "clause_attention.value" => "clause attention: the attended clause vector x_t, at the view width (Linear)",
        "clause_attention.cand_proj" => {
            "clause attention: projects each candidate gated by x_t (x_t ⊙ c^E_i ⊕ angle_i), added to its projection \
             (Linear)"
        }
        "clause_attention.stop_proj" => "clause attention: projects x_t, added to the STOP candidate (Linear)",
        "progress_head" => "progress head: how much of the way to the goal is done, a training signal only (Linear)",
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

/// Folder of a bundle holding the transformer as a Hugging Face GPT-2 checkpoint.
pub const HF_DIR: &str = "hf-gpt2";

/// Writes the transformer's tensors under their `transformers.GPT2Model` names, with a
/// zero `wpe` (vlngpt's tokens carry no positions) and a one-row zero `wte` (nor a
/// vocabulary), and an HF `config.json` of the same shape.
/// `tensors` are the bundle's, already of `kind`.
fn write_hf_gpt2(
    dir: &Path,
    policy: &PolicyConfig,
    tensors: &[(String, Tensor)],
    kind: Kind,
    dtype: &'static str,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let positions = 3 * policy.context_steps;
    let mut named: Vec<(String, Tensor)> = tensors
        .iter()
        .filter_map(|(n, t)| n.strip_prefix("transformer.").map(|hf| (hf.to_string(), t.shallow_clone())))
        .collect();
    let inner = named.iter().find(|(n, _)| n == "h.0.mlp.c_fc.weight").map_or(4 * policy.n_embd, |(_, t)| t.size()[1]);
    named.push(("wpe.weight".into(), Tensor::zeros([positions, policy.n_embd], (kind, tch::Device::Cpu))));
    named.push(("wte.weight".into(), Tensor::zeros([1, policy.n_embd], (kind, tch::Device::Cpu))));
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let st_dtype = if kind == Kind::Half { safetensors::Dtype::F16 } else { safetensors::Dtype::F32 };
    let buffers: Vec<(String, Vec<usize>, Vec<u8>)> = named
        .iter()
        .map(|(n, t)| {
            let numel = t.numel();
            let mut bytes = vec![0u8; numel * t.kind().elt_size_in_bytes()];
            t.copy_data_u8(&mut bytes, numel);
            (n.clone(), t.size().iter().map(|&d| d as usize).collect(), bytes)
        })
        .collect();
    let mut views = Vec::with_capacity(buffers.len());
    for (n, shape, bytes) in &buffers {
        let view = safetensors::tensor::TensorView::new(st_dtype, shape.clone(), bytes)
            .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("{n}: {e}") })?;
        views.push((n.clone(), view));
    }
    let metadata = Some(std::collections::HashMap::from([("format".to_string(), "pt".to_string())]));
    let weights = dir.join("model.safetensors");
    safetensors::tensor::serialize_to_file(views, metadata, &weights)
        .map_err(|e| Error::Checkpoint { path: weights.clone(), message: e.to_string() })?;
    let config = serde_json::json!({
        "model_type": "gpt2",
        "architectures": ["GPT2Model"],
        "n_embd": policy.n_embd,
        "n_layer": policy.n_layer,
        "n_head": policy.n_head,
        "n_inner": inner,
        "n_positions": positions,
        "n_ctx": positions,
        "vocab_size": 1,
        "activation_function": "gelu_new",
        "layer_norm_epsilon": 1e-5,
        "resid_pdrop": 0.0,
        "embd_pdrop": 0.0,
        "attn_pdrop": 0.0,
        "torch_dtype": dtype,
        "vlngpt_note": "the transformer of a vlngpt policy: feed inputs_embeds (wpe is zero, wte has one zero row)",
    });
    let path = dir.join("config.json");
    let text = serde_json::to_vec_pretty(&config).map_err(|e| json_error(&path, e))?;
    std::fs::write(&path, text).map_err(io(&path))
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
    write_hf_gpt2(&out_dir.join(HF_DIR), &state.policy, &converted, kind, dtype_name)?;

    let weight_bytes = std::fs::metadata(&weights).map_err(io(&weights))?.len();
    Ok(ExportSummary {
        dir: out_dir.to_path_buf(),
        tensors: entries.len(),
        parameters: variables.iter().map(|(_, t)| t.numel() as i64).sum(),
        weight_bytes,
    })
}
