//! The `precomputed` encoder: instruction vectors made elsewhere, looked up by instr_id
//! (or by the exact text). The file is JSON, `{"dim": D, "vectors": {"<instr_id>": [..]}}`,
//! or safetensors with one `[D]` F32 tensor per instr_id.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::TextEncoder;
use vlngpt_common::error::read_file;

use crate::error::{Error, Result};
use vlngpt_common::f32_safetensors::f32_values;

/// Vectors keyed by instr_id (or text).
#[derive(Debug, Clone)]
pub struct PrecomputedEncoder {
    path: PathBuf,
    dim: usize,
    vectors: HashMap<String, Vec<f32>>,
}

impl PrecomputedEncoder {
    /// Loads a JSON or safetensors file of vectors.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = read_file(path)?;
        let vectors: HashMap<String, Vec<f32>> = if path.extension().is_some_and(|e| e == "safetensors") {
            let tensors = safetensors::SafeTensors::deserialize(&bytes)
                .map_err(|e| Error::features(path, format!("not a safetensors file: {e}")))?;
            let mut out = HashMap::new();
            for name in tensors.names() {
                let view = tensors.tensor(name).map_err(|e| Error::features(path, e.to_string()))?;
                if view.dtype() != safetensors::Dtype::F32 || view.shape().len() != 1 {
                    return Err(Error::features(path, format!("tensor {name}: expected a 1-d F32 vector")));
                }
                out.insert(name.to_string(), f32_values(&view));
            }
            out
        } else {
            #[derive(serde::Deserialize)]
            struct File {
                vectors: HashMap<String, Vec<f32>>,
            }
            serde_json::from_slice::<File>(&bytes).map_err(|e| Error::json(path, e))?.vectors
        };
        let dim = vectors.values().next().map(Vec::len).ok_or_else(|| Error::invalid(path, "no vectors"))?;
        if let Some((key, v)) = vectors.iter().find(|(_, v)| v.len() != dim) {
            return Err(Error::invalid(path, format!("vector '{key}' has width {}, others {dim}", v.len())));
        }
        Ok(Self { path: path.to_path_buf(), dim, vectors })
    }

    /// The vector of a key (instr_id or text).
    pub fn get(&self, key: &str) -> Option<&[f32]> {
        self.vectors.get(key).map(Vec::as_slice)
    }
}

impl TextEncoder for PrecomputedEncoder {
    fn identity(&self) -> String {
        format!("precomputed-{}-{}", self.dim, self.path.display())
    }

    fn dim(&self) -> usize {
        self.dim
    }

    /// Looks each text up as a key; a missing key is an error naming the file.
    fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        texts
            .iter()
            .map(|t| {
                self.get(t)
                    .map(<[f32]>::to_vec)
                    .ok_or_else(|| Error::invalid(&self.path, format!("no vector for '{t}'")))
            })
            .collect()
    }
}
