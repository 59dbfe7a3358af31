//! Online fine-tuning in the Online Decision Transformer style, for a categorical policy.
//!
//! Each step trains on a batch of trajectories sampled from replay, with a share
//! (`demo_share`) of the train split's expert demonstrations mixed in: one window of K
//! steps per trajectory, returns-to-go recomputed from the stored rewards
//! (hindsight relabelling). The loss is `−(log-likelihood + λ·entropy)` with λ held fixed,
//! and λ = exp(log_temperature) is learned by minimising `λ·(entropy − target)` with the
//! entropy held fixed, so λ rises when the policy's entropy falls below its target. The
//! target for a categorical policy is `target_entropy_fraction · ln(number of choices)`,
//! averaged over the batch's steps (ODT's `−act_dim` is for continuous actions).
//!
//! The trainer is synchronous and owns its tensors; the learner process runs it on a
//! dedicated thread fed by a channel.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vlngpt_common::dataset::NavData;
use vlngpt_common::features::FeatureStore;
use vlngpt_common::metrics::Summary;
use vlngpt_common::r2r::NavEpisode;
use vlngpt_common::returns::Relabel;
use vlngpt_common::scene::Scene;
use vlngpt_policy::model::VlnGpt;
use vlngpt_policy::observation::{action_index, collate, expert_trajectory, spl_to_go_returns, StepRecord, Window};
use vlngpt_policy::rollout::{rollout, RolloutConfig};
use vlngpt_policy::trajectory::{RecordExt, RecordKey, TrajectoryRecord};

use crate::checkpoint::{self, CheckpointState};
use crate::error::{Error, Result};
use crate::optim::{learning_rate, AdamW};
use crate::pretrain::{data_identity, feature_identity, masked_cross_entropy};

/// Online fine-tuning settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OnlineConfig {
    /// Training steps.
    pub iterations: u64,
    /// Trajectories per step.
    pub batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Warm-up steps.
    pub warmup: i64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Gradient-norm clip (ODT: 0.25).
    pub grad_clip: f64,
    /// Initial λ (ODT: 0.1).
    pub init_temperature: f64,
    /// Adam learning rate of log λ (ODT: 1e-4).
    pub temperature_lr: f64,
    /// Target entropy as a fraction of ln(number of choices).
    pub target_entropy_fraction: f64,
    /// Publish weights every this many steps.
    pub publish_every: u64,
    /// Checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept in the run directory besides the best one by periodic validation
    /// SR (`checkpoints/best`): the newest this many, at least 1. A file written before
    /// this setting existed gets the default.
    #[serde(default = "default_keep_checkpoints")]
    pub keep_checkpoints: usize,
    /// Evaluate every this many steps (0: only at the end).
    pub eval_every: u64,
    /// Episodes per split of the final evaluation (all when `None`).
    pub eval_episodes: Option<usize>,
    /// Episodes per split of the periodic evaluations (the first ones of each split, the
    /// same every time; the curves' points).
    #[serde(default = "default_periodic_eval_episodes")]
    pub periodic_eval_episodes: usize,
    /// Largest policy lag sampled (versions); `None` for no bound.
    pub max_policy_lag: Option<u64>,
    /// Publish f16 weights.
    pub half_weights: bool,
    /// Exploration target return = this × the evaluation target return (ODT: 2; 1 here,
    /// where the outcome return cannot exceed 1).
    pub exploration_multiplier: f32,
    /// Expert trajectories seeded into replay before fine-tuning starts.
    pub seed_trajectories: usize,
    /// Seed of window sampling.
    pub seed: u64,
    /// Weight of the ODT objective (−(log-likelihood + λ·entropy) of the actions taken,
    /// conditioned on their hindsight returns); 0 turns it off.
    #[serde(default = "one")]
    pub odt_weight: f64,
    /// Weight of the teacher-relabelled imitation term (beyond the paper, opt-in): the
    /// cross-entropy of the shortest-path teacher's action at every state the actors
    /// visited, conditioned on the evaluation target (EnvDrop/HAMT's "sample feedback
    /// with teacher actions"). Uses the goal, which only the trainer sees.
    #[serde(default)]
    pub teacher_weight: f64,
    /// Share of each step's trajectories drawn from the train split's expert
    /// demonstrations, which the learner holds (uniformly, with replacement); the rest is
    /// sampled from replay. 0 leaves the mix to replay, where the seeded demonstrations
    /// soon become a small minority of the actors' trajectories. A file written before
    /// this setting existed had none (0).
    #[serde(default)]
    pub demo_share: f64,
    /// What the actors' trajectories are relabelled with in hindsight (see
    /// [`Relabel`]): their SPL (the default), 1 for any success, or at every step the SPL
    /// of what remains of the episode (`spl-to-go`). A file written before this setting
    /// existed relabelled with the SPL.
    #[serde(
        default = "relabel_before_the_setting",
        serialize_with = "relabel_name",
        deserialize_with = "relabel_from_name"
    )]
    pub relabel: Relabel,
}

/// What a file written before `relabel` existed relabelled with, whatever the default is.
pub(crate) fn relabel_before_the_setting() -> Relabel {
    Relabel::Spl
}

pub(crate) fn relabel_name<S: serde::Serializer>(r: &Relabel, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(r.name())
}

pub(crate) fn relabel_from_name<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Relabel, D::Error> {
    let name = String::deserialize(d)?;
    name.parse().map_err(serde::de::Error::custom)
}

fn one() -> f64 {
    1.0
}

impl OnlineConfig {
    /// The warm-up of a run of `iterations` steps (a fifteenth, 1..=1000): the one formula
    /// behind the default and the command line.
    pub fn warmup_for(iterations: u64) -> i64 {
        (iterations as i64 / 15).clamp(1, 1000)
    }

    /// Demonstrations in each step's batch: `demo_share` of `batch_size`, rounded, and
    /// always leaving at least one trajectory to replay.
    pub fn demonstrations_per_step(&self) -> usize {
        ((self.batch_size as f64 * self.demo_share).round() as usize).min(self.batch_size.saturating_sub(1))
    }

    /// Trajectories each step samples from replay (the batch less its demonstrations).
    pub fn replay_per_step(&self) -> usize {
        self.batch_size - self.demonstrations_per_step()
    }

    /// Refuses settings no run can use, naming the field.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 {
            return Err(Error::Config("online batch_size must be at least 1".into()));
        }
        if self.keep_checkpoints == 0 {
            return Err(Error::Config(
                "online keep_checkpoints must be at least 1 (the newest checkpoint is what a resume starts from)"
                    .into(),
            ));
        }
        if !(0.0..1.0).contains(&self.demo_share) {
            return Err(Error::Config(format!(
                "online demo_share must be in [0, 1) (the rest of a batch comes from replay), got {}",
                self.demo_share
            )));
        }
        Ok(())
    }
}

impl Default for OnlineConfig {
    fn default() -> Self {
        Self {
            iterations: 300,
            batch_size: 32,
            lr: 3e-5,
            warmup: Self::warmup_for(300),
            weight_decay: 0.01,
            grad_clip: 0.25,
            init_temperature: 0.01,
            temperature_lr: 1e-4,
            target_entropy_fraction: 0.1,
            publish_every: 5,
            checkpoint_every: 100,
            keep_checkpoints: default_keep_checkpoints(),
            eval_every: 50,
            eval_episodes: None,
            periodic_eval_episodes: default_periodic_eval_episodes(),
            max_policy_lag: Some(2),
            half_weights: false,
            // outcome returns are at most 1 (vlngpt_common::returns): ODT's 2x would
            // condition exploration on a return no trajectory has
            exploration_multiplier: 1.0,
            seed_trajectories: 500,
            seed: 0,
            odt_weight: 1.0,
            teacher_weight: 0.0,
            // measured: better than 0 on both validation splits for each of three seeds,
            // and as good as 0.9 (docs/design.md, "The replay mix")
            demo_share: 0.5,
            // measured: success relabelling does no better (docs/design.md)
            relabel: Relabel::default(),
        }
    }
}

/// What a step did.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StepReport {
    /// Step number after it.
    pub step: u64,
    /// Total loss.
    pub loss: f64,
    /// Negative log-likelihood of the actions.
    pub nll: f64,
    /// Negative log-likelihood of the teacher's actions (when that term is on).
    pub teacher_nll: Option<f64>,
    /// Mean policy entropy.
    pub entropy: f64,
    /// Its target.
    pub target_entropy: f64,
    /// λ after the step.
    pub temperature: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Trajectories skipped (unknown instruction or scene mismatch).
    pub skipped: usize,
    /// Trajectories trained on, demonstrations included.
    pub trajectories: usize,
    /// Of them, demonstrations the learner added (`demo_share`).
    pub demonstrations: usize,
}

/// The stage file of an online checkpoint.
pub const ONLINE_STATE: &str = "online.json";

/// Reads a checkpoint's `online.json`; the error names the file and what is wrong.
pub fn read_online_state(dir: &Path) -> Result<OnlineState> {
    let path = dir.join(ONLINE_STATE);
    let bytes = std::fs::read(&path).map_err(|e| Error::Io { path: path.clone(), source: e })?;
    serde_json::from_slice(&bytes)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("{ONLINE_STATE}: {e}") })
}

/// `online.json` of an online checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OnlineState {
    /// Steps taken.
    pub step: u64,
    /// Last published version.
    pub version: u64,
    /// log λ and its Adam moments.
    pub log_temperature: f64,
    /// First moment.
    pub temperature_m: f64,
    /// Second moment.
    pub temperature_v: f64,
    /// The settings.
    pub config: OnlineConfig,
}

/// A sampled trajectory resolved against its scene: the steps and returns-to-go its record
/// describes, and where its training window starts.
struct Resolved<'a> {
    record: &'a TrajectoryRecord,
    scene: Arc<Scene>,
    steps: Vec<StepRecord>,
    returns: Vec<f32>,
    start: usize,
}

impl Resolved<'_> {
    /// Its training window of at most `len` steps, with the instruction embedding `text`.
    fn window<'a>(&'a self, text: &'a [f32], len: usize) -> Window<'a> {
        Window::cut(text, &self.scene, &self.record.scan, &self.steps, &self.returns, self.start, len)
    }
}

/// The online trainer.
#[derive(Debug)]
pub struct OnlineTrainer {
    config: OnlineConfig,
    state: CheckpointState,
    /// The pre-training stage file, carried into every online checkpoint (`None` for a
    /// checkpoint written without pre-training).
    pretrain: Option<checkpoint::PretrainState>,
    /// Where training windows start: as in pre-training.
    windows: crate::pretrain_config::WindowStart,
    vs: VarStore,
    model: VlnGpt,
    optimizer: AdamW,
    log_temperature: f64,
    temp_m: f64,
    temp_v: f64,
    step: u64,
    version: u64,
    features: Arc<FeatureStore>,
    scenes: HashMap<String, Arc<Scene>>,
    texts: HashMap<String, Vec<f32>>,
    val: BTreeMap<String, Vec<Arc<NavEpisode>>>,
    /// Identity of each validation split's task data (`pretrain::split_identity`).
    split_identities: BTreeMap<String, String>,
    /// Goal of every train instruction (for the teacher-relabelled term and the
    /// `spl-to-go` relabelling only).
    goals: HashMap<String, vlngpt_common::graph::NodeId>,
    /// The train split's expert demonstrations mixed into every batch (`demo_share`;
    /// empty when it is 0).
    demos: Vec<TrajectoryRecord>,
    rng: Pcg64Mcg,
    device: Device,
}

impl OnlineTrainer {
    /// Starts from a checkpoint: a pre-training checkpoint (`--init`) or an online one
    /// (resume: its `online.json` restores the step, version and temperature). Refuses a
    /// checkpoint trained on other features or with another encoder.
    pub fn from_checkpoint(
        dir: &Path,
        data: &NavData,
        texts: HashMap<String, Vec<f32>>,
        encoder_identity: &str,
        config: OnlineConfig,
        device: Device,
    ) -> Result<Self> {
        config.validate()?;
        let (state, pretrain) = checkpoint::read_states(dir)?;
        let windows = match &pretrain {
            Some(p) => p.config.windows,
            None => {
                let windows = crate::pretrain_config::WindowStart::default();
                tracing::warn!(checkpoint = %dir.display(), ?windows, "no {}: training windows start by default", checkpoint::PRETRAIN_STATE);
                windows
            }
        };
        let features =
            data.features.clone().ok_or_else(|| Error::Config("the data source has no view features".into()))?;
        let mut current = state.identity.clone();
        current.features = feature_identity(&features);
        current.encoder = encoder_identity.to_string();
        checkpoint::check_identity(dir, &state.identity, &current)?;
        if data_identity(data) != state.identity.data {
            tracing::warn!(checkpoint = %state.identity.data, now = %data_identity(data), "fine-tuning on other data than the checkpoint was trained on");
        }
        tch::manual_seed(config.seed as i64);
        let mut vs = VarStore::new(device);
        let model = VlnGpt::new(&vs.root(), &state.policy);
        checkpoint::load_model(dir, &mut vs)?;
        let mut optimizer = AdamW::new(&vs, config.weight_decay);
        let online_path = dir.join(ONLINE_STATE);
        let (mut step, mut version, mut log_t, mut m, mut v) = (0, 0, config.init_temperature.ln(), 0.0, 0.0);
        if online_path.exists() {
            checkpoint::load_optimizer(dir, &mut optimizer)?;
            let s = read_online_state(dir)?;
            (step, version, log_t, m, v) = (s.step, s.version, s.log_temperature, s.temperature_m, s.temperature_v);
            optimizer.step = s.step as i64;
        }
        let mut val = BTreeMap::new();
        for split in ["val_seen", "val_unseen"] {
            if data.splits.contains_key(split) {
                val.insert(split.to_string(), data.episodes(split)?);
            }
        }
        let scenes = data.world.scenes().map(|s| (s.scan().to_string(), s.clone())).collect();
        let goals = if config.teacher_weight > 0.0 || !config.relabel.held_fixed() {
            data.episodes("train")?.iter().filter_map(|e| Some((e.episode.instr_id.clone(), e.goal()?))).collect()
        } else {
            HashMap::new()
        };
        let demos = if config.demonstrations_per_step() > 0 {
            let demos = seed_records(data, usize::MAX, state.sim, state.target_return)?;
            if demos.is_empty() {
                return Err(Error::Config(format!(
                    "online demo_share {} needs demonstrations, and the data's train split has none",
                    config.demo_share
                )));
            }
            demos
        } else {
            Vec::new()
        };
        Ok(Self {
            rng: Pcg64Mcg::seed_from_u64(config.seed ^ step),
            config,
            state,
            pretrain,
            windows,
            vs,
            model,
            optimizer,
            log_temperature: log_t,
            temp_m: m,
            temp_v: v,
            step,
            version,
            features: Arc::new(features),
            scenes,
            texts,
            val,
            goals,
            demos,
            split_identities: ["val_seen", "val_unseen"]
                .iter()
                .map(|s| (s.to_string(), crate::pretrain::split_identity(data, s)))
                .collect(),
            device,
        })
    }

    /// Steps taken.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The last published version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The settings.
    pub fn config(&self) -> &OnlineConfig {
        &self.config
    }

    /// The model.
    pub fn model(&self) -> &VlnGpt {
        &self.model
    }

    /// The variables.
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// The simulator settings of the checkpoint (shipped to actors with every version).
    pub fn sim(&self) -> vlngpt_common::sim::SimConfig {
        self.state.sim
    }

    /// The train split's demonstrations mixed into batches, best outcome first and numbered
    /// as `seed_records` numbers them (empty when `demo_share` adds none).
    pub fn demonstrations(&self) -> &[TrajectoryRecord] {
        &self.demos
    }

    /// Return-to-go evaluation rollouts condition on.
    pub fn eval_return(&self) -> f32 {
        self.state.target_return
    }

    /// Return-to-go exploration rollouts condition on.
    pub fn exploration_return(&self) -> f32 {
        self.state.target_return * self.config.exploration_multiplier
    }

    /// λ.
    pub fn temperature(&self) -> f64 {
        self.log_temperature.exp()
    }

    /// Numbers the next version above `floor` (the highest ever published from this run
    /// directory), so a resumed learner never reissues a version number.
    pub fn raise_version_floor(&mut self, floor: u64) {
        self.version = self.version.max(floor);
    }

    /// The next weight version of the current parameters, with its manifest: what an actor
    /// needs to build, condition and run the policy (configuration, simulator settings,
    /// target returns, dtype).
    pub fn next_snapshot(&mut self) -> Result<vlngpt_proto::weights::WeightSnapshot> {
        let manifest = vlngpt_policy::weights::WeightManifest {
            policy: self.model.config().clone(),
            sim: self.sim(),
            exploration_return: self.exploration_return(),
            eval_return: self.eval_return(),
            dtype: if self.config.half_weights { "float16" } else { "float32" }.to_string(),
        };
        let snap = vlngpt_policy::weights::snapshot_with_manifest(&self.vs, self.version + 1, self.step, &manifest, 3)?;
        self.version += 1;
        Ok(snap)
    }

    /// One step on trajectories sampled from replay, with `demonstrations_per_step`
    /// demonstrations added; `None` (no step taken) when none of the sampled ones can be
    /// used (unknown scans or instructions, or candidates that differ from the scene's).
    pub fn train_step(&mut self, records: &[TrajectoryRecord]) -> Result<Option<StepReport>> {
        let k = self.state.policy.context_steps as usize;
        let mut resolved: Vec<Resolved<'_>> = Vec::new();
        let mut skipped = 0;
        // `demos` is non-empty whenever a step has demonstrations (`from_checkpoint`)
        let demos: Vec<usize> =
            (0..self.config.demonstrations_per_step()).map(|_| self.rng.random_range(0..self.demos.len())).collect();
        let mut usable_sampled = false;
        let mut demonstrations = 0;
        for (i, r) in records.iter().chain(demos.iter().map(|&d| &self.demos[d])).enumerate() {
            let Some(scene) = self.scenes.get(&r.scan) else {
                skipped += 1;
                continue;
            };
            if !self.texts.contains_key(&r.instr_id) {
                skipped += 1;
                continue;
            }
            match r.step_records(scene) {
                Ok(steps) => {
                    usable_sampled |= i < records.len();
                    demonstrations += usize::from(i >= records.len());
                    let Some(returns) = self.hindsight_returns(r, scene, &steps) else {
                        tracing::warn!(actor = %r.actor_id, sequence = r.sequence, instr_id = %r.instr_id, "no goal known for the trajectory's instruction; skipped");
                        skipped += 1;
                        continue;
                    };
                    let start = self.windows.pick(steps.len(), k, &mut self.rng);
                    resolved.push(Resolved { record: r, scene: scene.clone(), steps, returns, start });
                }
                Err(reason) => {
                    tracing::warn!(actor = %r.actor_id, sequence = r.sequence, %reason, "trajectory does not match the scene; skipped");
                    skipped += 1;
                }
            }
        }
        // a sampled batch that holds nothing usable is skipped: demonstrations alone are no step
        if !usable_sampled {
            return Ok(None);
        }
        let windows: Vec<Window<'_>> = resolved.iter().map(|r| r.window(&self.texts[&r.record.instr_id], k)).collect();
        let batch = collate(&windows, &self.features, &self.state.policy, self.device)?;
        let labels = if self.config.teacher_weight > 0.0 { self.teacher_labels(&windows, &resolved) } else { None };
        tch::manual_seed((self.config.seed as i64).wrapping_mul(7_919).wrapping_add(self.step as i64));
        // with the ODT objective off its forward pass only feeds the statistics (and λ), so
        // it keeps no graph; the dropout draws stay in the same order either way
        let odt = self.config.odt_weight > 0.0 || labels.is_none();
        let logits =
            if odt { self.model.forward(&batch, true) } else { tch::no_grad(|| self.model.forward(&batch, true)) };
        let nll = masked_cross_entropy(&logits, &batch.actions, &batch.step_mask);
        let teacher = labels.map(|(labels, mask)| {
            let logits = self.model.forward(&batch.conditioned_on(self.eval_return()), true);
            masked_cross_entropy(&logits, &labels, &mask)
        });
        let log_probs = logits.log_softmax(-1, Kind::Float);
        let step_entropy = -(log_probs.exp() * &log_probs).sum_dim_intlist(-1, false, Kind::Float);
        let mask = batch.step_mask.to_kind(Kind::Float);
        let count = mask.sum(Kind::Float).clamp_min(1.0);
        let entropy = (&step_entropy * &mask).sum(Kind::Float) / &count;
        let choices = batch.cand_mask.to_kind(Kind::Float).sum_dim_intlist(-1, false, Kind::Float).clamp_min(1.0);
        let target =
            ((choices.log() * &mask).sum(Kind::Float) / &count).double_value(&[]) * self.config.target_entropy_fraction;
        let lambda = self.temperature();
        let odt_loss = || (&nll - &entropy * lambda) * self.config.odt_weight;
        let loss = match &teacher {
            Some(t) if !odt => t * self.config.teacher_weight,
            Some(t) => odt_loss() + t * self.config.teacher_weight,
            None => odt_loss(),
        };
        self.optimizer.zero_grad();
        loss.backward();
        self.optimizer.clip_grad_norm(self.config.grad_clip);
        let lr = learning_rate(
            self.optimizer.step,
            self.config.lr,
            self.config.warmup,
            self.config.iterations.max(1) as i64,
        );
        self.optimizer.step(lr);
        // λ: minimise λ·(H − target) over log λ with Adam; d/d(log λ) = λ·(H − target)
        let h = entropy.double_value(&[]);
        let grad = lambda * (h - target);
        let t = (self.step + 1) as f64;
        self.temp_m = 0.9 * self.temp_m + 0.1 * grad;
        self.temp_v = 0.999 * self.temp_v + 0.001 * grad * grad;
        let update = (self.temp_m / (1.0 - 0.9f64.powf(t))) / ((self.temp_v / (1.0 - 0.999f64.powf(t))).sqrt() + 1e-8);
        self.log_temperature -= self.config.temperature_lr * update;
        self.step += 1;
        Ok(Some(StepReport {
            step: self.step,
            loss: loss.double_value(&[]),
            teacher_nll: teacher.map(|t| t.double_value(&[])),
            nll: nll.double_value(&[]),
            entropy: h,
            target_entropy: target,
            temperature: self.temperature(),
            lr,
            skipped,
            trajectories: resolved.len(),
            demonstrations,
        }))
    }

    /// The returns-to-go a trajectory is trained with (`relabel`); `None` when the
    /// relabelling needs the goal and the instruction is not one of the train split's.
    fn hindsight_returns(&self, r: &TrajectoryRecord, scene: &Scene, steps: &[StepRecord]) -> Option<Vec<f32>> {
        if let Some(fixed) = r.relabelled_returns(self.config.relabel) {
            return Some(fixed);
        }
        let goal = *self.goals.get(&r.instr_id)?;
        Some(spl_to_go_returns(scene, steps, goal, r.outcome.success))
    }

    /// Labels of the teacher-relabelled imitation term, `[B, T]` actions and their mask:
    /// the shortest-path action to the goal at every visited state of `windows` (the
    /// actors' own actions stay in the history; the term conditions on the evaluation
    /// target); `None` when no step has a label.
    fn teacher_labels(&self, windows: &[Window<'_>], resolved: &[Resolved<'_>]) -> Option<(Tensor, Tensor)> {
        let t = windows.iter().map(|w| w.steps.len()).max().unwrap_or(1).max(1);
        let mut labels = vec![0i64; windows.len() * t];
        let mut mask = vec![false; windows.len() * t];
        for (i, (w, r)) in windows.iter().zip(resolved).enumerate() {
            let Some(&goal) = self.goals.get(&r.record.instr_id) else { continue };
            let pad = t - w.steps.len();
            for (j, s) in w.steps.iter().enumerate() {
                if let Some(action) = w.scene.teacher_action(s.viewpoint, goal) {
                    labels[i * t + pad + j] = action_index(action);
                    mask[i * t + pad + j] = true;
                }
            }
        }
        if !mask.iter().any(|&m| m) {
            return None;
        }
        let shape = [windows.len() as i64, t as i64];
        Some((
            Tensor::from_slice(&labels).view(shape).to_device(self.device),
            Tensor::from_slice(&mask).view(shape).to_device(self.device),
        ))
    }

    /// Greedy evaluation on the first `limit` episodes of a validation split (all when
    /// `None`).
    pub fn evaluate(
        &self,
        split: &str,
        limit: Option<usize>,
    ) -> Result<Option<(Summary, vlngpt_policy::rollout::RolloutResult)>> {
        let Some(episodes) = self.val.get(split) else { return Ok(None) };
        let n = limit.unwrap_or(episodes.len()).min(episodes.len());
        let config = RolloutConfig {
            batch_size: 64,
            target_return: self.eval_return(),
            greedy: true,
            sim: self.sim(),
            zero_text: false,
            progress: false,
        };
        let result =
            tch::no_grad(|| rollout(&self.model, &episodes[..n], &self.texts, &self.features, &config, self.device))?;
        Ok(Some((Summary::from_episodes(&result.metrics), result)))
    }

    /// Identity of the task data of a split this trainer evaluates (which may differ from
    /// the data the checkpoint was pre-trained on).
    pub fn split_identity(&self, split: &str) -> &str {
        self.split_identities.get(split).map_or("", String::as_str)
    }

    /// The evaluation splits available.
    pub fn eval_splits(&self) -> Vec<String> {
        self.val.keys().cloned().collect()
    }

    /// Writes an online checkpoint (loadable by `eval`, `export` and a resume) into
    /// `run_dir` atomically, `online.json` inside it, keeping the newest
    /// [`OnlineConfig::keep_checkpoints`] and the best one; returns its directory.
    pub fn save(&self, run_dir: &Path) -> Result<std::path::PathBuf> {
        let mut state = self.state.clone();
        state.step = self.step as i64;
        let online = OnlineState {
            step: self.step,
            version: self.version,
            log_temperature: self.log_temperature,
            temperature_m: self.temp_m,
            temperature_v: self.temp_v,
            config: self.config.clone(),
        };
        let bytes = serde_json::to_vec_pretty(&online)
            .map_err(|e| Error::Checkpoint { path: run_dir.to_path_buf(), message: e.to_string() })?;
        let mut stages = vec![(ONLINE_STATE, bytes)];
        if let Some(pretrain) = &self.pretrain {
            stages.push(pretrain.to_stage_file()?);
        }
        checkpoint::save_in_run(
            run_dir,
            self.step as i64,
            &self.vs,
            &self.optimizer,
            &state,
            &stages,
            Some(self.config.keep_checkpoints),
        )
    }
}

impl OnlineConfig {
    /// Episodes per split of a periodic evaluation: never more than the final evaluation
    /// uses, so every point of the curves is on a subset of the final episodes.
    pub fn periodic_limit(&self) -> usize {
        self.eval_episodes.map_or(self.periodic_eval_episodes, |e| e.min(self.periodic_eval_episodes))
    }
}

fn default_periodic_eval_episodes() -> usize {
    200
}

fn default_keep_checkpoints() -> usize {
    checkpoint::DEFAULT_KEPT_CHECKPOINTS
}

/// The `n` expert trajectories of the train split with the highest returns, as offline
/// replay records (actor `offline-seed`, sequences 1..=n, so re-seeding is idempotent).
pub fn seed_records(
    data: &NavData,
    n: usize,
    sim: vlngpt_common::sim::SimConfig,
    target_return: f32,
) -> Result<Vec<TrajectoryRecord>> {
    let episodes = data.episodes("train")?;
    // each trajectory scored once, then best outcome first, ties by instruction id
    let mut experts = episodes
        .iter()
        .map(|e| expert_trajectory(e, sim).map(|t| (t.conditioning_return(), t)))
        .collect::<vlngpt_policy::Result<Vec<_>>>()?;
    experts
        .sort_by(|(ra, a), (rb, b)| rb.total_cmp(ra).then(a.episode.episode.instr_id.cmp(&b.episode.episode.instr_id)));
    Ok(experts
        .iter()
        .take(n)
        .enumerate()
        .map(|(i, (_, t))| {
            TrajectoryRecord::from_trajectory(
                t,
                RecordKey {
                    actor_id: "offline-seed".into(),
                    sequence: i as u64 + 1,
                    policy_version: 0,
                    target_return,
                    offline: true,
                },
            )
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relabelling_is_named_in_configuration_files_and_defaults_to_spl() {
        let config = OnlineConfig { relabel: Relabel::Success, ..OnlineConfig::default() };
        let mut json = serde_json::to_value(&config).expect("serialises");
        assert_eq!(json["relabel"], "success");
        let back: OnlineConfig = serde_json::from_value(json.clone()).expect("reads back");
        assert_eq!(back.relabel, Relabel::Success);
        // a file written before the setting existed relabelled with the SPL
        json.as_object_mut().expect("object").remove("relabel");
        let old: OnlineConfig = serde_json::from_value(json.clone()).expect("reads an older file");
        assert_eq!(old.relabel, Relabel::Spl);
        json["relabel"] = "best".into();
        let err = serde_json::from_value::<OnlineConfig>(json).expect_err("unknown relabelling");
        assert!(err.to_string().contains("unknown relabelling 'best'"), "{err}");
    }
}
