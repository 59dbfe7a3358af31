//! The learner's gRPC service: the weight stream (the newest version, chunked under the
//! message limit; a slow subscriber skips versions instead of queueing them), the latest
//! version, and actor stats reports.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use futures::Stream;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use vlngpt_proto::pb::learner_server::Learner;
use vlngpt_proto::{check_schema, pb, SCHEMA_VERSION, WEIGHT_CHUNK_BYTES};

use crate::metrics::LearnerMetrics;
use crate::weights::WeightSnapshot;

/// State shared by the training thread and the service.
#[derive(Debug)]
pub struct LearnerShared {
    /// The newest snapshot.
    pub latest: watch::Sender<Option<Arc<WeightSnapshot>>>,
    /// The learner's step.
    pub step: AtomicU64,
    /// Last report of each actor, with its policy lag when it arrived.
    pub actors: Mutex<HashMap<String, (pb::ActorStats, u64)>>,
    /// Metrics.
    pub metrics: LearnerMetrics,
    /// Process shutdown.
    pub cancel: CancellationToken,
}

impl LearnerShared {
    /// Fresh state.
    pub fn new(metrics: LearnerMetrics, cancel: CancellationToken) -> Arc<Self> {
        Arc::new(Self {
            latest: watch::channel(None).0,
            step: AtomicU64::new(0),
            actors: Mutex::new(HashMap::new()),
            metrics,
            cancel,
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

/// Splits a snapshot into stream chunks.
pub fn chunks(s: &WeightSnapshot) -> Vec<pb::WeightChunk> {
    let count = s.data.len().div_ceil(WEIGHT_CHUNK_BYTES).max(1);
    (0..count)
        .map(|i| {
            let start = i * WEIGHT_CHUNK_BYTES;
            let end = (start + WEIGHT_CHUNK_BYTES).min(s.data.len());
            pb::WeightChunk {
                schema_version: SCHEMA_VERSION,
                version: s.version,
                index: i as u32,
                count: count as u32,
                total_bytes: s.data.len() as u64,
                crc32: s.crc32,
                dtype: s.dtype.to_string(),
                data: s.data.slice(start..end),
            }
        })
        .collect()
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
        let req = request.into_inner();
        check_schema("SubscribeRequest", req.schema_version)?;
        let mut have = req.have_version;
        let mut rx = self.shared.latest.subscribe();
        let (tx, out) = mpsc::channel(4);
        let shared = self.shared.clone();
        shared.metrics.subscribers.inc();
        tokio::spawn(async move {
            loop {
                let snapshot = rx.borrow_and_update().clone();
                if let Some(s) = snapshot.filter(|s| s.version > have) {
                    for chunk in chunks(&s) {
                        if tx.send(Ok(chunk)).await.is_err() {
                            shared.metrics.subscribers.dec();
                            return;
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
        let actors = self.shared.actors.lock().map_err(|_| Status::internal("actor table lock poisoned"))?;
        let episodes: u64 = actors.values().map(|(a, _)| a.episodes).sum();
        let successes: f64 = actors.values().map(|(a, _)| a.success_rate * a.episodes as f64).sum();
        let lag: u64 = actors.values().map(|(_, lag)| lag).sum();
        Ok(Response::new(pb::VersionResponse {
            schema_version: SCHEMA_VERSION,
            version,
            step: self.shared.step.load(Ordering::Relaxed),
            actors: actors.len() as u32,
            actor_episodes: episodes,
            actor_env_steps: actors.values().map(|(a, _)| a.env_steps).sum(),
            actor_success_rate: if episodes > 0 { successes / episodes as f64 } else { 0.0 },
            mean_actor_lag: if actors.is_empty() { 0.0 } else { lag as f64 / actors.len() as f64 },
        }))
    }

    async fn report_actor_stats(&self, request: Request<pb::ActorStats>) -> Result<Response<pb::StatsAck>, Status> {
        let stats = request.into_inner();
        check_schema("ActorStats", stats.schema_version)?;
        if stats.actor_id.is_empty() || stats.actor_id.len() > 256 {
            return Err(Status::invalid_argument("ActorStats.actor_id: must be 1..=256 bytes"));
        }
        for (field, v) in [
            ("success_rate", stats.success_rate),
            ("mean_return", stats.mean_return),
            ("steps_per_second", stats.steps_per_second),
        ] {
            if !v.is_finite() {
                return Err(Status::invalid_argument(format!("ActorStats.{field}: {v} is not finite")));
            }
        }
        let latest = self.shared.version();
        let lag = latest.saturating_sub(stats.policy_version);
        self.shared.metrics.actor_lag.observe(lag as f64);
        let mut actors = self.shared.actors.lock().map_err(|_| Status::internal("actor table lock poisoned"))?;
        actors.insert(stats.actor_id.clone(), (stats, lag));
        self.shared.metrics.actors.set(actors.len() as i64);
        Ok(Response::new(pb::StatsAck { schema_version: SCHEMA_VERSION, latest_version: latest }))
    }
}
