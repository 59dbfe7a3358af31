//! The VLN-GPT policy (seed paper): a GPT-2 decoder over Decision-Transformer tokens
//! `(R_t, s_t, a_t)` per time step, with a timestep embedding added to all three, a
//! LayerNorm on the stacked embeddings and no position embedding; the action is predicted
//! at the state token by f_SAP over the navigable candidates plus STOP.
//!
//! State: each of the 36 views is fused with the instruction, `s_{t,i} = x ⊙ o^E_{t,i}`
//! (`x` linearly projected to the view width when the widths differ), and concatenated
//! with its angle features relative to the agent. The observation embedding `o^E` is by
//! default a linear layer over the view feature and its angle features together, as HAMT
//! embeds an observation, so the instruction can gate direction as well as content
//! ([`ObservationEmbedding`]). The 36 fused views are pooled into the
//! state token by concatenating an attention pool (softmax of a learned score per view) and
//! the mean: the attention pool lets the instruction pick out the views that matter, the
//! mean keeps the whole panorama's context; a single linear layer then maps them to the
//! model width. Candidates are fused the same way (their view's feature with their own
//! angle features); STOP is a learned fused vector. f_SAP is HAMT's two-layer head
//! (Linear, ReLU, LayerNorm, Dropout, Linear) applied to `h_t ⊙ W c_i`.
//!
//! Tensor names (exported as they are): `transformer.*` (HF GPT-2), `text_proj`,
//! `obs_embed`, `view_pool`, `embed_state`, `embed_action`, `embed_return`, `embed_timestep`, `embed_ln`,
//! `stop_feature`, `cand_proj`, `sap_head.{fc1,ln,fc2}`; with the opt-in clause attention
//! also `clause_attention.{query,key,value,cand_proj,stop_proj}`, with the opt-in clause
//! match `clause_match.{state,cand}`.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::config::{ObservationEmbedding, PolicyConfig};
use super::gpt2::{Gpt2, LayerCache};

/// Additive mask value for disallowed attention and candidates (finite, so fully masked
/// rows stay free of NaNs).
pub const MASKED: f64 = -1e9;

/// A batch of step sequences, left-padded to `T` steps and `C` candidates.
#[derive(Debug)]
pub struct SequenceBatch {
    /// Instruction embeddings `[B, Dt]`.
    pub text: Tensor,
    /// View features `[B, T, 36, V]`.
    pub views: Tensor,
    /// View angle features relative to the agent `[B, T, 36, A]`.
    pub view_angles: Tensor,
    /// Candidate view features `[B, T, C, V]`.
    pub cand_feats: Tensor,
    /// Candidate angle features `[B, T, C, A]`.
    pub cand_angles: Tensor,
    /// Valid choices `[B, T, C + 1]` (bool; index 0 is STOP).
    pub cand_mask: Tensor,
    /// Actions taken `[B, T]` (int64; 0 = STOP, i + 1 = candidate i).
    pub actions: Tensor,
    /// Returns-to-go `[B, T]` (float).
    pub returns: Tensor,
    /// Timesteps `[B, T]` (int64).
    pub timesteps: Tensor,
    /// Real (not padding) steps `[B, T]` (bool).
    pub step_mask: Tensor,
}

impl SequenceBatch {
    /// Steps `start..start + len` of every row (views of the same tensors), e.g. one step
    /// for incremental decoding.
    pub fn steps(&self, start: i64, len: i64) -> Self {
        let cut = |x: &Tensor| x.narrow(1, start, len);
        Self {
            text: self.text.shallow_clone(),
            views: cut(&self.views),
            view_angles: cut(&self.view_angles),
            cand_feats: cut(&self.cand_feats),
            cand_angles: cut(&self.cand_angles),
            cand_mask: cut(&self.cand_mask),
            actions: cut(&self.actions),
            returns: cut(&self.returns),
            timesteps: cut(&self.timesteps),
            step_mask: cut(&self.step_mask),
        }
    }

    /// The same steps conditioned on `target` at every real step (0 at padding, as
    /// [`crate::observation::collate`] leaves it): the batch a fixed target return sees.
    pub fn conditioned_on(&self, target: f32) -> Self {
        Self {
            text: self.text.shallow_clone(),
            views: self.views.shallow_clone(),
            view_angles: self.view_angles.shallow_clone(),
            cand_feats: self.cand_feats.shallow_clone(),
            cand_angles: self.cand_angles.shallow_clone(),
            cand_mask: self.cand_mask.shallow_clone(),
            actions: self.actions.shallow_clone(),
            returns: self.step_mask.to_kind(Kind::Float) * f64::from(target),
            timesteps: self.timesteps.shallow_clone(),
            step_mask: self.step_mask.shallow_clone(),
        }
    }
}

/// HAMT's action head.
#[derive(Debug)]
struct SapHead {
    fc1: nn::Linear,
    ln: nn::LayerNorm,
    fc2: nn::Linear,
    dropout: f64,
}

impl SapHead {
    fn new(p: nn::Path, h: i64, dropout: f64) -> Self {
        Self {
            fc1: nn::linear(&p / "fc1", h, h, Default::default()),
            ln: nn::layer_norm(&p / "ln", vec![h], Default::default()),
            fc2: nn::linear(&p / "fc2", h, 1, Default::default()),
            dropout,
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        self.fc2.forward(&self.ln.forward(&self.fc1.forward(x).relu()).dropout(self.dropout, train)).squeeze_dim(-1)
    }
}

/// Beyond the paper (opt-in, [`PolicyConfig::clause_attention`]): each step's state output
/// attends over the instruction's clause vectors; the attended vector `x_t` gates the
/// candidates' observation embeddings as `x` does (`x_t ⊙ o^E ⊕ angle`), projected to the
/// transformer's width and added to the candidates f_SAP scores, so the step can match the
/// part of the instruction it is at against what each candidate shows. STOP gets a
/// projection of `x_t` itself. Clause slots that are all zeros (missing clauses) are masked.
#[derive(Debug)]
pub struct ClauseAttention {
    clauses: i64,
    query: nn::Linear,
    key: nn::Linear,
    value: nn::Linear,
    cand_proj: nn::Linear,
    stop_proj: nn::Linear,
}

impl ClauseAttention {
    fn new(p: nn::Path, config: &PolicyConfig) -> Self {
        let (h, v, vin) = (config.n_embd, config.view_dim, config.view_in());
        let width = config.text_dim / config.clause_attention;
        Self {
            clauses: config.clause_attention,
            query: nn::linear(&p / "query", h, h, Default::default()),
            key: nn::linear(&p / "key", width, h, Default::default()),
            value: nn::linear(&p / "value", width, v, Default::default()),
            cand_proj: nn::linear(&p / "cand_proj", vin, h, Default::default()),
            stop_proj: nn::linear(&p / "stop_proj", v, h, Default::default()),
        }
    }

    /// What the attended clauses add to each candidate `[B, T, C + 1, H]` (STOP first), from
    /// state outputs `[B, T, H]`, the instruction embeddings `[B, text_dim]`, the candidates'
    /// observation embeddings `[B, T, C, V]` and angles `[B, T, C, A]`; `keep` is the
    /// training's feature-dropout mask of the instruction gate `[B, 1, 1, V]`.
    fn forward(
        &self,
        state_out: &Tensor,
        text: &Tensor,
        observed: &Tensor,
        angles: &Tensor,
        keep: Option<&Tensor>,
    ) -> Tensor {
        let size = state_out.size();
        let (b, t, h) = (size[0], size[1], size[2]);
        let clauses = text.view([b, self.clauses, -1]);
        let present = clauses.abs().sum_dim_intlist(-1, false, Kind::Float).gt(0.0);
        let scores =
            self.query.forward(state_out).matmul(&self.key.forward(&clauses).transpose(1, 2)) / (h as f64).sqrt();
        let weights = scores.masked_fill(&present.logical_not().unsqueeze(1), MASKED).softmax(-1, Kind::Float);
        let x_t = weights.matmul(&self.value.forward(&clauses)).view([b, t, 1, -1]);
        let x_t = match keep {
            Some(keep) => x_t * keep,
            None => x_t,
        };
        let cands = self.cand_proj.forward(&Tensor::cat(&[&x_t * observed, angles.shallow_clone()], -1));
        let stop = self.stop_proj.forward(&x_t);
        Tensor::cat(&[stop, cands], 2)
    }
}

/// Beyond the paper (opt-in, [`PolicyConfig::clause_match`]): where the view features are
/// text vectors in the instruction encoder's space (object names, captions), the cosine of
/// every clause vector with every view and candidate feature, a match that needs no
/// learning to carry over to unseen houses. Each candidate's `K` cosines, and the same less
/// their mean over the step's valid candidates (which candidate matches a clause best), are
/// projected to the model width and added to its projection `W c_i` (STOP gets nothing);
/// the maximum and mean over the 36 views of each clause's cosine are projected and added
/// to the state token (which clauses the panorama matches: how far along the instruction
/// the agent is). Missing clauses (all zeros) and views without a feature give 0.
#[derive(Debug)]
pub struct ClauseMatch {
    clauses: i64,
    state: nn::Linear,
    cand: nn::Linear,
}

impl ClauseMatch {
    fn new(p: nn::Path, config: &PolicyConfig) -> Self {
        let (k, h) = (config.clause_match, config.n_embd);
        Self {
            clauses: k,
            state: nn::linear(&p / "state", 2 * k, h, Default::default()),
            cand: nn::linear(&p / "cand", 2 * k, h, Default::default()),
        }
    }

    /// What the views `[B, T, 36, V]` add to the state tokens `[B, T, H]`.
    fn state(&self, views: &Tensor, text: &Tensor) -> Tensor {
        let c = clause_cosines(views, text, self.clauses);
        let (max, _) = c.max_dim(2, false);
        self.state.forward(&Tensor::cat(&[max, c.mean_dim(2, false, Kind::Float)], -1))
    }

    /// What the candidates `[B, T, C, V]` (valid where `cand_mask` `[B, T, C + 1]`, STOP
    /// first, says so) add to their projections `[B, T, C + 1, H]`.
    fn candidates(&self, cand_feats: &Tensor, cand_mask: &Tensor, text: &Tensor) -> Tensor {
        let c = clause_cosines(cand_feats, text, self.clauses);
        let n = cand_feats.size()[2];
        let valid = cand_mask.narrow(-1, 1, n).unsqueeze(-1).to_kind(Kind::Float);
        let count = valid.sum_dim_intlist(2, true, Kind::Float).clamp_min(1.0);
        let mean = (&c * &valid).sum_dim_intlist(2, true, Kind::Float) / count;
        let relative = (&c - mean) * &valid;
        let cands = self.cand.forward(&Tensor::cat(&[c, relative], -1));
        let size = cands.size();
        let stop = Tensor::zeros([size[0], size[1], 1, size[3]], (Kind::Float, cands.device()));
        Tensor::cat(&[stop, cands], 2)
    }
}

/// Cosines `[B, T, N, K]` of features `[B, T, N, V]` with the `clauses` clause vectors of
/// the instruction embeddings `text` `[B, K × V]` (0 where either is all zeros).
pub fn clause_cosines(feats: &Tensor, text: &Tensor, clauses: i64) -> Tensor {
    let b = text.size()[0];
    let clauses = unit(&text.reshape([b, clauses, -1]));
    unit(feats).matmul(&clauses.transpose(1, 2).unsqueeze(1))
}

/// Rows of `x` scaled to unit length along the last axis (zero rows stay zero).
fn unit(x: &Tensor) -> Tensor {
    x / x.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-6)
}

/// The policy network.
#[derive(Debug)]
pub struct VlnGpt {
    config: PolicyConfig,
    text_proj: Option<nn::Linear>,
    obs_embed: Option<nn::Linear>,
    view_pool: nn::Linear,
    embed_state: nn::Linear,
    embed_action: nn::Linear,
    embed_return: nn::Linear,
    embed_timestep: nn::Embedding,
    embed_ln: nn::LayerNorm,
    stop_feature: Tensor,
    cand_proj: nn::Linear,
    sap_head: SapHead,
    clause_attention: Option<ClauseAttention>,
    clause_match: Option<ClauseMatch>,
    progress_head: Option<nn::Linear>,
    transformer: Gpt2,
}

/// Per-step token embeddings and candidate embeddings.
#[derive(Debug)]
pub struct StepEmbeddings {
    /// Return tokens `[B, T, H]`.
    pub returns: Tensor,
    /// State tokens `[B, T, H]`.
    pub states: Tensor,
    /// Action tokens `[B, T, H]` (of the actions in the batch).
    pub actions: Tensor,
    /// Projected candidates `[B, T, C + 1, H]` (STOP first).
    pub candidates: Tensor,
    /// Fused candidates `[B, T, C + 1, V + A]`, for embedding an action chosen later.
    pub fused_candidates: Tensor,
    /// With [`PolicyConfig::clause_attention`]: the candidates' observation embeddings
    /// `[B, T, C, V]`, their angles `[B, T, C, A]` and the feature-dropout mask of the
    /// instruction gate, if any, which the attended clauses gate when scoring.
    pub observed_candidates: Option<(Tensor, Tensor, Option<Tensor>)>,
}

impl VlnGpt {
    /// Declares the model's variables under `p`.
    pub fn new(p: &nn::Path, config: &PolicyConfig) -> Self {
        let h = config.n_embd;
        let vin = config.view_in();
        let text_proj = (config.text_dim != config.view_dim)
            .then(|| nn::linear(p / "text_proj", config.text_dim, config.view_dim, Default::default()));
        let obs_embed = (config.observation_embedding == ObservationEmbedding::FeatureAngle)
            .then(|| nn::linear(p / "obs_embed", vin, config.view_dim, Default::default()));
        Self {
            config: config.clone(),
            text_proj,
            obs_embed,
            view_pool: nn::linear(p / "view_pool", vin, 1, Default::default()),
            embed_state: nn::linear(p / "embed_state", 2 * vin, h, Default::default()),
            embed_action: nn::linear(p / "embed_action", vin, h, Default::default()),
            embed_return: nn::linear(p / "embed_return", 1, h, Default::default()),
            embed_timestep: nn::embedding(p / "embed_timestep", config.max_timestep, h, Default::default()),
            embed_ln: nn::layer_norm(p / "embed_ln", vec![h], Default::default()),
            stop_feature: p.var("stop_feature", &[vin], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            cand_proj: nn::linear(p / "cand_proj", vin, h, Default::default()),
            sap_head: SapHead::new(p / "sap_head", h, config.dropout),
            clause_attention: (config.clause_attention > 0)
                .then(|| ClauseAttention::new(p / "clause_attention", config)),
            clause_match: (config.clause_match > 0).then(|| ClauseMatch::new(p / "clause_match", config)),
            progress_head: config.progress_head.then(|| nn::linear(p / "progress_head", h, 1, Default::default())),
            transformer: Gpt2::new(p / "transformer", config),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// Number of transformer blocks.
    pub fn depth(&self) -> usize {
        self.transformer.depth()
    }

    fn text_vector(&self, text: &Tensor) -> Tensor {
        match &self.text_proj {
            Some(proj) => proj.forward(text),
            None => text.shallow_clone(),
        }
    }

    /// The observation embedding `o^E` `[.., V]` of view features `[.., V]` with their
    /// angle features `[.., A]`.
    fn observe(&self, feats: &Tensor, angles: &Tensor) -> Tensor {
        match &self.obs_embed {
            Some(embed) => embed.forward(&Tensor::cat(&[feats, angles], -1)),
            None => feats.shallow_clone(),
        }
    }

    /// Embeds steps `[B, T, ...]` (the action tokens of the batch's actions included).
    pub fn embed_steps(&self, batch: &SequenceBatch) -> StepEmbeddings {
        self.embed_steps_with(batch, false)
    }

    /// [`VlnGpt::embed_steps`]; in training with [`PolicyConfig::feature_dropout`], the
    /// instruction-gated features of each window lose the same channels in every view and
    /// candidate.
    fn embed_steps_with(&self, batch: &SequenceBatch, train: bool) -> StepEmbeddings {
        let size = batch.views.size();
        let (b, t) = (size[0], size[1]);
        let x = self.text_vector(&batch.text).view([b, 1, 1, -1]);
        let p = self.config.feature_dropout;
        let keep = (train && p > 0.0)
            .then(|| Tensor::empty(x.size(), (Kind::Float, x.device())).bernoulli_float_(1.0 - p) / (1.0 - p));
        let x = match &keep {
            Some(keep) => x * keep,
            None => x,
        };
        // panorama: x ⊙ o^E_i ⊕ angle_i, pooled by attention and mean
        let views = self.observe(&batch.views, &batch.view_angles);
        let fused = Tensor::cat(&[&x * views, batch.view_angles.shallow_clone()], -1);
        let weights = self.view_pool.forward(&fused).softmax(2, Kind::Float);
        let attended = (&fused * weights).sum_dim_intlist(2, false, Kind::Float);
        let mean = fused.mean_dim(2, false, Kind::Float);
        let state_in = Tensor::cat(&[attended, mean], -1);
        // candidates: STOP first
        let observed = self.observe(&batch.cand_feats, &batch.cand_angles);
        let cands = Tensor::cat(&[&x * &observed, batch.cand_angles.shallow_clone()], -1);
        let observed_candidates =
            self.clause_attention.as_ref().map(|_| (observed, batch.cand_angles.shallow_clone(), keep));
        let vin = self.config.view_in();
        let stop = self.stop_feature.view([1, 1, 1, vin]).expand([b, t, 1, vin], false);
        let fused_candidates = Tensor::cat(&[stop, cands], 2);
        let mut candidates = self.cand_proj.forward(&fused_candidates);
        let chosen = fused_candidates
            .gather(2, &batch.actions.view([b, t, 1, 1]).expand([b, t, 1, vin], false), false)
            .squeeze_dim(2);
        let time = self.embed_timestep.forward(&batch.timesteps.clamp(0, self.config.max_timestep - 1));
        let returns = self.embed_return.forward(&(batch.returns.unsqueeze(-1) / self.config.return_scale)) + &time;
        let mut states = self.embed_state.forward(&state_in) + &time;
        if let Some(matcher) = &self.clause_match {
            states += matcher.state(&batch.views, &batch.text);
            candidates += matcher.candidates(&batch.cand_feats, &batch.cand_mask, &batch.text);
        }
        let actions = self.embed_action.forward(&chosen) + &time;
        StepEmbeddings { returns, states, actions, candidates, fused_candidates, observed_candidates }
    }

    /// The action token of a fused candidate `[B, V + A]` taken at `timesteps` `[B]`.
    pub fn embed_action_token(&self, fused: &Tensor, timesteps: &Tensor) -> Tensor {
        let time = self.embed_timestep.forward(&timesteps.clamp(0, self.config.max_timestep - 1));
        self.embed_action.forward(fused) + time
    }

    /// Interleaves `(R, s, a)` tokens `[B, 3T, H]`, LayerNorm and dropout applied.
    pub fn interleave(&self, e: &StepEmbeddings, train: bool) -> Tensor {
        let size = e.states.size();
        let (b, t, h) = (size[0], size[1], size[2]);
        let stacked = Tensor::stack(&[&e.returns, &e.states, &e.actions], 2).view([b, 3 * t, h]);
        self.token_norm(&stacked, train)
    }

    /// LayerNorm and dropout of stacked token embeddings.
    pub fn token_norm(&self, tokens: &Tensor, train: bool) -> Tensor {
        self.embed_ln.forward(tokens).dropout(self.config.dropout, train)
    }

    /// Runs token embeddings through the transformer with caches and an additive mask.
    pub fn transform(
        &self,
        tokens: &Tensor,
        past: &[LayerCache],
        bias: &Tensor,
        train: bool,
    ) -> (Tensor, Vec<LayerCache>) {
        self.transformer.forward(tokens, past, bias, train)
    }

    /// Candidate logits `[B, T, C + 1]` from state outputs `[B, T, H]` and the steps'
    /// embeddings `e` (their candidates; with [`PolicyConfig::clause_attention`] also what
    /// the attended clauses add, from the instruction embeddings `text` `[B, text_dim]`),
    /// masked by `mask` `[B, T, C + 1]`.
    pub fn action_logits(
        &self,
        state_out: &Tensor,
        e: &StepEmbeddings,
        text: &Tensor,
        mask: &Tensor,
        train: bool,
    ) -> Tensor {
        let candidates = match (&self.clause_attention, &e.observed_candidates) {
            (Some(attention), Some((observed, angles, keep))) => {
                &e.candidates + attention.forward(state_out, text, observed, angles, keep.as_ref())
            }
            (None, _) => e.candidates.shallow_clone(),
            (Some(_), None) => {
                unreachable!("embed_steps keeps the candidates' observation embeddings for clause attention")
            }
        };
        let scores = self.sap_head.forward(&(state_out.unsqueeze(-2) * candidates), train);
        scores.masked_fill(&mask.logical_not(), MASKED)
    }

    /// Full-sequence forward: candidate logits at every state token, `[B, T, C + 1]`.
    pub fn forward(&self, batch: &SequenceBatch, train: bool) -> Tensor {
        self.forward_with_states(batch, train).0
    }

    /// [`VlnGpt::forward`] with the state outputs `[B, T, H]` the logits were scored from.
    pub fn forward_with_states(&self, batch: &SequenceBatch, train: bool) -> (Tensor, Tensor) {
        let e = self.embed_steps_with(batch, train);
        let tokens = self.interleave(&e, train);
        let size = e.states.size();
        let (b, t, h) = (size[0], size[1], size[2]);
        let valid = batch.step_mask.unsqueeze(-1).expand([b, t, 3], false).reshape([b, 3 * t]);
        let bias = causal_bias(&valid, 3 * t);
        let (out, _) = self.transform(&tokens, &[], &bias, train);
        let state_out = out.view([b, t, 3, h]).select(2, 1);
        let logits = self.action_logits(&state_out, &e, &batch.text, &batch.cand_mask, train);
        (logits, state_out)
    }

    /// With [`PolicyConfig::progress_head`]: the predicted progress `[B, T]` in (0, 1) of
    /// state outputs `[B, T, H]` (how much of the way from the start to the goal is done),
    /// a training signal that no action score reads.
    pub fn progress(&self, state_out: &Tensor) -> Option<Tensor> {
        self.progress_head.as_ref().map(|head| head.forward(state_out).squeeze_dim(-1).sigmoid())
    }
}

/// Additive attention mask `[B, 1, N, N]` for `N` tokens: causal, keys restricted to
/// `valid` `[B, N]` (bool).
pub fn causal_bias(valid: &Tensor, n: i64) -> Tensor {
    let device = valid.device();
    let causal = Tensor::ones([n, n], (Kind::Bool, device)).tril(0);
    let allowed = causal.unsqueeze(0).logical_and(&valid.unsqueeze(1));
    Tensor::zeros(allowed.size(), (Kind::Float, device)).masked_fill(&allowed.logical_not(), MASKED).unsqueeze(1)
}
