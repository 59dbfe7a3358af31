//! Chaos: a local cluster of real processes (2 replay shards, a learner, 2 actors) runs
//! while a seeded driver SIGKILLs and restarts random processes at random moments. After
//! it: every trajectory an actor logged as acknowledged is in replay exactly once, the
//! versions each actor loaded never go backwards, the learner's published versions never
//! go backwards across its restarts, and a restarted learner resumes at a step no older
//! than its last completed checkpoint.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use vlngpt_proto::pb::learner_client::LearnerClient;
use vlngpt_proto::{pb, SCHEMA_VERSION};

mod common;
use common::{tail, Proc};

const KILLS: usize = 24;
const SEED: u64 = 20261216;

/// (version, step) of the learner, waiting until it answers.
async fn learner_state(endpoint: &str, within: Duration, log: &Path) -> (u64, u64) {
    let deadline = Instant::now() + within;
    loop {
        if let Ok(mut c) = LearnerClient::connect(endpoint.to_string()).await {
            if let Ok(r) = c.latest_version(pb::VersionRequest { schema_version: SCHEMA_VERSION }).await {
                let r = r.into_inner();
                if r.version > 0 {
                    return (r.version, r.step);
                }
            }
        }
        assert!(Instant::now() < deadline, "the learner did not come back; its log:\n{}", tail(log));
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The step of the checkpoint the run directory's `latest` names (0 when none).
fn saved_step(run_dir: &Path) -> u64 {
    let Some(dir) = vlngpt_learner::checkpoint::latest_checkpoint(run_dir) else { return 0 };
    let text = std::fs::read_to_string(dir.join(vlngpt_learner::online::ONLINE_STATE)).unwrap_or_default();
    serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|v| v["step"].as_u64()).unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_sigkills_lose_nothing_acknowledged_and_nothing_goes_backwards() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let init = common::tiny_init(root);

    let s = |x: &str| x.to_string();
    let path = |p: &Path| p.to_string_lossy().into_owned();
    let mut procs: Vec<Proc> = (0..2)
        .map(|i| Proc {
            name: format!("replay-{i}"),
            args: vec![
                s("replay"),
                s("serve"),
                s("--name"),
                format!("replay-{i}"),
                s("--sync"),
                s("always"),
                s("--segment-bytes"),
                s("32768"),
                s("--dir"),
                path(&root.join(format!("replay-{i}"))),
            ],
            port: None,
            log: root.join(format!("replay-{i}.log")),
            child: None,
        })
        .collect();
    for p in &mut procs {
        p.spawn();
    }
    let replay = format!("{},{}", procs[0].endpoint(), procs[1].endpoint());
    let run_dir = root.join("learner");
    let cache = root.join("cache");
    let paths = common::ClusterPaths { root, init: &init, cache: &cache, replay: &replay };
    let mut learner = common::learner(&paths, &run_dir, 2, 3);
    learner.spawn();
    let learner_endpoint = learner.endpoint();
    let (mut max_version, _) = learner_state(&learner_endpoint, Duration::from_secs(120), &learner.log).await;
    procs.push(learner);
    for i in 0..2 {
        let mut actor = common::actor(&paths, &learner_endpoint, "chaos", i, 2);
        actor.spawn();
        procs.push(actor);
    }

    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(SEED);
    let mut kills: BTreeMap<String, usize> = BTreeMap::new();
    let mut learner_restarts = Vec::new();
    let started = Instant::now();
    for _ in 0..KILLS {
        tokio::time::sleep(Duration::from_millis(rng.random_range(300..1800))).await;
        let victim = rng.random_range(0..procs.len());
        let p = &mut procs[victim];
        p.kill();
        *kills.entry(p.name.clone()).or_default() += 1;
        if p.name == "learner" {
            let saved = saved_step(&run_dir);
            tokio::time::sleep(Duration::from_millis(rng.random_range(0..300))).await;
            p.spawn();
            let (version, step) = learner_state(&p.endpoint(), Duration::from_secs(120), &p.log).await;
            assert!(version > max_version, "version {version} after a restart, {max_version} was already published");
            assert!(step >= saved, "resumed at step {step}, the last completed checkpoint was at step {saved}");
            learner_restarts.push((saved, step, version));
            max_version = version;
        } else {
            tokio::time::sleep(Duration::from_millis(rng.random_range(0..300))).await;
            p.spawn();
        }
        if let Ok(mut c) = LearnerClient::connect(learner_endpoint.clone()).await {
            if let Ok(r) = c.latest_version(pb::VersionRequest { schema_version: SCHEMA_VERSION }).await {
                let v = r.into_inner().version;
                assert!(v >= max_version, "the learner's version went from {max_version} to {v}");
                max_version = v;
            }
        }
    }
    // let the cluster settle, then stop everything
    tokio::time::sleep(Duration::from_secs(2)).await;
    for p in &mut procs {
        p.kill();
    }
    let elapsed = started.elapsed();

    // every acknowledged trajectory is in replay, exactly once
    let mut stored: BTreeMap<(String, u64), usize> = BTreeMap::new();
    for i in 0..2 {
        let log = vlngpt_replay::inspect::read_log(&root.join(format!("replay-{i}"))).expect("read the shard's log");
        for e in log.entries {
            *stored.entry((e.record.actor_id.clone(), e.record.sequence)).or_default() += 1;
        }
    }
    let twice: Vec<_> = stored.iter().filter(|(_, n)| **n > 1).collect();
    assert!(twice.is_empty(), "stored more than once: {twice:?}");
    let mut acked = BTreeSet::new();
    for i in 0..2 {
        let text = std::fs::read_to_string(root.join(format!("acks-{i}.log"))).unwrap_or_default();
        // a SIGKILL may tear the last line
        for line in text.lines().filter(|l| l.split(' ').count() == 3) {
            let mut f = line.split(' ');
            let (actor, seq) = (f.next().expect("actor"), f.next().and_then(|s| s.parse::<u64>().ok()));
            if let Some(seq) = seq {
                acked.insert((actor.to_string(), seq));
            }
        }
    }
    let lost: Vec<_> = acked.iter().filter(|k| !stored.contains_key(*k)).collect();

    // the versions each actor incarnation loaded never go backwards
    let mut loaded: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for i in 0..2 {
        let text = std::fs::read_to_string(root.join(format!("actor-{i}.log"))).unwrap_or_default();
        for line in text.lines().filter(|l| l.contains("policy loaded")) {
            let field = |name: &str| {
                line.split_whitespace().find_map(|w| {
                    let w = w.replace("\u{1b}[3m", "").replace("\u{1b}[0m", "").replace("\u{1b}[2m", "");
                    w.strip_prefix(&format!("{name}=")).map(str::to_string)
                })
            };
            if let (Some(actor), Some(v)) = (field("actor"), field("version").and_then(|v| v.parse().ok())) {
                loaded.entry(actor).or_default().push(v);
            }
        }
    }
    let backwards: Vec<_> = loaded.iter().filter(|(_, v)| v.windows(2).any(|w| w[1] < w[0])).collect();
    let versions_loaded: usize = loaded.values().map(Vec::len).sum();
    println!(
        "chaos: {KILLS} SIGKILLs in {:.0} s ({kills:?}); {} acknowledged, {} stored, {} lost, {} stored twice; \
         learner restarts (saved step, resumed step, version): {learner_restarts:?}; \
         {} actor incarnations loaded {versions_loaded} versions, newest published {max_version}",
        elapsed.as_secs_f64(),
        acked.len(),
        stored.len(),
        lost.len(),
        twice.len(),
        loaded.len(),
    );
    assert!(lost.is_empty(), "acknowledged but not in replay: {lost:?}");
    assert!(backwards.is_empty(), "versions went backwards: {backwards:?}");
    assert!(acked.len() >= 20, "too little traffic to mean anything: {} acknowledged", acked.len());
    assert!(versions_loaded >= 4, "actors loaded {versions_loaded} versions");
    assert!(kills.values().sum::<usize>() == KILLS);
}
