//! The weight protocol, in one place: a published version ([`WeightSnapshot`]: the
//! policy's variables as zstd-compressed safetensors with a CRC-32), its chunking under the
//! message limit ([`chunks`]), the actor side of the stream (reassembly with order, length
//! and checksum checks, [`Assembly`]; the subscription that keeps the newest version,
//! [`run_subscriber`]) and unpacking ([`unpack`], [`metadata`]). Turning variables into a
//! snapshot and back needs libtorch and lives with the policy
//! (`vlngpt_policy::weights`).

use std::sync::Arc;
use std::time::Duration;

use bytes::{Bytes, BytesMut};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use crate::error::WireError;
use crate::pb::learner_client::LearnerClient;
use crate::security::{AuthChannel, ClientSecurity};
use crate::{pb, MAX_MESSAGE_BYTES, SCHEMA_VERSION, WEIGHT_CHUNK_BYTES};

fn weights_error(message: impl Into<String>) -> WireError {
    WireError::Decode { what: "weights", reason: message.into() }
}

/// Largest decompressed snapshot accepted (the paper preset is about 0.5 GB in f32).
pub const MAX_SNAPSHOT_BYTES: usize = 2 << 30;

/// One published version of the weights.
#[derive(Debug, Clone)]
pub struct WeightSnapshot {
    /// Monotonic version (1, 2, ...).
    pub version: u64,
    /// Learner step it was taken at.
    pub step: u64,
    /// `float32` or `float16`.
    pub dtype: &'static str,
    /// zstd-compressed safetensors bytes.
    pub data: Bytes,
    /// CRC-32 of `data`.
    pub crc32: u32,
    /// Uncompressed size.
    pub raw_bytes: usize,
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

/// Checks and decompresses a snapshot; returns the safetensors bytes.
pub fn unpack(data: &[u8], crc32: u32) -> Result<Vec<u8>, WireError> {
    if crc32fast::hash(data) != crc32 {
        return Err(weights_error("checksum mismatch"));
    }
    zstd::bulk::decompress(data, MAX_SNAPSHOT_BYTES).map_err(|e| weights_error(format!("zstd: {e}")))
}

/// The metadata of unpacked snapshot bytes.
pub fn metadata(raw: &[u8]) -> Result<std::collections::HashMap<String, String>, WireError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(raw).map_err(|e| weights_error(e.to_string()))?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// A complete, checksummed weight version as received.
#[derive(Debug, Clone)]
pub struct ReceivedWeights {
    /// Its version.
    pub version: u64,
    /// zstd-compressed safetensors bytes.
    pub data: Bytes,
    /// Their CRC-32.
    pub crc32: u32,
    /// `float32` or `float16`, as every chunk said.
    pub dtype: String,
    /// Whether it was written into the recycled buffer of an earlier version (no fresh
    /// memory taken).
    pub recycled: bool,
}

/// The dtypes a snapshot may hold.
pub const DTYPES: [&str; 2] = ["float32", "float16"];

/// A lazily connected learner client.
pub fn learner_client(
    endpoint: &str,
    connect_timeout: Duration,
    security: &ClientSecurity,
) -> Result<LearnerClient<AuthChannel>, String> {
    let channel = crate::transport::channel(endpoint, connect_timeout, security).map_err(|e| format!("learner {e}"))?;
    Ok(LearnerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Reassembles the chunks of one version.
#[derive(Debug, Default)]
pub struct Assembly {
    version: u64,
    next: u32,
    buffer: BytesMut,
    dtype: String,
    /// CRC-32 of the chunks so far, computed as they arrive (while they are in cache).
    crc: crc32fast::Hasher,
    /// A finished version's buffer that nothing references any more, written over by the
    /// next version that fits in it: fresh pages cost a fault and a clearing each, which
    /// for hundreds of megabytes per version is a large part of receiving it.
    spare: Option<BytesMut>,
    /// Whether the version being assembled is written into a recycled buffer.
    recycled: bool,
}

impl Assembly {
    /// Offers the buffer of a version nobody holds any more for the next version to be
    /// written into (kept when `weights` is the only reference to its bytes).
    pub fn recycle(&mut self, weights: ReceivedWeights) {
        if let Ok(mut buffer) = weights.data.try_into_mut() {
            buffer.clear();
            self.spare = Some(buffer);
        }
    }

    /// What the next stream's assembly may write into: the spare, or else the buffer of a
    /// version this one left unfinished.
    pub fn into_spare(mut self) -> Option<BytesMut> {
        self.spare.take().or_else(|| Some(self.buffer).filter(|b| b.capacity() > 0))
    }

    /// An empty buffer for a version of `total` bytes and whether it is recycled: the
    /// spare, or the buffer of a version left unfinished, when it is large enough (the
    /// other is dropped). Fresh buffers get 1/16 headroom, so that a later version a little
    /// larger (compressed sizes vary) still fits.
    fn buffer_for(&mut self, total: usize) -> (BytesMut, bool) {
        let unfinished = std::mem::take(&mut self.buffer);
        match [self.spare.take(), Some(unfinished)].into_iter().flatten().find(|b| b.capacity() >= total) {
            Some(mut b) => {
                b.clear();
                (b, true)
            }
            None => (BytesMut::with_capacity(total + total / 16), false),
        }
    }

    /// Adds a chunk; returns a complete version when this was its last chunk, or says what
    /// is wrong with the chunk (naming `WeightChunk`).
    pub fn push(&mut self, c: pb::WeightChunk) -> std::result::Result<Option<ReceivedWeights>, String> {
        if c.schema_version != SCHEMA_VERSION {
            return Err(format!("WeightChunk: schema version {}", c.schema_version));
        }
        if c.total_bytes > MAX_SNAPSHOT_BYTES as u64 {
            return Err(format!(
                "WeightChunk: a {}-byte version exceeds the {}-byte limit",
                c.total_bytes, MAX_SNAPSHOT_BYTES
            ));
        }
        if !DTYPES.contains(&c.dtype.as_str()) {
            return Err(format!("WeightChunk: dtype '{}' (expected one of {DTYPES:?})", c.dtype));
        }
        if c.index > 0 && c.dtype != self.dtype {
            return Err(format!("WeightChunk: dtype {} after chunks of {}", c.dtype, self.dtype));
        }
        if c.index == 0 {
            let (buffer, recycled) = self.buffer_for(c.total_bytes as usize);
            *self = Assembly {
                version: c.version,
                next: 0,
                buffer,
                dtype: c.dtype.clone(),
                crc: crc32fast::Hasher::new(),
                spare: None,
                recycled,
            };
        }
        if c.version != self.version || c.index != self.next || c.count == 0 || c.index >= c.count {
            return Err(format!(
                "WeightChunk: got version {} chunk {}/{}, expected version {} chunk {}",
                c.version, c.index, c.count, self.version, self.next
            ));
        }
        self.buffer.extend_from_slice(&c.data);
        self.crc.update(&c.data);
        if self.buffer.len() as u64 > c.total_bytes {
            return Err(format!("WeightChunk: {} bytes for a {}-byte version", self.buffer.len(), c.total_bytes));
        }
        self.next += 1;
        if self.next < c.count {
            return Ok(None);
        }
        let data = std::mem::take(&mut self.buffer).freeze();
        let crc = std::mem::take(&mut self.crc).finalize();
        if data.len() as u64 != c.total_bytes || crc != c.crc32 {
            return Err(format!("WeightChunk: version {} failed its length or checksum check", c.version));
        }
        Ok(Some(ReceivedWeights {
            version: c.version,
            data,
            crc32: c.crc32,
            dtype: std::mem::take(&mut self.dtype),
            recycled: self.recycled,
        }))
    }
}

/// Subscribes to `endpoint` until `cancel`; complete versions are sent to `out`.
pub async fn run_subscriber(
    endpoint: String,
    actor_id: String,
    out: watch::Sender<Option<Arc<ReceivedWeights>>>,
    security: ClientSecurity,
    cancel: CancellationToken,
) -> Result<(), String> {
    let client = learner_client(&endpoint, Duration::from_secs(5), &security)?;
    let mut backoff = Duration::from_millis(100);
    let mut spare = None;
    loop {
        let have = out.borrow().as_ref().map_or(0, |w| w.version);
        let mut c = client.clone();
        let request =
            pb::SubscribeRequest { schema_version: SCHEMA_VERSION, actor_id: actor_id.clone(), have_version: have };
        let opened = tokio::select! {
            r = c.subscribe_weights(request) => r,
            _ = cancel.cancelled() => return Ok(()),
        };
        match opened {
            Ok(stream) => {
                let mut stream = stream.into_inner();
                let mut assembly = Assembly { spare: spare.take(), ..Assembly::default() };
                loop {
                    let next = tokio::select! {
                        m = stream.message() => m,
                        _ = cancel.cancelled() => return Ok(()),
                    };
                    match next {
                        Ok(Some(chunk)) => match assembly.push(chunk) {
                            Ok(Some(weights)) => {
                                backoff = Duration::from_millis(100);
                                tracing::debug!(
                                    version = weights.version,
                                    bytes = weights.data.len(),
                                    "weights received"
                                );
                                // the version before is written over by the next one
                                // once nobody (the actor loading it) holds it any more
                                if let Some(previous) = out.send_replace(Some(Arc::new(weights))) {
                                    if let Ok(previous) = Arc::try_unwrap(previous) {
                                        assembly.recycle(previous);
                                    }
                                }
                            }
                            Ok(None) => {}
                            Err(reason) => {
                                tracing::warn!(%endpoint, %reason, "bad weight stream; resubscribing");
                                break;
                            }
                        },
                        Ok(None) => break,
                        Err(status) => {
                            tracing::warn!(%endpoint, %status, "weight stream failed; resubscribing");
                            break;
                        }
                    }
                }
                spare = assembly.into_spare();
            }
            Err(status) => tracing::warn!(%endpoint, %status, "cannot subscribe to weights; retrying"),
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = cancel.cancelled() => return Ok(()),
        }
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(version: u64, index: u32, count: u32, data: &'static [u8], total: u64, crc: u32) -> pb::WeightChunk {
        pb::WeightChunk {
            schema_version: SCHEMA_VERSION,
            version,
            index,
            count,
            total_bytes: total,
            crc32: crc,
            dtype: "float32".into(),
            data: Bytes::from_static(data),
        }
    }

    #[test]
    fn chunks_reassemble_and_bad_sequences_are_refused() {
        let crc = crc32fast::hash(b"abcdef");
        let mut a = Assembly::default();
        assert!(a.push(chunk(2, 0, 2, b"abc", 6, crc)).expect("first").is_none());
        let w = a.push(chunk(2, 1, 2, b"def", 6, crc)).expect("second").expect("complete");
        assert_eq!((w.version, &w.data[..]), (2, &b"abcdef"[..]));
        let mut a = Assembly::default();
        a.push(chunk(3, 0, 2, b"abc", 6, crc)).expect("first");
        assert!(a.push(chunk(4, 1, 2, b"def", 6, crc)).is_err(), "a chunk of another version");
        let mut a = Assembly::default();
        a.push(chunk(3, 0, 2, b"abc", 6, crc)).expect("first");
        assert!(a.push(chunk(3, 1, 2, b"xyz", 6, crc)).is_err(), "checksum");
        let mut a = Assembly::default();
        assert!(a.push(chunk(5, 0, 1, b"a", u64::MAX, crc)).is_err(), "absurd size refused before allocating");
        let mut a = Assembly::default();
        let mut odd = chunk(6, 0, 2, b"abc", 6, crc);
        odd.dtype = "int8".into();
        assert!(a.push(odd).expect_err("dtype").contains("dtype"));
        let mut a = Assembly::default();
        a.push(chunk(7, 0, 2, b"abc", 6, crc)).expect("first");
        let mut half = chunk(7, 1, 2, b"def", 6, crc);
        half.dtype = "float16".into();
        assert!(a.push(half).expect_err("mixed").contains("dtype"));
    }

    #[test]
    fn a_recycled_buffer_is_written_over_by_the_next_version() {
        let (first, second) = (crc32fast::hash(b"abcdef"), crc32fast::hash(b"uvwxyz"));
        let mut a = Assembly::default();
        a.push(chunk(1, 0, 2, b"abc", 6, first)).expect("first");
        let w = a.push(chunk(1, 1, 2, b"def", 6, first)).expect("second").expect("complete");
        let old = w.data.as_ptr();
        a.recycle(w);
        a.push(chunk(2, 0, 2, b"uvw", 6, second)).expect("first");
        let w = a.push(chunk(2, 1, 2, b"xyz", 6, second)).expect("second").expect("complete");
        assert_eq!((w.version, &w.data[..]), (2, &b"uvwxyz"[..]));
        assert_eq!(w.data.as_ptr(), old, "the recycled buffer holds the new version");
        assert!(w.recycled);
        // a buffer still referenced elsewhere is not recycled
        let held = w.data.clone();
        a.recycle(w);
        a.push(chunk(3, 0, 1, b"abcdef", 6, first)).expect("whole");
        assert_eq!(&held[..], b"uvwxyz", "bytes someone holds are never written over");
        // a spare too small for the next version is not used
        let mut a = Assembly::default();
        let w = a.push(chunk(4, 0, 1, b"ab", 2, crc32fast::hash(b"ab"))).expect("one").expect("complete");
        a.recycle(w);
        let w = a.push(chunk(5, 0, 1, b"abcdef", 6, first)).expect("one").expect("complete");
        assert_eq!(&w.data[..], b"abcdef");
        assert!(!w.recycled, "a spare too small is not used");
        // a later version a little larger still fits in a recycled buffer (the headroom
        // survives freezing and thawing)
        let (small, large) = (vec![1u8; 32], vec![2u8; 34]);
        let mut a = Assembly::default();
        let mut c = chunk(8, 0, 1, b"", 32, crc32fast::hash(&small));
        c.data = Bytes::from(small);
        let w = a.push(c).expect("one").expect("complete");
        a.recycle(w);
        let mut c = chunk(9, 0, 1, b"", 34, crc32fast::hash(&large));
        c.data = Bytes::from(large.clone());
        let w = a.push(c).expect("one").expect("complete");
        assert_eq!((&w.data[..], w.recycled), (&large[..], true));
        // a version that starts over mid-way reuses the unfinished buffer, none of it stale
        let mut a = Assembly::default();
        a.push(chunk(6, 0, 2, b"abc", 6, first)).expect("first half");
        a.push(chunk(7, 0, 2, b"uvw", 6, second)).expect("a new version's first chunk");
        let w = a.push(chunk(7, 1, 2, b"xyz", 6, second)).expect("second").expect("complete");
        assert_eq!(&w.data[..], b"uvwxyz");
        assert!(w.recycled);
    }
}
