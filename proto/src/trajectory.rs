//! Trajectory records: what an actor sends to replay for one finished episode and what
//! the learner trains on, as plain data (the wire form is [`crate::pb::Trajectory`], the
//! conversions are in [`crate::convert`]). Observations are references (scan, viewpoint,
//! heading and the candidate viewpoint ids); view features are looked up in the feature
//! store, never shipped. Every record carries the version of the policy that produced it.

/// One decision of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedStep {
    /// Viewpoint id where the agent stood.
    pub viewpoint: String,
    /// Heading (radians).
    pub heading: f64,
    /// Elevation (radians).
    pub elevation: f64,
    /// Navigable candidates (viewpoint ids, simulator order).
    pub candidates: Vec<String>,
    /// Action taken: 0 = STOP, i + 1 = candidate i.
    pub action: u32,
    /// Reward received.
    pub reward: f32,
    /// Behaviour log-probability of the action.
    pub log_prob: f32,
    /// Entropy of the behaviour distribution.
    pub entropy: f32,
}

/// How the episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeOutcome {
    /// Stopped within the success radius.
    pub success: bool,
    /// Distance to the goal at the end (metres).
    pub nav_error: f64,
    /// Path length (metres).
    pub path_length: f64,
    /// Sum of rewards.
    pub total_return: f32,
    /// Success weighted by path length (0 for a failure; see [`crate::returns`]).
    pub spl: f64,
}

impl EpisodeOutcome {
    /// The return every step of the episode is conditioned on (see [`crate::returns`]).
    pub fn conditioning_return(&self) -> f32 {
        crate::returns::episode_return(self.success, self.spl)
    }
}

/// Navigation error recorded for an episode whose end cannot reach its goal (or that has
/// none): finite, so it crosses the wire, and far beyond any success radius.
pub const UNREACHABLE_ERROR: f64 = 1e6;

/// A finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryRecord {
    /// Unique id (routing key of the replay shards).
    pub episode_id: u64,
    /// Producer.
    pub actor_id: String,
    /// Per-actor sequence number (idempotency key with `actor_id`).
    pub sequence: u64,
    /// Weight version that chose the actions.
    pub policy_version: u64,
    /// Instruction id.
    pub instr_id: String,
    /// Scan id.
    pub scan: String,
    /// Return-to-go conditioning the first step.
    pub target_return: f32,
    /// The steps.
    pub steps: Vec<RecordedStep>,
    /// The end.
    pub outcome: EpisodeOutcome,
    /// A demonstration from the offline dataset rather than policy data.
    pub offline: bool,
}

impl TrajectoryRecord {
    /// The return the policy is conditioned on, from the stored outcome (hindsight
    /// relabelling with what the episode achieved; see [`crate::returns`]).
    pub fn conditioning_return(&self) -> f32 {
        self.outcome.conditioning_return()
    }

    /// What identifies and summarises it without its steps.
    pub fn meta(&self) -> TrajectoryMeta {
        TrajectoryMeta {
            actor_id: self.actor_id.clone(),
            sequence: self.sequence,
            episode_id: self.episode_id,
            policy_version: self.policy_version,
            offline: self.offline,
            length: self.steps.len() as u32,
            total_return: self.outcome.total_return,
            success: self.outcome.success,
        }
    }

    /// Its id in replay (see [`TrajectoryMeta::key`]).
    pub fn key(&self) -> String {
        trajectory_key(&self.actor_id, self.sequence)
    }

    /// Bytes it takes in memory once decoded: the structs, and the text of every id they
    /// own. What replay's capacity and response limits count, since that is what a
    /// learner holds (a few kilobytes compressed can decode to megabytes).
    pub fn decoded_bytes(&self) -> usize {
        let string = std::mem::size_of::<String>();
        let steps: usize = self
            .steps
            .iter()
            .map(|s| {
                std::mem::size_of::<RecordedStep>()
                    + s.viewpoint.len()
                    + s.candidates.iter().map(|c| string + c.len()).sum::<usize>()
            })
            .sum();
        std::mem::size_of::<Self>() + self.actor_id.len() + self.instr_id.len() + self.scan.len() + steps
    }

    /// Returns-to-go of every step: the outcome return, held fixed.
    pub fn returns_to_go(&self) -> Vec<f32> {
        crate::returns::conditioning_returns(self.steps.len(), self.conditioning_return())
    }

    /// Returns-to-go of every step under a relabelling choice held fixed over the episode;
    /// `None` for one that is not ([`crate::returns::Relabel::held_fixed`]), which needs the
    /// goal ([`crate::returns::spl_to_go`]).
    pub fn relabelled_returns(&self, relabel: crate::returns::Relabel) -> Option<Vec<f32>> {
        relabel.held_fixed().then(|| {
            let value = relabel.episode_return(self.outcome.success, self.outcome.spl);
            crate::returns::conditioning_returns(self.steps.len(), value)
        })
    }
}

/// What identifies and summarises a trajectory without its steps: the fields a replay
/// shard keeps beside every stored (compressed) payload, and what inspection filters and
/// looks up by, so a live scan decodes only what it sends.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryMeta {
    /// Producer.
    pub actor_id: String,
    /// Its sequence number.
    pub sequence: u64,
    /// Episode id (routing key).
    pub episode_id: u64,
    /// Version of the policy that produced it.
    pub policy_version: u64,
    /// Demonstration, exempt from the lag bound.
    pub offline: bool,
    /// Steps.
    pub length: u32,
    /// Sum of rewards.
    pub total_return: f32,
    /// Success.
    pub success: bool,
}

impl TrajectoryMeta {
    /// Its id in replay: `<actor_id>:<sequence>`, unique per actor run.
    pub fn key(&self) -> String {
        trajectory_key(&self.actor_id, self.sequence)
    }

    /// Whether `id` names this trajectory: its key, or its episode id.
    pub fn is_named(&self, id: &str) -> bool {
        id.parse::<u64>().is_ok_and(|e| e == self.episode_id)
            || id.rsplit_once(':').is_some_and(|(actor, seq)| {
                actor == self.actor_id && seq.parse::<u64>().is_ok_and(|s| s == self.sequence)
            })
    }
}

/// A trajectory's id in replay: `<actor_id>:<sequence>`.
pub fn trajectory_key(actor_id: &str, sequence: u64) -> String {
    format!("{actor_id}:{sequence}")
}

/// The episode id of an actor's `sequence`-th trajectory (FNV-1a of both; stable across
/// retries, so a resent trajectory routes to the same shard).
pub fn episode_id(actor_id: &str, sequence: u64) -> u64 {
    let mut h = crate::fingerprint::Fnv1a::new();
    h.field(actor_id.as_bytes());
    h.field(&sequence.to_le_bytes());
    h.finish()
}
