//! GPT-2 transformer blocks with HF tensor names (`h.<i>.ln_1`, `h.<i>.attn.c_attn`,
//! `h.<i>.attn.c_proj`, `h.<i>.ln_2`, `h.<i>.mlp.c_fc`, `h.<i>.mlp.c_proj`, `ln_f`), Conv1D
//! weights stored `[in, out]` as HF does, `gelu_new` (tanh) activation, and a key/value
//! cache for incremental decoding. There is no position embedding: the Decision-Transformer
//! layout adds a timestep embedding to every token instead.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::config::PolicyConfig;

/// HF GPT-2's Conv1D: `y = x @ W + b` with `W` of shape `[in, out]`.
#[derive(Debug)]
pub struct Conv1D {
    weight: Tensor,
    bias: Tensor,
}

impl Conv1D {
    /// Declares `weight` `[n_in, n_out]` and `bias` `[n_out]` under `p`.
    pub fn new(p: nn::Path, n_in: i64, n_out: i64) -> Self {
        let weight = p.var("weight", &[n_in, n_out], nn::Init::Randn { mean: 0.0, stdev: 0.02 });
        let bias = p.var("bias", &[n_out], nn::Init::Const(0.0));
        Self { weight, bias }
    }
}

impl Module for Conv1D {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.matmul(&self.weight) + &self.bias
    }
}

/// Cached keys and values of one layer: `[B, heads, L, head_dim]` each.
#[derive(Debug)]
pub struct LayerCache {
    /// Keys.
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
}

/// Causal self-attention.
#[derive(Debug)]
pub struct Attention {
    c_attn: Conv1D,
    c_proj: Conv1D,
    n_head: i64,
    dropout: f64,
}

impl Attention {
    /// Declares the layer under `p`.
    pub fn new(p: nn::Path, c: &PolicyConfig) -> Self {
        Self {
            c_attn: Conv1D::new(&p / "c_attn", c.n_embd, 3 * c.n_embd),
            c_proj: Conv1D::new(&p / "c_proj", c.n_embd, c.n_embd),
            n_head: c.n_head,
            dropout: c.dropout,
        }
    }

    /// `x`: `[B, N, H]` new tokens; `past`: cached keys/values of earlier tokens;
    /// `bias`: additive mask `[B, 1, N, L_past + N]`. Returns the output and the cache
    /// extended with the new tokens.
    pub fn forward(&self, x: &Tensor, past: Option<&LayerCache>, bias: &Tensor, train: bool) -> (Tensor, LayerCache) {
        let size = x.size();
        let (b, n, h) = (size[0], size[1], size[2]);
        let hd = h / self.n_head;
        let qkv = self.c_attn.forward(x).split(h, 2);
        let heads = |t: &Tensor| t.view([b, n, self.n_head, hd]).transpose(1, 2);
        let q = heads(&qkv[0]);
        let mut k = heads(&qkv[1]);
        let mut v = heads(&qkv[2]);
        if let Some(past) = past {
            k = Tensor::cat(&[&past.k, &k], 2);
            v = Tensor::cat(&[&past.v, &v], 2);
        }
        let scores = q.matmul(&k.transpose(-1, -2)) / (hd as f64).sqrt() + bias;
        let probs = scores.softmax(-1, Kind::Float).dropout(self.dropout, train);
        let y = probs.matmul(&v).transpose(1, 2).contiguous().view([b, n, h]);
        let y = self.c_proj.forward(&y).dropout(self.dropout, train);
        (y, LayerCache { k, v })
    }
}

/// The feed-forward part of a block.
#[derive(Debug)]
pub struct Mlp {
    c_fc: Conv1D,
    c_proj: Conv1D,
    dropout: f64,
}

impl Mlp {
    /// Declares the layer under `p`.
    pub fn new(p: nn::Path, c: &PolicyConfig) -> Self {
        Self {
            c_fc: Conv1D::new(&p / "c_fc", c.n_embd, 4 * c.n_embd),
            c_proj: Conv1D::new(&p / "c_proj", 4 * c.n_embd, c.n_embd),
            dropout: c.dropout,
        }
    }

    /// Applies the MLP.
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        self.c_proj.forward(&self.c_fc.forward(x).gelu("tanh")).dropout(self.dropout, train)
    }
}

/// One pre-LayerNorm GPT-2 block.
#[derive(Debug)]
pub struct Block {
    ln_1: nn::LayerNorm,
    attn: Attention,
    ln_2: nn::LayerNorm,
    mlp: Mlp,
}

fn layer_norm(p: nn::Path, n: i64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![n], nn::LayerNormConfig { eps: 1e-5, ..Default::default() })
}

impl Block {
    /// Declares block `h.<i>` under `p`.
    pub fn new(p: nn::Path, c: &PolicyConfig) -> Self {
        Self {
            ln_1: layer_norm(&p / "ln_1", c.n_embd),
            attn: Attention::new(&p / "attn", c),
            ln_2: layer_norm(&p / "ln_2", c.n_embd),
            mlp: Mlp::new(&p / "mlp", c),
        }
    }

    /// Applies the block to new tokens, extending the cache.
    pub fn forward(&self, x: &Tensor, past: Option<&LayerCache>, bias: &Tensor, train: bool) -> (Tensor, LayerCache) {
        let (a, cache) = self.attn.forward(&self.ln_1.forward(x), past, bias, train);
        let x = x + a;
        let y = &x + self.mlp.forward(&self.ln_2.forward(&x), train);
        (y, cache)
    }
}

/// The stack of blocks and the final LayerNorm (HF `GPT2Model` without `wte`/`wpe`).
#[derive(Debug)]
pub struct Gpt2 {
    blocks: Vec<Block>,
    ln_f: nn::LayerNorm,
}

impl Gpt2 {
    /// Declares the transformer under `p` (conventionally `transformer`).
    pub fn new(p: nn::Path, c: &PolicyConfig) -> Self {
        Self {
            blocks: (0..c.n_layer).map(|i| Block::new(&p / "h" / i, c)).collect(),
            ln_f: layer_norm(&p / "ln_f", c.n_embd),
        }
    }

    /// Number of blocks.
    pub fn depth(&self) -> usize {
        self.blocks.len()
    }

    /// Runs new tokens `[B, N, H]` through every block given per-layer caches (empty for
    /// a fresh sequence); returns the final-normed outputs and the extended caches.
    pub fn forward(&self, x: &Tensor, past: &[LayerCache], bias: &Tensor, train: bool) -> (Tensor, Vec<LayerCache>) {
        let mut h = x.shallow_clone();
        let mut caches = Vec::with_capacity(self.blocks.len());
        for (i, block) in self.blocks.iter().enumerate() {
            let (y, cache) = block.forward(&h, past.get(i), bias, train);
            h = y;
            caches.push(cache);
        }
        (self.ln_f.forward(&h), caches)
    }
}
