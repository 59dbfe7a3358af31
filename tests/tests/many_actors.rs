//! 64 actors at once: real insert writers (one stream per actor and shard) against two
//! durable shards over loopback while a learner-side shard set samples under a lag bound.
//! Every trajectory is acknowledged, stored exactly once, and no sample is staler than the
//! bound.

use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use vlngpt_replay::config::ShardConfig;
use vlngpt_replay::load::{run, LoadConfig};
use vlngpt_replay::wal::SyncPolicy;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sixty_four_actors_lose_and_duplicate_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cancel = CancellationToken::new();
    let mut endpoints = Vec::new();
    for i in 0..2 {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        endpoints.push(format!("http://{}", listener.local_addr().expect("addr")));
        let config = ShardConfig {
            name: format!("replay-{i}"),
            dir: Some(dir.path().join(format!("shard-{i}"))),
            sync: SyncPolicy::Always,
            capacity: 100_000,
            ..ShardConfig::default()
        };
        tokio::spawn(vlngpt_replay::server::run(config, Default::default(), listener, None, cancel.clone()));
    }
    let config = LoadConfig {
        endpoints,
        actors: 64,
        per_actor: 100,
        steps: 6,
        sample_batch: 32,
        max_policy_lag: Some(3),
        batches_per_version: 5,
    };
    let report = tokio::time::timeout(Duration::from_secs(240), run(&config)).await.expect("in time").expect("load");
    cancel.cancel();
    let sent = 64 * 100;
    assert_eq!(report.acked, sent, "every trajectory acknowledged as stored");
    assert_eq!((report.stored, report.duplicated, report.missing), (sent, 0, 0), "{report:?}");
    assert_eq!(report.per_shard_inserts.iter().sum::<u64>(), sent);
    assert!(
        report.per_shard_inserts.iter().all(|&n| n > sent / 4),
        "both shards take a share: {:?}",
        report.per_shard_inserts
    );
    assert!(report.sampled > 0, "the learner sampled while the actors ran");
    assert_eq!(report.lag_violations, 0, "lags {:?}", report.lags);
    assert!(report.ack_p99 >= report.ack_p50 && report.ack_p50 > 0.0);
}
