//! Prometheus metrics of a replay shard, served on `/metrics`.

use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Opts, Registry};

/// The shard's metrics, registered in their own registry.
#[derive(Debug, Clone)]
pub struct ReplayMetrics {
    /// The registry served on `/metrics`.
    pub registry: Registry,
    /// Items stored.
    pub size: IntGauge,
    /// Compressed bytes in memory.
    pub bytes: IntGauge,
    /// Bytes the stored trajectories take once decoded (what the byte capacity bounds).
    pub decoded_bytes: IntGauge,
    /// Inserts refused: a field out of limits, or a sequence whose state is unknown.
    pub refused_inserts: IntCounter,
    /// Accepted inserts.
    pub inserts: IntCounter,
    /// Dropped duplicates.
    pub duplicates: IntCounter,
    /// Items sampled.
    pub samples: IntCounter,
    /// Inserts that waited on the rate limiter.
    pub insert_waits: IntCounter,
    /// Samples that waited on the rate limiter or the lag bound.
    pub sample_waits: IntCounter,
    /// Rejected messages.
    pub rejected: IntCounter,
    /// Insert batches slowed down by the per-actor rate limit.
    pub throttled: IntCounter,
    /// Insert streams refused because too many were open.
    pub refused_streams: IntCounter,
    /// Insert streams open now.
    pub insert_streams: IntGauge,
    /// Insert streams closed for sending nothing past the idle deadline.
    pub idle_streams: IntCounter,
    /// Insert batches refused because the log could not be written (disk full, I/O error).
    pub log_errors: IntCounter,
    /// 1 while the log accepts writes, 0 while inserts are refused.
    pub log_writable: IntGauge,
    /// Damaged ranges, missing segments and stray files found when the shard opened.
    pub recovery_problems: IntGauge,
    /// `Info` requests served.
    pub info_requests: IntCounter,
    /// Policy lag of sampled items.
    pub sampled_lag: Histogram,
}

const STATIC: &str = "static metric definitions are valid";

impl ReplayMetrics {
    /// Creates and registers the metrics, labelled with the shard's name.
    pub fn new(shard: &str) -> Self {
        let registry = Registry::new_custom(Some("vlngpt_replay".into()), None).expect(STATIC);
        let opts = |name: &str, help: &str| Opts::new(name, help).const_label("shard", shard);
        let gauge = |name: &str, help: &str| {
            let g = IntGauge::with_opts(opts(name, help)).expect(STATIC);
            registry.register(Box::new(g.clone())).expect(STATIC);
            g
        };
        let counter = |name: &str, help: &str| {
            let c = IntCounter::with_opts(opts(name, help)).expect(STATIC);
            registry.register(Box::new(c.clone())).expect(STATIC);
            c
        };
        let sampled_lag = Histogram::with_opts(
            HistogramOpts::new("sampled_policy_lag", "policy lag of sampled trajectories (versions)")
                .const_label("shard", shard)
                .buckets(vec![0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 13.0, 21.0]),
        )
        .expect(STATIC);
        registry.register(Box::new(sampled_lag.clone())).expect(STATIC);
        Self {
            size: gauge("size", "trajectories stored"),
            bytes: gauge("bytes", "compressed bytes in memory"),
            decoded_bytes: gauge("decoded_bytes", "bytes the stored trajectories take once decoded"),
            refused_inserts: counter("refused_inserts_total", "inserts refused: out of limits or of unknown state"),
            inserts: counter("inserts_total", "accepted inserts"),
            duplicates: counter("duplicate_inserts_total", "retried inserts dropped as duplicates"),
            samples: counter("samples_total", "trajectories sampled"),
            insert_waits: counter("insert_waits_total", "inserts that waited on the rate limiter"),
            sample_waits: counter("sample_waits_total", "samples that waited on the rate limiter or lag bound"),
            rejected: counter("rejected_messages_total", "messages rejected as invalid"),
            throttled: counter("throttled_insert_batches_total", "insert batches slowed by the per-actor rate limit"),
            refused_streams: counter("refused_insert_streams_total", "insert streams refused: too many open"),
            insert_streams: gauge("insert_streams", "insert streams open"),
            info_requests: counter("info_requests_total", "Info requests served"),
            idle_streams: counter("idle_insert_streams_closed_total", "insert streams closed for being idle"),
            log_errors: counter("log_errors_total", "insert batches refused: the log could not be written"),
            log_writable: gauge("log_writable", "1 while the log accepts writes"),
            recovery_problems: gauge("recovery_problems", "damage found in the log at open"),
            sampled_lag,
            registry,
        }
    }
}
