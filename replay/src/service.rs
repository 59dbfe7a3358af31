//! The gRPC `Replay` service over one shard. The store sits behind a mutex and its I/O
//! (log appends and syncs) runs on blocking threads; waits for the rate limiter or for
//! fresh-enough data are bounded by the caller's deadline and wake on every change.
//! Nothing a client sends can panic the server: invalid messages end that client's stream
//! with `InvalidArgument` after everything before them was stored and acknowledged.

use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use futures::{FutureExt, Stream};
use prost::Message;
use tokio::sync::{mpsc, Notify};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};
use vlngpt_proto::pb::replay_server::Replay;
use vlngpt_proto::requests::SampleQuery;
use vlngpt_proto::{check_schema, pb, SCHEMA_VERSION};

use crate::client_limits::InsertRates;
use crate::inspect::Filter;
use crate::metrics::ReplayMetrics;
use crate::sampler::SamplerKind;
use crate::store::{InsertOutcome, Item, Refusal, SampleSpec, Store, RESPONSE_BUDGET, RESPONSE_DECODED_BUDGET};

/// Most inserts committed together.
pub const MAX_INSERT_BATCH: usize = 128;
/// Longest a client may ask a sample to wait.
pub const MAX_WAIT: Duration = Duration::from_secs(60);
/// Longest an insert waits on the rate limiter before the stream is failed.
pub const INSERT_WAIT: Duration = Duration::from_secs(30);

/// A shard shared by the service's handlers.
#[derive(Debug)]
pub struct Shard {
    /// The table.
    pub store: Mutex<Store>,
    /// Signalled after every insert, sample and flush.
    pub changed: Notify,
    /// Metrics.
    pub metrics: ReplayMetrics,
    /// Process shutdown.
    pub cancel: CancellationToken,
    /// Per-actor insert rates.
    pub insert_rates: Mutex<InsertRates>,
    /// Insert streams open now.
    pub insert_streams: AtomicUsize,
    /// Insert streams open per connection and per actor id.
    pub slots: Mutex<StreamSlots>,
}

/// Insert streams held per connection (peer address) and per actor id (the first insert's).
#[derive(Debug, Default)]
pub struct StreamSlots {
    per_peer: std::collections::HashMap<String, usize>,
    per_actor: std::collections::HashMap<String, usize>,
}

impl StreamSlots {
    fn take(map: &mut std::collections::HashMap<String, usize>, key: &str, limit: usize) -> bool {
        let n = map.entry(key.to_string()).or_insert(0);
        if *n >= limit {
            if *n == 0 {
                map.remove(key);
            }
            return false;
        }
        *n += 1;
        true
    }

    fn give(map: &mut std::collections::HashMap<String, usize>, key: &str) {
        if let Some(n) = map.get_mut(key) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                map.remove(key);
            }
        }
    }
}

/// One insert stream's slots, given back when the stream ends.
struct SlotGuard {
    shard: Arc<Shard>,
    peer: Option<String>,
    actor: Option<String>,
}

impl SlotGuard {
    /// Takes a slot for the stream's first actor id, unless that actor already holds
    /// `limit` streams.
    fn claim_actor(&mut self, actor: &str, limit: usize) -> bool {
        let Ok(mut slots) = self.shard.slots.lock() else { return true };
        if StreamSlots::take(&mut slots.per_actor, actor, limit) {
            self.actor = Some(actor.to_string());
            true
        } else {
            false
        }
    }
}

impl Drop for SlotGuard {
    fn drop(&mut self) {
        if let Ok(mut slots) = self.shard.slots.lock() {
            if let Some(peer) = &self.peer {
                StreamSlots::give(&mut slots.per_peer, peer);
            }
            if let Some(actor) = &self.actor {
                StreamSlots::give(&mut slots.per_actor, actor);
            }
        }
        let now = self.shard.insert_streams.fetch_sub(1, Ordering::AcqRel).saturating_sub(1);
        self.shard.metrics.insert_streams.set(now as i64);
    }
}

impl Shard {
    /// A shard serving `store`.
    pub fn new(store: Store, metrics: ReplayMetrics, cancel: CancellationToken) -> Self {
        let insert_rates = Mutex::new(InsertRates::new(store.config().max_inserts_per_actor));
        Self {
            store: Mutex::new(store),
            changed: Notify::new(),
            metrics,
            cancel,
            insert_rates,
            insert_streams: AtomicUsize::new(0),
            slots: Mutex::new(StreamSlots::default()),
        }
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, Store>, Status> {
        self.store.lock().map_err(|_| Status::internal("replay store lock poisoned"))
    }

    fn refresh_gauges(&self, store: &Store) {
        // cheap accessors only: this runs after every insert batch
        self.metrics.size.set(store.counters().size as i64);
        self.metrics.bytes.set(store.bytes() as i64);
        self.metrics.decoded_bytes.set(store.decoded_bytes() as i64);
        self.metrics.log_writable.set(i64::from(store.log_error().is_none()));
    }
}

/// The service.
#[derive(Debug, Clone)]
pub struct ReplayService {
    shard: Arc<Shard>,
}

impl ReplayService {
    /// Serves `shard`.
    pub fn new(shard: Arc<Shard>) -> Self {
        Self { shard }
    }
}

/// Waits until `ready` holds (checked under the store lock) or `deadline` passes.
async fn wait_until(shard: &Shard, deadline: Instant, mut ready: impl FnMut(&Store) -> bool) -> Result<bool, Status> {
    loop {
        let notified = shard.changed.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        if ready(&*shard.lock()?) {
            return Ok(true);
        }
        let now = Instant::now();
        if now >= deadline || shard.cancel.is_cancelled() {
            return Ok(false);
        }
        tokio::select! {
            _ = notified => {}
            _ = tokio::time::sleep(deadline - now) => {}
            _ = shard.cancel.cancelled() => return Ok(false),
        }
    }
}

/// Waits out the per-actor rate limit for `items` (bounded by shutdown).
async fn throttle(shard: &Shard, items: &[(Item, Bytes)]) -> Result<(), Status> {
    let wait = {
        let mut rates = shard.insert_rates.lock().map_err(|_| Status::internal("replay rate table poisoned"))?;
        if !rates.is_limited() {
            return Ok(());
        }
        let now = Instant::now();
        let mut per_actor: Vec<(&str, u64)> = Vec::new();
        for (item, _) in items {
            match per_actor.iter_mut().find(|(a, _)| *a == item.meta.actor_id) {
                Some((_, n)) => *n += 1,
                None => per_actor.push((&item.meta.actor_id, 1)),
            }
        }
        per_actor.into_iter().map(|(a, n)| rates.acquire(a, n, now)).max().unwrap_or_default()
    };
    if !wait.is_zero() {
        shard.metrics.throttled.inc();
        tokio::select! {
            _ = tokio::time::sleep(wait) => {}
            _ = shard.cancel.cancelled() => return Err(Status::unavailable("replay shard is shutting down")),
        }
    }
    Ok(())
}

/// What one committed batch of a stream gave: the acknowledgements, in order (a refused
/// insert's says why), and how many stored something new.
struct BatchAcks {
    acks: Vec<pb::InsertAck>,
    stored: usize,
}

async fn insert_batch(shard: &Arc<Shard>, items: Vec<(Item, Bytes)>) -> Result<BatchAcks, Status> {
    throttle(shard, &items).await?;
    let n = items.len() as u64;
    let deadline = Instant::now() + INSERT_WAIT;
    let mut waited = false;
    let ready = wait_until(shard, deadline, |store| {
        let ok = store.config().rate.can_insert(store.counters(), n);
        waited |= !ok;
        ok
    })
    .await?;
    if waited {
        shard.metrics.insert_waits.inc();
    }
    if !ready {
        return Err(Status::resource_exhausted(format!(
            "the rate limiter held this insert for {} s (samples are not keeping up)",
            INSERT_WAIT.as_secs()
        )));
    }
    let keys: Vec<(String, u64)> = items.iter().map(|(i, _)| (i.meta.actor_id.clone(), i.meta.sequence)).collect();
    let worker = shard.clone();
    let (outcomes, size) = tokio::task::spawn_blocking(move || {
        let mut store = worker.store.lock().map_err(|_| Status::internal("replay store lock poisoned"))?;
        let outcomes = store.insert_batch(items).map_err(|e| {
            worker.metrics.log_errors.inc();
            worker.refresh_gauges(&store);
            if store.outcome_unknown() {
                tracing::error!(error = %e, "replay log append failed and could not be cut off; batch refused");
                let mut status = Status::unavailable(format!(
                    "insert failed and could not be cut off the log: {e}; it may be found after a restart, \
                     so retry it on this shard (its watermark then keeps it once)"
                ));
                status.metadata_mut().insert(OUTCOME_KEY, tonic::metadata::MetadataValue::from_static("unknown"));
                status
            } else {
                tracing::error!(error = %e, "replay log append failed; batch not stored");
                Status::unavailable(format!("insert not stored, retry later: {e}"))
            }
        })?;
        worker.refresh_gauges(&store);
        Ok::<_, Status>((outcomes, store.counters().size))
    })
    .await
    .map_err(|e| {
        // it may have failed after the commit
        let mut status = Status::internal(format!("insert worker: {e}"));
        status.metadata_mut().insert(OUTCOME_KEY, tonic::metadata::MetadataValue::from_static("unknown"));
        status
    })??;
    shard.changed.notify_waiters();
    let mut out = BatchAcks { acks: Vec::with_capacity(outcomes.len()), stored: 0 };
    for ((actor_id, sequence), outcome) in keys.into_iter().zip(outcomes) {
        let (stored, refused) = match outcome {
            InsertOutcome::Stored => {
                shard.metrics.inserts.inc();
                out.stored += 1;
                (true, String::new())
            }
            InsertOutcome::Duplicate => {
                shard.metrics.duplicates.inc();
                (false, String::new())
            }
            InsertOutcome::Refused(Refusal::Invalid(reason) | Refusal::Unknown(reason)) => {
                shard.metrics.refused_inserts.inc();
                tracing::warn!(actor = %actor_id, sequence, %reason, "insert refused");
                (false, reason)
            }
        };
        out.acks.push(pb::InsertAck { schema_version: SCHEMA_VERSION, actor_id, sequence, stored, size, refused });
    }
    Ok(out)
}

/// Validates the requests of a batch in order (decoding each trajectory); returns the
/// valid prefix as items with their log records, and the first error.
fn valid_prefix(batch: Vec<pb::InsertRequest>) -> (Vec<(Item, Bytes)>, Option<Status>) {
    let mut ok = Vec::with_capacity(batch.len());
    for req in batch {
        match Item::from_insert(&req) {
            Ok(item) => ok.push((item, Bytes::from(req.encode_to_vec()))),
            Err(crate::Error::Wire(e)) => {
                let status = Status::from(e);
                return (
                    ok,
                    Some(Status::new(
                        status.code(),
                        format!("insert ({}, {}): {}", req.actor_id, req.sequence, status.message()),
                    )),
                );
            }
            Err(e) => {
                return (
                    ok,
                    Some(Status::invalid_argument(format!("insert ({}, {}): {e}", req.actor_id, req.sequence))),
                )
            }
        }
    }
    (ok, None)
}

/// Trailer key of an insert stream's final status saying what became of the inserts it
/// had not acknowledged: `not-stored` (none of them is kept: send them again as first
/// attempts) or `unknown` (a failed write could not be cut off: send them again to this
/// shard, as retries). A status without it (the connection broke) means unknown.
pub const OUTCOME_KEY: &str = "vlngpt-insert-outcome";

/// Marks a status the shard ends an insert stream with as leaving every unacknowledged
/// insert not stored, unless it already says otherwise.
fn definite(mut status: Status) -> Status {
    if !status.metadata().contains_key(OUTCOME_KEY) {
        status.metadata_mut().insert(OUTCOME_KEY, tonic::metadata::MetadataValue::from_static("not-stored"));
    }
    status
}

/// Limits of one insert stream, read once from the shard's configuration.
struct StreamLimits {
    idle: Duration,
    per_actor: usize,
}

async fn insert_stream(
    shard: Arc<Shard>,
    peer: String,
    mut guard: SlotGuard,
    mut inbound: Streaming<pb::InsertRequest>,
    tx: mpsc::Sender<Result<pb::InsertAck, Status>>,
) {
    let limits = match shard.lock().map(|store| StreamLimits {
        idle: Duration::from_millis(store.config().insert_idle_timeout_ms),
        per_actor: store.config().max_streams_per_actor,
    }) {
        Ok(l) => l,
        Err(status) => {
            let _ = tx.send(Err(definite(status))).await;
            return;
        }
    };
    // only inserts that store something new keep the stream open: a client trickling
    // duplicates (or nothing) gives its slot back after `idle`
    let mut idle_since = tokio::time::Instant::now();
    loop {
        let first = tokio::select! {
            // a message that arrives as the idle deadline passes is taken, not refused
            biased;
            m = inbound.message() => m,
            _ = tokio::time::sleep_until(idle_since + limits.idle) => {
                shard.metrics.idle_streams.inc();
                tracing::info!(%peer, idle_ms = limits.idle.as_millis() as u64, "closing an idle insert stream");
                let _ = tx.send(Err(definite(Status::deadline_exceeded(format!(
                    "insert stream idle (stored nothing new) for {} ms: closed (open a new one to insert again)",
                    limits.idle.as_millis()
                ))))).await;
                return;
            }
            _ = shard.cancel.cancelled() => return,
        };
        let mut batch = match first {
            Ok(Some(m)) => vec![m],
            Ok(None) => return,
            Err(status) => {
                // undecodable or oversized messages, or a client that went away
                shard.metrics.rejected.inc();
                tracing::warn!(%peer, %status, "insert stream failed on receipt");
                let _ = tx.send(Err(definite(status))).await;
                return;
            }
        };
        if guard.actor.is_none() && !guard.claim_actor(&batch[0].actor_id, limits.per_actor) {
            shard.metrics.refused_streams.inc();
            tracing::warn!(%peer, actor = %batch[0].actor_id, limit = limits.per_actor,
                "insert stream refused: that actor id holds every stream it may");
            let _ = tx
                .send(Err(definite(Status::resource_exhausted(format!(
                    "actor '{}' already holds {} insert streams on this shard (--max-streams-per-actor)",
                    batch[0].actor_id, limits.per_actor
                )))))
                .await;
            return;
        }
        let mut ended = false;
        let mut receipt_error = None;
        while batch.len() < MAX_INSERT_BATCH {
            match inbound.message().now_or_never() {
                Some(Ok(Some(m))) => batch.push(m),
                Some(Ok(None)) => {
                    ended = true;
                    break;
                }
                Some(Err(status)) => {
                    receipt_error = Some(status);
                    break;
                }
                None => break,
            }
        }
        let (valid, mut error) = valid_prefix(batch);
        if error.is_none() {
            error = receipt_error;
        }
        if !valid.is_empty() {
            match insert_batch(&shard, valid).await {
                Ok(done) => {
                    if done.stored > 0 {
                        idle_since = tokio::time::Instant::now();
                    }
                    for ack in done.acks {
                        if tx.send(Ok(ack)).await.is_err() {
                            return;
                        }
                    }
                }
                Err(status) => {
                    let _ = tx.send(Err(definite(status))).await;
                    return;
                }
            }
        }
        if let Some(status) = error {
            shard.metrics.rejected.inc();
            tracing::warn!(%peer, %status, "rejected insert");
            let _ = tx.send(Err(definite(status))).await;
            return;
        }
        if ended {
            return;
        }
    }
}

fn sampler_kind(sampler: pb::Sampler, temperature: f64) -> SamplerKind {
    match sampler {
        pb::Sampler::Uniform | pb::Sampler::Unspecified => SamplerKind::Uniform,
        pb::Sampler::LengthWeighted => SamplerKind::LengthWeighted,
        pb::Sampler::PrioritizedReturn => SamplerKind::PrioritizedReturn { temperature },
    }
}

type AckStream = Pin<Box<dyn Stream<Item = Result<pb::InsertAck, Status>> + Send + 'static>>;
type ScanStream = Pin<Box<dyn Stream<Item = Result<pb::ScanResponse, Status>> + Send + 'static>>;

/// Most trajectories per scan page (pages are also cut at [`RESPONSE_BUDGET`] bytes and
/// [`RESPONSE_DECODED_BUDGET`] decoded bytes).
pub const SCAN_PAGE: usize = 64;

/// Stored items collected per hold of the shard's lock during a scan.
const SCAN_CHUNK: usize = 4096;

/// Sends the stored items that pass `filter`, page by page (off the runtime). A lookup by
/// id goes through the shard's id index; any other scan walks the items in chunks of
/// [`SCAN_CHUNK`], taking the lock once per chunk (inserts and samples go on between
/// them), and decodes a trajectory only when the instruction filter needs it.
fn scan_items(shard: Arc<Shard>, filter: Filter, tx: mpsc::Sender<Result<pb::ScanResponse, Status>>) {
    let limit = filter.limit.unwrap_or(usize::MAX);
    let mut sent = 0usize;
    let mut page = Vec::with_capacity(SCAN_PAGE);
    let mut page_bytes = 0usize;
    let mut page_decoded = 0u64;
    let mut cursor = 0u64;
    loop {
        let chunk: Vec<(Bytes, u64, u64)> = {
            let Ok(store) = shard.store.lock() else {
                let _ = tx.blocking_send(Err(Status::internal("replay store lock poisoned")));
                return;
            };
            if let Some(id) = &filter.id {
                store
                    .find(id)
                    .into_iter()
                    .filter(|i| filter.admits(&i.meta))
                    .map(|i| (i.payload.clone(), i.segment, i.decoded_bytes))
                    .collect()
            } else {
                let mut chunk = Vec::new();
                let mut next = cursor.max(store.first_ordinal());
                for (ordinal, item) in store.items_from(cursor, SCAN_CHUNK) {
                    next = ordinal + 1;
                    if filter.admits(&item.meta) {
                        chunk.push((item.payload.clone(), item.segment, item.decoded_bytes));
                    }
                }
                if next == cursor.max(store.first_ordinal()) {
                    // nothing past the cursor: the scan is done
                    cursor = u64::MAX;
                } else {
                    cursor = next;
                }
                chunk
            }
        };
        for (payload, segment, decoded) in chunk {
            if sent >= limit || shard.cancel.is_cancelled() {
                break;
            }
            if filter.instr_id.is_some() {
                // stored items were validated on insert; one that no longer decodes is skipped
                let Ok((record, _)) = vlngpt_proto::codec::decode_trajectory(&payload) else { continue };
                if !filter.matches_instruction(&record) {
                    continue;
                }
            }
            let cost = payload.len() + 24;
            if !page.is_empty()
                && (page.len() == SCAN_PAGE
                    || page_bytes + cost > RESPONSE_BUDGET
                    || page_decoded + decoded > RESPONSE_DECODED_BUDGET)
            {
                let items = std::mem::take(&mut page);
                page_bytes = 0;
                page_decoded = 0;
                if tx.blocking_send(Ok(pb::ScanResponse { schema_version: SCHEMA_VERSION, items })).is_err() {
                    return;
                }
            }
            sent += 1;
            page_bytes += cost;
            page_decoded += decoded;
            page.push(pb::ScannedItem { trajectory: payload, segment });
        }
        if filter.id.is_some() || cursor == u64::MAX || sent >= limit || shard.cancel.is_cancelled() {
            break;
        }
    }
    if !page.is_empty() {
        let _ = tx.blocking_send(Ok(pb::ScanResponse { schema_version: SCHEMA_VERSION, items: page }));
    }
}

#[tonic::async_trait]
impl Replay for ReplayService {
    type InsertStream = AckStream;
    type ScanStream = ScanStream;

    async fn scan(&self, request: Request<pb::ScanRequest>) -> Result<Response<ScanStream>, Status> {
        let filter = Filter::try_from(request.get_ref()).map_err(Status::from)?;
        let (tx, rx) = mpsc::channel(4);
        let shard = self.shard.clone();
        tokio::task::spawn_blocking(move || scan_items(shard, filter, tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn insert(&self, request: Request<Streaming<pb::InsertRequest>>) -> Result<Response<AckStream>, Status> {
        let (limit, per_peer) = {
            let store = self.shard.lock()?;
            (store.config().max_insert_streams, store.config().max_streams_per_peer)
        };
        let addr = request.remote_addr().map(|a| a.to_string());
        let peer = addr.clone().unwrap_or_else(|| "unknown peer".to_string());
        let open = self.shard.insert_streams.fetch_add(1, Ordering::AcqRel);
        // from here on the guard gives back whatever it holds
        let mut guard = SlotGuard { shard: self.shard.clone(), peer: None, actor: None };
        self.shard.metrics.insert_streams.set(open as i64 + 1);
        if open >= limit {
            self.shard.metrics.refused_streams.inc();
            tracing::warn!(%peer, limit, "insert stream refused: every slot is taken");
            return Err(definite(Status::resource_exhausted(format!(
                "this shard already has {limit} insert streams open"
            ))));
        }
        if let Some(addr) = addr {
            let taken = self
                .shard
                .slots
                .lock()
                .map(|mut slots| StreamSlots::take(&mut slots.per_peer, &addr, per_peer))
                .unwrap_or(true);
            if !taken {
                self.shard.metrics.refused_streams.inc();
                tracing::warn!(%peer, limit = per_peer, "insert stream refused: that connection holds every stream it may");
                return Err(definite(Status::resource_exhausted(format!(
                    "connection {peer} already holds {per_peer} insert streams on this shard (--max-streams-per-peer)"
                ))));
            }
            guard.peer = Some(addr);
        }
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(2 * MAX_INSERT_BATCH);
        let shard = self.shard.clone();
        tokio::spawn(insert_stream(shard, peer, guard, inbound, tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sample(&self, request: Request<pb::SampleRequest>) -> Result<Response<pb::SampleResponse>, Status> {
        let req = SampleQuery::try_from(request.get_ref())?;
        let (temperature, rate) = {
            let store = self.shard.lock()?;
            (store.config().priority_temperature, store.config().rate)
        };
        if !rate.batch_possible(u64::from(req.batch_size)) {
            return Err(Status::invalid_argument(format!(
                "SampleRequest.batch_size: {} exceeds what the rate limiter's error buffer ({}) can ever grant",
                req.batch_size, rate.error_buffer
            )));
        }
        let spec = SampleSpec {
            batch_size: req.batch_size as usize,
            sampler: sampler_kind(req.sampler, temperature),
            current_version: req.current_version,
            max_policy_lag: req.max_policy_lag,
        };
        let wait = Duration::from_millis(u64::from(req.wait_ms)).min(MAX_WAIT);
        let mut waited = false;
        let mut reason = String::new();
        let ready = wait_until(&self.shard, Instant::now() + wait, |store| {
            let c = store.counters();
            let ok = if !rate.can_sample(c, spec.batch_size as u64) {
                reason = format!(
                    "rate limiter: {} stored (min_size {}), {} inserts, {} samples",
                    c.size, rate.min_size, c.inserts, c.samples
                );
                false
            } else if !store.has_eligible(&spec) {
                reason = format!(
                    "no trajectory within the policy-lag bound (current version {}, max lag {:?})",
                    spec.current_version, spec.max_policy_lag
                );
                false
            } else {
                true
            };
            waited |= !ok;
            ok
        })
        .await?;
        if waited {
            self.shard.metrics.sample_waits.inc();
        }
        if !ready {
            return Err(Status::deadline_exceeded(format!("no sample within {} ms: {reason}", wait.as_millis())));
        }
        let (picked, size) = {
            let mut store = self.shard.lock()?;
            let picked = store.sample(&spec);
            (picked, store.counters().size)
        };
        self.shard.changed.notify_waiters();
        self.shard.metrics.samples.inc_by(picked.len() as u64);
        let mut trajectories = Vec::with_capacity(picked.len());
        let mut policy_lags = Vec::with_capacity(picked.len());
        for (bytes, lag, offline) in picked {
            if !offline {
                self.shard.metrics.sampled_lag.observe(lag as f64);
            }
            trajectories.push(bytes);
            policy_lags.push(lag);
        }
        Ok(Response::new(pb::SampleResponse { schema_version: SCHEMA_VERSION, trajectories, policy_lags, size }))
    }

    async fn info(&self, request: Request<pb::InfoRequest>) -> Result<Response<pb::InfoResponse>, Status> {
        check_schema("InfoRequest", request.get_ref().schema_version)?;
        self.shard.metrics.info_requests.inc();
        let store = self.shard.lock()?;
        let s = store.stats();
        let c = store.config();
        let (oldest, newest) = s.versions.unwrap_or((0, 0));
        Ok(Response::new(pb::InfoResponse {
            schema_version: SCHEMA_VERSION,
            shard: c.name.clone(),
            size: s.size,
            capacity: c.capacity,
            bytes_in_memory: s.bytes,
            decoded_bytes: s.decoded_bytes,
            log_writable: store.log_error().is_none(),
            log_error: store.log_error().unwrap_or_default().to_string(),
            capacity_bytes: c.capacity_bytes,
            bytes_on_disk: s.bytes_on_disk,
            inserts: s.inserts,
            duplicates: s.duplicates,
            samples: s.samples,
            evictions: s.evictions,
            oldest_policy_version: oldest,
            newest_policy_version: newest,
            compression_ratio: if s.bytes > 0 { s.raw_bytes as f64 / s.bytes as f64 } else { 0.0 },
            segments: s.segments,
            insert_waits: self.shard.metrics.insert_waits.get(),
            sample_waits: self.shard.metrics.sample_waits.get(),
        }))
    }

    async fn flush(&self, request: Request<pb::FlushRequest>) -> Result<Response<pb::FlushResponse>, Status> {
        check_schema("FlushRequest", request.get_ref().schema_version)?;
        let shard = self.shard.clone();
        let (segments, removed) = tokio::task::spawn_blocking(move || {
            let mut store = shard.store.lock().map_err(|_| Status::internal("replay store lock poisoned"))?;
            let removed = store.rotate().map_err(|e| Status::internal(format!("flush failed: {e}")))?;
            Ok::<_, Status>((store.stats().segments, removed))
        })
        .await
        .map_err(|e| Status::internal(format!("flush worker: {e}")))??;
        Ok(Response::new(pb::FlushResponse { schema_version: SCHEMA_VERSION, segments, removed_segments: removed }))
    }
}
