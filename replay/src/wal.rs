//! The shard's write-ahead log: append-only segment files `segment-<n>.log` (n with eight
//! digits) in the shard's directory. Each record is framed as
//!
//! ```text
//! magic "VLNR" (4 bytes) | kind (1) | payload length (u32 LE) | CRC-32 of kind+payload (u32 LE) | payload
//! ```
//!
//! Kinds: 1 = an item (the prost `InsertRequest` as accepted: actor id, sequence and the
//! compressed trajectory); 2 = the idempotency watermarks (JSON, see
//! [`crate::watermark`]), written first in every segment so deleting old segments never forgets
//! which inserts were already stored; 3 = the segment header (JSON: the segments the shard
//! still held when this one started, and byte ranges of older segments to ignore), written
//! second; 4 = a segment about to be deleted (JSON `{"segment": n}`). Headers and deletion
//! records let recovery tell a segment the shard deleted from one that went missing.
//!
//! Records are written (and synced, per [`SyncPolicy`]) before the insert is acknowledged.
//! A failed write or sync poisons the segment: the partial batch is cut off again (or, when
//! even that fails, the range is declared void in the next segment's header) and nothing
//! more is appended to it. Reading resynchronises after a bad frame on the next frame whose
//! length and checksum are valid, so one bad byte costs one record ([`scan_bytes`]).

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::faults::{self, Fault, FaultInjector, FaultOp};

const MAGIC: &[u8; 4] = b"VLNR";
const HEADER: usize = 13;
/// Largest payload a frame may declare.
pub const MAX_RECORD_BYTES: u32 = 16 * 1024 * 1024;

/// Record kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordKind {
    /// An inserted item.
    Item = 1,
    /// Idempotency watermarks.
    Watermarks = 2,
    /// The segment header.
    Header = 3,
    /// A segment about to be deleted.
    Dropped = 4,
}

impl RecordKind {
    fn from_byte(b: u8) -> Option<Self> {
        match b {
            1 => Some(Self::Item),
            2 => Some(Self::Watermarks),
            3 => Some(Self::Header),
            4 => Some(Self::Dropped),
            _ => None,
        }
    }
}

/// When appended records reach the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SyncPolicy {
    /// fsync after every append batch, before acknowledging it: nothing acknowledged is
    /// lost even on power failure.
    Always,
    /// fsync at most every `ms` milliseconds: a process crash loses nothing acknowledged
    /// (the data is in the OS), a power failure at most the last interval.
    IntervalMs(u64),
    /// Never fsync (the OS writes back): survives process crashes only.
    Never,
}

impl std::str::FromStr for SyncPolicy {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "always" => Ok(Self::Always),
            "never" => Ok(Self::Never),
            other => other
                .strip_suffix("ms")
                .and_then(|n| n.parse().ok())
                .map(Self::IntervalMs)
                .ok_or_else(|| format!("unknown sync policy '{other}' (always, never or e.g. 100ms)")),
        }
    }
}

/// One record read back.
#[derive(Debug, Clone)]
pub struct Record {
    /// Its kind.
    pub kind: RecordKind,
    /// Its payload.
    pub payload: Vec<u8>,
    /// Offset of its frame in the segment.
    pub offset: u64,
}

/// Bytes of a segment that could not be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// Where the bad bytes start.
    pub offset: u64,
    /// Where reading resumed (the file's size for a damaged tail).
    pub end: u64,
    /// What is wrong.
    pub reason: String,
    /// Whether no valid frame follows: a torn tail (a write cut short by a crash or a full
    /// disk) when it is the newest segment's.
    pub tail: bool,
}

/// What reading a segment found.
#[derive(Debug)]
pub struct SegmentScan {
    /// The valid records, in order.
    pub records: Vec<Record>,
    /// End of the last valid frame.
    pub valid_bytes: u64,
    /// The file's size.
    pub file_bytes: u64,
    /// Every unreadable range, in order.
    pub damage: Vec<Damage>,
}

/// Path of segment `n` in `dir`.
pub fn segment_path(dir: &Path, n: u64) -> PathBuf {
    dir.join(segment_name(n))
}

fn segment_name(n: u64) -> String {
    format!("segment-{n:08}.log")
}

/// The segments of a directory.
#[derive(Debug, Default)]
pub struct Listing {
    /// Segment numbers, ascending.
    pub numbers: Vec<u64>,
    /// Files named like segments that this log did not write (e.g. `segment-7.log`):
    /// never read, never deleted.
    pub strays: Vec<PathBuf>,
}

/// Lists the segments of `dir`.
pub fn list_segments(dir: &Path) -> Result<Listing> {
    let mut out = Listing::default();
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        let Some(n) = name.strip_prefix("segment-").and_then(|r| r.strip_suffix(".log")) else { continue };
        match n.parse::<u64>() {
            Ok(number) if segment_name(number) == name && entry.path().is_file() => out.numbers.push(number),
            _ => out.strays.push(entry.path()),
        }
    }
    out.numbers.sort_unstable();
    out.strays.sort();
    Ok(out)
}

fn frame(kind: RecordKind, payload: &[u8]) -> Vec<u8> {
    let mut crc = crc32fast::Hasher::new();
    crc.update(&[kind as u8]);
    crc.update(payload);
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(MAGIC);
    out.push(kind as u8);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc.finalize().to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// A frame that checks out: its kind byte (known or not) and payload length.
enum Parsed {
    Good(RecordKind, usize),
    /// Valid length and checksum, unknown kind (written by a newer version).
    UnknownKind(u8, usize),
}

/// Parses the frame at `at`, checking magic, length and checksum.
fn parse_frame(buf: &[u8], at: usize) -> std::result::Result<Parsed, String> {
    let rest = &buf[at..];
    if rest.len() < HEADER {
        return Err(format!("truncated frame header ({} of {HEADER} bytes)", rest.len()));
    }
    if &rest[..4] != MAGIC {
        return Err("bad magic".to_string());
    }
    let len = u32::from_le_bytes([rest[5], rest[6], rest[7], rest[8]]);
    if len > MAX_RECORD_BYTES {
        return Err(format!("record of {len} bytes exceeds the {MAX_RECORD_BYTES}-byte limit"));
    }
    if HEADER + len as usize > rest.len() {
        return Err(format!("truncated payload: record of {len} bytes runs past the end of the file"));
    }
    let expected = u32::from_le_bytes([rest[9], rest[10], rest[11], rest[12]]);
    let payload = &rest[HEADER..HEADER + len as usize];
    let mut crc = crc32fast::Hasher::new();
    crc.update(&[rest[4]]);
    crc.update(payload);
    if crc.finalize() != expected {
        return Err("checksum mismatch".to_string());
    }
    Ok(match RecordKind::from_byte(rest[4]) {
        Some(kind) => Parsed::Good(kind, len as usize),
        None => Parsed::UnknownKind(rest[4], len as usize),
    })
}

/// The next offset after `from` where a frame with a valid length and checksum starts.
fn resync(buf: &[u8], from: usize) -> Option<usize> {
    let mut at = from;
    while at + HEADER <= buf.len() {
        let pos = buf[at..].windows(4).position(|w| w == MAGIC)?;
        at += pos;
        if parse_frame(buf, at).is_ok() {
            return Some(at);
        }
        at += 1;
    }
    None
}

/// Reads every valid record of a segment's bytes. After a bad frame, reading resumes at
/// the next frame whose length and checksum are valid; every skipped range is reported.
/// Frames with a valid checksum but an unknown kind are skipped and reported too.
pub fn scan_bytes(buf: &[u8]) -> SegmentScan {
    let mut records = Vec::new();
    let mut damage = Vec::new();
    let mut at = 0usize;
    let mut valid_bytes = 0u64;
    while at < buf.len() {
        match parse_frame(buf, at) {
            Ok(Parsed::Good(kind, len)) => {
                records.push(Record { kind, payload: buf[at + HEADER..at + HEADER + len].to_vec(), offset: at as u64 });
                at += HEADER + len;
                valid_bytes = at as u64;
            }
            Ok(Parsed::UnknownKind(k, len)) => {
                let end = at + HEADER + len;
                damage.push(Damage {
                    offset: at as u64,
                    end: end as u64,
                    reason: format!("unknown record kind {k}"),
                    tail: false,
                });
                at = end;
                valid_bytes = at as u64;
            }
            Err(reason) => match resync(buf, at + 1) {
                Some(next) => {
                    damage.push(Damage { offset: at as u64, end: next as u64, reason, tail: false });
                    at = next;
                }
                None => {
                    damage.push(Damage { offset: at as u64, end: buf.len() as u64, reason, tail: true });
                    break;
                }
            },
        }
    }
    SegmentScan { records, valid_bytes, file_bytes: buf.len() as u64, damage }
}

/// Reads a segment file (see [`scan_bytes`]).
pub fn scan_segment(path: &Path) -> Result<SegmentScan> {
    let buf = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(scan_bytes(&buf))
}

pub use crate::watermark::Watermarks;

/// Encodes watermarks as a record payload; refuses (never writes) a record over the limit.
pub fn encode_watermarks(w: &Watermarks) -> Result<Vec<u8>> {
    let bytes = w.to_json();
    if bytes.len() > MAX_RECORD_BYTES as usize {
        return Err(Error::Oversized { what: format!("the watermarks of {} actors", w.len()), bytes: bytes.len() });
    }
    Ok(bytes)
}

/// Decodes a watermarks payload.
pub fn decode_watermarks(payload: &[u8]) -> std::result::Result<Watermarks, String> {
    Watermarks::from_json(payload)
}

/// The header of a segment: what the shard held when the segment started.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SegmentHeader {
    /// Older segments the shard still needed (every other older one had been deleted).
    pub live: Vec<u64>,
    /// `(segment, offset)`: records of that segment from that offset on were never
    /// acknowledged (a failed write that could not be cut off) and must be ignored.
    #[serde(default)]
    pub void: Vec<(u64, u64)>,
}

/// Payload of a [`RecordKind::Dropped`] record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dropped {
    /// The segment deleted.
    pub segment: u64,
}

fn json<T: Serialize>(value: &T) -> Vec<u8> {
    // plain structs of numbers always serialize
    serde_json::to_vec(value).unwrap_or_default()
}

/// How the writer writes.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Size at which a new segment should start.
    pub segment_bytes: u64,
    /// When appends are synced.
    pub sync: SyncPolicy,
    /// Injected faults (tests).
    pub faults: Option<FaultInjector>,
}

/// fsyncs a directory, so new and removed entries are durable.
pub fn sync_dir(dir: &Path, faults: Option<&FaultInjector>) -> Result<()> {
    faults::check(faults, FaultOp::Sync).map_err(|e| Error::io(dir, e))?;
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| Error::io(dir, e))
}

/// The append side of the log.
#[derive(Debug)]
pub struct SegmentWriter {
    path: PathBuf,
    number: u64,
    file: File,
    /// Bytes written to the OS (every frame complete).
    bytes: u64,
    pending: Vec<u8>,
    options: WriterOptions,
    last_sync: Instant,
    dirty: bool,
    poisoned: Option<String>,
    void_from: Option<u64>,
}

impl SegmentWriter {
    /// Starts segment `number` in `dir`, writing the current watermarks and the header
    /// first. On failure nothing is left behind (or, if even deleting fails, a file without
    /// a complete header that recovery reports).
    pub fn create(
        dir: &Path,
        number: u64,
        options: WriterOptions,
        marks: &Watermarks,
        header: &SegmentHeader,
    ) -> Result<Self> {
        let path = segment_path(dir, number);
        faults::check(options.faults.as_ref(), FaultOp::Create).map_err(|e| Error::io(&path, e))?;
        let file = OpenOptions::new().create_new(true).append(true).open(&path).map_err(|e| Error::io(&path, e))?;
        let mut writer = Self {
            path: path.clone(),
            number,
            file,
            bytes: 0,
            pending: Vec::new(),
            options,
            last_sync: Instant::now(),
            dirty: false,
            poisoned: None,
            void_from: None,
        };
        let started = encode_watermarks(marks).and_then(|m| {
            writer.append(RecordKind::Watermarks, &m)?;
            writer.append(RecordKind::Header, &json(header))?;
            writer.commit()?;
            writer.sync_now()?;
            sync_dir(dir, writer.options.faults.as_ref())
        });
        if let Err(e) = started {
            let removed = faults::check(writer.options.faults.as_ref(), FaultOp::Remove)
                .and_then(|()| std::fs::remove_file(&path));
            if let Err(r) = removed {
                tracing::error!(segment = %path.display(), error = %r, "could not remove a segment that failed to start");
            }
            return Err(e);
        }
        Ok(writer)
    }

    /// The segment number being written.
    pub fn number(&self) -> u64 {
        self.number
    }

    /// The segment's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes written to this segment.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Whether this segment has reached its size and a new one should start.
    pub fn is_full(&self) -> bool {
        self.bytes >= self.options.segment_bytes
    }

    /// Why nothing more may be appended, after a failed write or sync.
    pub fn poisoned(&self) -> Option<&str> {
        self.poisoned.as_deref()
    }

    /// Where a failed batch could not be cut off: records from there on were never
    /// acknowledged and the next segment's header must say so.
    pub fn void_from(&self) -> Option<u64> {
        self.void_from
    }

    /// Buffers a record until [`SegmentWriter::commit`]; returns its framed size.
    pub fn append(&mut self, kind: RecordKind, payload: &[u8]) -> Result<u64> {
        if payload.len() > MAX_RECORD_BYTES as usize {
            return Err(Error::Oversized {
                what: format!("a {kind:?} record for {}", self.path.display()),
                bytes: payload.len(),
            });
        }
        let framed = frame(kind, payload);
        self.pending.extend_from_slice(&framed);
        Ok(framed.len() as u64)
    }

    /// Drops the records buffered since the last commit (a batch refused before its commit).
    pub fn discard_pending(&mut self) {
        self.pending.clear();
    }

    fn check(&self, op: FaultOp) -> std::io::Result<()> {
        faults::check(self.options.faults.as_ref(), op)
    }

    fn write_pending(&mut self) -> std::io::Result<()> {
        match self.options.faults.as_ref().and_then(|f| f.check(FaultOp::Write)) {
            Some(Fault::ShortWrite(n)) => {
                let n = n.min(self.pending.len());
                self.file.write_all(&self.pending[..n])?;
                Err(Fault::ShortWrite(n).error())
            }
            Some(fault) => Err(fault.error()),
            None => self.file.write_all(&self.pending),
        }
    }

    /// Writes the buffered records and syncs per the policy; after it returns `Ok` they are
    /// as durable as the policy promises. On error the batch is not in the log: what was
    /// written of it is cut off again, and the segment is poisoned.
    pub fn commit(&mut self) -> Result<()> {
        if let Some(reason) = &self.poisoned {
            self.pending.clear();
            return Err(Error::Poisoned { path: self.path.clone(), reason: reason.clone() });
        }
        if self.pending.is_empty() {
            return Ok(());
        }
        let before = self.bytes;
        if let Err(e) = self.write_pending() {
            return Err(self.poison(before, "write", e));
        }
        let written = self.pending.len() as u64;
        self.dirty = true;
        let due = match self.options.sync {
            SyncPolicy::Always => true,
            SyncPolicy::IntervalMs(ms) => self.last_sync.elapsed() >= Duration::from_millis(ms),
            SyncPolicy::Never => false,
        };
        if due {
            if let Err(e) = self.check(FaultOp::Sync).and_then(|()| self.file.sync_data()) {
                return Err(self.poison(before, "fsync", e));
            }
            self.last_sync = Instant::now();
            self.dirty = false;
        }
        self.bytes += written;
        self.pending.clear();
        Ok(())
    }

    /// Marks the segment unwritable after `op` failed and cuts the failed batch (which
    /// starts at `before`) off again.
    fn poison(&mut self, before: u64, op: &str, e: std::io::Error) -> Error {
        self.pending.clear();
        let reason = format!("{op} failed at byte {before}: {e}");
        let cut = self.check(FaultOp::Truncate).and_then(|()| self.file.set_len(before));
        if let Err(t) = cut {
            tracing::error!(segment = %self.path.display(), offset = before, error = %t,
                "could not cut a failed batch off the segment; the next segment declares it void");
            self.void_from = Some(before);
        }
        tracing::error!(segment = %self.path.display(), %reason, "replay segment poisoned");
        self.poisoned = Some(reason.clone());
        Error::Poisoned { path: self.path.clone(), reason }
    }

    /// fsyncs the segment now (the periodic sync, rotation, shutdown). A failure poisons
    /// the segment: what was acknowledged under a relaxed policy may not be on the disk.
    pub fn sync_now(&mut self) -> Result<()> {
        if self.poisoned.is_some() || !self.dirty {
            return Ok(());
        }
        if let Err(e) = self.check(FaultOp::Sync).and_then(|()| self.file.sync_data()) {
            let reason = format!("fsync failed: {e}");
            tracing::error!(segment = %self.path.display(), %reason, "replay segment poisoned");
            self.poisoned = Some(reason.clone());
            return Err(Error::Poisoned { path: self.path.clone(), reason });
        }
        self.last_sync = Instant::now();
        self.dirty = false;
        Ok(())
    }
}

/// Truncates a segment to `valid_bytes` (a torn tail, already quarantined).
pub fn truncate_segment(path: &Path, valid_bytes: u64, faults: Option<&FaultInjector>) -> Result<()> {
    faults::check(faults, FaultOp::Truncate).map_err(|e| Error::io(path, e))?;
    let file = OpenOptions::new().write(true).open(path).map_err(|e| Error::io(path, e))?;
    file.set_len(valid_bytes).map_err(|e| Error::io(path, e))?;
    file.sync_all().map_err(|e| Error::io(path, e))
}

/// Encodes a deletion record payload.
pub fn encode_dropped(d: Dropped) -> Vec<u8> {
    json(&d)
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn options(sync: SyncPolicy, faults: Option<FaultInjector>) -> WriterOptions {
        WriterOptions { segment_bytes: 1 << 20, sync, faults }
    }

    fn segment(records: &[&[u8]]) -> Vec<u8> {
        let mut out = frame(RecordKind::Watermarks, b"{}");
        for r in records {
            out.extend_from_slice(&frame(RecordKind::Item, r));
        }
        out
    }

    #[test]
    fn records_round_trip_and_a_torn_tail_is_reported_at_its_offset() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut marks = Watermarks::new();
        marks.record("a", 3);
        marks.record("a", 1);
        let header = SegmentHeader { live: vec![4, 5], void: vec![(5, 100)] };
        let mut w =
            SegmentWriter::create(dir.path(), 1, options(SyncPolicy::Always, None), &marks, &header).expect("create");
        w.append(RecordKind::Item, b"first").expect("append");
        w.append(RecordKind::Item, b"second").expect("append");
        w.commit().expect("commit");
        let good = w.bytes();
        drop(w);
        let path = segment_path(dir.path(), 1);
        // a torn write: half a frame at the end
        let mut f = OpenOptions::new().append(true).open(&path).expect("open");
        f.write_all(&frame(RecordKind::Item, b"third")[..9]).expect("write");
        drop(f);
        let scan = scan_segment(&path).expect("scan");
        assert_eq!(scan.records.len(), 4);
        assert_eq!(decode_watermarks(&scan.records[0].payload).expect("marks"), marks);
        let read: SegmentHeader = serde_json::from_slice(&scan.records[1].payload).expect("header");
        assert_eq!(read, header);
        assert_eq!(scan.records[3].payload, b"second");
        assert_eq!(scan.valid_bytes, good);
        assert_eq!(scan.damage.len(), 1);
        let d = &scan.damage[0];
        assert_eq!((d.offset, d.tail), (good, true));
        assert!(d.reason.contains("truncated"), "{}", d.reason);
        truncate_segment(&path, scan.valid_bytes, None).expect("truncate");
        assert!(scan_segment(&path).expect("rescan").damage.is_empty());
        assert_eq!(list_segments(dir.path()).expect("list").numbers, vec![1]);
    }

    #[test]
    fn a_flipped_byte_costs_one_record_and_reading_resumes_after_it() {
        let records: Vec<Vec<u8>> = (0..50u8).map(|i| vec![i; 40]).collect();
        let refs: Vec<&[u8]> = records.iter().map(Vec::as_slice).collect();
        let mut bytes = segment(&refs);
        let clean = scan_bytes(&bytes);
        assert_eq!(clean.records.len(), 51);
        // corrupt the payload of the 11th item
        let victim = clean.records[11].offset as usize + HEADER + 5;
        bytes[victim] ^= 0x40;
        let scan = scan_bytes(&bytes);
        assert_eq!(scan.records.len(), 50, "only the damaged record is lost");
        assert_eq!(scan.damage.len(), 1);
        let d = &scan.damage[0];
        assert_eq!(d.offset, clean.records[11].offset);
        assert_eq!(d.end, clean.records[12].offset);
        assert!(!d.tail && d.reason.contains("checksum"), "{d:?}");
        // a corrupt first frame does not make the rest unreadable
        let mut first = segment(&refs);
        first[0] = b'X';
        let scan = scan_bytes(&first);
        assert_eq!(scan.records.len(), 50);
        assert_eq!(scan.damage[0].offset, 0);
        assert_eq!("always".parse::<SyncPolicy>(), Ok(SyncPolicy::Always));
        assert_eq!("250ms".parse::<SyncPolicy>(), Ok(SyncPolicy::IntervalMs(250)));
        assert!("sometimes".parse::<SyncPolicy>().is_err());
    }

    #[test]
    fn stray_segment_names_are_listed_apart() {
        let dir = tempfile::tempdir().expect("tempdir");
        for name in ["segment-00000002.log", "segment-7.log", "segment-x.log", "other.txt"] {
            std::fs::write(dir.path().join(name), b"").expect("write");
        }
        std::fs::create_dir(dir.path().join("segment-00000009.log")).expect("mkdir");
        let l = list_segments(dir.path()).expect("list");
        assert_eq!(l.numbers, vec![2]);
        let strays: Vec<String> =
            l.strays.iter().map(|p| p.file_name().expect("name").to_string_lossy().into_owned()).collect();
        assert_eq!(strays, vec!["segment-00000009.log", "segment-7.log", "segment-x.log"]);
    }

    #[test]
    fn a_failed_write_is_cut_off_and_poisons_the_segment() {
        let dir = tempfile::tempdir().expect("tempdir");
        let faults = FaultInjector::new();
        let mut w = SegmentWriter::create(
            dir.path(),
            3,
            options(SyncPolicy::Always, Some(faults.clone())),
            &Watermarks::new(),
            &SegmentHeader::default(),
        )
        .expect("create");
        w.append(RecordKind::Item, b"acknowledged").expect("append");
        w.commit().expect("commit");
        let good = w.bytes();
        faults.fail_nth(FaultOp::Write, 1, Fault::ShortWrite(7));
        w.append(RecordKind::Item, &[9u8; 100]).expect("append");
        let e = w.commit().expect_err("short write");
        assert!(e.to_string().contains("No space left"), "{e}");
        assert!(w.poisoned().is_some());
        assert_eq!(w.void_from(), None, "the partial frame was cut off");
        w.append(RecordKind::Item, b"later").expect("append");
        assert!(w.commit().is_err(), "nothing is appended behind a failed write");
        let scan = scan_segment(&segment_path(dir.path(), 3)).expect("scan");
        assert_eq!(scan.file_bytes, good);
        assert!(scan.damage.is_empty());
        assert_eq!(scan.records.last().expect("records").payload, b"acknowledged");

        // a failing fsync under `always` rejects the batch too, and a failing cut is
        // reported as a void range
        let mut w = SegmentWriter::create(
            dir.path(),
            4,
            options(SyncPolicy::Always, Some(faults.clone())),
            &Watermarks::new(),
            &SegmentHeader::default(),
        )
        .expect("create");
        let before = w.bytes();
        faults.fail_nth(FaultOp::Sync, 1, Fault::Io);
        faults.fail_nth(FaultOp::Truncate, 1, Fault::Io);
        w.append(RecordKind::Item, b"never acknowledged").expect("append");
        assert!(w.commit().is_err());
        assert_eq!(w.void_from(), Some(before));

        // a segment that cannot start leaves nothing behind
        faults.fail_nth(FaultOp::Write, 1, Fault::NoSpace);
        let e = SegmentWriter::create(
            dir.path(),
            5,
            options(SyncPolicy::Always, Some(faults)),
            &Watermarks::new(),
            &SegmentHeader::default(),
        )
        .expect_err("full disk");
        assert!(e.to_string().contains("segment-00000005.log"), "{e}");
        assert!(!segment_path(dir.path(), 5).exists());
    }

    #[test]
    fn oversized_watermarks_are_refused_not_written() {
        let mut marks = Watermarks::new();
        let long = "a".repeat(200);
        for i in 0..90_000u64 {
            marks.record(&format!("{long}{i}"), i);
        }
        let e = encode_watermarks(&marks).expect_err("too large");
        assert!(e.to_string().contains("record limit"), "{e}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        /// Random bytes never panic the reader, and every byte is either in a record or
        /// in a reported damaged range.
        #[test]
        fn random_bytes_are_accounted_for(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let scan = scan_bytes(&bytes);
            let in_records: u64 = scan.records.iter().map(|r| (HEADER + r.payload.len()) as u64).sum();
            let damaged: u64 = scan.damage.iter().map(|d| d.end - d.offset).sum();
            prop_assert_eq!(in_records + damaged, bytes.len() as u64);
        }

        /// Mutating one byte of a valid segment loses at most the records the byte
        /// touches, and names where.
        #[test]
        fn one_mutation_loses_at_most_two_records(
            n in 1usize..30, pos in any::<prop::sample::Index>(), xor in 1u8..=255,
        ) {
            let records: Vec<Vec<u8>> = (0..n).map(|i| vec![i as u8; 5 + i]).collect();
            let refs: Vec<&[u8]> = records.iter().map(Vec::as_slice).collect();
            let mut bytes = segment(&refs);
            let at = pos.index(bytes.len());
            bytes[at] ^= xor;
            let scan = scan_bytes(&bytes);
            prop_assert!(scan.records.len() + 1 >= n, "{} of {} records left", scan.records.len(), n + 1);
            prop_assert!(!scan.damage.is_empty());
            prop_assert!(scan.damage.iter().any(|d| d.offset as usize <= at && at < d.end as usize));
        }
    }
}
