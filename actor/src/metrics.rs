//! Prometheus metrics of an actor, served on `/metrics`.

use prometheus::{Gauge, IntCounter, IntGauge, Registry};

const STATIC: &str = "static metric definitions are valid";

/// The actor's metrics.
#[derive(Debug, Clone)]
pub struct ActorMetrics {
    /// The registry served on `/metrics`.
    pub registry: Registry,
    /// Environment steps.
    pub env_steps: IntCounter,
    /// Finished episodes.
    pub episodes: IntCounter,
    /// Successful episodes.
    pub successes: IntCounter,
    /// Environment steps per second (last round).
    pub steps_per_second: Gauge,
    /// Success rate of the last round.
    pub success_rate: Gauge,
    /// Weight version in use.
    pub policy_version: IntGauge,
    /// Versions behind the newest one received.
    pub policy_lag: IntGauge,
    /// Trajectories waiting for replay's acknowledgement.
    pub buffered: IntGauge,
    /// Replay shards taking inserts, as this actor's writer knows.
    pub healthy_shards: IntGauge,
    /// Trajectories sent to another shard because their first choice was unhealthy.
    pub rerouted: IntGauge,
}

impl ActorMetrics {
    /// Creates and registers the metrics, labelled with the actor's id.
    pub fn new(actor_id: &str) -> Self {
        let registry = Registry::new_custom(Some("vlngpt_actor".into()), None).expect(STATIC);
        let reg = |c: Box<dyn prometheus::core::Collector>| registry.register(c).expect(STATIC);
        let opts = |n: &str, h: &str| prometheus::Opts::new(n, h).const_label("actor", actor_id);
        let counter = |n: &str, h: &str| {
            let c = IntCounter::with_opts(opts(n, h)).expect(STATIC);
            reg(Box::new(c.clone()));
            c
        };
        let gauge = |n: &str, h: &str| {
            let g = Gauge::with_opts(opts(n, h)).expect(STATIC);
            reg(Box::new(g.clone()));
            g
        };
        let igauge = |n: &str, h: &str| {
            let g = IntGauge::with_opts(opts(n, h)).expect(STATIC);
            reg(Box::new(g.clone()));
            g
        };
        Self {
            env_steps: counter("env_steps_total", "environment steps"),
            episodes: counter("episodes_total", "finished episodes"),
            successes: counter("successes_total", "successful episodes"),
            steps_per_second: gauge("steps_per_second", "environment steps per second"),
            success_rate: gauge("success_rate", "success rate of the last round of episodes"),
            policy_version: igauge("policy_version", "weight version in use"),
            policy_lag: igauge("policy_lag", "versions behind the newest received"),
            buffered: igauge("buffered_trajectories", "trajectories not yet acknowledged by replay"),
            healthy_shards: igauge("replay_shards_healthy", "replay shards taking inserts (as the writer knows)"),
            rerouted: igauge("rerouted_trajectories", "trajectories sent past an unhealthy first-choice shard"),
            registry,
        }
    }
}
