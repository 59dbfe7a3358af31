//! Reading a shard's log back: the one reader behind recovery at open ([`crate::store::Store::open`])
//! and the offline tools (`vlngpt replay verify`, `ls --dir`, ...), so `verify` reports
//! exactly what `serve` would recover and skip. Recovery holds every item
//! ([`read_log_dir`]); the offline tools stream ([`LogStream`]): a first pass reads the
//! headers, a second hands out the items one at a time, so what they hold does not grow
//! with the log. Both walk the segments and judge the items with the same code.
//!
//! What it does with each kind of damage:
//! - a bad frame (bit rot, a torn write): the range up to the next frame whose length and
//!   checksum are valid is skipped and reported; when no valid frame follows it is a
//!   damaged tail;
//! - a frame with a valid checksum whose content does not decode (another schema version,
//!   bad watermark JSON, a trajectory that fails validation): that record is skipped and
//!   reported;
//! - a segment that the headers say should exist but is gone: reported as missing (unless
//!   it was listed and then deleted while being read, as a running shard deletes old
//!   segments: that one is skipped as vanished, not a problem);
//! - a file named like a segment but not written by this log (`segment-7.log`): reported
//!   as a stray, never read or deleted;
//! - records in a range a later header declares void (a failed write that could not be
//!   cut off): ignored, never acknowledged.
//!
//! [`repair`] is what `serve` does on top at open: every damaged segment is first copied to
//! `quarantine/` in the shard directory (nothing is deleted unread), then the newest
//! segment's damaged tail is truncated.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::faults::{self, FaultInjector, FaultOp};
use crate::store::Item;
use crate::wal::{
    decode_watermarks, list_segments, scan_segment, segment_path, sync_dir, truncate_segment, Damage, Dropped, Listing,
    Record, RecordKind, SegmentHeader, SegmentScan, Watermarks,
};
use crate::watermark::Seen;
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
    /// The decoded trajectory, when the reader asked for it ([`read_log_dir_with`],
    /// [`LogStream::for_each`]).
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
    /// Segments that were listed but gone when they were read: deleted meanwhile, as a
    /// running shard deletes the segments it no longer needs (not a problem).
    pub vanished: Vec<u64>,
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

/// What streaming a log ([`LogStream::for_each`]) found besides the items it handed out:
/// everything [`LogRead`] holds but the items.
#[derive(Debug, Clone, Default)]
pub struct LogReport {
    /// One report per segment read, ascending.
    pub segments: Vec<SegmentReport>,
    /// Items handed out (those recovery keeps).
    pub items: u64,
    /// Retried inserts found twice in the log (dropped).
    pub duplicates: u64,
    /// Segments the headers expect that are not there.
    pub missing: Vec<u64>,
    /// Files named like segments that the log did not write.
    pub strays: Vec<PathBuf>,
    /// Segments listed but gone when read (see [`LogRead::vanished`]).
    pub vanished: Vec<u64>,
    /// Watermarks of everything read.
    pub watermarks: Watermarks,
    /// Void ranges declared by the headers that still apply: (segment, from offset).
    pub voids: Vec<(u64, u64)>,
    /// Bytes of every segment file read.
    pub bytes_on_disk: u64,
    /// Whether the whole log was read: false when the visitor stopped early, and then
    /// everything above covers only what was read up to there.
    pub complete: bool,
}

impl LogReport {
    /// Problems found: damaged ranges and records, missing segments, stray files.
    pub fn problems(&self) -> usize {
        count_problems(&self.segments, &self.missing, &self.strays)
    }
}

/// Damaged ranges and records of `segments`, plus missing segments and stray files.
pub fn count_problems(segments: &[SegmentReport], missing: &[u64], strays: &[PathBuf]) -> usize {
    segments.iter().map(|s| s.frame_damage.len() + s.record_damage.len()).sum::<usize>() + missing.len() + strays.len()
}

/// What the headers and deletion records of the segments read so far say: the segments
/// that should exist, and the void ranges.
#[derive(Debug, Clone, Default)]
struct Headers {
    expected: BTreeSet<u64>,
    voids: BTreeMap<u64, u64>,
}

impl Headers {
    fn apply(&mut self, meta: Meta) {
        match meta {
            Meta::Header(h) => {
                self.expected = h.live.iter().copied().collect();
                for (segment, from) in h.void {
                    let e = self.voids.entry(segment).or_insert(from);
                    *e = (*e).min(from);
                }
            }
            Meta::Dropped(d) => {
                self.expected.remove(&d.segment);
            }
        }
    }

    /// Segment `number` was read to its end.
    fn end_segment(&mut self, number: u64) {
        self.expected.insert(number);
    }

    /// The segments expected but not `listed`, and the void ranges of listed segments.
    fn finish(mut self, listed: &[u64]) -> (Vec<u64>, BTreeMap<u64, u64>) {
        let listed: BTreeSet<u64> = listed.iter().copied().collect();
        let missing = self.expected.difference(&listed).copied().collect();
        self.voids.retain(|s, _| listed.contains(s));
        (missing, self.voids)
    }
}

/// A header or deletion record, decoded.
enum Meta {
    Header(SegmentHeader),
    Dropped(Dropped),
}

/// Decodes a header or deletion record (`None` for other kinds); the error is the damage
/// to report.
fn decode_meta(record: &Record) -> Option<std::result::Result<Meta, String>> {
    match record.kind {
        RecordKind::Header => Some(
            serde_json::from_slice::<SegmentHeader>(&record.payload)
                .map(Meta::Header)
                .map_err(|e| format!("segment header: {e}")),
        ),
        RecordKind::Dropped => Some(
            serde_json::from_slice::<Dropped>(&record.payload)
                .map(Meta::Dropped)
                .map_err(|e| format!("deletion record: {e}")),
        ),
        RecordKind::Item | RecordKind::Watermarks => None,
    }
}

/// The rules that decide, in log order, which items recovery keeps: none in a void range,
/// none whose sequence the watermarks read so far know (a retry written twice).
struct Judge {
    voids: BTreeMap<u64, u64>,
    marks: Watermarks,
    duplicates: u64,
}

enum Verdict {
    Keep,
    Void,
    Duplicate,
}

impl Judge {
    fn new(voids: BTreeMap<u64, u64>) -> Self {
        Self { voids, marks: Watermarks::new(), duplicates: 0 }
    }

    fn marks(&mut self, m: Watermarks) {
        self.marks.merge(m);
    }

    fn judge(&mut self, item: &Item, offset: u64) -> Verdict {
        if self.voids.get(&item.segment).is_some_and(|&from| offset >= from) {
            return Verdict::Void;
        }
        // logged in the order they were stored, each after the shard judged it new: only a
        // sequence the watermarks know to be stored is a copy written twice. One below the
        // window is kept: the shard stored it after forgetting its actor, and acknowledged
        // it
        if self.marks.get(&item.meta.actor_id).is_some_and(|w| w.seen(item.meta.sequence) == Seen::Stored) {
            self.duplicates += 1;
            return Verdict::Duplicate;
        }
        self.marks.record(&item.meta.actor_id, item.meta.sequence);
        Verdict::Keep
    }

    fn voids(&self) -> Vec<(u64, u64)> {
        self.voids.iter().map(|(s, f)| (*s, *f)).collect()
    }
}

/// What a segment's records yield, in log order.
enum Event {
    Marks(Watermarks),
    Item(LoggedItem),
}

/// How item records are read: decoded and validated either way, keeping the trajectory
/// when `keep_records` (offline inspection); at most `ahead` at once, in parallel.
#[derive(Debug, Clone, Copy)]
struct Decode {
    keep_records: bool,
    ahead: usize,
}

impl Decode {
    /// A whole segment at once: the reader holds every item anyway ([`read_log_dir`]).
    fn whole(keep_records: bool) -> Self {
        Self { keep_records, ahead: usize::MAX }
    }

    /// A stream's: one trajectory per core (at most [`DECODE_AHEAD`]) when they are kept,
    /// else a few batches of items.
    fn stream(keep_records: bool) -> Self {
        let threads = rayon::current_num_threads().max(1);
        Self { keep_records, ahead: if keep_records { threads.min(DECODE_AHEAD) } else { threads * 64 } }
    }
}

/// Most trajectories a stream decodes ahead at once when it keeps them (one per core, at
/// most this): with the one being visited, what bounds the decoded trajectories it holds.
pub const DECODE_AHEAD: usize = 8;

/// Decodes and validates item records on every core: the decoding (zstd and protobuf) is
/// most of the time recovery takes.
type Decoded = std::result::Result<(Item, Option<TrajectoryRecord>), String>;

fn decode_items(records: &[&Record], keep_records: bool) -> Vec<Decoded> {
    use rayon::prelude::*;
    records.par_iter().map(|r| Item::from_log_record(&r.payload, keep_records)).collect()
}

/// Reads a segment file; `None` when it is gone (deleted since it was listed).
fn read_segment(path: &Path) -> Result<Option<SegmentScan>> {
    match scan_segment(path) {
        Ok(scan) => Ok(Some(scan)),
        Err(Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e),
    }
}

/// Walks the records of one segment in order: reports their damage, applies headers and
/// deletion records to `headers` when given, and hands watermarks and decoded items to
/// `emit` (with the segment's report so far). Returns the report, and whether `emit` asked
/// to stop (the report then covers the records up to there).
fn process_segment<E>(
    number: u64,
    path: PathBuf,
    scan: SegmentScan,
    decode: Decode,
    mut headers: Option<&mut Headers>,
    mut emit: impl FnMut(Event, &mut SegmentReport) -> std::result::Result<ControlFlow<()>, E>,
) -> std::result::Result<(SegmentReport, ControlFlow<()>), E> {
    let mut report = SegmentReport {
        path,
        number,
        file_bytes: scan.file_bytes,
        valid_bytes: scan.valid_bytes,
        items: 0,
        watermarks: 0,
        frame_damage: scan.damage,
        record_damage: Vec::new(),
        voided: 0,
    };
    let Decode { keep_records, ahead } = decode;
    let items: Vec<&Record> = scan.records.iter().filter(|r| r.kind == RecordKind::Item).collect();
    let mut next = 0usize;
    let mut ready: VecDeque<Decoded> = VecDeque::new();
    for record in &scan.records {
        let bad = |reason: String| Damage {
            offset: record.offset,
            end: record.offset + 13 + record.payload.len() as u64,
            reason,
            tail: false,
        };
        let event = match record.kind {
            RecordKind::Watermarks => match decode_watermarks(&record.payload) {
                Ok(m) => {
                    report.watermarks += 1;
                    Event::Marks(m)
                }
                Err(reason) => {
                    report.record_damage.push(bad(format!("watermarks: {reason}")));
                    continue;
                }
            },
            RecordKind::Header | RecordKind::Dropped => {
                match decode_meta(record) {
                    Some(Ok(meta)) => {
                        if let Some(h) = headers.as_deref_mut() {
                            h.apply(meta);
                        }
                    }
                    Some(Err(reason)) => report.record_damage.push(bad(reason)),
                    None => {}
                }
                continue;
            }
            RecordKind::Item => {
                if ready.is_empty() {
                    let end = next.saturating_add(ahead).min(items.len());
                    ready.extend(decode_items(&items[next..end], keep_records));
                    next = end;
                }
                match ready.pop_front().unwrap_or_else(|| Err("not decoded".into())) {
                    Ok((mut item, decoded_record)) => {
                        report.items += 1;
                        item.segment = number;
                        Event::Item(LoggedItem { item, offset: record.offset, record: decoded_record.map(Box::new) })
                    }
                    Err(reason) => {
                        report.record_damage.push(bad(reason));
                        continue;
                    }
                }
            }
        };
        if emit(event, &mut report)?.is_break() {
            return Ok((report, ControlFlow::Break(())));
        }
    }
    Ok((report, ControlFlow::Continue(())))
}

fn check_dir(dir: &Path) -> Result<()> {
    if dir.is_dir() {
        Ok(())
    } else {
        Err(Error::Config(format!("'{}' is not a replay segment directory", dir.display())))
    }
}

/// Reads every segment of `dir` without modifying anything (what a shard's recovery
/// reads: the items without their decoded trajectories). It holds every item: a reader
/// that only looks at each item once streams instead ([`LogStream`]).
pub fn read_log_dir(dir: &Path) -> Result<LogRead> {
    read_log_dir_with(dir, false)
}

/// [`read_log_dir`], keeping each item's decoded trajectory when `keep_records`: every
/// item is decoded once either way, to validate it. Keeping them all takes what the whole
/// log takes decoded; [`LogStream`] hands them out one at a time instead.
pub fn read_log_dir_with(dir: &Path, keep_records: bool) -> Result<LogRead> {
    check_dir(dir)?;
    read_listed(dir, list_segments(dir)?, keep_records)
}

/// [`read_log_dir_with`] over the segments of `listing`, in one pass: the items are held
/// until every header is read, then judged in log order ([`LogStream`] reads twice instead,
/// to judge them as it goes).
fn read_listed(dir: &Path, listing: Listing, keep_records: bool) -> Result<LogRead> {
    let decode = Decode::whole(keep_records);
    let mut out = LogRead { strays: listing.strays, ..LogRead::default() };
    let mut headers = Headers::default();
    let mut events = Vec::new();
    for &number in &listing.numbers {
        let path = segment_path(dir, number);
        let Some(scan) = read_segment(&path)? else {
            out.vanished.push(number);
            continue;
        };
        out.bytes_on_disk += scan.file_bytes;
        let (report, _) = process_segment(number, path, scan, decode, Some(&mut headers), |event, _| {
            events.push(event);
            Ok::<_, Error>(ControlFlow::Continue(()))
        })?;
        headers.end_segment(number);
        out.segments.push(report);
    }
    let (missing, voids) = headers.finish(&listing.numbers);
    out.missing = missing;
    let mut judge = Judge::new(voids);
    out.voids = judge.voids();
    for event in events {
        match event {
            Event::Marks(m) => judge.marks(m),
            Event::Item(logged) => match judge.judge(&logged.item, logged.offset) {
                Verdict::Keep => out.items.push(logged),
                Verdict::Duplicate => {}
                Verdict::Void => {
                    if let Some(r) = out.segments.iter_mut().find(|s| s.number == logged.item.segment) {
                        r.voided += 1;
                    }
                }
            },
        }
    }
    out.duplicates = judge.duplicates;
    out.watermarks = judge.marks;
    Ok(out)
}

/// A shard directory's log, streamed: [`LogStream::open`] reads what must be known before
/// any item can be judged (the headers' void ranges, which segments should exist), then
/// [`LogStream::for_each`] reads the segments again one at a time and hands each item that
/// recovery keeps to a visitor, in log order, under the same rules as [`read_log_dir`].
/// What it holds at once is one segment's records and a few decoded items
/// ([`DECODE_AHEAD`]), whatever the log's size. Nothing is modified; a segment deleted
/// between the listing and its reading (a running shard rotating) is skipped.
#[derive(Debug)]
pub struct LogStream {
    dir: PathBuf,
    /// Segments read by the first pass, ascending.
    numbers: Vec<u64>,
    strays: Vec<PathBuf>,
    vanished: Vec<u64>,
    missing: Vec<u64>,
    voids: BTreeMap<u64, u64>,
}

impl LogStream {
    /// Lists the segments of `dir` and reads their headers and deletion records.
    pub fn open(dir: &Path) -> Result<Self> {
        check_dir(dir)?;
        Self::from_listing(dir, list_segments(dir)?)
    }

    fn from_listing(dir: &Path, listing: Listing) -> Result<Self> {
        let mut headers = Headers::default();
        let mut numbers = Vec::with_capacity(listing.numbers.len());
        let mut vanished = Vec::new();
        for &number in &listing.numbers {
            let Some(scan) = read_segment(&segment_path(dir, number))? else {
                vanished.push(number);
                continue;
            };
            // damaged ones are reported by the second pass
            for meta in scan.records.iter().filter_map(decode_meta).flatten() {
                headers.apply(meta);
            }
            headers.end_segment(number);
            numbers.push(number);
        }
        let (missing, voids) = headers.finish(&listing.numbers);
        Ok(Self { dir: dir.to_path_buf(), numbers, strays: listing.strays, vanished, missing, voids })
    }

    /// Segments the headers expect that are not there.
    pub fn missing(&self) -> &[u64] {
        &self.missing
    }

    /// Reads the segments in order and hands each item recovery keeps to `visit`, with its
    /// decoded trajectory when `keep_records`; stops when `visit` breaks or fails. Each item
    /// is decoded once; nothing of it is kept after `visit` returns.
    pub fn for_each<E: From<Error>>(
        self,
        keep_records: bool,
        visit: impl FnMut(LoggedItem) -> std::result::Result<ControlFlow<()>, E>,
    ) -> std::result::Result<LogReport, E> {
        self.for_each_decoded(Decode::stream(keep_records), visit)
    }

    fn for_each_decoded<E: From<Error>>(
        self,
        decode: Decode,
        mut visit: impl FnMut(LoggedItem) -> std::result::Result<ControlFlow<()>, E>,
    ) -> std::result::Result<LogReport, E> {
        let mut judge = Judge::new(self.voids);
        let mut out = LogReport {
            strays: self.strays,
            vanished: self.vanished,
            missing: self.missing,
            voids: judge.voids(),
            complete: true,
            ..LogReport::default()
        };
        for number in self.numbers {
            let path = segment_path(&self.dir, number);
            let Some(scan) = read_segment(&path)? else {
                out.vanished.push(number);
                continue;
            };
            out.bytes_on_disk += scan.file_bytes;
            let (report, flow) = process_segment(number, path, scan, decode, None, |event, report| match event {
                Event::Marks(m) => {
                    judge.marks(m);
                    Ok(ControlFlow::Continue(()))
                }
                Event::Item(logged) => match judge.judge(&logged.item, logged.offset) {
                    Verdict::Keep => {
                        out.items += 1;
                        visit(logged)
                    }
                    Verdict::Duplicate => Ok(ControlFlow::Continue(())),
                    Verdict::Void => {
                        report.voided += 1;
                        Ok(ControlFlow::Continue(()))
                    }
                },
            })?;
            out.segments.push(report);
            if flow.is_break() {
                out.complete = false;
                break;
            }
        }
        out.vanished.sort_unstable();
        out.duplicates = judge.duplicates;
        out.watermarks = judge.marks;
        Ok(out)
    }
}

/// Streams the log of `dir` ([`LogStream`]): hands each item recovery would keep to
/// `visit`, in log order, and returns what else the log holds.
pub fn stream_log_dir<E: From<Error>>(
    dir: &Path,
    keep_records: bool,
    visit: impl FnMut(LoggedItem) -> std::result::Result<ControlFlow<()>, E>,
) -> std::result::Result<LogReport, E> {
    LogStream::open(dir)?.for_each(keep_records, visit)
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

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;
    use crate::wal::{encode_dropped, SegmentWriter, SyncPolicy, WriterOptions};

    /// A logged insert record: the store's test insert, version `seq`, three steps.
    fn insert(actor: &str, seq: u64) -> Vec<u8> {
        crate::store::tests::insert(actor, seq, seq, 3).encode_to_vec()
    }

    struct Log {
        writer: SegmentWriter,
    }

    impl Log {
        fn start(dir: &Path, number: u64, marks: &[(&str, u64)], header: SegmentHeader) -> Self {
            let options = WriterOptions { segment_bytes: 1 << 20, sync: SyncPolicy::Never, faults: None };
            let mut w = Watermarks::new();
            for (actor, seq) in marks {
                w.record(actor, *seq);
            }
            Self { writer: SegmentWriter::create(dir, number, options, &w, &header).expect("create") }
        }

        /// Appends a record; returns its offset.
        fn put(&mut self, kind: RecordKind, payload: &[u8]) -> u64 {
            let at = self.writer.bytes();
            self.writer.append(kind, payload).expect("append");
            self.writer.commit().expect("commit");
            at
        }

        fn item(&mut self, actor: &str, seq: u64) -> u64 {
            self.put(RecordKind::Item, &insert(actor, seq))
        }
    }

    /// A log with every case the reader handles: duplicates in one segment and across
    /// segments, a void range, record damage, a flipped byte, a torn tail, a deleted and a
    /// missing segment, a stray file. Returns the offset of the first voided item.
    fn build_log(dir: &Path) -> u64 {
        let mut one = Log::start(dir, 1, &[], SegmentHeader::default());
        one.item("a", 1);
        one.item("a", 2);
        one.item("a", 3);
        one.item("a", 2); // a retry written twice (older versions)
        one.put(RecordKind::Watermarks, b"{not json");
        one.put(RecordKind::Item, b"\xff\xff not an insert");
        one.item("b", 1);
        drop(one);
        let mut two = Log::start(dir, 2, &[("a", 3), ("b", 1)], SegmentHeader { live: vec![1], void: vec![] });
        two.item("a", 4);
        let void_from = two.item("a", 5);
        two.item("a", 6);
        drop(two);
        let header = SegmentHeader { live: vec![1, 2, 8, 9], void: vec![(2, void_from), (5, 10)] };
        let mut three = Log::start(dir, 3, &[("a", 4), ("b", 1)], header);
        three.item("b", 2);
        three.item("a", 3); // a duplicate across segments
        three.put(RecordKind::Dropped, &encode_dropped(Dropped { segment: 8 }));
        let flipped = three.item("c", 1);
        three.item("c", 2);
        three.item("a", 7);
        drop(three);
        let path = segment_path(dir, 3);
        let mut bytes = std::fs::read(&path).expect("read");
        bytes[flipped as usize + 20] ^= 0xff;
        bytes.extend_from_slice(b"VLNR\x01\xff\xff");
        std::fs::write(&path, &bytes).expect("write");
        std::fs::write(dir.join("segment-7.log"), b"stray").expect("stray");
        void_from
    }

    fn keys(items: &[LoggedItem]) -> Vec<String> {
        items.iter().map(|l| format!("{}@{}", l.item.meta.key(), l.item.segment)).collect()
    }

    fn stream(dir: &Path, keep_records: bool) -> (Vec<LoggedItem>, LogReport) {
        let mut items = Vec::new();
        let report = stream_log_dir(dir, keep_records, |logged| {
            items.push(logged);
            Ok::<_, Error>(ControlFlow::Continue(()))
        })
        .expect("stream");
        (items, report)
    }

    /// What both readers report besides the items, as text (the reports have no `PartialEq`).
    fn summary(
        segments: &[SegmentReport],
        duplicates: u64,
        missing: &[u64],
        strays: &[PathBuf],
        vanished: &[u64],
        voids: &[(u64, u64)],
        bytes: u64,
    ) -> String {
        format!("{segments:#?}\n{duplicates} {missing:?} {strays:?} {vanished:?} {voids:?} {bytes}")
    }

    fn read_summary(log: &LogRead) -> String {
        summary(&log.segments, log.duplicates, &log.missing, &log.strays, &log.vanished, &log.voids, log.bytes_on_disk)
    }

    fn stream_summary(r: &LogReport) -> String {
        summary(&r.segments, r.duplicates, &r.missing, &r.strays, &r.vanished, &r.voids, r.bytes_on_disk)
    }

    fn assert_same(read: &LogRead, items: &[LoggedItem], report: &LogReport) {
        assert_eq!(keys(items), keys(&read.items));
        for (s, r) in items.iter().zip(&read.items) {
            assert_eq!((s.offset, &s.item.payload, &s.item.meta), (r.offset, &r.item.payload, &r.item.meta));
            assert_eq!(s.record, r.record);
        }
        assert_eq!(report.items, read.items.len() as u64);
        assert_eq!(report.watermarks, read.watermarks);
        assert_eq!(report.problems(), read.problems());
        assert_eq!(stream_summary(report), read_summary(read));
        assert!(report.complete);
    }

    #[test]
    fn the_streaming_reader_yields_exactly_what_recovery_reads() {
        let dir = tempfile::tempdir().expect("tempdir");
        let void_from = build_log(dir.path());
        for keep_records in [false, true] {
            let read = read_log_dir_with(dir.path(), keep_records).expect("read");
            let (items, report) = stream(dir.path(), keep_records);
            assert_same(&read, &items, &report);
            assert!(items.iter().all(|l| l.record.is_some() == keep_records));
            // however many items are decoded ahead
            for ahead in [1, 2, 3, usize::MAX] {
                let mut items = Vec::new();
                let report = LogStream::open(dir.path())
                    .expect("open")
                    .for_each_decoded(Decode { keep_records, ahead }, |logged| {
                        items.push(logged);
                        Ok::<_, Error>(ControlFlow::Continue(()))
                    })
                    .expect("stream");
                assert_same(&read, &items, &report);
            }
        }
        let read = read_log_dir(dir.path()).expect("read");
        assert_eq!(keys(&read.items), ["a:1@1", "a:2@1", "a:3@1", "b:1@1", "a:4@2", "b:2@3", "c:2@3", "a:7@3"]);
        assert_eq!(read.duplicates, 2);
        assert_eq!(read.missing, vec![9], "8 was deleted by the shard, 9 went missing");
        assert_eq!(read.strays, vec![dir.path().join("segment-7.log")]);
        assert_eq!(read.voids, vec![(2, void_from)], "the void range of a deleted segment no longer applies");
        assert_eq!(read.segments.iter().map(|s| s.voided).collect::<Vec<_>>(), [0, 2, 0]);
        assert_eq!(read.segments[0].record_damage.len(), 2, "{:?}", read.segments[0].record_damage);
        assert_eq!(read.segments[2].frame_damage.len(), 2, "a flipped byte and a torn tail");
        assert!(read.segments[2].damaged_tail().is_some());
        assert_eq!(read.problems(), 2 + 2 + 1 + 1);
        assert!(read.vanished.is_empty());
    }

    #[test]
    fn a_visitor_that_stops_ends_the_stream_there() {
        let dir = tempfile::tempdir().expect("tempdir");
        build_log(dir.path());
        let mut seen = Vec::new();
        let report = stream_log_dir(dir.path(), true, |logged| {
            seen.push(logged.item.meta.key());
            Ok::<_, Error>(if seen.len() == 5 { ControlFlow::Break(()) } else { ControlFlow::Continue(()) })
        })
        .expect("stream");
        assert_eq!(seen, ["a:1", "a:2", "a:3", "b:1", "a:4"]);
        assert!(!report.complete);
        assert_eq!(report.segments.len(), 2, "segment 3 was not read");
        // a failing visitor's error is returned as it is
        #[derive(Debug)]
        struct Stop(Error);
        impl From<Error> for Stop {
            fn from(e: Error) -> Self {
                Stop(e)
            }
        }
        let failed = stream_log_dir(dir.path(), false, |_| Err(Stop(Error::Config("visitor".into()))));
        assert!(matches!(failed, Err(Stop(Error::Config(m))) if m == "visitor"));
    }

    #[test]
    fn a_segment_deleted_while_the_log_is_read_is_skipped_not_an_error() {
        // deleted between the listing and the read (both readers)
        let dir = tempfile::tempdir().expect("tempdir");
        build_log(dir.path());
        let listing = list_segments(dir.path()).expect("list");
        assert_eq!(listing.numbers, vec![1, 2, 3]);
        std::fs::remove_file(segment_path(dir.path(), 2)).expect("rm");
        let read = read_listed(dir.path(), listing, false).expect("a vanished segment is no error");
        assert_eq!(read.vanished, vec![2]);
        assert_eq!(read.missing, vec![9], "deleted while being read: not missing");
        assert_eq!(keys(&read.items), ["a:1@1", "a:2@1", "a:3@1", "b:1@1", "b:2@3", "c:2@3", "a:7@3"]);
        assert_eq!(read.segments.iter().map(|s| s.number).collect::<Vec<_>>(), [1, 3]);
        assert_eq!(read.problems(), 2 + 2 + 1 + 1, "the same problems, no new one");
        let listing = Listing { numbers: vec![1, 2, 3], strays: read.strays.clone() };
        let mut items = Vec::new();
        let report = LogStream::from_listing(dir.path(), listing)
            .expect("first pass")
            .for_each(false, |logged| {
                items.push(logged);
                Ok::<_, Error>(ControlFlow::Continue(()))
            })
            .expect("second pass");
        assert_same(&read, &items, &report);

        // deleted between the two passes of the stream
        let dir = tempfile::tempdir().expect("tempdir");
        build_log(dir.path());
        let stream = LogStream::open(dir.path()).expect("first pass");
        assert_eq!(stream.missing(), [9]);
        std::fs::remove_file(segment_path(dir.path(), 1)).expect("rm");
        let mut items = Vec::new();
        let report = stream
            .for_each(true, |logged| {
                items.push(logged);
                Ok::<_, Error>(ControlFlow::Continue(()))
            })
            .expect("a segment gone before the second pass is no error");
        assert_eq!(report.vanished, vec![1]);
        assert_eq!(report.missing, vec![9]);
        assert_eq!(keys(&items), ["a:4@2", "b:2@3", "c:2@3", "a:7@3"]);
        assert_eq!(report.problems(), 2 + 1 + 1, "segment 1's damage went with it");
    }
}
