//! Shard configuration.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::rate_limiter::RateLimiterConfig;
use crate::wal::SyncPolicy;

/// Settings of one replay shard.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ShardConfig {
    /// Name reported in info and metrics.
    pub name: String,
    /// Directory of the segment files; `None` keeps the shard in memory only.
    pub dir: Option<PathBuf>,
    /// Most trajectories held; the oldest are evicted first.
    pub capacity: u64,
    /// Most compressed bytes held.
    pub capacity_bytes: u64,
    /// Segment size at which a new segment starts.
    pub segment_bytes: u64,
    /// When appended records are synced.
    pub sync: SyncPolicy,
    /// The rate limiter.
    pub rate: RateLimiterConfig,
    /// Softmax temperature of the return-prioritized sampler.
    pub priority_temperature: f64,
    /// Seed of the sampling generator.
    pub seed: u64,
}

impl Default for ShardConfig {
    fn default() -> Self {
        Self {
            name: "replay-0".into(),
            dir: None,
            capacity: 100_000,
            capacity_bytes: 1 << 30,
            segment_bytes: 64 << 20,
            sync: SyncPolicy::Always,
            rate: RateLimiterConfig::default(),
            priority_temperature: 1.0,
            seed: 0,
        }
    }
}

impl ShardConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), String> {
        if self.capacity == 0 || self.capacity_bytes == 0 {
            return Err("capacity and capacity_bytes must be positive".into());
        }
        if self.segment_bytes < 1024 {
            return Err("segment_bytes must be at least 1024".into());
        }
        self.rate.validate()
    }
}
