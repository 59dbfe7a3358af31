//! Initialising the transformer blocks from a Hugging Face GPT-2 checkpoint
//! (`model.safetensors` of `gpt2`, names with or without the `transformer.` prefix), the
//! seed paper's language-pretraining ablation. Only `h.<i>.*` and `ln_f.*` are taken; the
//! token and position embeddings (`wte`, `wpe`) and attention-mask buffers are ignored,
//! since the decision-transformer layout has neither. Widths and depth must match.

use std::collections::HashMap;
use std::path::Path;

use tch::nn::VarStore;
use tch::Tensor;

use crate::error::{Error, Result};

/// Copies GPT-2 block weights from `path` into the `transformer.*` variables of `vs`;
/// returns how many tensors were copied. Every block variable must be found.
pub fn load_gpt2_blocks(vs: &VarStore, path: &Path) -> Result<usize> {
    let file: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .map_err(|e| Error::features(path, format!("cannot read safetensors: {e}")))?
        .into_iter()
        .collect();
    let mut copied = 0;
    let mut variables: Vec<(String, Tensor)> =
        vs.variables().into_iter().filter(|(n, _)| n.starts_with("transformer.")).collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| -> Result<()> {
        for (name, mut var) in variables {
            let short = name.trim_start_matches("transformer.");
            let source = file.get(&name).or_else(|| file.get(short)).ok_or_else(|| {
                Error::features(path, format!("no tensor '{short}' (or '{name}') for the policy's transformer"))
            })?;
            if source.size() != var.size() {
                return Err(Error::features(
                    path,
                    format!("tensor '{short}' has shape {:?}, the policy expects {:?}", source.size(), var.size()),
                ));
            }
            var.copy_(&source.to_kind(var.kind()).to_device(var.device()));
            copied += 1;
        }
        Ok(())
    })?;
    Ok(copied)
}
