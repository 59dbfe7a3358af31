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
//! The online learner can relabel the actors' trajectories with success alone instead, or
//! with the SPL of what remains of the episode from each step ([`Relabel`]); the episode's
//! SPL is the default. Every choice conditions evaluation on a constant target.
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
    /// At every step, the SPL of the rest of the episode from where the agent stood
    /// ([`spl_to_go`]): the moves of a detour are conditioned below 1, and the shortest
    /// way to the goal it took afterwards at 1, the expert's target. It needs the goal's
    /// distance from every visited viewpoint, which only the trainer knows.
    SplToGo,
}

impl Relabel {
    /// The conditioning return of an episode with this outcome (for [`Self::SplToGo`],
    /// that of its first step: the episode's SPL).
    pub fn episode_return(self, success: bool, spl: f64) -> f32 {
        match self {
            Self::Spl | Self::SplToGo => episode_return(success, spl),
            Self::Success => f32::from(u8::from(success)),
        }
    }

    /// Whether every step of an episode is conditioned on the same value (false only for
    /// [`Self::SplToGo`]).
    pub fn held_fixed(self) -> bool {
        !matches!(self, Self::SplToGo)
    }

    /// Its name on the command line and in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Spl => "spl",
            Self::Success => "success",
            Self::SplToGo => "spl-to-go",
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
            "spl-to-go" => Ok(Self::SplToGo),
            other => Err(format!("unknown relabelling '{other}' (expected spl, success or spl-to-go)")),
        }
    }
}

/// Returns-to-go of the `len` steps of an episode whose outcome return is `value`: the same
/// value at every step (hindsight relabelling with the achieved outcome).
pub fn conditioning_returns(len: usize, value: f32) -> Vec<f32> {
    vec![value; len]
}

/// Returns-to-go under [`Relabel::SplToGo`]: at step `t`, the SPL of the rest of the
/// episode, `d_t / max(L_t, d_t)` for a success and 0 for a failure, where `d_t =
/// to_goal[t]` is the shortest distance from step `t`'s viewpoint to the goal and `L_t` the
/// length the agent walked from there to where it stopped (`moved[u]`: the length of step
/// `u`'s move, 0 for its stop). At the first step it is the episode's SPL; along a shortest
/// path to the goal it is 1 at every step; a step with nowhere left to go (`L_t = d_t = 0`)
/// is 1. Non-finite or negative distances give 0; the two slices must have one entry per
/// step (the shorter one's length is used).
pub fn spl_to_go(success: bool, to_goal: &[f64], moved: &[f64]) -> Vec<f32> {
    let len = to_goal.len().min(moved.len());
    let mut out = vec![0f32; len];
    if !success {
        return out;
    }
    let mut walked = 0.0;
    for t in (0..len).rev() {
        walked += moved[t];
        let d = to_goal[t];
        out[t] = if !(d.is_finite() && walked.is_finite()) || d < 0.0 || walked < 0.0 {
            0.0
        } else if walked.max(d) <= 0.0 {
            1.0
        } else {
            (d / walked.max(d)).clamp(0.0, 1.0) as f32
        };
    }
    out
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
        for r in [Relabel::Spl, Relabel::Success, Relabel::SplToGo] {
            assert_eq!(r.name().parse::<Relabel>(), Ok(r));
            assert_eq!(r.held_fixed(), r != Relabel::SplToGo);
        }
        assert!("best".parse::<Relabel>().is_err());
    }

    #[test]
    fn spl_to_go_is_the_spl_of_what_remains() {
        // start 4 m from the goal: one wrong 2 m move, back (2 m), then 4 m along the
        // shortest path, then stop at the goal
        let to_goal = [4.0, 6.0, 4.0, 0.0];
        let moved = [2.0, 2.0, 4.0, 0.0];
        let r = spl_to_go(true, &to_goal, &moved);
        assert_eq!(r, vec![0.5, 1.0, 1.0, 1.0]);
        // the first step's value is the episode's SPL
        assert_eq!(r[0], episode_return(true, 4.0 / 8.0));
        // a failure is 0 everywhere, a shortest path 1 everywhere
        assert_eq!(spl_to_go(false, &to_goal, &moved), vec![0.0; 4]);
        assert_eq!(spl_to_go(true, &[3.0, 1.0, 0.0], &[2.0, 1.0, 0.0]), vec![1.0; 3]);
        // stopping within the success radius but off the goal is 1 at the stop
        assert_eq!(spl_to_go(true, &[2.5], &[0.0]), vec![1.0]);
        // passing the goal and coming back: the move away from it is 0
        assert_eq!(spl_to_go(true, &[0.0, 1.0, 0.0], &[1.0, 1.0, 0.0]), vec![0.0, 1.0, 1.0]);
        assert_eq!(spl_to_go(true, &[f64::NAN, 1.0], &[1.0, 0.0]), vec![0.0, 1.0]);
        assert!(spl_to_go(true, &[], &[]).is_empty());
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
