//! The distributed runtime over real gRPC on loopback: a replay shard, the learner and an
//! actor, all started for real; actors insert, the learner trains and publishes, actors
//! pick up new versions, and the learner's lag bound holds.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use tch::Device;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use vlngpt_actor::runner::{ActorConfig, ActorInputs};
use vlngpt_common::dataset::NavData;
use vlngpt_common::sim::SimConfig;
use vlngpt_learner::online::OnlineConfig;
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_learner::server::{LearnerConfig, LearnerInputs};
use vlngpt_policy::config::Preset;
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;
use vlngpt_proto::pb;
use vlngpt_replay::client::ShardSet;
use vlngpt_replay::config::ShardConfig;
use vlngpt_tests::{embed_all, small_embedded};

async fn listener() -> (TcpListener, String) {
    let l = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = format!("http://{}", l.local_addr().expect("addr"));
    (l, addr)
}

/// A policy pre-trained for a few steps in a fresh directory, with the data, encoder and
/// instruction embeddings it was trained on.
struct Pretrained {
    dir: tempfile::TempDir,
    ckpt: PathBuf,
    data: NavData,
    encoder: HashEncoder,
    texts: HashMap<String, Vec<f32>>,
}

fn pretrained() -> Pretrained {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = small_embedded(3, 1, 16);
    let encoder = HashEncoder::new(16);
    let texts = embed_all(&data, &encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.batch_size = 8;
    let mut t = Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, SimConfig::default(), Device::Cpu)
        .expect("pretrainer");
    for _ in 0..10 {
        t.train_step().expect("step");
    }
    let ckpt = dir.path().join("pretrain");
    t.save(&ckpt).expect("save");
    Pretrained { dir, ckpt, data, encoder, texts }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn actor_replay_learner_round_trip() {
    let Pretrained { dir, ckpt, data, encoder, texts } = pretrained();
    let cancel = CancellationToken::new();

    let (replay_listener, replay_addr) = listener().await;
    let shard = ShardConfig { dir: Some(dir.path().join("replay")), ..ShardConfig::default() };
    let replay =
        tokio::spawn(vlngpt_replay::server::run(shard, Default::default(), replay_listener, None, cancel.clone()));

    let (learner_listener, learner_addr) = listener().await;
    let online = OnlineConfig {
        iterations: 12,
        batch_size: 8,
        publish_every: 3,
        checkpoint_every: 0,
        eval_every: 0,
        eval_episodes: Some(8),
        seed_trajectories: 20,
        max_policy_lag: Some(4),
        ..OnlineConfig::default()
    };
    let learner_config = LearnerConfig {
        online,
        replay: vec![replay_addr.clone()],
        run_dir: dir.path().join("learner"),
        init: Some(ckpt),
        sampler: pb::Sampler::LengthWeighted,
        sample_wait: Duration::from_millis(500),
        rpc_timeout: Duration::from_secs(5),
        progress: false,
        device: Device::Cpu,
        security: Default::default(),
        linger: false,
    };
    let inputs = LearnerInputs { data: data.clone(), texts: texts.clone(), encoder_identity: encoder.identity() };
    let learner =
        tokio::spawn(vlngpt_learner::server::run(learner_config, inputs, learner_listener, None, cancel.clone()));

    let actor_cancel = cancel.child_token();
    let actor_config = ActorConfig {
        name: "actor-0".into(),
        learner: learner_addr.clone(),
        replay: vec![replay_addr.clone()],
        slots: 4,
        queue: 16,
        rpc_timeout: Duration::from_secs(5),
        stats_every: Duration::from_millis(200),
        seed: 1,
        max_episodes: None,
        security: Default::default(),
        ack_log: None,
    };
    let actor_inputs = ActorInputs {
        episodes: data.episodes("train").expect("train"),
        texts,
        features: data.features.clone().expect("features"),
    };
    let actor = tokio::spawn(vlngpt_actor::runner::run(actor_config, actor_inputs, None, actor_cancel.clone()));

    let outcome = tokio::time::timeout(Duration::from_secs(240), learner)
        .await
        .expect("learner finishes")
        .expect("join")
        .expect("learner");
    actor_cancel.cancel();
    let actor = actor.await.expect("join").expect("actor");
    assert_eq!(outcome.steps, 12);
    assert_eq!(outcome.version, 1 + 12 / 3, "version 1 at start, one per 3 steps");
    assert!(outcome.mean_policy_lag <= 4.0, "lag bound: {}", outcome.mean_policy_lag);
    assert!(actor.episodes > 0 && actor.acknowledged > 0, "{actor:?}");
    assert!(actor.versions_used.len() >= 2, "the actor picked up new versions: {:?}", actor.versions_used);
    assert!(outcome.checkpoint.join("online.json").exists());
    assert!(dir.path().join("learner/metrics.jsonl").exists());

    let shards = ShardSet::new(&[replay_addr], Duration::from_secs(5), &Default::default()).expect("client");
    let info = shards.info().await.remove(0).expect("info");
    assert!(info.inserts >= 20 + actor.acknowledged, "{info:?}");
    assert!(info.compression_ratio > 1.0, "{info:?}");
    cancel.cancel();
    replay.await.expect("join").expect("replay stops cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sharded_inserts_spread_and_sampling_survives_a_dead_shard() {
    let mut addrs = Vec::new();
    let mut tokens = Vec::new();
    for _ in 0..2 {
        let (l, addr) = listener().await;
        let token = CancellationToken::new();
        tokio::spawn(vlngpt_replay::server::run(ShardConfig::default(), Default::default(), l, None, token.clone()));
        addrs.push(addr);
        tokens.push(token);
    }
    let cancel = CancellationToken::new();
    let writer = vlngpt_replay::client::InsertWriter::start(
        &addrs,
        64,
        Duration::from_secs(5),
        &Default::default(),
        cancel.clone(),
    )
    .expect("writer");
    for seq in 1..=200 {
        writer.send(&vlngpt_tests::synthetic_record("router", seq, 1, 4)).await.expect("queue");
    }
    assert!(writer.drain(Duration::from_secs(30)).await, "all acknowledged");
    let shards = ShardSet::new(&addrs, Duration::from_secs(2), &Default::default()).expect("client");
    let sizes: Vec<u64> = shards.info().await.into_iter().map(|i| i.expect("info").size).collect();
    assert_eq!(sizes.iter().sum::<u64>(), 200);
    assert!(sizes.iter().all(|&s| s > 60), "routing by episode id spreads: {sizes:?}");
    let (both, errors) = shards.sample(100, pb::Sampler::Uniform, 1, None, Duration::from_millis(200)).await;
    assert!(errors.is_empty() && both.len() == 100);
    // one shard goes away: the learner keeps sampling from the other
    tokens[1].cancel();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (one, errors) = shards.sample(50, pb::Sampler::Uniform, 1, None, Duration::from_millis(200)).await;
    assert_eq!(one.len(), 50, "the live shard fills the batch");
    assert!(!errors.is_empty(), "the dead shard is reported");
    cancel.cancel();
    tokens[0].cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_fed_other_data_skips_it_and_then_says_so() {
    let Pretrained { dir, ckpt, data, encoder, texts } = pretrained();
    let cancel = CancellationToken::new();
    let (l, replay_addr) = listener().await;
    tokio::spawn(vlngpt_replay::server::run(ShardConfig::default(), Default::default(), l, None, cancel.clone()));
    let writer = vlngpt_replay::client::InsertWriter::start(
        std::slice::from_ref(&replay_addr),
        16,
        Duration::from_secs(5),
        &Default::default(),
        cancel.clone(),
    )
    .expect("writer");
    for seq in 1..=10 {
        // scan "scanA" is not part of the learner's data
        writer.send(&vlngpt_tests::synthetic_record("stranger", seq, 1, 3)).await.expect("queue");
    }
    assert!(writer.drain(Duration::from_secs(10)).await);
    let config = LearnerConfig {
        online: OnlineConfig {
            iterations: 5,
            batch_size: 4,
            seed_trajectories: 0,
            eval_every: 0,
            ..OnlineConfig::default()
        },
        replay: vec![replay_addr],
        run_dir: dir.path().join("learner"),
        init: Some(ckpt),
        sampler: pb::Sampler::Uniform,
        sample_wait: Duration::from_millis(200),
        rpc_timeout: Duration::from_secs(5),
        progress: false,
        device: Device::Cpu,
        security: Default::default(),
        linger: false,
    };
    let (l, _) = listener().await;
    let inputs = LearnerInputs { data, texts, encoder_identity: encoder.identity() };
    let result = tokio::time::timeout(
        Duration::from_secs(120),
        vlngpt_learner::server::run(config, inputs, l, None, cancel.clone()),
    )
    .await
    .expect("gives up in time");
    let e = result.expect_err("no usable data");
    assert!(e.to_string().contains("other data"), "{e}");
    cancel.cancel();
}

#[test]
fn demonstrations_fill_their_share_of_every_batch_and_never_make_a_step_alone() {
    use vlngpt_learner::online::{seed_records, OnlineTrainer};
    let Pretrained { dir: _dir, ckpt, data, encoder, texts } = pretrained();
    let config = OnlineConfig { batch_size: 8, demo_share: 0.25, ..OnlineConfig::default() };
    assert_eq!((config.demonstrations_per_step(), config.replay_per_step()), (2, 6));
    let mut trainer =
        OnlineTrainer::from_checkpoint(&ckpt, &data, texts.clone(), &encoder.identity(), config.clone(), Device::Cpu)
            .expect("trainer");
    let sampled = seed_records(&data, 6, SimConfig::default(), 1.0).expect("records");
    let report = trainer.train_step(&sampled).expect("step").expect("a step on usable trajectories");
    assert_eq!((report.trajectories, report.demonstrations), (8, 2), "{report:?}");
    // trajectories of other data are skipped, and the demonstrations alone are no step
    let foreign: Vec<_> = (1..=6).map(|seq| vlngpt_tests::synthetic_record("stranger", seq, 1, 3)).collect();
    assert!(trainer.train_step(&foreign).expect("no error").is_none());
    assert_eq!(trainer.step(), 1);
    // replay always keeps at least one trajectory of a batch
    let nearly_all = OnlineConfig { demo_share: 0.97, ..config.clone() };
    assert_eq!((nearly_all.demonstrations_per_step(), nearly_all.replay_per_step()), (7, 1));
    let one = OnlineConfig { batch_size: 1, demo_share: 0.5, ..config.clone() };
    assert_eq!((one.demonstrations_per_step(), one.replay_per_step()), (0, 1));
    // a share outside [0, 1) is refused, naming the setting
    for share in [1.0, -0.1, f64::NAN] {
        let bad = OnlineConfig { demo_share: share, ..config.clone() };
        let e = OnlineTrainer::from_checkpoint(&ckpt, &data, texts.clone(), &encoder.identity(), bad, Device::Cpu)
            .expect_err("refused");
        assert!(e.to_string().contains("demo_share"), "{e}");
    }
}

#[test]
fn the_teacher_term_alone_trains_on_the_teachers_actions() {
    use vlngpt_learner::online::{seed_records, OnlineTrainer};
    let Pretrained { dir: _dir, ckpt, data, encoder, texts } = pretrained();
    let config = OnlineConfig {
        batch_size: 8,
        odt_weight: 0.0,
        teacher_weight: 1.0,
        lr: 1e-3,
        warmup: 1,
        demo_share: 0.0,
        ..OnlineConfig::default()
    };
    let mut trainer =
        OnlineTrainer::from_checkpoint(&ckpt, &data, texts, &encoder.identity(), config, Device::Cpu).expect("trainer");
    // expert trajectories: there the teacher's actions are the ones taken
    let records = seed_records(&data, 8, SimConfig::default(), 0.0).expect("records");
    let mut nlls = Vec::new();
    for _ in 0..12 {
        let report = trainer.train_step(&records).expect("step").expect("a step");
        let teacher = report.teacher_nll.expect("the teacher term is on");
        // the loss is the teacher term alone; the ODT statistics are still reported
        assert!((report.loss - teacher).abs() < 1e-9, "{report:?}");
        assert!(report.nll.is_finite() && report.entropy > 0.0, "{report:?}");
        nlls.push(teacher);
    }
    let (&first, &last) = nlls.first().zip(nlls.last()).expect("twelve steps ran");
    assert!(last < first * 0.8, "the teacher's NLL falls as it trains on it: {first} -> {last}");
}

#[test]
fn spl_to_go_conditions_a_detour_below_the_target_and_the_way_back_at_it() {
    use vlngpt_common::returns::Relabel;
    use vlngpt_learner::online::{seed_records, OnlineTrainer};
    use vlngpt_policy::observation::{spl_to_go_returns, StepRecord};
    let Pretrained { dir: _dir, ckpt, data, encoder, texts } = pretrained();
    let episodes = data.episodes("train").expect("train");
    // an episode whose start has a neighbour off the shortest path to the goal, from which
    // the shortest way to the goal goes back through the start
    let (e, goal, wrong) = episodes
        .iter()
        .find_map(|e| {
            let goal = e.goal()?;
            let paths = &e.scene.paths;
            let wrong = e.scene.graph.neighbours(e.start()).iter().copied().find(|&n| {
                let back = paths.distance(n, e.start()) + paths.distance(e.start(), goal);
                n != goal && paths.next_hop(e.start(), goal) != n && (paths.distance(n, goal) - back).abs() < 1e-9
            })?;
            Some((e, goal, wrong))
        })
        .expect("an episode with a wrong first move");
    let scene = &e.scene;
    let step = |viewpoint| StepRecord { viewpoint, heading: 0.0, elevation: 0.0, action: 1, reward: 0.0 };
    // the wrong move, back to the start, then the shortest path to the goal and a stop
    let way = scene.paths.path(e.start(), goal).expect("the goal is reachable");
    let mut steps = vec![step(e.start()), step(wrong)];
    steps.extend(way.iter().map(|&v| step(v)));
    if let Some(stop) = steps.last_mut() {
        stop.action = 0;
    }
    let returns = spl_to_go_returns(scene, &steps, goal, true);
    let d = scene.paths.distance(e.start(), goal);
    let detour = 2.0 * scene.paths.distance(e.start(), wrong);
    // the first move is conditioned on the episode's SPL, everything after it on 1
    assert!((f64::from(returns[0]) - d / (d + detour)).abs() < 1e-5, "{returns:?}");
    assert!(returns[0] < 0.99, "{returns:?}");
    assert!(returns[1..].iter().all(|&r| (r - 1.0).abs() < 1e-5), "{returns:?}");
    // a failure is conditioned on 0 everywhere
    assert!(spl_to_go_returns(scene, &steps, goal, false).iter().all(|&r| r == 0.0));
    // the learner trains with it: expert demonstrations are 1 at every step
    let config = OnlineConfig { batch_size: 4, demo_share: 0.0, relabel: Relabel::SplToGo, ..OnlineConfig::default() };
    let mut trainer =
        OnlineTrainer::from_checkpoint(&ckpt, &data, texts, &encoder.identity(), config, Device::Cpu).expect("trainer");
    let records = seed_records(&data, 4, SimConfig::default(), 1.0).expect("records");
    let report = trainer.train_step(&records).expect("step").expect("a step on expert trajectories");
    assert_eq!((report.trajectories, report.skipped), (4, 0), "{report:?}");
}
