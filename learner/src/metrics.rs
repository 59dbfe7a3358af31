//! Prometheus metrics of the learner, served on `/metrics`.

use prometheus::{Gauge, Histogram, HistogramOpts, IntCounter, IntGauge, Registry};

const STATIC: &str = "static metric definitions are valid";

/// The learner's metrics.
#[derive(Debug, Clone)]
pub struct LearnerMetrics {
    /// The registry served on `/metrics`.
    pub registry: Registry,
    /// Training steps taken.
    pub steps: IntCounter,
    /// Training steps per second (recent).
    pub steps_per_second: Gauge,
    /// Loss of the last step.
    pub loss: Gauge,
    /// Policy entropy of the last step.
    pub entropy: Gauge,
    /// Entropy temperature λ.
    pub temperature: Gauge,
    /// Newest published weight version.
    pub weight_version: IntGauge,
    /// Compressed bytes of the newest snapshot.
    pub weight_bytes: IntGauge,
    /// Open weight streams.
    pub subscribers: IntGauge,
    /// Actors that reported.
    pub actors: IntGauge,
    /// Policy lag of the trajectories trained on.
    pub policy_lag: Histogram,
    /// Policy lag reported by actors.
    pub actor_lag: Histogram,
    /// Sample requests that came back short or failed.
    pub sample_failures: IntCounter,
    /// Trajectories in replay, as the shards' latest sample responses said.
    pub replay_size: IntGauge,
    /// Shard calls of a sample that failed or timed out (that shard was skipped).
    pub replay_shard_errors: IntCounter,
    /// Shards that failed the latest sample (skipped until they answer again).
    pub replay_shards_skipped: IntGauge,
}

impl LearnerMetrics {
    /// Creates and registers the metrics.
    pub fn new() -> Self {
        let registry = Registry::new_custom(Some("vlngpt_learner".into()), None).expect(STATIC);
        let reg = |c: Box<dyn prometheus::core::Collector>| registry.register(c).expect(STATIC);
        let counter = |n: &str, h: &str| {
            let c = IntCounter::new(n, h).expect(STATIC);
            reg(Box::new(c.clone()));
            c
        };
        let gauge = |n: &str, h: &str| {
            let g = Gauge::new(n, h).expect(STATIC);
            reg(Box::new(g.clone()));
            g
        };
        let igauge = |n: &str, h: &str| {
            let g = IntGauge::new(n, h).expect(STATIC);
            reg(Box::new(g.clone()));
            g
        };
        let lag = |n: &str, h: &str| {
            let buckets = vec![0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 13.0, 21.0];
            let x = Histogram::with_opts(HistogramOpts::new(n, h).buckets(buckets)).expect(STATIC);
            reg(Box::new(x.clone()));
            x
        };
        Self {
            steps: counter("steps_total", "training steps"),
            steps_per_second: gauge("steps_per_second", "training steps per second"),
            loss: gauge("loss", "loss of the last step"),
            entropy: gauge("entropy", "policy entropy of the last step"),
            temperature: gauge("temperature", "entropy temperature lambda"),
            weight_version: igauge("weight_version", "newest published weight version"),
            weight_bytes: igauge("weight_bytes", "compressed bytes of the newest snapshot"),
            subscribers: igauge("weight_subscribers", "open weight streams"),
            actors: igauge("actors", "actors that reported stats"),
            policy_lag: lag("policy_lag", "policy lag of trajectories trained on (versions)"),
            actor_lag: lag("actor_policy_lag", "policy lag reported by actors (versions)"),
            sample_failures: counter("sample_failures_total", "sample requests that failed or came back empty"),
            replay_size: igauge("replay_size", "trajectories in replay (from the shards' sample responses)"),
            replay_shard_errors: counter(
                "replay_shard_errors_total",
                "sample calls to a replay shard that failed (skipped)",
            ),
            replay_shards_skipped: igauge("replay_shards_skipped", "replay shards that failed the latest sample"),
            registry,
        }
    }
}

impl Default for LearnerMetrics {
    fn default() -> Self {
        Self::new()
    }
}
