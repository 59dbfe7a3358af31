//! Trajectory payloads: prost encoding then zstd compression, and the reverse with a
//! ceiling on the decompressed size (a small payload cannot expand into gigabytes).

use crate::trajectory::TrajectoryRecord;
use prost::Message;

use crate::error::{Result, WireError};
use crate::pb;

/// zstd level for trajectories (fast; trajectories are small and repetitive).
pub const ZSTD_LEVEL: i32 = 3;

/// Largest decompressed trajectory accepted.
pub const MAX_TRAJECTORY_BYTES: usize = 8 * 1024 * 1024;

/// Encodes and compresses a trajectory.
pub fn encode_trajectory(record: &TrajectoryRecord) -> Vec<u8> {
    let message = pb::Trajectory::from(record);
    compress(&message.encode_to_vec())
}

thread_local! {
    // One zstd context per thread, reused: creating one costs more than compressing or
    // decompressing a whole trajectory (it was most of a replay shard's recovery time).
    static COMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Compressor<'static>>> =
        const { std::cell::RefCell::new(None) };
    static DECOMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Decompressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

/// zstd-compresses bytes.
pub fn compress(raw: &[u8]) -> Vec<u8> {
    COMPRESSOR
        .with(|c| {
            let mut c = c.try_borrow_mut().ok()?;
            if c.is_none() {
                *c = zstd::bulk::Compressor::new(ZSTD_LEVEL).ok();
            }
            c.as_mut()?.compress(raw).ok()
        })
        // compressing into memory cannot fail for valid levels; a context that could not
        // be made falls back to a one-off one
        .unwrap_or_else(|| zstd::bulk::compress(raw, ZSTD_LEVEL).unwrap_or_else(|_| raw.to_vec()))
}

/// Decompresses at most `limit` bytes.
pub fn decompress(what: &'static str, bytes: &[u8], limit: usize) -> Result<Vec<u8>> {
    let reused = DECOMPRESSOR.with(|d| {
        let mut d = d.try_borrow_mut().ok()?;
        if d.is_none() {
            *d = zstd::bulk::Decompressor::new().ok();
        }
        // the frame states its size: allocate that, not the limit
        let capacity = match zstd::zstd_safe::get_frame_content_size(bytes) {
            Ok(Some(n)) if n as usize <= limit => n as usize,
            _ => limit,
        };
        Some(d.as_mut()?.decompress(bytes, capacity))
    });
    reused
        .unwrap_or_else(|| zstd::bulk::decompress(bytes, limit))
        .map_err(|e| WireError::Decode { what, reason: format!("zstd: {e} (limit {limit} bytes)") })
}

/// Decompresses and decodes the wire message, without domain validation.
pub fn decode_message(bytes: &[u8]) -> Result<pb::Trajectory> {
    let raw = decompress("trajectory", bytes, MAX_TRAJECTORY_BYTES)?;
    pb::Trajectory::decode(raw.as_slice())
        .map_err(|e| WireError::Decode { what: "trajectory", reason: format!("protobuf: {e}") })
}

/// Decompresses, decodes and validates a trajectory; also returns its uncompressed size.
pub fn decode_trajectory(bytes: &[u8]) -> Result<(TrajectoryRecord, usize)> {
    let raw = decompress("trajectory", bytes, MAX_TRAJECTORY_BYTES)?;
    let message = pb::Trajectory::decode(raw.as_slice())
        .map_err(|e| WireError::Decode { what: "trajectory", reason: format!("protobuf: {e}") })?;
    Ok((TrajectoryRecord::try_from(message)?, raw.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decompression_respects_the_limit_whatever_the_frame_claims() {
        let raw = vec![7u8; 10_000];
        let packed = compress(&raw);
        assert_eq!(decompress("t", &packed, 10_000).expect("fits"), raw);
        assert!(decompress("t", &packed, 9_999).is_err(), "a frame larger than the limit is refused");
        // a frame without a stated size (streamed) is bounded by the limit as well
        let streamed = {
            let mut e = zstd::stream::Encoder::new(Vec::new(), 3).expect("encoder");
            std::io::Write::write_all(&mut e, &raw).expect("write");
            e.finish().expect("finish")
        };
        assert_eq!(decompress("t", &streamed, 20_000).expect("fits"), raw);
        assert!(decompress("t", &streamed, 5_000).is_err());
        // the reused contexts give the same bytes call after call
        for i in 0..50u8 {
            let raw: Vec<u8> = (0..1000).map(|j| (j as u8).wrapping_mul(i)).collect();
            assert_eq!(decompress("t", &compress(&raw), 1000).expect("round trip"), raw);
        }
        assert!(decompress("t", b"not zstd", 100).is_err());
    }
}
