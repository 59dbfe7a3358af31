//! Runtime benchmarks: replay insert and sample throughput per shard over loopback gRPC
//! against the same store used in-process, and weight-broadcast time for the small and
//! paper presets to 1–32 subscribers, for a first version and in steady state.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use bytes::Bytes;
use prost::Message;
use serde_json::{json, Value};
use tch::nn::VarStore;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use vlngpt_learner::metrics::LearnerMetrics;
use vlngpt_learner::service::{LearnerService, LearnerShared};
use vlngpt_policy::config::{PolicyConfig, Preset};
use vlngpt_policy::model::VlnGpt;
use vlngpt_policy::trajectory::TrajectoryRecord;
use vlngpt_policy::weights::snapshot;
use vlngpt_proto::pb::learner_server::LearnerServer;
use vlngpt_proto::pb::replay_client::ReplayClient;
use vlngpt_proto::weights::run_subscriber;
use vlngpt_proto::{pb, MAX_MESSAGE_BYTES, SCHEMA_VERSION};
use vlngpt_replay::config::ShardConfig;
use vlngpt_replay::sampler::SamplerKind;
use vlngpt_replay::store::{Item, SampleSpec, Store};
use vlngpt_replay::wal::SyncPolicy;

fn record(seq: u64) -> TrajectoryRecord {
    vlngpt_replay::load::synthetic_trajectory("bench", seq, 1, 7)
}

fn request(seq: u64) -> pb::InsertRequest {
    let r = record(seq);
    pb::InsertRequest {
        schema_version: SCHEMA_VERSION,
        actor_id: r.actor_id.clone(),
        sequence: seq,
        trajectory: vlngpt_proto::codec::encode_trajectory(&r).into(),
        retry: false,
    }
}

async fn replay_bench(n: u64, sync: SyncPolicy, sample_batch: u32, sample_calls: usize) -> anyhow::Result<Value> {
    let requests: Vec<pb::InsertRequest> = (1..=n).map(request).collect();
    let bytes: usize = requests.iter().map(|r| r.trajectory.len()).sum();
    let raw: usize = (1..=n).map(|s| pb::Trajectory::from(&record(s)).encoded_len()).sum();

    // in process
    let dir = tempfile::tempdir()?;
    let config = ShardConfig { dir: Some(dir.path().join("inproc")), sync, capacity: n + 1, ..ShardConfig::default() };
    let (mut store, _) = Store::open(config)?;
    let start = Instant::now();
    for chunk in requests.chunks(128) {
        let items = chunk
            .iter()
            .map(|r| Ok((Item::from_insert(r)?, Bytes::from(r.encode_to_vec()))))
            .collect::<vlngpt_replay::Result<Vec<_>>>()?;
        store.insert_batch(items)?;
    }
    let inproc_insert = n as f64 / start.elapsed().as_secs_f64();
    let spec = SampleSpec {
        batch_size: sample_batch as usize,
        sampler: SamplerKind::LengthWeighted,
        current_version: 1,
        max_policy_lag: None,
    };
    let start = Instant::now();
    for _ in 0..sample_calls {
        std::hint::black_box(store.sample(&spec));
    }
    let inproc_sample = (sample_calls as f64 * f64::from(sample_batch)) / start.elapsed().as_secs_f64();
    drop(store);

    // over loopback gRPC
    let cancel = CancellationToken::new();
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = format!("http://{}", listener.local_addr()?);
    let config = ShardConfig { dir: Some(dir.path().join("grpc")), sync, capacity: n + 1, ..ShardConfig::default() };
    let server = tokio::spawn(vlngpt_replay::server::run(config, Default::default(), listener, None, cancel.clone()));
    let mut client = loop {
        let endpoint = vlngpt_proto::transport::endpoint(&addr, Duration::from_secs(5), &Default::default())
            .map_err(anyhow::Error::msg)?;
        if let Ok(ch) = endpoint.connect().await {
            break ReplayClient::new(ch).max_decoding_message_size(MAX_MESSAGE_BYTES);
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    let start = Instant::now();
    let mut acks = client.insert(tokio_stream::iter(requests)).await?.into_inner();
    let mut acked = 0u64;
    while let Some(a) = acks.message().await? {
        acked += u64::from(a.stored);
    }
    let grpc_insert_secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(acked == n, "only {acked} of {n} acknowledged");
    let start = Instant::now();
    let mut sampled = 0usize;
    let mut sampled_bytes = 0usize;
    for _ in 0..sample_calls {
        let r = client
            .sample(pb::SampleRequest {
                schema_version: SCHEMA_VERSION,
                batch_size: sample_batch,
                sampler: pb::Sampler::LengthWeighted as i32,
                current_version: 1,
                max_policy_lag: None,
                wait_ms: 1000,
            })
            .await?
            .into_inner();
        sampled += r.trajectories.len();
        sampled_bytes += r.trajectories.iter().map(|t| t.len()).sum::<usize>();
    }
    let grpc_sample_secs = start.elapsed().as_secs_f64();
    cancel.cancel();
    server.await??;
    let mean = bytes as f64 / n as f64;
    Ok(json!({
        "trajectories": n, "sync": format!("{sync:?}"), "mean_compressed_bytes": mean,
        "compression_ratio": raw as f64 / bytes as f64,
        "grpc_inserts_per_second": n as f64 / grpc_insert_secs,
        "grpc_insert_mb_per_second": bytes as f64 / grpc_insert_secs / 1e6,
        "inprocess_inserts_per_second": inproc_insert,
        "grpc_over_inprocess_insert": (n as f64 / grpc_insert_secs) / inproc_insert,
        "sample_batch": sample_batch,
        "grpc_samples_per_second": sampled as f64 / grpc_sample_secs,
        "grpc_sample_mb_per_second": sampled_bytes as f64 / grpc_sample_secs / 1e6,
        "inprocess_samples_per_second": inproc_sample,
        "target_inserts_per_second": 20_000, "target_samples_per_second": 50_000,
    }))
}

/// Seconds until every subscriber holds a newly published version: the first one after
/// the subscribers' initial version (written into fresh memory) and the one after that
/// (written into the buffer of the version two back, as in a long run), its bytes, and how
/// many subscribers did write that second one into a recycled buffer.
async fn broadcast_bench(preset: Preset, subscribers: usize, half: bool) -> anyhow::Result<([f64; 2], usize, usize)> {
    let config = PolicyConfig::preset(preset, 384, 768);
    let vs = VarStore::new(tch::Device::Cpu);
    let _model = VlnGpt::new(&vs.root(), &config);
    let cancel = CancellationToken::new();
    let shared = LearnerShared::new(LearnerMetrics::new(), cancel.clone());
    let first = snapshot(&vs, 1, 0, half, 1)?;
    shared.publish(first);
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = format!("http://{}", listener.local_addr()?);
    let service = LearnerServer::new(LearnerService::new(shared.clone()))
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
        .max_decoding_message_size(MAX_MESSAGE_BYTES);
    let c = cancel.clone();
    let insecure = vlngpt_proto::security::SecuritySettings::default()
        .server(&prometheus::Registry::new())
        .map_err(anyhow::Error::msg)?;
    let server = tokio::spawn(
        vlngpt_proto::transport::server(&insecure)
            .map_err(anyhow::Error::msg)?
            .add_service(service)
            .serve_with_incoming_shutdown(
                vlngpt_proto::transport::incoming(listener),
                async move { c.cancelled().await },
            ),
    );
    let mut receivers = Vec::new();
    for i in 0..subscribers {
        let (tx, rx) = watch::channel(None);
        tokio::spawn(run_subscriber(addr.clone(), format!("bench-{i}"), tx, Default::default(), cancel.clone()));
        receivers.push(rx);
    }
    for rx in &mut receivers {
        while rx.borrow().as_ref().is_none_or(|w: &Arc<_>| w.version < 1) {
            rx.changed().await?;
        }
    }
    let mut secs = [0.0; 2];
    let mut bytes = 0;
    for (i, version) in [2, 3].into_iter().enumerate() {
        let snap = snapshot(&vs, version, 0, half, 1)?;
        bytes = snap.data.len();
        let start = Instant::now();
        shared.publish(snap);
        for rx in &mut receivers {
            while rx.borrow().as_ref().is_none_or(|w| w.version < version) {
                rx.changed().await?;
            }
        }
        secs[i] = start.elapsed().as_secs_f64();
    }
    let recycled = receivers.iter().filter(|rx| rx.borrow().as_ref().is_some_and(|w| w.recycled)).count();
    cancel.cancel();
    let _ = server.await;
    Ok((secs, bytes, recycled))
}

/// Runs the runtime benchmarks; prints and returns JSON.
pub fn run(trajectories: u64) -> anyhow::Result<Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("runtime")?;
    rt.block_on(async {
        let mut replay = Vec::new();
        for sync in [SyncPolicy::Never, SyncPolicy::Always] {
            let r = replay_bench(trajectories, sync, 256, 200).await?;
            println!(
                "replay ({:?} sync, {} trajectories of {:.0} B, ratio {:.1}): inserts {:.0}/s ({:.1} MB/s) over gRPC vs {:.0}/s in process; samples {:.0}/s ({:.1} MB/s) over gRPC vs {:.0}/s in process",
                sync,
                trajectories,
                r["mean_compressed_bytes"].as_f64().unwrap_or(0.0),
                r["compression_ratio"].as_f64().unwrap_or(0.0),
                r["grpc_inserts_per_second"].as_f64().unwrap_or(0.0),
                r["grpc_insert_mb_per_second"].as_f64().unwrap_or(0.0),
                r["inprocess_inserts_per_second"].as_f64().unwrap_or(0.0),
                r["grpc_samples_per_second"].as_f64().unwrap_or(0.0),
                r["grpc_sample_mb_per_second"].as_f64().unwrap_or(0.0),
                r["inprocess_samples_per_second"].as_f64().unwrap_or(0.0),
            );
            replay.push(r);
        }
        let mut broadcast = serde_json::Map::new();
        for (name, preset, half) in
            [("small", Preset::Small, false), ("paper", Preset::Paper, false), ("paper_f16", Preset::Paper, true)]
        {
            let mut rows = serde_json::Map::new();
            // every subscriber holds two versions while the second arrives: 32 paper f32
            // subscribers in one process would need ~21 GB here (on a cluster each actor
            // is its own pod)
            let counts: &[usize] = if name == "paper" { &[1, 4, 8, 16] } else { &[1, 4, 8, 16, 32] };
            let mut one_stream = None;
            for &n in counts {
                let ([cold, steady], bytes, recycled) = broadcast_bench(preset, n, half).await?;
                // the loopback limit: the bytes to deliver at the rate one large gRPC stream
                // (one subscriber, in steady state) reaches in this run
                let single = *one_stream.get_or_insert(steady);
                let limit = single * n as f64;
                println!(
                    "weight broadcast ({name}, {:.1} MB compressed) to {n} subscriber(s): {steady:.3} s in steady state ({:.2}x the loopback limit of {limit:.3} s, one stream at {:.0} MB/s); first version into fresh memory {cold:.3} s; {recycled} of {n} wrote the second into a recycled buffer",
                    bytes as f64 / 1e6,
                    steady / limit,
                    bytes as f64 / single / 1e6
                );
                rows.insert(
                    n.to_string(),
                    json!({
                        "steady_seconds": steady, "first_version_seconds": cold, "recycled_subscribers": recycled,
                        "compressed_bytes": bytes,
                        "loopback_limit_seconds": limit, "over_limit": steady / limit,
                    }),
                );
            }
            broadcast.insert(name.to_string(), Value::Object(rows));
        }
        Ok(json!({
            "replay": replay, "broadcast": broadcast,
            "targets_seconds": { "paper_8": 3.0, "paper_32": 12.0, "paper_f16_32": 6.0 },
        }))
    })
}
