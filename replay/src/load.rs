//! Synthetic load against replay shards, for the load test and the benchmark: `actors`
//! real [`InsertWriter`]s (each with its own stream to every shard, as actor processes
//! have) insert synthetic trajectories stamped with the current policy version, while a
//! learner-side [`ShardSet`] samples under a lag bound and bumps the version every few
//! batches. Afterwards every shard is scanned: each trajectory sent must be stored exactly
//! once.

use std::collections::{BTreeMap, HashSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;
use vlngpt_proto::pb;
use vlngpt_proto::security::ClientSecurity;
use vlngpt_proto::trajectory::{episode_id, EpisodeOutcome, RecordedStep, TrajectoryRecord};

use crate::client::{InsertWriter, ShardInspector, ShardSet};
use crate::error::{Error, Result};
use crate::inspect::Filter;

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// Shard endpoints.
    pub endpoints: Vec<String>,
    /// Concurrent actors.
    pub actors: usize,
    /// Trajectories each actor sends.
    pub per_actor: u64,
    /// Steps per trajectory.
    pub steps: usize,
    /// The sampler's batch.
    pub sample_batch: usize,
    /// The sampler's lag bound.
    pub max_policy_lag: Option<u64>,
    /// Sample batches per policy version.
    pub batches_per_version: u64,
}

/// What happened.
#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    /// Wall time of the insert phase.
    pub seconds: f64,
    /// Trajectories acknowledged as stored.
    pub acked: u64,
    /// Inserts each shard counted.
    pub per_shard_inserts: Vec<u64>,
    /// Acknowledgement latency quantiles (seconds).
    pub ack_p50: f64,
    /// 99th percentile.
    pub ack_p99: f64,
    /// Trajectories sampled while the actors ran.
    pub sampled: u64,
    /// Sampled trajectories per policy lag.
    pub lags: BTreeMap<u64, u64>,
    /// Sampled trajectories beyond the lag bound.
    pub lag_violations: u64,
    /// Trajectories found by scanning every shard.
    pub stored: u64,
    /// Trajectories found more than once.
    pub duplicated: u64,
    /// Trajectories sent but found nowhere.
    pub missing: u64,
}

/// A synthetic trajectory of `steps` steps.
pub fn synthetic_trajectory(actor_id: &str, sequence: u64, version: u64, steps: usize) -> TrajectoryRecord {
    TrajectoryRecord {
        episode_id: episode_id(actor_id, sequence),
        actor_id: actor_id.to_string(),
        sequence,
        policy_version: version,
        instr_id: format!("{}_{}", sequence % 997, sequence % 3),
        scan: "17DRP5sb8fy".into(),
        target_return: 3.0,
        steps: (0..steps)
            .map(|i| RecordedStep {
                viewpoint: format!("{:032x}", (sequence * 7 + i as u64) % 5000),
                heading: 0.3 * i as f64,
                elevation: 0.0,
                candidates: (0..4).map(|c| format!("{:032x}", (sequence + c) % 5000)).collect(),
                action: (i % 5) as u32,
                reward: 0.5,
                log_prob: -1.2,
                entropy: 1.3,
            })
            .collect(),
        outcome: EpisodeOutcome {
            success: sequence.is_multiple_of(2),
            nav_error: 2.0,
            path_length: 9.0,
            total_return: (sequence % 7) as f32 - 2.0,
            spl: 0.4,
        },
        offline: false,
    }
}

/// Runs the load; fails when a writer stops or the acknowledgements do not arrive.
pub async fn run(config: &LoadConfig) -> Result<LoadReport> {
    let security = ClientSecurity::default();
    let cancel = CancellationToken::new();
    let version = Arc::new(AtomicU64::new(1));
    let done = Arc::new(AtomicBool::new(false));
    let shards = ShardSet::new(&config.endpoints, Duration::from_secs(10), &security)?;
    let before: Vec<u64> = shards.info().await.into_iter().map(|i| i.map_or(0, |i| i.inserts)).collect();

    let sampler = {
        let (version, done, batch, lag, per_version) =
            (version.clone(), done.clone(), config.sample_batch, config.max_policy_lag, config.batches_per_version);
        tokio::spawn(async move {
            let mut lags = BTreeMap::new();
            let mut sampled = 0u64;
            let mut calls = 0u64;
            while !done.load(Ordering::Relaxed) {
                let current = version.load(Ordering::Relaxed);
                let (got, _errors) =
                    shards.sample(batch, pb::Sampler::Uniform, current, lag, Duration::from_millis(200)).await;
                for s in &got {
                    *lags.entry(s.lag).or_insert(0u64) += 1;
                }
                sampled += got.len() as u64;
                calls += 1;
                if calls.is_multiple_of(per_version.max(1)) {
                    version.fetch_add(1, Ordering::Relaxed);
                }
                if got.is_empty() {
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
            }
            (sampled, lags)
        })
    };

    let start = Instant::now();
    let mut actors = Vec::with_capacity(config.actors);
    for a in 0..config.actors {
        let writer = InsertWriter::start(&config.endpoints, 64, Duration::from_secs(10), &security, cancel.clone())?;
        let (version, per_actor, steps) = (version.clone(), config.per_actor, config.steps);
        actors.push(tokio::spawn(async move {
            let id = format!("load-{a}");
            for seq in 1..=per_actor {
                let record = synthetic_trajectory(&id, seq, version.load(Ordering::Relaxed), steps);
                writer.send(&record).await?;
            }
            let drained = writer.drain(Duration::from_secs(120)).await;
            let stats = writer.stats().clone();
            writer.close().await;
            if !drained {
                return Err(Error::Transport(format!("actor {id}: acknowledgements missing after 120 s")));
            }
            Ok::<_, Error>(stats)
        }));
    }
    let mut stats = Vec::new();
    for a in actors {
        stats.push(a.await.map_err(|e| Error::Task { what: "a load actor", reason: e.to_string() })??);
    }
    let seconds = start.elapsed().as_secs_f64();
    done.store(true, Ordering::Relaxed);
    let (sampled, lags) = sampler.await.map_err(|e| Error::Task { what: "the load sampler", reason: e.to_string() })?;
    cancel.cancel();

    let merged = crate::latency::LatencyHistogram::default();
    for s in &stats {
        merged.absorb(&s.ack_latency);
    }
    let acked = stats.iter().map(|s| s.acked.load(Ordering::Relaxed)).sum();

    let mut per_shard_inserts = Vec::new();
    let mut seen = HashSet::new();
    let mut report = LoadReport::default();
    for (i, endpoint) in config.endpoints.iter().enumerate() {
        let inspector = ShardInspector::new(endpoint, Duration::from_secs(30), &security)?;
        let info = inspector.info().await?;
        per_shard_inserts.push(info.inserts - before.get(i).copied().unwrap_or(0));
        for e in inspector.scan(&Filter::default()).await? {
            if !e.record.actor_id.starts_with("load-") {
                continue;
            }
            report.stored += 1;
            if !seen.insert((e.record.actor_id.clone(), e.record.sequence)) {
                report.duplicated += 1;
            }
        }
    }
    report.missing = (0..config.actors)
        .flat_map(|a| (1..=config.per_actor).map(move |s| (format!("load-{a}"), s)))
        .filter(|k| !seen.contains(k))
        .count() as u64;
    Ok(LoadReport {
        seconds,
        acked,
        per_shard_inserts,
        ack_p50: merged.quantile(0.5).unwrap_or(0.0),
        ack_p99: merged.quantile(0.99).unwrap_or(0.0),
        sampled,
        lag_violations: config.max_policy_lag.map_or(0, |max| lags.range(max + 1..).map(|(_, n)| n).sum()),
        lags,
        ..report
    })
}
