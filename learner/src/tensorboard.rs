//! TensorBoard scalars beside the JSONL logs: every record a run writes to
//! `metrics.jsonl` or `eval.jsonl` (pre-training, the online learner, evaluations, and so
//! local mode) is mirrored as scalars into `<run>/tb/events.out.tfevents.*`, so
//! `tensorboard --logdir runs` shows loss, SAP accuracy, entropy, λ, policy lag, success
//! rates with their confidence bounds and throughput while a run goes on.
//!
//! The files are TFRecord streams of `tensorflow.Event` protobufs (length, masked CRC-32C
//! of the length, the event, its masked CRC-32C), written here with the handful of
//! protobuf fields scalars need; [`read_scalars`] reads them back.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use prost::Message;

use crate::error::{Error, Result};

/// Folder of a run directory holding the event files.
pub const TB_DIR: &str = "tb";

const CASTAGNOLI: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

fn masked_crc(data: &[u8]) -> u32 {
    let c = CASTAGNOLI.checksum(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// `tensorflow.Event`, the fields scalars use (`file_version` and `summary` are members
/// of the `what` oneof, encoded the same as optional fields).
#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with a `simple_value`.
#[derive(Clone, PartialEq, Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// One event file.
#[derive(Debug)]
pub struct EventWriter {
    file: std::fs::File,
    path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Starts a new event file in `dir` (created if needed), named as TensorBoard's own
    /// writers name theirs.
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.to_path_buf(), source })?;
        let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
        let host = if host.is_empty() { "localhost".to_string() } else { host };
        let path = dir.join(format!("events.out.tfevents.{:010}.{host}.{}", now() as u64, std::process::id()));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|source| Error::Io { path: path.clone(), source })?;
        let mut w = Self { file, path };
        w.write(&Event { wall_time: now(), step: 0, file_version: Some("brain.Event:2".into()), summary: None })?;
        Ok(w)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, event: &Event) -> Result<()> {
        let data = event.encode_to_vec();
        let len = (data.len() as u64).to_le_bytes();
        let mut record = Vec::with_capacity(data.len() + 16);
        record.extend_from_slice(&len);
        record.extend_from_slice(&masked_crc(&len).to_le_bytes());
        record.extend_from_slice(&data);
        record.extend_from_slice(&masked_crc(&data).to_le_bytes());
        self.file.write_all(&record).map_err(|source| Error::Io { path: self.path.clone(), source })
    }

    /// Writes scalars at `step`.
    pub fn scalars(&mut self, step: i64, values: &[(String, f64)]) -> Result<()> {
        let value =
            values.iter().map(|(tag, v)| SummaryValue { tag: tag.clone(), simple_value: Some(*v as f32) }).collect();
        self.write(&Event { wall_time: now(), step, file_version: None, summary: Some(Summary { value }) })
    }
}

/// The finite numbers of a JSON record as `(prefix/key/..., value)`, nested objects
/// joined with `/` (booleans as 0 or 1; strings, arrays and nulls skipped).
pub fn flatten(prefix: &str, value: &serde_json::Value) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    fn walk(path: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
        match v {
            serde_json::Value::Number(n) => {
                if let Some(x) = n.as_f64().filter(|x| x.is_finite()) {
                    out.push((path.to_string(), x));
                }
            }
            serde_json::Value::Bool(b) => out.push((path.to_string(), f64::from(u8::from(*b)))),
            serde_json::Value::Object(m) => {
                for (k, v) in m {
                    walk(&format!("{path}/{k}"), v, out);
                }
            }
            _ => {}
        }
    }
    walk(prefix, value, &mut out);
    out
}

static WRITERS: Mutex<Option<HashMap<PathBuf, EventWriter>>> = Mutex::new(None);

/// Mirrors a JSONL record of `run_dir` as scalars under `section` (its `step` field is
/// the step). Opens the run's event file on first use. Failures are logged, never fatal:
/// TensorBoard is a view, the JSONL files are the record.
pub fn mirror(run_dir: &Path, section: &str, value: &serde_json::Value) {
    let step = value.get("step").and_then(serde_json::Value::as_i64).unwrap_or(0);
    let scalars: Vec<(String, f64)> =
        flatten(section, value).into_iter().filter(|(k, _)| !k.ends_with("/step")).collect();
    if scalars.is_empty() {
        return;
    }
    let Ok(mut guard) = WRITERS.lock() else { return };
    let writers = guard.get_or_insert_with(HashMap::new);
    let key = run_dir.to_path_buf();
    if !writers.contains_key(&key) {
        match EventWriter::create(&run_dir.join(TB_DIR)) {
            Ok(w) => {
                writers.insert(key.clone(), w);
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot write TensorBoard events");
                return;
            }
        }
    }
    if let Some(w) = writers.get_mut(&key) {
        if let Err(e) = w.scalars(step, &scalars) {
            tracing::warn!(error = %e, "cannot write TensorBoard events");
        }
    }
}

/// Every scalar of an event file: (step, tag, value), checking each record's CRCs.
pub fn read_scalars(path: &Path) -> Result<Vec<(i64, String, f32)>> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    let bad = |what: String| Error::Io { path: path.to_path_buf(), source: std::io::Error::other(what) };
    let mut out = Vec::new();
    let mut r = bytes.as_slice();
    while !r.is_empty() {
        let mut len = [0u8; 8];
        let mut crc = [0u8; 4];
        r.read_exact(&mut len).map_err(|e| bad(format!("record length: {e}")))?;
        r.read_exact(&mut crc).map_err(|e| bad(format!("length checksum: {e}")))?;
        if u32::from_le_bytes(crc) != masked_crc(&len) {
            return Err(bad("length checksum mismatch".into()));
        }
        let n = u64::from_le_bytes(len) as usize;
        if n > r.len() {
            return Err(bad(format!("a {n}-byte record in {} remaining bytes", r.len())));
        }
        let (data, rest) = r.split_at(n);
        r = rest;
        r.read_exact(&mut crc).map_err(|e| bad(format!("record checksum: {e}")))?;
        if u32::from_le_bytes(crc) != masked_crc(data) {
            return Err(bad("record checksum mismatch".into()));
        }
        let event = Event::decode(data).map_err(|e| bad(format!("event: {e}")))?;
        for v in event.summary.map(|s| s.value).unwrap_or_default() {
            if let Some(x) = v.simple_value {
                out.push((event.step, v.tag, x));
            }
        }
    }
    Ok(out)
}

/// The event files of a run directory, oldest first.
pub fn event_files(run_dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(run_dir.join(TB_DIR))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("events.out.tfevents.")))
        .collect();
    files.sort();
    files
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_round_trip_and_damage_is_detected() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = EventWriter::create(dir.path()).expect("create");
        w.scalars(3, &[("pretrain/loss".into(), 1.5), ("pretrain/lr".into(), 0.001)]).expect("write");
        w.scalars(4, &flatten("eval/val_unseen", &serde_json::json!({"sr": 0.61, "ci": {"low": 0.59}, "name": "x"})))
            .expect("write");
        let got = read_scalars(w.path()).expect("read");
        assert_eq!(got.len(), 4);
        assert_eq!(got[0], (3, "pretrain/loss".to_string(), 1.5));
        assert!(got.iter().any(|(s, t, v)| *s == 4 && t == "eval/val_unseen/ci/low" && (*v - 0.59).abs() < 1e-6));
        let mut bytes = std::fs::read(w.path()).expect("bytes");
        let last = bytes.len() - 6;
        bytes[last] ^= 0x40;
        std::fs::write(w.path(), &bytes).expect("write back");
        assert!(read_scalars(w.path()).is_err(), "a flipped bit fails the checksum");
    }

    #[test]
    fn the_masked_crc_matches_tensorflow() {
        // CRC-32C of "123456789" is 0xE3069283 (the standard check value)
        assert_eq!(CASTAGNOLI.checksum(b"123456789"), 0xE306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xE306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8));
    }
}
