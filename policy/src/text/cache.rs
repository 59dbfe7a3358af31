//! On-disk cache of instruction embeddings, keyed by encoder identity and by a hash of
//! every (instr_id, instruction) pair, so a changed encoder or dataset never reuses stale
//! vectors. A cache file is a safetensors file of one `[D]` vector per instr_id — the
//! format the `precomputed` encoder reads.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::precomputed::PrecomputedEncoder;
use super::TextEncoder;
use crate::error::{Error, Result};
use vlngpt_common::f32_safetensors::write_f32_tensors;
use vlngpt_common::fingerprint::Fnv1a;
use vlngpt_common::r2r::Episode;

/// FNV-1a over the encoder identity and the instructions.
pub fn data_key(identity: &str, episodes: &[&Episode]) -> u64 {
    let mut h = Fnv1a::new();
    h.field(identity.as_bytes());
    for e in episodes {
        h.field(e.instr_id.as_bytes()).field(e.instruction.as_bytes());
    }
    h.finish()
}

/// Path of the cache file for an encoder and a set of episodes.
pub fn cache_path(cache_dir: &Path, identity: &str, episodes: &[&Episode]) -> PathBuf {
    let safe: String =
        identity.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).take(48).collect();
    cache_dir.join(format!("text-{safe}-{:016x}.safetensors", data_key(identity, episodes)))
}

/// Embeddings of every episode's instruction, from the cache when present (computed and
/// written otherwise). `cache_dir` `None` disables caching.
pub fn embed_episodes(
    encoder: &dyn TextEncoder,
    episodes: &[&Episode],
    cache_dir: Option<&Path>,
) -> Result<HashMap<String, Vec<f32>>> {
    let identity = encoder.identity();
    if let Some(dir) = cache_dir {
        let path = cache_path(dir, &identity, episodes);
        if path.exists() {
            let cached = PrecomputedEncoder::load(&path)?;
            let mut out = HashMap::with_capacity(episodes.len());
            for e in episodes {
                let v = cached
                    .get(&e.instr_id)
                    .ok_or_else(|| Error::invalid(&path, format!("cache lacks {}", e.instr_id)))?;
                out.insert(e.instr_id.clone(), v.to_vec());
            }
            tracing::info!(path = %path.display(), count = out.len(), "instruction embeddings from cache");
            return Ok(out);
        }
    }
    let texts: Vec<&str> = episodes.iter().map(|e| e.instruction.as_str()).collect();
    let vectors = encoder.embed(&texts)?;
    let out: HashMap<String, Vec<f32>> = episodes.iter().zip(vectors).map(|(e, v)| (e.instr_id.clone(), v)).collect();
    if let Some(dir) = cache_dir {
        let path = cache_path(dir, &identity, episodes);
        let tensors: Vec<(String, Vec<usize>, &[f32])> =
            out.iter().map(|(k, v)| (k.clone(), vec![v.len()], v.as_slice())).collect();
        let metadata: HashMap<String, String> = [("encoder".to_string(), identity.clone())].into_iter().collect();
        write_f32_tensors(&path, &tensors, metadata)?;
        tracing::info!(path = %path.display(), count = out.len(), "instruction embeddings cached");
    }
    Ok(out)
}
