//! The return a VLN-GPT policy is conditioned on: **the episode's outcome, held fixed for
//! the whole episode**.
//!
//! A Decision Transformer is conditioned on a return-to-go `R_t`. The classic convention
//! decrements it by the reward received after each step, but R2R rewards are computed from
//! the distance to the goal, so a policy fed those decrements at test time is told whether
//! its last move brought it closer to the goal: it can learn to stop on the reward signal
//! instead of on the instruction, and it cannot run on a split without goals (R2R test).
//!
//! Here the conditioning value of every step of an episode is one number known only at the
//! end: the episode's SPL (success weighted by path length, in `[0, 1]`: 0 for a failure,
//! 1 for a success along the shortest path). Consequences:
//! - at decision time the policy's inputs are the instruction, its observations, its own
//!   past actions and a constant target: nothing that depends on the goal;
//! - pre-training, exploration and evaluation feed the return the same way (constant);
//! - hindsight relabelling stays meaningful: a stored trajectory is relabelled with the
//!   outcome it actually achieved, so failed or wandering episodes teach what *not*
//!   reaching the goal looks like and the policy conditioned on a high target imitates
//!   the successful ones (return-conditioned behaviour cloning, as ODT's relabelling);
//! - evaluation conditions on the best outcome seen in the training data (1 for expert
//!   demonstrations), exploration on the same target unless configured otherwise: an SPL
//!   cannot exceed 1, so ODT's "twice the evaluation target" has no meaning here.
//!
//! The online learner can relabel the actors' trajectories with success alone instead
//! ([`Relabel`]); the SPL is the default.
//!
//! The per-step rewards of [`crate::reward`] are still recorded with every trajectory for
//! statistics and training-side analysis; they never reach the policy's inputs.

/// The conditioning return of an episode with this outcome (its SPL when successful).
pub fn episode_return(success: bool, spl: f64) -> f32 {
    if success && spl.is_finite() {
        spl.clamp(0.0, 1.0) as f32
    } else {
        0.0
    }
}

/// What a stored trajectory is relabelled with in hindsight before the learner trains on it.
///
/// Expert demonstrations are shortest-path successes, so both give them 1: the choice only
/// matters for the actors' (and noisy teachers') trajectories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Relabel {
    /// The episode's SPL ([`episode_return`]): a success by a detour is conditioned below 1.
    #[default]
    Spl,
    /// 1 for any success, 0 for a failure: a success by a detour (a recovery from a wrong
    /// move) is conditioned on the same target as the expert's.
    Success,
}

impl Relabel {
    /// The conditioning return of an episode with this outcome.
    pub fn episode_return(self, success: bool, spl: f64) -> f32 {
        match self {
            Self::Spl => episode_return(success, spl),
            Self::Success => f32::from(u8::from(success)),
        }
    }

    /// Its name on the command line and in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Spl => "spl",
            Self::Success => "success",
        }
    }
}

impl std::fmt::Display for Relabel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Relabel {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "spl" => Ok(Self::Spl),
            "success" => Ok(Self::Success),
            other => Err(format!("unknown relabelling '{other}' (expected spl or success)")),
        }
    }
}

/// Returns-to-go of the `len` steps of an episode whose outcome return is `value`: the same
/// value at every step (hindsight relabelling with the achieved outcome).
pub fn conditioning_returns(len: usize, value: f32) -> Vec<f32> {
    vec![value; len]
}

/// The evaluation target chosen from data: the `q`-quantile (0..=1) of the returns of the
/// training trajectories (the maximum for `q = 1`); 1 when there are none.
pub fn target_from_data(returns: &[f32], q: f64) -> f32 {
    if returns.is_empty() {
        return 1.0;
    }
    let mut sorted: Vec<f32> = returns.iter().copied().filter(|r| r.is_finite()).collect();
    if sorted.is_empty() {
        return 1.0;
    }
    sorted.sort_by(f32::total_cmp);
    let i = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    sorted[i]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failure_is_zero_success_is_its_spl() {
        assert_eq!(episode_return(false, 0.8), 0.0);
        assert_eq!(episode_return(true, 0.8), 0.8);
        assert_eq!(episode_return(true, 1.5), 1.0);
        assert_eq!(episode_return(true, f64::NAN), 0.0);
    }

    #[test]
    fn success_relabelling_ignores_the_path_length() {
        assert_eq!(Relabel::Success.episode_return(true, 0.4), 1.0);
        assert_eq!(Relabel::Success.episode_return(false, 0.0), 0.0);
        assert_eq!(Relabel::Spl.episode_return(true, 0.4), 0.4);
        for r in [Relabel::Spl, Relabel::Success] {
            assert_eq!(r.name().parse::<Relabel>(), Ok(r));
        }
        assert!("best".parse::<Relabel>().is_err());
    }

    #[test]
    fn returns_are_held_fixed() {
        assert_eq!(conditioning_returns(3, 0.5), vec![0.5, 0.5, 0.5]);
        assert!(conditioning_returns(0, 1.0).is_empty());
    }

    #[test]
    fn target_is_a_quantile_of_the_data() {
        assert_eq!(target_from_data(&[0.0, 0.2, 1.0, 0.9], 1.0), 1.0);
        assert_eq!(target_from_data(&[0.0, 0.2, 1.0, 0.9], 0.0), 0.0);
        assert_eq!(target_from_data(&[], 0.9), 1.0);
    }
}
