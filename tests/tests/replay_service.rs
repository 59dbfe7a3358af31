//! The replay service over loopback gRPC: malformed, corrupted, oversized and
//! wrong-version messages are refused with precise statuses while everything accepted
//! before them is kept and other clients are served; the rate limiter makes samples wait
//! (and time out with a reason) and wakes them on inserts; `/metrics` reports the shard.

use std::time::{Duration, Instant};

use bytes::Bytes;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use vlngpt_proto::pb::replay_client::ReplayClient;
use vlngpt_proto::{pb, SCHEMA_VERSION};
use vlngpt_replay::config::ShardConfig;
use vlngpt_replay::rate_limiter::RateLimiterConfig;
use vlngpt_tests::{bulky_insert, synthetic_insert, synthetic_record};

async fn serve(config: ShardConfig, cancel: &CancellationToken) -> (ReplayClient<tonic::transport::Channel>, String) {
    let (client, metrics_addr, _) = serve_at(config, cancel).await;
    (client, metrics_addr)
}

/// [`serve`], also returning the shard's address (for clients on connections of their own).
async fn serve_at(
    config: ShardConfig,
    cancel: &CancellationToken,
) -> (ReplayClient<tonic::transport::Channel>, String, String) {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let metrics = TcpListener::bind("127.0.0.1:0").await.expect("bind metrics");
    let addr = format!("http://{}", listener.local_addr().expect("addr"));
    let metrics_addr = metrics.local_addr().expect("addr").to_string();
    tokio::spawn(vlngpt_replay::server::run(config, Default::default(), listener, Some(metrics), cancel.clone()));
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Ok(c) = ReplayClient::connect(addr.clone()).await {
            return (c, metrics_addr, addr);
        }
        assert!(Instant::now() < deadline, "server did not start");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn insert(seq: u64) -> pb::InsertRequest {
    synthetic_insert("client-a", seq, 3, 5)
}

async fn run_stream(
    client: &mut ReplayClient<tonic::transport::Channel>,
    requests: Vec<pb::InsertRequest>,
) -> (Vec<pb::InsertAck>, Option<tonic::Status>) {
    let mut stream = client.insert(tokio_stream::iter(requests)).await.expect("open").into_inner();
    let mut acks = Vec::new();
    loop {
        match stream.message().await {
            Ok(Some(a)) => acks.push(a),
            Ok(None) => return (acks, None),
            Err(s) => return (acks, Some(s)),
        }
    }
}

async fn size(client: &mut ReplayClient<tonic::transport::Channel>) -> u64 {
    client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await.expect("info").into_inner().size
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_messages_are_refused_and_nothing_accepted_is_lost() {
    let cancel = CancellationToken::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let (mut client, metrics_addr) =
        serve(ShardConfig { dir: Some(dir.path().to_path_buf()), ..ShardConfig::default() }, &cancel).await;

    // corrupted payload after two good ones
    let mut bad = insert(3);
    bad.trajectory = Bytes::from_static(b"\x28\xb5\x2f\xfd garbage");
    let (acks, status) = run_stream(&mut client, vec![insert(1), insert(2), bad, insert(4)]).await;
    assert_eq!(acks.iter().map(|a| a.sequence).collect::<Vec<_>>(), vec![1, 2]);
    let status = status.expect("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(status.message().contains("(client-a, 3)") && status.message().contains("zstd"), "{}", status.message());
    assert_eq!(size(&mut client).await, 2);

    // a well-formed trajectory whose fields are invalid (action beyond its candidates)
    let mut r = synthetic_record("client-a", 5, 3, 2);
    r.steps[1].action = 9;
    let mut invalid = insert(5);
    invalid.trajectory = vlngpt_proto::codec::encode_trajectory(&r).into();
    let (_, status) = run_stream(&mut client, vec![invalid]).await;
    let status = status.expect("refused");
    assert!(status.message().contains("steps[1].action"), "{}", status.message());

    // another schema version
    let mut other = insert(6);
    other.schema_version = 99;
    let (_, status) = run_stream(&mut client, vec![other]).await;
    assert_eq!(status.expect("refused").code(), tonic::Code::FailedPrecondition);

    // oversized message: over the 4 MiB limit
    let mut huge = insert(7);
    huge.trajectory = Bytes::from(vec![7u8; 5 * 1024 * 1024]);
    let (_, status) = run_stream(&mut client, vec![huge]).await;
    let code = status.expect("refused").code();
    assert!(
        matches!(code, tonic::Code::OutOfRange | tonic::Code::ResourceExhausted | tonic::Code::Internal),
        "{code:?}"
    );

    // bad sample requests
    let e = client
        .sample(pb::SampleRequest { schema_version: SCHEMA_VERSION, batch_size: 0, ..Default::default() })
        .await
        .expect_err("batch 0");
    assert!(e.message().contains("batch_size"), "{}", e.message());
    let e = client
        .sample(pb::SampleRequest { schema_version: SCHEMA_VERSION, batch_size: 1, sampler: 42, ..Default::default() })
        .await
        .expect_err("sampler 42");
    assert!(e.message().contains("sampler"), "{}", e.message());

    // the server still serves, and a retry of stored items is a duplicate
    let (acks, status) = run_stream(&mut client, vec![insert(2), insert(8)]).await;
    assert!(status.is_none());
    assert_eq!(acks.iter().map(|a| (a.sequence, a.stored)).collect::<Vec<_>>(), vec![(2, false), (8, true)]);
    assert_eq!(size(&mut client).await, 3);
    let sample = client
        .sample(pb::SampleRequest {
            schema_version: SCHEMA_VERSION,
            batch_size: 16,
            sampler: pb::Sampler::LengthWeighted as i32,
            current_version: 5,
            max_policy_lag: Some(2),
            wait_ms: 100,
        })
        .await
        .expect("sample")
        .into_inner();
    assert_eq!(sample.trajectories.len(), 16);
    assert!(sample.policy_lags.iter().all(|&l| l == 2));

    // /metrics
    let body = http_get(&metrics_addr, "/metrics").await;
    assert!(
        body.contains("vlngpt_replay_inserts_total") && body.contains("vlngpt_replay_rejected_messages_total"),
        "{body}"
    );
    assert!(body.contains("vlngpt_replay_sampled_policy_lag_bucket"), "{body}");
    cancel.cancel();
}

async fn http_get(addr: &str, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect metrics");
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").as_bytes())
        .await
        .expect("write");
    let mut out = String::new();
    s.read_to_string(&mut out).await.expect("read");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rate_limiter_holds_samples_until_inserts_arrive() {
    let cancel = CancellationToken::new();
    let rate = RateLimiterConfig { min_size: 3, samples_per_insert: Some(2.0), error_buffer: 4.0 };
    let (mut client, _) = serve(ShardConfig { rate, ..ShardConfig::default() }, &cancel).await;
    let sample = |wait_ms: u32, n: u32| pb::SampleRequest {
        schema_version: SCHEMA_VERSION,
        batch_size: n,
        sampler: pb::Sampler::Uniform as i32,
        current_version: 3,
        max_policy_lag: None,
        wait_ms,
    };
    // below min_size: the sample waits its full deadline and says why
    let started = Instant::now();
    let e = client.sample(sample(300, 1)).await.expect_err("too few");
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
    assert!(e.message().contains("min_size 3"), "{}", e.message());
    assert!(started.elapsed() >= Duration::from_millis(300));
    // a waiting sample is woken by the inserts that make it possible
    let mut waiter = client.clone();
    let pending = tokio::spawn(async move { waiter.sample(sample(10_000, 2)).await });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (acks, _) = run_stream(&mut client, vec![insert(1), insert(2), insert(3)]).await;
    assert_eq!(acks.len(), 3);
    let got = pending.await.expect("join").expect("granted after the inserts");
    assert_eq!(got.into_inner().trajectories.len(), 2);
    // a batch the error buffer can never grant is refused at once
    let e = client.sample(sample(100, 9)).await.expect_err("impossible batch");
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    // spi 2: after 3 inserts (diff 6) and 2 samples (diff 4 = min_diff 2 + ...): sampling
    // down to min_diff works, further samples wait for inserts
    let ok = client.sample(sample(100, 2)).await.expect("within the buffer");
    assert_eq!(ok.into_inner().trajectories.len(), 2);
    let e = client.sample(sample(200, 1)).await.expect_err("ratio reached");
    assert!(e.message().contains("rate limiter"), "{}", e.message());
    let info = client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await.expect("info").into_inner();
    assert!(info.sample_waits >= 2, "{info:?}");
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_insert_streams_are_closed_and_their_slots_freed() {
    let cancel = CancellationToken::new();
    let config = ShardConfig { max_insert_streams: 3, insert_idle_timeout_ms: 300, ..ShardConfig::default() };
    let (mut client, metrics_addr) = serve(config, &cancel).await;
    // a client that opens every slot and sends nothing
    let mut silent = Vec::new();
    for _ in 0..3 {
        let s = client.insert(futures::stream::pending::<pb::InsertRequest>()).await.expect("slot").into_inner();
        silent.push(s);
    }
    let refused = client.insert(tokio_stream::iter(vec![insert(1)])).await.expect_err("no slot left");
    assert_eq!(refused.code(), tonic::Code::ResourceExhausted);
    for mut s in silent {
        let status = s.message().await.expect_err("closed for idleness");
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded);
        assert!(status.message().contains("idle"), "{}", status.message());
    }
    // the slots are free again: an actor gets in
    let started = Instant::now();
    loop {
        match client.insert(tokio_stream::iter(vec![insert(1)])).await {
            Ok(resp) => {
                let ack = resp.into_inner().message().await.expect("ack").expect("one ack");
                assert!(ack.stored);
                break;
            }
            Err(s) => {
                assert_eq!(s.code(), tonic::Code::ResourceExhausted);
                assert!(started.elapsed() < Duration::from_secs(5), "slots were never freed");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
    let body = http_get(&metrics_addr, "/metrics").await;
    assert!(body.contains("vlngpt_replay_idle_insert_streams_closed_total{shard=\"replay-0\"} 3"), "{body}");
    assert!(http_get(&metrics_addr, "/livez").await.contains("ok"));
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn samples_and_scans_of_large_items_stay_under_the_message_limit() {
    let cancel = CancellationToken::new();
    let addr = client_endpoint(&cancel, ShardConfig::default()).await;
    let mut client = connect(&addr).await;
    let items: Vec<pb::InsertRequest> = (1..=12).map(|s| bulky_insert("client-big", s, 700)).collect();
    let bytes: usize = items.iter().map(|i| i.trajectory.len()).sum();
    assert!(bytes > 2 * vlngpt_proto::MAX_MESSAGE_BYTES, "{bytes} bytes in all");
    let (acks, status) = run_stream(&mut client, items).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(acks.len(), 12);
    // one raw request gets what fits, without an error
    let resp = client
        .sample(pb::SampleRequest { schema_version: SCHEMA_VERSION, batch_size: 12, ..Default::default() })
        .await
        .expect("sample under the limit")
        .into_inner();
    assert!(!resp.trajectories.is_empty() && resp.trajectories.len() < 12, "{}", resp.trajectories.len());
    // the learner's client asks again for the rest
    let security = vlngpt_proto::security::ClientSecurity::default();
    let shards = vlngpt_replay::client::ShardSet::new(std::slice::from_ref(&addr), Duration::from_secs(20), &security)
        .expect("shard set");
    let (got, errors) = shards.sample(12, pb::Sampler::Uniform, 1, None, Duration::from_millis(100)).await;
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(got.len(), 12);
    // scans page by bytes
    let inspector =
        vlngpt_replay::client::ShardInspector::new(&addr, Duration::from_secs(20), &security).expect("inspector");
    let all = inspector.scan(&Default::default()).await.expect("scan");
    assert_eq!(all.len(), 12);
    cancel.cancel();
}

async fn connect(addr: &str) -> ReplayClient<tonic::transport::Channel> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Ok(c) = ReplayClient::connect(addr.to_string()).await {
            return c;
        }
        assert!(Instant::now() < deadline, "server did not start");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn client_endpoint(cancel: &CancellationToken, config: ShardConfig) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = format!("http://{}", listener.local_addr().expect("addr"));
    tokio::spawn(vlngpt_replay::server::run(config, Default::default(), listener, None, cancel.clone()));
    addr
}

/// Bytes that are not a valid `InsertRequest`: field 2 (the actor id, a string) holding
/// invalid UTF-8.
#[derive(Clone, PartialEq, prost::Message)]
struct NotAnInsert {
    #[prost(uint32, tag = "1")]
    schema_version: u32,
    #[prost(bytes = "vec", tag = "2")]
    actor_id: Vec<u8>,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_protobuf_is_an_invalid_argument() {
    let cancel = CancellationToken::new();
    let addr = client_endpoint(&cancel, ShardConfig::default()).await;
    drop(connect(&addr).await);
    let channel = tonic::transport::Channel::from_shared(addr.clone()).expect("uri").connect().await.expect("connect");
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.expect("ready");
    let bad = NotAnInsert { schema_version: SCHEMA_VERSION, actor_id: vec![0xff, 0xfe, 0xfd] };
    let codec = vlngpt_proto::grpc_codec::StrictCodec::<NotAnInsert, pb::InsertAck>::default();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/vlngpt.v1.Replay/Insert");
    let status = match grpc.streaming(tonic::Request::new(tokio_stream::iter(vec![bad.clone()])), path, codec).await {
        Ok(resp) => resp.into_inner().message().await.expect_err("refused"),
        Err(s) => s,
    };
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("InsertRequest"), "{}", status.message());
    grpc.ready().await.expect("ready");
    let codec = vlngpt_proto::grpc_codec::StrictCodec::<NotAnInsert, pb::SampleResponse>::default();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/vlngpt.v1.Replay/Sample");
    let status = grpc.unary(tonic::Request::new(bad), path, codec).await.expect_err("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("SampleRequest"), "{}", status.message());
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learner_client_samples_in_one_round_trip_per_batch() {
    let cancel = CancellationToken::new();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let metrics = TcpListener::bind("127.0.0.1:0").await.expect("bind metrics");
    let addr = format!("http://{}", listener.local_addr().expect("addr"));
    let metrics_addr = metrics.local_addr().expect("addr").to_string();
    tokio::spawn(vlngpt_replay::server::run(
        ShardConfig::default(),
        Default::default(),
        listener,
        Some(metrics),
        cancel.clone(),
    ));
    let mut client = connect(&addr).await;
    let (acks, _) = run_stream(&mut client, (1..=10).map(insert).collect()).await;
    assert_eq!(acks.len(), 10);
    let shards = vlngpt_replay::client::ShardSet::new(
        std::slice::from_ref(&addr),
        Duration::from_secs(5),
        &vlngpt_proto::security::ClientSecurity::default(),
    )
    .expect("shard set");
    for _ in 0..5 {
        let (got, errors) = shards.sample(4, pb::Sampler::Uniform, 3, None, Duration::from_millis(100)).await;
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(got.len(), 4);
    }
    let body = http_get(&metrics_addr, "/metrics").await;
    let infos: u64 = body
        .lines()
        .find(|l| l.starts_with("vlngpt_replay_info_requests_total"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .expect("info counter");
    assert_eq!(infos, 1, "sizes come from sample responses after the first batch");
    cancel.cancel();
}

/// Acks of `requests` sent one every `gap` on a new stream, until the stream ends.
async fn trickle(
    client: &mut ReplayClient<tonic::transport::Channel>,
    requests: Vec<pb::InsertRequest>,
    gap: Duration,
) -> (Vec<pb::InsertAck>, Option<tonic::Status>) {
    let stream = async_stream_of(requests, gap);
    let mut acks_stream = match client.insert(stream).await {
        Ok(r) => r.into_inner(),
        Err(s) => return (Vec::new(), Some(s)),
    };
    let mut acks = Vec::new();
    loop {
        match acks_stream.message().await {
            Ok(Some(a)) => acks.push(a),
            Ok(None) => return (acks, None),
            Err(s) => return (acks, Some(s)),
        }
    }
}

fn async_stream_of(
    requests: Vec<pb::InsertRequest>,
    gap: Duration,
) -> impl futures::Stream<Item = pb::InsertRequest> + Send + 'static {
    use futures::StreamExt as _;
    futures::stream::unfold(requests.into_iter(), move |mut it| async move {
        let next = it.next()?;
        tokio::time::sleep(gap).await;
        Some((next, it))
    })
    .chain(futures::stream::pending())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicates_do_not_keep_an_insert_stream_open() {
    let cancel = CancellationToken::new();
    let config = ShardConfig { insert_idle_timeout_ms: 600, ..ShardConfig::default() };
    let (mut client, _) = serve(config, &cancel).await;
    // one new insert, then the same one again every 100 ms
    let requests: Vec<pb::InsertRequest> = std::iter::once(insert(1)).chain((0..40).map(|_| insert(1))).collect();
    let started = Instant::now();
    let (acks, status) = trickle(&mut client, requests, Duration::from_millis(100)).await;
    let status = status.expect("closed");
    assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(3), "held open for {:?} by duplicates", started.elapsed());
    assert!(acks[0].stored && acks[1..].iter().all(|a| !a.stored), "{acks:?}");
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hostile_client_cannot_hold_the_slots_real_actors_need() {
    let cancel = CancellationToken::new();
    // the default settings: 1,024 slots, 60 s idle timeout
    let (mut hostile, _, addr) = serve_at(ShardConfig::default(), &cancel).await;
    let mut held = Vec::new();
    let mut refused = Vec::new();
    for i in 0..32u64 {
        // idle streams, and streams trickling duplicates of one actor id
        let stream: std::pin::Pin<Box<dyn futures::Stream<Item = pb::InsertRequest> + Send>> = if i % 4 == 0 {
            Box::pin(futures::stream::pending())
        } else {
            Box::pin(async_stream_of(vec![synthetic_insert("hostile", 1, 3, 5); 1000], Duration::from_millis(50)))
        };
        match hostile.insert(stream).await {
            Ok(r) => held.push(r.into_inner()),
            Err(s) => refused.push(s),
        }
    }
    let defaults = ShardConfig::default();
    assert_eq!(held.len(), defaults.max_streams_per_peer, "one connection holds a bounded number of streams");
    assert_eq!(refused.len(), 32 - defaults.max_streams_per_peer);
    for s in &refused {
        assert_eq!(s.code(), tonic::Code::ResourceExhausted);
        assert!(s.message().contains("connection") && s.message().contains("--max-streams-per-peer"), "{s:?}");
    }
    // the duplicate tricklers share one actor id: those beyond its limit are ended, naming it
    let mut ended = 0;
    let mut tricklers = 0;
    for (i, s) in held.iter_mut().enumerate() {
        if i % 4 == 0 {
            continue;
        }
        tricklers += 1;
        if let Ok(Err(status)) = tokio::time::timeout(Duration::from_millis(800), s.message()).await {
            assert_eq!(status.code(), tonic::Code::ResourceExhausted);
            assert!(status.message().contains("actor 'hostile'"), "{status:?}");
            ended += 1;
        }
    }
    assert_eq!(ended, tricklers - defaults.max_streams_per_actor, "{tricklers} streams of one actor id");
    // a real actor, on a connection of its own, is served at once
    let started = Instant::now();
    let mut actor = ReplayClient::connect(addr).await.expect("connect");
    let (acks, status) = run_stream(&mut actor, vec![insert(1), insert(2)]).await;
    assert!(status.is_none(), "{status:?}");
    assert!(acks.iter().all(|a| a.stored) && acks.len() == 2, "{acks:?}");
    assert!(started.elapsed() < Duration::from_secs(2), "served after {:?}", started.elapsed());
    drop(held);
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_order_sequences_are_stored_and_absurd_ones_refused_by_name() {
    let cancel = CancellationToken::new();
    let (mut client, _) = serve(ShardConfig::default(), &cancel).await;
    let (acks, status) = run_stream(&mut client, [5, 3, 4, 6].map(insert).into()).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(
        acks.iter().map(|a| (a.sequence, a.stored)).collect::<Vec<_>>(),
        [(5, true), (3, true), (4, true), (6, true)]
    );
    assert_eq!(size(&mut client).await, 4, "every acknowledged insert is stored");
    let (acks, status) = run_stream(&mut client, vec![insert(4), insert(u64::MAX), insert(7)]).await;
    assert_eq!(acks.iter().map(|a| (a.sequence, a.stored)).collect::<Vec<_>>(), [(4, false)]);
    let status = status.expect("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(status.message().contains("sequence"), "{}", status.message());
    // the actor is not locked out
    let (acks, status) = run_stream(&mut client, vec![insert(7)]).await;
    assert!(status.is_none() && acks[0].stored, "{acks:?} {status:?}");
    // far below the window: refused in its acknowledgement, never taken for a duplicate,
    // and the stream goes on
    let (acks, status) = run_stream(&mut client, vec![insert(5000), insert(2), insert(5001)]).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(
        acks.iter().map(|a| (a.sequence, a.stored)).collect::<Vec<_>>(),
        [(5000, true), (2, false), (5001, true)]
    );
    assert!(acks[0].refused.is_empty() && acks[2].refused.is_empty());
    assert!(acks[1].refused.contains("InsertRequest.sequence") && acks[1].refused.contains("5000"), "{:?}", acks[1]);
    let info = client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await.expect("info").into_inner();
    assert!(info.log_writable && info.log_error.is_empty());
    assert!(info.decoded_bytes > info.bytes_in_memory, "{info:?}");
    cancel.cancel();
}
