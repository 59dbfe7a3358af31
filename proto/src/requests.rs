//! The requests of the services as validated domain types: every message a peer sends is
//! converted with `TryFrom` at the edge, which checks the schema version and every field a
//! peer could get wrong and names it ([`crate::WireError`], mapped to `INVALID_ARGUMENT`
//! or `FAILED_PRECONDITION`). Handlers only ever see these.

use crate::convert::MAX_ID_LEN;
use crate::error::{Result, WireError};
use crate::{check_schema, pb};

/// Most items one sample request may ask for.
pub const MAX_SAMPLE_BATCH: u32 = 4096;

fn actor_id(message: &'static str, id: &str) -> Result<String> {
    if id.is_empty() || id.len() > MAX_ID_LEN {
        return Err(WireError::field(message, "actor_id", format!("{} bytes, expected 1..={MAX_ID_LEN}", id.len())));
    }
    Ok(id.to_string())
}

/// A validated `SampleRequest`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleQuery {
    /// Items wanted (1..=[`MAX_SAMPLE_BATCH`]).
    pub batch_size: u32,
    /// The selector (`Unspecified` means uniform).
    pub sampler: pb::Sampler,
    /// The requester's current version.
    pub current_version: u64,
    /// Largest lag accepted (`None`: unbounded).
    pub max_policy_lag: Option<u64>,
    /// How long the request may wait for data, in milliseconds.
    pub wait_ms: u32,
}

impl TryFrom<&pb::SampleRequest> for SampleQuery {
    type Error = WireError;

    fn try_from(r: &pb::SampleRequest) -> Result<Self> {
        check_schema("SampleRequest", r.schema_version)?;
        if r.batch_size == 0 || r.batch_size > MAX_SAMPLE_BATCH {
            return Err(WireError::field(
                "SampleRequest",
                "batch_size",
                format!("{} (expected 1..={MAX_SAMPLE_BATCH})", r.batch_size),
            ));
        }
        let sampler = pb::Sampler::try_from(r.sampler)
            .map_err(|_| WireError::field("SampleRequest", "sampler", format!("unknown value {}", r.sampler)))?;
        Ok(Self {
            batch_size: r.batch_size,
            sampler,
            current_version: r.current_version,
            max_policy_lag: r.max_policy_lag,
            wait_ms: r.wait_ms,
        })
    }
}

/// A validated `ActorStats` report.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorReport {
    /// The actor's wire id.
    pub actor_id: String,
    /// Weight version it acts with.
    pub policy_version: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Environment steps.
    pub env_steps: u64,
    /// Share of successful episodes, in [0, 1].
    pub success_rate: f64,
    /// Mean conditioning return of its episodes.
    pub mean_return: f64,
    /// Environment steps per second.
    pub steps_per_second: f64,
    /// Trajectories waiting for replay.
    pub buffered: u64,
}

impl TryFrom<&pb::ActorStats> for ActorReport {
    type Error = WireError;

    fn try_from(s: &pb::ActorStats) -> Result<Self> {
        check_schema("ActorStats", s.schema_version)?;
        let actor_id = actor_id("ActorStats", &s.actor_id)?;
        for (field, v) in
            [("success_rate", s.success_rate), ("mean_return", s.mean_return), ("steps_per_second", s.steps_per_second)]
        {
            if !v.is_finite() {
                return Err(WireError::field("ActorStats", field, format!("{v} is not finite")));
            }
        }
        if !(0.0..=1.0).contains(&s.success_rate) {
            return Err(WireError::field("ActorStats", "success_rate", format!("{} is not in [0, 1]", s.success_rate)));
        }
        if s.steps_per_second < 0.0 {
            return Err(WireError::field("ActorStats", "steps_per_second", "negative"));
        }
        Ok(Self {
            actor_id,
            policy_version: s.policy_version,
            episodes: s.episodes,
            env_steps: s.env_steps,
            success_rate: s.success_rate,
            mean_return: s.mean_return,
            steps_per_second: s.steps_per_second,
            buffered: s.buffered,
        })
    }
}

/// A validated `SubscribeRequest`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Subscription {
    /// Who subscribes (logged and counted by the learner).
    pub actor_id: String,
    /// The version it already holds (0: none).
    pub have_version: u64,
}

impl TryFrom<&pb::SubscribeRequest> for Subscription {
    type Error = WireError;

    fn try_from(r: &pb::SubscribeRequest) -> Result<Self> {
        check_schema("SubscribeRequest", r.schema_version)?;
        Ok(Self { actor_id: actor_id("SubscribeRequest", &r.actor_id)?, have_version: r.have_version })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SCHEMA_VERSION;

    #[test]
    fn every_field_a_peer_gets_wrong_is_named() {
        let ok = pb::SampleRequest { schema_version: SCHEMA_VERSION, batch_size: 8, ..Default::default() };
        assert_eq!(SampleQuery::try_from(&ok).expect("valid").sampler, pb::Sampler::Unspecified);
        let e = SampleQuery::try_from(&pb::SampleRequest { batch_size: 0, ..ok }).expect_err("zero");
        assert!(e.to_string().contains("SampleRequest.batch_size"), "{e}");
        let e = SampleQuery::try_from(&pb::SampleRequest { sampler: 42, ..ok }).expect_err("sampler");
        assert!(e.to_string().contains("SampleRequest.sampler"), "{e}");
        let e = SampleQuery::try_from(&pb::SampleRequest { schema_version: 1, ..ok }).expect_err("schema");
        assert_eq!(tonic::Status::from(e).code(), tonic::Code::FailedPrecondition);

        let stats = pb::ActorStats { schema_version: SCHEMA_VERSION, actor_id: "a@1".into(), ..Default::default() };
        assert!(ActorReport::try_from(&stats).is_ok());
        let e = ActorReport::try_from(&pb::ActorStats { success_rate: 1.5, ..stats.clone() }).expect_err("rate");
        assert!(e.to_string().contains("ActorStats.success_rate"), "{e}");
        let e = ActorReport::try_from(&pb::ActorStats { mean_return: f64::NAN, ..stats.clone() }).expect_err("nan");
        assert!(e.to_string().contains("ActorStats.mean_return"), "{e}");
        let e = ActorReport::try_from(&pb::ActorStats { actor_id: String::new(), ..stats }).expect_err("id");
        assert!(e.to_string().contains("ActorStats.actor_id"), "{e}");

        let sub = pb::SubscribeRequest { schema_version: SCHEMA_VERSION, actor_id: "x".repeat(300), have_version: 3 };
        let e = Subscription::try_from(&sub).expect_err("long id");
        assert!(e.to_string().contains("SubscribeRequest.actor_id"), "{e}");
    }
}
