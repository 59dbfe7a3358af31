//! Shard fail-over: three real `vlngpt-replay` processes (fsync always) take inserts from
//! four in-process actor writers ([`InsertWriter`], real gRPC over loopback), each paced at
//! a fixed rate as an actor producing episodes is. One shard is SIGKILLed, then restarted
//! on its port and directory. Measured: the fleet's acknowledged inserts per second
//! before, in the first second after the kill, from one to five seconds after it, and after
//! the restart; then every shard's log is read back to check that each acknowledged
//! trajectory is stored once, in one shard.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde_json::{json, Value};
use vlngpt_replay::client::InsertWriter;
use vlngpt_replay::load::synthetic_trajectory;

const SHARDS: usize = 3;
const ACTORS: usize = 4;
/// Trajectories per second each actor produces.
const RATE: f64 = 150.0;

fn spawn_shard(dir: &Path, listen: &str) -> anyhow::Result<(Child, String)> {
    let exe = std::env::current_exe()?.with_file_name("vlngpt-replay");
    if !exe.exists() {
        bail!("{} not found: build it with `cargo build --release -p vlngpt-replay` (make bench does)", exe.display());
    }
    let mut child = Command::new(&exe)
        .args(["--listen", listen, "--sync", "always", "--min-size", "1"])
        .arg("--dir")
        .arg(dir)
        .args(["--max-inserts-per-actor", "1000000000", "--error-buffer", "1e12"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    let stdout = child.stdout.take().context("stdout")?;
    let mut reader = BufReader::new(stdout);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let addr = line.rsplit(' ').next().map(str::trim).filter(|a| !a.is_empty()).context("no listen line")?;
    let addr = addr.to_string();
    std::thread::spawn(move || for _ in reader.lines() {});
    Ok((child, addr))
}

/// Acknowledged inserts of every writer so far.
fn acked(writers: &[Arc<InsertWriter>]) -> u64 {
    writers.iter().map(|w| w.stats().acked.load(Ordering::Relaxed)).sum()
}

/// Inserts per second over `window`, from the acknowledged count before and after.
async fn rate_over(writers: &[Arc<InsertWriter>], window: Duration) -> f64 {
    let (a0, t0) = (acked(writers), Instant::now());
    tokio::time::sleep(window).await;
    (acked(writers) - a0) as f64 / t0.elapsed().as_secs_f64()
}

/// Runs the fail-over measurement.
pub fn run() -> anyhow::Result<Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("runtime")?;
    println!(
        "shard fail-over ({SHARDS} shard processes, fsync always, {ACTORS} actors at {RATE:.0} trajectories/s each):"
    );
    rt.block_on(async {
        let tmp = tempfile::tempdir()?;
        let mut shards = Vec::new();
        for i in 0..SHARDS {
            shards.push(spawn_shard(&tmp.path().join(format!("shard-{i}")), "127.0.0.1:0")?);
        }
        let endpoints: Vec<String> = shards.iter().map(|(_, a)| format!("http://{a}")).collect();
        let cancel = tokio_util::sync::CancellationToken::new();
        let mut writers = Vec::new();
        let mut producers = Vec::new();
        for a in 0..ACTORS {
            let log = tmp.path().join(format!("acks-{a}.log"));
            let w = Arc::new(InsertWriter::start_with_ack_log(
                &endpoints,
                64,
                Duration::from_secs(5),
                &Default::default(),
                cancel.clone(),
                Some(&log),
            )?);
            writers.push(w.clone());
            let stop = cancel.clone();
            producers.push(tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / RATE));
                let actor = format!("bench-failover-{a}@1");
                for seq in 1.. {
                    tokio::select! {
                        _ = tick.tick() => {}
                        _ = stop.cancelled() => return,
                    }
                    if w.send(&synthetic_trajectory(&actor, seq, 1, 6)).await.is_err() {
                        return;
                    }
                }
            }));
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        let before = rate_over(&writers, Duration::from_secs(5)).await;
        let (mut victim, addr) = shards.remove(0);
        victim.kill()?;
        victim.wait()?;
        let killed_at = Instant::now();
        let first_second = rate_over(&writers, Duration::from_secs(1)).await;
        let one_to_five = rate_over(&writers, Duration::from_secs(4)).await;
        let recovered_within = killed_at.elapsed().as_secs_f64();
        let (child, _) = spawn_shard(&tmp.path().join("shard-0"), &addr)?;
        shards.insert(0, (child, addr));
        tokio::time::sleep(Duration::from_secs(6)).await;
        let after = rate_over(&writers, Duration::from_secs(5)).await;
        let health_after: Vec<Vec<bool>> = writers.iter().map(|w| w.shard_health()).collect();
        cancel.cancel();
        for p in producers {
            let _ = p.await;
        }
        let rerouted: u64 = writers.iter().map(|w| w.stats().rerouted.load(Ordering::Relaxed)).sum();
        let acked_total = acked(&writers);
        for w in &writers {
            let _ = w.drain(Duration::from_secs(1)).await;
        }
        for (mut c, _) in shards {
            Command::new("kill").arg(c.id().to_string()).status()?;
            c.wait()?;
        }
        // every acknowledged trajectory once, in one shard
        let mut stored: BTreeMap<(String, u64), usize> = BTreeMap::new();
        for i in 0..SHARDS {
            let log = vlngpt_replay::inspect::read_log(&tmp.path().join(format!("shard-{i}")))?;
            for e in log.entries {
                *stored.entry((e.record.actor_id, e.record.sequence)).or_default() += 1;
            }
        }
        let mut ack_keys = Vec::new();
        for a in 0..ACTORS {
            let text = std::fs::read_to_string(tmp.path().join(format!("acks-{a}.log")))?;
            for line in text.lines() {
                let mut f = line.split(' ');
                if let (Some(actor), Some(Ok(seq))) = (f.next(), f.next().map(str::parse::<u64>)) {
                    ack_keys.push((actor.to_string(), seq));
                }
            }
        }
        let lost = ack_keys.iter().filter(|k| !stored.contains_key(*k)).count();
        let twice = stored.values().filter(|&&n| n > 1).count();
        let row = json!({
            "shards": SHARDS,
            "actors": ACTORS,
            "offered_per_second": RATE * ACTORS as f64,
            "before_per_second": before,
            "first_second_after_kill_per_second": first_second,
            "one_to_five_seconds_after_kill_per_second": one_to_five,
            "after_restart_per_second": after,
            "ratio_one_to_five_over_before": one_to_five / before.max(1e-9),
            "ratio_after_over_before": after / before.max(1e-9),
            "measured_until_seconds_after_kill": recovered_within,
            "rerouted": rerouted,
            "acknowledged": acked_total,
            "lost": lost,
            "stored_twice": twice,
            "writers_see_every_shard_healthy_after_restart": health_after.iter().all(|h| h.iter().all(|&x| x)),
        });
        println!(
            "  before {before:.0}/s; first second after the SIGKILL {first_second:.0}/s; 1-5 s after {one_to_five:.0}/s ({:.0} % of before); after the restart {after:.0}/s; {rerouted} rerouted; {acked_total} acknowledged, {lost} lost, {twice} stored twice",
            100.0 * one_to_five / before.max(1e-9)
        );
        anyhow::ensure!(lost == 0 && twice == 0, "fail-over lost {lost} or duplicated {twice} trajectories");
        Ok(row)
    })
}
