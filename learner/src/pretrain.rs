//! Offline Sequence-Action-Prediction pre-training (the seed paper's first stage):
//! expert trajectories from the shortest-path teacher on the train split, each step
//! conditioned on the episode's outcome return (`vlngpt_common::returns`), windows of K
//! steps from the episode's start (so training sees the history evaluation sees),
//! cross-entropy of the expert action at every state token, AdamW with warm-up, weight
//! decay and gradient clipping.
//!
//! Reported during training: SAP accuracy (teacher-forced action accuracy, the paper's
//! pre-training metric) on val_seen and val_unseen; at the end, greedy rollouts with the
//! official metrics.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vlngpt_common::dataset::NavData;
use vlngpt_common::features::FeatureStore;
use vlngpt_common::metrics::Summary;
use vlngpt_common::progress::progress_bar;
use vlngpt_common::r2r::NavEpisode;
use vlngpt_common::sim::SimConfig;
use vlngpt_policy::config::PolicyConfig;
use vlngpt_policy::model::{SequenceBatch, VlnGpt};
use vlngpt_policy::observation::{collate, expert_trajectory, noisy_expert_rollout, Trajectory, Window};
use vlngpt_policy::rollout::{rollout, RolloutConfig, RolloutResult};

use crate::checkpoint::{self, CheckpointState, PretrainState, RunIdentity, CHECKPOINT_VERSION};
use crate::error::{Error, Result};
use crate::optim::{learning_rate, AdamW};

pub use crate::identity::{data_identity, feature_identity, features_match, split_identity};
pub use crate::pretrain_config::{PerturbedLabels, PretrainConfig, WindowStart};

/// An expert trajectory with its returns-to-go.
#[derive(Debug, Clone)]
struct Demo {
    trajectory: Trajectory,
    returns: Vec<f32>,
    /// What each step is trained to predict when it is not the action taken (the teacher's
    /// action on a noisy rollout, [`PerturbedLabels::Teacher`]).
    labels: Option<Vec<i64>>,
}

fn demos(episodes: &[Arc<NavEpisode>], sim: SimConfig) -> Result<Vec<Demo>> {
    episodes
        .iter()
        .map(|e| {
            let trajectory = expert_trajectory(e, sim)?;
            let returns = trajectory.returns_to_go();
            Ok(Demo { trajectory, returns, labels: None })
        })
        .collect()
}

/// One training run (fresh or resumed).
pub struct Pretrainer {
    /// Training settings.
    pub config: PretrainConfig,
    /// Policy shape.
    pub policy: PolicyConfig,
    /// Simulator settings of the teacher and the rollouts (recorded in the checkpoint).
    pub sim: SimConfig,
    vs: VarStore,
    model: VlnGpt,
    optimizer: AdamW,
    rng: Pcg64Mcg,
    identity: RunIdentity,
    train: Vec<Demo>,
    perturbed: Vec<Demo>,
    val: BTreeMap<String, (Vec<Arc<NavEpisode>>, Vec<Demo>)>,
    texts: HashMap<String, Vec<f32>>,
    features: Arc<FeatureStore>,
    device: Device,
    /// Return that evaluation rollouts are conditioned on (the best outcome return of the
    /// train demonstrations, see `vlngpt_common::returns`).
    pub target_return: f32,
    /// Checkpoints kept in the run directory besides the best one (the newest this many, at
    /// least 1; [`checkpoint::DEFAULT_KEPT_CHECKPOINTS`] unless set). Not a training setting:
    /// not saved, so a resumed run takes the one it is given.
    pub keep_checkpoints: usize,
}

impl std::fmt::Debug for Pretrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pretrainer").field("config", &self.config).field("step", &self.optimizer.step).finish()
    }
}

/// Evaluation figures at one step.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Optimizer step.
    pub step: i64,
    /// SAP accuracy (percent) per split.
    pub sap_accuracy: BTreeMap<String, f64>,
    /// Greedy-rollout metrics per split (when rollouts were run).
    pub rollouts: BTreeMap<String, Summary>,
    /// SAP accuracy by kind of expert action and step index, per split.
    #[serde(default)]
    pub breakdown: BTreeMap<String, SapBreakdown>,
}

impl Pretrainer {
    /// A fresh run. `texts` holds the instruction embedding of every episode used; `sim`
    /// the simulator settings of its teacher and rollouts.
    pub fn new(
        data: &NavData,
        texts: HashMap<String, Vec<f32>>,
        encoder_identity: &str,
        config: PretrainConfig,
        sim: SimConfig,
        device: Device,
    ) -> Result<Self> {
        let features = data.features.clone().ok_or_else(|| {
            Error::Config(
                "the data source has no view features (pass --features FILE, e.g. one made by `vlngpt features build`)"
                    .into(),
            )
        })?;
        let text_dim =
            texts.values().next().map(Vec::len).ok_or_else(|| Error::Config("no instruction embeddings".into()))?;
        let mut policy = PolicyConfig::preset(config.preset, text_dim as i64, features.dim() as i64);
        policy.context_steps = config.context_steps;
        if let Some(dropout) = config.dropout {
            policy.dropout = dropout;
        }
        if let Some(p) = config.feature_dropout {
            policy.feature_dropout = p;
        }
        if let Some(o) = config.observation_embedding {
            policy.observation_embedding = o;
        }
        policy.clause_attention = config.clause_attention as i64;
        if config.clause_attention > 0 {
            encoder_clauses("clause_attention", config.clause_attention, encoder_identity)?;
        }
        check_progress_weight(config.progress_weight)?;
        policy.progress_head = config.progress_weight > 0.0;
        policy.clause_match = config.clause_match as i64;
        if config.clause_match > 0 {
            check_clause_match(config.clause_match, encoder_identity, &feature_identity(&features))?;
        }
        policy.validate()?;
        let identity = RunIdentity {
            data: data_identity(data),
            features: feature_identity(&features),
            encoder: encoder_identity.to_string(),
        };
        tch::manual_seed(config.seed as i64);
        let vs = VarStore::new(device);
        let model = VlnGpt::new(&vs.root(), &policy);
        if let Some(path) = &config.init_gpt2 {
            let copied = vlngpt_policy::hf_init::load_gpt2_blocks(&vs, path)?;
            tracing::info!(path = %path.display(), tensors = copied, "transformer initialised from GPT-2");
        }
        let optimizer = AdamW::new(&vs, config.weight_decay).with_weight_average(config.weight_average);
        let train_episodes = data.episodes("train")?;
        let train = demos(&train_episodes, sim)?;
        if train.is_empty() {
            return Err(Error::Config("the train split is empty".into()));
        }
        if !(0.0..=1.0).contains(&config.perturbed_fraction) || !(0.0..=1.0).contains(&config.perturb_noise) {
            return Err(Error::Config("perturbed_fraction and perturb_noise must be in [0, 1]".into()));
        }
        if !(0.0..1.0).contains(&config.weight_average) {
            return Err(Error::Config(format!("weight_average must be in [0, 1), not {}", config.weight_average)));
        }
        check_first_step_weight(config.first_step_weight)?;
        if !(0.0..1.0).contains(&config.label_smoothing) {
            return Err(Error::Config(format!("label_smoothing must be in [0, 1), not {}", config.label_smoothing)));
        }
        if !(config.weight_decay >= 0.0 && config.weight_decay.is_finite()) {
            return Err(Error::Config(format!(
                "weight_decay must be finite and at least 0, not {}",
                config.weight_decay
            )));
        }
        if config.perturbed_labels == PerturbedLabels::Teacher
            && config.perturbed_relabel != PretrainConfig::for_preset(config.preset).perturbed_relabel
        {
            return Err(Error::Config(format!(
                "perturbed_relabel {} applies to the taken actions; with perturbed_labels teacher every step is \
                 conditioned on the expert's return (leave perturbed_relabel at its default, spl)",
                config.perturbed_relabel
            )));
        }
        if config.perturbed_rollouts == 0 {
            return Err(Error::Config("perturbed_rollouts must be at least 1, not 0".into()));
        }
        if config.length_groups == 0 {
            return Err(Error::Config("length_groups must be at least 1, not 0".into()));
        }
        let perturbed = if config.perturbed_fraction > 0.0 {
            // `perturbed_rollouts` noisy-teacher rollouts per train episode, from a
            // generator of their own
            let mut rng = Pcg64Mcg::seed_from_u64(config.seed ^ 0x05EE_D0FD_07ED);
            let mut perturbed = Vec::with_capacity(train.len() * config.perturbed_rollouts);
            for (e, expert) in train_episodes.iter().zip(&train) {
                for _ in 0..config.perturbed_rollouts {
                    let (trajectory, teacher) = noisy_expert_rollout(e, sim, config.perturb_noise, &mut rng)?;
                    perturbed.push(match config.perturbed_labels {
                        PerturbedLabels::Taken => {
                            let returns = trajectory.relabelled_returns(config.perturbed_relabel);
                            Demo { trajectory, returns, labels: None }
                        }
                        // the teacher's action leads the shortest way to the goal from
                        // wherever the noise took the rollout: what the expert's own
                        // trajectory achieves, so its return
                        PerturbedLabels::Teacher => {
                            let expert_return = expert.returns.first().copied().unwrap_or(0.0);
                            let returns = vec![expert_return; trajectory.steps.len()];
                            Demo { trajectory, returns, labels: Some(teacher) }
                        }
                    });
                }
            }
            perturbed
        } else {
            Vec::new()
        };
        let mut val = BTreeMap::new();
        for split in ["val_seen", "val_unseen"] {
            if data.splits.contains_key(split) {
                let episodes = data.episodes(split)?;
                let d = demos(&episodes, sim)?;
                val.insert(split.to_string(), (episodes, d));
            }
        }
        // the best outcome in the training data (1 for expert demonstrations)
        let returns: Vec<f32> =
            train.iter().chain(&perturbed).map(|d| d.returns.first().copied().unwrap_or(0.0)).collect();
        let target_return = vlngpt_common::returns::target_from_data(&returns, 1.0);
        Ok(Self {
            rng: Pcg64Mcg::seed_from_u64(config.seed),
            config,
            policy,
            sim,
            vs,
            model,
            optimizer,
            identity,
            train,
            perturbed,
            val,
            texts,
            features: Arc::new(features),
            device,
            target_return,
            keep_checkpoints: checkpoint::DEFAULT_KEPT_CHECKPOINTS,
        })
    }

    /// Resumes from a checkpoint directory, refusing different data, features or encoder.
    pub fn resume(
        dir: &Path,
        data: &NavData,
        texts: HashMap<String, Vec<f32>>,
        encoder_identity: &str,
        device: Device,
    ) -> Result<Self> {
        let (state, pretrain) = resumed_states(dir)?;
        let mut run = Self::new(data, texts, encoder_identity, pretrain.config, state.sim, device)?;
        checkpoint::check_identity(dir, &state.identity, &run.identity)?;
        if state.policy != run.policy {
            return Err(Error::Checkpoint {
                path: dir.to_path_buf(),
                message: "policy configuration differs from the data's widths".into(),
            });
        }
        checkpoint::load_model(dir, &mut run.vs)?;
        checkpoint::load_optimizer(dir, &mut run.optimizer)?;
        run.optimizer.step = state.step;
        run.rng = pretrain.rng;
        Ok(run)
    }

    /// Optimizer steps taken.
    pub fn step(&self) -> i64 {
        self.optimizer.step
    }

    /// The model.
    pub fn model(&self) -> &VlnGpt {
        &self.model
    }

    /// The variables.
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// The noisy-teacher rollouts the perturbed share of the windows is drawn from
    /// (`perturbed_rollouts` per train episode, in episode order).
    pub fn noisy_rollouts(&self) -> impl Iterator<Item = &Trajectory> {
        self.perturbed.iter().map(|d| &d.trajectory)
    }

    /// The run identity.
    pub fn identity(&self) -> &RunIdentity {
        &self.identity
    }

    fn window<'a>(&'a self, demo: &'a Demo, start: usize, len: usize) -> Result<Window<'a>> {
        let episode = &demo.trajectory.episode;
        let text = self
            .texts
            .get(&episode.episode.instr_id)
            .ok_or_else(|| Error::Config(format!("no instruction embedding for {}", episode.episode.instr_id)))?;
        Ok(Window::cut(text, &episode.scene, &episode.episode.scan, &demo.trajectory.steps, &demo.returns, start, len))
    }

    /// Samples a training batch of K-step windows (advancing the run's generator).
    pub fn sample_batch(&mut self) -> Result<SequenceBatch> {
        Ok(self.sample_labelled_batch()?.0)
    }

    /// [`Pretrainer::sample_batch`] with what each step is trained to predict: the actions
    /// taken, except on noisy rollouts labelled by the teacher (`[B, T]`, laid out as the
    /// batch's actions).
    pub fn sample_labelled_batch(&mut self) -> Result<(SequenceBatch, Tensor)> {
        let picks = self.sample_picks();
        self.labelled_batch(&picks)
    }

    /// Draws a batch's windows: (from a noisy rollout, which trajectory, first step).
    fn sample_picks(&mut self) -> Vec<Pick> {
        let k = self.config.context_steps as usize;
        let mut picks = Vec::with_capacity(self.config.batch_size);
        for _ in 0..self.config.batch_size {
            let noisy = !self.perturbed.is_empty() && self.rng.random_bool(self.config.perturbed_fraction);
            let pool = if noisy { &self.perturbed } else { &self.train };
            let d = self.rng.random_range(0..pool.len());
            let start = self.config.windows.pick(pool[d].trajectory.steps.len(), k, &mut self.rng);
            picks.push(Pick { noisy, demo: d, start });
        }
        picks
    }

    fn demo(&self, pick: &Pick) -> &Demo {
        if pick.noisy {
            &self.perturbed[pick.demo]
        } else {
            &self.train[pick.demo]
        }
    }

    /// The collated windows of `picks` with their labels.
    fn labelled_batch(&self, picks: &[Pick]) -> Result<(SequenceBatch, Tensor)> {
        let k = self.config.context_steps as usize;
        let windows = picks.iter().map(|p| self.window(self.demo(p), p.start, k)).collect::<Result<Vec<_>>>()?;
        let batch = collate(&windows, &self.features, &self.policy, self.device)?;
        if picks.iter().all(|p| self.demo(p).labels.is_none()) {
            let labels = batch.actions.shallow_clone();
            return Ok((batch, labels));
        }
        // laid out as `collate` lays out the actions: left-padded to the longest window
        let t = batch.actions.size()[1] as usize;
        let mut labels = vec![0i64; picks.len() * t];
        for (row, (p, w)) in picks.iter().zip(&windows).enumerate() {
            let out = &mut labels[row * t + t - w.steps.len()..(row + 1) * t];
            match &self.demo(p).labels {
                Some(teacher) => out.copy_from_slice(&teacher[p.start..p.start + w.steps.len()]),
                None => out.iter_mut().zip(w.steps).for_each(|(l, s)| *l = s.action),
            }
        }
        let labels = Tensor::from_slice(&labels).view(batch.actions.size().as_slice()).to_device(self.device);
        Ok((batch, labels))
    }

    /// The progress targets `[B, T]` of `picks` ([`progress_targets`]), laid out as
    /// `batch`'s actions: left-padded to the longest window.
    fn progress_batch(&self, picks: &[Pick], batch: &SequenceBatch) -> Tensor {
        let rows: Vec<(&Demo, usize)> = picks.iter().map(|p| (self.demo(p), p.start)).collect();
        self.progress_rows(&rows, batch)
    }

    /// [`Pretrainer::progress_batch`] of the windows from `start` of each `(demo, start)`.
    fn progress_rows(&self, rows: &[(&Demo, usize)], batch: &SequenceBatch) -> Tensor {
        let t = batch.actions.size()[1] as usize;
        let mut targets = vec![0f32; rows.len() * t];
        for (row, (d, start)) in rows.iter().enumerate() {
            let len = self.steps_from(d, *start);
            let all = progress_targets(&d.trajectory);
            targets[row * t + t - len..(row + 1) * t].copy_from_slice(&all[*start..*start + len]);
        }
        Tensor::from_slice(&targets).view(batch.actions.size().as_slice()).to_device(self.device)
    }

    /// Real steps of a pick's window (as [`Window::cut`] cuts it).
    fn window_len(&self, pick: &Pick) -> usize {
        self.steps_from(self.demo(pick), pick.start)
    }

    /// Real steps of the window from `start` of `demo`.
    fn steps_from(&self, demo: &Demo, start: usize) -> usize {
        demo.trajectory.steps.len().saturating_sub(start).min(self.config.context_steps as usize)
    }

    /// One optimizer step on a sampled batch; returns the loss.
    ///
    /// With `length_groups` above 1 the batch goes through the model in up to that many
    /// parts of similar window lengths, each weighted by its share of the batch's steps:
    /// the same loss (the mean over every real step of the batch) and gradient, less
    /// padding (exactly so without dropout; with it, its draws fall elsewhere).
    pub fn train_step(&mut self) -> Result<f64> {
        let picks = self.sample_picks();
        let sized = picks.into_iter().map(|p| (self.window_len(&p), p)).collect();
        let groups = group_by_length(sized, self.config.length_groups);
        let parts = groups.iter().map(|g| self.labelled_batch(g)).collect::<Result<Vec<_>>>()?;
        // each part's share of the batch's real steps, counted on the host
        let steps: Vec<f64> =
            groups.iter().map(|g| g.iter().map(|p| self.window_len(p)).sum::<usize>() as f64).collect();
        let total = steps.iter().sum::<f64>().max(1.0);
        tch::manual_seed((self.config.seed as i64).wrapping_mul(1_000_003).wrapping_add(self.optimizer.step));
        self.optimizer.zero_grad();
        let mut loss_value = 0.0;
        for ((group, (batch, labels)), n) in groups.iter().zip(&parts).zip(&steps) {
            let (logits, state_out) = self.model.forward_with_states(batch, true);
            let weights = (self.config.first_step_weight != 1.0)
                .then(|| first_step_weights(&batch.timesteps, self.config.first_step_weight));
            let loss = smoothed_cross_entropy(
                &logits,
                labels,
                &batch.cand_mask,
                &batch.step_mask,
                self.config.label_smoothing,
                weights.as_ref(),
            );
            let loss = match self.model.progress(&state_out) {
                Some(predicted) => {
                    let targets = self.progress_batch(group, batch);
                    loss + progress_loss(&predicted, &targets, &batch.step_mask) * self.config.progress_weight
                }
                None => loss,
            } * (n / total);
            loss.backward();
            loss_value += loss.double_value(&[]);
        }
        self.optimizer.clip_grad_norm(self.config.grad_clip);
        let lr = learning_rate(self.optimizer.step, self.config.lr, self.config.warmup, self.config.iterations);
        self.optimizer.step(lr);
        if self.optimizer.step == self.config.iterations {
            // the policy the run ends with (evaluated, saved, fine-tuned) is the average
            self.optimizer.use_weight_average();
        }
        Ok(loss_value)
    }

    /// Teacher-forced action accuracy (percent) on a validation split, or on the first
    /// [`TRAIN_ACCURACY_EPISODES`] train episodes for `"train"`.
    pub fn sap_accuracy(&self, split: &str) -> Result<f64> {
        Ok(self.sap_breakdown(split)?.map_or(f64::NAN, |b| b.all))
    }

    /// Teacher-forced accuracy split by kind of expert action and by step index (`None`
    /// for a split the run does not have).
    pub fn sap_breakdown(&self, split: &str) -> Result<Option<SapBreakdown>> {
        Ok(self.teacher_forced(split)?.map(|(b, _)| b))
    }

    /// One teacher-forced pass over a split's expert steps ([`Pretrainer::eval_demos`]): the
    /// SAP breakdown and, with a progress head, the mean squared error of its predictions
    /// against [`progress_targets`] (`None` for a split the run does not have).
    fn teacher_forced(&self, split: &str) -> Result<Option<(SapBreakdown, Option<f64>)>> {
        let Some(demos) = self.eval_demos(split) else { return Ok(None) };
        let k = self.config.context_steps as usize;
        let mut counts = SapCounts::default();
        let (mut squared, mut steps) = (0.0, 0.0);
        for chunk in demos.chunks(128) {
            let windows = chunk.iter().map(|d| self.window(d, 0, k)).collect::<Result<Vec<_>>>()?;
            let batch = collate(&windows, &self.features, &self.policy, self.device)?;
            let (logits, states) = tch::no_grad(|| self.model.forward_with_states(&batch, false));
            if let Some(predicted) = tch::no_grad(|| self.model.progress(&states)) {
                let targets = self.progress_rows(&chunk.iter().map(|d| (d, 0)).collect::<Vec<_>>(), &batch);
                let n = batch.step_mask.to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
                squared += progress_loss(&predicted, &targets, &batch.step_mask).double_value(&[]) * n;
                steps += n;
            }
            let predicted = Vec::<i64>::try_from(logits.argmax(-1, false).flatten(0, -1))?;
            let actions = Vec::<i64>::try_from(batch.actions.flatten(0, -1))?;
            let real = Vec::<bool>::try_from(batch.step_mask.flatten(0, -1))?;
            let t = batch.actions.size()[1] as usize;
            for (row, w) in windows.iter().enumerate() {
                let pad = t - w.steps.len();
                for step in 0..w.steps.len() {
                    let i = row * t + pad + step;
                    if real[i] {
                        counts.add(step, actions[i] == 0, predicted[i] == actions[i]);
                    }
                }
            }
        }
        let progress = self.policy.progress_head.then(|| squared / steps.max(1.0));
        Ok(Some((counts.finish(), progress)))
    }

    /// The expert demonstrations teacher-forced metrics are measured on: a validation split's,
    /// or the first [`TRAIN_ACCURACY_EPISODES`] train episodes' for `"train"`.
    fn eval_demos(&self, split: &str) -> Option<&[Demo]> {
        if split == "train" {
            Some(&self.train[..self.train.len().min(TRAIN_ACCURACY_EPISODES)])
        } else {
            self.val.get(split).map(|(_, d)| d.as_slice())
        }
    }

    /// With a progress head ([`PretrainConfig::progress_weight`]): the mean squared error of
    /// its predictions against [`progress_targets`] on the expert's steps of a split (as
    /// [`Pretrainer::sap_breakdown`] reads them, teacher-forced); `None` without a head or
    /// for a split the run does not have.
    pub fn progress_error(&self, split: &str) -> Result<Option<f64>> {
        Ok(self.teacher_forced(split)?.and_then(|(_, progress)| progress))
    }

    /// Greedy rollouts on a validation split (optionally the first `limit` episodes, and
    /// optionally with the instruction zeroed).
    pub fn rollouts(&self, split: &str, limit: Option<usize>, zero_text: bool) -> Result<RolloutResult> {
        let Some((episodes, _)) = self.val.get(split) else { return Ok(RolloutResult::default()) };
        let episodes = &episodes[..limit.unwrap_or(episodes.len()).min(episodes.len())];
        let config = RolloutConfig {
            batch_size: 64,
            target_return: self.target_return,
            greedy: true,
            sim: self.sim,
            zero_text,
            progress: false,
        };
        Ok(rollout(&self.model, episodes, &self.texts, &self.features, &config, self.device)?)
    }

    /// Writes the checkpoint of the current step into `run_dir` atomically and points
    /// `checkpoints/latest` at it, keeping the newest [`Pretrainer::keep_checkpoints`] and
    /// the best one; returns its directory.
    pub fn save_in_run(&self, run_dir: &Path) -> Result<PathBuf> {
        checkpoint::save_in_run(
            run_dir,
            self.optimizer.step,
            &self.vs,
            &self.optimizer,
            &self.checkpoint_state(),
            &[self.pretrain_state().to_stage_file()?],
            Some(self.keep_checkpoints),
        )
    }

    fn checkpoint_state(&self) -> CheckpointState {
        CheckpointState {
            version: CHECKPOINT_VERSION,
            step: self.optimizer.step,
            policy: self.policy.clone(),
            sim: self.sim,
            identity: self.identity.clone(),
            target_return: self.target_return,
        }
    }

    fn pretrain_state(&self) -> PretrainState {
        PretrainState { config: self.config.clone(), rng: self.rng.clone() }
    }

    /// Writes a standalone checkpoint directory.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let stage = self.pretrain_state().to_stage_file()?;
        checkpoint::save(dir, &self.vs, &self.optimizer, &self.checkpoint_state(), &[stage])
    }

    /// Trains to `config.iterations`, evaluating SAP accuracy every `eval_every` steps and
    /// greedy rollouts at the end; writes `metrics.jsonl` and checkpoints under `run_dir`.
    /// The lines of `metrics.jsonl` past the step the run starts at (left by a run stopped
    /// after its last checkpoint) are dropped first, so each step is logged once.
    pub fn run(&mut self, run_dir: &Path, progress: bool) -> Result<EvalRecord> {
        self.run_until(run_dir, progress, &std::sync::atomic::AtomicBool::new(false))
    }

    /// [`Pretrainer::run`] that stops early (after a checkpoint) once `stop` is set.
    pub fn run_until(
        &mut self,
        run_dir: &Path,
        progress: bool,
        stop: &std::sync::atomic::AtomicBool,
    ) -> Result<EvalRecord> {
        std::fs::create_dir_all(run_dir).map_err(|source| Error::Io { path: run_dir.to_path_buf(), source })?;
        let metrics_path = run_dir.join("metrics.jsonl");
        crate::jsonl::drop_steps_after(&metrics_path, self.optimizer.step)?;
        let mut metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .map_err(|source| Error::Io { path: metrics_path.clone(), source })?;
        let bar = progress_bar(self.config.iterations as u64, "pretrain", " {msg}", progress);
        bar.set_position(self.optimizer.step as u64);
        let mut ema = vlngpt_common::stats::Ema::new(0.95);
        let mut last = EvalRecord::default();
        while self.optimizer.step < self.config.iterations {
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                vlngpt_common::progress_println!(bar, "pre-training stopped at step {}", self.optimizer.step);
                break;
            }
            let loss = self.train_step()?;
            let smoothed = ema.update(loss);
            let step = self.optimizer.step;
            bar.set_position(step as u64);
            bar.set_message(format!("loss {smoothed:.3}"));
            let lr = learning_rate(step - 1, self.config.lr, self.config.warmup, self.config.iterations);
            let mut line = serde_json::json!({ "step": step, "loss": loss, "lr": lr });
            let at_end = step == self.config.iterations;
            if (self.config.eval_every > 0 && step % self.config.eval_every == 0) || at_end {
                let mut record = EvalRecord { step, ..EvalRecord::default() };
                let mut progress = BTreeMap::new();
                for split in std::iter::once("train").chain(self.val.keys().map(String::as_str)) {
                    let Some((b, error)) = self.teacher_forced(split)? else { continue };
                    record.sap_accuracy.insert(split.to_string(), b.all);
                    record.breakdown.insert(split.to_string(), b);
                    if let Some(error) = error {
                        progress.insert(split.to_string(), error);
                    }
                }
                if !progress.is_empty() {
                    line["progress_error"] = serde_json::to_value(&progress).unwrap_or_default();
                }
                line["sap_breakdown"] = serde_json::to_value(&record.breakdown).unwrap_or_default();
                line["sap_accuracy"] = serde_json::to_value(&record.sap_accuracy).unwrap_or_default();
                let text = format!(
                    "step {step}: loss {smoothed:.3}, SAP accuracy {}",
                    record.sap_accuracy.iter().map(|(s, a)| format!("{s} {a:.1}%")).collect::<Vec<_>>().join(", ")
                );
                vlngpt_common::progress_println!(bar, "{text}");
                last = record;
            }
            writeln!(metrics, "{line}").map_err(|source| Error::Io { path: metrics_path.clone(), source })?;
            let mut scalars = line.clone();
            if let Some(m) = scalars.as_object_mut() {
                m.remove("sap_breakdown");
            }
            crate::tensorboard::mirror(run_dir, "pretrain", &scalars);
            if self.config.checkpoint_every > 0 && step % self.config.checkpoint_every == 0 && !at_end {
                self.save_in_run(run_dir)?;
            }
        }
        bar.finish_and_clear();
        self.save_in_run(run_dir)?;
        if let Err(e) = crate::curves::plot_learning_curves(run_dir) {
            tracing::warn!(error = %e, "learning curves not drawn");
        }
        Ok(last)
    }
}

/// What a pre-training checkpoint resumes with: its state and its pre-training settings,
/// the observation embedding taken from its policy (a run saved before the setting existed,
/// or left at the preset's, keeps the one it was trained with, whatever the preset's is
/// now). Refused for a checkpoint that is not a pre-training's.
pub fn resumed_states(dir: &Path) -> Result<(CheckpointState, PretrainState)> {
    let (state, pretrain) = checkpoint::read_states(dir)?;
    let mut pretrain = pretrain.ok_or_else(|| Error::Checkpoint {
        path: dir.to_path_buf(),
        message: format!("has no {} (not a pre-training checkpoint)", checkpoint::PRETRAIN_STATE),
    })?;
    pretrain.config.observation_embedding = Some(state.policy.observation_embedding);
    Ok((state, pretrain))
}

/// Train episodes whose teacher-forced accuracy is reported beside the validation splits'.
pub const TRAIN_ACCURACY_EPISODES: usize = 512;

/// Teacher-forced accuracy (percent) of a split, by kind of expert action and step index.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SapBreakdown {
    /// Every step.
    pub all: f64,
    /// Steps whose expert action is STOP.
    pub stop: f64,
    /// Steps whose expert action is a move.
    pub moves: f64,
    /// Accuracy at step 0, 1, ... of the episode.
    pub by_step: Vec<f64>,
    /// Steps counted at each index.
    pub steps_at: Vec<u64>,
}

#[derive(Debug, Default)]
struct SapCounts {
    hits: [f64; 2],
    total: [f64; 2],
    by_step: Vec<(f64, u64)>,
}

impl SapCounts {
    fn add(&mut self, step: usize, stop: bool, hit: bool) {
        let k = usize::from(stop);
        self.total[k] += 1.0;
        self.hits[k] += f64::from(u8::from(hit));
        if self.by_step.len() <= step {
            self.by_step.resize(step + 1, (0.0, 0));
        }
        self.by_step[step].0 += f64::from(u8::from(hit));
        self.by_step[step].1 += 1;
    }

    fn finish(self) -> SapBreakdown {
        let pct = |h: f64, n: f64| if n > 0.0 { 100.0 * h / n } else { f64::NAN };
        SapBreakdown {
            all: pct(self.hits[0] + self.hits[1], self.total[0] + self.total[1]),
            stop: pct(self.hits[1], self.total[1]),
            moves: pct(self.hits[0], self.total[0]),
            by_step: self.by_step.iter().map(|&(h, n)| pct(h, n as f64)).collect(),
            steps_at: self.by_step.iter().map(|&(_, n)| n).collect(),
        }
    }
}

/// Mean cross-entropy of `actions` under `logits` over real steps.
pub fn masked_cross_entropy(logits: &Tensor, actions: &Tensor, step_mask: &Tensor) -> Tensor {
    let log_probs = logits.log_softmax(-1, Kind::Float);
    mean_over_steps(&taken_nll(&log_probs, actions), step_mask)
}

/// Items sorted by their length (stable) and cut into at most `groups` runs of consecutive
/// lengths, as even in size as the count allows, none empty (one run when `groups` is 1).
fn group_by_length<T>(mut sized: Vec<(usize, T)>, groups: usize) -> Vec<Vec<T>> {
    if groups <= 1 {
        return vec![sized.into_iter().map(|(_, t)| t).collect()];
    }
    sized.sort_by_key(|(len, _)| *len);
    let n = sized.len();
    let groups = groups.min(n).max(1);
    let mut items = sized.into_iter().map(|(_, t)| t);
    (0..groups).map(|g| items.by_ref().take((g + 1) * n / groups - g * n / groups).collect()).collect()
}

/// One window of a training batch: from a noisy rollout or an expert trajectory, which
/// one, and its first step.
#[derive(Debug, Clone, Copy)]
struct Pick {
    noisy: bool,
    demo: usize,
    start: usize,
}

/// [`masked_cross_entropy`] with label smoothing `epsilon`: the target puts `1 − ε` on the
/// action taken and spreads `ε` evenly over the step's valid choices `cand_mask`
/// `[.., C + 1]` (masked choices get nothing). `ε = 0` is the plain cross-entropy.
/// `step_weights` (`[..]`, like `step_mask`) scales each step's term; the sum is still
/// divided by the number of real steps, so the parts of a batch add up to the batch's loss
/// (`None`: every step weighs 1).
pub fn smoothed_cross_entropy(
    logits: &Tensor,
    actions: &Tensor,
    cand_mask: &Tensor,
    step_mask: &Tensor,
    epsilon: f64,
    step_weights: Option<&Tensor>,
) -> Tensor {
    let log_probs = logits.log_softmax(-1, Kind::Float);
    let per_step = if epsilon == 0.0 {
        taken_nll(&log_probs, actions)
    } else {
        // masked log-probabilities are about −1e9: zeroed, so only valid choices count
        let spread = -log_probs.masked_fill(&cand_mask.logical_not(), 0.0).sum_dim_intlist(-1, false, Kind::Float)
            / cand_mask.to_kind(Kind::Float).sum_dim_intlist(-1, false, Kind::Float).clamp_min(1.0);
        taken_nll(&log_probs, actions) * (1.0 - epsilon) + spread * epsilon
    };
    let per_step = match step_weights {
        Some(w) => per_step * w,
        None => per_step,
    };
    mean_over_steps(&per_step, step_mask)
}

/// Per-step loss weights `[B, T]` for [`PretrainConfig::first_step_weight`]: `weight` at an
/// episode's first step (timestep 0), 1 elsewhere.
pub fn first_step_weights(timesteps: &Tensor, weight: f64) -> Tensor {
    Tensor::where_scalar(&timesteps.eq(0), weight, 1.0).to_kind(Kind::Float)
}

/// Largest [`PretrainConfig::first_step_weight`]: the loss is summed in f32, where a much
/// larger weight would overflow.
pub const MAX_FIRST_STEP_WEIGHT: f64 = 1e6;

/// Checks a [`PretrainConfig::first_step_weight`].
pub fn check_first_step_weight(weight: f64) -> Result<()> {
    if weight.is_finite() && weight > 0.0 && weight <= MAX_FIRST_STEP_WEIGHT {
        Ok(())
    } else {
        Err(Error::Config(format!(
            "first_step_weight must be a number above 0 and at most {MAX_FIRST_STEP_WEIGHT}, not {weight}"
        )))
    }
}

/// The inner encoder's identity of an encoder (`encoder_identity`) of `clauses` clause
/// vectors, which `setting` needs; refused naming the setting for any other encoder.
fn encoder_clauses<'a>(setting: &str, clauses: usize, encoder_identity: &'a str) -> Result<&'a str> {
    match vlngpt_policy::text::clauses::ClauseEncoder::parse_identity(encoder_identity) {
        Some((k, inner)) if k == clauses => Ok(inner),
        _ => Err(Error::Config(format!(
            "{setting} {clauses} needs an encoder of as many clause vectors, not '{encoder_identity}'"
        ))),
    }
}

/// Refuses `clause_match` clauses unless the instruction encoder (`encoder_identity`) holds
/// as many clause vectors and the view features (`features_identity`) are text vectors of
/// its inner encoder: a cosine between vectors of two spaces means nothing.
pub fn check_clause_match(clauses: usize, encoder_identity: &str, features_identity: &str) -> Result<()> {
    let inner = encoder_clauses("clause_match", clauses, encoder_identity)?;
    if !features_identity.split_whitespace().any(|word| word == inner) {
        return Err(Error::Config(format!(
            "clause_match {clauses}: the view features ('{features_identity}') are not text vectors of the instruction \
             encoder '{inner}', so their cosines with its clauses mean nothing"
        )));
    }
    Ok(())
}

/// Where each step of a trajectory stands on the way to the episode's goal, the target of
/// [`PretrainConfig::progress_weight`]: `1 − d(here, goal) / d(start, goal)` by shortest
/// paths, clamped to [0, 1] (a noisy rollout that strays behind its start gets 0); 1 at
/// every step when the start is the goal, 0 for an episode without a reachable goal.
pub fn progress_targets(trajectory: &Trajectory) -> Vec<f32> {
    let episode = &trajectory.episode;
    let Some(goal) = episode.goal() else {
        return vec![0.0; trajectory.steps.len()];
    };
    let paths = &episode.scene.paths;
    let total = paths.distance(episode.start(), goal);
    if !total.is_finite() {
        return vec![0.0; trajectory.steps.len()];
    }
    trajectory
        .steps
        .iter()
        .map(
            |s| {
                if total > 0.0 {
                    (1.0 - paths.distance(s.viewpoint, goal) / total).clamp(0.0, 1.0) as f32
                } else {
                    1.0
                }
            },
        )
        .collect()
}

/// Mean squared error of the predicted progress `[B, T]` against its targets over the
/// real steps of `step_mask` ([`PretrainConfig::progress_weight`]).
pub fn progress_loss(predicted: &Tensor, targets: &Tensor, step_mask: &Tensor) -> Tensor {
    mean_over_steps(&(predicted - targets).square(), step_mask)
}

/// Largest [`PretrainConfig::progress_weight`].
pub const MAX_PROGRESS_WEIGHT: f64 = 100.0;

/// Checks a [`PretrainConfig::progress_weight`].
pub fn check_progress_weight(weight: f64) -> Result<()> {
    if (0.0..=MAX_PROGRESS_WEIGHT).contains(&weight) {
        Ok(())
    } else {
        Err(Error::Config(format!("progress_weight must be a number from 0 to {MAX_PROGRESS_WEIGHT}, not {weight}")))
    }
}

/// −log p of the actions taken, per step.
fn taken_nll(log_probs: &Tensor, actions: &Tensor) -> Tensor {
    -log_probs.gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1)
}

/// Mean of a per-step value over the real steps of `step_mask`.
fn mean_over_steps(per_step: &Tensor, step_mask: &Tensor) -> Tensor {
    let mask = step_mask.to_kind(Kind::Float);
    (per_step * &mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

pub use crate::checkpoint::latest_checkpoint;

#[cfg(test)]
mod tests {
    use super::group_by_length;

    /// Padded steps of parts: each part costs its size times its longest item.
    fn padded(parts: &[Vec<(usize, usize)>]) -> usize {
        parts.iter().map(|p| p.len() * p.iter().map(|&(len, _)| len).max().unwrap_or(0)).sum()
    }

    #[test]
    fn length_groups_sort_split_and_keep_every_window() {
        let lens = [15, 5, 7, 16, 6, 5, 9, 12, 4, 8, 16, 5, 6];
        let sized: Vec<(usize, (usize, usize))> = lens.iter().enumerate().map(|(i, &l)| (l, (l, i))).collect();
        let whole = group_by_length(sized.clone(), 1);
        assert_eq!(whole.len(), 1);
        assert_eq!(whole[0].iter().map(|&(_, i)| i).collect::<Vec<_>>(), (0..lens.len()).collect::<Vec<_>>());
        for groups in [2, 3, 4, 13, 40] {
            let parts = group_by_length(sized.clone(), groups);
            assert_eq!(parts.len(), groups.min(lens.len()), "{groups} groups");
            assert!(parts.iter().all(|p| !p.is_empty()), "{groups} groups: an empty part");
            let sizes: Vec<usize> = parts.iter().map(Vec::len).collect();
            assert!(sizes.iter().max().unwrap_or(&0) - sizes.iter().min().unwrap_or(&0) <= 1, "{sizes:?}");
            // consecutive lengths: no part holds a window shorter than the previous part's longest
            for pair in parts.windows(2) {
                let longest = pair[0].iter().map(|&(l, _)| l).max().unwrap_or(0);
                assert!(pair[1].iter().all(|&(l, _)| l >= longest), "{groups} groups: {pair:?}");
            }
            let mut seen: Vec<usize> = parts.iter().flatten().map(|&(_, i)| i).collect();
            seen.sort_unstable();
            assert_eq!(seen, (0..lens.len()).collect::<Vec<_>>(), "{groups} groups: every window once");
            assert!(padded(&parts) < padded(&whole), "{groups} groups pad less than the whole batch");
        }
    }
}
