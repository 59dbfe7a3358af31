//! The policy never sees the goal at decision time. A pre-trained checkpoint is rolled out
//! greedily on val_unseen twice: on the split as it is, and on a copy whose every goal is
//! moved to the viewpoint of its house farthest from the original goal (same starts,
//! headings and instructions). Every trajectory must be identical, while the scores (which
//! may use the goal) change. Sampled exploration with a fixed seed is checked the same way.

use std::sync::Arc;

use tch::{Device, Kind, Tensor};
use vlngpt_common::metrics::Summary;
use vlngpt_common::r2r::NavEpisode;
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_policy::config::Preset;
use vlngpt_policy::model::VlnGpt;
use vlngpt_policy::observation::{collate, Window};
use vlngpt_policy::rollout::{rollout, rollout_ensemble, RolloutConfig};
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;
use vlngpt_tests::{embed_all, small_embedded};

/// The same episode with its goal moved as far as the house allows (the reference path
/// becomes the shortest path from the start to the new goal).
fn moved_goal(e: &Arc<NavEpisode>) -> Arc<NavEpisode> {
    let scene = &e.scene;
    let goal = e.goal().expect("validation episodes have goals");
    let far = (0..scene.graph.len() as u32)
        .filter(|&n| n != e.start() && scene.paths.distance(e.start(), n).is_finite())
        .max_by(|&a, &b| scene.paths.distance(goal, a).total_cmp(&scene.paths.distance(goal, b)))
        .expect("a house has more than one viewpoint");
    let path = scene.paths.path(e.start(), far).expect("reachable");
    let mut episode = e.episode.clone();
    episode.path = path.iter().map(|&n| scene.graph.id(n).to_string()).collect();
    Arc::new(NavEpisode::new(episode, scene.clone(), path))
}

/// libtorch's global generator is shared by the threads the tests run on: every test here
/// that seeds it (building a trainer does) or draws from it holds this for its whole run, so
/// a sampled rollout's draws are not reseeded from another test midway.
fn torch_generator() -> std::sync::MutexGuard<'static, ()> {
    static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    GENERATOR.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A tiny policy pre-trained for 150 steps with `seed`.
fn pretrained(
    data: &vlngpt_common::dataset::NavData,
    texts: &std::collections::HashMap<String, Vec<f32>>,
    encoder: &HashEncoder,
    seed: u64,
) -> Pretrainer {
    let mut config = PretrainConfig::for_preset(Preset::Tiny).with_iterations(150);
    config.batch_size = 32;
    config.eval_every = 0;
    config.seed = seed;
    let mut run = Pretrainer::new(
        data,
        texts.clone(),
        &encoder.identity(),
        config,
        vlngpt_common::sim::SimConfig::default(),
        Device::Cpu,
    )
    .expect("run");
    let dir = tempfile::tempdir().expect("tempdir");
    run.run(dir.path(), false).expect("trains");
    run
}

/// Every episode with its goal moved ([`moved_goal`]); checks that nearly all moved far.
fn moved_goals(episodes: &[Arc<NavEpisode>]) -> Vec<Arc<NavEpisode>> {
    let moved: Vec<Arc<NavEpisode>> = episodes.iter().map(moved_goal).collect();
    let far: usize = episodes
        .iter()
        .zip(&moved)
        .filter(|(a, b)| a.scene.paths.distance(a.goal().expect("goal"), b.goal().expect("goal")) > 3.0)
        .count();
    assert!(far * 10 >= episodes.len() * 9, "only {far} of {} goals moved beyond 3 m", episodes.len());
    moved
}

#[test]
fn trajectories_do_not_depend_on_the_goal() {
    let _generator = torch_generator();
    let data = small_embedded(6, 2, 32);
    let encoder = HashEncoder::new(64);
    let texts = embed_all(&data, &encoder);
    let run = pretrained(&data, &texts, &encoder, 0);
    let episodes = data.episodes("val_unseen").expect("episodes");
    let moved = moved_goals(&episodes);
    let features = data.features.clone().expect("features");
    for greedy in [true, false] {
        let roll = |eps: &[Arc<NavEpisode>]| {
            let config = RolloutConfig {
                batch_size: 16,
                target_return: run.target_return,
                greedy,
                sim: run.sim,
                zero_text: false,
                progress: false,
            };
            // sampling draws from libtorch's global generator: the same seed for both
            tch::manual_seed(11);
            tch::no_grad(|| rollout(run.model(), eps, &texts, &features, &config, Device::Cpu)).expect("rollout")
        };
        let original = roll(&episodes);
        let blind = roll(&moved);
        assert_eq!(original.predictions.len(), episodes.len());
        let differing =
            original.predictions.iter().zip(&blind.predictions).filter(|(a, b)| a.trajectory != b.trajectory).count();
        assert_eq!(
            differing,
            0,
            "greedy={greedy}: {differing} of {} trajectories changed with the goal",
            episodes.len()
        );
        // the scores do use the goal: moving it changes them
        let (a, b) = (Summary::from_episodes(&original.metrics), Summary::from_episodes(&blind.metrics));
        assert!((a.ne - b.ne).abs() > 1.0, "greedy={greedy}: NE {:.2} vs {:.2}", a.ne, b.ne);
        eprintln!("greedy={greedy}: {} identical trajectories; NE {:.2} -> {:.2}", episodes.len(), a.ne, b.ne);
    }
}

/// An ensemble of two policies (the mean of their action probabilities) is as goal-blind as
/// each of them, an ensemble of one policy with itself acts as that policy does, and
/// policies that take other inputs are refused, naming the setting.
#[test]
fn an_ensemble_is_goal_blind_and_averages_its_members() {
    let _generator = torch_generator();
    let data = small_embedded(6, 2, 32);
    let encoder = HashEncoder::new(64);
    let texts = embed_all(&data, &encoder);
    let (a, b) = (pretrained(&data, &texts, &encoder, 0), pretrained(&data, &texts, &encoder, 1));
    let episodes = data.episodes("val_unseen").expect("episodes");
    let moved = moved_goals(&episodes);
    let features = data.features.clone().expect("features");
    let config = RolloutConfig {
        batch_size: 16,
        target_return: a.target_return,
        greedy: true,
        sim: a.sim,
        zero_text: false,
        progress: false,
    };
    let roll = |models: &[&VlnGpt], eps: &[Arc<NavEpisode>]| {
        tch::no_grad(|| rollout_ensemble(models, eps, &texts, &features, &config, Device::Cpu)).expect("rollout")
    };
    let both = [a.model(), b.model()];
    let (original, blind) = (roll(&both, &episodes), roll(&both, &moved));
    let differing =
        original.predictions.iter().zip(&blind.predictions).filter(|(x, y)| x.trajectory != y.trajectory).count();
    assert_eq!(differing, 0, "{differing} of {} ensemble trajectories changed with the goal", episodes.len());
    // the members disagree somewhere, and at every step of the ensemble's trajectories the
    // probability of the action taken is the mean of the members' (each recomputed by a full
    // forward over the trajectory so far)
    let alone = |m: &VlnGpt| roll(&[m], &episodes);
    let (only_a, only_b) = (alone(a.model()), alone(b.model()));
    let disagree =
        only_a.predictions.iter().zip(&only_b.predictions).filter(|(x, y)| x.trajectory != y.trajectory).count();
    assert!(disagree > 0, "two seeds' policies act alike on every episode");
    let (mut checked, mut apart_from_a) = (0, 0f64);
    for trajectory in original.trajectories.iter().take(24) {
        let returns = vec![config.target_return; trajectory.steps.len()];
        let window = Window {
            text: &texts[&trajectory.episode.episode.instr_id],
            scene: &trajectory.episode.scene,
            scan: &trajectory.episode.episode.scan,
            steps: &trajectory.steps,
            returns: &returns,
            first_timestep: 0,
        };
        let batch = collate(&[window], &features, a.model().config(), Device::Cpu).expect("collate");
        let taken = Tensor::from_slice(&trajectory.steps.iter().map(|s| s.action).collect::<Vec<i64>>());
        let member = |m: &VlnGpt| {
            let logits = tch::no_grad(|| m.forward(&batch, false)).select(0, 0);
            let log_probs = logits.log_softmax(-1, Kind::Float).gather(-1, &taken.unsqueeze(-1), false);
            Vec::<f32>::try_from(log_probs.view([-1])).expect("floats")
        };
        let (pa, pb) = (member(a.model()), member(b.model()));
        for (step, behaviour) in trajectory.behaviour.iter().enumerate() {
            let mean = ((pa[step].exp() + pb[step].exp()) / 2.0).ln();
            assert!(
                (behaviour.log_prob - mean).abs() < 1e-4,
                "step {step}: the ensemble's log-probability {} is not that of the members' mean {mean}",
                behaviour.log_prob
            );
            apart_from_a = apart_from_a.max(f64::from((behaviour.log_prob - pa[step]).abs()));
            checked += 1;
        }
    }
    assert!(checked > 24 && apart_from_a > 1e-3, "{checked} steps; the ensemble differs from a by {apart_from_a}");
    // one policy twice: the mean of equal probabilities is that probability
    let twice = roll(&[a.model(), a.model()], &episodes);
    for (x, y) in twice.trajectories.iter().zip(&only_a.trajectories) {
        assert_eq!(x.steps, y.steps);
        for (p, q) in x.behaviour.iter().zip(&y.behaviour) {
            assert!((p.log_prob - q.log_prob).abs() < 1e-5, "log-probabilities {} and {}", p.log_prob, q.log_prob);
        }
    }
    // a policy fed other angle features cannot share the members' inputs
    let mut other = a.model().config().clone();
    other.angle_repeat += 1;
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let odd = VlnGpt::new(&vs.root(), &other);
    let err = rollout_ensemble(&[a.model(), &odd], &episodes, &texts, &features, &config, Device::Cpu)
        .expect_err("other inputs are refused");
    assert!(err.to_string().contains("angle_repeat"), "{err}");
}

/// Noisy-teacher rollouts (pre-training data covering the returns exploration produces):
/// without noise they are the expert's trajectories, with noise they fail more often, and
/// every step of every trajectory is conditioned on the outcome it achieved.
#[test]
fn noisy_teacher_rollouts_carry_their_own_outcomes() {
    use rand::SeedableRng;
    use vlngpt_common::sim::SimConfig;
    use vlngpt_policy::observation::{expert_trajectory, noisy_expert_trajectory};
    let data = small_embedded(4, 1, 16);
    let episodes = data.episodes("train").expect("train");
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
    let mut failures = 0;
    for e in episodes.iter().take(200) {
        let clean = noisy_expert_trajectory(e, SimConfig::default(), 0.0, &mut rng).expect("rollout");
        let expert = expert_trajectory(e, SimConfig::default()).expect("expert");
        assert_eq!(clean.steps, expert.steps);
        assert_eq!(clean.conditioning_return(), 1.0, "the expert's outcome is a shortest-path success");
        let noisy = noisy_expert_trajectory(e, SimConfig::default(), 0.5, &mut rng).expect("rollout");
        let r = noisy.conditioning_return();
        assert!((0.0..=1.0).contains(&r));
        assert!(noisy.returns_to_go().iter().all(|&x| x == r), "held fixed over the episode");
        failures += usize::from(r == 0.0);
    }
    assert!(failures > 20, "half-random teachers fail sometimes ({failures} of 200)");
}

/// `spl-to-go` relabelling of noisy-teacher rollouts: the expert's trajectory is 1 at every
/// step, a rollout's first step carries its SPL, and every step from the last random move
/// on (where the teacher alone leads to the goal) is conditioned on 1, the evaluation target.
#[test]
fn spl_to_go_puts_the_teachers_way_back_at_the_target() {
    use rand::SeedableRng;
    use vlngpt_common::returns::Relabel;
    use vlngpt_common::sim::SimConfig;
    use vlngpt_policy::observation::{action_of_index, expert_trajectory, noisy_expert_trajectory};
    let data = small_embedded(4, 1, 16);
    let episodes = data.episodes("train").expect("train");
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
    let (mut recovered, mut checked) = (0, 0);
    for e in episodes.iter().take(200) {
        let expert = expert_trajectory(e, SimConfig::default()).expect("expert");
        assert!(expert.relabelled_returns(Relabel::SplToGo).iter().all(|&r| (r - 1.0).abs() < 1e-5));
        let noisy = noisy_expert_trajectory(e, SimConfig::default(), 0.3, &mut rng).expect("rollout");
        let to_go = noisy.relabelled_returns(Relabel::SplToGo);
        let fixed = noisy.relabelled_returns(Relabel::Spl);
        assert_eq!(to_go.len(), noisy.steps.len());
        assert!((to_go[0] - fixed[0]).abs() < 1e-5, "the first step carries the episode's SPL");
        let outcome = noisy.outcome();
        if !outcome.success {
            assert!(to_go.iter().all(|&r| r == 0.0));
            continue;
        }
        // a teacher's action: a move along a shortest path to the goal (any of them, when
        // several are as short), or the stop that ended this successful episode
        let goal = e.goal().expect("goal");
        let paths = &e.scene.paths;
        let teacher = |s: &vlngpt_policy::observation::StepRecord| match action_of_index(s.action) {
            vlngpt_common::sim::Action::Stop => true,
            vlngpt_common::sim::Action::Move(i) => {
                let next = e.scene.candidates_at(s.viewpoint)[i].viewpoint;
                let via = paths.distance(s.viewpoint, next) + paths.distance(next, goal);
                s.viewpoint != goal && (via - paths.distance(s.viewpoint, goal)).abs() < 1e-9
            }
        };
        let last_random = noisy.steps.iter().rposition(|s| !teacher(s));
        let from = last_random.map_or(0, |t| t + 1);
        assert!(to_go[from..].iter().all(|&r| (r - 1.0).abs() < 1e-5), "{to_go:?}");
        checked += 1;
        if let Some(t) = last_random {
            recovered += 1;
            assert!(to_go[t] < 1.0 - 1e-5, "the random move is conditioned below the target: {to_go:?}");
        }
    }
    assert!(recovered > 10 && checked > 20, "{recovered} recoveries among {checked} successes");
}

/// DART-style labels of noisy-teacher rollouts: at every visited state the label is the
/// shortest-path teacher's action there (STOP on the goal, else a move along a shortest
/// path), whatever the rollout then did; the rollout itself is the noisy one.
#[test]
fn noisy_rollouts_carry_the_teachers_action_at_every_state() {
    use rand::SeedableRng;
    use vlngpt_common::sim::{Action, SimConfig};
    use vlngpt_policy::observation::{action_of_index, noisy_expert_rollout, noisy_expert_trajectory};
    let data = small_embedded(4, 1, 16);
    let episodes = data.episodes("train").expect("train");
    let (mut differ, mut steps) = (0, 0);
    for (i, e) in episodes.iter().take(200).enumerate() {
        let (noisy, labels) =
            noisy_expert_rollout(e, SimConfig::default(), 0.3, &mut rand_pcg::Pcg64Mcg::seed_from_u64(i as u64))
                .expect("rollout");
        let same =
            noisy_expert_trajectory(e, SimConfig::default(), 0.3, &mut rand_pcg::Pcg64Mcg::seed_from_u64(i as u64))
                .expect("rollout");
        assert_eq!(noisy.steps, same.steps, "the labels do not change the rollout");
        assert_eq!(labels.len(), noisy.steps.len());
        let goal = e.goal().expect("goal");
        let paths = &e.scene.paths;
        for (s, &label) in noisy.steps.iter().zip(&labels) {
            match action_of_index(label) {
                Action::Stop => assert_eq!(s.viewpoint, goal, "the teacher stops only on the goal"),
                Action::Move(m) => {
                    let next = e.scene.candidates_at(s.viewpoint)[m].viewpoint;
                    let via = paths.distance(s.viewpoint, next) + paths.distance(next, goal);
                    assert!(s.viewpoint != goal && (via - paths.distance(s.viewpoint, goal)).abs() < 1e-9);
                }
            }
            differ += usize::from(label != s.action);
            steps += 1;
        }
    }
    assert!(differ > 20 && differ < steps / 2, "{differ} of {steps} steps took another action than the teacher's");
}

/// Pre-training batches with DART labels: where a window comes from a noisy rollout the
/// label is the teacher's action (a valid choice, not always the one taken); from a
/// noiseless rollout they are the actions taken, step for step. Taken-action settings of the rollouts'
/// returns are refused with teacher labels, naming both settings.
#[test]
fn teacher_labelled_noisy_windows_train_on_the_teachers_actions() {
    let _generator = torch_generator();
    use vlngpt_learner::pretrain::PerturbedLabels;
    let data = small_embedded(3, 1, 16);
    let encoder = HashEncoder::new(16);
    let texts = embed_all(&data, &encoder);
    let trainer = |edit: &dyn Fn(&mut PretrainConfig)| {
        let mut config = PretrainConfig::for_preset(Preset::Tiny);
        config.batch_size = 16;
        edit(&mut config);
        Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, Default::default(), Device::Cpu)
    };
    // without noise the teacher's actions are the ones taken: the labels must be the
    // actions exactly, also for windows that start inside a rollout
    let mut clean = trainer(&|c| {
        c.perturbed_fraction = 1.0;
        c.perturb_noise = 0.0;
        c.perturbed_labels = PerturbedLabels::Teacher;
        c.windows = vlngpt_learner::pretrain::WindowStart::Uniform;
    })
    .expect("trainer");
    let mut inside = 0;
    for _ in 0..4 {
        let (batch, labels) = clean.sample_labelled_batch().expect("batch");
        // windows whose first real step is not the rollout's first
        let first = batch.timesteps.masked_fill(&batch.step_mask.logical_not(), i64::MAX).min_dim(1, false).0;
        inside += first.gt(0).sum(tch::Kind::Int64).int64_value(&[]);
        assert!(labels.equal(&batch.actions), "teacher labels of a noiseless rollout are its actions");
    }
    assert!(inside > 0, "some windows start inside their rollout");

    let mut dart = trainer(&|c| {
        c.perturbed_fraction = 1.0;
        c.perturb_noise = 0.5;
        c.perturbed_labels = PerturbedLabels::Teacher;
    })
    .expect("trainer");
    let mut differ = 0;
    for _ in 0..4 {
        let (batch, labels) = dart.sample_labelled_batch().expect("batch");
        let valid = batch.cand_mask.gather(-1, &labels.unsqueeze(-1), false).squeeze_dim(-1);
        let real = batch.step_mask.to_kind(tch::Kind::Bool);
        assert!(valid.logical_or(&real.logical_not()).all().int64_value(&[]) == 1, "every label is a valid choice");
        differ += (labels.ne_tensor(&batch.actions).logical_and(&real)).sum(tch::Kind::Int64).int64_value(&[]);
        assert!(batch.returns.masked_select(&real).eq(1.0).all().int64_value(&[]) == 1, "the expert's return");
    }
    assert!(differ > 0, "some labels are the teacher's, not the random action taken");
    assert!(dart.train_step().expect("step").is_finite());

    let refused = trainer(&|c| {
        c.perturbed_fraction = 0.3;
        c.perturbed_labels = PerturbedLabels::Teacher;
        c.perturbed_relabel = vlngpt_common::returns::Relabel::SplToGo;
    })
    .expect_err("refused");
    let message = refused.to_string();
    assert!(message.contains("perturbed_relabel") && message.contains("perturbed_labels"), "{message}");
}

/// A batch that goes through the model in parts of similar window length gives the loss
/// and the update of the whole batch at once (the same windows: the same generator), with
/// the parts weighted by their steps; a wrong weighting (a plain mean of the parts' means)
/// would give another loss, as the windows' lengths differ.
#[test]
fn length_groups_give_the_whole_batchs_loss_and_update() {
    let _generator = torch_generator();
    use vlngpt_learner::pretrain::PerturbedLabels;
    let data = small_embedded(3, 1, 16);
    let encoder = HashEncoder::new(16);
    let texts = embed_all(&data, &encoder);
    let trainer = |groups: usize| {
        let mut config = PretrainConfig::for_preset(Preset::Tiny);
        config.batch_size = 24;
        config.dropout = Some(0.0);
        config.perturbed_fraction = 0.5;
        config.perturb_noise = 0.5;
        config.perturbed_labels = PerturbedLabels::Teacher;
        config.windows = vlngpt_learner::pretrain::WindowStart::Uniform;
        config.length_groups = groups;
        Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, Default::default(), Device::Cpu)
            .expect("trainer")
    };
    let mut whole = trainer(1);
    let mut parts = trainer(4);
    // the same starting weights, whatever another test did to libtorch's global generator
    tch::no_grad(|| {
        parts.var_store().variables().iter().for_each(|(name, v)| {
            v.shallow_clone().copy_(&whole.var_store().variables()[name]);
        })
    });
    let before: Vec<(String, tch::Tensor)> =
        whole.var_store().variables().into_iter().map(|(n, v)| (n, v.detach().copy())).collect();
    for step in 0..3 {
        let (a, b) = (whole.train_step().expect("step"), parts.train_step().expect("step"));
        assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "step {step}: loss {a} whole, {b} in parts");
    }
    // Adam turns a gradient that is zero up to rounding (a bias shared by every logit)
    // into a full step of either sign, so the updates are compared as a whole
    let (whole_vars, parts_vars) = (whole.var_store().variables(), parts.var_store().variables());
    let (mut moved, mut apart) = (0.0, 0.0);
    for (name, v0) in &before {
        moved += (&whole_vars[name] - v0).square().sum(tch::Kind::Double).double_value(&[]);
        apart += (&parts_vars[name] - &whole_vars[name]).square().sum(tch::Kind::Double).double_value(&[]);
    }
    let (moved, apart) = (moved.sqrt(), apart.sqrt());
    assert!(moved > 0.0 && apart < 0.01 * moved, "updates {moved} apart by {apart}");
    let refused = PretrainConfig { length_groups: 0, ..PretrainConfig::for_preset(Preset::Tiny) };
    let refused = Pretrainer::new(&data, texts, &encoder.identity(), refused, Default::default(), Device::Cpu)
        .expect_err("refused");
    assert!(refused.to_string().contains("length_groups"), "{refused}");
}

/// Several noisy-teacher rollouts per train episode: each drawn with its own noise, in
/// episode order; none is refused.
#[test]
fn several_noisy_rollouts_per_episode_differ() {
    let _generator = torch_generator();
    let data = small_embedded(3, 1, 16);
    let encoder = HashEncoder::new(16);
    let texts = embed_all(&data, &encoder);
    let trainer = |rollouts: usize| {
        let mut config = PretrainConfig::for_preset(Preset::Tiny);
        config.perturbed_fraction = 0.3;
        config.perturb_noise = 0.5;
        config.perturbed_rollouts = rollouts;
        Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, Default::default(), Device::Cpu)
    };
    let one = trainer(1).expect("trainer");
    let three = trainer(3).expect("trainer");
    let episodes = one.noisy_rollouts().count();
    let rollouts: Vec<_> = three.noisy_rollouts().collect();
    assert_eq!(rollouts.len(), 3 * episodes);
    let mut distinct = 0;
    for (i, group) in rollouts.chunks(3).enumerate() {
        let ids: Vec<_> = group.iter().map(|t| t.episode.episode.instr_id.clone()).collect();
        assert!(ids.iter().all(|id| *id == ids[0]), "episode {i}: rollouts of different episodes {ids:?}");
        let paths: Vec<Vec<i64>> = group.iter().map(|t| t.steps.iter().map(|s| s.action).collect()).collect();
        distinct += usize::from(paths[0] != paths[1] || paths[1] != paths[2]);
    }
    assert!(distinct > episodes / 2, "only {distinct} of {episodes} episodes' rollouts differ");
    // the same generator from the same seed: the first rollout is drawn as with one per episode
    let (a, b) = (one.noisy_rollouts().next().expect("a rollout"), three.noisy_rollouts().next().expect("a rollout"));
    assert!(a.steps.iter().map(|s| s.action).eq(b.steps.iter().map(|s| s.action)), "the first rollout differs");
    let refused = trainer(0).expect_err("refused");
    assert!(refused.to_string().contains("perturbed_rollouts"), "{refused}");
}
