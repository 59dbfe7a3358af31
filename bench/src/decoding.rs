//! KV-cache decoding against full recompute: for a batch of episodes, the time to produce
//! the action logits of steps 1..=T one step at a time, with [`IncrementalPolicy`] (three
//! new tokens per step) and with a full forward over the whole history at every step.

use std::time::Instant;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vlngpt_policy::config::{PolicyConfig, Preset};
use vlngpt_policy::inference::IncrementalPolicy;
use vlngpt_policy::model::{SequenceBatch, VlnGpt};

fn random_batch(b: i64, t: i64, c: &PolicyConfig, cands: i64) -> SequenceBatch {
    let f = (Kind::Float, Device::Cpu);
    SequenceBatch {
        text: Tensor::randn([b, c.text_dim], f),
        views: Tensor::randn([b, t, 36, c.view_dim], f),
        view_angles: Tensor::randn([b, t, 36, c.angle_dim()], f),
        cand_feats: Tensor::randn([b, t, cands, c.view_dim], f),
        cand_angles: Tensor::randn([b, t, cands, c.angle_dim()], f),
        cand_mask: Tensor::ones([b, t, cands + 1], (Kind::Bool, Device::Cpu)),
        actions: Tensor::zeros([b, t], (Kind::Int64, Device::Cpu)),
        returns: Tensor::randn([b, t], f),
        timesteps: Tensor::arange(t, (Kind::Int64, Device::Cpu)).unsqueeze(0).expand([b, t], false).contiguous(),
        step_mask: Tensor::ones([b, t], (Kind::Bool, Device::Cpu)),
    }
}

fn slice(batch: &SequenceBatch, start: i64, len: i64) -> SequenceBatch {
    SequenceBatch {
        text: batch.text.shallow_clone(),
        views: batch.views.narrow(1, start, len),
        view_angles: batch.view_angles.narrow(1, start, len),
        cand_feats: batch.cand_feats.narrow(1, start, len),
        cand_angles: batch.cand_angles.narrow(1, start, len),
        cand_mask: batch.cand_mask.narrow(1, start, len),
        actions: batch.actions.narrow(1, start, len),
        returns: batch.returns.narrow(1, start, len),
        timesteps: batch.timesteps.narrow(1, start, len),
        step_mask: batch.step_mask.narrow(1, start, len),
    }
}

/// Seconds for T steps of incremental decoding and of full recompute, best of `repeats`.
pub fn measure(preset: Preset, batch: i64, steps: i64, repeats: usize) -> (f64, f64) {
    let mut c = PolicyConfig::preset(preset, 384, 768);
    c.dropout = 0.0;
    let vs = VarStore::new(Device::Cpu);
    let model = VlnGpt::new(&vs.root(), &c);
    let data = random_batch(batch, steps, &c, 6);
    let prev = Tensor::zeros([batch], (Kind::Int64, Device::Cpu));
    let mut incremental = f64::MAX;
    let mut full = f64::MAX;
    for _ in 0..repeats {
        let start = Instant::now();
        let mut policy = IncrementalPolicy::new(&model, batch as usize, Device::Cpu);
        for t in 0..steps {
            let _ = policy.step(&slice(&data, t, 1), &prev);
        }
        incremental = incremental.min(start.elapsed().as_secs_f64());
        let start = Instant::now();
        for t in 0..steps {
            let _ = tch::no_grad(|| model.forward(&slice(&data, 0, t + 1), false));
        }
        full = full.min(start.elapsed().as_secs_f64());
    }
    (incremental, full)
}
