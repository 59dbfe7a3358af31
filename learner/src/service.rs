//! The learner's gRPC service: the weight stream (the newest version, chunked under the
//! message limit; a slow subscriber skips versions instead of queueing them), the latest
//! version, and actor stats reports.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures::Stream;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use vlngpt_proto::pb::learner_server::Learner;
use vlngpt_proto::requests::{ActorReport, Subscription};
use vlngpt_proto::{check_schema, pb, SCHEMA_VERSION};

use crate::metrics::LearnerMetrics;
use vlngpt_proto::weights::{chunks, WeightSnapshot};

/// An actor that has not reported for this long is dropped from the table (actors report
/// every few seconds; a stopped or restarted one comes back under a new id).
pub const ACTOR_EXPIRY: Duration = Duration::from_secs(120);
/// Most actors tracked; beyond it the one heard from least recently is dropped (a client
/// inventing ids cannot grow the table without bound).
pub const MAX_ACTORS: usize = 4096;

/// One actor's last report.
#[derive(Debug, Clone)]
pub struct ActorEntry {
    /// What it reported.
    pub stats: ActorReport,
    /// Its policy lag when the report arrived.
    pub lag: u64,
    /// When the report arrived.
    pub seen: Instant,
}

/// The actors that reported within [`ACTOR_EXPIRY`], at most [`MAX_ACTORS`].
#[derive(Debug, Default)]
pub struct ActorTable {
    entries: HashMap<String, ActorEntry>,
}

impl ActorTable {
    /// Records a report at `now`, expiring stale actors and evicting the stalest beyond
    /// the cap.
    pub fn report(&mut self, stats: ActorReport, lag: u64, now: Instant) {
        self.expire(now);
        if !self.entries.contains_key(&stats.actor_id) && self.entries.len() >= MAX_ACTORS {
            if let Some(stalest) = self.entries.iter().min_by_key(|(_, e)| e.seen).map(|(id, _)| id.clone()) {
                self.entries.remove(&stalest);
            }
        }
        self.entries.insert(stats.actor_id.clone(), ActorEntry { stats, lag, seen: now });
    }

    /// Drops actors silent since before `now - ACTOR_EXPIRY`.
    pub fn expire(&mut self, now: Instant) {
        self.entries.retain(|_, e| now.saturating_duration_since(e.seen) < ACTOR_EXPIRY);
    }

    /// The live actors' entries.
    pub fn live(&self) -> impl Iterator<Item = &ActorEntry> {
        self.entries.values()
    }

    /// How many actors are live.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether none is.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// State shared by the training thread and the service.
#[derive(Debug)]
pub struct LearnerShared {
    /// The newest snapshot.
    pub latest: watch::Sender<Option<Arc<WeightSnapshot>>>,
    /// The learner's step.
    pub step: AtomicU64,
    /// Last report of each actor that reported recently.
    pub actors: Mutex<ActorTable>,
    /// Metrics.
    pub metrics: LearnerMetrics,
    /// Process shutdown.
    pub cancel: CancellationToken,
    /// Weight streams moving data at once (see [`send_chunk`]).
    lanes: Arc<tokio::sync::Semaphore>,
}

/// Weight streams that move chunks at the same time: one per core (at least two). With
/// every stream at once, each byte of a large broadcast cost about twice what one stream
/// pays (every chunk is copied through the encoder and the kernel; measured in
/// docs/benchmarks.md), so streams take turns in lanes, a chunk at a time.
pub fn lane_count() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get()).max(2)
}

/// How long a stream may hold a lane waiting for its peer to take a chunk. A subscriber
/// slower than that gives the lane up and sends the rest of the version without one, so
/// it never holds the others up.
const LANE_HOLD: Duration = Duration::from_millis(50);

/// How one chunk went.
enum Sent {
    /// Sent, the peer keeping up.
    KeptUp,
    /// Sent, but the peer was too slow for a lane.
    Slow,
    /// The stream is closed.
    Closed,
}

/// Sends one chunk on a subscriber's stream (capacity one chunk), in a lane when `lanes`
/// is given.
async fn send_chunk(
    lanes: Option<&tokio::sync::Semaphore>,
    tx: &mpsc::Sender<Result<pb::WeightChunk, Status>>,
    chunk: pb::WeightChunk,
) -> Sent {
    let lane = match lanes {
        Some(l) => l.acquire().await.ok(),
        None => None,
    };
    if lane.is_none() {
        return if tx.send(Ok(chunk)).await.is_ok() { Sent::Slow } else { Sent::Closed };
    }
    match tokio::time::timeout(LANE_HOLD, tx.reserve()).await {
        Ok(Ok(slot)) => {
            slot.send(Ok(chunk));
            Sent::KeptUp
        }
        Ok(Err(_)) => Sent::Closed,
        Err(_) => {
            drop(lane);
            if tx.send(Ok(chunk)).await.is_ok() {
                Sent::Slow
            } else {
                Sent::Closed
            }
        }
    }
}

impl LearnerShared {
    /// Fresh state.
    pub fn new(metrics: LearnerMetrics, cancel: CancellationToken) -> Arc<Self> {
        Arc::new(Self {
            latest: watch::channel(None).0,
            step: AtomicU64::new(0),
            actors: Mutex::new(ActorTable::default()),
            metrics,
            cancel,
            lanes: Arc::new(tokio::sync::Semaphore::new(lane_count())),
        })
    }

    /// The newest published version (0 before the first).
    pub fn version(&self) -> u64 {
        self.latest.borrow().as_ref().map_or(0, |s| s.version)
    }

    /// Publishes a snapshot to every subscriber.
    pub fn publish(&self, snapshot: WeightSnapshot) {
        self.metrics.weight_version.set(snapshot.version as i64);
        self.metrics.weight_bytes.set(snapshot.data.len() as i64);
        self.latest.send_replace(Some(Arc::new(snapshot)));
    }
}

/// The service.
#[derive(Debug, Clone)]
pub struct LearnerService {
    shared: Arc<LearnerShared>,
}

impl LearnerService {
    /// Serves `shared`.
    pub fn new(shared: Arc<LearnerShared>) -> Self {
        Self { shared }
    }
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::WeightChunk, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    type SubscribeWeightsStream = ChunkStream;

    async fn subscribe_weights(&self, request: Request<pb::SubscribeRequest>) -> Result<Response<ChunkStream>, Status> {
        let sub = Subscription::try_from(request.get_ref())?;
        tracing::info!(actor = %sub.actor_id, have = sub.have_version, "weight subscriber connected");
        let mut have = sub.have_version;
        let mut rx = self.shared.latest.subscribe();
        let (tx, out) = mpsc::channel(1);
        let shared = self.shared.clone();
        shared.metrics.subscribers.inc();
        tokio::spawn(async move {
            loop {
                let snapshot = rx.borrow_and_update().clone();
                if let Some(s) = snapshot.filter(|s| s.version > have) {
                    let mut laned = true;
                    for chunk in chunks(&s) {
                        match send_chunk(laned.then_some(&*shared.lanes), &tx, chunk).await {
                            Sent::KeptUp => {}
                            Sent::Slow => laned = false,
                            Sent::Closed => {
                                shared.metrics.subscribers.dec();
                                return;
                            }
                        }
                    }
                    have = s.version;
                    continue;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { break },
                    _ = tx.closed() => break,
                    _ = shared.cancel.cancelled() => break,
                }
            }
            shared.metrics.subscribers.dec();
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn latest_version(
        &self,
        request: Request<pb::VersionRequest>,
    ) -> Result<Response<pb::VersionResponse>, Status> {
        check_schema("VersionRequest", request.get_ref().schema_version)?;
        let version = self.shared.version();
        let mut actors = self.shared.actors.lock().map_err(|_| Status::internal("actor table lock poisoned"))?;
        actors.expire(Instant::now());
        self.shared.metrics.actors.set(actors.len() as i64);
        let episodes: u64 = actors.live().map(|e| e.stats.episodes).sum();
        let successes: f64 = actors.live().map(|e| e.stats.success_rate * e.stats.episodes as f64).sum();
        let lag: u64 = actors.live().map(|e| e.lag).sum();
        Ok(Response::new(pb::VersionResponse {
            schema_version: SCHEMA_VERSION,
            version,
            step: self.shared.step.load(Ordering::Relaxed),
            actors: actors.len() as u32,
            actor_episodes: episodes,
            actor_env_steps: actors.live().map(|e| e.stats.env_steps).sum(),
            actor_success_rate: if episodes > 0 { successes / episodes as f64 } else { 0.0 },
            mean_actor_lag: if actors.is_empty() { 0.0 } else { lag as f64 / actors.len() as f64 },
        }))
    }

    async fn report_actor_stats(&self, request: Request<pb::ActorStats>) -> Result<Response<pb::StatsAck>, Status> {
        let stats = ActorReport::try_from(request.get_ref())?;
        let latest = self.shared.version();
        let lag = latest.saturating_sub(stats.policy_version);
        self.shared.metrics.actor_lag.observe(lag as f64);
        let mut actors = self.shared.actors.lock().map_err(|_| Status::internal("actor table lock poisoned"))?;
        actors.report(stats, lag, Instant::now());
        self.shared.metrics.actors.set(actors.len() as i64);
        Ok(Response::new(pb::StatsAck { schema_version: SCHEMA_VERSION, latest_version: latest }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(id: &str) -> ActorReport {
        let wire =
            pb::ActorStats { schema_version: SCHEMA_VERSION, actor_id: id.into(), episodes: 3, ..Default::default() };
        ActorReport::try_from(&wire).expect("valid")
    }

    #[test]
    fn silent_actors_expire_and_the_table_is_capped() {
        let t0 = Instant::now();
        let mut table = ActorTable::default();
        table.report(report("a@1"), 0, t0);
        table.report(report("b@1"), 2, t0 + Duration::from_secs(100));
        table.expire(t0 + ACTOR_EXPIRY + Duration::from_secs(1));
        let ids: Vec<&str> = table.live().map(|e| e.stats.actor_id.as_str()).collect();
        assert_eq!(ids, vec!["b@1"], "the actor that stopped reporting is gone");
        let later = t0 + Duration::from_secs(110);
        for i in 0..MAX_ACTORS + 10 {
            table.report(report(&format!("spam-{i}")), 0, later + Duration::from_millis(i as u64));
        }
        assert_eq!(table.len(), MAX_ACTORS);
        assert!(table.live().all(|e| e.stats.actor_id != "b@1"), "the stalest was evicted first");
    }
}
