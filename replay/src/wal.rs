//! The shard's write-ahead log: append-only segment files `segment-<n>.log` in the shard's
//! directory. Each record is framed as
//!
//! ```text
//! magic "VLNR" (4 bytes) | kind (1) | payload length (u32 LE) | CRC-32 of kind+payload (u32 LE) | payload
//! ```
//!
//! Kinds: 1 = an item (the prost `InsertRequest` as accepted: actor id, sequence and the
//! compressed trajectory); 2 = the idempotency watermarks (JSON `{actor: highest
//! sequence}`), written first in every segment so deleting old segments never forgets
//! which inserts were already stored.
//!
//! Records are written (and synced, per [`SyncPolicy`]) before the insert is acknowledged.
//! Reading stops at the first bad frame; at open, a torn tail of the newest segment (a
//! crash in the middle of a write) is truncated away and reported with its offset.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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

/// What reading a segment found.
#[derive(Debug)]
pub struct SegmentScan {
    /// The valid records, in order.
    pub records: Vec<Record>,
    /// Bytes of valid frames.
    pub valid_bytes: u64,
    /// The file's size.
    pub file_bytes: u64,
    /// The first bad frame, if the file does not end cleanly: its offset and why.
    pub damage: Option<(u64, String)>,
}

/// Path of segment `n` in `dir`.
pub fn segment_path(dir: &Path, n: u64) -> PathBuf {
    dir.join(format!("segment-{n:08}.log"))
}

/// The segment numbers present in `dir`, ascending.
pub fn list_segments(dir: &Path) -> Result<Vec<u64>> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if let Some(n) = name.strip_prefix("segment-").and_then(|r| r.strip_suffix(".log")).and_then(|n| n.parse().ok())
        {
            out.push(n);
        }
    }
    out.sort_unstable();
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

/// Reads every valid record of a segment, stopping at the first bad frame.
pub fn scan_segment(path: &Path) -> Result<SegmentScan> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let file_bytes = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut reader = BufReader::new(file);
    let mut records = Vec::new();
    let mut offset = 0u64;
    let damage = loop {
        if offset == file_bytes {
            break None;
        }
        let mut header = [0u8; HEADER];
        if let Err(e) = reader.read_exact(&mut header) {
            break Some((offset, format!("truncated frame header ({e})")));
        }
        if &header[..4] != MAGIC {
            break Some((offset, "bad magic".to_string()));
        }
        let kind = match header[4] {
            1 => RecordKind::Item,
            2 => RecordKind::Watermarks,
            k => break Some((offset, format!("unknown record kind {k}"))),
        };
        let len = u32::from_le_bytes([header[5], header[6], header[7], header[8]]);
        let expected = u32::from_le_bytes([header[9], header[10], header[11], header[12]]);
        if len > MAX_RECORD_BYTES || offset + HEADER as u64 + u64::from(len) > file_bytes {
            break Some((offset, format!("record of {len} bytes runs past the end of the file")));
        }
        let mut payload = vec![0u8; len as usize];
        if let Err(e) = reader.read_exact(&mut payload) {
            break Some((offset, format!("truncated payload ({e})")));
        }
        let mut crc = crc32fast::Hasher::new();
        crc.update(&[kind as u8]);
        crc.update(&payload);
        if crc.finalize() != expected {
            break Some((offset, "checksum mismatch".to_string()));
        }
        records.push(Record { kind, payload, offset });
        offset += HEADER as u64 + u64::from(len);
    };
    Ok(SegmentScan { records, valid_bytes: offset, file_bytes, damage })
}

/// The idempotency watermarks: highest stored sequence per actor.
pub type Watermarks = BTreeMap<String, u64>;

/// Encodes watermarks as a record payload.
pub fn encode_watermarks(w: &Watermarks) -> Vec<u8> {
    serde_json::to_vec(w).unwrap_or_default()
}

/// Decodes a watermarks payload.
pub fn decode_watermarks(payload: &[u8]) -> std::result::Result<Watermarks, String> {
    serde_json::from_slice(payload).map_err(|e| e.to_string())
}

/// The append side of the log.
#[derive(Debug)]
pub struct SegmentWriter {
    dir: PathBuf,
    number: u64,
    file: BufWriter<File>,
    bytes: u64,
    segment_bytes: u64,
    sync: SyncPolicy,
    last_sync: Instant,
    dirty: bool,
}

impl SegmentWriter {
    /// Starts segment `number` in `dir`, writing the current watermarks first.
    pub fn create(dir: &Path, number: u64, segment_bytes: u64, sync: SyncPolicy, marks: &Watermarks) -> Result<Self> {
        let path = segment_path(dir, number);
        let file = OpenOptions::new().create_new(true).append(true).open(&path).map_err(|e| Error::io(&path, e))?;
        let mut writer = Self {
            dir: dir.to_path_buf(),
            number,
            file: BufWriter::new(file),
            bytes: 0,
            segment_bytes,
            sync,
            last_sync: Instant::now(),
            dirty: false,
        };
        writer.append(RecordKind::Watermarks, &encode_watermarks(marks))?;
        writer.commit()?;
        // make the new file's directory entry durable too
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(writer)
    }

    /// The segment number being written.
    pub fn number(&self) -> u64 {
        self.number
    }

    /// Bytes written to this segment.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Whether this segment has reached its size and a new one should start.
    pub fn is_full(&self) -> bool {
        self.bytes >= self.segment_bytes
    }

    /// Appends a record (buffered until [`SegmentWriter::commit`]).
    pub fn append(&mut self, kind: RecordKind, payload: &[u8]) -> Result<u64> {
        let framed = frame(kind, payload);
        let path = segment_path(&self.dir, self.number);
        self.file.write_all(&framed).map_err(|e| Error::io(&path, e))?;
        self.bytes += framed.len() as u64;
        self.dirty = true;
        Ok(framed.len() as u64)
    }

    /// Writes buffered records to the OS and syncs per the policy; after it returns the
    /// records are as durable as the policy promises.
    pub fn commit(&mut self) -> Result<()> {
        let path = segment_path(&self.dir, self.number);
        self.file.flush().map_err(|e| Error::io(&path, e))?;
        let due = match self.sync {
            SyncPolicy::Always => true,
            SyncPolicy::IntervalMs(ms) => self.last_sync.elapsed() >= Duration::from_millis(ms),
            SyncPolicy::Never => false,
        };
        if due && self.dirty {
            self.sync_now()?;
        }
        Ok(())
    }

    /// fsyncs the segment now.
    pub fn sync_now(&mut self) -> Result<()> {
        let path = segment_path(&self.dir, self.number);
        self.file.flush().map_err(|e| Error::io(&path, e))?;
        self.file.get_ref().sync_data().map_err(|e| Error::io(&path, e))?;
        self.last_sync = Instant::now();
        self.dirty = false;
        Ok(())
    }
}

/// Truncates a segment to its valid prefix.
pub fn truncate_segment(path: &Path, valid_bytes: u64) -> Result<()> {
    let file = OpenOptions::new().write(true).open(path).map_err(|e| Error::io(path, e))?;
    file.set_len(valid_bytes).map_err(|e| Error::io(path, e))?;
    file.sync_all().map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_a_torn_tail_is_reported_at_its_offset() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut marks = Watermarks::new();
        marks.insert("a".into(), 3);
        let mut w = SegmentWriter::create(dir.path(), 1, 1 << 20, SyncPolicy::Always, &marks).expect("create");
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
        assert_eq!(scan.records.len(), 3);
        assert_eq!(decode_watermarks(&scan.records[0].payload).expect("marks"), marks);
        assert_eq!(scan.records[2].payload, b"second");
        assert_eq!(scan.valid_bytes, good);
        let (offset, reason) = scan.damage.expect("damage found");
        assert_eq!(offset, good);
        assert!(reason.contains("truncated"), "{reason}");
        truncate_segment(&path, scan.valid_bytes).expect("truncate");
        assert!(scan_segment(&path).expect("rescan").damage.is_none());
        assert_eq!(list_segments(dir.path()).expect("list"), vec![1]);
    }

    #[test]
    fn a_flipped_byte_is_a_checksum_mismatch() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w =
            SegmentWriter::create(dir.path(), 7, 1 << 20, SyncPolicy::Never, &Watermarks::new()).expect("create");
        w.append(RecordKind::Item, b"payload-bytes").expect("append");
        w.commit().expect("commit");
        drop(w);
        let path = segment_path(dir.path(), 7);
        let mut bytes = std::fs::read(&path).expect("read");
        let last = bytes.len() - 3;
        bytes[last] ^= 1;
        std::fs::write(&path, bytes).expect("write");
        let scan = scan_segment(&path).expect("scan");
        assert_eq!(scan.records.len(), 1);
        assert!(scan.damage.expect("damage").1.contains("checksum"));
        assert_eq!("always".parse::<SyncPolicy>(), Ok(SyncPolicy::Always));
        assert_eq!("250ms".parse::<SyncPolicy>(), Ok(SyncPolicy::IntervalMs(250)));
        assert!("sometimes".parse::<SyncPolicy>().is_err());
    }
}
