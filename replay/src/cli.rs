//! The command line of a replay shard, shared by `vlngpt replay serve`/`verify` and the
//! libtorch-free `vlngpt-replay` binary: the arguments, serving until SIGTERM or Ctrl-C,
//! and the offline check of a segment directory.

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
    /// Most bytes held, counted as the trajectories take once decoded (FIFO eviction).
    #[arg(long, default_value_t = ShardConfig::default().capacity_bytes)]
    pub capacity_bytes: u64,
    /// Largest trajectory accepted, in bytes once decoded (larger ones are refused).
    #[arg(long, default_value_t = ShardConfig::default().max_trajectory_bytes)]
    pub max_trajectory_bytes: u64,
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
    /// Insert streams that store nothing new for this long are closed, freeing their slot.
    #[arg(long, default_value_t = ShardConfig::default().insert_idle_timeout_ms)]
    pub insert_idle_timeout_ms: u64,
    /// Most insert streams one connection may hold open.
    #[arg(long, default_value_t = ShardConfig::default().max_streams_per_peer)]
    pub max_streams_per_peer: usize,
    /// Most insert streams that may start with one actor id at once.
    #[arg(long, default_value_t = ShardConfig::default().max_streams_per_actor)]
    pub max_streams_per_actor: usize,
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
            max_trajectory_bytes: self.max_trajectory_bytes,
            max_streams_per_peer: self.max_streams_per_peer,
            max_streams_per_actor: self.max_streams_per_actor,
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

/// Arguments of `replay verify`.
#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// The shard's segment directory (read only: safe on a running shard's directory).
    #[arg(long)]
    pub dir: PathBuf,
}

/// Checks a segment directory with the same reader as a shard's recovery, so what it
/// reports is exactly what a shard opened on the directory would skip; prints a line per
/// segment and per problem. Returns whether the log is clean. The log is streamed
/// ([`crate::recovery::LogStream`]): each item is decoded to validate it and dropped, so a
/// log of any size is checked in memory bounded by the size of a segment.
pub fn verify(args: &VerifyArgs) -> Result<bool> {
    let log =
        crate::recovery::stream_log_dir(&args.dir, false, |_| Ok::<_, Error>(std::ops::ControlFlow::Continue(())))?;
    for s in &log.segments {
        let status = if s.is_clean() { "ok" } else { "DAMAGED" };
        println!(
            "{:<8} {} ({} bytes, {} valid; {} items, {} watermark records)",
            status,
            s.path.display(),
            s.file_bytes,
            s.valid_bytes,
            s.items,
            s.watermarks
        );
        for d in &s.frame_damage {
            let what = if d.tail { "a damaged tail: nothing readable after it" } else { "reading resumes after it" };
            println!("         at byte {}: {} ({} bytes skipped, {what})", d.offset, d.reason, d.end - d.offset);
        }
        for d in &s.record_damage {
            println!("         record at byte {}: {}", d.offset, d.reason);
        }
        if s.voided > 0 {
            println!("         {} item(s) in a range declared void (never acknowledged)", s.voided);
        }
    }
    for n in &log.missing {
        println!("MISSING  segment {n} (the log's headers expect it; its items are lost)");
    }
    for n in &log.vanished {
        println!("GONE     segment {n} (deleted while being read, as a running shard deletes old segments)");
    }
    for p in &log.strays {
        println!("STRAY    {} (not a segment of this log; serve leaves it alone)", p.display());
    }
    let bad = log.problems();
    println!(
        "{} segment(s), {} trajectories, {} duplicate records, {} problem(s)",
        log.segments.len(),
        log.items,
        log.duplicates,
        bad
    );
    if bad > 0 {
        println!(
            "serve recovers these {} trajectories, copies damaged segments to {}/ and cuts off the newest segment's damaged tail",
            log.items,
            crate::recovery::QUARANTINE
        );
    }
    Ok(bad == 0)
}

/// How log lines are written to stderr (`--log-format`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines; coloured only on a terminal, and never with `NO_COLOR` set.
    #[default]
    Text,
    /// One JSON object a line (timestamp, level, target, fields), for log pipelines.
    Json,
}

/// Whether text logs get colour: stderr is a terminal and `NO_COLOR` is unset or empty
/// (<https://no-color.org>). Pods, files and pipes get plain text.
pub fn colour_logs() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// Sets up logging to stderr for a vlngpt binary: `level` in tracing's filter syntax
/// (`RUST_LOG` overrides it), in `format`.
pub fn init_logging(level: &str, format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    let logs = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match format {
        LogFormat::Text => logs.with_ansi(colour_logs()).init(),
        LogFormat::Json => logs.json().with_current_span(false).with_span_list(false).init(),
    }
}
