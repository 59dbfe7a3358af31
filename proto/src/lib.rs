//! `vlngpt-proto`: the gRPC services and messages of vlngpt (replay inserts and samples,
//! the learner's weight stream, health checks) and their validated domain types.
//!
//! Placeholder: the services are defined by the distributed-runtime work that follows the
//! foundation; until then this crate only fixes the schema version the protocol will
//! carry in every message.

/// Version of the wire schema that every message will carry.
pub const SCHEMA_VERSION: u32 = 1;
