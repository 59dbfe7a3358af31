//! Evidence that SAP pre-training learns on the embedded environment (tiny preset, hash
//! encoder): SAP accuracy well above chance, greedy SR well above the random baseline,
//! and clearly lower SR with the instruction zeroed; see pretrain_resume.rs for checkpoints (libtorch's
//! generator is process-global, so runs that must be reproducible get a process each).

use std::collections::HashMap;

use tch::Device;
use vlngpt_common::agents::{run_baseline, Baseline};
use vlngpt_common::dataset::NavData;
use vlngpt_common::metrics::Summary;
use vlngpt_common::sim::SimConfig;
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_policy::config::Preset;
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;
use vlngpt_tests::{embed_all, small_embedded};

fn data() -> NavData {
    small_embedded(8, 3, 32)
}

fn texts(data: &NavData, encoder: &dyn TextEncoder) -> HashMap<String, Vec<f32>> {
    embed_all(data, encoder)
}

/// Mean over candidates of 1 / (choices) on the expert's states: the accuracy of guessing.
fn chance_accuracy(data: &NavData, split: &str) -> f64 {
    let mut total = 0.0;
    let mut n = 0.0;
    for e in data.episodes(split).expect("episodes") {
        let t = vlngpt_policy::observation::expert_trajectory(&e, SimConfig::default()).expect("expert");
        for s in &t.steps {
            total += 1.0 / (e.scene.candidates_at(s.viewpoint).len() as f64 + 1.0);
            n += 1.0;
        }
    }
    100.0 * total / n
}

#[test]
fn pretraining_learns_and_uses_language() {
    let data = data();
    let encoder = HashEncoder::new(64);
    let texts = texts(&data, &encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.iterations = std::env::var("PRETRAIN_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(1500);
    config.batch_size = 32;
    config.eval_every = 0;
    let config_iterations = config.iterations as usize;
    let mut run = Pretrainer::new(
        &data,
        texts,
        &encoder.identity(),
        config,
        vlngpt_common::sim::SimConfig::default(),
        Device::Cpu,
    )
    .expect("run");
    let dir = tempfile::tempdir().expect("tempdir");
    let started = std::time::Instant::now();
    let record = run.run(dir.path(), false).expect("trains");
    eprintln!("trained in {:?}: {:?}", started.elapsed(), record.sap_accuracy);
    let chance = chance_accuracy(&data, "val_unseen");
    let sap = record.sap_accuracy["val_unseen"];
    assert!(sap > chance + 25.0, "SAP accuracy {sap:.1}% vs chance {chance:.1}%");

    let split = "val_seen";
    let learned = Summary::from_episodes(&run.rollouts(split, None, false).expect("rollouts").metrics);
    let blind = Summary::from_episodes(&run.rollouts(split, None, true).expect("rollouts").metrics);
    let episodes = data.episodes(split).expect("episodes");
    let random = Summary::from_episodes(
        &run_baseline(&episodes, Baseline::Random, SimConfig::default(), 64, 0, false).expect("random").metrics,
    );
    eprintln!("SR learned {:.1}, zeroed instruction {:.1}, random {:.1}", learned.sr, blind.sr, random.sr);
    assert!(learned.sr > random.sr + 15.0, "learned SR {:.1} vs random {:.1}", learned.sr, random.sr);
    assert!(learned.sr > blind.sr + 8.0, "learned SR {:.1} vs zeroed instruction {:.1}", learned.sr, blind.sr);
    assert!(dir.path().join("metrics.jsonl").exists());
    // TensorBoard: one loss scalar per step, read back by our reader and by TensorBoard's
    let events = vlngpt_learner::tensorboard::event_files(dir.path());
    assert_eq!(events.len(), 1, "one event file: {events:?}");
    let scalars = vlngpt_learner::tensorboard::read_scalars(&events[0]).expect("events read back");
    let losses = scalars.iter().filter(|(_, tag, _)| tag == "pretrain/loss").count();
    assert_eq!(losses, config_iterations, "a loss scalar per step");
    assert!(scalars.iter().any(|(_, tag, _)| tag == "pretrain/sap_accuracy/val_unseen"));
    if let Some(python) = vlngpt_tests::venv_python() {
        let script = "import sys\n\
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator\n\
acc = EventAccumulator(sys.argv[1]); acc.Reload()\n\
print(len(acc.Scalars('pretrain/loss')), acc.Scalars('pretrain/sap_accuracy/val_unseen')[-1].value)\n";
        let out = std::process::Command::new(python)
            .args(["-c", script])
            .arg(dir.path().join("tb"))
            .output()
            .expect("python");
        assert!(out.status.success(), "TensorBoard cannot read the events: {}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout);
        let mut fields = text.split_whitespace();
        assert_eq!(fields.next().and_then(|n| n.parse::<usize>().ok()), Some(config_iterations), "{text}");
        let sap_tb: f64 = fields.next().and_then(|v| v.parse().ok()).expect("sap value");
        assert!((sap_tb - sap).abs() < 1e-3, "TensorBoard reads SAP {sap_tb}, the run reported {sap}");
    }
    let png = std::fs::read(dir.path().join("learning_curves.png")).expect("learning curve drawn");
    assert_eq!(&png[1..4], b"PNG");
    assert!(vlngpt_learner::pretrain::latest_checkpoint(dir.path())
        .expect("latest")
        .join("model.safetensors")
        .exists());
}

/// The first-step weight scales the loss of each episode's first step (timestep 0) only,
/// and the sum is still divided by the number of real steps: checked by hand on one row of
/// three steps, left-padded as batches are (the padding slot has timestep 0 too, and
/// counts for nothing), and 1 is the unweighted loss.
#[test]
fn the_first_step_weight_scales_the_first_moves_loss() {
    use tch::Tensor;
    use vlngpt_learner::pretrain::{first_step_weights, smoothed_cross_entropy};
    let logits = Tensor::from_slice(&[0.5f32, 0.5, 0.0, 1.0, 2.0, 0.0]).view([1, 3, 2]);
    let cand_mask = Tensor::from_slice(&[true; 6]).view([1, 3, 2]);
    let actions = Tensor::from_slice(&[0i64, 0, 1]).view([1, 3]);
    let step_mask = Tensor::from_slice(&[false, true, true]).view([1, 3]);
    let timesteps = Tensor::from_slice(&[0i64, 0, 1]).view([1, 3]);
    let nll = |a: f64, b: f64| (a.exp() + b.exp()).ln() - a;
    let (first, second) = (nll(0.0, 1.0), nll(0.0, 2.0));
    let loss =
        |w: &Tensor| smoothed_cross_entropy(&logits, &actions, &cand_mask, &step_mask, 0.0, Some(w)).double_value(&[]);
    let weighted = loss(&first_step_weights(&timesteps, 3.0));
    assert!((weighted - (3.0 * first + second) / 2.0).abs() < 1e-5, "weighted loss {weighted}");
    let unweighted = smoothed_cross_entropy(&logits, &actions, &cand_mask, &step_mask, 0.0, None).double_value(&[]);
    assert!((loss(&first_step_weights(&timesteps, 1.0)) - unweighted).abs() < 1e-9);
    assert!((unweighted - (first + second) / 2.0).abs() < 1e-5, "unweighted loss {unweighted}");
    // a window starting later in its episode has no first step to weigh
    let later = Tensor::from_slice(&[0i64, 5, 6]).view([1, 3]);
    assert!((loss(&first_step_weights(&later, 3.0)) - unweighted).abs() < 1e-9);
}

/// A first-step weight that is not a positive number, or above the f32-safe cap, is refused
/// naming the setting.
#[test]
fn a_first_step_weight_must_be_positive() {
    use vlngpt_policy::text::TextEncoder;
    let data = vlngpt_common::dataset::NavData::load(&vlngpt_common::dataset::DataSource::Embedded(
        vlngpt_common::embedded::EmbeddedConfig::default(),
    ))
    .expect("embedded");
    let encoder = vlngpt_policy::text::hash::HashEncoder::new(16);
    let texts = vlngpt_tests::embed_all(&data, &encoder);
    for weight in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e9] {
        let mut config = vlngpt_learner::pretrain::PretrainConfig::for_preset(vlngpt_policy::config::Preset::Tiny);
        config.first_step_weight = weight;
        let err = vlngpt_learner::pretrain::Pretrainer::new(
            &data,
            texts.clone(),
            &encoder.identity(),
            config,
            vlngpt_common::sim::SimConfig::default(),
            tch::Device::Cpu,
        )
        .err()
        .map(|e| e.to_string());
        assert!(err.as_deref().is_some_and(|e| e.contains("first_step_weight")), "{weight}: {err:?}");
    }
}

/// The clause match is refused unless the encoder holds as many clause vectors and the view
/// features are text vectors of its inner encoder; the embedded environment's features are
/// not, and a pre-training on them is refused naming the setting and the features.
#[test]
fn the_clause_match_needs_clauses_and_features_of_the_same_text_space() {
    use vlngpt_learner::pretrain::check_clause_match;
    let objects = "reverie-objects-ahead minilm-384 rooms=0.2 [36, 384] x 10567 content d963ef3cd63355f1";
    assert!(check_clause_match(8, "clauses8-minilm-384", objects).is_ok());
    assert!(check_clause_match(2, "clauses2-hash-16", "navgpt-captions hash-16 [36, 16] x 4 content 00").is_ok());
    for (k, encoder, features, named) in [
        (8, "minilm-384", objects, "minilm-384"),
        (4, "clauses8-minilm-384", objects, "clauses8-minilm-384"),
        (8, "clauses8-minilm-384", "reverie-objects-ahead hash-384 [36, 384] x 4 content 00", "hash-384"),
        (8, "clauses8-minilm-384", "geometry [36, 384] x 4 content 00", "geometry"),
    ] {
        let err = check_clause_match(k, encoder, features).expect_err(features).to_string();
        assert!(err.contains("clause_match") && err.contains(named), "{err}");
    }
    let data = vlngpt_common::dataset::NavData::load(&vlngpt_common::dataset::DataSource::Embedded(
        vlngpt_common::embedded::EmbeddedConfig::default(),
    ))
    .expect("embedded");
    let encoder = vlngpt_policy::text::clauses::ClauseEncoder::new(Box::new(HashEncoder::new(8)), 2);
    let texts = vlngpt_tests::embed_all(&data, &encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.clause_match = 2;
    let err = Pretrainer::new(&data, texts, &encoder.identity(), config, SimConfig::default(), Device::Cpu)
        .err()
        .map(|e| e.to_string());
    assert!(err.as_deref().is_some_and(|e| e.contains("clause_match") && e.contains("view features")), "{err:?}");
}

/// Label smoothing spreads its share over the step's valid choices only, checked against
/// values computed by hand; ε = 0 is the plain cross-entropy; padding steps count for nothing.
#[test]
fn label_smoothing_spreads_over_valid_choices() {
    use tch::{Kind, Tensor};
    use vlngpt_learner::pretrain::{masked_cross_entropy, smoothed_cross_entropy};
    // one row, two steps; step 0 has choices {0, 1, 2} (3 masked), step 1 is padding
    let logits = Tensor::from_slice(&[1.0f32, 2.0, 0.5, -1e9, 0.3, 0.1, 0.2, 0.4]).view([1, 2, 4]);
    let cand_mask = Tensor::from_slice(&[true, true, true, false, true, true, true, true]).view([1, 2, 4]);
    let actions = Tensor::from_slice(&[1i64, 0]).view([1, 2]);
    let step_mask = Tensor::from_slice(&[true, false]).view([1, 2]);
    let z = [1.0f64, 2.0, 0.5].iter().map(|v| v.exp()).sum::<f64>().ln();
    let log_p = [1.0 - z, 2.0 - z, 0.5 - z];
    let eps = 0.2;
    let expected = -(1.0 - eps) * log_p[1] - eps * log_p.iter().sum::<f64>() / 3.0;
    let got = smoothed_cross_entropy(&logits, &actions, &cand_mask, &step_mask, eps, None).double_value(&[]);
    assert!((got - expected).abs() < 1e-5, "smoothed loss {got}, expected {expected}");
    let plain = masked_cross_entropy(&logits, &actions, &step_mask).double_value(&[]);
    let zero = smoothed_cross_entropy(&logits, &actions, &cand_mask, &step_mask, 0.0, None).double_value(&[]);
    assert!((plain + log_p[1]).abs() < 1e-5 && (zero - plain).abs() < 1e-12, "plain {plain}, ε = 0 {zero}");
    assert!(got.is_finite() && got > plain, "smoothing a confident choice costs more: {got} vs {plain}");
    // no gradient reaches the masked choice
    let leaf = logits.detach().set_requires_grad(true);
    smoothed_cross_entropy(&leaf, &actions, &cand_mask, &step_mask, eps, None).backward();
    let grad = leaf.grad().to_kind(Kind::Double);
    assert_eq!(grad.double_value(&[0, 0, 3]), 0.0, "masked choice got a gradient");
    assert!(grad.narrow(1, 1, 1).abs().sum(Kind::Double).double_value(&[]) == 0.0, "padding step got a gradient");
}

/// The progress targets of an expert trajectory run from 0 at the start to 1 where it stops
/// at the goal, never falling; those of a noisy rollout are `1 − d(here, goal) / d(start,
/// goal)`, recomputed here from the scene's distances, clamped to [0, 1]. The progress loss
/// is the squared error over real steps only, checked by hand.
#[test]
fn progress_targets_measure_the_way_done_and_the_loss_skips_padding() {
    use rand::SeedableRng;
    use tch::Tensor;
    use vlngpt_learner::pretrain::{progress_loss, progress_targets};
    use vlngpt_policy::observation::{expert_trajectory, noisy_expert_rollout};
    let data = data();
    let mut strayed = 0;
    for (i, e) in data.episodes("train").expect("episodes").iter().enumerate() {
        let goal = e.goal().expect("a goal");
        let expert = progress_targets(&expert_trajectory(e, SimConfig::default()).expect("expert"));
        assert_eq!(expert.first().copied(), Some(if e.start() == goal { 1.0 } else { 0.0 }));
        assert_eq!(expert.last().copied(), Some(1.0), "the expert stops at the goal");
        assert!(expert.windows(2).all(|w| w[0] <= w[1]), "{expert:?}");
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(i as u64);
        let (noisy, _) = noisy_expert_rollout(e, SimConfig::default(), 0.5, &mut rng).expect("rollout");
        let total = e.scene.paths.distance(e.start(), goal);
        assert!(total > 0.0, "the embedded paths have 4 to 7 viewpoints");
        for (s, p) in noisy.steps.iter().zip(progress_targets(&noisy)) {
            let by_hand = (1.0 - e.scene.paths.distance(s.viewpoint, goal) / total).clamp(0.0, 1.0) as f32;
            assert!((p - by_hand).abs() < 1e-6, "{p} against {by_hand}");
            strayed += usize::from(p == 0.0 && s.viewpoint != e.start());
        }
    }
    eprintln!("noisy steps clamped at 0 away from the start: {strayed}");
    assert!(strayed > 0, "some noisy rollout strays behind its start (the clamp is exercised)");
    let predicted = Tensor::from_slice(&[0.9f32, 0.2, 0.5]).view([1, 3]);
    let targets = Tensor::from_slice(&[0.0f32, 0.0, 1.0]).view([1, 3]);
    let step_mask = Tensor::from_slice(&[false, true, true]).view([1, 3]);
    let loss = progress_loss(&predicted, &targets, &step_mask).double_value(&[]);
    assert!((loss - (0.04 + 0.25) / 2.0).abs() < 1e-6, "loss {loss}");
}

/// A pre-training with a progress weight declares the head, trains it (its error on the
/// expert's train steps falls well below the error of its first predictions) and saves it; a
/// weight below 0, above the cap or not a number is refused naming the setting.
#[test]
fn the_progress_weight_trains_a_head_and_is_checked() {
    let data = data();
    let encoder = HashEncoder::new(64);
    let texts = texts(&data, &encoder);
    for weight in [-0.5, f64::NAN, 1e3] {
        let mut config = PretrainConfig::for_preset(Preset::Tiny);
        config.progress_weight = weight;
        let err = Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, SimConfig::default(), Device::Cpu)
            .err()
            .map(|e| e.to_string());
        assert!(err.as_deref().is_some_and(|e| e.contains("progress_weight")), "{weight}: {err:?}");
    }
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.progress_weight = 1.0;
    config.batch_size = 32;
    config.iterations = 300;
    config.eval_every = 0;
    let mut run =
        Pretrainer::new(&data, texts, &encoder.identity(), config, SimConfig::default(), Device::Cpu).expect("run");
    assert!(run.model().config().progress_head);
    let error = |run: &Pretrainer| run.progress_error("train").expect("measured").expect("a head");
    let first = error(&run);
    for _ in 0..300 {
        run.train_step().expect("step");
    }
    let last = error(&run);
    eprintln!("progress error {first:.4} at the start, {last:.4} after 300 steps");
    assert!(last < 0.5 * first, "progress error {first} at the start, {last} after training");
    let dir = tempfile::tempdir().expect("tempdir");
    run.save(dir.path()).expect("saved");
    let (state, vs, _) = vlngpt_learner::checkpoint::load_policy(dir.path(), Device::Cpu).expect("loads");
    assert!(state.policy.progress_head);
    assert!(vs.variables().keys().any(|n| n.starts_with("progress_head")));
}

/// A resumed pre-training names the command line's settings it does not take: those set
/// away from the command's defaults that differ from the checkpoint's, and no others.
#[test]
fn settings_not_taken_are_those_asked_that_the_checkpoint_lacks() {
    let defaults = PretrainConfig::for_preset(Preset::Small);
    let mut kept = defaults.clone();
    kept.lr = 5e-4; // the checkpoint's own choice, not asked again: no word of it
    kept.clause_match = 8;
    let mut asked = defaults.clone();
    assert!(asked.settings_not_taken(&defaults, &kept).is_empty());
    asked.clause_match = 8; // asked and kept alike
    asked.label_smoothing = 0.1;
    asked.progress_weight = 1.0;
    assert_eq!(
        asked.settings_not_taken(&defaults, &kept),
        vec!["label_smoothing 0.0 (asked: 0.1)".to_string(), "progress_weight 0.0 (asked: 1.0)".to_string()]
    );
    // another step count is named; the warm-up and evaluation interval it implies are not
    let longer = defaults.clone().with_iterations(3000);
    assert_eq!(longer.settings_not_taken(&defaults, &kept), vec!["iterations 1500 (asked: 3000)".to_string()]);
    let mut evaluated = longer.clone();
    evaluated.eval_every = 100;
    let named = evaluated.settings_not_taken(&defaults, &kept);
    assert!(named.contains(&"eval_every 300 (asked: 100)".to_string()), "{named:?}");
}
