//! Replay at scale: one real `vlngpt-replay` shard process filled to 10k, 100k and 1M
//! trajectories over loopback gRPC by 8 concurrent actor streams, then measured in steady
//! state (FIFO eviction on): inserts/s, samples/s with p50/p99 latency (unbounded and
//! under a lag bound), resident bytes per stored trajectory (the process's RSS above its
//! RSS when empty), and the time to open (recover) its segment log. In the same run, the
//! in-process index is timed against the scan-based reference sampler it replaced
//! (weights of every eligible item, then a cumulative search) on the recovered store.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use rand::SeedableRng;
use serde_json::{json, Value};
use vlngpt_proto::pb::replay_client::ReplayClient;
use vlngpt_proto::{pb, MAX_MESSAGE_BYTES, SCHEMA_VERSION};
use vlngpt_replay::config::ShardConfig;
use vlngpt_replay::load::synthetic_trajectory;
use vlngpt_replay::sampler::{pick_weighted, weight, SamplerKind};
use vlngpt_replay::store::{SampleSpec, Store};

/// Concurrent actor streams filling the shard.
const ACTORS: u64 = 8;
/// Trajectories per policy version (versions rise as in a run).
const PER_VERSION: u64 = 1000;
/// Inserts measured in steady state, after the fill.
const STEADY_INSERTS: u64 = 20_000;
/// Sample calls per measurement, of [`SAMPLE_BATCH`] trajectories.
const SAMPLE_CALLS: usize = 300;
const SAMPLE_BATCH: u32 = 256;
/// The lag bound of the bounded measurement, in versions (~10 % of a 1M shard).
const LAG: u64 = 100;

fn request(actor: u64, seq: u64) -> pb::InsertRequest {
    let actor_id = format!("bench-actor-{actor}");
    let global = seq * ACTORS + actor;
    // versions rise with the insert order; lengths vary from 4 to 8 steps
    let record = synthetic_trajectory(&actor_id, seq, global / PER_VERSION, 4 + (global % 5) as usize);
    pb::InsertRequest {
        schema_version: SCHEMA_VERSION,
        actor_id,
        sequence: seq,
        trajectory: vlngpt_proto::codec::encode_trajectory(&record).into(),
        retry: false,
    }
}

fn rss_bytes(pid: u32) -> anyhow::Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .context("VmRSS missing")?;
    Ok(kb * 1024)
}

struct Shard {
    child: Child,
    addr: String,
}

impl Shard {
    fn start(dir: &Path, capacity: u64) -> anyhow::Result<Self> {
        let exe = std::env::current_exe()?.with_file_name("vlngpt-replay");
        if !exe.exists() {
            bail!(
                "{} not found: build it with `cargo build --release -p vlngpt-replay` (make bench does)",
                exe.display()
            );
        }
        let mut child = Command::new(&exe)
            .args(["--listen", "127.0.0.1:0", "--sync", "always", "--min-size", "1"])
            .arg("--dir")
            .arg(dir)
            .args(["--capacity", &capacity.to_string(), "--capacity-bytes", &(64u64 << 30).to_string()])
            .args(["--max-inserts-per-actor", "1000000000", "--error-buffer", "1e12"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", exe.display()))?;
        let stdout = child.stdout.take().context("stdout")?;
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line)?;
        let addr = line.rsplit(' ').next().map(str::trim).filter(|a| !a.is_empty()).context("no listen line")?;
        Ok(Self { addr: format!("http://{addr}"), child })
    }

    fn stop(mut self) -> anyhow::Result<()> {
        // SIGTERM: the shard syncs and exits
        Command::new("kill").arg(self.child.id().to_string()).status()?;
        self.child.wait()?;
        Ok(())
    }
}

async fn connect(addr: &str) -> anyhow::Result<ReplayClient<tonic::transport::Channel>> {
    let endpoint = vlngpt_proto::transport::endpoint(addr, Duration::from_secs(5), &Default::default())
        .map_err(anyhow::Error::msg)?;
    for _ in 0..500 {
        if let Ok(ch) = endpoint.connect().await {
            return Ok(ReplayClient::new(ch).max_decoding_message_size(MAX_MESSAGE_BYTES));
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    bail!("replay shard at {addr} did not answer")
}

/// Inserts `per_actor[a]` over one stream per actor, concurrently; returns seconds.
async fn insert_all(addr: &str, per_actor: Vec<Vec<pb::InsertRequest>>) -> anyhow::Result<f64> {
    let expected: usize = per_actor.iter().map(Vec::len).sum();
    let start = Instant::now();
    let mut tasks = Vec::new();
    for requests in per_actor {
        let mut client = connect(addr).await?;
        tasks.push(tokio::spawn(async move {
            let mut acks = client.insert(tokio_stream::iter(requests)).await?.into_inner();
            let mut stored = 0usize;
            while let Some(a) = acks.message().await? {
                stored += usize::from(a.stored);
            }
            Ok::<_, anyhow::Error>(stored)
        }));
    }
    let mut stored = 0;
    for t in tasks {
        stored += t.await??;
    }
    let secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(stored == expected, "{stored} of {expected} inserts acknowledged as stored");
    Ok(secs)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Samples/s and latency percentiles (ms) of [`SAMPLE_CALLS`] sequential calls.
async fn sample_rate(
    client: &mut ReplayClient<tonic::transport::Channel>,
    current_version: u64,
    max_policy_lag: Option<u64>,
) -> anyhow::Result<Value> {
    let mut latencies = Vec::with_capacity(SAMPLE_CALLS);
    let mut sampled = 0usize;
    let start = Instant::now();
    for _ in 0..SAMPLE_CALLS {
        let t = Instant::now();
        let r = client
            .sample(pb::SampleRequest {
                schema_version: SCHEMA_VERSION,
                batch_size: SAMPLE_BATCH,
                sampler: pb::Sampler::LengthWeighted as i32,
                current_version,
                max_policy_lag,
                wait_ms: 1000,
            })
            .await?
            .into_inner();
        latencies.push(t.elapsed().as_secs_f64() * 1e3);
        sampled += r.trajectories.len();
        if let Some(lag) = max_policy_lag {
            anyhow::ensure!(r.policy_lags.iter().all(|&l| l <= lag), "a sample outside the lag bound");
        }
    }
    let secs = start.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    Ok(json!({
        "samples_per_second": sampled as f64 / secs,
        "p50_ms": percentile(&latencies, 0.5),
        "p99_ms": percentile(&latencies, 0.99),
        "max_policy_lag": max_policy_lag,
    }))
}

/// The sampler the index replaced: weights of every eligible item, then picks.
fn scan_reference(store: &Store, spec: &SampleSpec, rng: &mut rand_pcg::Pcg64Mcg) -> usize {
    let floor = spec.max_policy_lag.map_or(0, |lag| spec.current_version.saturating_sub(lag));
    let eligible: Vec<_> = store.items().filter(|i| i.meta.offline || i.meta.policy_version >= floor).collect();
    let max = eligible.iter().map(|i| i.meta.total_return).fold(f32::MIN, f32::max);
    let weights: Vec<f64> =
        eligible.iter().map(|i| weight(spec.sampler, i.meta.length, i.meta.total_return, max)).collect();
    pick_weighted(&weights, spec.batch_size, rng).len()
}

async fn one_size(n: u64, root: &Path) -> anyhow::Result<Value> {
    let dir = root.join(format!("shard-{n}"));
    let per_actor_fill = n.div_ceil(ACTORS);
    let steady_per_actor = STEADY_INSERTS / ACTORS;
    println!("  {n}: encoding {} trajectories ...", (per_actor_fill + steady_per_actor) * ACTORS);
    let make = |from: u64, to: u64| -> Vec<Vec<pb::InsertRequest>> {
        (0..ACTORS).map(|a| (from..to).map(|s| request(a, s)).collect()).collect()
    };
    let fill = make(1, per_actor_fill + 1);
    let steady = make(per_actor_fill + 1, per_actor_fill + 1 + steady_per_actor);
    let stored_n = per_actor_fill * ACTORS;
    let compressed: usize = fill.iter().flatten().map(|r| r.trajectory.len()).sum();

    let shard = Shard::start(&dir, stored_n)?;
    let pid = shard.child.id();
    let mut client = connect(&shard.addr).await?;
    let empty_rss = rss_bytes(pid)?;
    println!("  {n}: filling over {ACTORS} streams ...");
    let fill_secs = insert_all(&shard.addr, fill).await?;
    println!("  {n}: {:.0} inserts/s while filling; steady state ...", stored_n as f64 / fill_secs);
    let steady_secs = insert_all(&shard.addr, steady).await?;
    let full_rss = rss_bytes(pid)?;
    let newest = ((per_actor_fill + steady_per_actor) * ACTORS) / PER_VERSION;
    let unbounded = sample_rate(&mut client, newest, None).await?;
    let bounded = sample_rate(&mut client, newest, Some(LAG)).await?;
    let info = client.info(pb::InfoRequest { schema_version: SCHEMA_VERSION }).await?.into_inner();
    anyhow::ensure!(info.size == stored_n, "shard holds {} of {stored_n}", info.size);
    shard.stop()?;

    let config =
        ShardConfig { dir: Some(dir.clone()), capacity: stored_n, capacity_bytes: 64 << 30, ..ShardConfig::default() };
    let start = Instant::now();
    let (mut store, recovery) = Store::open(config)?;
    let open_secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(store.stats().size == stored_n, "recovered {} of {stored_n}", store.stats().size);
    let spec = SampleSpec {
        batch_size: SAMPLE_BATCH as usize,
        sampler: SamplerKind::LengthWeighted,
        current_version: newest,
        max_policy_lag: Some(LAG),
    };
    let calls = 50;
    let start = Instant::now();
    for _ in 0..calls {
        std::hint::black_box(store.sample(&spec));
    }
    let index_rate = (calls * SAMPLE_BATCH as usize) as f64 / start.elapsed().as_secs_f64();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
    let ref_calls = if n >= 1_000_000 { 5 } else { 20 };
    let start = Instant::now();
    for _ in 0..ref_calls {
        std::hint::black_box(scan_reference(&store, &spec, &mut rng));
    }
    let scan_rate = (ref_calls * SAMPLE_BATCH as usize) as f64 / start.elapsed().as_secs_f64();
    drop(store);
    std::fs::remove_dir_all(&dir)?;

    let row = json!({
        "trajectories": stored_n,
        "mean_compressed_bytes": compressed as f64 / stored_n as f64,
        "fill_inserts_per_second": stored_n as f64 / fill_secs,
        "steady_inserts_per_second": (steady_per_actor * ACTORS) as f64 / steady_secs,
        "sample_unbounded": unbounded,
        "sample_lag_bounded": bounded,
        "resident_bytes_per_trajectory": (full_rss.saturating_sub(empty_rss)) as f64 / stored_n as f64,
        "empty_rss_bytes": empty_rss,
        "open_seconds": open_secs,
        "recovered_items": recovery.items,
        "open_read_seconds": recovery.read_seconds,
        "open_index_seconds": recovery.index_seconds,
        "inprocess_index_samples_per_second": index_rate,
        "inprocess_scan_reference_samples_per_second": scan_rate,
        "index_over_scan": index_rate / scan_rate,
    });
    println!(
        "  {n}: inserts {:.0}/s in steady state; samples {:.0}/s (p50 {:.2} ms, p99 {:.2} ms), lag-bounded {:.0}/s; {:.0} resident B/trajectory ({:.0} B compressed); log opened in {:.2} s ({:.2} s reading, {:.2} s indexing); index {:.0}x the scan sampler in process",
        row["steady_inserts_per_second"].as_f64().unwrap_or(0.0),
        row["sample_unbounded"]["samples_per_second"].as_f64().unwrap_or(0.0),
        row["sample_unbounded"]["p50_ms"].as_f64().unwrap_or(0.0),
        row["sample_unbounded"]["p99_ms"].as_f64().unwrap_or(0.0),
        row["sample_lag_bounded"]["samples_per_second"].as_f64().unwrap_or(0.0),
        row["resident_bytes_per_trajectory"].as_f64().unwrap_or(0.0),
        row["mean_compressed_bytes"].as_f64().unwrap_or(0.0),
        open_secs,
        recovery.read_seconds,
        recovery.index_seconds,
        row["index_over_scan"].as_f64().unwrap_or(0.0),
    );
    Ok(row)
}

/// Runs the scale benchmark at each size; prints and returns JSON.
pub fn run(sizes: &[u64]) -> anyhow::Result<Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("runtime")?;
    let root = tempfile::tempdir()?;
    println!("replay at scale (one vlngpt-replay process, fsync always, {ACTORS} actor streams):");
    let rows = rt.block_on(async {
        let mut rows = Vec::new();
        for &n in sizes {
            rows.push(one_size(n, root.path()).await?);
        }
        Ok::<_, anyhow::Error>(rows)
    })?;
    Ok(json!({
        "sizes": rows,
        "targets_at_1m": { "inserts_per_second": 20_000, "samples_per_second": 50_000, "open_seconds": 10.0 },
    }))
}

/// Many actors: `n` real insert writers against two durable shards (in this process,
/// over loopback) while a learner-side shard set samples under a lag bound; every
/// trajectory is checked to be stored exactly once.
pub fn run_actors(counts: &[usize], per_actor: u64) -> anyhow::Result<Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("runtime")?;
    println!("many actors (2 shards, fsync always, {per_actor} trajectories per actor, a sampler with max lag 3):");
    let rows = rt.block_on(async {
        let mut rows = Vec::new();
        for &actors in counts {
            let dir = tempfile::tempdir()?;
            let cancel = tokio_util::sync::CancellationToken::new();
            let mut endpoints = Vec::new();
            for i in 0..2 {
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
                endpoints.push(format!("http://{}", listener.local_addr()?));
                let config = ShardConfig {
                    name: format!("replay-{i}"),
                    dir: Some(dir.path().join(format!("shard-{i}"))),
                    capacity: 10_000_000,
                    ..ShardConfig::default()
                };
                tokio::spawn(vlngpt_replay::server::run(config, Default::default(), listener, None, cancel.clone()));
            }
            let config = vlngpt_replay::load::LoadConfig {
                endpoints,
                actors,
                per_actor,
                steps: 6,
                sample_batch: 32,
                max_policy_lag: Some(3),
                batches_per_version: 20,
            };
            let r = vlngpt_replay::load::run(&config).await?;
            cancel.cancel();
            let sent = actors as u64 * per_actor;
            anyhow::ensure!(
                r.acked == sent && r.stored == sent && r.duplicated == 0 && r.missing == 0,
                "{actors} actors: {r:?}"
            );
            let total: u64 = r.lags.values().sum();
            let lag_share: serde_json::Map<String, Value> =
                r.lags.iter().map(|(l, n)| (l.to_string(), json!(*n as f64 / total.max(1) as f64))).collect();
            let row = json!({
                "actors": actors,
                "trajectories": sent,
                "seconds": r.seconds,
                "inserts_per_second": sent as f64 / r.seconds,
                "per_shard_inserts_per_second": r.per_shard_inserts.iter().map(|&n| n as f64 / r.seconds).collect::<Vec<_>>(),
                "ack_latency_p50_ms": r.ack_p50 * 1e3,
                "ack_latency_p99_ms": r.ack_p99 * 1e3,
                "sampled": r.sampled,
                "lag_share": lag_share,
                "lag_violations": r.lag_violations,
                "lost": r.missing,
                "duplicated": r.duplicated,
            });
            println!(
                "  {actors:>2} actors: {:.0} inserts/s ({:?} per shard), ack p50 {:.1} ms p99 {:.1} ms, {} sampled, lags {:?}, nothing lost or duplicated",
                row["inserts_per_second"].as_f64().unwrap_or(0.0),
                r.per_shard_inserts.iter().map(|&n| (n as f64 / r.seconds).round()).collect::<Vec<_>>(),
                r.ack_p50 * 1e3,
                r.ack_p99 * 1e3,
                r.sampled,
                r.lags,
            );
            rows.push(row);
        }
        Ok::<_, anyhow::Error>(rows)
    })?;
    Ok(json!({ "per_actor": per_actor, "rows": rows }))
}
