//! Conversions between wire messages and domain types; every `TryFrom` validates what a
//! peer could get wrong and names the field.

use crate::trajectory::{EpisodeOutcome, RecordedStep, TrajectoryRecord};

use crate::error::{Result, WireError};
use crate::{check_schema, pb};

/// Most steps a trajectory may have.
pub const MAX_STEPS: usize = 1024;
/// Most candidates a step may have.
pub const MAX_CANDIDATES: usize = 64;
/// Longest id string (actor, scan, viewpoint, instruction).
pub const MAX_ID_LEN: usize = 256;

impl From<&TrajectoryRecord> for pb::Trajectory {
    fn from(r: &TrajectoryRecord) -> Self {
        pb::Trajectory {
            schema_version: crate::SCHEMA_VERSION,
            episode_id: r.episode_id,
            actor_id: r.actor_id.clone(),
            sequence: r.sequence,
            policy_version: r.policy_version,
            instr_id: r.instr_id.clone(),
            scan: r.scan.clone(),
            target_return: r.target_return,
            steps: r
                .steps
                .iter()
                .map(|s| pb::Step {
                    viewpoint: s.viewpoint.clone(),
                    heading: s.heading,
                    elevation: s.elevation,
                    candidates: s.candidates.clone(),
                    action: s.action,
                    reward: s.reward,
                    log_prob: s.log_prob,
                    entropy: s.entropy,
                })
                .collect(),
            outcome: Some(pb::Outcome {
                success: r.outcome.success,
                nav_error: r.outcome.nav_error,
                path_length: r.outcome.path_length,
                total_return: r.outcome.total_return,
                spl: r.outcome.spl,
            }),
            offline: r.offline,
        }
    }
}

/// A field's name, built only when a check fails (this runs for every step of every
/// trajectory received or recovered).
trait FieldName {
    fn name(&self) -> String;
}

impl FieldName for &str {
    fn name(&self) -> String {
        (*self).to_string()
    }
}

impl<F: Fn() -> String> FieldName for F {
    fn name(&self) -> String {
        self()
    }
}

fn id(field: impl FieldName, value: String, allow_empty: bool) -> Result<String> {
    if value.is_empty() && !allow_empty {
        return Err(WireError::field("Trajectory", field.name(), "must not be empty"));
    }
    if value.len() > MAX_ID_LEN {
        return Err(WireError::field(
            "Trajectory",
            field.name(),
            format!("{} bytes, at most {MAX_ID_LEN}", value.len()),
        ));
    }
    Ok(value)
}

fn finite(field: impl FieldName, value: f64) -> Result<f64> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(WireError::field("Trajectory", field.name(), format!("{value} is not finite")))
    }
}

fn unit(field: &str, value: f64) -> Result<f64> {
    if (0.0..=1.0).contains(&value) {
        Ok(value)
    } else {
        Err(WireError::field("Trajectory", field, format!("{value} is not in [0, 1]")))
    }
}

impl TryFrom<pb::Trajectory> for TrajectoryRecord {
    type Error = WireError;

    fn try_from(m: pb::Trajectory) -> Result<Self> {
        check_schema("Trajectory", m.schema_version)?;
        if m.steps.is_empty() || m.steps.len() > MAX_STEPS {
            return Err(WireError::field(
                "Trajectory",
                "steps",
                format!("{} steps, expected 1..={MAX_STEPS}", m.steps.len()),
            ));
        }
        let outcome = m.outcome.ok_or_else(|| WireError::field("Trajectory", "outcome", "missing"))?;
        let mut steps = Vec::with_capacity(m.steps.len());
        for (i, s) in m.steps.into_iter().enumerate() {
            if s.candidates.len() > MAX_CANDIDATES {
                return Err(WireError::field("Trajectory", format!("steps[{i}].candidates"), "too many candidates"));
            }
            if s.action as usize > s.candidates.len() {
                return Err(WireError::field(
                    "Trajectory",
                    format!("steps[{i}].action"),
                    format!("{} with {} candidates", s.action, s.candidates.len()),
                ));
            }
            for (field, v) in [("reward", s.reward), ("log_prob", s.log_prob), ("entropy", s.entropy)] {
                finite(|| format!("steps[{i}].{field}"), f64::from(v))?;
            }
            steps.push(RecordedStep {
                viewpoint: id(|| format!("steps[{i}].viewpoint"), s.viewpoint, false)?,
                heading: finite(|| format!("steps[{i}].heading"), s.heading)?,
                elevation: finite(|| format!("steps[{i}].elevation"), s.elevation)?,
                candidates: s
                    .candidates
                    .into_iter()
                    .enumerate()
                    .map(|(j, c)| id(|| format!("steps[{i}].candidates[{j}]"), c, false))
                    .collect::<Result<_>>()?,
                action: s.action,
                reward: s.reward,
                log_prob: s.log_prob,
                entropy: s.entropy,
            });
        }
        Ok(TrajectoryRecord {
            episode_id: m.episode_id,
            actor_id: id("actor_id", m.actor_id, false)?,
            sequence: m.sequence,
            policy_version: m.policy_version,
            instr_id: id("instr_id", m.instr_id, false)?,
            scan: id("scan", m.scan, false)?,
            target_return: finite("target_return", f64::from(m.target_return))? as f32,
            steps,
            outcome: EpisodeOutcome {
                success: outcome.success,
                nav_error: finite("outcome.nav_error", outcome.nav_error)?,
                path_length: finite("outcome.path_length", outcome.path_length)?,
                total_return: finite("outcome.total_return", f64::from(outcome.total_return))? as f32,
                spl: unit("outcome.spl", outcome.spl)?,
            },
            offline: m.offline,
        })
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::codec::{decode_trajectory, encode_trajectory};

    fn step() -> impl Strategy<Value = RecordedStep> {
        (
            "[a-f0-9]{4,32}",
            -7.0f64..7.0,
            -1.0f64..1.0,
            proptest::collection::vec("[a-f0-9]{4,32}", 0..8),
            any::<u32>(),
            -5.0f32..5.0,
            -10.0f32..0.0,
            0.0f32..3.0,
        )
            .prop_map(|(viewpoint, heading, elevation, candidates, action, reward, log_prob, entropy)| {
                let action = action % (candidates.len() as u32 + 1);
                RecordedStep { viewpoint, heading, elevation, candidates, action, reward, log_prob, entropy }
            })
    }

    fn record() -> impl Strategy<Value = TrajectoryRecord> {
        (any::<u64>(), "[a-z0-9-]{1,20}", any::<u64>(), any::<u64>(), proptest::collection::vec(step(), 1..20))
            .prop_map(|(episode_id, actor_id, sequence, policy_version, steps)| TrajectoryRecord {
                episode_id,
                actor_id,
                sequence,
                policy_version,
                instr_id: format!("{episode_id}_0"),
                scan: "scanA".into(),
                target_return: 3.5,
                outcome: EpisodeOutcome {
                    success: episode_id % 2 == 0,
                    nav_error: 1.5,
                    path_length: 9.0,
                    total_return: steps.iter().map(|s| s.reward).sum(),
                    spl: if episode_id % 2 == 0 { 0.5 } else { 0.0 },
                },
                offline: sequence % 3 == 0,
                steps,
            })
    }

    proptest! {
        #[test]
        fn codec_round_trips(r in record()) {
            let bytes = encode_trajectory(&r);
            let (back, raw) = decode_trajectory(&bytes).expect("decodes");
            prop_assert_eq!(back, r);
            prop_assert!(raw > 0);
        }

        #[test]
        fn corrupted_bytes_never_panic(r in record(), flip in any::<usize>(), cut in any::<usize>()) {
            let mut bytes = encode_trajectory(&r);
            let i = flip % bytes.len();
            bytes[i] ^= 0x5a;
            let _ = decode_trajectory(&bytes);
            let n = cut % bytes.len();
            let _ = decode_trajectory(&bytes[..n]);
        }
    }

    #[test]
    fn invalid_fields_are_named() {
        let mut m = pb::Trajectory {
            schema_version: crate::SCHEMA_VERSION,
            actor_id: "a".into(),
            instr_id: "1_0".into(),
            scan: "s".into(),
            steps: vec![pb::Step {
                viewpoint: "v".into(),
                action: 2,
                candidates: vec!["w".into()],
                ..Default::default()
            }],
            outcome: Some(pb::Outcome::default()),
            ..Default::default()
        };
        let e = TrajectoryRecord::try_from(m.clone()).expect_err("action out of range");
        assert!(e.to_string().contains("steps[0].action"), "{e}");
        m.steps[0].action = 1;
        m.steps[0].heading = f64::NAN;
        let e = TrajectoryRecord::try_from(m.clone()).expect_err("nan");
        assert!(e.to_string().contains("steps[0].heading"), "{e}");
        m.steps[0].heading = 0.0;
        m.schema_version = 9;
        let e = TrajectoryRecord::try_from(m.clone()).expect_err("schema");
        assert!(matches!(tonic::Status::from(e).code(), tonic::Code::FailedPrecondition));
        m.schema_version = crate::SCHEMA_VERSION;
        m.actor_id.clear();
        let e = TrajectoryRecord::try_from(m).expect_err("empty actor");
        assert!(e.to_string().contains("actor_id"), "{e}");
    }
}
