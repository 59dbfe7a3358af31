//! Transport security over loopback gRPC with real certificates: a shard serving TLS with
//! a token accepts only calls that present both; calls with no token or the wrong one get
//! `Unauthenticated`, never reach the handlers and are counted; clients that trust another
//! CA, or speak plain text, cannot connect; oversized messages are refused; per-actor
//! insert rates and open insert streams are capped without losing accepted data.

use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use vlngpt_proto::pb::replay_client::ReplayClient;
use vlngpt_proto::security::{AuthChannel, SecuritySettings};
use vlngpt_proto::{pb, SCHEMA_VERSION};
use vlngpt_replay::config::ShardConfig;
use vlngpt_tests::{synthetic_insert, write_test_certs, TestCerts};

const TOKEN: &str = "correct-horse-battery-staple";

struct Shard {
    addr: String,
    metrics: String,
}

async fn serve(config: ShardConfig, security: SecuritySettings, cancel: &CancellationToken) -> Shard {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let metrics = TcpListener::bind("127.0.0.1:0").await.expect("bind metrics");
    let shard = Shard {
        addr: format!("localhost:{}", listener.local_addr().expect("addr").port()),
        metrics: metrics.local_addr().expect("addr").to_string(),
    };
    tokio::spawn(vlngpt_replay::server::run(config, security, listener, Some(metrics), cancel.clone()));
    shard
}

fn client(addr: &str, security: &SecuritySettings) -> ReplayClient<AuthChannel> {
    let client_security = security.client().expect("client security");
    vlngpt_replay::client::client(
        vlngpt_replay::client::channel(addr, Duration::from_secs(5), &client_security).expect("channel"),
    )
}

/// Info, retried while the server starts; returns the last outcome.
async fn info(client: &mut ReplayClient<AuthChannel>) -> Result<pb::InfoResponse, tonic::Status> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let mut req = tonic::Request::new(pb::InfoRequest { schema_version: SCHEMA_VERSION });
        req.set_timeout(Duration::from_secs(5));
        match client.info(req).await {
            Err(s) if s.code() == tonic::Code::Unavailable && Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            other => return other.map(tonic::Response::into_inner),
        }
    }
}

fn insert(actor: &str, seq: u64) -> pb::InsertRequest {
    synthetic_insert(actor, seq, 3, 5)
}

async fn insert_all(
    client: &mut ReplayClient<AuthChannel>,
    requests: Vec<pb::InsertRequest>,
) -> (usize, Option<tonic::Status>) {
    let mut stream = match client.insert(tokio_stream::iter(requests)).await {
        Ok(s) => s.into_inner(),
        Err(s) => return (0, Some(s)),
    };
    let mut acks = 0;
    loop {
        match stream.message().await {
            Ok(Some(_)) => acks += 1,
            Ok(None) => return (acks, None),
            Err(s) => return (acks, Some(s)),
        }
    }
}

async fn scrape(addr: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect metrics");
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.expect("request");
    let mut body = String::new();
    s.read_to_string(&mut body).await.expect("read");
    body
}

fn secured(certs: &TestCerts, token: Option<&str>) -> SecuritySettings {
    SecuritySettings {
        tls_cert: Some(certs.cert.clone()),
        tls_key: Some(certs.key.clone()),
        tls_ca: Some(certs.ca.clone()),
        tls_domain: None,
        token: token.map(str::to_string),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_token_guard_every_call() {
    let cancel = CancellationToken::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let certs = write_test_certs(&dir.path().join("good"), &["localhost"]);
    let other_ca = write_test_certs(&dir.path().join("other"), &["localhost"]);
    let server_settings = secured(&certs, Some(TOKEN));
    let shard = serve(
        ShardConfig { dir: Some(dir.path().join("segments")), ..ShardConfig::default() },
        server_settings.clone(),
        &cancel,
    )
    .await;

    // the right CA and token: served
    let mut good = client(&shard.addr, &server_settings);
    assert_eq!(info(&mut good).await.expect("authorised info").size, 0);
    let (acks, status) = insert_all(&mut good, vec![insert("a", 1), insert("a", 2)]).await;
    assert_eq!((acks, status.map(|s| s.code())), (2, None));

    // no token, and a wrong one: Unauthenticated, for unary calls, streams and health
    let mut anonymous = client(&shard.addr, &secured(&certs, None));
    let status = info(&mut anonymous).await.expect_err("no token");
    assert_eq!(status.code(), tonic::Code::Unauthenticated, "{status}");
    let (acks, status) = insert_all(&mut anonymous, vec![insert("a", 3)]).await;
    assert_eq!(acks, 0);
    assert_eq!(status.expect("refused").code(), tonic::Code::Unauthenticated);
    let mut health = tonic_health::pb::health_client::HealthClient::new(
        vlngpt_proto::transport::channel(
            &shard.addr,
            Duration::from_secs(5),
            &secured(&certs, None).client().expect("c"),
        )
        .expect("channel"),
    );
    let status = health.check(tonic_health::pb::HealthCheckRequest::default()).await.expect_err("health needs a token");
    assert_eq!(status.code(), tonic::Code::Unauthenticated);
    let mut wrong = client(&shard.addr, &secured(&certs, Some("correct-horse-battery-stapler")));
    let status = info(&mut wrong).await.expect_err("wrong token");
    assert_eq!(status.code(), tonic::Code::Unauthenticated, "{status}");

    // a client that trusts another CA, and a plain-text client, never get a session
    let mut distrustful =
        client(&shard.addr, &SecuritySettings { tls_ca: Some(other_ca.ca.clone()), ..secured(&certs, Some(TOKEN)) });
    let mut req = tonic::Request::new(pb::InfoRequest { schema_version: SCHEMA_VERSION });
    req.set_timeout(Duration::from_secs(5));
    let status = distrustful.info(req).await.expect_err("wrong CA");
    assert_ne!(status.code(), tonic::Code::Ok);
    assert_ne!(status.code(), tonic::Code::Unauthenticated, "the handshake must fail before any call: {status}");
    let mut plain = client(&shard.addr, &SecuritySettings { token: Some(TOKEN.into()), ..SecuritySettings::default() });
    let mut req = tonic::Request::new(pb::InfoRequest { schema_version: SCHEMA_VERSION });
    req.set_timeout(Duration::from_secs(5));
    assert!(plain.info(req).await.is_err(), "plain text must not be served by a TLS shard");

    // an oversized message, even with the token, is refused and nothing is lost
    let mut big = insert("a", 4);
    big.trajectory = vec![0u8; vlngpt_proto::MAX_MESSAGE_BYTES + 1024].into();
    // (a client without the shared encoding limit, so the server is what refuses it)
    let mut unlimited = good.clone().max_encoding_message_size(usize::MAX);
    let (acks, status) = insert_all(&mut unlimited, vec![insert("a", 3), big]).await;
    let status = status.expect("oversized refused");
    assert!(
        matches!(
            status.code(),
            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted | tonic::Code::InvalidArgument
        ),
        "{status}"
    );
    assert!(acks <= 1);
    let after = info(&mut good).await.expect("info");
    assert_eq!(after.size, 2 + acks as u64, "everything acknowledged is kept, nothing rejected got in");

    let text = scrape(&shard.metrics).await;
    let count = |reason: &str| -> u64 {
        let key = format!("vlngpt_replay_rpc_rejected_total{{reason=\"{reason}\"}} ");
        text.lines().find_map(|l| l.strip_prefix(key.as_str())).and_then(|v| v.trim().parse().ok()).unwrap_or(0)
    };
    assert_eq!(count("missing_token"), 3, "{text}");
    assert_eq!(count("wrong_token"), 1, "{text}");
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_runaway_actor_is_slowed_not_dropped_and_streams_are_capped() {
    let cancel = CancellationToken::new();
    let settings = SecuritySettings { token: Some(TOKEN.into()), ..SecuritySettings::default() };
    let shard = serve(
        ShardConfig { max_inserts_per_actor: Some(20.0), max_insert_streams: 1, ..ShardConfig::default() },
        settings.clone(),
        &cancel,
    )
    .await;
    let mut c = client(&shard.addr, &settings);
    info(&mut c).await.expect("up");
    let started = Instant::now();
    let (acks, status) = insert_all(&mut c, (1..=40).map(|s| insert("runaway", s)).collect()).await;
    assert_eq!((acks, status.map(|s| s.code())), (40, None), "every insert is acknowledged");
    // 20 pass as the burst; the other 20 need one second at 20/s
    assert!(started.elapsed() >= Duration::from_millis(900), "{:?}", started.elapsed());
    let text = scrape(&shard.metrics).await;
    assert!(!text.contains("vlngpt_replay_throttled_insert_batches_total{shard=\"replay-0\"} 0"), "{text}");

    // one stream held open: a second one is refused while it lasts
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::InsertRequest>(4);
    let mut first = c.clone();
    let held = tokio::spawn(async move { first.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await });
    tx.send(insert("other", 1)).await.expect("send");
    let mut held_stream = held.await.expect("task").expect("first stream").into_inner();
    assert!(held_stream.message().await.expect("ack").is_some());
    let (_, status) = insert_all(&mut c, vec![insert("other", 2)]).await;
    assert_eq!(status.expect("refused").code(), tonic::Code::ResourceExhausted);
    drop(tx);
    while let Ok(Some(_)) = held_stream.message().await {}
    // once it closed, streams are accepted again
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let (acks, status) = insert_all(&mut c, vec![insert("other", 2)]).await;
        if status.is_none() {
            assert_eq!(acks, 1);
            break;
        }
        assert!(Instant::now() < deadline, "streams not accepted after the first closed: {status:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    cancel.cancel();
}
