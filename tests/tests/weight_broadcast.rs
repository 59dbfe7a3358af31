//! Weight broadcast with a subscriber that stops reading: the others still receive every
//! new version complete (the stalled stream gives its send lane up), and the stalled one is
//! never sent a backlog of versions.

use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use vlngpt_learner::metrics::LearnerMetrics;
use vlngpt_learner::service::{LearnerService, LearnerShared};
use vlngpt_proto::pb::learner_server::LearnerServer;
use vlngpt_proto::weights::{run_subscriber, ReceivedWeights, WeightSnapshot};
use vlngpt_proto::{pb, MAX_MESSAGE_BYTES, SCHEMA_VERSION};

/// Version size: larger than the stream's flow-control window and socket buffers, so a
/// subscriber that stops reading really holds its stream up.
const MIB: usize = 24;

fn snapshot(version: u64, mib: usize) -> WeightSnapshot {
    // incompressible bytes, several chunks long (the stream does not decompress them)
    let mut x = version.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let data: Vec<u8> = (0..mib << 20)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    let data = Bytes::from(data);
    WeightSnapshot {
        version,
        step: version,
        dtype: "float32",
        crc32: crc32fast::hash(&data),
        raw_bytes: data.len(),
        data,
    }
}

async fn wait_for(rx: &mut watch::Receiver<Option<Arc<ReceivedWeights>>>, version: u64) {
    while rx.borrow().as_ref().is_none_or(|w| w.version < version) {
        rx.changed().await.expect("subscriber alive");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_subscriber_does_not_hold_up_the_others() {
    let cancel = CancellationToken::new();
    let shared = LearnerShared::new(LearnerMetrics::new(), cancel.clone());
    shared.publish(snapshot(1, MIB));
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = format!("http://{}", listener.local_addr().expect("addr"));
    let service = LearnerServer::new(LearnerService::new(shared.clone()))
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
        .max_decoding_message_size(MAX_MESSAGE_BYTES);
    let settings = vlngpt_proto::security::SecuritySettings::default()
        .server(&prometheus::Registry::new())
        .expect("insecure server");
    let c = cancel.clone();
    tokio::spawn(
        vlngpt_proto::transport::server(&settings).expect("server").add_service(service).serve_with_incoming_shutdown(
            vlngpt_proto::transport::incoming(listener),
            async move { c.cancelled().await },
        ),
    );

    // stalled subscribers, one more than there are send lanes, open a stream, read one
    // chunk and then nothing
    let mut stalled = Vec::new();
    for i in 0..=vlngpt_learner::service::lane_count() {
        let mut client =
            vlngpt_proto::weights::learner_client(&addr, Duration::from_secs(5), &Default::default()).expect("client");
        let mut stream = client
            .subscribe_weights(pb::SubscribeRequest {
                schema_version: SCHEMA_VERSION,
                actor_id: format!("stalled-{i}"),
                have_version: 0,
            })
            .await
            .expect("subscribe")
            .into_inner();
        let first = tokio::time::timeout(Duration::from_secs(30), stream.message())
            .await
            .expect("a stalled stream does not keep the others from starting")
            .expect("chunk")
            .expect("chunk");
        assert_eq!((first.version, first.index), (1, 0));
        stalled.push((client, stream));
    }

    let mut receivers = Vec::new();
    for i in 0..4 {
        let (tx, rx) = watch::channel(None);
        tokio::spawn(run_subscriber(addr.clone(), format!("actor-{i}"), tx, Default::default(), cancel.clone()));
        receivers.push(rx);
    }
    // the first subscriber's version-1 bytes stay held (as by an actor still loading them);
    // the others let go of theirs, so their version 3 is written into version 1's buffer
    let mut held = None;
    for version in 1..=3 {
        let snap = snapshot(version, MIB);
        let expected = snap.crc32;
        if version > 1 {
            shared.publish(snap);
        }
        for (i, rx) in receivers.iter_mut().enumerate() {
            tokio::time::timeout(Duration::from_secs(30), wait_for(rx, version))
                .await
                .expect("every reading subscriber gets the version despite the stalled one");
            let w = rx.borrow().clone().expect("weights");
            assert_eq!(w.data.len(), MIB << 20);
            assert_eq!(crc32fast::hash(&w.data), w.crc32, "complete and intact");
            assert_eq!(w.crc32, expected, "the bytes of version {version}");
            // from version 3 on, each is written into the buffer of the version two back
            assert_eq!(w.recycled, version == 3 && i > 0, "receiver {i}, version {version}");
            if i == 0 && version == 1 {
                // the bytes only, as an actor would keep a slice of them: the version's
                // record itself is let go
                held = Some(w.data.clone());
            }
        }
    }
    let held = held.expect("held");
    assert_eq!(crc32fast::hash(&held), snapshot(1, MIB).crc32, "bytes someone holds are never written over");
    // the stalled stream resumes: it finishes the version it was on, then gets the newest,
    // never the ones in between
    let (_client, mut stream) = stalled.pop().expect("a stalled stream");
    let mut versions = vec![1];
    while let Ok(Some(chunk)) = tokio::time::timeout(Duration::from_secs(10), stream.message()).await.expect("in time")
    {
        if versions.last() != Some(&chunk.version) {
            versions.push(chunk.version);
        }
        if chunk.version == 3 && chunk.index + 1 == chunk.count {
            break;
        }
    }
    assert_eq!(versions, vec![1, 3], "no backlog of versions");
    cancel.cancel();
}
