//! Wire errors: what is wrong with a received message, naming the message and field, and
//! their mapping to gRPC status codes.

/// A message that cannot be accepted.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    /// Another schema version.
    #[error("{message}: schema version {got}, this peer speaks {expected}", expected = crate::SCHEMA_VERSION)]
    Schema {
        /// The message type.
        message: String,
        /// The version it carried.
        got: u32,
    },
    /// A field with an invalid value.
    #[error("{message}.{field}: {reason}")]
    Field {
        /// The message type.
        message: &'static str,
        /// The field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// Bytes that do not decode.
    #[error("{what}: {reason}")]
    Decode {
        /// What was being decoded.
        what: &'static str,
        /// Why it failed.
        reason: String,
    },
}

impl WireError {
    /// A field error.
    pub fn field(message: &'static str, field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Field { message, field: field.into(), reason: reason.into() }
    }
}

impl From<WireError> for tonic::Status {
    fn from(e: WireError) -> Self {
        match e {
            WireError::Schema { .. } => tonic::Status::failed_precondition(e.to_string()),
            _ => tonic::Status::invalid_argument(e.to_string()),
        }
    }
}

/// Result alias for this crate.
pub type Result<T, E = WireError> = std::result::Result<T, E>;
