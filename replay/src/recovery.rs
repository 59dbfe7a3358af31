//! Reading a shard's log back: the one reader behind recovery at open ([`crate::store::Store::open`])
//! and the offline tools (`vlngpt replay verify`, `ls --dir`, ...), so `verify` reports
//! exactly what `serve` would recover and skip.
//!
//! What it does with each kind of damage:
//! - a bad frame (bit rot, a torn write): the range up to the next frame whose length and
//!   checksum are valid is skipped and reported; when no valid frame follows it is a
//!   damaged tail;
//! - a frame with a valid checksum whose content does not decode (another schema version,
//!   bad watermark JSON, a trajectory that fails validation): that record is skipped and
//!   reported;
//! - a segment that the headers say should exist but is gone: reported as missing;
//! - a file named like a segment but not written by this log (`segment-7.log`): reported
//!   as a stray, never read or deleted;
//! - records in a range a later header declares void (a failed write that could not be
//!   cut off): ignored, never acknowledged.
//!
//! [`repair`] is what `serve` does on top at open: every damaged segment is first copied to
//! `quarantine/` in the shard directory (nothing is deleted unread), then the newest
//! segment's damaged tail is truncated.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::faults::{self, FaultInjector, FaultOp};
use crate::store::Item;
use crate::wal::{
    decode_watermarks, list_segments, scan_segment, segment_path, sync_dir, truncate_segment, Damage, Dropped,
    RecordKind, SegmentHeader, Watermarks,
};
use vlngpt_proto::trajectory::TrajectoryRecord;

/// Directory (inside a shard's) holding copies of damaged segments.
pub const QUARANTINE: &str = "quarantine";

/// An item read from the log.
#[derive(Debug, Clone)]
pub struct LoggedItem {
    /// The item (its `segment` set).
    pub item: Item,
    /// Offset of its frame.
    pub offset: u64,
    /// The decoded trajectory, when the reader asked for it ([`read_log_dir_with`]).
    pub record: Option<Box<TrajectoryRecord>>,
}

/// The integrity report of one segment file.
#[derive(Debug, Clone)]
pub struct SegmentReport {
    /// The file.
    pub path: PathBuf,
    /// Its number.
    pub number: u64,
    /// Its size.
    pub file_bytes: u64,
    /// End of the last valid frame.
    pub valid_bytes: u64,
    /// Item records that decode.
    pub items: u64,
    /// Watermark records.
    pub watermarks: u64,
    /// Unreadable byte ranges.
    pub frame_damage: Vec<Damage>,
    /// Frames with a valid checksum whose content does not decode.
    pub record_damage: Vec<Damage>,
    /// Items ignored because a later header declares their range void.
    pub voided: u64,
}

impl SegmentReport {
    /// Whether nothing is wrong.
    pub fn is_clean(&self) -> bool {
        self.frame_damage.is_empty() && self.record_damage.is_empty()
    }

    /// The damaged tail, if the file ends in bytes that hold no valid frame.
    pub fn damaged_tail(&self) -> Option<&Damage> {
        self.frame_damage.last().filter(|d| d.tail)
    }

    /// Every problem, frame and record damage, in file order.
    pub fn problems(&self) -> Vec<&Damage> {
        let mut all: Vec<&Damage> = self.frame_damage.iter().chain(&self.record_damage).collect();
        all.sort_by_key(|d| d.offset);
        all
    }
}

/// What a shard directory's log holds.
#[derive(Debug, Clone, Default)]
pub struct LogRead {
    /// Items, oldest first, duplicates and void ranges dropped as at recovery.
    pub items: Vec<LoggedItem>,
    /// One report per segment, ascending.
    pub segments: Vec<SegmentReport>,
    /// Retried inserts found twice in the log (dropped).
    pub duplicates: u64,
    /// Segments the headers expect that are not there.
    pub missing: Vec<u64>,
    /// Files named like segments that the log did not write.
    pub strays: Vec<PathBuf>,
    /// Watermarks of everything read.
    pub watermarks: Watermarks,
    /// Void ranges declared by the headers that still apply: (segment, from offset).
    pub voids: Vec<(u64, u64)>,
    /// Bytes of every segment file.
    pub bytes_on_disk: u64,
}

impl LogRead {
    /// Problems found: damaged ranges and records, missing segments, stray files.
    pub fn problems(&self) -> usize {
        count_problems(&self.segments, &self.missing, &self.strays)
    }

    /// The newest segment's number.
    pub fn last(&self) -> Option<u64> {
        self.segments.last().map(|s| s.number)
    }
}

/// Damaged ranges and records of `segments`, plus missing segments and stray files.
pub fn count_problems(segments: &[SegmentReport], missing: &[u64], strays: &[PathBuf]) -> usize {
    segments.iter().map(|s| s.frame_damage.len() + s.record_damage.len()).sum::<usize>() + missing.len() + strays.len()
}

enum Event {
    Marks(Watermarks),
    Item(LoggedItem),
}

/// Decodes and validates the item records of a segment, in order, on every core: the
/// decoding (zstd and protobuf) is most of the time recovery takes.
type Decoded = std::result::Result<(Item, Option<TrajectoryRecord>), String>;

fn decode_items(records: &[crate::wal::Record], keep_records: bool) -> Vec<Decoded> {
    use rayon::prelude::*;
    records
        .par_iter()
        .filter(|r| r.kind == RecordKind::Item)
        .map(|r| Item::from_log_record(&r.payload, keep_records))
        .collect()
}

/// Reads every segment of `dir` without modifying anything (what a shard's recovery
/// reads: the items without their decoded trajectories).
pub fn read_log_dir(dir: &Path) -> Result<LogRead> {
    read_log_dir_with(dir, false)
}

/// [`read_log_dir`], keeping each item's decoded trajectory when `keep_records` (offline
/// inspection, which shows them): every item is decoded once either way, to validate it.
pub fn read_log_dir_with(dir: &Path, keep_records: bool) -> Result<LogRead> {
    if !dir.is_dir() {
        return Err(Error::Config(format!("'{}' is not a replay segment directory", dir.display())));
    }
    let listing = list_segments(dir)?;
    let mut out = LogRead { strays: listing.strays, ..LogRead::default() };
    let mut events = Vec::new();
    let mut expected = BTreeSet::new();
    let mut voids: BTreeMap<u64, u64> = BTreeMap::new();
    for &number in &listing.numbers {
        let path = segment_path(dir, number);
        let scan = scan_segment(&path)?;
        out.bytes_on_disk += scan.file_bytes;
        let mut report = SegmentReport {
            path: path.clone(),
            number,
            file_bytes: scan.file_bytes,
            valid_bytes: scan.valid_bytes,
            items: 0,
            watermarks: 0,
            frame_damage: scan.damage,
            record_damage: Vec::new(),
            voided: 0,
        };
        let mut decoded = decode_items(&scan.records, keep_records).into_iter();
        for record in scan.records {
            let bad = |reason: String| Damage {
                offset: record.offset,
                end: record.offset + 13 + record.payload.len() as u64,
                reason,
                tail: false,
            };
            match record.kind {
                RecordKind::Watermarks => match decode_watermarks(&record.payload) {
                    Ok(m) => {
                        report.watermarks += 1;
                        events.push(Event::Marks(m));
                    }
                    Err(reason) => report.record_damage.push(bad(format!("watermarks: {reason}"))),
                },
                RecordKind::Header => match serde_json::from_slice::<SegmentHeader>(&record.payload) {
                    Ok(h) => {
                        expected = h.live.iter().copied().collect();
                        for (segment, from) in h.void {
                            let e = voids.entry(segment).or_insert(from);
                            *e = (*e).min(from);
                        }
                    }
                    Err(e) => report.record_damage.push(bad(format!("segment header: {e}"))),
                },
                RecordKind::Dropped => match serde_json::from_slice::<Dropped>(&record.payload) {
                    Ok(d) => {
                        expected.remove(&d.segment);
                    }
                    Err(e) => report.record_damage.push(bad(format!("deletion record: {e}"))),
                },
                RecordKind::Item => match decoded.next().unwrap_or_else(|| Err("not decoded".into())) {
                    Ok((mut item, decoded_record)) => {
                        report.items += 1;
                        item.segment = number;
                        events.push(Event::Item(LoggedItem {
                            item,
                            offset: record.offset,
                            record: decoded_record.map(Box::new),
                        }));
                    }
                    Err(reason) => report.record_damage.push(bad(reason)),
                },
            }
        }
        expected.insert(number);
        out.segments.push(report);
    }
    let present: BTreeSet<u64> = listing.numbers.iter().copied().collect();
    out.missing = expected.difference(&present).copied().collect();
    voids.retain(|s, _| present.contains(s));
    out.voids = voids.iter().map(|(s, f)| (*s, *f)).collect();
    let mut marks = Watermarks::new();
    for event in events {
        match event {
            Event::Marks(m) => {
                for (actor, seq) in m {
                    let e = marks.entry(actor).or_insert(seq);
                    *e = (*e).max(seq);
                }
            }
            Event::Item(logged) => {
                if voids.get(&logged.item.segment).is_some_and(|&from| logged.offset >= from) {
                    if let Some(r) = out.segments.iter_mut().find(|s| s.number == logged.item.segment) {
                        r.voided += 1;
                    }
                    continue;
                }
                let item = &logged.item;
                if marks.get(&item.meta.actor_id).is_some_and(|&s| item.meta.sequence <= s) {
                    out.duplicates += 1;
                    continue;
                }
                marks.insert(item.meta.actor_id.clone(), item.meta.sequence);
                out.items.push(logged);
            }
        }
    }
    out.watermarks = marks;
    Ok(out)
}

/// What [`repair`] did.
#[derive(Debug, Clone, Default)]
pub struct Repairs {
    /// Copies made in `quarantine/`.
    pub quarantined: Vec<PathBuf>,
    /// Segments truncated, with the offset they were cut at.
    pub truncated: Vec<(PathBuf, u64)>,
}

/// Copies every damaged segment to `dir/quarantine/` (unless a copy of that size is
/// there), then truncates the newest segment's damaged tail. Run at open, before anything
/// may delete a segment.
pub fn repair(dir: &Path, log: &LogRead, faults: Option<&FaultInjector>) -> Result<Repairs> {
    let mut done = Repairs::default();
    let damaged: Vec<&SegmentReport> = log.segments.iter().filter(|s| !s.is_clean()).collect();
    if damaged.is_empty() {
        return Ok(done);
    }
    let qdir = dir.join(QUARANTINE);
    std::fs::create_dir_all(&qdir).map_err(|e| Error::io(&qdir, e))?;
    for s in &damaged {
        let name = s.path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        let copy = qdir.join(&name);
        if std::fs::metadata(&copy).is_ok_and(|m| m.len() == s.file_bytes) {
            continue;
        }
        let partial = qdir.join(format!("{}.partial", name.to_string_lossy()));
        std::fs::copy(&s.path, &partial).map_err(|e| Error::io(&partial, e))?;
        std::fs::File::open(&partial).and_then(|f| f.sync_all()).map_err(|e| Error::io(&partial, e))?;
        faults::check(faults, FaultOp::Rename).map_err(|e| Error::io(&copy, e))?;
        std::fs::rename(&partial, &copy).map_err(|e| Error::io(&copy, e))?;
        done.quarantined.push(copy);
    }
    sync_dir(&qdir, faults)?;
    if let Some(newest) = log.segments.last() {
        if let Some(tail) = newest.damaged_tail() {
            truncate_segment(&newest.path, tail.offset, faults)?;
            done.truncated.push((newest.path.clone(), tail.offset));
        }
    }
    Ok(done)
}
