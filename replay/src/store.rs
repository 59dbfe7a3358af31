//! One replay shard's table: trajectories in FIFO order under item and byte capacities,
//! idempotent inserts keyed by (actor id, sequence), the rate limiter's counters, sampling
//! with a policy-lag bound, and the write-ahead log that makes acknowledged inserts
//! survive a crash. Synchronous and lock-free of I/O concerns of its callers: the gRPC
//! service wraps it in a mutex and does the waiting.

use std::collections::{BTreeMap, VecDeque};

use bytes::Bytes;
use prost::Message;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use vlngpt_proto::pb;

use crate::config::ShardConfig;
use crate::error::{Error, Result};
use crate::rate_limiter::Counters;
use crate::sampler::{pick_weighted, weight, SamplerKind};
use crate::wal::{
    decode_watermarks, list_segments, scan_segment, segment_path, truncate_segment, RecordKind, SegmentWriter,
    Watermarks,
};

/// What the table knows of a stored trajectory without decompressing it.
#[derive(Debug, Clone)]
pub struct Item {
    /// Producer.
    pub actor_id: String,
    /// Its sequence number.
    pub sequence: u64,
    /// Routing key.
    pub episode_id: u64,
    /// Version of the policy that produced it.
    pub policy_version: u64,
    /// Demonstration, exempt from the lag bound.
    pub offline: bool,
    /// Steps.
    pub length: u32,
    /// Sum of rewards.
    pub total_return: f32,
    /// Success.
    pub success: bool,
    /// The compressed trajectory as received.
    pub payload: Bytes,
    /// Its uncompressed size.
    pub raw_bytes: u64,
    /// Segment holding it (0 when in memory only).
    pub segment: u64,
}

impl Item {
    /// Validates a received insert and extracts its metadata (decoding the trajectory).
    pub fn from_insert(req: &pb::InsertRequest) -> Result<Self> {
        vlngpt_proto::check_schema("InsertRequest", req.schema_version)?;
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
        Ok(Self {
            actor_id: record.actor_id,
            sequence: record.sequence,
            episode_id: record.episode_id,
            policy_version: record.policy_version,
            offline: record.offline,
            length: record.steps.len() as u32,
            total_return: record.outcome.total_return,
            success: record.outcome.success,
            payload: req.trajectory.clone(),
            raw_bytes: raw as u64,
            segment: 0,
        })
    }
}

/// The result of one insert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InsertOutcome {
    /// Stored (and logged).
    Stored,
    /// Already stored earlier: dropped.
    Duplicate,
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
}

/// Segments of the log, with the live items each holds.
#[derive(Debug, Default)]
struct SegmentBook {
    live: BTreeMap<u64, (u64, u64)>,
}

/// What recovery found.
#[derive(Debug, Default, Clone)]
pub struct Recovery {
    /// Items restored.
    pub items: u64,
    /// Segments read.
    pub segments: u64,
    /// Damaged frames found: (segment, offset, reason); the newest segment's torn tail is
    /// truncated, damage elsewhere ends that segment's reading.
    pub damage: Vec<(std::path::PathBuf, u64, String)>,
}

/// A replay shard's table.
#[derive(Debug)]
pub struct Store {
    config: ShardConfig,
    items: VecDeque<Item>,
    watermarks: Watermarks,
    stats: StoreStats,
    writer: Option<SegmentWriter>,
    book: SegmentBook,
    rng: Pcg64Mcg,
}

impl Store {
    /// Opens a shard: recovers every logged item from its directory (if any) and starts a
    /// new segment.
    pub fn open(config: ShardConfig) -> Result<(Self, Recovery)> {
        config.validate().map_err(Error::Config)?;
        let mut store = Self {
            rng: Pcg64Mcg::seed_from_u64(config.seed),
            config,
            items: VecDeque::new(),
            watermarks: Watermarks::new(),
            stats: StoreStats::default(),
            writer: None,
            book: SegmentBook::default(),
        };
        let mut recovery = Recovery::default();
        if let Some(dir) = store.config.dir.clone() {
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            let numbers = list_segments(&dir)?;
            let last = numbers.last().copied();
            for n in &numbers {
                let path = segment_path(&dir, *n);
                let scan = scan_segment(&path)?;
                recovery.segments += 1;
                store.book.live.insert(*n, (0, scan.file_bytes));
                if let Some((offset, reason)) = scan.damage {
                    tracing::warn!(segment = %path.display(), offset, %reason, "damaged replay segment");
                    if Some(*n) == last {
                        truncate_segment(&path, scan.valid_bytes)?;
                        store.book.live.insert(*n, (0, scan.valid_bytes));
                    }
                    recovery.damage.push((path.clone(), offset, reason));
                }
                for record in scan.records {
                    match record.kind {
                        RecordKind::Watermarks => {
                            let marks = decode_watermarks(&record.payload).map_err(|reason| Error::Corrupt {
                                path: path.clone(),
                                offset: record.offset,
                                reason: format!("watermarks: {reason}"),
                            })?;
                            for (actor, seq) in marks {
                                let e = store.watermarks.entry(actor).or_insert(seq);
                                *e = (*e).max(seq);
                            }
                        }
                        RecordKind::Item => {
                            let corrupt =
                                |reason: String| Error::Corrupt { path: path.clone(), offset: record.offset, reason };
                            let req = pb::InsertRequest::decode(record.payload.as_slice())
                                .map_err(|e| corrupt(format!("insert record: {e}")))?;
                            let mut item = Item::from_insert(&req).map_err(|e| corrupt(e.to_string()))?;
                            item.segment = *n;
                            if store.is_duplicate(&item) {
                                continue;
                            }
                            store.admit(item);
                            recovery.items += 1;
                        }
                    }
                }
            }
            store.stats.inserts = store.items.len() as u64;
            let next = last.map_or(1, |n| n + 1);
            store.start_segment(next)?;
            store.drop_dead_segments()?;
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

    /// The rate limiter's counters.
    pub fn counters(&self) -> Counters {
        Counters { size: self.items.len() as u64, inserts: self.stats.inserts, samples: self.stats.samples }
    }

    fn is_duplicate(&self, item: &Item) -> bool {
        self.watermarks.get(&item.actor_id).is_some_and(|&hwm| item.sequence <= hwm)
    }

    fn start_segment(&mut self, number: u64) -> Result<()> {
        let Some(dir) = self.config.dir.clone() else { return Ok(()) };
        let writer =
            SegmentWriter::create(&dir, number, self.config.segment_bytes, self.config.sync, &self.watermarks)?;
        self.book.live.insert(number, (0, writer.bytes()));
        self.writer = Some(writer);
        Ok(())
    }

    /// Adds an item in memory (already logged), evicting the oldest beyond capacity.
    fn admit(&mut self, item: Item) {
        self.watermarks.insert(item.actor_id.clone(), item.sequence);
        self.stats.bytes += item.payload.len() as u64;
        self.stats.raw_bytes += item.raw_bytes;
        if let Some(entry) = self.book.live.get_mut(&item.segment) {
            entry.0 += 1;
        }
        self.items.push_back(item);
        while self.items.len() as u64 > self.config.capacity || self.stats.bytes > self.config.capacity_bytes {
            let Some(old) = self.items.pop_front() else { break };
            self.stats.bytes -= old.payload.len() as u64;
            self.stats.raw_bytes -= old.raw_bytes;
            self.stats.evictions += 1;
            if let Some(entry) = self.book.live.get_mut(&old.segment) {
                entry.0 = entry.0.saturating_sub(1);
            }
        }
    }

    /// Inserts a batch of validated items: each is checked against the watermarks, logged,
    /// and the log committed once (group commit) before this returns.
    pub fn insert_batch(&mut self, items: Vec<(Item, Bytes)>) -> Result<Vec<InsertOutcome>> {
        let mut outcomes = Vec::with_capacity(items.len());
        let mut fresh = Vec::new();
        for (mut item, record) in items {
            if self.is_duplicate(&item)
                || fresh.iter().any(|f: &Item| f.actor_id == item.actor_id && f.sequence >= item.sequence)
            {
                self.stats.duplicates += 1;
                outcomes.push(InsertOutcome::Duplicate);
                continue;
            }
            if let Some(writer) = self.writer.as_mut() {
                let written = writer.append(RecordKind::Item, &record)?;
                item.segment = writer.number();
                if let Some(entry) = self.book.live.get_mut(&item.segment) {
                    entry.1 += written;
                }
            }
            fresh.push(item);
            outcomes.push(InsertOutcome::Stored);
        }
        if let Some(writer) = self.writer.as_mut() {
            writer.commit()?;
        }
        for item in fresh {
            self.stats.inserts += 1;
            self.admit(item);
        }
        if self.writer.as_ref().is_some_and(SegmentWriter::is_full) {
            self.rotate()?;
        }
        Ok(outcomes)
    }

    /// Syncs the current segment, starts a new one and deletes segments whose items have
    /// all been evicted. Returns how many segments were deleted.
    pub fn rotate(&mut self) -> Result<u64> {
        let Some(mut writer) = self.writer.take() else { return Ok(0) };
        writer.sync_now()?;
        let next = writer.number() + 1;
        drop(writer);
        self.start_segment(next)?;
        self.drop_dead_segments()
    }

    /// fsyncs the current segment.
    pub fn sync(&mut self) -> Result<()> {
        match self.writer.as_mut() {
            Some(w) => w.sync_now(),
            None => Ok(()),
        }
    }

    fn drop_dead_segments(&mut self) -> Result<u64> {
        let Some(dir) = self.config.dir.clone() else { return Ok(0) };
        let active = self.writer.as_ref().map(SegmentWriter::number);
        let dead: Vec<u64> =
            self.book.live.iter().filter(|(n, (live, _))| *live == 0 && Some(**n) != active).map(|(n, _)| *n).collect();
        for n in &dead {
            let path = segment_path(&dir, *n);
            std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            self.book.live.remove(n);
        }
        Ok(dead.len() as u64)
    }

    /// Whether `item` may be returned for `spec`: demonstrations always, policy data when
    /// within the lag bound.
    fn is_eligible(item: &Item, spec: &SampleSpec) -> bool {
        let floor = spec.max_policy_lag.map_or(0, |lag| spec.current_version.saturating_sub(lag));
        item.offline || item.policy_version >= floor
    }

    /// Indices of the items a request may return.
    fn eligible(&self, spec: &SampleSpec) -> Vec<usize> {
        (0..self.items.len()).filter(|&i| Self::is_eligible(&self.items[i], spec)).collect()
    }

    /// Whether any item is eligible for `spec`.
    pub fn has_eligible(&self, spec: &SampleSpec) -> bool {
        self.items.iter().any(|i| Self::is_eligible(i, spec))
    }

    /// Samples `spec.batch_size` eligible items (with replacement); returns their payloads,
    /// policy lags and whether each is a demonstration, counting them for the rate
    /// limiter. Empty when none is eligible.
    pub fn sample(&mut self, spec: &SampleSpec) -> Vec<(Bytes, u64, bool)> {
        let eligible = self.eligible(spec);
        if eligible.is_empty() {
            return Vec::new();
        }
        let max_return = eligible.iter().map(|&i| self.items[i].total_return).fold(f32::MIN, f32::max);
        let weights: Vec<f64> = eligible
            .iter()
            .map(|&i| weight(spec.sampler, self.items[i].length, self.items[i].total_return, max_return))
            .collect();
        let picks = pick_weighted(&weights, spec.batch_size, &mut self.rng);
        self.stats.samples += picks.len() as u64;
        picks
            .into_iter()
            .map(|p| {
                let item = &self.items[eligible[p]];
                (item.payload.clone(), spec.current_version.saturating_sub(item.policy_version), item.offline)
            })
            .collect()
    }

    /// The stored items, oldest first.
    pub fn items(&self) -> impl Iterator<Item = &Item> {
        self.items.iter()
    }

    /// Sizes and counters.
    pub fn stats(&self) -> StoreStats {
        let mut s = self.stats.clone();
        s.size = self.items.len() as u64;
        let policy = self.items.iter().filter(|i| !i.offline).map(|i| i.policy_version);
        s.versions = policy.clone().min().zip(policy.max());
        s.segments = self.book.live.len() as u64;
        s.bytes_on_disk = self.book.live.values().map(|(_, b)| b).sum();
        s
    }
}

#[cfg(test)]
mod tests {
    use vlngpt_common::trajectory::{EpisodeOutcome, RecordedStep, TrajectoryRecord};

    use super::*;
    use crate::wal::SyncPolicy;

    fn insert(actor: &str, seq: u64, version: u64, steps: usize) -> pb::InsertRequest {
        let record = TrajectoryRecord {
            episode_id: seq * 31 + 7,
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
        }
    }

    fn put(store: &mut Store, req: pb::InsertRequest) -> InsertOutcome {
        let item = Item::from_insert(&req).expect("valid");
        let bytes: Bytes = req.encode_to_vec().into();
        store.insert_batch(vec![(item, bytes)]).expect("insert")[0]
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
        let seqs: Vec<u64> = store.items().map(|i| i.sequence).collect();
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
        let seqs: Vec<u64> = store.items().map(|i| i.sequence).collect();
        assert_eq!(seqs, vec![4, 5, 6, 7, 8]);
        let mut store = store;
        assert_eq!(put(&mut store, insert("a", 2, 2, 3)), InsertOutcome::Duplicate, "watermarks survive restarts");
        assert_eq!(put(&mut store, insert("b", 1, 9, 3)), InsertOutcome::Stored);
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
        let segments = list_segments(dir.path()).expect("list").len();
        assert!(segments <= 4, "{segments} segments left for 4 live items");
        drop(store);
        let (store, _) = Store::open(config).expect("reopen");
        let seqs: Vec<u64> = store.items().map(|i| i.sequence).collect();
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
}
