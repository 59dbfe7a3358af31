//! The command line of a replay shard, shared by `vlngpt replay serve` and the
//! libtorch-free `vlngpt-replay` binary: the arguments, and serving until SIGTERM or
//! Ctrl-C.

use std::path::PathBuf;

use vlngpt_proto::security::SecurityArgs;

use crate::config::ShardConfig;
use crate::error::{Error, Result};
use crate::rate_limiter::RateLimiterConfig;
use crate::wal::SyncPolicy;

/// Arguments of `vlngpt replay serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// `/metrics` and `/healthz` listen address.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Shard name (in info and metrics).
    #[arg(long, default_value = "replay-0")]
    pub name: String,
    /// Segment directory (durable); omit for an in-memory shard.
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Most trajectories held (FIFO eviction).
    #[arg(long, default_value_t = 100_000)]
    pub capacity: u64,
    /// Most compressed bytes held.
    #[arg(long, default_value_t = 1 << 30)]
    pub capacity_bytes: u64,
    /// Segment size in bytes.
    #[arg(long, default_value_t = 64 << 20)]
    pub segment_bytes: u64,
    /// When to fsync: always, never, or an interval such as 100ms.
    #[arg(long, default_value = "always")]
    pub sync: SyncPolicy,
    /// Trajectories needed before sampling.
    #[arg(long, default_value_t = 1)]
    pub min_size: u64,
    /// Target samples per insert (free when omitted).
    #[arg(long)]
    pub samples_per_insert: Option<f64>,
    /// Allowed deviation from the ratio, in samples.
    #[arg(long, default_value_t = 64.0)]
    pub error_buffer: f64,
    /// Most inserts per second accepted from one actor (its stream is slowed down beyond).
    #[arg(long, default_value_t = 2000.0)]
    pub max_inserts_per_actor: f64,
    /// Most insert streams open at once (further ones are refused).
    #[arg(long, default_value_t = ShardConfig::default().max_insert_streams)]
    pub max_insert_streams: usize,
    /// Insert streams that send nothing for this long are closed, freeing their slot.
    #[arg(long, default_value_t = ShardConfig::default().insert_idle_timeout_ms)]
    pub insert_idle_timeout_ms: u64,
    /// Most actors whose idempotency watermarks are kept (the least recently heard from are
    /// forgotten beyond it).
    #[arg(long, default_value_t = ShardConfig::default().max_watermarks)]
    pub max_watermarks: usize,
    /// TLS and token.
    #[command(flatten)]
    pub security: SecurityArgs,
}

impl ServeArgs {
    /// The shard's configuration.
    pub fn config(&self) -> ShardConfig {
        ShardConfig {
            name: self.name.clone(),
            dir: self.dir.clone(),
            capacity: self.capacity,
            capacity_bytes: self.capacity_bytes,
            segment_bytes: self.segment_bytes,
            sync: self.sync,
            rate: RateLimiterConfig {
                min_size: self.min_size,
                samples_per_insert: self.samples_per_insert,
                error_buffer: self.error_buffer,
            },
            max_inserts_per_actor: Some(self.max_inserts_per_actor),
            max_insert_streams: self.max_insert_streams,
            insert_idle_timeout_ms: self.insert_idle_timeout_ms,
            max_watermarks: self.max_watermarks,
            ..ShardConfig::default()
        }
    }
}

/// Serves a shard until SIGTERM or Ctrl-C: prints `replay shard <name> listening on
/// <address>` once bound, then runs [`crate::server::run`].
pub fn serve(args: &ServeArgs) -> Result<()> {
    let config = args.config();
    let security = args.security.settings().map_err(Error::Config)?;
    config.validate().map_err(|e| Error::Config(format!("replay settings: {e}")))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::Transport(format!("starting the async runtime: {e}")))?;
    rt.block_on(async {
        let cancel = vlngpt_proto::transport::cancel_on_shutdown_signal();
        let bind = |addr: String| async move {
            let mapped = vlngpt_proto::transport::mapped_address(&addr);
            tokio::net::TcpListener::bind(&mapped)
                .await
                .map_err(|e| Error::Transport(format!("binding {addr} (as {mapped}): {e}")))
        };
        let listener = bind(args.listen.clone()).await?;
        let metrics = match &args.metrics_listen {
            Some(a) => Some(bind(a.clone()).await?),
            None => None,
        };
        let addr = listener.local_addr().map_err(|e| Error::Transport(e.to_string()))?;
        println!("replay shard {} listening on {addr}", args.name);
        crate::server::run(config, security, listener, metrics, cancel).await
    })
}
