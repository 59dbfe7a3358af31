//! One replay shard's table: trajectories in FIFO order under item and byte capacities,
//! idempotent inserts keyed by (actor id, sequence), the rate limiter's counters, sampling
//! with a policy-lag bound, and the write-ahead log that makes acknowledged inserts
//! survive a crash. Synchronous and lock-free of I/O concerns of its callers: the gRPC
//! service wraps it in a mutex and does the waiting.

use std::collections::{BTreeMap, HashMap, VecDeque};

use bytes::Bytes;
use prost::Message;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use vlngpt_proto::pb;
use vlngpt_proto::trajectory::{TrajectoryMeta, TrajectoryRecord};

use crate::config::ShardConfig;
use crate::error::{Error, Result};
use crate::faults::{self, FaultOp};
use crate::index::WeightIndex;
use crate::rate_limiter::Counters;
use crate::recovery::{read_log_dir, repair};
use crate::sampler::SamplerKind;
use crate::wal::{encode_dropped, segment_path, Dropped, RecordKind, SegmentHeader, SegmentWriter, WriterOptions};
use crate::watermark::{Admission, Watermark, Watermarks, MAX_SEQUENCE};

/// Bytes a shard that stopped taking inserts must be able to write and sync before it
/// takes them again: one insert at the message limit.
pub const PROBE_BYTES: usize = vlngpt_proto::MAX_MESSAGE_BYTES;

/// A probe write a shard makes before it takes inserts again ([`Store::log_probe`]).
#[derive(Debug, Clone)]
pub struct LogProbe {
    dir: std::path::PathBuf,
    faults: Option<crate::faults::FaultInjector>,
}

impl LogProbe {
    /// Writes, syncs and removes a file of [`PROBE_BYTES`] in the shard's directory.
    pub fn run(&self) -> std::io::Result<()> {
        probe_space(&self.dir, PROBE_BYTES, self.faults.as_ref())
    }
}

/// Writes, syncs and removes a file of `bytes` in `dir`: whether the disk takes writes.
fn probe_space(
    dir: &std::path::Path,
    bytes: usize,
    faults: Option<&crate::faults::FaultInjector>,
) -> std::io::Result<()> {
    use std::io::Write;
    let path = dir.join("probe.tmp");
    let written =
        faults::check(faults, FaultOp::Create).and_then(|()| std::fs::File::create(&path)).and_then(|mut f| {
            faults::check(faults, FaultOp::Write)?;
            f.write_all(&vec![0u8; bytes])?;
            faults::check(faults, FaultOp::Sync)?;
            f.sync_all()
        });
    let _ = std::fs::remove_file(&path);
    written
}

/// What the table knows of a stored trajectory without decompressing it.
#[derive(Debug, Clone)]
pub struct Item {
    /// What it is, without its steps.
    pub meta: TrajectoryMeta,
    /// The compressed trajectory as received.
    pub payload: Bytes,
    /// Its uncompressed (protobuf) size.
    pub raw_bytes: u64,
    /// What it takes in memory once decoded
    /// ([`TrajectoryRecord::decoded_bytes`]): what capacities and response limits count.
    pub decoded_bytes: u64,
    /// The client sent it as a retry ([`pb::InsertRequest::retry`]); only the insert's
    /// judging reads it.
    pub retry: bool,
    /// Segment holding it (0 when in memory only).
    pub segment: u64,
}

/// Most trajectory bytes one sample or scan response carries, under the message limit.
pub const RESPONSE_BUDGET: usize = vlngpt_proto::MAX_MESSAGE_BYTES - 32 * 1024;

/// Most bytes the trajectories of one sample or scan response take once decoded (beside
/// [`RESPONSE_BUDGET`] on the wire): what one response can make a client hold. At least
/// 32 trajectories of the default [`ShardConfig::max_trajectory_bytes`]; a response always
/// carries at least one.
pub const RESPONSE_DECODED_BUDGET: u64 = 64 << 20;

/// Largest compressed trajectory an insert may carry: a stored item must fit into one
/// sample or scan response under the message limit, with room for the envelope.
pub const MAX_ITEM_BYTES: usize = vlngpt_proto::MAX_MESSAGE_BYTES - 64 * 1024;

impl Item {
    /// Validates a received insert and extracts its metadata (decoding the trajectory).
    /// The payload is copied: a slice would pin the whole receive buffer (and whatever
    /// padding a client sent with it) for as long as the item is stored.
    pub fn from_insert(req: &pb::InsertRequest) -> Result<Self> {
        Self::from_insert_with_record(req).map(|(item, _)| item)
    }

    /// [`Item::from_insert`], also returning the decoded trajectory (for readers that want
    /// it, so they do not decode it again).
    pub fn from_insert_with_record(req: &pb::InsertRequest) -> Result<(Self, TrajectoryRecord)> {
        vlngpt_proto::check_schema("InsertRequest", req.schema_version)?;
        if req.trajectory.len() > MAX_ITEM_BYTES {
            return Err(vlngpt_proto::WireError::field(
                "InsertRequest",
                "trajectory",
                format!("{} compressed bytes, at most {MAX_ITEM_BYTES}", req.trajectory.len()),
            )
            .into());
        }
        if req.sequence > MAX_SEQUENCE {
            return Err(vlngpt_proto::WireError::field(
                "InsertRequest",
                "sequence",
                format!("{} is above the largest sequence a shard accepts, {MAX_SEQUENCE}", req.sequence),
            )
            .into());
        }
        let (record, raw) = vlngpt_proto::codec::decode_trajectory(&req.trajectory)?;
        if record.actor_id != req.actor_id || record.sequence != req.sequence {
            return Err(vlngpt_proto::WireError::field(
                "InsertRequest",
                "actor_id/sequence",
                format!(
                    "({}, {}) but the trajectory says ({}, {})",
                    req.actor_id, req.sequence, record.actor_id, record.sequence
                ),
            )
            .into());
        }
        let item = Self {
            meta: record.meta(),
            payload: Bytes::copy_from_slice(&req.trajectory),
            raw_bytes: raw as u64,
            decoded_bytes: record.decoded_bytes() as u64,
            retry: req.retry,
            segment: 0,
        };
        Ok((item, record))
    }

    /// Decodes and validates an item record of the log, as at insert, with the decoded
    /// trajectory when `keep_record`; the error says what is wrong.
    pub fn from_log_record(
        payload: &[u8],
        keep_record: bool,
    ) -> std::result::Result<(Self, Option<TrajectoryRecord>), String> {
        let req = pb::InsertRequest::decode(payload).map_err(|e| format!("insert record: {e}"))?;
        Self::from_insert_with_record(&req)
            .map(|(item, record)| (item, keep_record.then_some(record)))
            .map_err(|e| format!("insert record ({}, {}): {e}", req.actor_id, req.sequence))
    }
}

/// The result of one insert.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InsertOutcome {
    /// Stored (and logged).
    Stored,
    /// Already stored earlier: dropped.
    Duplicate,
    /// Not stored (the rest of the batch is judged as if it had not been sent).
    Refused(Refusal),
}

/// Why an insert was refused (nothing of it is stored).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// A field is out of this shard's limits (named in the reason).
    Invalid(String),
    /// Whether it is stored already cannot be told (see [`crate::watermark`]).
    Unknown(String),
}

/// A sample request, validated.
#[derive(Debug, Clone, Copy)]
pub struct SampleSpec {
    /// Items wanted.
    pub batch_size: usize,
    /// Selector.
    pub sampler: SamplerKind,
    /// The requester's current version.
    pub current_version: u64,
    /// Largest lag accepted (`None`: unbounded).
    pub max_policy_lag: Option<u64>,
}

/// Counters and sizes of a shard.
#[derive(Debug, Clone, Default)]
pub struct StoreStats {
    /// Items stored.
    pub size: u64,
    /// Compressed bytes in memory.
    pub bytes: u64,
    /// Bytes the stored items take once decoded (what `capacity_bytes` bounds).
    pub decoded_bytes: u64,
    /// Uncompressed bytes of the stored items.
    pub raw_bytes: u64,
    /// Accepted inserts.
    pub inserts: u64,
    /// Dropped duplicate inserts.
    pub duplicates: u64,
    /// Items sampled.
    pub samples: u64,
    /// Items evicted.
    pub evictions: u64,
    /// Oldest and newest policy version held (of policy data).
    pub versions: Option<(u64, u64)>,
    /// Segment files.
    pub segments: u64,
    /// Bytes of segment files.
    pub bytes_on_disk: u64,
    /// Watermarks of stale actors pruned.
    pub pruned_watermarks: u64,
}

/// Segments of the log, with the live items each holds.
#[derive(Debug, Default)]
struct SegmentBook {
    live: BTreeMap<u64, (u64, u64)>,
}

/// What recovery found and did.
#[derive(Debug, Default, Clone)]
pub struct Recovery {
    /// Items restored.
    pub items: u64,
    /// Segments read.
    pub segments: u64,
    /// Damaged ranges and records: (segment, offset, reason). Every valid record around
    /// them was recovered.
    pub damage: Vec<(std::path::PathBuf, u64, String)>,
    /// Segments the log's headers expect that are gone.
    pub missing: Vec<u64>,
    /// Files named like segments that were left alone.
    pub strays: Vec<std::path::PathBuf>,
    /// Copies of damaged segments made in `quarantine/`.
    pub quarantined: Vec<std::path::PathBuf>,
    /// Torn tails cut off the newest segment: (segment, offset).
    pub truncated: Vec<(std::path::PathBuf, u64)>,
    /// Why no segment could be started (inserts are refused until one can).
    pub log_error: Option<String>,
    /// Seconds spent reading and decoding the log.
    pub read_seconds: f64,
    /// Seconds spent rebuilding the table and its indexes.
    pub index_seconds: f64,
}

/// A replay shard's table.
#[derive(Debug)]
pub struct Store {
    config: ShardConfig,
    items: VecDeque<Item>,
    watermarks: Watermarks,
    /// When each actor's watermark last moved (a counter), to prune the stalest.
    recency: HashMap<String, u64>,
    tick: u64,
    stats: StoreStats,
    writer: Option<SegmentWriter>,
    /// Number the next segment gets.
    next_segment: u64,
    /// Void ranges of segments still on disk, repeated in every new header.
    voids: Vec<(u64, u64)>,
    /// Why the log cannot be written now (inserts are refused).
    log_error: Option<String>,
    /// A void range is declared in memory only: no segment could be started since.
    unsaved_void: bool,
    /// Replaying the log at open (watermarks are pruned after it).
    recovering: bool,
    book: SegmentBook,
    rng: Pcg64Mcg,
    /// Ordinal (insertion number) of `items[0]`.
    head: u64,
    /// Sampling index over every item (see [`crate::index`]); also gives the oldest and
    /// newest policy version held.
    index: WeightIndex,
    /// Ordinals by key hash and by episode id, for lookups by id.
    ids: IdIndex,
}

/// Ordinals by a 64-bit id; ids shared by several items (collisions, or clients that
/// reuse episode ids) spill into a list.
#[derive(Debug, Default)]
struct IdIndex {
    first: HashMap<u64, u64>,
    more: HashMap<u64, Vec<u64>>,
}

impl IdIndex {
    fn add(&mut self, id: u64, ordinal: u64) {
        match self.first.entry(id) {
            std::collections::hash_map::Entry::Vacant(v) => {
                v.insert(ordinal);
            }
            std::collections::hash_map::Entry::Occupied(_) => self.more.entry(id).or_default().push(ordinal),
        }
    }

    fn remove(&mut self, id: u64, ordinal: u64) {
        if self.first.get(&id) == Some(&ordinal) {
            match self.more.get_mut(&id) {
                Some(rest) => {
                    let next = rest.remove(0);
                    if rest.is_empty() {
                        self.more.remove(&id);
                    }
                    self.first.insert(id, next);
                }
                None => {
                    self.first.remove(&id);
                }
            }
        } else if let Some(rest) = self.more.get_mut(&id) {
            rest.retain(|&o| o != ordinal);
            if rest.is_empty() {
                self.more.remove(&id);
            }
        }
    }

    /// Indexes `item` at `ordinal` by the hash of its key, and by its episode id when that
    /// differs.
    fn add_item(&mut self, item: &Item, ordinal: u64) {
        let (key, episode) = item_ids(item);
        self.add(key, ordinal);
        if let Some(e) = episode {
            self.add(e, ordinal);
        }
    }

    /// Undoes [`IdIndex::add_item`].
    fn remove_item(&mut self, item: &Item, ordinal: u64) {
        let (key, episode) = item_ids(item);
        self.remove(key, ordinal);
        if let Some(e) = episode {
            self.remove(e, ordinal);
        }
    }

    fn get(&self, id: u64) -> impl Iterator<Item = u64> + '_ {
        self.first.get(&id).copied().into_iter().chain(self.more.get(&id).into_iter().flatten().copied())
    }
}

/// The ids an item is found by: the hash of its key, and its episode id when that differs.
fn item_ids(item: &Item) -> (u64, Option<u64>) {
    let key = vlngpt_proto::trajectory::episode_id(&item.meta.actor_id, item.meta.sequence);
    (key, (item.meta.episode_id != key).then_some(item.meta.episode_id))
}

/// The sampling index's rank of an item: demonstrations always pass the lag bound.
fn rank(item: &Item) -> u64 {
    if item.meta.offline {
        u64::MAX
    } else {
        item.meta.policy_version
    }
}

impl Store {
    /// Opens a shard: recovers every logged item from its directory (if any) through the
    /// shared reader ([`crate::recovery`]), quarantines damaged segments, and starts a new
    /// segment. A disk too full for a new segment does not stop the shard: it serves what
    /// it holds and refuses inserts until a segment can be started.
    pub fn open(config: ShardConfig) -> Result<(Self, Recovery)> {
        config.validate().map_err(Error::Config)?;
        let mut store = Self {
            rng: Pcg64Mcg::seed_from_u64(config.seed),
            index: WeightIndex::new(config.priority_temperature),
            config,
            items: VecDeque::new(),
            watermarks: Watermarks::new(),
            recency: HashMap::new(),
            tick: 0,
            stats: StoreStats::default(),
            writer: None,
            next_segment: 1,
            voids: Vec::new(),
            log_error: None,
            unsaved_void: false,
            recovering: false,
            book: SegmentBook::default(),
            head: 0,
            ids: IdIndex::default(),
        };
        let mut recovery = Recovery::default();
        if let Some(dir) = store.config.dir.clone() {
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            let started = std::time::Instant::now();
            let log = read_log_dir(&dir)?;
            recovery.read_seconds = started.elapsed().as_secs_f64();
            let repairs = repair(&dir, &log, store.config.faults.as_ref())?;
            for s in &log.segments {
                recovery.segments += 1;
                let bytes = repairs.truncated.iter().find(|(p, _)| *p == s.path).map_or(s.file_bytes, |(_, at)| *at);
                store.book.live.insert(s.number, (0, bytes));
                for d in s.problems() {
                    tracing::warn!(segment = %s.path.display(), offset = d.offset, end = d.end, reason = %d.reason,
                        "damaged replay segment: skipped");
                    recovery.damage.push((s.path.clone(), d.offset, d.reason.clone()));
                }
            }
            for n in &log.missing {
                tracing::error!(segment = %segment_path(&dir, *n).display(), "replay segment missing: its items are lost");
            }
            for p in &log.strays {
                tracing::warn!(file = %p.display(), "not a segment of this log: left alone");
            }
            for actor in log.watermarks.actors.keys() {
                store.tick += 1;
                store.recency.insert(actor.clone(), store.tick);
            }
            store.watermarks = log.watermarks.clone();
            store.voids = log.voids.clone();
            store.next_segment = log.last().map_or(1, |n| n + 1);
            let started = std::time::Instant::now();
            // pruned once every item is in, by the log's order: pruning while replaying
            // would forget actors whose items come later
            store.recovering = true;
            for logged in log.items {
                recovery.items += 1;
                store.admit(logged.item);
            }
            store.recovering = false;
            store.prune_watermarks();
            recovery.index_seconds = started.elapsed().as_secs_f64();
            recovery.missing = log.missing;
            recovery.strays = log.strays;
            recovery.quarantined = repairs.quarantined;
            recovery.truncated = repairs.truncated;
            store.stats.inserts = store.items.len() as u64;
            if let Err(e) = store.start_segment() {
                tracing::error!(error = %e, "cannot start a replay segment: inserts are refused until one can");
                recovery.log_error = Some(e.to_string());
            }
            store.drop_dead_segments();
        }
        Ok((store, recovery))
    }

    /// The configuration.
    pub fn config(&self) -> &ShardConfig {
        &self.config
    }

    /// Compressed bytes held in memory.
    pub fn bytes(&self) -> u64 {
        self.stats.bytes
    }

    /// Bytes the stored items take once decoded.
    pub fn decoded_bytes(&self) -> u64 {
        self.stats.decoded_bytes
    }

    /// The rate limiter's counters.
    pub fn counters(&self) -> Counters {
        Counters { size: self.items.len() as u64, inserts: self.stats.inserts, samples: self.stats.samples }
    }

    /// Notes `seq` as stored in `actor`'s watermark and prunes the watermarks of the
    /// actors heard from least recently beyond [`ShardConfig::max_watermarks`].
    fn note_watermark(&mut self, actor: &str, seq: u64) {
        self.tick += 1;
        // known actors (nearly every insert) cost no allocation
        self.watermarks.record(actor, seq);
        match self.recency.get_mut(actor) {
            Some(t) => *t = self.tick,
            None => {
                self.recency.insert(actor.to_string(), self.tick);
            }
        }
        if !self.recovering {
            self.prune_watermarks();
        }
    }

    /// Forgets the watermarks of the actors heard from least recently beyond
    /// [`ShardConfig::max_watermarks`] (once the map is an eighth over it), counting them:
    /// a retry from an actor the shard does not know is refused from then on.
    fn prune_watermarks(&mut self) {
        let max = self.config.max_watermarks;
        if self.watermarks.len() > max + max / 8 {
            let mut by_age: Vec<(u64, String)> = self.recency.iter().map(|(a, t)| (*t, a.clone())).collect();
            by_age.sort_unstable();
            for (_, actor) in by_age.into_iter().take(self.watermarks.len() - max) {
                self.watermarks.actors.remove(&actor);
                self.recency.remove(&actor);
                self.watermarks.pruned += 1;
                self.stats.pruned_watermarks += 1;
            }
        }
    }

    /// Why inserts are refused now (`None`: the log is writable or there is none).
    pub fn log_error(&self) -> Option<&str> {
        self.log_error.as_deref()
    }

    /// After a failed insert: whether its batch could not be cut off the log. It is
    /// declared void in the header of the next segment the shard starts; until one could be
    /// started (a read-only disk allows none), a restart may find the batch in the log, so
    /// the refusal cannot promise it is not stored.
    pub fn outcome_unknown(&self) -> bool {
        self.unsaved_void || self.writer.as_ref().is_some_and(|w| w.void_from().is_some())
    }

    /// Tries to make the log writable again after a failure (a new segment, declaring what
    /// must be void); returns whether it is. Called periodically by the server so a shard
    /// that stopped taking inserts notices by itself when the disk is back; the server runs
    /// the probe write of [`Store::log_probe`] outside the store's lock and hands its result
    /// to [`Store::resume_log`], which is what this does in one go.
    pub fn probe_log(&mut self) -> bool {
        let space = self.log_probe().map(|probe| probe.run());
        self.resume_log(space)
    }

    fn log_writable(&self) -> bool {
        self.log_error.is_none() && self.writer.as_ref().is_none_or(|w| w.poisoned().is_none())
    }

    /// What to write before the log counts as writable again (`None`: it is writable, or
    /// there is no log).
    pub fn log_probe(&self) -> Option<LogProbe> {
        if self.log_writable() {
            return None;
        }
        self.config.dir.clone().map(|dir| LogProbe { dir, faults: self.config.faults.clone() })
    }

    /// With the result of the probe write (`None`: none was needed), tries to start a fresh
    /// segment; returns whether the log is writable.
    pub fn resume_log(&mut self, space: Option<std::io::Result<()>>) -> bool {
        match space {
            None if self.log_writable() => true,
            Some(Err(e)) => {
                // room for at least one full-size insert first: a disk that frees only what a
                // cut off batch held would otherwise flap between writable and not
                self.log_error = Some(format!("no room for a {PROBE_BYTES}-byte write: {e}"));
                false
            }
            _ => self.ensure_writer().is_ok() && self.log_error.is_none(),
        }
    }

    /// Starts segment `next_segment`, with a header naming the segments still held and the
    /// void ranges. On failure the number is skipped (a half-made file may remain).
    fn start_segment(&mut self) -> Result<()> {
        let Some(dir) = self.config.dir.clone() else { return Ok(()) };
        let number = self.next_segment;
        self.next_segment += 1;
        let header = SegmentHeader { live: self.book.live.keys().copied().collect(), void: self.voids.clone() };
        let options = WriterOptions {
            segment_bytes: self.config.segment_bytes,
            sync: self.config.sync,
            faults: self.config.faults.clone(),
        };
        match SegmentWriter::create(&dir, number, options, &self.watermarks, &header) {
            Ok(writer) => {
                self.book.live.insert(number, (0, writer.bytes()));
                self.writer = Some(writer);
                self.log_error = None;
                self.unsaved_void = false;
                Ok(())
            }
            Err(e) => {
                self.log_error = Some(e.to_string());
                Err(Error::LogUnavailable(e.to_string()))
            }
        }
    }

    /// Makes sure a healthy segment is open: moves on from a poisoned one (declaring its
    /// uncut range void) and retries starting one after an earlier failure.
    fn ensure_writer(&mut self) -> Result<()> {
        if self.config.dir.is_none() {
            return Ok(());
        }
        if let Some(w) = &self.writer {
            if w.poisoned().is_none() {
                return Ok(());
            }
            if let Some(from) = w.void_from() {
                self.voids.push((w.number(), from));
                self.unsaved_void = true;
            }
            self.writer = None;
        }
        self.start_segment()
    }

    /// Adds an item in memory (already logged), evicting the oldest beyond capacity.
    fn admit(&mut self, item: Item) {
        self.note_watermark(&item.meta.actor_id, item.meta.sequence);
        self.stats.bytes += item.payload.len() as u64;
        self.stats.raw_bytes += item.raw_bytes;
        self.stats.decoded_bytes += item.decoded_bytes;
        if let Some(entry) = self.book.live.get_mut(&item.segment) {
            entry.0 += 1;
        }
        let ordinal = self.head + self.items.len() as u64;
        self.index.insert((rank(&item), ordinal), item.meta.length, item.meta.total_return);
        self.ids.add_item(&item, ordinal);
        self.items.push_back(item);
        while self.items.len() as u64 > self.config.capacity || self.stats.decoded_bytes > self.config.capacity_bytes {
            let Some(old) = self.items.pop_front() else { break };
            let ordinal = self.head;
            self.head += 1;
            self.index.remove((rank(&old), ordinal));
            self.ids.remove_item(&old, ordinal);
            self.stats.bytes -= old.payload.len() as u64;
            self.stats.raw_bytes -= old.raw_bytes;
            self.stats.decoded_bytes -= old.decoded_bytes;
            self.stats.evictions += 1;
            if let Some(entry) = self.book.live.get_mut(&old.segment) {
                entry.0 = entry.0.saturating_sub(1);
            }
        }
    }

    /// Whether `item` must be stored (`Ok(true)`), is a duplicate, or is refused, given
    /// the watermarks as this batch has moved them so far (`moved`).
    fn admission(&self, item: &Item, moved: &HashMap<String, Option<Watermark>>) -> std::result::Result<bool, Refusal> {
        if item.decoded_bytes > self.config.max_trajectory_bytes {
            return Err(Refusal::Invalid(format!(
                "InsertRequest.trajectory: decodes to {} bytes, more than this shard's limit of {} \
                 (--max-trajectory-bytes)",
                item.decoded_bytes, self.config.max_trajectory_bytes
            )));
        }
        let actor = item.meta.actor_id.as_str();
        let mark = match moved.get(actor) {
            Some(m) => m.as_ref(),
            None => self.watermarks.get(actor),
        };
        match crate::watermark::check(mark, self.watermarks.pruned, actor, item.meta.sequence, item.retry) {
            Admission::Store => Ok(true),
            Admission::Duplicate => Ok(false),
            Admission::Refuse(reason) => Err(Refusal::Unknown(reason)),
        }
    }

    /// Inserts a batch of validated items: each is checked against the watermarks (as the
    /// batch moves them, in order, exactly as recovery replays the log), logged, and the
    /// log committed once (group commit) before this returns. `Ok` means every stored item
    /// is in the log as durably as the sync policy promises; a refused item is not stored
    /// and changes nothing for the rest. On `Err` none of the batch is
    /// stored: the batch was cut off the log again, or, when even that failed
    /// ([`Store::outcome_unknown`]), declared void in the next segment the shard starts.
    pub fn insert_batch(&mut self, items: Vec<(Item, Bytes)>) -> Result<Vec<InsertOutcome>> {
        self.ensure_writer()?;
        let mut outcomes = Vec::with_capacity(items.len());
        let mut fresh = Vec::new();
        let mut moved: HashMap<String, Option<Watermark>> = HashMap::new();
        let mut written = 0;
        for (mut item, record) in items {
            match self.admission(&item, &moved) {
                Ok(true) => {}
                Ok(false) => {
                    self.stats.duplicates += 1;
                    outcomes.push(InsertOutcome::Duplicate);
                    continue;
                }
                Err(refusal) => {
                    outcomes.push(InsertOutcome::Refused(refusal));
                    continue;
                }
            }
            let actor = item.meta.actor_id.clone();
            let base = self.watermarks.get(&actor).copied();
            let mark = moved.entry(actor).or_insert(base);
            match mark {
                Some(m) => m.record(item.meta.sequence),
                None => *mark = Some(Watermark::first(item.meta.sequence)),
            }
            if let Some(writer) = self.writer.as_mut() {
                match writer.append(RecordKind::Item, &record) {
                    Ok(n) => written += n,
                    Err(e) => {
                        // nothing of a refused batch may reach the log later
                        writer.discard_pending();
                        return Err(e);
                    }
                }
                item.segment = writer.number();
            }
            fresh.push(item);
            outcomes.push(InsertOutcome::Stored);
        }
        if let Some(writer) = self.writer.as_mut() {
            if let Err(e) = writer.commit() {
                self.log_error = Some(e.to_string());
                return Err(e);
            }
            if let Some(entry) = self.book.live.get_mut(&writer.number()) {
                entry.1 += written;
            }
        }
        for item in fresh {
            self.stats.inserts += 1;
            self.admit(item);
        }
        if self.writer.as_ref().is_some_and(SegmentWriter::is_full) {
            // the batch is stored; a failed rotation only affects later inserts
            if let Err(e) = self.rotate() {
                tracing::error!(error = %e, "replay segment rotation failed");
            }
        }
        Ok(outcomes)
    }

    /// Syncs the current segment, starts a new one and deletes segments whose items have
    /// all been evicted. Returns how many segments were deleted.
    pub fn rotate(&mut self) -> Result<u64> {
        if let Some(w) = self.writer.as_mut() {
            // a failed sync poisons the segment; ensure_writer then declares what it must
            let _ = w.sync_now();
            if w.poisoned().is_none() {
                self.writer = None;
            }
        }
        self.ensure_writer()?;
        Ok(self.drop_dead_segments())
    }

    /// fsyncs the current segment; a failure makes the log unwritable until a new segment
    /// can be started ([`Store::probe_log`]).
    pub fn sync(&mut self) -> Result<()> {
        let synced = match self.writer.as_mut() {
            Some(w) => w.sync_now(),
            None => Ok(()),
        };
        if let Err(e) = &synced {
            self.log_error = Some(e.to_string());
        }
        synced
    }

    /// Deletes segments without live items (never the active one). Each deletion is first
    /// recorded in the active segment, so recovery can tell it from a lost segment; with no
    /// writable segment nothing is deleted. Returns how many were deleted.
    fn drop_dead_segments(&mut self) -> u64 {
        let Some(dir) = self.config.dir.clone() else { return 0 };
        let active = self.writer.as_ref().map(SegmentWriter::number);
        let dead: Vec<u64> =
            self.book.live.iter().filter(|(n, (live, _))| *live == 0 && Some(**n) != active).map(|(n, _)| *n).collect();
        let mut removed = 0;
        for n in dead {
            let Some(writer) = self.writer.as_mut() else { break };
            let marked = writer.append(RecordKind::Dropped, &encode_dropped(Dropped { segment: n })).and_then(|b| {
                writer.commit()?;
                Ok(b)
            });
            match marked {
                Ok(b) => {
                    let number = writer.number();
                    if let Some(entry) = self.book.live.get_mut(&number) {
                        entry.1 += b;
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, "could not record a segment deletion; keeping the segment");
                    break;
                }
            }
            let path = segment_path(&dir, n);
            let gone = faults::check(self.config.faults.as_ref(), FaultOp::Remove)
                .and_then(|()| std::fs::remove_file(&path))
                .or_else(|e| if e.kind() == std::io::ErrorKind::NotFound { Ok(()) } else { Err(e) });
            match gone {
                Ok(()) => {
                    self.book.live.remove(&n);
                    self.voids.retain(|(s, _)| *s != n);
                    removed += 1;
                }
                Err(e) => tracing::error!(segment = %path.display(), error = %e, "could not delete a dead segment"),
            }
        }
        removed
    }

    /// The lowest policy version `spec` accepts (demonstrations are always eligible).
    fn floor(spec: &SampleSpec) -> u64 {
        spec.max_policy_lag.map_or(0, |lag| spec.current_version.saturating_sub(lag))
    }

    /// Whether any item is eligible for `spec` (O(log n)).
    pub fn has_eligible(&self, spec: &SampleSpec) -> bool {
        self.index.count_from(Self::floor(spec)) > 0
    }

    /// Samples `spec.batch_size` eligible items (with replacement) through the index, in
    /// O(log n) each; returns their payloads, policy lags and whether each is a
    /// demonstration, counting them for the rate limiter. Stops early (at least one item)
    /// where the payloads would pass [`RESPONSE_BUDGET`] or their decoded sizes
    /// [`RESPONSE_DECODED_BUDGET`]: the caller asks again for the rest. Empty when none is eligible.
    pub fn sample(&mut self, spec: &SampleSpec) -> Vec<(Bytes, u64, bool)> {
        let picks = self.index.sample(Self::floor(spec), spec.sampler, spec.batch_size, &mut self.rng);
        let mut out = Vec::with_capacity(picks.len());
        let mut bytes = 0usize;
        let mut decoded = 0u64;
        for ordinal in picks {
            let item = &self.items[(ordinal - self.head) as usize];
            // each item costs its bytes plus a few for the length prefix and the lag
            let cost = item.payload.len() + 16;
            if !out.is_empty()
                && (bytes + cost > RESPONSE_BUDGET || decoded + item.decoded_bytes > RESPONSE_DECODED_BUDGET)
            {
                break;
            }
            bytes += cost;
            decoded += item.decoded_bytes;
            out.push((
                item.payload.clone(),
                spec.current_version.saturating_sub(item.meta.policy_version),
                item.meta.offline,
            ));
        }
        self.stats.samples += out.len() as u64;
        out
    }

    /// The stored items, oldest first.
    pub fn items(&self) -> impl Iterator<Item = &Item> {
        self.items.iter()
    }

    /// The ordinal (insertion number) of the oldest stored item; the newest is
    /// `first_ordinal() + size - 1`. Ordinals are never reused.
    pub fn first_ordinal(&self) -> u64 {
        self.head
    }

    /// Up to `max` stored items from ordinal `from` on (or from the oldest, if that was
    /// evicted), each with its ordinal.
    pub fn items_from(&self, from: u64, max: usize) -> impl Iterator<Item = (u64, &Item)> {
        let start = (from.saturating_sub(self.head) as usize).min(self.items.len());
        let first = self.head + start as u64;
        self.items.range(start..).take(max).enumerate().map(move |(i, item)| (first + i as u64, item))
    }

    /// The items named by `id` (a key `<actor_id>:<sequence>` or an episode id), found
    /// through the id index in O(1), oldest first.
    pub fn find(&self, id: &str) -> Vec<&Item> {
        let hash = match id.parse::<u64>() {
            Ok(episode) => Some(episode),
            Err(_) => id.rsplit_once(':').and_then(|(actor, seq)| {
                seq.parse::<u64>().ok().map(|s| vlngpt_proto::trajectory::episode_id(actor, s))
            }),
        };
        let mut ordinals: Vec<u64> = hash.map(|h| self.ids.get(h).collect()).unwrap_or_default();
        ordinals.sort_unstable();
        ordinals.dedup();
        ordinals.into_iter().map(|o| &self.items[(o - self.head) as usize]).filter(|i| i.meta.is_named(id)).collect()
    }

    /// Sizes and counters.
    pub fn stats(&self) -> StoreStats {
        let mut s = self.stats.clone();
        s.size = self.items.len() as u64;
        s.versions = self.index.rank_bounds_below(u64::MAX);
        s.segments = self.book.live.len() as u64;
        s.bytes_on_disk = self.book.live.values().map(|(_, b)| b).sum();
        s
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use vlngpt_proto::trajectory::{EpisodeOutcome, RecordedStep, TrajectoryRecord};

    use super::*;
    use crate::faults::{Fault, FaultInjector};
    use crate::wal::SyncPolicy;

    /// An insert of a small trajectory of `actor` (episode id `31 · seq + 7`).
    pub(crate) fn insert(actor: &str, seq: u64, version: u64, steps: usize) -> pb::InsertRequest {
        let record = TrajectoryRecord {
            episode_id: seq.wrapping_mul(31).wrapping_add(7),
            actor_id: actor.into(),
            sequence: seq,
            policy_version: version,
            instr_id: format!("{seq}_0"),
            scan: "scan".into(),
            target_return: 2.0,
            steps: (0..steps)
                .map(|i| RecordedStep {
                    viewpoint: format!("vp{i}"),
                    heading: 0.1,
                    elevation: 0.0,
                    candidates: vec!["a".into(), "b".into()],
                    action: 1,
                    reward: 0.5,
                    log_prob: -0.7,
                    entropy: 0.6,
                })
                .collect(),
            outcome: EpisodeOutcome { success: true, nav_error: 1.0, path_length: 5.0, total_return: 1.5, spl: 0.8 },
            offline: false,
        };
        pb::InsertRequest {
            schema_version: vlngpt_proto::SCHEMA_VERSION,
            actor_id: actor.into(),
            sequence: seq,
            trajectory: vlngpt_proto::codec::encode_trajectory(&record).into(),
            retry: false,
        }
    }

    fn put(store: &mut Store, req: pb::InsertRequest) -> InsertOutcome {
        let item = Item::from_insert(&req).expect("valid");
        let bytes: Bytes = req.encode_to_vec().into();
        store.insert_batch(vec![(item, bytes)]).expect("insert").remove(0)
    }

    #[test]
    fn fifo_eviction_duplicates_lag_bound_and_recovery() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = ShardConfig {
            dir: Some(dir.path().to_path_buf()),
            capacity: 5,
            segment_bytes: 2048,
            sync: SyncPolicy::Always,
            ..ShardConfig::default()
        };
        let (mut store, rec) = Store::open(config.clone()).expect("open");
        assert_eq!(rec.items, 0);
        for seq in 1..=8 {
            assert_eq!(put(&mut store, insert("a", seq, seq, 3)), InsertOutcome::Stored);
        }
        assert_eq!(put(&mut store, insert("a", 4, 4, 3)), InsertOutcome::Duplicate, "retry of an evicted item");
        assert_eq!(put(&mut store, insert("a", 8, 8, 3)), InsertOutcome::Duplicate);
        let stats = store.stats();
        assert_eq!((stats.size, stats.inserts, stats.duplicates, stats.evictions), (5, 8, 2, 3));
        assert_eq!(stats.versions, Some((4, 8)));
        let seqs: Vec<u64> = store.items().map(|i| i.meta.sequence).collect();
        assert_eq!(seqs, vec![4, 5, 6, 7, 8]);
        // lag bound: current 10, max lag 3 → versions >= 7 only
        let spec =
            SampleSpec { batch_size: 50, sampler: SamplerKind::Uniform, current_version: 10, max_policy_lag: Some(3) };
        let got = store.sample(&spec);
        assert_eq!(got.len(), 50);
        assert!(got.iter().all(|(_, lag, _)| *lag <= 3));
        let tight = SampleSpec { max_policy_lag: Some(1), ..spec };
        assert!(store.sample(&tight).is_empty(), "nothing is fresh enough");
        drop(store);

        let (store, rec) = Store::open(config).expect("reopen");
        assert_eq!(rec.items, 8, "every logged insert replays (then FIFO-evicts to capacity)");
        let seqs: Vec<u64> = store.items().map(|i| i.meta.sequence).collect();
        assert_eq!(seqs, vec![4, 5, 6, 7, 8]);
        let mut store = store;
        assert_eq!(put(&mut store, insert("a", 2, 2, 3)), InsertOutcome::Duplicate, "watermarks survive restarts");
        assert_eq!(put(&mut store, insert("b", 1, 9, 3)), InsertOutcome::Stored);
    }

    #[test]
    fn lookups_by_id_and_version_bounds_follow_evictions() {
        let (mut store, _) = Store::open(ShardConfig { capacity: 4, ..ShardConfig::default() }).expect("open");
        for (seq, version) in [(1, 9), (2, 3), (3, 5), (4, 5), (5, 7), (6, 4)] {
            put(&mut store, insert("a:b", seq, version, 2));
        }
        // items 1 and 2 (versions 9 and 3) were evicted
        assert_eq!(store.stats().versions, Some((4, 7)));
        assert!(store.find("a:b:1").is_empty(), "evicted");
        let found = store.find("a:b:4");
        assert_eq!(
            found.iter().map(|i| i.meta.sequence).collect::<Vec<_>>(),
            vec![4],
            "a key with a colon in the actor id"
        );
        // episode ids here are not the key hash: found by episode id too
        assert_eq!(store.find(&(5 * 31 + 7).to_string()).len(), 1);
        assert!(store.find("nobody:4").is_empty());
        assert!(store.find("garbage").is_empty());
        let ordinals: Vec<u64> = store.items_from(0, 10).map(|(o, _)| o).collect();
        assert_eq!(ordinals, vec![2, 3, 4, 5]);
        assert_eq!(store.items_from(4, 10).count(), 2);
        let spec = SampleSpec {
            batch_size: 200,
            sampler: SamplerKind::LengthWeighted,
            current_version: 7,
            max_policy_lag: Some(2),
        };
        let lags: std::collections::BTreeSet<u64> = store.sample(&spec).into_iter().map(|(_, lag, _)| lag).collect();
        assert_eq!(lags, [0, 2].into_iter().collect(), "versions 7 and 5 only");
    }

    #[test]
    fn fully_evicted_segments_are_deleted_online() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = ShardConfig {
            dir: Some(dir.path().to_path_buf()),
            capacity: 4,
            segment_bytes: 1024,
            sync: SyncPolicy::Never,
            ..ShardConfig::default()
        };
        let (mut store, _) = Store::open(config.clone()).expect("open");
        for seq in 1..=60 {
            put(&mut store, insert("a", seq, 1, 4));
        }
        let segments = crate::wal::list_segments(dir.path()).expect("list").numbers.len();
        assert!(segments <= 4, "{segments} segments left for 4 live items");
        drop(store);
        let (store, _) = Store::open(config).expect("reopen");
        let seqs: Vec<u64> = store.items().map(|i| i.meta.sequence).collect();
        assert_eq!(seqs, vec![57, 58, 59, 60]);
    }

    #[test]
    fn mismatched_insert_keys_are_refused_by_name() {
        let mut req = insert("a", 3, 1, 2);
        req.sequence = 4;
        let e = Item::from_insert(&req).expect_err("mismatch");
        assert!(e.to_string().contains("actor_id/sequence"), "{e}");
        req.trajectory = Bytes::from_static(b"not zstd");
        let e = Item::from_insert(&req).expect_err("garbage");
        assert!(e.to_string().contains("zstd"), "{e}");
    }

    fn try_put(store: &mut Store, req: &pb::InsertRequest) -> Result<InsertOutcome> {
        let item = Item::from_insert(req).expect("valid");
        let bytes: Bytes = req.encode_to_vec().into();
        Ok(store.insert_batch(vec![(item, bytes)])?.remove(0))
    }

    fn shard(dir: &std::path::Path, segment_bytes: u64, faults: Option<FaultInjector>) -> ShardConfig {
        ShardConfig {
            dir: Some(dir.to_path_buf()),
            capacity: 100_000,
            segment_bytes,
            sync: SyncPolicy::Always,
            faults,
            ..ShardConfig::default()
        }
    }

    fn sequences(store: &Store) -> Vec<u64> {
        store.items().map(|i| i.meta.sequence).collect()
    }

    /// Inserts `seqs` of actor "a" and returns the acknowledged ones.
    fn put_all(store: &mut Store, seqs: impl IntoIterator<Item = u64>) -> Vec<u64> {
        seqs.into_iter()
            .filter(|&seq| matches!(try_put(store, &insert("a", seq, 1, 3)), Ok(InsertOutcome::Stored)))
            .collect()
    }

    #[test]
    fn a_full_disk_at_rotation_refuses_inserts_instead_of_acknowledging_them_unlogged() {
        let dir = tempfile::tempdir().expect("tempdir");
        let faults = FaultInjector::new();
        let config = shard(dir.path(), 1024, Some(faults.clone()));
        let (mut store, _) = Store::open(config.clone()).expect("open");
        let mut acked = put_all(&mut store, 1..=10);
        // the disk fills: no new segment can be created or written
        faults.fail_always(FaultOp::Create, Fault::NoSpace);
        faults.fail_always(FaultOp::Write, Fault::NoSpace);
        let during = put_all(&mut store, 11..=60);
        assert!(store.log_error().is_some(), "the shard says why it refuses inserts");
        acked.extend(&during);
        // space comes back
        faults.clear();
        acked.extend(put_all(&mut store, 61..=80));
        assert!(store.log_error().is_none());
        assert!(acked.len() >= 30 && acked.len() < 80, "{} acknowledged", acked.len());
        drop(store);
        let (store, rec) = Store::open(config).expect("reopen");
        assert_eq!(sequences(&store), acked, "exactly the acknowledged inserts come back");
        assert!(rec.damage.is_empty(), "{:?}", rec.damage);
    }

    #[test]
    fn a_short_write_leaves_no_half_frame_for_later_frames_to_follow() {
        let dir = tempfile::tempdir().expect("tempdir");
        let faults = FaultInjector::new();
        let config = shard(dir.path(), 1 << 20, Some(faults.clone()));
        let (mut store, _) = Store::open(config.clone()).expect("open");
        let mut acked = put_all(&mut store, 1..=5);
        faults.fail_nth(FaultOp::Write, 1, Fault::ShortWrite(20));
        assert!(try_put(&mut store, &insert("a", 6, 1, 40)).is_err(), "the torn batch is refused");
        // the actor retries: the shard moves to a fresh segment
        acked.extend(put_all(&mut store, 6..=12));
        drop(store);
        let (store, rec) = Store::open(config).expect("reopen");
        assert_eq!(sequences(&store), acked);
        assert_eq!(acked, (1..=12).collect::<Vec<_>>());
        assert!(rec.damage.is_empty(), "{:?}", rec.damage);

        // failed fsync under `always`, and a cut that fails too: the batch is declared void
        let dir = tempfile::tempdir().expect("tempdir");
        let config = shard(dir.path(), 1 << 20, Some(faults.clone()));
        let (mut store, _) = Store::open(config.clone()).expect("open");
        let mut acked = put_all(&mut store, 1..=3);
        faults.fail_nth(FaultOp::Sync, 1, Fault::Io);
        faults.fail_nth(FaultOp::Truncate, 1, Fault::Io);
        assert!(try_put(&mut store, &insert("a", 4, 1, 3)).is_err());
        acked.extend(put_all(&mut store, 5..=6));
        drop(store);
        let (store, _) = Store::open(config).expect("reopen");
        assert_eq!(sequences(&store), acked, "the unacknowledged insert does not come back");
        assert_eq!(acked, vec![1, 2, 3, 5, 6]);
    }

    #[test]
    fn corruption_mid_segment_costs_one_record_and_the_segment_is_quarantined() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = shard(dir.path(), 1 << 20, None);
        let (mut store, _) = Store::open(config.clone()).expect("open");
        put_all(&mut store, 1..=50);
        drop(store);
        let path = segment_path(dir.path(), 1);
        let log = crate::recovery::read_log_dir(dir.path()).expect("read");
        let victim = log.items[10].offset as usize + 40;
        let mut bytes = std::fs::read(&path).expect("read");
        bytes[victim] ^= 0x11;
        std::fs::write(&path, &bytes).expect("write");
        let (store, rec) = Store::open(config.clone()).expect("reopen");
        let expected: Vec<u64> = (1..=50).filter(|&s| s != 11).collect();
        assert_eq!(sequences(&store), expected, "every record after the bad one is recovered");
        assert_eq!(rec.damage.len(), 1);
        assert_eq!(rec.damage[0].1, log.items[10].offset);
        let copy = dir.path().join(crate::recovery::QUARANTINE).join("segment-00000001.log");
        assert_eq!(std::fs::read(&copy).expect("quarantined copy"), bytes);
        assert_eq!(std::fs::read(&path).expect("original").len(), bytes.len(), "not the newest: left in place");
        drop(store);

        // a corrupt first frame: the segment is not taken for empty and deleted
        let mut bytes = std::fs::read(&path).expect("read");
        bytes[1] ^= 0xff;
        std::fs::write(&path, &bytes).expect("write");
        let (store, rec) = Store::open(config).expect("reopen");
        assert_eq!(sequences(&store), expected);
        assert_eq!(rec.damage.len(), 2);
    }

    #[test]
    fn a_missing_segment_and_a_stray_file_are_reported_and_do_not_stop_the_shard() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = shard(dir.path(), 1024, None);
        let (mut store, _) = Store::open(config.clone()).expect("open");
        put_all(&mut store, 1..=40);
        let segments = store.stats().segments;
        assert!(segments >= 4, "{segments}");
        drop(store);
        std::fs::remove_file(segment_path(dir.path(), 2)).expect("rm");
        std::fs::write(dir.path().join("segment-7.log"), b"not ours").expect("stray");
        let (store, rec) = Store::open(config).expect("reopen");
        assert_eq!(rec.missing, vec![2]);
        assert_eq!(rec.strays, vec![dir.path().join("segment-7.log")]);
        assert!(store.items().count() > 20);
        assert!(dir.path().join("segment-7.log").exists(), "strays are left alone");
    }

    #[test]
    fn segments_deleted_by_the_shard_are_not_reported_missing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = ShardConfig { capacity: 4, ..shard(dir.path(), 1024, None) };
        let (mut store, _) = Store::open(config.clone()).expect("open");
        put_all(&mut store, 1..=60);
        drop(store);
        let (_, rec) = Store::open(config).expect("reopen");
        assert!(rec.missing.is_empty(), "{:?}", rec.missing);
    }

    #[test]
    fn records_with_a_valid_checksum_but_bad_content_are_skipped_and_reported_alike_by_verify() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = shard(dir.path(), 1 << 20, None);
        let (mut store, _) = Store::open(config.clone()).expect("open");
        put_all(&mut store, 1..=3);
        let mut old = insert("a", 4, 1, 3);
        old.schema_version = 1;
        let mut w = store.writer.take().expect("writer");
        w.append(RecordKind::Item, &old.encode_to_vec()).expect("append");
        w.append(RecordKind::Watermarks, b"{not json").expect("append");
        w.commit().expect("commit");
        drop(w);
        drop(store);
        let (mut store, rec) = Store::open(config.clone()).expect("serve opens it");
        assert_eq!(sequences(&store), vec![1, 2, 3]);
        assert_eq!(rec.damage.len(), 2, "{:?}", rec.damage);
        assert!(rec.damage.iter().any(|d| d.2.contains("schema version 1")), "{:?}", rec.damage);
        assert!(rec.damage.iter().any(|d| d.2.contains("watermarks")), "{:?}", rec.damage);
        assert_eq!(put_all(&mut store, [4]), vec![4]);
        drop(store);
        let log = crate::inspect::read_log(dir.path()).expect("verify reads it");
        assert_eq!(log.entries.len(), 4);
        assert_eq!(log.problems(), 2);
    }

    #[test]
    fn watermarks_are_pruned_and_their_record_stays_small() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = ShardConfig { capacity: 50, max_watermarks: 100, ..shard(dir.path(), 64 * 1024, None) };
        let (mut store, _) = Store::open(config.clone()).expect("open");
        for i in 0..3000u64 {
            let actor = format!("actor-{i}@{}", 1_700_000_000_000u64 + i);
            assert_eq!(try_put(&mut store, &insert(&actor, 1, 1, 2)).expect("insert"), InsertOutcome::Stored);
        }
        assert!(store.watermarks.len() <= 100 + 100 / 8, "{}", store.watermarks.len());
        assert!(store.stats().pruned_watermarks >= 2800);
        // the most recent actors are still deduplicated
        assert_eq!(
            try_put(&mut store, &insert("actor-2999@1700000002999", 1, 1, 2)).expect("retry"),
            InsertOutcome::Duplicate
        );
        drop(store);
        let log = crate::recovery::read_log_dir(dir.path()).expect("read");
        assert_eq!(log.problems(), 0);
        let (store, _) = Store::open(config).expect("reopen");
        assert_eq!(store.items().count(), 50);
    }

    #[test]
    fn samples_stop_short_of_the_message_limit() {
        use rand::Rng;
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let (mut store, _) = Store::open(ShardConfig { capacity: 20, ..ShardConfig::default() }).expect("open");
        for seq in 1..=20 {
            let mut req = insert("a", seq, 1, 1);
            let mut record = vlngpt_proto::codec::decode_trajectory(&req.trajectory).expect("decode").0;
            let noise =
                |rng: &mut Pcg64Mcg| (0..200).map(|_| rng.random_range(b'a'..=b'z') as char).collect::<String>();
            record.steps = (0..600)
                .map(|_| RecordedStep {
                    viewpoint: noise(&mut rng),
                    heading: 0.0,
                    elevation: 0.0,
                    candidates: (0..4).map(|_| noise(&mut rng)).collect(),
                    action: 0,
                    reward: 0.0,
                    log_prob: 0.0,
                    entropy: 0.0,
                })
                .collect();
            req.trajectory = vlngpt_proto::codec::encode_trajectory(&record).into();
            assert!(req.trajectory.len() > 300_000, "{}", req.trajectory.len());
            put(&mut store, req);
        }
        let spec =
            SampleSpec { batch_size: 20, sampler: SamplerKind::Uniform, current_version: 1, max_policy_lag: None };
        let got = store.sample(&spec);
        let bytes: usize = got.iter().map(|(b, _, _)| b.len()).sum();
        assert!(!got.is_empty() && got.len() < 20, "{} items", got.len());
        assert!(bytes <= RESPONSE_BUDGET, "{bytes}");
        assert_eq!(store.stats().samples, got.len() as u64, "only what was returned is counted");
    }

    #[test]
    fn out_of_order_sequences_are_stored_and_survive_a_restart() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = shard(dir.path(), 1 << 20, None);
        let (mut store, _) = Store::open(config.clone()).expect("open");
        for seq in [5, 3, 4, 6] {
            assert_eq!(try_put(&mut store, &insert("a", seq, 1, 3)).expect("insert"), InsertOutcome::Stored, "{seq}");
        }
        assert_eq!(put(&mut store, insert("a", 4, 1, 3)), InsertOutcome::Duplicate);
        // a batch that moves the watermark past the window before an older item: that item
        // is refused (recovery would not keep it either), the rest is stored
        let batch: Vec<(Item, Bytes)> = [2000, 100, 2001]
            .into_iter()
            .map(|seq| {
                let req = insert("a", seq, 1, 3);
                (Item::from_insert(&req).expect("valid"), Bytes::from(req.encode_to_vec()))
            })
            .collect();
        let outcomes = store.insert_batch(batch).expect("batch");
        assert_eq!(outcomes.len(), 3, "{outcomes:?}");
        assert_eq!(outcomes[0], InsertOutcome::Stored);
        let InsertOutcome::Refused(Refusal::Unknown(reason)) = &outcomes[1] else { panic!("{outcomes:?}") };
        assert!(reason.contains("InsertRequest.sequence") && reason.contains("2000"), "{reason}");
        assert_eq!(outcomes[2], InsertOutcome::Stored);
        drop(store);
        let (mut store, rec) = Store::open(config).expect("reopen");
        assert_eq!(rec.items, 6);
        assert_eq!(sequences(&store), vec![5, 3, 4, 6, 2000, 2001]);
        assert_eq!(put(&mut store, insert("a", 2000, 1, 3)), InsertOutcome::Duplicate, "after restart");
        assert!(matches!(put(&mut store, insert("a", 3, 1, 3)), InsertOutcome::Refused(Refusal::Unknown(_))));
        assert_eq!(put(&mut store, insert("a", 1999, 1, 3)), InsertOutcome::Stored, "inside the window, never stored");
        assert_eq!(put(&mut store, insert("a", 1999, 1, 3)), InsertOutcome::Duplicate);
    }

    #[test]
    fn absurd_sequences_are_refused_naming_the_field_and_lock_nobody_out() {
        let (mut store, _) = Store::open(ShardConfig::default()).expect("open");
        let e = Item::from_insert(&insert("a", u64::MAX, 1, 2)).expect_err("u64::MAX");
        assert!(e.to_string().contains("sequence"), "{e}");
        assert_eq!(put(&mut store, insert("a", 1, 1, 2)), InsertOutcome::Stored);
        assert_eq!(put(&mut store, insert("a", crate::watermark::MAX_SEQUENCE, 1, 2)), InsertOutcome::Stored);
    }

    #[test]
    fn retries_of_forgotten_actors_are_refused_and_never_stored_twice() {
        let config = ShardConfig { capacity: 50, max_watermarks: 16, ..ShardConfig::default() };
        let (mut store, _) = Store::open(config).expect("open");
        assert_eq!(put(&mut store, insert("victim", 1, 1, 2)), InsertOutcome::Stored);
        for i in 0..20 {
            assert_eq!(put(&mut store, insert(&format!("other-{i}"), 1, 1, 2)), InsertOutcome::Stored);
        }
        assert!(store.watermarks.get("victim").is_none(), "forgotten");
        let mut retry = insert("victim", 1, 1, 2);
        retry.retry = true;
        let InsertOutcome::Refused(Refusal::Unknown(reason)) = try_put(&mut store, &retry).expect("insert") else {
            panic!("a retry of a forgotten actor must be refused")
        };
        assert!(reason.contains("InsertRequest.retry") && reason.contains("victim"), "{reason}");
        assert_eq!(store.items().filter(|i| i.meta.actor_id == "victim").count(), 1, "stored once");
        // a new actor's first attempt is stored
        assert_eq!(put(&mut store, insert("newcomer", 1, 1, 2)), InsertOutcome::Stored);
    }

    fn wide_insert(actor: &str, seq: u64, steps: usize, candidates: usize) -> pb::InsertRequest {
        let mut req = insert(actor, seq, 1, 1);
        let mut record = vlngpt_proto::codec::decode_trajectory(&req.trajectory).expect("decode").0;
        let step = record.steps[0].clone();
        record.steps = (0..steps)
            .map(|i| RecordedStep {
                viewpoint: format!("{i:0>100}"),
                candidates: (0..candidates).map(|c| format!("{i}-{c:0>110}")).collect(),
                ..step.clone()
            })
            .collect();
        req.trajectory = vlngpt_proto::codec::encode_trajectory(&record).into();
        req
    }

    #[test]
    fn capacity_and_the_size_limit_count_decoded_bytes() {
        // within every wire limit, a few kilobytes compressed, megabytes decoded
        let bomb = wide_insert("a", 1, 1024, 64);
        let item = Item::from_insert(&bomb).expect("valid on the wire");
        assert!(item.decoded_bytes > 8_000_000, "{}", item.decoded_bytes);
        assert!(item.decoded_bytes > 100 * bomb.trajectory.len() as u64, "{} compressed", bomb.trajectory.len());
        let (mut store, _) = Store::open(ShardConfig::default()).expect("open");
        let InsertOutcome::Refused(Refusal::Invalid(reason)) = try_put(&mut store, &bomb).expect("insert") else {
            panic!("over the decoded limit")
        };
        assert!(
            reason.contains(&item.decoded_bytes.to_string()) && reason.contains("--max-trajectory-bytes"),
            "{reason}"
        );
        assert_eq!(store.items().count(), 0);

        let one = Item::from_insert(&wide_insert("b", 1, 40, 20)).expect("valid").decoded_bytes;
        let config = ShardConfig { capacity_bytes: one * 3 + one / 2, ..ShardConfig::default() };
        let (mut store, _) = Store::open(config).expect("open");
        for seq in 1..=10 {
            put(&mut store, wide_insert("b", seq, 40, 20));
        }
        assert_eq!(sequences(&store), vec![8, 9, 10], "evicted by decoded bytes");
        assert!(store.decoded_bytes() <= one * 3 + one / 2);
        assert!(store.bytes() * 5 < store.decoded_bytes(), "compressed bytes are far fewer");
        let spec =
            SampleSpec { batch_size: 3, sampler: SamplerKind::Uniform, current_version: 1, max_policy_lag: None };
        assert_eq!(store.sample(&spec).len(), 3);
    }

    #[test]
    fn a_read_only_disk_makes_refusals_say_the_outcome_is_unknown_and_the_probe_recovers() {
        let dir = tempfile::tempdir().expect("tempdir");
        let faults = FaultInjector::new();
        let config = shard(dir.path(), 1 << 20, Some(faults.clone()));
        let (mut store, _) = Store::open(config.clone()).expect("open");
        let mut acked = put_all(&mut store, 1..=3);
        // the disk turns read-only after the write reached the page cache: the fsync fails,
        // and neither cutting the batch off nor a new segment can be written
        faults.fail_always(FaultOp::Sync, Fault::Io);
        faults.fail_always(FaultOp::Truncate, Fault::Io);
        faults.fail_always(FaultOp::Create, Fault::Io);
        assert!(try_put(&mut store, &insert("a", 4, 1, 3)).is_err());
        assert!(store.outcome_unknown(), "the batch could not be cut off");
        assert!(!store.probe_log(), "still read-only");
        assert!(store.log_error().is_some());
        assert!(store.outcome_unknown(), "the void is declared in memory only");
        faults.clear();
        assert!(store.probe_log(), "writable again");
        assert!(store.log_error().is_none() && !store.outcome_unknown());
        acked.extend(put_all(&mut store, 5..=6));
        drop(store);
        let (store, _) = Store::open(config).expect("reopen");
        assert_eq!(sequences(&store), acked, "the void was declared once a segment could be started");
        assert_eq!(acked, vec![1, 2, 3, 5, 6]);
    }
}
