//! A real `vlngpt replay serve` process killed with SIGKILL while an insert stream is in
//! flight: after a restart on the same directory every acknowledged trajectory is back,
//! and resending them is recognised as duplicates.

use std::collections::HashSet;
use std::process::{Child, Command, Stdio};

use tokio_stream::wrappers::ReceiverStream;
use vlngpt_proto::{pb, SCHEMA_VERSION};
use vlngpt_replay::config::ShardConfig;
use vlngpt_replay::store::Store;
use vlngpt_tests::synthetic_insert;

/// Starts a shard on its own port 0; returns it with its address.
fn start(dir: &std::path::Path) -> (Child, String) {
    vlngpt_tests::spawn_listening(
        Command::new(env!("CARGO_BIN_EXE_vlngpt"))
            .args(["replay", "serve", "--listen", "127.0.0.1:0", "--sync", "always", "--dir"])
            .arg(dir)
            .stderr(Stdio::null()),
    )
}

fn request(seq: u64) -> pb::InsertRequest {
    synthetic_insert("crash-test", seq, 1, 6)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_mid_stream_loses_nothing_acknowledged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let shard_dir = dir.path().join("shard");
    let (mut child, addr) = start(&shard_dir);
    let mut client = vlngpt_tests::connect_replay(&addr).await;
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let feeder = tokio::spawn(async move {
        for seq in 1..=5_000u64 {
            if tx.send(request(seq)).await.is_err() {
                return;
            }
        }
    });
    let mut acks = client.insert(ReceiverStream::new(rx)).await.expect("stream").into_inner();
    let mut acked = HashSet::new();
    while let Ok(Some(ack)) = acks.message().await {
        assert!(ack.stored);
        acked.insert(ack.sequence);
        if acked.len() == 300 {
            child.kill().expect("SIGKILL");
            let _ = child.wait();
        }
    }
    feeder.abort();
    let _ = child.kill();
    let _ = child.wait();
    assert!(acked.len() >= 300, "acknowledged {}", acked.len());

    // restart on the same directory: everything acknowledged is there, resends are duplicates
    let (mut child, addr) = start(&shard_dir);
    let mut client = vlngpt_tests::connect_replay(&addr).await;
    let info = client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await.expect("info").into_inner();
    assert!(info.size >= acked.len() as u64, "{} stored after restart, {} acknowledged", info.size, acked.len());
    let mut some: Vec<u64> = acked.iter().copied().collect();
    some.sort_unstable();
    let resend: Vec<pb::InsertRequest> = some.iter().take(20).map(|&s| request(s)).collect();
    let mut acks = client.insert(tokio_stream::iter(resend)).await.expect("stream").into_inner();
    let mut duplicates = 0;
    while let Ok(Some(ack)) = acks.message().await {
        assert!(!ack.stored, "sequence {} stored twice", ack.sequence);
        duplicates += 1;
    }
    assert_eq!(duplicates, 20);
    child.kill().expect("stop");
    let _ = child.wait();

    // offline: the segments hold every acknowledged sequence
    let (store, _) = Store::open(ShardConfig { dir: Some(shard_dir), ..ShardConfig::default() }).expect("open offline");
    let stored: HashSet<u64> = store.items().map(|i| i.meta.sequence).collect();
    let missing: Vec<_> = acked.difference(&stored).collect();
    assert!(missing.is_empty(), "acknowledged but lost: {missing:?}");
}
