//! Shard failures in a running fleet (real processes over loopback): 3 replay shards, a
//! learner and 4 actors. One shard is SIGKILLed and restarted on its port and directory;
//! then another's disk fills up (a 16 MiB tmpfs mounted for its directory, filled by a
//! file beside it) and is freed again. Asserted: inserts go on at the healthy shards while
//! a shard is down or full; the full shard says NOT_SERVING on `grpc.health.v1` and 503 on
//! `/healthz`, and SERVING again by itself once space is back; afterwards every
//! trajectory an actor logged as acknowledged is stored, and none is stored twice (in one
//! shard or across shards). The insert rates before, during and after are printed; the
//! benchmark `vlngpt-bench --only replay-failover` measures them as targets.
//!
//! Mounting a tmpfs needs root: without it the test says so and skips, except under
//! `CI=true`, where it fails.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

mod common;
use common::{tail, Proc};

const ACTORS: usize = 4;

/// A tmpfs mounted on a directory for the test's lifetime.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Result<Self, String> {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .map_err(|e| format!("running mount: {e}"))?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        Ok(Self(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Acknowledged inserts per shard endpoint, from the actors' ack logs.
fn acks_per_shard(root: &Path) -> BTreeMap<String, usize> {
    let mut out = BTreeMap::new();
    for i in 0..ACTORS {
        let text = std::fs::read_to_string(root.join(format!("acks-{i}.log"))).unwrap_or_default();
        for line in text.lines() {
            if let Some(endpoint) = line.split(' ').nth(2) {
                *out.entry(endpoint.to_string()).or_default() += 1;
            }
        }
    }
    out
}

fn total(acks: &BTreeMap<String, usize>) -> usize {
    acks.values().sum()
}

/// Acknowledged inserts per shard over `window`.
async fn acks_during(root: &Path, window: Duration) -> (BTreeMap<String, usize>, f64) {
    let (before, t0) = (acks_per_shard(root), Instant::now());
    tokio::time::sleep(window).await;
    let after = acks_per_shard(root);
    let seconds = t0.elapsed().as_secs_f64();
    let delta = after.iter().map(|(e, n)| (e.clone(), n - before.get(e).copied().unwrap_or(0))).collect();
    (delta, seconds)
}

async fn grpc_status(endpoint: &str) -> Option<i32> {
    let channel = tonic::transport::Endpoint::from_shared(endpoint.to_string()).ok()?.connect().await.ok()?;
    let mut client = HealthClient::new(channel);
    let r = client.check(HealthCheckRequest { service: String::new() }).await.ok()?;
    Some(r.into_inner().status)
}

/// The status line and body of `GET /healthz`.
fn healthz(port: u16) -> String {
    get(port, "/healthz")
}

/// The status line and body of `GET <path>` on the metrics port.
fn get(port: u16, path: &str) -> String {
    let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) else { return String::new() };
    let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
    let _ = write!(s, "GET {path} HTTP/1.0\r\nHost: localhost\r\n\r\n");
    let mut body = String::new();
    let _ = s.read_to_string(&mut body);
    body
}

/// Waits until `ready` holds, for at most `within`.
async fn eventually(within: Duration, mut ready: impl AsyncFnMut() -> bool) -> bool {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        if ready().await {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    false
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_shard_and_a_full_disk_leave_the_fleet_inserting_and_lose_nothing() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let full_mount = root.join("small-disk");
    let tmpfs = match Tmpfs::mount(&full_mount, "16m") {
        Ok(m) => m,
        Err(e) if std::env::var("CI").as_deref() != Ok("true") => {
            eprintln!("skipped: cannot mount a tmpfs to fill ({e}); run as root (under CI=true this fails)");
            return;
        }
        Err(e) => panic!("cannot mount a tmpfs for the full-disk shard: {e}"),
    };

    let init = common::tiny_init(root);

    let s = |x: &str| x.to_string();
    let path = |p: &Path| p.to_string_lossy().into_owned();
    let shard_dirs = [root.join("replay-0"), full_mount.join("replay-1"), root.join("replay-2")];
    let metrics_ports: Vec<u16> = (0..3).map(|_| free_port()).collect();
    let mut shards: Vec<Proc> = (0..3)
        .map(|i| Proc {
            name: format!("replay-{i}"),
            args: [
                "replay",
                "serve",
                "--name",
                &format!("replay-{i}"),
                "--sync",
                "always",
                "--segment-bytes",
                "65536",
                "--metrics-listen",
                &format!("127.0.0.1:{}", metrics_ports[i]),
                "--dir",
                &path(&shard_dirs[i]),
            ]
            .map(s)
            .into(),
            port: None,
            log: root.join(format!("replay-{i}.log")),
            child: None,
        })
        .collect();
    for p in &mut shards {
        p.spawn();
    }
    let endpoints: Vec<String> = shards.iter().map(Proc::endpoint).collect();
    let replay = endpoints.join(",");
    let cache = root.join("cache");
    let paths = common::ClusterPaths { root, init: &init, cache: &cache, replay: &replay };
    let mut learner = common::learner(&paths, &root.join("learner"), 5, 0);
    learner.spawn();
    let mut actors: Vec<Proc> =
        (0..ACTORS).map(|i| common::actor(&paths, &learner.endpoint(), "failover", i, 1)).collect();
    for a in &mut actors {
        a.spawn();
    }
    let started = eventually(Duration::from_secs(120), async || {
        let acks = acks_per_shard(root);
        acks.len() == 3 && acks.values().all(|&n| n >= 5)
    })
    .await;
    assert!(started, "no inserts on every shard; actor log:\n{}", tail(&actors[0].log));
    let (before, secs) = acks_during(root, Duration::from_secs(5)).await;
    let rate_before = total(&before) as f64 / secs;

    // 1. SIGKILL shard 0: the other two keep taking inserts
    shards[0].kill();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let (down, secs) = acks_during(root, Duration::from_secs(4)).await;
    let rate_down = total(&down) as f64 / secs;
    for e in &endpoints[1..] {
        assert!(down.get(e).copied().unwrap_or(0) > 0, "no inserts on {e} while shard 0 was down: {down:?}");
    }
    assert_eq!(down.get(&endpoints[0]).copied().unwrap_or(0), 0, "a dead shard acknowledged: {down:?}");
    shards[0].spawn();
    let back = eventually(Duration::from_secs(30), async || {
        let (d, _) = acks_during(root, Duration::from_millis(500)).await;
        d.get(&endpoints[0]).copied().unwrap_or(0) > 0
    })
    .await;
    assert!(back, "the restarted shard took no inserts; its log:\n{}", tail(&shards[0].log));

    // 2. shard 1's disk fills up: NOT_SERVING and 503, the others go on
    let filler = full_mount.join("filler");
    {
        let mut f = std::fs::File::create(&filler).expect("filler");
        let chunk = vec![0u8; 1 << 16];
        while f.write_all(&chunk).is_ok() {}
        let _ = f.sync_all();
    }
    let unhealthy = eventually(Duration::from_secs(30), async || {
        grpc_status(&endpoints[1]).await == Some(ServingStatus::NotServing as i32)
    })
    .await;
    assert!(unhealthy, "the full shard stayed SERVING; its log:\n{}", tail(&shards[1].log));
    let page = healthz(metrics_ports[1]);
    assert!(page.contains("503") && page.contains("not writable"), "{page}");
    let live = get(metrics_ports[1], "/livez");
    assert!(live.contains("200"), "liveness stays up while the disk is full: {live}");
    let (full, secs) = acks_during(root, Duration::from_secs(4)).await;
    let rate_full = total(&full) as f64 / secs;
    for e in [&endpoints[0], &endpoints[2]] {
        assert!(full.get(e).copied().unwrap_or(0) > 0, "no inserts on {e} while shard 1 was full: {full:?}");
    }

    // 3. space comes back: SERVING again by itself, and inserts return to it
    std::fs::remove_file(&filler).expect("free the disk");
    let serving = eventually(Duration::from_secs(30), async || {
        grpc_status(&endpoints[1]).await == Some(ServingStatus::Serving as i32)
    })
    .await;
    assert!(serving, "the shard did not report SERVING again; its log:\n{}", tail(&shards[1].log));
    assert!(healthz(metrics_ports[1]).contains("200"));
    let resumed = eventually(Duration::from_secs(30), async || {
        let (d, _) = acks_during(root, Duration::from_millis(500)).await;
        d.get(&endpoints[1]).copied().unwrap_or(0) > 0
    })
    .await;
    assert!(resumed, "no inserts on the freed shard; its log:\n{}", tail(&shards[1].log));
    let (after, secs) = acks_during(root, Duration::from_secs(4)).await;
    let rate_after = total(&after) as f64 / secs;

    for p in actors.iter_mut().chain([&mut learner]).chain(shards.iter_mut()) {
        p.kill();
    }
    // every acknowledged trajectory stored, none twice (in one shard or across shards)
    let mut stored: BTreeMap<(String, u64), usize> = BTreeMap::new();
    for dir in &shard_dirs {
        let log = vlngpt_replay::inspect::read_log(dir).expect("read the shard's log");
        for e in log.entries {
            *stored.entry((e.record.actor_id.clone(), e.record.sequence)).or_default() += 1;
        }
    }
    let twice: Vec<_> = stored.iter().filter(|(_, n)| **n > 1).collect();
    let mut lost = Vec::new();
    let mut acked = 0;
    for i in 0..ACTORS {
        let text = std::fs::read_to_string(root.join(format!("acks-{i}.log"))).unwrap_or_default();
        for line in text.lines().filter(|l| l.split(' ').count() == 3) {
            let mut f = line.split(' ');
            if let (Some(actor), Some(Ok(seq))) = (f.next(), f.next().map(str::parse::<u64>)) {
                acked += 1;
                if !stored.contains_key(&(actor.to_string(), seq)) {
                    lost.push((actor.to_string(), seq));
                }
            }
        }
    }
    println!(
        "fail-over: inserts/s before {rate_before:.1}, shard 0 down {rate_down:.1} ({:.0} %), shard 1 full {rate_full:.1} ({:.0} %), after {rate_after:.1}; {acked} acknowledged, {} stored, {} lost, {} stored twice",
        100.0 * rate_down / rate_before.max(1e-9),
        100.0 * rate_full / rate_before.max(1e-9),
        stored.len(),
        lost.len(),
        twice.len(),
    );
    assert!(twice.is_empty(), "stored more than once: {twice:?}");
    assert!(lost.is_empty(), "acknowledged but not stored: {lost:?}");
    drop(tmpfs);
}
