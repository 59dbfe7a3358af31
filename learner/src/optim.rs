//! AdamW (decoupled weight decay) with a learning-rate schedule and gradient-norm clipping,
//! written over libtorch tensors so its moment estimates can be checkpointed and a resumed
//! run continues exactly. Following GPT-2 practice, biases, LayerNorm parameters and
//! embeddings are not decayed. Optionally it keeps an exponential moving average of the
//! weights (Polyak averaging), checkpointed with the moments, that can replace the weights
//! at the end of training.

use std::collections::BTreeMap;

use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// AdamW state.
#[derive(Debug)]
pub struct AdamW {
    names: Vec<String>,
    params: Vec<Tensor>,
    decay: Vec<bool>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken.
    pub step: i64,
    /// Weight decay coefficient.
    pub weight_decay: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Decay of the weights' moving average and the average itself (`None`: not kept).
    average: Option<(f64, Vec<Tensor>)>,
}

fn decays(name: &str) -> bool {
    !(name.ends_with(".bias")
        || name.contains(".ln_")
        || name.contains("ln_f")
        || name.contains("embed_ln")
        || name.contains("sap_head.ln")
        || name.contains("embed_timestep")
        || name.ends_with("stop_feature"))
}

impl AdamW {
    /// Optimises every trainable variable of `vs`.
    pub fn new(vs: &VarStore, weight_decay: f64) -> Self {
        let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        let names: Vec<String> = vars.keys().cloned().collect();
        let params: Vec<Tensor> = vars.into_values().collect();
        let m = params.iter().map(Tensor::zeros_like).collect();
        let v = params.iter().map(Tensor::zeros_like).collect();
        let decay = names.iter().map(|n| decays(n)).collect();
        Self { names, params, decay, m, v, step: 0, weight_decay, beta1: 0.9, beta2: 0.999, eps: 1e-8, average: None }
    }

    /// Also keeps a moving average of the weights, `a ← d·a + (1 − d)·p` after each step,
    /// with `d = min(decay, (1 + t) / (10 + t))` at step `t` so that early weights, far from
    /// the end, fade quickly (started from the current weights; `decay` 0 keeps none).
    pub fn with_weight_average(mut self, decay: f64) -> Self {
        self.average = (decay > 0.0).then(|| (decay, tch::no_grad(|| self.params.iter().map(Tensor::copy).collect())));
        self
    }

    /// Copies the weights' moving average into the weights (nothing when none is kept).
    pub fn use_weight_average(&mut self) {
        if let Some((_, average)) = &self.average {
            tch::no_grad(|| {
                for (p, a) in self.params.iter_mut().zip(average) {
                    p.copy_(a);
                }
            });
        }
    }

    /// Clears gradients.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// Scales gradients so their global L2 norm is at most `max_norm`; returns the norm
    /// before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            // per-tensor 2-norms (no temporaries), then the norm of the norms, as torch does
            let norms: Vec<Tensor> =
                self.params.iter().map(Tensor::grad).filter(Tensor::defined).map(|g| g.norm()).collect();
            if norms.is_empty() {
                return 0.0;
            }
            let norm = Tensor::stack(&norms, 0).to_kind(Kind::Double).norm().double_value(&[]);
            if norm > max_norm && norm > 0.0 {
                let scale = max_norm / norm;
                for p in &self.params {
                    let mut g = p.grad();
                    if g.defined() {
                        let _ = g.g_mul_scalar_(scale);
                    }
                }
            }
            norm
        })
    }

    /// One update with learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let t = self.step as f64;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powf(t);
        let c2 = 1.0 - b2.powf(t);
        tch::no_grad(|| {
            for i in 0..self.params.len() {
                let g = self.params[i].grad();
                if !g.defined() {
                    continue;
                }
                if self.decay[i] && self.weight_decay > 0.0 {
                    let _ = self.params[i].g_mul_scalar_(1.0 - lr * self.weight_decay);
                }
                // in place, as torch.optim.AdamW: m ← β1·m + (1-β1)·g, v ← β2·v + (1-β2)·g²,
                // p ← p - lr · (m / c1) / (sqrt(v / c2) + ε)
                // (no temporaries but the square root: the scale factors are folded into
                // in-place multiplications, which matters at 85 M parameters)
                let _ = self.m[i].lerp_(&g, 1.0 - b1);
                let _ = self.v[i].g_mul_scalar_(b2 / (1.0 - b2));
                let _ = self.v[i].addcmul_(&g, &g);
                let _ = self.v[i].g_mul_scalar_(1.0 - b2);
                if lr > 0.0 {
                    let mut denom = self.v[i].sqrt();
                    let _ = denom.g_div_scalar_(c2.sqrt());
                    let _ = denom.g_add_scalar_(self.eps);
                    let _ = denom.g_mul_scalar_(-c1 / lr);
                    let _ = self.params[i].addcdiv_(&self.m[i], &denom);
                }
            }
            if let Some((decay, average)) = &mut self.average {
                let d = decay.min((1.0 + t) / (10.0 + t));
                for (a, p) in average.iter_mut().zip(&self.params) {
                    let _ = a.lerp_(p, 1.0 - d);
                }
            }
        });
    }

    /// Moment tensors by name (`m.<param>`, `v.<param>`, and `avg.<param>` when the
    /// weights' average is kept), for checkpoints.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.names
            .iter()
            .zip(&self.m)
            .map(|(n, t)| (format!("m.{n}"), t.shallow_clone()))
            .chain(self.names.iter().zip(&self.v).map(|(n, t)| (format!("v.{n}"), t.shallow_clone())))
            .chain(self.average.iter().flat_map(|(_, average)| {
                self.names.iter().zip(average).map(|(n, t)| (format!("avg.{n}"), t.shallow_clone()))
            }))
            .collect()
    }

    /// Restores moments saved by [`AdamW::state`]; returns the names that were missing.
    pub fn load_state(&mut self, tensors: &BTreeMap<String, Tensor>) -> Vec<String> {
        let mut missing = Vec::new();
        tch::no_grad(|| {
            for (i, name) in self.names.iter().enumerate() {
                match (tensors.get(&format!("m.{name}")), tensors.get(&format!("v.{name}"))) {
                    (Some(m), Some(v)) if m.size() == self.m[i].size() && v.size() == self.v[i].size() => {
                        self.m[i].copy_(m);
                        self.v[i].copy_(v);
                    }
                    _ => missing.push(name.clone()),
                }
                if let Some((_, average)) = &mut self.average {
                    match tensors.get(&format!("avg.{name}")) {
                        Some(a) if a.size() == average[i].size() => average[i].copy_(a),
                        _ => missing.push(format!("avg.{name}")),
                    }
                }
            }
        });
        missing
    }
}

/// Linear warm-up to `peak` over `warmup` steps, then cosine decay to 10 % of it at `total`.
pub fn learning_rate(step: i64, peak: f64, warmup: i64, total: i64) -> f64 {
    if warmup > 0 && step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = (total - warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).clamp(0.0, 1.0);
    peak * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The weights' average follows `a ← d_t·a + (1 − d_t)·p` with the warm-up-limited
    /// decay, replaces the weights on request, and survives a checkpoint round trip.
    #[test]
    fn the_weight_average_follows_its_formula_and_is_checkpointed() {
        let vs = VarStore::new(tch::Device::Cpu);
        let w = (&vs.root() / "layer").var("weight", &[2], tch::nn::Init::Const(1.0));
        let mut opt = AdamW::new(&vs, 0.0).with_weight_average(0.5);
        let mut average = vec![1.0f64; 2];
        for step in 1..=4 {
            opt.zero_grad();
            (&w * Tensor::from_slice(&[1.0f32, -2.0])).sum(Kind::Float).backward();
            opt.step(0.1);
            let d = 0.5f64.min((1.0 + step as f64) / (10.0 + step as f64));
            let now = Vec::<f64>::try_from(w.to_kind(Kind::Double)).expect("values");
            for (a, p) in average.iter_mut().zip(&now) {
                *a = d * *a + (1.0 - d) * p;
            }
        }
        let last = Vec::<f64>::try_from(w.to_kind(Kind::Double)).expect("values");
        let state: BTreeMap<String, Tensor> = opt.state().into_iter().collect();
        assert!(state.contains_key("avg.layer.weight"), "{:?}", state.keys().collect::<Vec<_>>());
        let mut resumed = AdamW::new(&vs, 0.0).with_weight_average(0.5);
        assert!(resumed.load_state(&state).is_empty());
        let without: BTreeMap<String, Tensor> =
            state.iter().filter(|(k, _)| !k.starts_with("avg.")).map(|(k, t)| (k.clone(), t.shallow_clone())).collect();
        assert_eq!(
            AdamW::new(&vs, 0.0).with_weight_average(0.5).load_state(&without),
            vec!["avg.layer.weight".to_string()]
        );
        resumed.use_weight_average();
        let got = Vec::<f64>::try_from(w.to_kind(Kind::Double)).expect("values");
        for ((g, e), l) in got.iter().zip(&average).zip(&last) {
            assert!((g - e).abs() < 1e-6, "average {g} vs {e}");
            assert!((g - l).abs() > 1e-3, "the average differs from the last weights");
        }
    }

    /// Three steps on `loss = Σ c_i · w_i` (constant gradients) against AdamW written out
    /// in f64; the decayed weight and the undecayed bias follow their own formulas.
    #[test]
    fn adamw_matches_the_formula_and_clipping_bounds_the_norm() {
        let vs = VarStore::new(tch::Device::Cpu);
        let root = vs.root();
        let w = (&root / "layer").var("weight", &[3], tch::nn::Init::Const(1.0));
        let b = (&root / "layer").var("bias", &[1], tch::nn::Init::Const(0.5));
        let mut opt = AdamW::new(&vs, 0.1);
        let coef = [2.0f64, -1.0, 0.5];
        let lr = 0.01;
        let (mut wr, mut br) = (vec![1.0f64; 3], 0.5f64);
        let (mut m, mut v) = (vec![0.0f64; 4], vec![0.0f64; 4]);
        for step in 1..=3 {
            opt.zero_grad();
            let c = Tensor::from_slice(&coef.map(|x| x as f32));
            let loss = (&w * &c).sum(Kind::Float) + b.sum(Kind::Float) * 3.0;
            loss.backward();
            opt.step(lr);
            let (c1, c2) = (1.0 - 0.9f64.powi(step), 1.0 - 0.999f64.powi(step));
            for (i, g) in coef.iter().chain(&[3.0]).enumerate() {
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let update = lr * (m[i] / c1) / ((v[i] / c2).sqrt() + 1e-8);
                if i < 3 {
                    wr[i] = wr[i] * (1.0 - lr * 0.1) - update;
                } else {
                    br -= update;
                }
            }
        }
        let got: Vec<f64> = Vec::<f64>::try_from(w.to_kind(Kind::Double)).expect("values");
        for (g, e) in got.iter().zip(&wr) {
            assert!((g - e).abs() < 1e-6, "weight {g} vs {e}");
        }
        assert!((b.double_value(&[0]) - br).abs() < 1e-6, "bias {} vs {br}", b.double_value(&[0]));

        opt.zero_grad();
        ((&w * 100.0).sum(Kind::Float) + b.sum(Kind::Float)).backward();
        let before = opt.clip_grad_norm(1.0);
        assert!((before - (3.0 * 100f64.powi(2) + 1.0).sqrt()).abs() < 1e-3, "norm before clipping {before}");
        let after: f64 =
            [w.grad(), b.grad()].iter().map(|g| g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[])).sum();
        assert!((after.sqrt() - 1.0).abs() < 1e-5, "norm after clipping {}", after.sqrt());
    }
}
