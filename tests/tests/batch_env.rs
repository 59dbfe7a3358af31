//! The batched environment: deterministic given its seed and actions, every episode run
//! exactly once in `Once` order, and invariants that hold under arbitrary actions.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use vlngpt_common::batch_env::{BatchEnv, BatchEnvConfig, EpisodeOrder};
use vlngpt_common::dataset::NavData;
use vlngpt_common::embedded::{EmbeddedConfig, EmbeddedEnv};
use vlngpt_common::sim::{Action, SimConfig};

fn small_data() -> NavData {
    let config = EmbeddedConfig { train_houses: 3, unseen_houses: 1, feature_dim: 8, ..EmbeddedConfig::default() };
    NavData::from_embedded(&EmbeddedEnv::generate(&config).expect("generates")).expect("loads")
}

/// Runs `steps` random steps and returns every finished trajectory with its return.
fn rollout(data: &NavData, seed: u64, policy_seed: u64, steps: usize) -> Vec<(String, Vec<u32>, f32)> {
    let episodes = data.episodes("train").expect("train");
    let config =
        BatchEnvConfig { batch_size: 7, sim: SimConfig::default(), order: EpisodeOrder::Cycle, shuffle: true, seed };
    let mut env = BatchEnv::new(episodes, config).expect("env");
    let mut rng = Pcg64Mcg::seed_from_u64(policy_seed);
    let mut finished = Vec::new();
    let mut actions = vec![Action::Stop; env.batch_size()];
    for _ in 0..steps {
        for (i, slot) in env.slots().iter().enumerate() {
            let n = slot.as_ref().map_or(0, |s| s.candidates().len());
            let k = rng.random_range(0..=n);
            actions[i] = if k == n { Action::Stop } else { Action::Move(k) };
        }
        env.step(&actions, |_, sim| {
            finished.push((sim.episode().episode.instr_id.clone(), sim.visited().to_vec(), sim.total_reward()));
        })
        .expect("step");
    }
    finished
}

#[test]
fn same_seed_same_rollouts() {
    let data = small_data();
    let a = rollout(&data, 11, 5, 400);
    let b = rollout(&data, 11, 5, 400);
    assert!(a.len() > 100);
    assert_eq!(a, b);
    let c = rollout(&data, 12, 5, 400);
    assert_ne!(a, c, "a different episode-order seed changes the run");
}

#[test]
fn once_order_runs_every_episode_exactly_once() {
    let data = small_data();
    let episodes = data.episodes("val_unseen").expect("split");
    let n = episodes.len();
    let config =
        BatchEnvConfig { batch_size: 16, sim: SimConfig::default(), order: EpisodeOrder::Once, shuffle: true, seed: 3 };
    let mut env = BatchEnv::new(episodes, config).expect("env");
    let mut seen = std::collections::HashMap::new();
    let stop = vec![Action::Stop; 16];
    while !env.is_exhausted() {
        env.step(&stop, |_, sim| *seen.entry(sim.episode().episode.instr_id.clone()).or_insert(0) += 1).expect("step");
    }
    assert_eq!(seen.len(), n);
    assert!(seen.values().all(|&c| c == 1));
    assert_eq!(env.episodes_finished(), n as u64);
}

#[test]
fn wrong_number_of_actions_is_an_error() {
    let data = small_data();
    let mut env = BatchEnv::new(data.episodes("train").expect("train"), BatchEnvConfig::default()).expect("env");
    assert!(env.step(&[Action::Stop], |_, _| {}).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// Whatever the agent does, episodes end within max_steps actions, trajectories only
    /// follow graph edges, and the trajectory always starts at the episode's start.
    #[test]
    fn arbitrary_actions_keep_invariants(seed in any::<u64>(), choices in proptest::collection::vec(0usize..6, 1..200), max_steps in 1usize..20) {
        let data = small_data();
        let episodes = data.episodes("train").expect("train");
        let config = BatchEnvConfig { batch_size: 3, sim: SimConfig { max_steps, ..SimConfig::default() }, order: EpisodeOrder::Cycle, shuffle: true, seed };
        let mut env = BatchEnv::new(episodes, config).expect("env");
        let mut actions = vec![Action::Stop; 3];
        let mut violations = Vec::new();
        for c in choices {
            for (i, slot) in env.slots().iter().enumerate() {
                let n = slot.as_ref().map_or(0, |s| s.candidates().len());
                actions[i] = if c >= n { Action::Stop } else { Action::Move(c) };
            }
            env.step(&actions, |_, sim| {
                let visited = sim.visited();
                if visited[0] != sim.episode().start() { violations.push("wrong start"); }
                if sim.actions_taken() > max_steps { violations.push("too many actions"); }
                for w in visited.windows(2) {
                    if !sim.scene().graph.neighbours(w[0]).contains(&w[1]) { violations.push("non-edge move"); }
                }
            }).expect("valid actions");
        }
        prop_assert!(violations.is_empty(), "{:?}", violations);
    }
}
