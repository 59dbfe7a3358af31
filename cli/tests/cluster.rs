//! Failure handling with real processes: a `vlngpt actor` process exploring against an
//! in-process replay shard and learner. The learner is stopped and restarted from its
//! checkpoint on the same port, and the actor reconnects and picks up the resumed
//! versions; then the actor is killed with SIGKILL mid-episode, and replay holds only
//! complete trajectories, each exactly once.

use std::collections::HashSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tch::Device;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use vlngpt_common::dataset::{DataSource, NavData};
use vlngpt_common::embedded::EmbeddedConfig;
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
use vlngpt_replay::store::Store;
use vlngpt_tests::embed_all;

fn embedded() -> NavData {
    NavData::load(&DataSource::Embedded(EmbeddedConfig::default())).expect("embedded data")
}

fn learner_config(run_dir: &Path, replay: &str, init: Option<std::path::PathBuf>) -> LearnerConfig {
    LearnerConfig {
        online: OnlineConfig {
            iterations: 100_000,
            batch_size: 8,
            publish_every: 2,
            checkpoint_every: 0,
            eval_every: 0,
            seed_trajectories: 0,
            max_policy_lag: None,
            ..OnlineConfig::default()
        },
        replay: vec![replay.to_string()],
        run_dir: run_dir.to_path_buf(),
        init,
        sampler: pb::Sampler::Uniform,
        sample_wait: Duration::from_millis(300),
        rpc_timeout: Duration::from_secs(5),
        progress: false,
        device: Device::Cpu,
        security: Default::default(),
        linger: false,
    }
}

async fn wait_for(what: &str, timeout: Duration, mut check: impl AsyncFnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !check().await {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn learner_restart_and_actor_sigkill() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = embedded();
    let encoder = HashEncoder::new(32);
    let texts = embed_all(&data, &encoder);
    let mut config = PretrainConfig::for_preset(Preset::Tiny);
    config.batch_size = 8;
    let mut pre = Pretrainer::new(&data, texts.clone(), &encoder.identity(), config, SimConfig::default(), Device::Cpu)
        .expect("pretrainer");
    pre.train_step().expect("step");
    let init = dir.path().join("init");
    pre.save(&init).expect("save");
    drop(pre);

    let cancel = CancellationToken::new();
    let replay_dir = dir.path().join("replay");
    let l = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let replay_addr = format!("http://{}", l.local_addr().expect("addr"));
    let replay_cancel = cancel.child_token();
    let replay = tokio::spawn(vlngpt_replay::server::run(
        ShardConfig { dir: Some(replay_dir.clone()), ..ShardConfig::default() },
        Default::default(),
        l,
        None,
        replay_cancel.clone(),
    ));
    let l = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let learner_addr_raw = l.local_addr().expect("addr");
    let learner_addr = format!("http://{learner_addr_raw}");
    let run_dir = dir.path().join("learner");
    let first_cancel = cancel.child_token();
    let inputs = || LearnerInputs { data: embedded(), texts: texts.clone(), encoder_identity: encoder.identity() };
    let first = tokio::spawn(vlngpt_learner::server::run(
        learner_config(&run_dir, &replay_addr, Some(init.clone())),
        inputs(),
        l,
        None,
        first_cancel.clone(),
    ));

    let mut actor = Command::new(env!("CARGO_BIN_EXE_vlngpt"))
        .args(["actor", "--name", "killme", "--encoder", "hash", "--hash-dim", "32", "--slots", "4"])
        .args(["--learner", &learner_addr, "--replay", &replay_addr, "--cache-dir"])
        .arg(dir.path().join("cache"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start the actor");

    let shards =
        ShardSet::new(std::slice::from_ref(&replay_addr), Duration::from_secs(5), &Default::default()).expect("client");
    let inserts = || {
        let shards = shards.clone();
        async move { shards.info().await.remove(0).map(|i| (i.inserts, i.newest_policy_version)).unwrap_or((0, 0)) }
    };
    wait_for("actor inserts and learner versions", Duration::from_secs(120), async || {
        inserts().await.0 >= 24 && inserts().await.1 >= 3
    })
    .await;

    // stop the learner: it leaves a checkpoint; restart it on the same port
    first_cancel.cancel();
    let stopped = first.await.expect("join").expect("first learner");
    assert!(stopped.interrupted && stopped.checkpoint.join("online.json").exists());
    let l = TcpListener::bind(learner_addr_raw).await.expect("rebind the learner's port");
    let second_cancel = cancel.child_token();
    let second = tokio::spawn(vlngpt_learner::server::run(
        learner_config(&run_dir, &replay_addr, None),
        inputs(),
        l,
        None,
        second_cancel.clone(),
    ));
    let before = stopped.version;
    wait_for("trajectories of resumed versions", Duration::from_secs(120), async || inserts().await.1 > before + 1)
        .await;

    // SIGKILL the actor mid-episode
    actor.kill().expect("SIGKILL");
    let _ = actor.wait();
    second_cancel.cancel();
    let resumed = second.await.expect("join").expect("second learner");
    assert!(resumed.version > before && resumed.steps > stopped.steps, "{resumed:?} after {stopped:?}");
    replay_cancel.cancel();
    replay.await.expect("join").expect("replay");

    let (store, _) = Store::open(ShardConfig { dir: Some(replay_dir), ..ShardConfig::default() }).expect("open");
    let mut keys = HashSet::new();
    let mut count = 0;
    for item in store.items() {
        let (record, _) = vlngpt_proto::codec::decode_trajectory(&item.payload).expect("decodes");
        let last = record.steps.last().expect("steps");
        assert!(
            last.action == 0 || record.steps.len() == 15,
            "incomplete trajectory {} ({} steps)",
            record.sequence,
            record.steps.len()
        );
        assert!(keys.insert((record.actor_id.clone(), record.sequence)), "stored twice");
        count += 1;
    }
    assert!(count >= 24);
}
