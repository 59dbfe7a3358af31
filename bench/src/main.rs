//! `vlngpt-bench`: the foundation benchmarks. Prints figures and writes JSON under
//! `bench-results/`:
//! - building the graphs, all-pairs shortest paths and candidates of every R2R scan;
//! - environment steps per second on one core with random actions over a batched
//!   environment on the R2R graphs, and the same stepping in the plain-Python reference
//!   (`bench/python/env_reference.py`) in the same run, with the ratio.
//!
//! Run with `make bench` (release build); targets are documented in `docs/benchmarks.md`.

mod decoding;
mod failover;
mod pretrain_groups;
mod replay_scale;
mod runtime;
mod training;

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Parser;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde_json::json;
use vlngpt_common::batch_env::{BatchEnv, BatchEnvConfig, EpisodeOrder};
use vlngpt_common::connectivity::{connectivity_path, list_scans, read_records};
use vlngpt_common::graph::NavGraph;
use vlngpt_common::r2r::{expand, read_task_file, resolve, task_path};
use vlngpt_common::scene::{Scene, World};
use vlngpt_common::sim::{Action, SimConfig};

/// Benchmark arguments.
#[derive(Debug, Parser)]
#[command(about = "vlngpt foundation benchmarks")]
struct Args {
    /// R2R data directory.
    #[arg(long, default_value = "../shared/data/r2r")]
    r2r_dir: PathBuf,
    /// Output directory for JSON results.
    #[arg(long, default_value = "bench-results")]
    out: PathBuf,
    /// Seconds of stepping per measurement.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    /// Alternating Rust / Python rounds of the stepping benchmark.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Episodes per batched environment.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Repetitions of the graph build.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Python interpreter for the environment reference.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Python with torch (the project venv) for the training reference.
    #[arg(long, default_value = ".venv/bin/python")]
    torch_python: PathBuf,
    /// libtorch threads for the policy benchmarks (default: all cores).
    #[arg(long)]
    threads: Option<i32>,
    /// Alternating Rust / PyTorch rounds per training preset (0: skip the training comparison).
    #[arg(long, default_value_t = 3)]
    training_rounds: usize,
    /// Trajectories inserted by the replay benchmark.
    #[arg(long, default_value_t = 20_000)]
    replay_trajectories: u64,
    /// Stored trajectories of the replay-at-scale benchmark, one shard per size.
    #[arg(long, value_delimiter = ',', default_values_t = [10_000u64, 100_000, 1_000_000])]
    replay_scale: Vec<u64>,
    /// Actor counts of the many-actors benchmark.
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 4, 16, 64])]
    replay_actors: Vec<usize>,
    /// Trajectories each actor sends in the many-actors benchmark.
    #[arg(long, default_value_t = 500)]
    replay_per_actor: u64,
    /// Alternating rounds of the length-groups pre-training comparison.
    #[arg(long, default_value_t = 3)]
    pretrain_rounds: usize,
    /// Timed pre-training steps per round and setting.
    #[arg(long, default_value_t = 10)]
    pretrain_steps: usize,
    /// Sections to run (env, runtime, replay-scale, replay-actors, replay-failover, pretrain-groups, policy); all when empty.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let profile = if cfg!(debug_assertions) { "debug" } else { "release" };
    println!("vlngpt-bench ({profile} build)");
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let wants = |section: &str| args.only.is_empty() || args.only.iter().any(|s| s == section);
    if wants("env") {
        let result = foundation(&args, profile)?;
        write_result(&args.out.join("foundation.json"), &result)?;
    }
    if wants("runtime") {
        let result = runtime::run(args.replay_trajectories)?;
        write_result(&args.out.join("runtime.json"), &result)?;
    }
    if wants("replay-scale") {
        let result = replay_scale::run(&args.replay_scale)?;
        write_result(&args.out.join("replay_scale.json"), &result)?;
    }
    if wants("replay-actors") {
        let result = replay_scale::run_actors(&args.replay_actors, args.replay_per_actor)?;
        write_result(&args.out.join("replay_actors.json"), &result)?;
    }
    if wants("replay-failover") {
        let result = failover::run()?;
        write_result(&args.out.join("replay_failover.json"), &result)?;
    }
    if wants("pretrain-groups") {
        let result = pretrain_groups::run(args.pretrain_rounds, args.pretrain_steps)?;
        write_result(&args.out.join("pretrain_groups.json"), &result)?;
    }
    if wants("policy") {
        let result = policy(&args)?;
        write_result(&args.out.join("policy.json"), &result)?;
    }
    Ok(())
}

fn write_result(path: &std::path::Path, value: &serde_json::Value) -> anyhow::Result<()> {
    std::fs::write(path, serde_json::to_vec_pretty(value)?).with_context(|| format!("writing {}", path.display()))?;
    println!("results written to {}", path.display());
    Ok(())
}

/// Graph building and environment stepping against the Python reference.
fn foundation(args: &Args, profile: &str) -> anyhow::Result<serde_json::Value> {
    if !args.r2r_dir.join("connectivity").is_dir() {
        bail!("R2R data not found at {} (use --r2r-dir)", args.r2r_dir.display());
    }
    println!("R2R data at {}", args.r2r_dir.display());

    // 1. Graph build: parse every connectivity file, validate, all-pairs Dijkstra, candidates.
    let scans = list_scans(&args.r2r_dir)?;
    let mut full = Vec::new();
    let mut compute_only = Vec::new();
    let parsed: Vec<_> = scans
        .iter()
        .map(|s| {
            let path = connectivity_path(&args.r2r_dir, s);
            read_records(&path).map(|r| (s.clone(), r, path))
        })
        .collect::<Result<_, _>>()?;
    for _ in 0..args.repeats {
        let t = Instant::now();
        let world = World::load(&args.r2r_dir)?;
        full.push(t.elapsed().as_secs_f64());
        assert_eq!(world.len(), scans.len());
        let t = Instant::now();
        let built: Vec<Scene> =
            parsed.iter().map(|(s, r, p)| NavGraph::from_records(s, r, p).map(Scene::new)).collect::<Result<_, _>>()?;
        compute_only.push(t.elapsed().as_secs_f64());
        assert_eq!(built.len(), scans.len());
    }
    let viewpoints: usize = World::load(&args.r2r_dir)?.scenes().map(|s| s.graph.len()).sum();
    println!(
        "graph build, {} scans / {viewpoints} viewpoints: {:.3} s median with JSON parsing (parallel), {:.3} s compute only (one core)",
        scans.len(),
        median(full.clone()),
        median(compute_only.clone())
    );

    // 2. Environment stepping on one core, alternating with the Python reference so both
    //    see the same machine conditions; medians over the rounds.
    let world = World::load(&args.r2r_dir)?;
    let train_path = task_path(&args.r2r_dir, "train");
    let episodes = resolve(&world, expand(&read_task_file(&train_path)?), &train_path)?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/env_reference.py");
    let mut rust_rates = Vec::new();
    let mut python_rates = Vec::new();
    let mut python_runs = Vec::new();
    let mut episodes_done = 0u64;
    for round in 0..args.rounds {
        let config = BatchEnvConfig {
            batch_size: args.batch,
            sim: SimConfig::default(),
            order: EpisodeOrder::Cycle,
            shuffle: true,
            seed: round as u64,
        };
        let mut env = BatchEnv::new(episodes.clone(), config)?;
        let mut rng = Pcg64Mcg::seed_from_u64(round as u64);
        let mut actions = vec![Action::Stop; args.batch];
        let mut steps = 0u64;
        let deadline = Duration::from_secs_f64(args.seconds);
        let start = Instant::now();
        while start.elapsed() < deadline {
            for _ in 0..64 {
                for (slot, sim) in env.slots().iter().enumerate() {
                    let n = sim.as_ref().map_or(0, |s| s.candidates().len());
                    let k = rng.random_range(0..=n);
                    actions[slot] = if k == n { Action::Stop } else { Action::Move(k) };
                }
                env.step(&actions, |_, _| episodes_done += 1)?;
                steps += args.batch as u64;
            }
        }
        let rate = steps as f64 / start.elapsed().as_secs_f64();
        rust_rates.push(rate);

        let output = Command::new(&args.python)
            .arg(&script)
            .arg("--data-dir")
            .arg(&args.r2r_dir)
            .arg("--batch")
            .arg(args.batch.to_string())
            .arg("--seconds")
            .arg(args.seconds.to_string())
            .arg("--seed")
            .arg(round.to_string())
            .output()
            .with_context(|| format!("running {} {}", args.python, script.display()))?;
        if !output.status.success() {
            bail!("python reference failed: {}", String::from_utf8_lossy(&output.stderr));
        }
        let python: serde_json::Value =
            serde_json::from_slice(&output.stdout).context("parsing the python reference output")?;
        let python_rate = python["steps_per_second"].as_f64().context("python steps_per_second")?;
        python_rates.push(python_rate);
        python_runs.push(python);
        println!(
            "round {}: rust {:.2} M steps/s, python {:.3} M steps/s, ratio {:.1}x",
            round + 1,
            rate / 1e6,
            python_rate / 1e6,
            rate / python_rate
        );
    }
    let rust_rate = median(rust_rates.clone());
    let python_rate = median(python_rates.clone());
    let ratio = rust_rate / python_rate;
    println!(
        "env stepping (batch {}, one core): rust {:.2} M steps/s, python reference {:.3} M steps/s, ratio {ratio:.1}x (medians of {} rounds)",
        args.batch,
        rust_rate / 1e6,
        python_rate / 1e6,
        args.rounds
    );

    Ok(json!({
        "profile": profile,
        "graph_build": {
            "scans": scans.len(),
            "viewpoints": viewpoints,
            "seconds_with_parsing_median": median(full.clone()),
            "seconds_with_parsing_all": full,
            "seconds_compute_one_core_median": median(compute_only.clone()),
            "seconds_compute_one_core_all": compute_only,
            "target_seconds": 1.0,
        },
        "env_steps": {
            "batch": args.batch,
            "rounds": args.rounds,
            "seconds_per_round": args.seconds,
            "rust_steps_per_second_one_core": rust_rate,
            "rust_steps_per_second_rounds": rust_rates,
            "rust_episodes": episodes_done,
            "python_steps_per_second": python_rate,
            "python_steps_per_second_rounds": python_rates,
            "python_reference_runs": python_runs,
            "ratio_rust_over_python": ratio,
            "target_steps_per_second": 1_000_000,
            "target_ratio": 50.0,
        },
    }))
}

/// Policy benchmarks: KV-cache decoding and actor decisions/s, training throughput against
/// PyTorch with the fraction of matmul peak.
fn policy(args: &Args) -> anyhow::Result<serde_json::Value> {
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get() as i32));
    tch::set_num_threads(threads);
    // KV-cache decoding against full recompute, t = 1..=15, batch 64, small and paper; the
    // incremental side is exactly what an actor does per decision.
    let mut decoding_results = serde_json::Map::new();
    for (name, preset) in
        [("small", vlngpt_policy::config::Preset::Small), ("paper", vlngpt_policy::config::Preset::Paper)]
    {
        let (incremental, full) = decoding::measure(preset, 64, 15, 2, true);
        println!(
            "decoding 15 steps x 64 episodes ({name}): kv-cache {:.3} s, full recompute {:.3} s, speed-up {:.1}x",
            incremental,
            full,
            full / incremental
        );
        let decisions = 64.0 * 15.0 / incremental;
        // the same decoding in PyTorch, measured between two Rust rounds of the same run
        let python = decoding::python_seconds(&args.torch_python, preset, 64, 15, threads, 2)?;
        let (again, _) = decoding::measure(preset, 64, 15, 2, false);
        let rust = incremental.min(again);
        let ratio = python / rust;
        println!(
            "batched actor inference ({name}, 64 episodes): {:.0} decisions/s; PyTorch reference {:.0} decisions/s; ratio rust/pytorch {ratio:.2} (per core: {:.0} vs {:.0})",
            64.0 * 15.0 / rust,
            64.0 * 15.0 / python,
            64.0 * 15.0 / rust / threads as f64,
            64.0 * 15.0 / python / threads as f64,
        );
        decoding_results.insert(
            name.to_string(),
            json!({
                "kv_cache_seconds": incremental, "full_recompute_seconds": full, "speedup": full / incremental,
                "target_speedup": 3.0, "actor_decisions_per_second": decisions,
                "rust_seconds_best": rust, "pytorch_seconds_best": python,
                "rust_decisions_per_second": 64.0 * 15.0 / rust, "pytorch_decisions_per_second": 64.0 * 15.0 / python,
                "ratio_rust_over_pytorch": ratio, "target_ratio": 1.0, "threads": threads,
            }),
        );
    }

    // --training-rounds 0: decoding and actor inference only
    let training = if args.training_rounds > 0 {
        training::run(&args.torch_python, threads, args.training_rounds)?
    } else {
        serde_json::Value::Null
    };
    Ok(json!({ "threads": threads, "decoding": decoding_results, "training": training }))
}
