//! Looking inside replay without changing it: filters over stored trajectories (shared by
//! the live `Scan` RPC and the offline reader), a read-only, streaming reader of a shard's
//! segment directory that applies the same idempotency rules as recovery ([`visit_log`]),
//! an integrity check of every segment that reports damage with its offset, and summaries
//! for `vlngpt replay`.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use vlngpt_proto::pb;
use vlngpt_proto::trajectory::{TrajectoryMeta, TrajectoryRecord};

use crate::error::{Error, Result};
use crate::recovery::LoggedItem;

/// Which trajectories to show; unset fields match everything.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Filter {
    /// Lowest policy version.
    pub min_policy_version: Option<u64>,
    /// Highest policy version.
    pub max_policy_version: Option<u64>,
    /// Only successes (`true`) or only failures (`false`).
    pub success: Option<bool>,
    /// Lowest total return.
    pub min_return: Option<f32>,
    /// Highest total return.
    pub max_return: Option<f32>,
    /// One instruction.
    pub instr_id: Option<String>,
    /// Only demonstrations (`true`) or only policy data (`false`).
    pub offline: Option<bool>,
    /// Most trajectories returned (`None`: all).
    pub limit: Option<usize>,
    /// One trajectory, by [`TrajectoryMeta::key`] or episode id.
    pub id: Option<String>,
}

impl Filter {
    /// Whether `r` passes every filter (the limit is the caller's).
    pub fn matches(&self, r: &TrajectoryRecord) -> bool {
        self.admits(&r.meta()) && self.matches_instruction(r)
    }

    /// Whether a trajectory with these stored fields passes every filter but `instr_id`
    /// (which needs the decoded trajectory; see [`Filter::matches_instruction`]).
    pub fn admits(&self, f: &TrajectoryMeta) -> bool {
        self.min_policy_version.is_none_or(|v| f.policy_version >= v)
            && self.max_policy_version.is_none_or(|v| f.policy_version <= v)
            && self.success.is_none_or(|s| f.success == s)
            && self.min_return.is_none_or(|m| f.total_return >= m)
            && self.max_return.is_none_or(|m| f.total_return <= m)
            && self.offline.is_none_or(|o| f.offline == o)
            && self.id.as_ref().is_none_or(|id| f.is_named(id))
    }

    /// Whether `r` passes the `instr_id` filter.
    pub fn matches_instruction(&self, r: &TrajectoryRecord) -> bool {
        self.instr_id.as_ref().is_none_or(|i| &r.instr_id == i)
    }

    /// The wire request for this filter.
    pub fn to_request(&self) -> pb::ScanRequest {
        pb::ScanRequest {
            schema_version: vlngpt_proto::SCHEMA_VERSION,
            min_policy_version: self.min_policy_version,
            max_policy_version: self.max_policy_version,
            success: self.success,
            min_return: self.min_return,
            max_return: self.max_return,
            instr_id: self.instr_id.clone().unwrap_or_default(),
            offline: self.offline,
            limit: self.limit.map_or(0, |l| l.min(u32::MAX as usize) as u32),
            id: self.id.clone().unwrap_or_default(),
        }
    }
}

impl TryFrom<&pb::ScanRequest> for Filter {
    type Error = vlngpt_proto::WireError;

    fn try_from(r: &pb::ScanRequest) -> std::result::Result<Self, Self::Error> {
        vlngpt_proto::check_schema("ScanRequest", r.schema_version)?;
        for (name, v) in [("min_return", r.min_return), ("max_return", r.max_return)] {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(vlngpt_proto::WireError::field("ScanRequest", name, "must be finite"));
            }
        }
        Ok(Self {
            min_policy_version: r.min_policy_version,
            max_policy_version: r.max_policy_version,
            success: r.success,
            min_return: r.min_return,
            max_return: r.max_return,
            instr_id: (!r.instr_id.is_empty()).then(|| r.instr_id.clone()),
            offline: r.offline,
            limit: (r.limit > 0).then_some(r.limit as usize),
            id: (!r.id.is_empty()).then(|| r.id.clone()),
        })
    }
}

/// One stored trajectory as inspected.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The decoded trajectory.
    pub record: TrajectoryRecord,
    /// Its compressed size.
    pub compressed_bytes: u64,
    /// Its uncompressed size.
    pub raw_bytes: u64,
    /// Segment holding it (0: in memory only).
    pub segment: u64,
    /// Byte offset of its frame in the segment (offline reads only).
    pub offset: Option<u64>,
}

impl Entry {
    /// Decodes a stored (compressed) trajectory.
    pub fn decode(payload: &[u8], segment: u64, offset: Option<u64>) -> Result<Self> {
        let (record, raw) = vlngpt_proto::codec::decode_trajectory(payload)?;
        Ok(Self { record, compressed_bytes: payload.len() as u64, raw_bytes: raw as u64, segment, offset })
    }

    /// The id `show` accepts: `<actor_id>:<sequence>`.
    pub fn key(&self) -> String {
        self.record.key()
    }
}

pub use crate::recovery::{LogReport, SegmentReport};

/// What the log of a shard directory holds, read without modifying it.
#[derive(Debug, Clone, Default)]
pub struct LogContents {
    /// Trajectories, oldest first, duplicates dropped as at recovery.
    pub entries: Vec<Entry>,
    /// One report per segment.
    pub segments: Vec<SegmentReport>,
    /// Retried inserts found twice in the log (dropped).
    pub duplicates: u64,
    /// Segments the log's headers expect that are gone.
    pub missing: Vec<u64>,
    /// Files named like segments that the log did not write.
    pub strays: Vec<PathBuf>,
    /// Segments deleted while the log was read (a running shard rotating; not a problem).
    pub vanished: Vec<u64>,
    /// Bytes of every segment file.
    pub bytes_on_disk: u64,
}

impl LogContents {
    /// The trajectories that pass `filter`, oldest first, at most its limit.
    pub fn matching(self, filter: &Filter) -> Vec<Entry> {
        let limit = filter.limit.unwrap_or(usize::MAX);
        self.entries.into_iter().filter(|e| filter.matches(&e.record)).take(limit).collect()
    }

    /// Problems found: damaged ranges and records, missing segments, stray files.
    pub fn problems(&self) -> usize {
        crate::recovery::count_problems(&self.segments, &self.missing, &self.strays)
    }
}

impl Entry {
    /// The entry of an item read from the log (decoding it unless the reader kept its
    /// trajectory).
    pub fn from_logged(logged: LoggedItem) -> Result<Self> {
        let LoggedItem { item, offset, record } = logged;
        let record = match record {
            Some(r) => *r,
            None => vlngpt_proto::codec::decode_trajectory(&item.payload)?.0,
        };
        Ok(Self {
            record,
            compressed_bytes: item.payload.len() as u64,
            raw_bytes: item.raw_bytes,
            segment: item.segment,
            offset: Some(offset),
        })
    }
}

/// Streams the log of `dir` (read-only) through the reader recovery uses
/// ([`crate::recovery::LogStream`]): hands each trajectory a shard opened on it would
/// recover and that passes `filter` to `visit`, oldest first, one at a time (nothing of it
/// is kept after `visit` returns), and stops after the filter's limit or when `visit`
/// breaks. Returns the integrity report (of the segments read up to there). A live shard
/// may already have evicted the oldest of these from memory (its capacity is not recorded
/// in the log).
pub fn visit_log<E: From<Error>>(
    dir: &Path,
    filter: &Filter,
    mut visit: impl FnMut(Entry) -> std::result::Result<ControlFlow<()>, E>,
) -> std::result::Result<LogReport, E> {
    let limit = filter.limit.unwrap_or(usize::MAX);
    let mut matched = 0usize;
    crate::recovery::stream_log_dir(dir, true, |logged| {
        if matched >= limit {
            return Ok(ControlFlow::Break(()));
        }
        if !filter.admits(&logged.item.meta) {
            return Ok(ControlFlow::Continue(()));
        }
        let entry = Entry::from_logged(logged)?;
        if !filter.matches_instruction(&entry.record) {
            return Ok(ControlFlow::Continue(()));
        }
        matched += 1;
        let flow = visit(entry)?;
        Ok(if matched >= limit { ControlFlow::Break(()) } else { flow })
    })
}

/// Reads every segment of `dir` (read-only), as [`visit_log`] does, keeping every
/// trajectory: what the whole log takes decoded, so only for logs known to be small
/// (tests); the `vlngpt replay` commands stream instead.
pub fn read_log(dir: &Path) -> Result<LogContents> {
    let mut entries = Vec::new();
    let report = visit_log(dir, &Filter::default(), |e| {
        entries.push(e);
        Ok::<_, Error>(ControlFlow::Continue(()))
    })?;
    Ok(LogContents {
        entries,
        segments: report.segments,
        duplicates: report.duplicates,
        missing: report.missing,
        strays: report.strays,
        vanished: report.vanished,
        bytes_on_disk: report.bytes_on_disk,
    })
}

/// Counts and sizes of a set of trajectories (the offline `info`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Totals {
    /// Trajectories.
    pub count: u64,
    /// Demonstrations among them.
    pub offline: u64,
    /// Successes among them.
    pub successes: u64,
    /// Compressed bytes.
    pub compressed_bytes: u64,
    /// Uncompressed bytes.
    pub raw_bytes: u64,
    /// Oldest and newest policy version.
    pub versions: Option<(u64, u64)>,
    /// Steps in all.
    pub steps: u64,
}

impl Totals {
    /// Totals of `entries`.
    pub fn of(entries: &[Entry]) -> Self {
        let mut t = Totals::default();
        for e in entries {
            t.add(e);
        }
        t
    }

    /// Counts `e` in (for totals over a stream).
    pub fn add(&mut self, e: &Entry) {
        self.count += 1;
        self.offline += u64::from(e.record.offline);
        self.successes += u64::from(e.record.outcome.success);
        self.compressed_bytes += e.compressed_bytes;
        self.raw_bytes += e.raw_bytes;
        self.steps += e.record.steps.len() as u64;
        let v = e.record.policy_version;
        self.versions = Some(self.versions.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))));
    }

    /// Uncompressed over compressed bytes.
    pub fn compression_ratio(&self) -> f64 {
        if self.compressed_bytes == 0 {
            0.0
        } else {
            self.raw_bytes as f64 / self.compressed_bytes as f64
        }
    }
}

/// A trajectory as one JSON object (the `dump` format): every field of the record, with
/// returns-to-go and the policy lag against `newest_version`.
pub fn to_json(e: &Entry, newest_version: u64) -> serde_json::Value {
    let r = &e.record;
    let rtg = r.returns_to_go();
    serde_json::json!({
        "key": e.key(),
        "episode_id": r.episode_id,
        "actor_id": r.actor_id,
        "sequence": r.sequence,
        "policy_version": r.policy_version,
        "policy_lag": newest_version.saturating_sub(r.policy_version),
        "instr_id": r.instr_id,
        "scan": r.scan,
        "offline": r.offline,
        "target_return": r.target_return,
        "outcome": {
            "success": r.outcome.success,
            "nav_error": r.outcome.nav_error,
            "path_length": r.outcome.path_length,
            "total_return": r.outcome.total_return,
            "spl": r.outcome.spl,
        },
        "compressed_bytes": e.compressed_bytes,
        "raw_bytes": e.raw_bytes,
        "segment": e.segment,
        "offset": e.offset,
        "steps": r.steps.iter().zip(rtg).map(|(s, g)| serde_json::json!({
            "viewpoint": s.viewpoint,
            "heading": s.heading,
            "elevation": s.elevation,
            "candidates": s.candidates,
            "action": s.action,
            "reward": s.reward,
            "return_to_go": g,
            "log_prob": s.log_prob,
            "entropy": s.entropy,
        })).collect::<Vec<_>>(),
    })
}

/// A histogram: bins with lower edges `edges[i]` and upper edges `edges[i + 1]` (drawn by
/// `vlngpt replay stats`, printed by [`render_text`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Histogram {
    /// What is counted.
    pub title: String,
    /// Bin edges (one more than the counts).
    pub edges: Vec<f64>,
    /// Count per bin.
    pub counts: Vec<u64>,
}

/// A histogram of `values` with equal-width bins over their range, at most `bins` of them
/// (integer data gets one bin per value when there are few); non-finite values are left
/// out.
pub fn histogram(title: &str, values: &[f64], bins: usize, integer: bool) -> Histogram {
    let chart = |edges, counts| Histogram { title: title.into(), edges, counts };
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    if finite.is_empty() {
        return chart(vec![0.0, 1.0], vec![0]);
    }
    let (lo, hi, n) = if integer && hi - lo < bins as f64 {
        (lo - 0.5, hi + 0.5, (hi - lo) as usize + 1)
    } else if hi > lo {
        (lo, hi, bins.max(1))
    } else {
        (lo - 0.5, hi + 0.5, 1)
    };
    let width = (hi - lo) / n as f64;
    let mut counts = vec![0u64; n];
    for v in finite {
        let i = (((v - lo) / width) as usize).min(n - 1);
        counts[i] += 1;
    }
    chart((0..=n).map(|i| lo + width * i as f64).collect(), counts)
}

/// A histogram as text bars, one line per bin.
pub fn render_text(h: &Histogram, width: usize) -> String {
    let max = h.counts.iter().copied().max().unwrap_or(0).max(1);
    let mut out = format!("{}\n", h.title);
    for (i, c) in h.counts.iter().enumerate() {
        let bar = "#".repeat(((*c as f64 / max as f64) * width as f64).round() as usize);
        out.push_str(&format!("  [{:>8.2}, {:>8.2})  {:>7}  {bar}\n", h.edges[i], h.edges[i + 1], c));
    }
    out
}

/// What `stats` keeps of each trajectory: the few numbers its histograms count (a stream
/// of trajectories is summarised as it goes, not held).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Policy version.
    pub policy_version: u64,
    /// Total return.
    pub total_return: f32,
    /// Steps.
    pub steps: u64,
    /// Success.
    pub success: bool,
}

impl Summary {
    /// The summary of `e`.
    pub fn of(e: &Entry) -> Self {
        Self {
            policy_version: e.record.policy_version,
            total_return: e.record.outcome.total_return,
            steps: e.record.steps.len() as u64,
            success: e.record.outcome.success,
        }
    }
}

/// The `stats` histograms: return, length, policy lag (against the newest version) and
/// success.
pub fn histograms(summaries: &[Summary]) -> Vec<Histogram> {
    let newest = summaries.iter().map(|s| s.policy_version).max().unwrap_or(0);
    let col = |f: &dyn Fn(&Summary) -> f64| summaries.iter().map(f).collect::<Vec<_>>();
    vec![
        histogram("total return", &col(&|s| f64::from(s.total_return)), 12, false),
        histogram("length (steps)", &col(&|s| s.steps as f64), 12, true),
        histogram(
            "policy lag (versions behind the newest)",
            &col(&|s| newest.saturating_sub(s.policy_version) as f64),
            12,
            true,
        ),
        histogram("success (0 = failure, 1 = success)", &col(&|s| f64::from(u8::from(s.success))), 2, true),
    ]
}

/// Counts of trajectories by policy version.
pub fn by_version(summaries: &[Summary]) -> BTreeMap<u64, u64> {
    let mut out = BTreeMap::new();
    for s in summaries {
        *out.entry(s.policy_version).or_insert(0) += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_bins_integers_one_per_value_and_counts_everything() {
        let h = histogram("len", &[1.0, 2.0, 2.0, 5.0], 12, true);
        assert_eq!(h.counts, vec![1, 2, 0, 0, 1]);
        assert_eq!(h.counts.iter().sum::<u64>(), 4);
        let r = histogram("ret", &[-1.0, 0.0, 3.0, f64::NAN], 4, false);
        assert_eq!(r.counts.iter().sum::<u64>(), 3, "non-finite values are left out");
        assert_eq!(*r.counts.last().expect("bins"), 1, "the maximum lands in the last bin");
        assert!(render_text(&histogram("none", &[], 4, false), 10).contains("none"));
    }
}
