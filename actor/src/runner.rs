//! The actor loop: a policy thread that rolls out rounds of `slots` episodes with the
//! newest weights, and async tasks that keep the weight subscription, forward finished
//! trajectories to replay and report stats to the learner.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use tch::nn::VarStore;
use tch::Device;
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use vlngpt_common::features::FeatureStore;
use vlngpt_common::r2r::NavEpisode;
use vlngpt_policy::model::VlnGpt;
use vlngpt_policy::rollout::{rollout, RolloutConfig};
use vlngpt_policy::trajectory::{RecordExt, RecordKey, TrajectoryRecord};
use vlngpt_policy::weights::load_unpacked;
use vlngpt_policy::weights::WeightManifest;
use vlngpt_proto::security::SecuritySettings;
use vlngpt_proto::weights::{learner_client, run_subscriber, unpack, ReceivedWeights};
use vlngpt_proto::{pb, SCHEMA_VERSION};
use vlngpt_replay::client::InsertWriter;

use crate::error::{Error, Result};
use crate::metrics::ActorMetrics;

/// Settings of an actor.
#[derive(Debug, Clone)]
pub struct ActorConfig {
    /// Name; the id on the wire adds an incarnation (`name@<start time>`), so a restarted
    /// actor's sequence numbers never collide with its previous life's.
    pub name: String,
    /// Learner endpoint.
    pub learner: String,
    /// Replay shard endpoints.
    pub replay: Vec<String>,
    /// Environment slots stepped together.
    pub slots: usize,
    /// Trajectories buffered per shard before the actor waits for replay.
    pub queue: usize,
    /// Deadline of unary calls.
    pub rpc_timeout: Duration,
    /// How often stats go to the learner.
    pub stats_every: Duration,
    /// Seed of episode order and action sampling.
    pub seed: u64,
    /// Stop after this many episodes.
    pub max_episodes: Option<u64>,
    /// TLS and token for the learner and replay clients.
    pub security: SecuritySettings,
    /// Where to append a line for every trajectory replay acknowledged (an audit trail).
    pub ack_log: Option<std::path::PathBuf>,
}

/// What the actor acts on.
#[derive(Debug)]
pub struct ActorInputs {
    /// Episodes to explore (cycled, reshuffled every pass).
    pub episodes: Vec<Arc<NavEpisode>>,
    /// Instruction embeddings by instr_id.
    pub texts: HashMap<String, Vec<f32>>,
    /// View features.
    pub features: FeatureStore,
}

/// Totals of a finished actor.
#[derive(Debug, Clone, Default)]
pub struct ActorOutcome {
    /// The id used on the wire.
    pub actor_id: String,
    /// Episodes finished.
    pub episodes: u64,
    /// Environment steps.
    pub env_steps: u64,
    /// Successful episodes.
    pub successes: u64,
    /// Trajectories acknowledged by replay.
    pub acknowledged: u64,
    /// Distinct weight versions used.
    pub versions_used: Vec<u64>,
}

/// The wire id of an actor named `name` started now.
pub fn incarnation_id(name: &str) -> String {
    let ms = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis());
    format!("{name}@{ms:x}")
}

/// What the policy thread has done, read by the stats reporter.
#[derive(Debug, Default)]
struct Progress {
    episodes: AtomicU64,
    env_steps: AtomicU64,
    successes: AtomicU64,
    /// Sum of the episodes' conditioning returns, in millionths.
    return_micros: AtomicU64,
    /// Weight version in use.
    version: AtomicU64,
}

struct Policy {
    version: u64,
    /// What the learner shipped with the weights (network, simulator settings, returns).
    manifest: WeightManifest,
    _vs: VarStore,
    model: VlnGpt,
}

fn load_policy(weights: &ReceivedWeights, current: Option<Policy>) -> Result<Policy> {
    let raw = unpack(&weights.data, weights.crc32)?;
    let manifest = WeightManifest::from_snapshot(&raw)
        .map_err(|e| Error::Config(format!("weights version {}: {e}", weights.version)))?;
    if manifest.dtype != weights.dtype {
        return Err(Error::Config(format!(
            "weights version {}: streamed as {} but the manifest says {}",
            weights.version, weights.dtype, manifest.dtype
        )));
    }
    let (vs, model) = match current {
        Some(p) if p.manifest.policy == manifest.policy => (p._vs, p.model),
        _ => {
            let vs = VarStore::new(Device::Cpu);
            let model = VlnGpt::new(&vs.root(), &manifest.policy);
            (vs, model)
        }
    };
    load_unpacked(&vs, &raw)?;
    Ok(Policy { version: weights.version, manifest, _vs: vs, model })
}

/// Runs an actor until `cancel` fires or it has done `max_episodes`.
pub async fn run(
    config: ActorConfig,
    inputs: ActorInputs,
    metrics_listener: Option<TcpListener>,
    cancel: CancellationToken,
) -> Result<ActorOutcome> {
    if inputs.episodes.is_empty() || config.slots == 0 {
        return Err(Error::Config("an actor needs episodes and at least one slot".into()));
    }
    let security = config.security.client().map_err(|e| Error::Config(e.to_string()))?;
    let actor_id = incarnation_id(&config.name);
    let metrics = ActorMetrics::new(&actor_id);
    let local = cancel.child_token();
    vlngpt_proto::telemetry::spawn_metrics(metrics_listener, metrics.registry.clone(), local.clone());
    let (weights_tx, weights_rx) = watch::channel::<Option<Arc<ReceivedWeights>>>(None);
    let subscriber = tokio::spawn(run_subscriber(
        config.learner.clone(),
        actor_id.clone(),
        weights_tx,
        security.clone(),
        local.clone(),
    ));
    let writer = Arc::new(InsertWriter::start_with_ack_log(
        &config.replay,
        config.queue,
        config.rpc_timeout,
        &security,
        local.clone(),
        config.ack_log.as_deref(),
    )?);
    let (traj_tx, mut traj_rx) = mpsc::channel::<TrajectoryRecord>(config.slots * 2);
    let forwarder = {
        let writer = writer.clone();
        let forward_cancel = local.clone();
        tokio::spawn(async move {
            while let Some(record) = traj_rx.recv().await {
                if let Err(e) = writer.send(&record).await {
                    if !forward_cancel.is_cancelled() {
                        tracing::error!(error = %e, "cannot queue a trajectory for replay");
                    }
                    break;
                }
            }
        })
    };

    let counters = Arc::new(Progress::default());
    let reporter = {
        let client = learner_client(&config.learner, config.rpc_timeout, &security).map_err(Error::Config)?;
        let (id, every, timeout, c) = (actor_id.clone(), config.stats_every, config.rpc_timeout, local.clone());
        let counters = counters.clone();
        let metrics = metrics.clone();
        let writer = writer.clone();
        tokio::spawn(async move {
            let started = Instant::now();
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(every) => {}
                    _ = c.cancelled() => return,
                }
                let (episodes, steps, successes, version) = (
                    counters.episodes.load(Ordering::Relaxed),
                    counters.env_steps.load(Ordering::Relaxed),
                    counters.successes.load(Ordering::Relaxed),
                    counters.version.load(Ordering::Relaxed),
                );
                let buffered = writer.stats().pending.load(Ordering::Relaxed);
                metrics.buffered.set(buffered as i64);
                metrics.healthy_shards.set(writer.shard_health().iter().filter(|h| **h).count() as i64);
                metrics.rerouted.set(writer.stats().rerouted.load(Ordering::Relaxed) as i64);
                let mut req = tonic::Request::new(pb::ActorStats {
                    schema_version: SCHEMA_VERSION,
                    actor_id: id.clone(),
                    policy_version: version,
                    episodes,
                    env_steps: steps,
                    success_rate: if episodes > 0 { successes as f64 / episodes as f64 } else { 0.0 },
                    mean_return: if episodes > 0 {
                        counters.return_micros.load(Ordering::Relaxed) as f64 / 1e6 / episodes as f64
                    } else {
                        0.0
                    },
                    steps_per_second: steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
                    buffered,
                });
                req.set_timeout(timeout);
                if let Err(status) = client.clone().report_actor_stats(req).await {
                    tracing::debug!(%status, "stats report failed");
                }
            }
        })
    };

    let policy_cancel = local.clone();
    let thread_counters = counters.clone();
    let thread_metrics = metrics.clone();
    let thread_config = config.clone();
    let thread_id = actor_id.clone();
    let outcome = tokio::task::spawn_blocking(move || -> Result<ActorOutcome> {
        let ActorInputs { episodes, texts, features } = inputs;
        let mut rng = Pcg64Mcg::seed_from_u64(thread_config.seed);
        let mut order: Vec<usize> = (0..episodes.len()).collect();
        order.shuffle(&mut rng);
        let mut cursor = 0usize;
        let mut policy: Option<Policy> = None;
        let mut sequence = 0u64;
        let mut round = 0u64;
        let mut out = ActorOutcome { actor_id: thread_id.clone(), ..ActorOutcome::default() };
        while !policy_cancel.is_cancelled() {
            if thread_config.max_episodes.is_some_and(|m| out.episodes >= m) {
                break;
            }
            let newest = weights_rx.borrow().clone();
            if let Some(w) = newest.filter(|w| policy.as_ref().is_none_or(|p| w.version > p.version)) {
                match load_policy(&w, policy.take()) {
                    Ok(p) => {
                        tracing::info!(actor = %thread_id, version = p.version, "policy loaded");
                        thread_metrics.policy_version.set(p.version as i64);
                        thread_counters.version.store(p.version, Ordering::Relaxed);
                        out.versions_used.push(p.version);
                        policy = Some(p);
                    }
                    Err(e) => {
                        tracing::error!(version = w.version, error = %e, "cannot load weights; keeping the previous ones");
                    }
                }
            }
            let Some(p) = policy.as_ref() else {
                std::thread::sleep(Duration::from_millis(50));
                continue;
            };
            let mut chunk = Vec::with_capacity(thread_config.slots);
            while chunk.len() < thread_config.slots {
                if cursor == order.len() {
                    order.shuffle(&mut rng);
                    cursor = 0;
                }
                chunk.push(episodes[order[cursor]].clone());
                cursor += 1;
            }
            tch::manual_seed((thread_config.seed ^ round.wrapping_mul(0x9E37_79B9)) as i64);
            round += 1;
            let started = Instant::now();
            let rollout_config = RolloutConfig {
                batch_size: thread_config.slots,
                target_return: p.manifest.exploration_return,
                greedy: false,
                sim: p.manifest.sim,
                zero_text: false,
                progress: false,
            };
            let result = tch::no_grad(|| rollout(&p.model, &chunk, &texts, &features, &rollout_config, Device::Cpu))?;
            let mut steps = 0u64;
            let mut successes = 0u64;
            let mut return_micros = 0u64;
            for t in &result.trajectories {
                sequence += 1;
                let record = TrajectoryRecord::from_trajectory(
                    t,
                    RecordKey {
                        actor_id: thread_id.clone(),
                        sequence,
                        policy_version: p.version,
                        target_return: p.manifest.exploration_return,
                        offline: false,
                    },
                );
                steps += record.steps.len() as u64;
                successes += u64::from(record.outcome.success);
                return_micros += (f64::from(record.conditioning_return()) * 1e6).round() as u64;
                if traj_tx.blocking_send(record).is_err() {
                    return Ok(out);
                }
            }
            let n = result.trajectories.len() as u64;
            out.episodes += n;
            out.env_steps += steps;
            out.successes += successes;
            thread_counters.episodes.fetch_add(n, Ordering::Relaxed);
            thread_counters.env_steps.fetch_add(steps, Ordering::Relaxed);
            thread_counters.successes.fetch_add(successes, Ordering::Relaxed);
            thread_counters.return_micros.fetch_add(return_micros, Ordering::Relaxed);
            thread_metrics.episodes.inc_by(n);
            thread_metrics.env_steps.inc_by(steps);
            thread_metrics.successes.inc_by(successes);
            thread_metrics.steps_per_second.set(steps as f64 / started.elapsed().as_secs_f64().max(1e-9));
            thread_metrics.success_rate.set(successes as f64 / n.max(1) as f64);
            let newest = weights_rx.borrow().as_ref().map_or(0, |w| w.version);
            thread_metrics.policy_lag.set(newest.saturating_sub(p.version) as i64);
        }
        Ok(out)
    })
    .await
    .map_err(|e| Error::Task { what: "the policy thread", reason: e.to_string() })?;
    // finished (or cancelled): hand over what is buffered, then stop the tasks
    let _ = forwarder.await;
    if !cancel.is_cancelled() {
        writer.drain(Duration::from_secs(30)).await;
    }
    local.cancel();
    let _ = reporter.await;
    let _ = subscriber.await;
    let mut outcome = outcome?;
    outcome.acknowledged = writer.stats().acked.load(Ordering::Relaxed);
    outcome.versions_used.dedup();
    Ok(outcome)
}
