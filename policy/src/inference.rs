//! Batched incremental inference for actors: one row per environment slot, a key/value
//! cache per layer, three tokens `(a_{t-1}, R_t, s_t)` appended per step (the action token
//! masked out at an episode's first step), so each step costs one pass over three tokens
//! instead of the whole history. Rows reset independently when their episode ends.
//!
//! Context window: with K = `context_steps`, a row sees its last K steps (3K − 1 tokens),
//! exactly like the full-sequence forward over a K-step window. When a row's episode grows
//! past K steps its cached keys were computed while attending to tokens now outside the
//! window, so the batch's caches are rebuilt from the stored token embeddings for that step.
//!
//! The logits equal those of [`VlnGpt::forward`] over the same steps to float tolerance
//! (tested to 1e-5).

use tch::{Device, Kind, Tensor};

use super::gpt2::LayerCache;
use super::model::{SequenceBatch, VlnGpt, MASKED};

/// Action probabilities of one step for a batch of rows.
#[derive(Debug)]
pub struct ActionDistribution {
    /// Log-probabilities `[B, C + 1]` (masked choices at a large negative value).
    pub log_probs: Tensor,
}

impl ActionDistribution {
    /// From masked logits.
    pub fn from_logits(logits: &Tensor) -> Self {
        Self { log_probs: logits.log_softmax(-1, Kind::Float) }
    }

    /// Probabilities `[B, C + 1]`.
    pub fn probs(&self) -> Tensor {
        self.log_probs.exp()
    }

    /// Entropy per row `[B]`.
    pub fn entropy(&self) -> Tensor {
        -(self.probs() * &self.log_probs).sum_dim_intlist(-1, false, Kind::Float)
    }

    /// Greedy actions `[B]`.
    pub fn greedy(&self) -> Tensor {
        self.log_probs.argmax(-1, false)
    }

    /// Sampled actions `[B]` (uses libtorch's generator; seed it with `tch::manual_seed`).
    pub fn sample(&self) -> Tensor {
        self.probs().multinomial(1, true).squeeze_dim(-1)
    }

    /// Log-probabilities of `actions` `[B]`.
    pub fn log_prob(&self, actions: &Tensor) -> Tensor {
        self.log_probs.gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1)
    }
}

/// Incremental decoding state for a batch of rows.
#[derive(Debug)]
pub struct IncrementalPolicy<'m> {
    model: &'m VlnGpt,
    rows: i64,
    device: Device,
    caches: Vec<LayerCache>,
    tokens: Option<Tensor>,
    valid: Option<Tensor>,
    steps: Vec<i64>,
    prev_fused: Option<Tensor>,
    prev_timesteps: Option<Tensor>,
}

impl<'m> IncrementalPolicy<'m> {
    /// A fresh state for `rows` rows.
    pub fn new(model: &'m VlnGpt, rows: usize, device: Device) -> Self {
        Self {
            model,
            rows: rows as i64,
            device,
            caches: Vec::new(),
            tokens: None,
            valid: None,
            steps: vec![0; rows],
            prev_fused: None,
            prev_timesteps: None,
        }
    }

    /// Starts new episodes in the given rows (their history is masked out).
    pub fn reset_rows(&mut self, rows: &[usize]) {
        for &r in rows {
            self.steps[r] = 0;
        }
        if let Some(valid) = &mut self.valid {
            for &r in rows {
                let _ = valid.get(r as i64).fill_(0);
            }
        }
    }

    /// Steps taken by each row in its current episode.
    pub fn steps(&self) -> &[i64] {
        &self.steps
    }

    /// One step: `batch` holds this step's inputs (`T = 1`, `actions` ignored) for every
    /// row; `prev_actions` `[B]` (int64) the actions chosen at the previous step (ignored for
    /// rows at their first step). Returns masked logits `[B, C + 1]`.
    pub fn step(&mut self, batch: &SequenceBatch, prev_actions: &Tensor) -> Tensor {
        tch::no_grad(|| self.step_inner(batch, prev_actions))
    }

    fn step_inner(&mut self, batch: &SequenceBatch, prev_actions: &Tensor) -> Tensor {
        let model = self.model;
        let cfg = model.config();
        let b = self.rows;
        let h = cfg.n_embd;
        let e = model.embed_steps(batch);
        let has_prev: Vec<bool> = self.steps.iter().map(|&s| s > 0).collect();
        let has_prev_t = Tensor::from_slice(&has_prev).to_device(self.device);
        // the previous action's token, embedded with the previous step's candidates
        let action_token = match (&self.prev_fused, &self.prev_timesteps) {
            (Some(fused), Some(times)) => {
                let vin = cfg.view_in();
                let idx = prev_actions.clamp(0, fused.size()[1] - 1).view([b, 1, 1]).expand([b, 1, vin], false);
                let chosen = fused.gather(1, &idx, false).squeeze_dim(1);
                model.embed_action_token(&chosen, times)
            }
            _ => Tensor::zeros([b, h], (Kind::Float, self.device)),
        };
        let new = Tensor::stack(&[action_token, e.returns.select(1, 0), e.states.select(1, 0)], 1);
        let new = model.token_norm(&new, false);
        let new_valid = Tensor::stack(
            &[has_prev_t, Tensor::ones([b], (Kind::Bool, self.device)), Tensor::ones([b], (Kind::Bool, self.device))],
            1,
        );
        let past_len = self.tokens.as_ref().map_or(0, |t| t.size()[1]);
        let tokens = match &self.tokens {
            Some(t) => Tensor::cat(&[t, &new], 1),
            None => new.shallow_clone(),
        };
        let valid = match &self.valid {
            Some(v) => Tensor::cat(&[v, &new_valid], 1),
            None => new_valid.shallow_clone(),
        };
        for s in self.steps.iter_mut() {
            *s += 1;
        }
        // Every row's window fits in the last 3K - 1 positions: a row at step s <= K has
        // 3s - 1 valid tokens, and a row past K sees exactly its last 3K - 1 tokens.
        let window = 3 * cfg.context_steps - 1;
        let out = if self.steps.iter().any(|&s| s > cfg.context_steps) {
            // A window slid: cached keys of the kept tokens attended to tokens now outside
            // it, so rebuild every cache from the stored token embeddings.
            let len = tokens.size()[1];
            let keep = window.min(len);
            let tokens = tokens.narrow(1, len - keep, keep);
            let valid = valid.narrow(1, len - keep, keep);
            let bias = super::model::causal_bias(&valid, keep);
            let (out, caches) = model.transform(&tokens, &[], &bias, false);
            self.caches = caches;
            self.tokens = Some(tokens);
            self.valid = Some(valid);
            out.narrow(1, keep - 3, 3)
        } else {
            // query j of the new tokens sees the valid cached keys and new keys k <= j
            let past_allowed = self
                .valid
                .as_ref()
                .map(|v| v.unsqueeze(1).expand([b, 3, past_len], false))
                .unwrap_or_else(|| Tensor::zeros([b, 3, 0], (Kind::Bool, self.device)));
            let causal = Tensor::ones([3, 3], (Kind::Bool, self.device)).tril(0).unsqueeze(0);
            let new_allowed = causal.logical_and(&new_valid.unsqueeze(1));
            let allowed = Tensor::cat(&[past_allowed, new_allowed], 2);
            let bias = Tensor::zeros(allowed.size(), (Kind::Float, self.device))
                .masked_fill(&allowed.logical_not(), MASKED)
                .unsqueeze(1);
            let (out, caches) = model.transform(&new, &self.caches, &bias, false);
            // Positions older than the window are invalid for every row: drop them.
            let len = tokens.size()[1];
            if len > window {
                let cut = len - window;
                self.caches = caches
                    .into_iter()
                    .map(|c| LayerCache { k: c.k.narrow(2, cut, window), v: c.v.narrow(2, cut, window) })
                    .collect();
                self.tokens = Some(tokens.narrow(1, cut, window));
                self.valid = Some(valid.narrow(1, cut, window));
            } else {
                self.caches = caches;
                self.tokens = Some(tokens);
                self.valid = Some(valid);
            }
            out
        };
        let state_out = out.select(1, 2);
        let logits =
            model.action_logits(&state_out.unsqueeze(1), &e, &batch.text, &batch.cand_mask, false).squeeze_dim(1);
        self.prev_fused = Some(e.fused_candidates.select(1, 0));
        self.prev_timesteps = Some(batch.timesteps.select(1, 0).shallow_clone());
        logits
    }
}
