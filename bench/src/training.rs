//! Training throughput: forward + backward + gradient clipping + AdamW step of the VLN-GPT
//! policy on a fixed random batch, in Rust (the learner's model and optimizer) and in the
//! PyTorch reference `bench/python/train_reference.py` (same shapes, loss, clipping and
//! AdamW, same libtorch and thread count), plus the FLOP/s achieved as a fraction of a
//! measured matmul peak.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use serde_json::{json, Value};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vlngpt_learner::optim::AdamW;
use vlngpt_learner::pretrain::masked_cross_entropy;
use vlngpt_policy::config::{ObservationEmbedding, PolicyConfig, Preset};
use vlngpt_policy::model::{SequenceBatch, VlnGpt};

use crate::median;

/// Shapes of one measurement.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    /// Sequences per batch.
    pub batch: i64,
    /// Steps per sequence (K).
    pub steps: i64,
    /// Navigable candidates per step (STOP comes on top).
    pub candidates: i64,
}

/// The policy shape the benchmark uses for a preset: 384-d instructions (MiniLM), 768-d
/// views (ViT-B features as in the paper).
pub fn bench_config(preset: Preset, steps: i64) -> PolicyConfig {
    let mut c = PolicyConfig::preset(preset, 384, 768);
    c.context_steps = steps;
    c.dropout = 0.1;
    c
}

/// Random model inputs of shape `s`, every step and candidate valid (the same inputs as
/// `random_batch` in `bench/python/reference_weights.py`).
pub fn random_batch(s: Shape, c: &PolicyConfig) -> SequenceBatch {
    let f = (Kind::Float, Device::Cpu);
    let (b, t) = (s.batch, s.steps);
    SequenceBatch {
        text: Tensor::randn([b, c.text_dim], f),
        views: Tensor::randn([b, t, 36, c.view_dim], f),
        view_angles: Tensor::randn([b, t, 36, c.angle_dim()], f),
        cand_feats: Tensor::randn([b, t, s.candidates, c.view_dim], f),
        cand_angles: Tensor::randn([b, t, s.candidates, c.angle_dim()], f),
        cand_mask: Tensor::ones([b, t, s.candidates + 1], (Kind::Bool, Device::Cpu)),
        actions: Tensor::randint(s.candidates + 1, [b, t], (Kind::Int64, Device::Cpu)),
        returns: Tensor::randn([b, t], f),
        timesteps: Tensor::arange(t, (Kind::Int64, Device::Cpu)).unsqueeze(0).expand([b, t], false).contiguous(),
        step_mask: Tensor::ones([b, t], (Kind::Bool, Device::Cpu)),
    }
}

/// Multiply-add FLOPs (2 per MAC) of one forward pass, counting every matrix product of
/// the model (embeddings, transformer, attention scores and mixing, candidate scoring).
pub fn forward_flops(c: &PolicyConfig, s: Shape) -> f64 {
    let (b, t, k) = (s.batch as f64, s.steps as f64, (s.candidates + 1) as f64);
    let (h, vin) = (c.n_embd as f64, c.view_in() as f64);
    let n = 3.0 * t;
    let per_sequence = if c.text_dim != c.view_dim { (c.text_dim * c.view_dim) as f64 } else { 0.0 };
    // the observation embedding of the 36 views and the candidates
    let observe = match c.observation_embedding {
        ObservationEmbedding::Feature => 0.0,
        ObservationEmbedding::FeatureAngle => (36.0 + k - 1.0) * vin * c.view_dim as f64,
    };
    let per_step = observe + 36.0 * vin + 2.0 * vin * h + vin * h + h + k * vin * h + k * h * h + k * h;
    let transformer = c.n_layer as f64 * (n * 12.0 * h * h + 2.0 * n * n * h);
    2.0 * b * (per_sequence + t * per_step + transformer)
}

/// The phases of one optimizer step, timed separately on both sides (the same split in
/// `bench/python/train_reference.py`): the forward pass with the loss, clearing the
/// gradients and the backward pass, gradient clipping, and the AdamW update.
pub const PHASES: [&str; 4] = ["forward", "backward", "clip", "optimizer"];

/// Median seconds of a training step and of each of its [`PHASES`].
#[derive(Debug, Clone)]
pub struct StepProfile {
    /// Median of whole steps.
    pub total: f64,
    /// Median of each phase, in the order of [`PHASES`].
    pub phases: [f64; 4],
}

/// Times training steps in Rust (medians of `measured` after `warmup`), phase by phase.
pub fn rust_step_profile(c: &PolicyConfig, s: Shape, warmup: usize, measured: usize) -> StepProfile {
    tch::manual_seed(0);
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), c);
    let mut optimizer = AdamW::new(&vs, 0.01);
    let batch = random_batch(s, c);
    let mut step = || {
        let mut marks = [Instant::now(); 5];
        let logits = model.forward(&batch, true);
        let loss = masked_cross_entropy(&logits, &batch.actions, &batch.step_mask);
        marks[1] = Instant::now();
        optimizer.zero_grad();
        loss.backward();
        marks[2] = Instant::now();
        optimizer.clip_grad_norm(1.0);
        marks[3] = Instant::now();
        optimizer.step(1e-4);
        let _ = loss.double_value(&[]);
        marks[4] = Instant::now();
        marks
    };
    for _ in 0..warmup {
        step();
    }
    let runs: Vec<[Instant; 5]> = (0..measured).map(|_| step()).collect();
    let span = |from: usize, to: usize| median(runs.iter().map(|m| (m[to] - m[from]).as_secs_f64()).collect());
    StepProfile { total: span(0, 4), phases: [span(0, 1), span(1, 2), span(2, 3), span(3, 4)] }
}

/// Runs the PyTorch reference; returns its JSON report.
pub fn python_step(
    python: &Path,
    c: &PolicyConfig,
    s: Shape,
    threads: i32,
    warmup: usize,
    measured: usize,
) -> anyhow::Result<Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/train_reference.py");
    let output = Command::new(python)
        .arg(&script)
        .arg(serde_json::to_string(c)?)
        .args([s.batch, s.steps, s.candidates].map(|x| x.to_string()))
        .args([threads.to_string(), warmup.to_string(), measured.to_string()])
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    if !output.status.success() {
        bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&output.stderr));
    }
    serde_json::from_slice(&output.stdout).context("parsing the PyTorch reference output")
}

/// Best-of-`repeats` GFLOP/s of an `n × n` f32 matmul on the current thread count.
pub fn matmul_peak_flops(n: i64, repeats: usize) -> f64 {
    let a = Tensor::randn([n, n], (Kind::Float, Device::Cpu));
    let b = Tensor::randn([n, n], (Kind::Float, Device::Cpu));
    let _ = a.matmul(&b);
    let best = (0..repeats)
        .map(|_| {
            let start = Instant::now();
            let _ = a.matmul(&b);
            start.elapsed().as_secs_f64()
        })
        .fold(f64::MAX, f64::min);
    2.0 * (n as f64).powi(3) / best
}

/// Runs the training-throughput comparison for every preset; prints and returns JSON.
pub fn run(python: &Path, threads: i32, rounds: usize) -> anyhow::Result<Value> {
    tch::set_num_threads(threads);
    let peak = [1024, 2048].iter().map(|&n| matmul_peak_flops(n, 6)).fold(0.0, f64::max);
    println!("matmul peak (best of 1024^2 and 2048^2 f32, {threads} threads): {:.1} GFLOP/s", peak / 1e9);
    let mut results = serde_json::Map::new();
    for (name, preset, batch, measured) in
        [("tiny", Preset::Tiny, 64, 10), ("small", Preset::Small, 64, 6), ("paper", Preset::Paper, 16, 3)]
    {
        let shape = Shape { batch, steps: 16, candidates: 6 };
        let c = bench_config(preset, shape.steps);
        let tokens = (shape.batch * 3 * shape.steps) as f64;
        let mut rust = Vec::new();
        let mut torch = Vec::new();
        let mut rust_phases: [Vec<f64>; 4] = Default::default();
        let mut torch_phases: [Vec<f64>; 4] = Default::default();
        let mut reports = Vec::new();
        for _ in 0..rounds {
            let profile = rust_step_profile(&c, shape, 2, measured);
            rust.push(profile.total);
            let report = python_step(python, &c, shape, threads, 2, measured)?;
            torch.push(report["seconds_per_step_median"].as_f64().context("python seconds")?);
            for (i, phase) in PHASES.iter().enumerate() {
                rust_phases[i].push(profile.phases[i]);
                torch_phases[i]
                    .push(report["phase_seconds_median"][phase].as_f64().with_context(|| format!("python {phase}"))?);
            }
            reports.push(report);
        }
        let (r, p) = (median(rust.clone()), median(torch.clone()));
        let phases: serde_json::Map<String, Value> = PHASES
            .iter()
            .enumerate()
            .map(|(i, phase)| {
                let (rp, pp) = (median(rust_phases[i].clone()), median(torch_phases[i].clone()));
                println!(
                    "  {name} {phase:>9}: rust {:8.2} ms, pytorch {:8.2} ms, pytorch - rust {:+8.2} ms",
                    rp * 1e3,
                    pp * 1e3,
                    (pp - rp) * 1e3
                );
                (
                    phase.to_string(),
                    json!({ "rust_seconds": rp, "pytorch_seconds": pp, "ratio_rust_over_pytorch": pp / rp }),
                )
            })
            .collect();
        let flops = 3.0 * forward_flops(&c, shape);
        println!(
            "training {name} (batch {}, K {}): rust {:.0} tokens/s ({:.3} s/step), pytorch {:.0} tokens/s, ratio {:.2}, {:.1} GFLOP/s = {:.0}% of matmul peak",
            shape.batch,
            shape.steps,
            tokens / r,
            r,
            tokens / p,
            p / r,
            flops / r / 1e9,
            100.0 * flops / r / peak
        );
        results.insert(
            name.to_string(),
            json!({
                "batch": shape.batch, "context_steps": shape.steps, "candidates": shape.candidates,
                "tokens_per_step": tokens,
                "rust_seconds_per_step": r, "rust_seconds_rounds": rust,
                "pytorch_seconds_per_step": p, "pytorch_seconds_rounds": torch, "pytorch_reports": reports,
                "phases": phases,
                "rust_tokens_per_second": tokens / r, "pytorch_tokens_per_second": tokens / p,
                "ratio_rust_over_pytorch": p / r, "target_ratio": 1.0,
                "training_flops_per_step": flops, "rust_flops_per_second": flops / r,
                "fraction_of_matmul_peak": flops / r / peak,
            }),
        );
    }
    Ok(json!({ "threads": threads, "matmul_peak_flops": peak, "presets": results }))
}
