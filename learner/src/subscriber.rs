//! The actor side of the weight stream: keeps a subscription to the learner open,
//! reassembles and checks each version's chunks, and hands complete versions over through
//! a watch channel (only the newest matters). Reconnects with backoff; HTTP/2 keepalives
//! detect a dead learner, so nothing waits forever.

use std::sync::Arc;
use std::time::Duration;

use bytes::{Bytes, BytesMut};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use vlngpt_proto::pb::learner_client::LearnerClient;
use vlngpt_proto::security::{AuthChannel, ClientSecurity};
use vlngpt_proto::{pb, MAX_MESSAGE_BYTES, SCHEMA_VERSION};

use crate::error::{Error, Result};

/// A complete, checksummed weight version as received.
#[derive(Debug, Clone)]
pub struct ReceivedWeights {
    /// Its version.
    pub version: u64,
    /// zstd-compressed safetensors bytes.
    pub data: Bytes,
    /// Their CRC-32.
    pub crc32: u32,
}

/// A lazily connected learner client.
pub fn learner_client(
    endpoint: &str,
    connect_timeout: Duration,
    security: &ClientSecurity,
) -> Result<LearnerClient<AuthChannel>> {
    let channel = vlngpt_proto::transport::channel(endpoint, connect_timeout, security)
        .map_err(|e| Error::Config(format!("learner {e}")))?;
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
}

impl Assembly {
    /// Adds a chunk; returns a complete version when this was its last chunk, or says what
    /// is wrong with the chunk (naming `WeightChunk`).
    pub fn push(&mut self, c: pb::WeightChunk) -> std::result::Result<Option<ReceivedWeights>, String> {
        if c.schema_version != SCHEMA_VERSION {
            return Err(format!("WeightChunk: schema version {}", c.schema_version));
        }
        if c.total_bytes > crate::weights::MAX_SNAPSHOT_BYTES as u64 {
            return Err(format!(
                "WeightChunk: a {}-byte version exceeds the {}-byte limit",
                c.total_bytes,
                crate::weights::MAX_SNAPSHOT_BYTES
            ));
        }
        if c.index == 0 {
            *self = Assembly { version: c.version, next: 0, buffer: BytesMut::with_capacity(c.total_bytes as usize) };
        }
        if c.version != self.version || c.index != self.next || c.count == 0 || c.index >= c.count {
            return Err(format!(
                "WeightChunk: got version {} chunk {}/{}, expected version {} chunk {}",
                c.version, c.index, c.count, self.version, self.next
            ));
        }
        self.buffer.extend_from_slice(&c.data);
        if self.buffer.len() as u64 > c.total_bytes {
            return Err(format!("WeightChunk: {} bytes for a {}-byte version", self.buffer.len(), c.total_bytes));
        }
        self.next += 1;
        if self.next < c.count {
            return Ok(None);
        }
        let data = std::mem::take(&mut self.buffer).freeze();
        if data.len() as u64 != c.total_bytes || crc32fast::hash(&data) != c.crc32 {
            return Err(format!("WeightChunk: version {} failed its length or checksum check", c.version));
        }
        Ok(Some(ReceivedWeights { version: c.version, data, crc32: c.crc32 }))
    }
}

/// Subscribes to `endpoint` until `cancel`; complete versions are sent to `out`.
pub async fn run_subscriber(
    endpoint: String,
    actor_id: String,
    out: watch::Sender<Option<Arc<ReceivedWeights>>>,
    security: ClientSecurity,
    cancel: CancellationToken,
) -> Result<()> {
    let client = learner_client(&endpoint, Duration::from_secs(5), &security)?;
    let mut backoff = Duration::from_millis(100);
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
                let mut assembly = Assembly::default();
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
                                out.send_replace(Some(Arc::new(weights)));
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
    }
}
