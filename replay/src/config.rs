//! Shard configuration.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::faults::FaultInjector;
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
    /// Most bytes held, counted as the stored trajectories take once decoded (what a
    /// learner sampling them holds), not as compressed.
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
    /// Most inserts per second from one actor id (`None`: unlimited).
    #[serde(default)]
    pub max_inserts_per_actor: Option<f64>,
    /// Most insert streams open at once.
    #[serde(default = "default_max_insert_streams")]
    pub max_insert_streams: usize,
    /// An insert stream that sends nothing for this long is closed (its slot freed); the
    /// actor's writer reopens one when it has data again.
    #[serde(default = "default_insert_idle_timeout_ms")]
    pub insert_idle_timeout_ms: u64,
    /// Most actors whose idempotency watermarks are kept; beyond it, the actors heard from
    /// least recently are forgotten (actor ids carry a start time, so an id that restarted
    /// never comes back). A forgotten actor's retried insert would be stored again.
    #[serde(default = "default_max_watermarks")]
    pub max_watermarks: usize,
    /// Largest trajectory accepted, in bytes once decoded
    /// ([`vlngpt_proto::trajectory::TrajectoryRecord::decoded_bytes`]); larger ones are
    /// refused naming both sizes. The default holds about 60 times the longest real episode.
    #[serde(default = "default_max_trajectory_bytes")]
    pub max_trajectory_bytes: u64,
    /// Most insert streams one connection (peer address) may hold open.
    #[serde(default = "default_max_streams_per_peer")]
    pub max_streams_per_peer: usize,
    /// Most insert streams that may start with one actor id at once.
    #[serde(default = "default_max_streams_per_actor")]
    pub max_streams_per_actor: usize,
    /// Injected log faults (tests only; never configured from files).
    #[serde(skip)]
    pub faults: Option<FaultInjector>,
}

fn default_max_insert_streams() -> usize {
    1024
}

fn default_insert_idle_timeout_ms() -> u64 {
    60_000
}

fn default_max_watermarks() -> usize {
    4096
}

fn default_max_trajectory_bytes() -> u64 {
    2 << 20
}

fn default_max_streams_per_peer() -> usize {
    8
}

fn default_max_streams_per_actor() -> usize {
    4
}

/// Bytes one watermark entry can take in the JSON record: an actor id of at most
/// `MAX_ID_LEN` bytes, each escaped to at most six, the quotes, a colon, the high
/// sequence and the window's words (20 digits and a comma each) in brackets.
const WATERMARK_ENTRY_BYTES: usize =
    6 * vlngpt_proto::convert::MAX_ID_LEN + 32 + 21 * (crate::watermark::WINDOW as usize / 64);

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
            max_inserts_per_actor: None,
            max_insert_streams: default_max_insert_streams(),
            insert_idle_timeout_ms: default_insert_idle_timeout_ms(),
            max_watermarks: default_max_watermarks(),
            max_trajectory_bytes: default_max_trajectory_bytes(),
            max_streams_per_peer: default_max_streams_per_peer(),
            max_streams_per_actor: default_max_streams_per_actor(),
            faults: None,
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
        if let Some(r) = self.max_inserts_per_actor {
            if !(r.is_finite() && r > 0.0) {
                return Err(format!("max_inserts_per_actor must be positive, got {r}"));
            }
        }
        if self.max_insert_streams == 0 {
            return Err("max_insert_streams must be positive".into());
        }
        if self.max_streams_per_peer == 0 || self.max_streams_per_actor == 0 {
            return Err("max_streams_per_peer and max_streams_per_actor must be positive".into());
        }
        if self.max_trajectory_bytes < 4096 {
            return Err(format!("max_trajectory_bytes must be at least 4096, got {}", self.max_trajectory_bytes));
        }
        if self.insert_idle_timeout_ms < 100 {
            return Err(format!("insert_idle_timeout_ms must be at least 100, got {}", self.insert_idle_timeout_ms));
        }
        // the pruned map may grow by an eighth before it is cut back
        let most = self.max_watermarks + self.max_watermarks / 8;
        if self.max_watermarks == 0 || most * WATERMARK_ENTRY_BYTES > crate::wal::MAX_RECORD_BYTES as usize {
            return Err(format!(
                "max_watermarks must be in 1..={} (the watermarks record must fit the log's record limit)",
                crate::wal::MAX_RECORD_BYTES as usize / WATERMARK_ENTRY_BYTES * 8 / 9
            ));
        }
        self.rate.validate()
    }
}
