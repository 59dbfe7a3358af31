//! Clients of a set of replay shards.
//!
//! - [`ShardSet`]: sampling for the learner. Each call has a deadline; a batch is split
//!   over the shards in proportion to their sizes (refreshed by `Info`), and a shard that
//!   is down or times out is skipped, so the learner keeps going on the others.
//! - [`InsertWriter`]: inserts for an actor. Each trajectory goes to the first healthy
//!   shard in an order of its own (rendezvous hashing of its episode id), so when a shard
//!   fails its share spreads evenly over the others and comes back when it does. Once
//!   handed to a shard a trajectory stays with it: one task per shard keeps an insert
//!   stream open, and on any failure reconnects with exponential backoff and resends
//!   everything not yet acknowledged (marked as retries; the shard's watermarks drop what
//!   it already stored), so a trajectory is never stored by two shards. The queues are
//!   bounded: when every shard is unreachable long enough, `send` waits instead of growing
//!   memory.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use vlngpt_proto::pb::replay_client::ReplayClient;
use vlngpt_proto::security::{AuthChannel, ClientSecurity};
use vlngpt_proto::trajectory::TrajectoryRecord;
use vlngpt_proto::{pb, MAX_MESSAGE_BYTES, SCHEMA_VERSION};

use crate::error::{Error, Result};

/// A 64-bit mix (splitmix64's finaliser).
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// The shards in the order an episode prefers them (rendezvous hashing: by a mix of the
/// episode id and each shard's index, highest first). Every shard is first for about
/// `1/n` of the episodes, and without one shard its episodes spread evenly over the rest.
pub fn shard_order(episode_id: u64, n: usize) -> Vec<usize> {
    let mut order: Vec<(u64, usize)> = (0..n.max(1)).map(|i| (mix(episode_id ^ mix(i as u64)), i)).collect();
    order.sort_unstable_by(|a, b| b.cmp(a));
    order.into_iter().map(|(_, i)| i).collect()
}

/// The shard an episode goes to while every shard is healthy.
pub fn shard_of(episode_id: u64, n: usize) -> usize {
    shard_order(episode_id, n)[0]
}

/// Splits `total` over shards in proportion to `sizes` (largest remainders); shards with
/// size 0 get nothing. All zero → nothing.
pub fn split_batch(total: usize, sizes: &[u64]) -> Vec<usize> {
    let sum: u64 = sizes.iter().sum();
    if sum == 0 {
        return vec![0; sizes.len()];
    }
    let exact: Vec<f64> = sizes.iter().map(|&s| total as f64 * s as f64 / sum as f64).collect();
    let mut out: Vec<usize> = exact.iter().map(|x| x.floor() as usize).collect();
    let mut order: Vec<usize> = (0..sizes.len()).filter(|&i| sizes[i] > 0).collect();
    order.sort_by(|&a, &b| (exact[b] - exact[b].floor()).total_cmp(&(exact[a] - exact[a].floor())));
    let mut left = total - out.iter().sum::<usize>();
    for i in order.into_iter().cycle() {
        if left == 0 {
            break;
        }
        out[i] += 1;
        left -= 1;
    }
    out
}

/// A lazily connected channel to `endpoint` (`host:port`, with or without a scheme).
pub fn channel(endpoint: &str, connect_timeout: Duration, security: &ClientSecurity) -> Result<AuthChannel> {
    vlngpt_proto::transport::channel(endpoint, connect_timeout, security)
        .map_err(|e| Error::Config(format!("replay {e}")))
}

/// A replay client on `channel` with the shared message limits.
pub fn client(channel: AuthChannel) -> ReplayClient<AuthChannel> {
    ReplayClient::new(channel).max_decoding_message_size(MAX_MESSAGE_BYTES).max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// One sampled trajectory with its policy lag.
#[derive(Debug, Clone)]
pub struct Sampled {
    /// The trajectory.
    pub record: TrajectoryRecord,
    /// Versions between the learner's current one and the trajectory's.
    pub lag: u64,
    /// Its compressed size.
    pub compressed_bytes: usize,
}

/// Learner-side access to every shard.
#[derive(Debug, Clone)]
pub struct ShardSet {
    endpoints: Vec<String>,
    clients: Vec<ReplayClient<AuthChannel>>,
    rpc_timeout: Duration,
    /// Each shard's size as its last response said, and when: batches are split by these,
    /// so a sample costs one round trip per shard (`Info` only for unknown, empty or stale
    /// sizes).
    sizes: Arc<std::sync::Mutex<Vec<Option<KnownSize>>>>,
}

/// A shard's size and when a response said so.
type KnownSize = (u64, std::time::Instant);

/// How long a shard size learnt from a response is trusted.
pub const SIZE_TTL: Duration = Duration::from_secs(5);

impl ShardSet {
    /// Trajectories in every shard whose size a recent response reported (no request).
    pub fn known_size(&self) -> u64 {
        self.sizes.lock().map_or(0, |s| s.iter().flatten().map(|(n, _)| n).sum())
    }

    /// Connects lazily to every endpoint; every call gets `rpc_timeout`.
    pub fn new(endpoints: &[String], rpc_timeout: Duration, security: &ClientSecurity) -> Result<Self> {
        if endpoints.is_empty() {
            return Err(Error::Config("no replay endpoints".into()));
        }
        let clients = endpoints.iter().map(|e| channel(e, rpc_timeout, security).map(client)).collect::<Result<_>>()?;
        let sizes = Arc::new(std::sync::Mutex::new(vec![None; endpoints.len()]));
        Ok(Self { endpoints: endpoints.to_vec(), clients, rpc_timeout, sizes })
    }

    /// The endpoints.
    pub fn endpoints(&self) -> &[String] {
        &self.endpoints
    }

    fn request<T>(&self, message: T, timeout: Duration) -> tonic::Request<T> {
        let mut r = tonic::Request::new(message);
        r.set_timeout(timeout);
        r
    }

    /// `Info` of every shard (`Err` for shards that failed).
    pub async fn info(&self) -> Vec<Result<pb::InfoResponse>> {
        let calls = self.clients.iter().zip(&self.endpoints).map(|(c, e)| {
            let mut c = c.clone();
            let req = self.request(pb::InfoRequest { schema_version: SCHEMA_VERSION }, self.rpc_timeout);
            async move {
                c.info(req)
                    .await
                    .map(tonic::Response::into_inner)
                    .map_err(|status| Error::Peer { endpoint: e.clone(), status: Box::new(status) })
            }
        });
        futures::future::join_all(calls).await
    }

    /// Flushes every shard.
    pub async fn flush(&self) -> Vec<Result<pb::FlushResponse>> {
        let calls = self.clients.iter().zip(&self.endpoints).map(|(c, e)| {
            let mut c = c.clone();
            let req = self.request(pb::FlushRequest { schema_version: SCHEMA_VERSION }, self.rpc_timeout);
            async move {
                c.flush(req)
                    .await
                    .map(tonic::Response::into_inner)
                    .map_err(|status| Error::Peer { endpoint: e.clone(), status: Box::new(status) })
            }
        });
        futures::future::join_all(calls).await
    }

    /// Samples about `batch_size` trajectories over the shards in proportion to their
    /// sizes; shards that fail are skipped (and reported in the second value). `wait`
    /// bounds how long each shard may wait for its rate limiter.
    pub async fn sample(
        &self,
        batch_size: usize,
        sampler: pb::Sampler,
        current_version: u64,
        max_policy_lag: Option<u64>,
        wait: Duration,
    ) -> (Vec<Sampled>, Vec<Error>) {
        let mut errors = Vec::new();
        let mut sizes = self.shard_sizes(&mut errors).await;
        let mut out = Vec::with_capacity(batch_size);
        // a shard that fails mid-batch (its cached size said it was up) leaves a shortfall:
        // the shards that answered are asked for it once more
        for _round in 0..2 {
            let wanted = batch_size - out.len();
            let split = split_batch(wanted, &sizes);
            if wanted == 0 || split.iter().all(|&n| n == 0) {
                break;
            }
            let calls =
                split.iter().enumerate().filter(|(_, &n)| n > 0).map(|(i, &n)| {
                    let c = self.clients[i].clone();
                    let endpoint = self.endpoints[i].clone();
                    async move {
                        (i, self.sample_shard(c, &endpoint, n, sampler, current_version, max_policy_lag, wait).await)
                    }
                });
            let results = futures::future::join_all(calls).await;
            let mut failed = false;
            for (i, result) in results {
                let now = std::time::Instant::now();
                if let Ok(mut cached) = self.sizes.lock() {
                    cached[i] = result.as_ref().ok().map(|r| (r.size, now));
                }
                match result {
                    Ok(resp) => {
                        sizes[i] = resp.size;
                        for (bytes, lag) in
                            resp.trajectories.iter().zip(resp.policy_lags.iter().chain(std::iter::repeat(&0)))
                        {
                            match vlngpt_proto::codec::decode_trajectory(bytes) {
                                Ok((record, _)) => {
                                    out.push(Sampled { record, lag: *lag, compressed_bytes: bytes.len() })
                                }
                                Err(e) => errors.push(Error::Peer {
                                    endpoint: self.endpoints[i].clone(),
                                    status: Box::new(tonic::Status::data_loss(format!("sampled trajectory: {e}"))),
                                }),
                            }
                        }
                    }
                    Err(e) => {
                        failed = true;
                        sizes[i] = 0;
                        errors.push(e);
                    }
                }
            }
            if !failed {
                break;
            }
        }
        (out, errors)
    }
}

impl ShardSet {
    /// Every shard's size: cached from recent responses, else asked with `Info` (a shard
    /// that fails counts as empty for this batch and its error is kept).
    async fn shard_sizes(&self, errors: &mut Vec<Error>) -> Vec<u64> {
        let now = std::time::Instant::now();
        let cached: Vec<Option<u64>> = match self.sizes.lock() {
            Ok(c) => c
                .iter()
                .map(|s| s.filter(|(n, at)| *n > 0 && now.duration_since(*at) < SIZE_TTL).map(|(n, _)| n))
                .collect(),
            Err(_) => vec![None; self.endpoints.len()],
        };
        let asks = cached.iter().enumerate().filter(|(_, s)| s.is_none()).map(|(i, _)| {
            let mut c = self.clients[i].clone();
            let req = self.request(pb::InfoRequest { schema_version: SCHEMA_VERSION }, self.rpc_timeout);
            async move {
                let r = c
                    .info(req)
                    .await
                    .map(tonic::Response::into_inner)
                    .map_err(|status| Error::Peer { endpoint: self.endpoints[i].clone(), status: Box::new(status) });
                (i, r)
            }
        });
        let mut sizes: Vec<u64> = cached.iter().map(|s| s.unwrap_or(0)).collect();
        for (i, r) in futures::future::join_all(asks).await {
            match r {
                Ok(info) => {
                    sizes[i] = info.size;
                    if let Ok(mut c) = self.sizes.lock() {
                        c[i] = Some((info.size, now));
                    }
                }
                Err(e) => errors.push(e),
            }
        }
        sizes
    }

    /// Samples `n` items from one shard. A shard answers with fewer items than asked when
    /// more would pass the message limit; the rest is asked for again.
    #[allow(clippy::too_many_arguments)]
    async fn sample_shard(
        &self,
        mut client: ReplayClient<AuthChannel>,
        endpoint: &str,
        n: usize,
        sampler: pb::Sampler,
        current_version: u64,
        max_policy_lag: Option<u64>,
        wait: Duration,
    ) -> Result<pb::SampleResponse> {
        let mut all: Option<pb::SampleResponse> = None;
        loop {
            let have = all.as_ref().map_or(0, |r| r.trajectories.len());
            let req = self.request(
                pb::SampleRequest {
                    schema_version: SCHEMA_VERSION,
                    batch_size: (n - have) as u32,
                    sampler: sampler as i32,
                    current_version,
                    max_policy_lag,
                    wait_ms: wait.as_millis().min(u128::from(u32::MAX)) as u32,
                },
                wait + self.rpc_timeout,
            );
            let resp = client
                .sample(req)
                .await
                .map_err(|s| Error::Peer { endpoint: endpoint.to_string(), status: Box::new(s) })?
                .into_inner();
            let got = resp.trajectories.len();
            match all.as_mut() {
                None => all = Some(resp),
                Some(a) => {
                    a.trajectories.extend(resp.trajectories);
                    a.policy_lags.extend(resp.policy_lags);
                    a.size = resp.size;
                }
            }
            let total = all.as_ref().map_or(0, |r| r.trajectories.len());
            if got == 0 || total >= n {
                return Ok(all.unwrap_or_default());
            }
        }
    }
}

/// Counters of an [`InsertWriter`].
#[derive(Debug, Default)]
pub struct WriterStats {
    /// Trajectories acknowledged as stored.
    pub acked: AtomicU64,
    /// Acknowledged as duplicates (a resend of something already stored).
    pub duplicates: AtomicU64,
    /// Reconnections after a failure.
    pub reconnects: AtomicU64,
    /// Trajectories queued or in flight.
    pub pending: AtomicU64,
    /// Refused by a shard (invalid, or a retry whose state it cannot tell) and dropped.
    pub refused: AtomicU64,
    /// Trajectories sent to another shard than their first choice (unhealthy or full).
    pub rerouted: AtomicU64,
    /// Time from [`InsertWriter::send`] to the shard's acknowledgement.
    pub ack_latency: crate::latency::LatencyHistogram,
}

/// Actor-side inserts into a set of shards, with fail-over, retry, backoff and bounded
/// queues.
#[derive(Debug)]
pub struct InsertWriter {
    queues: Vec<mpsc::Sender<(pb::InsertRequest, std::time::Instant)>>,
    health: Vec<Arc<ShardHealth>>,
    stats: Arc<WriterStats>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

/// What a writer task knows of its shard: whether it takes inserts now.
#[derive(Debug)]
pub struct ShardHealth {
    endpoint: String,
    healthy: std::sync::atomic::AtomicBool,
}

impl ShardHealth {
    fn set(&self, healthy: bool, why: &str) {
        if self.healthy.swap(healthy, Ordering::AcqRel) != healthy {
            if healthy {
                tracing::info!(endpoint = %self.endpoint, why, "replay shard takes inserts again");
            } else {
                tracing::warn!(endpoint = %self.endpoint, why, "replay shard unhealthy: new trajectories go to the others");
            }
        }
    }

    /// Whether the shard takes inserts, as far as its writer knows.
    pub fn is_healthy(&self) -> bool {
        self.healthy.load(Ordering::Acquire)
    }
}

/// Most unacknowledged inserts per shard stream.
pub const MAX_IN_FLIGHT: usize = 256;

/// How often a `send` that waits for room looks at the shards' health again.
pub const REROUTE_EVERY: Duration = Duration::from_millis(100);

/// A shard that has acknowledged nothing for this long while inserts wait on it counts
/// as unhealthy (hung, or held by its rate limiter) until it acknowledges again.
pub const STALL: Duration = Duration::from_secs(2);

impl InsertWriter {
    /// Starts one writer task per endpoint; each queue holds at most `queue` trajectories.
    pub fn start(
        endpoints: &[String],
        queue: usize,
        rpc_timeout: Duration,
        security: &ClientSecurity,
        cancel: CancellationToken,
    ) -> Result<Self> {
        Self::start_with_ack_log(endpoints, queue, rpc_timeout, security, cancel, None)
    }

    /// As [`InsertWriter::start`], also appending a line `<actor id> <sequence> <shard
    /// endpoint>` to `ack_log` for every trajectory a shard acknowledged as stored (an
    /// audit trail: everything in it must be in replay).
    pub fn start_with_ack_log(
        endpoints: &[String],
        queue: usize,
        rpc_timeout: Duration,
        security: &ClientSecurity,
        cancel: CancellationToken,
        ack_log: Option<&std::path::Path>,
    ) -> Result<Self> {
        let ack_log = match ack_log {
            Some(path) => Some(Arc::new(std::sync::Mutex::new(
                std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(|e| Error::io(path, e))?,
            ))),
            None => None,
        };
        if endpoints.is_empty() {
            return Err(Error::Config("no replay endpoints".into()));
        }
        let stats = Arc::new(WriterStats::default());
        let mut queues = Vec::new();
        let mut health = Vec::new();
        let mut tasks = Vec::new();
        for endpoint in endpoints {
            let ch = channel(endpoint, rpc_timeout, security)?;
            let (tx, rx) = mpsc::channel(queue.max(1));
            queues.push(tx);
            let shard = Arc::new(ShardHealth { endpoint: endpoint.clone(), healthy: true.into() });
            health.push(shard.clone());
            tasks.push(tokio::spawn(shard_writer(
                ShardLink {
                    endpoint: endpoint.clone(),
                    client: client(ch.clone()),
                    health_client: tonic_health::pb::health_client::HealthClient::new(ch),
                    health: shard,
                    rpc_timeout,
                },
                rx,
                stats.clone(),
                ack_log.clone(),
                cancel.clone(),
            )));
        }
        Ok(Self { queues, health, stats, tasks })
    }

    /// Counters.
    pub fn stats(&self) -> &Arc<WriterStats> {
        &self.stats
    }

    /// Whether each shard takes inserts, as far as this writer knows.
    pub fn shard_health(&self) -> Vec<bool> {
        self.health.iter().map(|h| h.is_healthy()).collect()
    }

    /// Queues a trajectory for the first healthy shard in its order ([`shard_order`]) whose
    /// queue has room. When every healthy queue is full (or no shard is healthy) it waits
    /// for room in any of them, routing again every [`REROUTE_EVERY`] as health changes.
    pub async fn send(&self, record: &TrajectoryRecord) -> Result<()> {
        self.queue(record, true, false).await
    }

    /// Queues a trajectory for its first-choice shard only, whatever its health, waiting
    /// while that queue is full: for trajectories sent again after a restart of their
    /// sender (the learner's demonstrations), which must meet their earlier copy's
    /// watermark on the same shard. `retry`: an earlier life of the sender may have sent
    /// it.
    pub async fn send_pinned(&self, record: &TrajectoryRecord, retry: bool) -> Result<()> {
        self.queue(record, false, retry).await
    }

    async fn queue(&self, record: &TrajectoryRecord, fail_over: bool, retry: bool) -> Result<()> {
        let stopped = || Error::Transport("the insert writer has stopped".into());
        let order = shard_order(record.episode_id, self.queues.len());
        let req = pb::InsertRequest {
            schema_version: SCHEMA_VERSION,
            actor_id: record.actor_id.clone(),
            sequence: record.sequence,
            trajectory: Bytes::from(vlngpt_proto::codec::encode_trajectory(record)),
            retry,
        };
        self.stats.pending.fetch_add(1, Ordering::Relaxed);
        let mut item = (req, std::time::Instant::now());
        loop {
            let healthy: Vec<usize> = if fail_over {
                order.iter().copied().filter(|&i| self.health[i].is_healthy()).collect()
            } else {
                vec![order[0]]
            };
            for &i in &healthy {
                match self.queues[i].try_send(item) {
                    Ok(()) => {
                        if i != order[0] {
                            self.stats.rerouted.fetch_add(1, Ordering::Relaxed);
                        }
                        return Ok(());
                    }
                    Err(mpsc::error::TrySendError::Full(back)) => item = back,
                    Err(mpsc::error::TrySendError::Closed(_)) => return Err(stopped()),
                }
            }
            let candidates = if healthy.is_empty() { order.clone() } else { healthy };
            let room = futures::future::select_all(candidates.iter().map(|&i| Box::pin(self.queues[i].reserve())));
            tokio::select! {
                (permit, index, _) = room => {
                    let permit = permit.map_err(|_| stopped())?;
                    if candidates[index] != order[0] {
                        self.stats.rerouted.fetch_add(1, Ordering::Relaxed);
                    }
                    permit.send(item);
                    return Ok(());
                }
                _ = tokio::time::sleep(REROUTE_EVERY) => {}
            }
        }
    }

    /// Waits until everything queued so far is acknowledged, or `timeout` passes; returns
    /// whether it all was.
    pub async fn drain(&self, timeout: Duration) -> bool {
        let deadline = tokio::time::Instant::now() + timeout;
        while self.stats.pending.load(Ordering::Relaxed) > 0 {
            if tokio::time::Instant::now() >= deadline {
                return false;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        true
    }

    /// Stops the writer tasks (after the cancellation token fired, they end by themselves).
    pub async fn close(self) {
        drop(self.queues);
        for t in self.tasks {
            let _ = t.await;
        }
    }
}

/// A writer task's shard: its insert and health clients and the health it reports.
struct ShardLink {
    endpoint: String,
    client: ReplayClient<AuthChannel>,
    health_client: tonic_health::pb::health_client::HealthClient<AuthChannel>,
    health: Arc<ShardHealth>,
    rpc_timeout: Duration,
}

impl ShardLink {
    /// Asks the shard's `grpc.health.v1` whether it serves (when there is nothing to send,
    /// that is the only way to learn it is back).
    async fn serving(&self) -> bool {
        let mut req = tonic::Request::new(tonic_health::pb::HealthCheckRequest { service: String::new() });
        req.set_timeout(self.rpc_timeout);
        matches!(
            self.health_client.clone().check(req).await,
            Ok(r) if r.get_ref().status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        )
    }
}

/// Whether an insert stream's final status leaves its unacknowledged inserts certainly not
/// stored (the shard says so in [`crate::service::OUTCOME_KEY`]); otherwise a resend
/// must be marked as a retry.
fn certainly_not_stored(status: &tonic::Status) -> bool {
    status.metadata().get(crate::service::OUTCOME_KEY).is_some_and(|v| v.as_bytes() == b"not-stored")
}

/// Marks the first `sent` unacknowledged inserts as possibly stored, unless `status` says
/// none of them is.
fn note_outcome(
    unacked: &mut VecDeque<(pb::InsertRequest, std::time::Instant)>,
    sent: usize,
    status: Option<&tonic::Status>,
) {
    if status.is_some_and(certainly_not_stored) {
        return;
    }
    for (req, _) in unacked.iter_mut().take(sent) {
        req.retry = true;
    }
}

async fn shard_writer(
    link: ShardLink,
    mut queue: mpsc::Receiver<(pb::InsertRequest, std::time::Instant)>,
    stats: Arc<WriterStats>,
    ack_log: Option<Arc<std::sync::Mutex<std::fs::File>>>,
    cancel: CancellationToken,
) {
    let endpoint = link.endpoint.clone();
    // in order; `retry` is set on those that may have reached the shard before
    let mut unacked: VecDeque<(pb::InsertRequest, std::time::Instant)> = VecDeque::new();
    let mut backoff = Duration::from_millis(50);
    let mut queue_open = true;
    loop {
        if cancel.is_cancelled() || (!queue_open && unacked.is_empty()) {
            return;
        }
        if unacked.is_empty() && !link.health.is_healthy() {
            // nothing to prove the shard back with: ask its health service
            if link.serving().await {
                link.health.set(true, "health check SERVING");
            } else {
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = cancel.cancelled() => return,
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        }
        if unacked.is_empty() && queue_open {
            // open a stream only when there is something to send
            tokio::select! {
                next = queue.recv() => match next {
                    Some(item) => unacked.push_back(item),
                    None => return,
                },
                _ = cancel.cancelled() => return,
            }
        }
        let (tx, rx) = mpsc::channel::<pb::InsertRequest>(MAX_IN_FLIGHT);
        for (req, _) in &unacked {
            if tx.try_send(req.clone()).is_err() {
                break;
            }
        }
        let mut sent = unacked.len().min(MAX_IN_FLIGHT);
        // what the transport took from the stream may have reached the shard; the rest not
        let pulled = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let counted = {
            use futures::StreamExt as _;
            let pulled = pulled.clone();
            ReceiverStream::new(rx).inspect(move |_| {
                pulled.fetch_add(1, Ordering::Relaxed);
            })
        };
        let mut acked_here = 0usize;
        let mut c = link.client.clone();
        let opened = tokio::select! {
            r = c.insert(counted) => r,
            _ = cancel.cancelled() => return,
        };
        let mut acks = match opened {
            Ok(r) => r.into_inner(),
            Err(status) => {
                note_outcome(&mut unacked, pulled.load(Ordering::Relaxed), Some(&status));
                link.health.set(false, "insert stream failed to open");
                tracing::warn!(%endpoint, %status, backoff_ms = backoff.as_millis() as u64, "replay insert stream failed; retrying");
                stats.reconnects.fetch_add(1, Ordering::Relaxed);
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = cancel.cancelled() => return,
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        let mut last_ack = tokio::time::Instant::now();
        let failure = loop {
            let stalled = !unacked.is_empty() && last_ack.elapsed() >= STALL;
            if stalled {
                link.health.set(false, "no acknowledgement while inserts wait");
            }
            tokio::select! {
                next = queue.recv(), if queue_open && unacked.len() < MAX_IN_FLIGHT => match next {
                    Some((req, queued)) => {
                        if unacked.is_empty() {
                            last_ack = tokio::time::Instant::now();
                        }
                        unacked.push_back((req.clone(), queued));
                        if tx.send(req).await.is_err() {
                            break Some(tonic::Status::unavailable("request stream closed"));
                        }
                        sent += 1;
                    }
                    None => {
                        queue_open = false;
                        if unacked.is_empty() {
                            return;
                        }
                    }
                },
                ack = acks.message() => match ack {
                    Ok(Some(ack)) => {
                        backoff = Duration::from_millis(50);
                        last_ack = tokio::time::Instant::now();
                        link.health.set(true, "acknowledged an insert");
                        if let Some(pos) = unacked.iter().position(|(r, _)| r.actor_id == ack.actor_id && r.sequence == ack.sequence) {
                            if let Some((_, queued)) = unacked.remove(pos) {
                                stats.ack_latency.record(queued.elapsed());
                            }
                            sent = sent.saturating_sub(1);
                            acked_here += 1;
                            stats.pending.fetch_sub(1, Ordering::Relaxed);
                            if !ack.refused.is_empty() {
                                // never stored, and sending it again would be refused again
                                stats.refused.fetch_add(1, Ordering::Relaxed);
                                tracing::error!(%endpoint, actor = %ack.actor_id, sequence = ack.sequence, reason = %ack.refused, "replay refused a trajectory; dropped");
                            } else if ack.stored {
                                stats.acked.fetch_add(1, Ordering::Relaxed);
                                if let Some(log) = &ack_log {
                                    use std::io::Write;
                                    let line = format!("{} {} {endpoint}\n", ack.actor_id, ack.sequence);
                                    if let Ok(mut f) = log.lock() {
                                        if let Err(e) = f.write_all(line.as_bytes()) {
                                            tracing::warn!(error = %e, "cannot append to the ack log");
                                        }
                                    }
                                }
                            } else {
                                stats.duplicates.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        // send what did not fit into the stream's buffer when it opened
                        while sent < unacked.len() {
                            if tx.send(unacked[sent].0.clone()).await.is_err() {
                                break;
                            }
                            sent += 1;
                        }
                        if !queue_open && unacked.is_empty() {
                            return;
                        }
                    }
                    Ok(None) => break Some(tonic::Status::unavailable("the shard closed the stream")),
                    Err(status) if status.code() == tonic::Code::DeadlineExceeded
                        && (unacked.is_empty() || certainly_not_stored(&status)) => {
                        // the shard closes streams that stay idle (one may cross an insert
                        // sent just then, which it did not store); open a new one for the data
                        tracing::debug!(%endpoint, %status, "idle insert stream closed by the shard");
                        break None;
                    }
                    Err(status) => {
                        if status.code() == tonic::Code::InvalidArgument || status.code() == tonic::Code::FailedPrecondition {
                            // the shard refuses the first unacknowledged insert: drop it, or it blocks the rest forever
                            if let Some((bad, _)) = unacked.pop_front() {
                                sent = sent.saturating_sub(1);
                                acked_here += 1;
                                stats.pending.fetch_sub(1, Ordering::Relaxed);
                                stats.refused.fetch_add(1, Ordering::Relaxed);
                                tracing::error!(%endpoint, actor = %bad.actor_id, sequence = bad.sequence, %status, "replay refused a trajectory; dropped");
                            }
                        } else {
                            link.health.set(false, "insert stream broke");
                        }
                        break Some(status);
                    }
                },
                _ = tokio::time::sleep_until(last_ack + STALL), if !unacked.is_empty() && !stalled => {}
                _ = cancel.cancelled() => return,
            }
        };
        if let Some(status) = failure {
            note_outcome(&mut unacked, pulled.load(Ordering::Relaxed).saturating_sub(acked_here), Some(&status));
            tracing::warn!(%endpoint, %status, unacked = unacked.len(), "replay insert stream broke; reconnecting");
            stats.reconnects.fetch_add(1, Ordering::Relaxed);
            tokio::select! {
                _ = tokio::time::sleep(backoff) => {}
                _ = cancel.cancelled() => return,
            }
            backoff = (backoff * 2).min(Duration::from_secs(5));
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    proptest! {
        #[test]
        fn split_is_exact_and_proportional(total in 0usize..500, sizes in proptest::collection::vec(0u64..1000, 1..8)) {
            let split = split_batch(total, &sizes);
            let sum: u64 = sizes.iter().sum();
            if sum == 0 {
                prop_assert!(split.iter().all(|&n| n == 0));
            } else {
                prop_assert_eq!(split.iter().sum::<usize>(), total);
                for (n, s) in split.iter().zip(&sizes) {
                    let exact = total as f64 * *s as f64 / sum as f64;
                    prop_assert!((*n as f64 - exact).abs() < 1.0 + 1e-9);
                    if *s == 0 { prop_assert_eq!(*n, 0); }
                }
            }
        }

        #[test]
        fn routing_is_stable_and_in_range(id in any::<u64>(), n in 1usize..16) {
            let s = shard_of(id, n);
            prop_assert!(s < n);
            prop_assert_eq!(s, shard_of(id, n));
        }
    }

    #[test]
    fn resends_are_retries_unless_the_shard_said_nothing_was_stored() {
        let req = |seq| pb::InsertRequest { sequence: seq, ..pb::InsertRequest::default() };
        let mut unacked: VecDeque<_> = (1..=4).map(|s| (req(s), std::time::Instant::now())).collect();
        let mut definite = tonic::Status::unavailable("insert not stored, retry later");
        definite.metadata_mut().insert(crate::service::OUTCOME_KEY, "not-stored".parse().expect("ascii"));
        note_outcome(&mut unacked, 3, Some(&definite));
        assert!(unacked.iter().all(|(r, _)| !r.retry), "the shard said none is stored");
        let mut unknown = tonic::Status::unavailable("could not be cut off");
        unknown.metadata_mut().insert(crate::service::OUTCOME_KEY, "unknown".parse().expect("ascii"));
        note_outcome(&mut unacked, 2, Some(&unknown));
        note_outcome(&mut unacked, 3, Some(&tonic::Status::unavailable("connection reset")));
        assert_eq!(
            unacked.iter().map(|(r, _)| r.retry).collect::<Vec<_>>(),
            [true, true, true, false],
            "only what was sent"
        );
    }

    #[test]
    fn without_a_shard_its_episodes_spread_over_the_others() {
        let mut moved = [0usize; 3];
        for id in 0..30_000u64 {
            let order = shard_order(id, 3);
            assert_eq!(order.len(), 3);
            if order[0] == 0 {
                moved[order[1]] += 1;
            }
        }
        assert_eq!(moved[0], 0);
        assert!((4_000..6_000).contains(&moved[1]) && (4_000..6_000).contains(&moved[2]), "{moved:?}");
    }

    #[test]
    fn routing_spreads_episodes_evenly() {
        let mut counts = [0usize; 4];
        for id in 0..40_000u64 {
            counts[shard_of(id, 4)] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
    }
}

/// One shard, for inspection: its `Info`, and every stored trajectory matching `filter`
/// (streamed in pages; the whole scan must finish within `timeout`).
#[derive(Debug, Clone)]
pub struct ShardInspector {
    endpoint: String,
    client: ReplayClient<AuthChannel>,
    timeout: Duration,
}

impl ShardInspector {
    /// Connects lazily to `endpoint`.
    pub fn new(endpoint: &str, timeout: Duration, security: &ClientSecurity) -> Result<Self> {
        Ok(Self { endpoint: endpoint.to_string(), client: client(channel(endpoint, timeout, security)?), timeout })
    }

    fn peer(&self, status: tonic::Status) -> Error {
        Error::Peer { endpoint: self.endpoint.clone(), status: Box::new(status) }
    }

    /// The shard's counters.
    pub async fn info(&self) -> Result<pb::InfoResponse> {
        let mut req = tonic::Request::new(pb::InfoRequest { schema_version: SCHEMA_VERSION });
        req.set_timeout(self.timeout);
        Ok(self.client.clone().info(req).await.map_err(|s| self.peer(s))?.into_inner())
    }

    /// Stored trajectories matching `filter`, oldest first.
    pub async fn scan(&self, filter: &crate::inspect::Filter) -> Result<Vec<crate::inspect::Entry>> {
        let mut req = tonic::Request::new(filter.to_request());
        req.set_timeout(self.timeout);
        let mut stream = self.client.clone().scan(req).await.map_err(|s| self.peer(s))?.into_inner();
        let mut out = Vec::new();
        while let Some(page) = stream.message().await.map_err(|s| self.peer(s))? {
            vlngpt_proto::check_schema("ScanResponse", page.schema_version)?;
            for item in page.items {
                out.push(crate::inspect::Entry::decode(&item.trajectory, item.segment, None)?);
            }
        }
        Ok(out)
    }
}
