//! Real `vlngpt replay serve` processes under faults the machine can really produce: a
//! disk that fills up (a tmpfs of a few MiB; skipped, with a message, where mounting is
//! impossible) and a client padding its inserts to pin server memory.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use vlngpt_proto::pb::replay_client::ReplayClient;
use vlngpt_proto::{pb, SCHEMA_VERSION};
use vlngpt_tests::{bulky_insert, synthetic_insert};

/// Starts a shard on its own port 0 and returns it with its address.
fn start(args: &[&str]) -> (Child, String) {
    vlngpt_tests::spawn_listening(
        Command::new(env!("CARGO_BIN_EXE_vlngpt"))
            .args(["replay", "serve", "--listen", "127.0.0.1:0"])
            .args(args)
            .stderr(Stdio::inherit()),
    )
}

/// Inserts one item on its own stream: `Ok(stored)` or the status it was refused with.
async fn insert_one(
    client: &mut ReplayClient<tonic::transport::Channel>,
    req: pb::InsertRequest,
) -> Result<bool, tonic::Status> {
    let mut acks = client.insert(tokio_stream::iter(vec![req])).await?.into_inner();
    match acks.message().await? {
        Some(ack) => Ok(ack.stored),
        None => Err(tonic::Status::unknown("stream ended without an ack")),
    }
}

/// A tmpfs mounted for the test's lifetime.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Result<Self, String> {
        std::fs::create_dir_all(at).map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if out.status.success() {
            Ok(Self(at.to_path_buf()))
        } else {
            Err(String::from_utf8_lossy(&out.stderr).trim().to_string())
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_loses_nothing_acknowledged_and_brings_back_nothing_refused() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let fs = match Tmpfs::mount(&tmp.path().join("small"), "3m") {
        Ok(fs) => fs,
        Err(why) => {
            eprintln!(
                "SKIPPED: cannot mount a small tmpfs here ({why}); the fault-injection tests cover the same paths"
            );
            return;
        }
    };
    let filler = fs.0.join("filler");
    std::fs::write(&filler, vec![0u8; 1 << 20]).expect("filler");
    let shard = fs.0.join("shard");
    let shard_arg = shard.to_str().expect("utf8").to_string();
    let args = ["--sync", "always", "--segment-bytes", "65536", "--dir", &shard_arg];
    let (mut child, addr) = start(&args);
    let mut client = vlngpt_tests::connect_replay(&addr).await;

    let mut acked = BTreeSet::new();
    let mut refused = Vec::new();
    let mut seq = 0u64;
    // fill the disk, then keep trying for a while
    while refused.len() < 15 {
        seq += 1;
        assert!(seq < 2_000, "the disk never filled up");
        match insert_one(&mut client, bulky_insert("disk-test", seq, 24)).await {
            Ok(stored) => {
                assert!(stored);
                acked.insert(seq);
            }
            Err(status) => {
                assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
                refused.push(seq);
            }
        }
    }
    // space comes back: the shard moves on to a fresh segment by itself
    std::fs::remove_file(&filler).expect("free space");
    for _ in 0..20 {
        seq += 1;
        let stored = insert_one(&mut client, bulky_insert("disk-test", seq, 24)).await.expect("accepted again");
        assert!(stored);
        acked.insert(seq);
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();

    let (mut child, addr) = start(&args);
    let mut client = vlngpt_tests::connect_replay(&addr).await;
    let info = client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await.expect("info").into_inner();
    child.kill().expect("stop");
    let _ = child.wait();
    let log = vlngpt_replay::inspect::read_log(&shard).expect("read the log");
    let stored: BTreeSet<u64> = log.entries.iter().map(|e| e.record.sequence).collect();
    println!(
        "full disk: {} acknowledged, {} refused with UNAVAILABLE, {} stored after SIGKILL and restart, {} problems",
        acked.len(),
        refused.len(),
        stored.len(),
        log.problems()
    );
    assert_eq!(info.size, acked.len() as u64);
    assert_eq!(stored, acked, "exactly the acknowledged inserts are in the log");
    assert_eq!(log.entries.len(), acked.len(), "each once");
}

/// An `InsertRequest` with a large unknown field behind it.
#[derive(Clone, PartialEq, prost::Message)]
struct PaddedInsert {
    #[prost(uint32, tag = "1")]
    schema_version: u32,
    #[prost(string, tag = "2")]
    actor_id: String,
    #[prost(uint64, tag = "3")]
    sequence: u64,
    #[prost(bytes = "bytes", tag = "4")]
    trajectory: bytes::Bytes,
    #[prost(bytes = "vec", tag = "15")]
    padding: Vec<u8>,
}

fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("VmRSS")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn padded_inserts_do_not_pin_memory_beyond_what_is_accounted() {
    const PADDING: usize = 2 << 20;
    const ITEMS: u64 = 300;
    // the bound: the accounted bytes (small trajectories, well under 1 MiB) plus 64 MiB for
    // receive buffers and the allocator; before payloads were copied out of the receive
    // buffer, every stored item pinned its 2 MiB message (600 MiB here)
    const BOUND_MIB: u64 = 64;
    // glibc's dynamic mmap threshold would serve 2 MiB receive buffers from the heap after
    // the first is freed, and keep them resident once freed: a fixed threshold returns a
    // freed buffer to the system, so what stays resident is what something still holds
    let (mut child, addr) = vlngpt_tests::spawn_listening(
        Command::new(env!("CARGO_BIN_EXE_vlngpt"))
            .args(["replay", "serve", "--listen", "127.0.0.1:0", "--capacity-bytes", "4194304"])
            .env("MALLOC_MMAP_THRESHOLD_", "131072")
            .stderr(Stdio::inherit()),
    );
    let mut client = vlngpt_tests::connect_replay(&addr).await;
    for seq in 1..=20 {
        assert!(insert_one(&mut client, synthetic_insert("warmup", seq, 1, 6)).await.expect("warm-up"));
    }
    let before = rss_kib(child.id());
    let channel = tonic::transport::Channel::from_shared(addr.clone()).expect("uri").connect().await.expect("connect");
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.expect("ready");
    let requests: Vec<PaddedInsert> = (1..=ITEMS)
        .map(|seq| {
            let r = synthetic_insert("padder", seq, 1, 6);
            PaddedInsert {
                schema_version: r.schema_version,
                actor_id: r.actor_id,
                sequence: r.sequence,
                trajectory: r.trajectory,
                padding: vec![0x5a; PADDING],
            }
        })
        .collect();
    let codec = vlngpt_proto::grpc_codec::StrictCodec::<PaddedInsert, pb::InsertAck>::default();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/vlngpt.v1.Replay/Insert");
    let mut acks = grpc
        .streaming(tonic::Request::new(tokio_stream::iter(requests)), path, codec)
        .await
        .expect("open")
        .into_inner();
    let mut stored = 0;
    while let Some(ack) = acks.message().await.expect("ack") {
        stored += u64::from(ack.stored);
    }
    assert_eq!(stored, ITEMS);
    let info = client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await.expect("info").into_inner();
    let after = rss_kib(child.id());
    child.kill().expect("stop");
    let _ = child.wait();
    let growth_mib = after.saturating_sub(before) / 1024;
    println!(
        "padded inserts: {ITEMS} x {} MiB sent, {} items and {} bytes accounted, RSS {} -> {} MiB (+{growth_mib} MiB, bound {BOUND_MIB})",
        PADDING >> 20,
        info.size,
        info.bytes_in_memory,
        before / 1024,
        after / 1024
    );
    assert_eq!(info.size, ITEMS + 20);
    assert!(growth_mib < BOUND_MIB, "RSS grew by {growth_mib} MiB while {} bytes were accounted", info.bytes_in_memory);
}
