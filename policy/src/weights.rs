//! The policy's variables as a weight snapshot for broadcast (safetensors, f32 or f16 to
//! halve the bytes, zstd-compressed, with a CRC-32; the format and the stream are
//! `vlngpt_proto::weights`), and the reverse: loading a received snapshot into a
//! [`VarStore`] with its names and shapes checked.

use std::collections::BTreeMap;

use bytes::Bytes;
use safetensors::tensor::{Dtype, TensorView};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

use vlngpt_proto::weights::{unpack, WeightSnapshot};

use crate::error::{Error, Result};

/// What an actor needs besides the variables to act exactly as the learner intends,
/// shipped with every version (under [`MANIFEST_KEY`] in the snapshot's metadata): the
/// policy's configuration, the simulator settings the policy was trained for, the target
/// returns and the variables' dtype.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WeightManifest {
    /// The network to build.
    pub policy: crate::config::PolicyConfig,
    /// The simulator settings (step limit, reward) rollouts must use.
    pub sim: vlngpt_common::sim::SimConfig,
    /// Return exploration rollouts condition on.
    pub exploration_return: f32,
    /// Return evaluation rollouts condition on.
    pub eval_return: f32,
    /// `float32` or `float16`.
    pub dtype: String,
}

/// Metadata key of the [`WeightManifest`].
pub const MANIFEST_KEY: &str = "vlngpt.manifest";

impl WeightManifest {
    /// Reads the manifest of unpacked snapshot bytes; the error says what is missing.
    pub fn from_snapshot(raw: &[u8]) -> Result<Self> {
        let meta = vlngpt_proto::weights::metadata(raw).map_err(|e| snapshot_error(e.to_string()))?;
        let text =
            meta.get(MANIFEST_KEY).ok_or_else(|| snapshot_error(format!("no {MANIFEST_KEY} in the metadata")))?;
        let manifest: Self = serde_json::from_str(text).map_err(|e| snapshot_error(format!("{MANIFEST_KEY}: {e}")))?;
        manifest.policy.validate()?;
        Ok(manifest)
    }
}

/// Snapshots the variables of `vs` with `manifest` (f16 when its dtype says so).
pub fn snapshot_with_manifest(
    vs: &VarStore,
    version: u64,
    step: u64,
    manifest: &WeightManifest,
    zstd_level: i32,
) -> Result<WeightSnapshot> {
    let half = match manifest.dtype.as_str() {
        "float16" => true,
        "float32" => false,
        other => return Err(snapshot_error(format!("dtype {other} (float32 or float16)"))),
    };
    let json = serde_json::to_string(manifest).map_err(|e| snapshot_error(e.to_string()))?;
    let metadata = std::collections::HashMap::from([(MANIFEST_KEY.to_string(), json)]);
    snapshot_with(vs, version, step, half, zstd_level, Some(metadata))
}

fn snapshot_error(message: impl Into<String>) -> Error {
    Error::Weights(message.into())
}

/// Serialises the variables of `vs` (f16 when `half`) with `metadata` (e.g. the policy
/// configuration) and compresses them.
pub fn snapshot_with(
    vs: &VarStore,
    version: u64,
    step: u64,
    half: bool,
    zstd_level: i32,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<WeightSnapshot> {
    let (kind, dtype, name) =
        if half { (Kind::Half, Dtype::F16, "float16") } else { (Kind::Float, Dtype::F32, "float32") };
    let variables: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(variables.len());
    for (n, t) in &variables {
        let t = t.to_device(tch::Device::Cpu).to_kind(kind).contiguous();
        let numel = t.numel();
        let mut bytes = vec![0u8; numel * kind.elt_size_in_bytes()];
        t.copy_data_u8(&mut bytes, numel);
        let shape = t.size().iter().map(|&d| d as usize).collect();
        buffers.push((n.clone(), shape, bytes));
    }
    let views: Vec<(String, TensorView<'_>)> = buffers
        .iter()
        .map(|(n, shape, bytes)| {
            TensorView::new(dtype, shape.clone(), bytes)
                .map(|v| (n.clone(), v))
                .map_err(|e| snapshot_error(e.to_string()))
        })
        .collect::<Result<_>>()?;
    let raw = safetensors::serialize(views, metadata).map_err(|e| snapshot_error(e.to_string()))?;
    let data = zstd::bulk::compress(&raw, zstd_level).map_err(|e| snapshot_error(format!("zstd: {e}")))?;
    let crc32 = crc32fast::hash(&data);
    Ok(WeightSnapshot { version, step, dtype: name, data: Bytes::from(data), crc32, raw_bytes: raw.len() })
}

/// [`snapshot_with`] without metadata.
pub fn snapshot(vs: &VarStore, version: u64, step: u64, half: bool, zstd_level: i32) -> Result<WeightSnapshot> {
    snapshot_with(vs, version, step, half, zstd_level, None)
}

/// Checks, decompresses and loads a snapshot into `vs` (every variable must be present
/// with its shape).
pub fn load_snapshot(vs: &VarStore, data: &[u8], crc32: u32) -> Result<()> {
    load_unpacked(vs, &unpack(data, crc32).map_err(|e| snapshot_error(e.to_string()))?)
}

/// Loads unpacked snapshot bytes into `vs`.
pub fn load_unpacked(vs: &VarStore, raw: &[u8]) -> Result<()> {
    let tensors = safetensors::SafeTensors::deserialize(raw).map_err(|e| snapshot_error(e.to_string()))?;
    let variables = vs.variables();
    if tensors.len() != variables.len() {
        return Err(snapshot_error(format!("{} tensors, the model has {}", tensors.len(), variables.len())));
    }
    tch::no_grad(|| {
        for (name, mut var) in variables {
            let view = tensors.tensor(&name).map_err(|_| snapshot_error(format!("missing tensor {name}")))?;
            let kind = match view.dtype() {
                Dtype::F32 => Kind::Float,
                Dtype::F16 => Kind::Half,
                other => return Err(snapshot_error(format!("{name}: dtype {other:?}"))),
            };
            let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            if shape != var.size() {
                return Err(snapshot_error(format!("{name}: shape {shape:?}, the model has {:?}", var.size())));
            }
            let t = Tensor::from_data_size(view.data(), &shape, kind);
            var.copy_(&t.to_kind(var.kind()).to_device(var.device()));
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use crate::config::{PolicyConfig, Preset};
    use crate::model::VlnGpt;

    use super::*;

    #[test]
    fn snapshots_round_trip_in_f32_and_approximately_in_f16() {
        let config = PolicyConfig::preset(Preset::Tiny, 8, 8);
        let a = VarStore::new(tch::Device::Cpu);
        let _ma = VlnGpt::new(&a.root(), &config);
        let b = VarStore::new(tch::Device::Cpu);
        let _mb = VlnGpt::new(&b.root(), &config);
        let s = snapshot(&a, 3, 10, false, 1).expect("snapshot");
        load_snapshot(&b, &s.data, s.crc32).expect("load");
        let (va, vb) = (a.variables(), b.variables());
        for (n, t) in &va {
            assert!(t.equal(&vb[n]), "{n}");
        }
        let h = snapshot(&a, 4, 11, true, 1).expect("half");
        assert!(h.raw_bytes * 10 < s.raw_bytes * 6);
        load_snapshot(&b, &h.data, h.crc32).expect("load half");
        for (n, t) in &va {
            let diff = (t - &vb[n]).abs().max().double_value(&[]);
            assert!(diff < 1e-2, "{n}: {diff}");
        }
        let e = load_snapshot(&b, &s.data, s.crc32 ^ 1).expect_err("bad crc");
        assert!(e.to_string().contains("checksum"), "{e}");
        let other = VarStore::new(tch::Device::Cpu);
        let _mo = VlnGpt::new(&other.root(), &PolicyConfig { max_timestep: 32, ..config.clone() });
        let e = load_snapshot(&other, &s.data, s.crc32).expect_err("other shape");
        assert!(e.to_string().contains("shape"), "{e}");
    }

    #[test]
    fn the_manifest_travels_with_the_weights_and_is_required() {
        let config = PolicyConfig::preset(Preset::Tiny, 8, 8);
        let vs = VarStore::new(tch::Device::Cpu);
        let _m = VlnGpt::new(&vs.root(), &config);
        let manifest = WeightManifest {
            policy: config.clone(),
            sim: vlngpt_common::sim::SimConfig { max_steps: 7, ..Default::default() },
            exploration_return: 0.9,
            eval_return: 1.0,
            dtype: "float16".into(),
        };
        let s = snapshot_with_manifest(&vs, 2, 5, &manifest, 1).expect("snapshot");
        let raw = unpack(&s.data, s.crc32).expect("unpack");
        assert_eq!(WeightManifest::from_snapshot(&raw).expect("manifest"), manifest);
        assert_eq!(s.dtype, "float16");
        let bare = snapshot(&vs, 3, 6, false, 1).expect("snapshot");
        let e = WeightManifest::from_snapshot(&unpack(&bare.data, bare.crc32).expect("unpack")).expect_err("none");
        assert!(e.to_string().contains(MANIFEST_KEY), "{e}");
        let bad = WeightManifest { dtype: "int8".into(), ..manifest };
        assert!(snapshot_with_manifest(&vs, 4, 7, &bad, 1).is_err());
    }
}
