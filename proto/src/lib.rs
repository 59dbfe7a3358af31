//! `vlngpt-proto`: the gRPC services and messages of vlngpt (replay inserts and samples,
//! the learner's weight stream; health checks use the standard `grpc.health.v1`) and the
//! validated conversions between wire messages and domain types.
//!
//! The generated code stays in OUT_DIR and is re-exported as [`pb`]. Every message carries
//! [`SCHEMA_VERSION`]; [`check_schema`] rejects other versions. Trajectories travel as
//! zstd-compressed prost bytes ([`codec`]); decoding validates every field ([`convert`]).

pub mod codec;
pub mod convert;
pub mod error;
pub mod fingerprint;
pub mod grpc_codec;
pub mod requests;
pub mod returns;
pub mod security;
pub mod telemetry;
pub mod trajectory;
pub mod transport;
pub mod weights;

pub use error::{Result, WireError};

/// The generated messages, clients and servers.
#[allow(missing_docs, clippy::all, clippy::unwrap_used)]
pub mod pb {
    tonic::include_proto!("vlngpt.v1");
}

/// Version of the wire schema that every message carries. Version 2: `Outcome.spl`, the
/// return every step is conditioned on; a version-1 trajectory would decode with SPL 0 and
/// be relabelled as a failure, so version-1 peers and replay logs are refused.
pub const SCHEMA_VERSION: u32 = 2;

/// Largest gRPC message either side accepts (and the ceiling for weight chunks).
pub const MAX_MESSAGE_BYTES: usize = 4 * 1024 * 1024;

/// Size of one weight-stream chunk (well under [`MAX_MESSAGE_BYTES`]).
pub const WEIGHT_CHUNK_BYTES: usize = 1024 * 1024;

/// Rejects a message of another schema version; `what` names the message.
pub fn check_schema(what: &str, version: u32) -> Result<()> {
    if version == SCHEMA_VERSION {
        Ok(())
    } else {
        Err(WireError::Schema { message: what.to_string(), got: version })
    }
}
