//! The simulator on hand-built scenes: candidate geometry, moves and the heading after a
//! move, the expert, the step limit, both reward functions, and the prediction record.

use std::f64::consts::PI;

use vlngpt_common::geometry::{view_elevation, view_heading, VIEW_STEP};
use vlngpt_common::reward::RewardKind;
use vlngpt_common::sim::{Action, EpisodeSim, SimConfig};
use vlngpt_tests::{assert_close, episode, scene};

/// v0 at the origin; v1 2 m north (+y), v2 2 m east (+x) and 1 m up, v3 2 m east of v2.
fn cross() -> std::sync::Arc<vlngpt_common::scene::Scene> {
    scene(&[[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [2.0, 0.0, 1.0], [4.0, 0.0, 1.0]], &[(0, 1), (0, 2), (2, 3)])
}

#[test]
fn candidates_carry_view_index_heading_elevation_and_distance() {
    let s = cross();
    let c = s.candidates_at(0);
    assert_eq!(c.len(), 2);
    let north = c.iter().find(|c| c.viewpoint == 1).expect("v1 is a candidate");
    assert_eq!(north.view_index, 12, "heading 0, level view");
    assert_close(north.heading, 0.0, 1e-12);
    assert_close(north.distance, 2.0, 1e-12);
    let east = c.iter().find(|c| c.viewpoint == 2).expect("v2 is a candidate");
    // heading 90 deg (step 3), elevation atan(1/2) = 26.6 deg (level 2).
    assert_eq!(east.view_index, 3 + 24);
    assert_close(east.heading, PI / 2.0, 1e-12);
    assert_close(east.elevation, (0.5f64).atan(), 1e-12);
    assert_close(east.distance, 5f64.sqrt(), 1e-12);
    // Relative to an agent facing east, v1 is 90 deg to the left.
    assert_close(north.relative_heading(PI / 2.0), -PI / 2.0, 1e-12);
}

#[test]
fn a_move_faces_the_candidate_view_and_records_the_trajectory() {
    let s = cross();
    let ep = episode(&s, "1_0", &[0, 2, 3], 0.2);
    let mut sim = EpisodeSim::new(ep, SimConfig::default());
    // start heading 0.2 rad snaps to 0 (nearest 30 deg step), elevation 0
    assert_eq!(sim.state().heading, 0.0);
    assert_eq!(sim.state().view_index(), 12);
    let index = sim.candidates().iter().position(|c| c.viewpoint == 2).expect("v2 reachable");
    let outcome = sim.step(Action::Move(index)).expect("valid move");
    assert!(!outcome.done);
    assert_eq!(sim.state().viewpoint, 2);
    assert_close(sim.state().heading, view_heading(27), 1e-12);
    assert_close(sim.state().elevation, view_elevation(27), 1e-12);
    assert_close(sim.state().elevation, VIEW_STEP, 1e-12);
    let prediction = sim.prediction();
    assert_eq!(prediction.trajectory.len(), 2);
    assert_eq!(prediction.trajectory[0].0, "v0");
    assert_eq!(prediction.trajectory[1].0, "v2");
}

#[test]
fn expert_follows_the_shortest_path_and_stops_at_the_goal() {
    let s = cross();
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &[1, 0, 2, 3], 0.0), SimConfig::default());
    let mut visited = vec![sim.state().viewpoint];
    while let Some(action) = sim.expert_action() {
        let done = sim.step(action).expect("expert actions are valid").done;
        visited.push(sim.state().viewpoint);
        if done {
            break;
        }
    }
    assert!(sim.stopped());
    assert_eq!(visited, vec![1, 0, 2, 3, 3]);
    let m = sim.metrics(Default::default()).expect("has a goal");
    assert_eq!(m.success, 1.0);
    assert_close(m.spl, 1.0, 1e-12);
}

#[test]
fn invalid_actions_are_errors_not_panics() {
    let s = cross();
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &[0, 2], 0.0), SimConfig::default());
    assert!(sim.step(Action::Move(7)).is_err());
    sim.step(Action::Stop).expect("stop is always valid");
    assert!(sim.step(Action::Stop).is_err(), "stepping a finished episode is an error");
}

#[test]
fn episodes_end_after_max_steps() {
    let s = cross();
    let config = SimConfig { max_steps: 3, reward: RewardKind::EnvDrop };
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &[0, 2, 3], 0.0), config);
    let mut dones = Vec::new();
    for _ in 0..3 {
        let back_and_forth =
            sim.candidates().iter().position(|c| c.viewpoint != sim.state().viewpoint).expect("has candidates");
        dones.push(sim.step(Action::Move(back_and_forth)).expect("valid").done);
    }
    assert_eq!(dones, vec![false, false, true]);
    assert!(!sim.stopped());
    assert_eq!(sim.actions_taken(), 3);
}

#[test]
fn envdrop_rewards_progress_and_stop() {
    let s = cross();
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &[1, 0, 2, 3], 0.0), SimConfig::default());
    let to = |sim: &EpisodeSim, v: u32| {
        Action::Move(sim.candidates().iter().position(|c| c.viewpoint == v).expect("neighbour"))
    };
    assert_eq!(sim.step(to(&sim, 0)).expect("move").reward, 1.0);
    assert_eq!(sim.step(to(&sim, 1)).expect("move").reward, -1.0);
    // stopping at v1, far from the goal
    assert_eq!(sim.step(Action::Stop).expect("stop").reward, -2.0);
}

#[test]
fn envdrop_stop_within_three_metres_is_rewarded() {
    let s = cross();
    // goal v2 is sqrt(5) = 2.24 m from v0: stopping at v0 succeeds
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &[1, 0, 2], 0.0), SimConfig::default());
    let to0 = Action::Move(sim.candidates().iter().position(|c| c.viewpoint == 0).expect("neighbour"));
    sim.step(to0).expect("move");
    assert_eq!(sim.step(Action::Stop).expect("stop").reward, 2.0);
}

#[test]
fn hamt_reward_adds_ndtw_shaping() {
    let s = cross();
    let config = SimConfig { reward: RewardKind::Hamt, ..SimConfig::default() };
    let reference = [0u32, 2, 3];
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &reference, 0.0), config);
    let paths = &s.paths;
    let ndtw = |p: &[u32]| vlngpt_common::metrics::ndtw(paths, p, &reference);
    let to = |sim: &EpisodeSim, v: u32| {
        Action::Move(sim.candidates().iter().position(|c| c.viewpoint == v).expect("neighbour"))
    };
    let r1 = sim.step(to(&sim, 2)).expect("move").reward;
    assert_close(f64::from(r1), 1.0 + ndtw(&[0, 2]) - ndtw(&[0]), 1e-6);
    let r2 = sim.step(to(&sim, 3)).expect("move").reward;
    assert_close(f64::from(r2), 1.0 + ndtw(&[0, 2, 3]) - ndtw(&[0, 2]), 1e-6);
    let r3 = sim.step(Action::Stop).expect("stop").reward;
    assert_close(f64::from(r3), 2.0 + 2.0 * ndtw(&[0, 2, 3]), 1e-6);
}

#[test]
fn hamt_reward_penalises_leaving_the_goal_when_close() {
    // v0 - v1 0.5 m apart; the goal is v1. Moving v1 -> v0 from 0 m away costs 2 * (1 - 0).
    let s = scene(&[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], &[(0, 1)]);
    let config = SimConfig { reward: RewardKind::Hamt, ..SimConfig::default() };
    let reference = [0u32, 1];
    let mut sim = EpisodeSim::new(episode(&s, "1_0", &reference, 0.0), config);
    sim.step(Action::Move(0)).expect("to v1");
    let r = sim.step(Action::Move(0)).expect("back to v0").reward;
    let ndtw = |p: &[u32]| vlngpt_common::metrics::ndtw(&s.paths, p, &reference);
    let expected = -1.0 + (ndtw(&[0, 1, 0]) - ndtw(&[0, 1])) - 2.0;
    assert_close(f64::from(r), expected, 1e-6);
}
