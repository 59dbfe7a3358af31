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

/// zstd-compresses bytes.
pub fn compress(raw: &[u8]) -> Vec<u8> {
    // compressing into memory cannot fail for valid levels
    zstd::bulk::compress(raw, ZSTD_LEVEL).unwrap_or_else(|_| raw.to_vec())
}

/// Decompresses at most `limit` bytes.
pub fn decompress(what: &'static str, bytes: &[u8], limit: usize) -> Result<Vec<u8>> {
    zstd::bulk::decompress(bytes, limit)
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
