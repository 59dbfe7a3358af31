//! Reading and writing named F32 tensors in safetensors files, shared by the feature store
//! and the instruction-embedding cache.

use std::collections::HashMap;
use std::path::Path;

use crate::error::{write_file, Error, Result};

/// Writes `(name, shape, values)` tensors with string metadata; errors name `path`.
pub fn write_f32_tensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, &[f32])],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let buffers: Vec<Vec<u8>> =
        tensors.iter().map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
    let views = tensors
        .iter()
        .zip(&buffers)
        .map(|((name, shape, _), bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|view| (name.clone(), view))
                .map_err(|e| Error::features(path, format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors::serialize(views, Some(metadata)).map_err(|e| Error::features(path, e.to_string()))?;
    write_file(path, &bytes)
}

/// The values of an F32 tensor view (little-endian, as safetensors stores them).
pub fn f32_values(view: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}
