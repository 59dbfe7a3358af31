//! KV-cache decoding against full recompute: for a batch of episodes, the time to produce
//! the action logits of steps 1..=T one step at a time, with [`IncrementalPolicy`] (three
//! new tokens per step) and with a full forward over the whole history at every step; and
//! the same incremental decoding in PyTorch (the export bundle's `IncrementalPolicy`,
//! `bench/python/actor_reference.py`) on the same shapes, libtorch and threads.

use std::time::Instant;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vlngpt_policy::config::{PolicyConfig, Preset};
use vlngpt_policy::inference::IncrementalPolicy;
use vlngpt_policy::model::VlnGpt;

use crate::training::{random_batch, Shape};

/// The policy shape the decoding benchmarks use for a preset (384-d instructions, 768-d
/// views, no dropout).
pub fn decoding_config(preset: Preset) -> PolicyConfig {
    PolicyConfig { dropout: 0.0, ..PolicyConfig::preset(preset, 384, 768) }
}

/// Candidates per step in the decoding benchmarks.
pub const CANDIDATES: i64 = 6;

/// Seconds for T steps of the PyTorch reference actor over `batch` rows, best of `repeats`.
pub fn python_seconds(
    python: &std::path::Path,
    preset: Preset,
    batch: i64,
    steps: i64,
    threads: i32,
    repeats: usize,
) -> anyhow::Result<f64> {
    use anyhow::Context;
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("python/actor_reference.py");
    let output = std::process::Command::new(python)
        .arg(&script)
        .arg(serde_json::to_string(&decoding_config(preset))?)
        .args([batch, steps, CANDIDATES].map(|x| x.to_string()))
        .args([threads.to_string(), repeats.to_string()])
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(
        output.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).context("parsing its output")?;
    report["seconds"].as_f64().context("no seconds in the PyTorch reference's output")
}

/// Seconds for T steps of incremental decoding and, with `full_recompute`, of a full
/// forward over the history at every step (0 otherwise), best of `repeats`.
pub fn measure(preset: Preset, batch: i64, steps: i64, repeats: usize, full_recompute: bool) -> (f64, f64) {
    let c = decoding_config(preset);
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), &c);
    let data = random_batch(Shape { batch, steps, candidates: CANDIDATES }, &c);
    let prev = Tensor::zeros([batch], (Kind::Int64, Device::Cpu));
    let mut incremental = f64::MAX;
    let mut full = if full_recompute { f64::MAX } else { 0.0 };
    for _ in 0..repeats {
        let start = Instant::now();
        let mut policy = IncrementalPolicy::new(&model, batch as usize, Device::Cpu);
        for t in 0..steps {
            let _ = policy.step(&data.steps(t, 1), &prev);
        }
        incremental = incremental.min(start.elapsed().as_secs_f64());
        if full_recompute {
            let start = Instant::now();
            for t in 0..steps {
                let _ = tch::no_grad(|| model.forward(&data.steps(0, t + 1), false));
            }
            full = full.min(start.elapsed().as_secs_f64());
        }
    }
    (incremental, full)
}
