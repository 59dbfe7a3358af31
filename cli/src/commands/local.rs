//! `vlngpt local`: the whole system on one machine. Pre-training (skipped when the run
//! directory already holds its checkpoint), then replay shard(s), the learner and N actors
//! on 127.0.0.1 over real gRPC for online fine-tuning, then evaluation of pre-training
//! alone against fine-tuning. Ctrl-C stops every part cleanly; the learner leaves a
//! checkpoint that the same command resumes.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use vlngpt_actor::runner::{ActorConfig, ActorInputs};
use vlngpt_common::metrics::{format_table, Summary};
use vlngpt_learner::pretrain::{PretrainConfig, Pretrainer};
use vlngpt_learner::server::{LearnerConfig, LearnerInputs};
use vlngpt_policy::config::Preset;
use vlngpt_proto::pb;
use vlngpt_replay::client::ShardSet;
use vlngpt_replay::config::ShardConfig;

use super::encoder::{DeviceChoice, EncoderArgs};
use super::learner::OnlineArgs;
use super::security::random_token;
use super::{bind, embed_data, runtime_with_shutdown, write_json, DataArgs};
use vlngpt_proto::security::{ClientSecurity, SecuritySettings};

/// Arguments of `vlngpt local`.
#[derive(Debug, Args)]
pub struct LocalArgs {
    /// Where the episodes come from (the embedded environment by default).
    #[command(flatten)]
    pub data: DataArgs,
    /// Instruction encoder.
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Fine-tuning settings.
    #[command(flatten)]
    pub online: OnlineArgs,
    /// Model preset.
    #[arg(long, default_value = "small")]
    pub preset: Preset,
    /// Pre-training steps.
    #[arg(long, default_value_t = 800)]
    pub pretrain_iterations: i64,
    /// Windows per pre-training batch (default: 128 for the `small` preset, which measured
    /// better than the paper's 64 at this budget on three seeds, docs/design.md; the other
    /// presets' own, 64).
    #[arg(long)]
    pub pretrain_batch_size: Option<usize>,
    /// Pre-training steps between SAP evaluations (default: a fifth of the run).
    #[arg(long)]
    pub pretrain_eval_every: Option<i64>,
    /// Replay shards.
    #[arg(long, default_value_t = 2)]
    pub shards: usize,
    /// Actors.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Environment slots per actor.
    #[arg(long, default_value_t = 8)]
    pub slots: usize,
    /// Run directory.
    #[arg(long, default_value = "runs/local")]
    pub run_dir: PathBuf,
    /// Where instruction embeddings are cached.
    #[arg(long, default_value = "runs/cache")]
    pub cache_dir: PathBuf,
    /// Learner device.
    #[arg(long, value_enum, default_value = "auto")]
    pub device: DeviceChoice,
    /// Seed of the run: pre-training (initialisation, batches, dropout), the learner's
    /// sampling and the actors' exploration (actor i uses seed × 1000 + i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// What the pre-training windows are drawn from.
    #[command(flatten)]
    pub windows: super::pretrain::WindowArgs,
}

fn summaries_of(value: &serde_json::Value) -> Vec<(String, Summary)> {
    value
        .as_object()
        .map(|m| m.iter().filter_map(|(k, v)| Some((k.clone(), serde_json::from_value(v.clone()).ok()?))).collect())
        .unwrap_or_default()
}

/// Where local mode writes the pre-trained policy's evaluation with instructions zeroed
/// (under `pretrain/`).
pub const LANGUAGE_BLIND: &str = "language_blind";

/// The pre-training checkpoint and its evaluation per split.
type PretrainOutcome = (PathBuf, Vec<(String, Summary)>);

/// `make run`'s pre-training batch with the `small` preset (windows): twice the preset's,
/// measured 2.1 points of val_unseen SR better on three seeds at 800 steps.
pub const SMALL_PRETRAIN_BATCH: usize = 128;

/// The pre-training configuration `vlngpt local` asks for.
fn pretrain_config(args: &LocalArgs) -> anyhow::Result<PretrainConfig> {
    let mut config = PretrainConfig::for_preset(args.preset).with_iterations(args.pretrain_iterations);
    config.seed = args.seed;
    config.batch_size = args.pretrain_batch_size.unwrap_or(match args.preset {
        Preset::Small => SMALL_PRETRAIN_BATCH,
        Preset::Paper | Preset::Tiny => config.batch_size,
    });
    if let Some(e) = args.pretrain_eval_every {
        config.eval_every = e;
    }
    args.windows.apply(&mut config, args.encoder.instruction_clauses)?;
    Ok(config)
}

/// Pre-training, resumable: reuses a finished stage, resumes an interrupted one. Returns
/// `None` when stopped by `stop`.
fn pretrain_stage(
    args: &LocalArgs,
    data: &vlngpt_common::dataset::NavData,
    texts: &std::collections::HashMap<String, Vec<f32>>,
    identity: &str,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<Option<PretrainOutcome>> {
    let dir = args.run_dir.join("pretrain");
    let baseline_path = dir.join("baseline.json");
    let existing = vlngpt_learner::pretrain::latest_checkpoint(&dir);
    let asked = pretrain_config(args)?;
    let defaults = pretrain_config(&super::pretrain::no_flags(&["--preset", args.preset.name()])?)?;
    if let (Some(ckpt), true) = (&existing, baseline_path.exists()) {
        println!("stage 1/3: reusing the pre-training checkpoint {}", ckpt.display());
        if let Ok((_, kept)) = vlngpt_learner::pretrain::resumed_states(ckpt) {
            super::pretrain::warn_settings_not_taken(ckpt, &asked, &defaults, &kept.config);
        }
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&baseline_path)?)?;
        return Ok(Some((ckpt.clone(), summaries_of(&v))));
    }
    let device = args.device.device()?;
    let mut trainer = match &existing {
        Some(ckpt) => {
            println!("stage 1/3: resuming pre-training from {}", ckpt.display());
            let trainer = Pretrainer::resume(ckpt, data, texts.clone(), identity, device)?;
            super::pretrain::warn_settings_not_taken(ckpt, &asked, &defaults, &trainer.config);
            trainer
        }
        None => {
            println!("stage 1/3: pre-training the {:?} preset for {} steps", args.preset, args.pretrain_iterations);
            Pretrainer::new(data, texts.clone(), identity, asked, vlngpt_common::sim::SimConfig::default(), device)?
        }
    };
    trainer.keep_checkpoints = args.online.keep_checkpoints;
    trainer.run_until(&dir, true, stop)?;
    if trainer.step() < trainer.config.iterations {
        return Ok(None);
    }
    let mut baseline = serde_json::Map::new();
    let mut rows = Vec::new();
    for split in ["val_seen", "val_unseen"] {
        let r = trainer.rollouts(split, args.online.eval_episodes, false)?;
        if !r.metrics.is_empty() {
            let s = Summary::from_episodes(&r.metrics);
            vlngpt_common::predictions::write_predictions(&dir.join(format!("{split}_preds.json")), &r.predictions)?;
            super::write_metrics(
                &dir.join(format!("{split}_preds.metrics.json")),
                split,
                &vlngpt_learner::pretrain::split_identity(data, split),
                &s,
                &r.metrics,
            )?;
            baseline.insert(split.to_string(), serde_json::to_value(&s)?);
            rows.push((split.to_string(), s));
        }
    }
    super::pretrain::record_final_evaluation(&dir, trainer.step(), &rows)?;
    // the language-blind control: the same checkpoint with every instruction zeroed
    let r = trainer.rollouts("val_unseen", args.online.eval_episodes, true)?;
    if !r.metrics.is_empty() {
        let s = Summary::from_episodes(&r.metrics);
        super::write_metrics(
            &dir.join(LANGUAGE_BLIND).join("val_unseen_preds.metrics.json"),
            "val_unseen",
            &vlngpt_learner::pretrain::split_identity(data, "val_unseen"),
            &s,
            &r.metrics,
        )?;
        baseline.insert("val_unseen language-blind".to_string(), serde_json::to_value(&s)?);
        rows.push(("val_unseen language-blind".to_string(), s));
    }
    write_json(&baseline_path, &serde_json::Value::Object(baseline))?;
    let ckpt = vlngpt_learner::pretrain::latest_checkpoint(&dir)
        .with_context(|| format!("pre-training left no checkpoint in {}", dir.display()))?;
    Ok(Some((ckpt, rows)))
}

async fn live_summary(
    shards: ShardSet,
    learner: String,
    security: ClientSecurity,
    every: Duration,
    cancel: tokio_util::sync::CancellationToken,
) {
    let Ok(mut client) = vlngpt_proto::weights::learner_client(&learner, Duration::from_secs(5), &security) else {
        return;
    };
    let started = Instant::now();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = cancel.cancelled() => return,
        }
        let infos: Vec<_> = shards.info().await.into_iter().flatten().collect();
        let size: u64 = infos.iter().map(|i| i.size).sum();
        let inserts: u64 = infos.iter().map(|i| i.inserts).sum();
        let mut req = tonic::Request::new(pb::VersionRequest { schema_version: vlngpt_proto::SCHEMA_VERSION });
        req.set_timeout(Duration::from_secs(2));
        let v = client.latest_version(req).await.map(tonic::Response::into_inner).unwrap_or_default();
        let elapsed = started.elapsed().as_secs_f64().max(1e-9);
        tracing::info!(
            learner_step = v.step,
            learner_steps_per_s = format!("{:.2}", v.step as f64 / elapsed),
            version = v.version,
            actors = v.actors,
            episodes = v.actor_episodes,
            env_steps_per_s = format!("{:.0}", v.actor_env_steps as f64 / elapsed),
            actor_sr = format!("{:.1}", 100.0 * v.actor_success_rate),
            actor_lag = format!("{:.1}", v.mean_actor_lag),
            replay_size = size,
            inserts_per_s = format!("{:.1}", inserts as f64 / elapsed),
            "local mode"
        );
    }
}

/// Runs local mode.
pub fn run(args: &LocalArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    let data = args.data.load()?;
    let encoder = args.encoder.build()?;
    args.windows.check_clause_match(args.encoder.instruction_clauses, &encoder.identity(), &data)?;
    let texts = embed_data(&data, encoder.as_ref(), &args.cache_dir)?;
    std::fs::create_dir_all(&args.run_dir).with_context(|| format!("creating {}", args.run_dir.display()))?;
    let (rt, cancel) = runtime_with_shutdown()?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let (stop, cancel) = (stop.clone(), cancel.clone());
        rt.spawn(async move {
            cancel.cancelled().await;
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        });
    }
    let Some((init, baseline)) = pretrain_stage(args, &data, &texts, &encoder.identity(), &stop)? else {
        println!("interrupted during pre-training; its checkpoint is saved: run the same command to resume");
        return Ok(ExitCode::SUCCESS);
    };
    // the pre-training settings as the stage was trained (a reused stage may predate this
    // command's flags), the online ones as given
    let (state, pretrain) = vlngpt_learner::checkpoint::read_states(&init)
        .with_context(|| format!("reading the pre-training checkpoint {}", init.display()))?;
    // every checkpoint the pre-training stage writes carries its settings
    let pretrain = pretrain.with_context(|| format!("{} has no pre-training settings", init.display()))?.config;
    write_json(
        &args.run_dir.join("config.json"),
        &serde_json::json!({
            "data": data.name, "encoder": encoder.identity(), "preset": pretrain.preset,
            "train_paths": data.splits.get("train").map(Vec::len),
            "pretrain_iterations": pretrain.iterations, "pretrain_batch_size": pretrain.batch_size,
            "online": args.online.config(), "sampler": args.online.sampler,
            "shards": args.shards, "actors": args.actors, "slots": args.slots, "seed": args.seed,
            "windows": pretrain.windows, "perturbed_fraction": pretrain.perturbed_fraction,
            "perturb_noise": pretrain.perturb_noise, "perturbed_relabel": pretrain.perturbed_relabel.name(),
            "perturbed_labels": pretrain.perturbed_labels, "perturbed_rollouts": pretrain.perturbed_rollouts,
            "length_groups": pretrain.length_groups, "clause_attention": pretrain.clause_attention,
            "clause_match": pretrain.clause_match,
            "label_smoothing": pretrain.label_smoothing, "first_step_weight": pretrain.first_step_weight,
            "progress_weight": pretrain.progress_weight,
            "weight_decay": pretrain.weight_decay,
            "observation_embedding": state.policy.observation_embedding,
        }),
    )?;
    let features = data.features.clone().context("the data source has no view features (use --features)")?;
    let train = data.episodes("train")?;
    let run_dir = args.run_dir.clone();
    let mut online = args.online.config();
    online.seed = args.seed;
    let device = args.device.device()?;
    let identity = encoder.identity();
    // local mode listens on 127.0.0.1 only, and its processes share a token of their own
    let security = SecuritySettings { token: Some(random_token()), ..SecuritySettings::default() };
    let client_security = security.client()?;
    let outcome = rt.block_on(async {
        println!(
            "stage 2/3: online fine-tuning with {} replay shard(s) and {} actor(s) on 127.0.0.1",
            args.shards, args.actors
        );
        let mut replay_addrs = Vec::new();
        let mut replays = Vec::new();
        for i in 0..args.shards.max(1) {
            let listener = bind("127.0.0.1:0").await?;
            replay_addrs.push(format!("http://{}", listener.local_addr()?));
            let config = ShardConfig {
                name: format!("replay-{i}"),
                dir: Some(run_dir.join(format!("replay-{i}"))),
                capacity: 20_000,
                ..ShardConfig::default()
            };
            replays.push(tokio::spawn(vlngpt_replay::server::run(
                config,
                security.clone(),
                listener,
                None,
                cancel.clone(),
            )));
        }
        let learner_listener = bind("127.0.0.1:0").await?;
        let learner_addr = format!("http://{}", learner_listener.local_addr()?);
        let config = LearnerConfig {
            online,
            replay: replay_addrs.clone(),
            run_dir: run_dir.join("online"),
            init: Some(init),
            sampler: args.online.sampler.wire(),
            sample_wait: Duration::from_secs(1),
            rpc_timeout: Duration::from_secs(10),
            progress: true,
            device,
            security: security.clone(),
            linger: false,
        };
        let inputs = LearnerInputs { data, texts: texts.clone(), encoder_identity: identity };
        let learner = tokio::spawn(vlngpt_learner::server::run(config, inputs, learner_listener, None, cancel.clone()));
        let actor_cancel = cancel.child_token();
        let mut actors = Vec::new();
        for i in 0..args.actors {
            let config = ActorConfig {
                name: format!("actor-{i}"),
                learner: learner_addr.clone(),
                replay: replay_addrs.clone(),
                slots: args.slots,
                queue: 256,
                rpc_timeout: Duration::from_secs(10),
                stats_every: Duration::from_secs(5),
                seed: args.seed.wrapping_mul(1000).wrapping_add(i as u64),
                max_episodes: None,
                security: security.clone(),
                ack_log: None,
            };
            let inputs = ActorInputs { episodes: train.clone(), texts: texts.clone(), features: features.clone() };
            actors.push(tokio::spawn(vlngpt_actor::runner::run(config, inputs, None, actor_cancel.clone())));
        }
        let shards = ShardSet::new(&replay_addrs, Duration::from_secs(5), &client_security)?;
        let summary = tokio::spawn(live_summary(
            shards,
            learner_addr,
            client_security.clone(),
            Duration::from_secs(15),
            actor_cancel.clone(),
        ));
        let outcome = learner.await.context("learner task")?.context("learner");
        actor_cancel.cancel();
        let mut actor_outcomes = Vec::new();
        for a in actors {
            match a.await {
                Ok(Ok(o)) => actor_outcomes.push(o),
                Ok(Err(e)) => tracing::error!(error = %e, "actor failed"),
                Err(e) => tracing::error!(error = %e, "actor task failed"),
            }
        }
        let _ = summary.await;
        cancel.cancel();
        for r in replays {
            if let Ok(Err(e)) = r.await {
                tracing::error!(error = %e, "replay shard failed");
            }
        }
        Ok::<_, anyhow::Error>((outcome?, actor_outcomes))
    })?;
    let (learner, actors) = outcome;
    let episodes: u64 = actors.iter().map(|a| a.episodes).sum();
    let steps: u64 = actors.iter().map(|a| a.env_steps).sum();
    let wall = started.elapsed().as_secs_f64();
    println!("stage 3/3: evaluation");
    let mut rows: Vec<(String, Summary)> =
        baseline.iter().map(|(s, m)| (format!("{s} pre-trained"), m.clone())).collect();
    rows.extend(learner.summaries.iter().map(|(s, m)| (format!("{s} fine-tuned"), m.clone())));
    let table = format_table(&rows);
    print!("{table}");
    let table_path = args.run_dir.join("metrics_table.txt");
    std::fs::write(&table_path, &table).with_context(|| format!("writing {}", table_path.display()))?;
    println!(
        "{} fine-tuning steps (weights version {}), {} actor episodes / {} environment steps, mean policy lag {:.2}, {:.0} s{}",
        learner.steps,
        learner.version,
        episodes,
        steps,
        learner.mean_policy_lag,
        wall,
        if learner.interrupted { " (interrupted: run the same command to resume)" } else { "" }
    );
    write_summary(&args.run_dir, &rows, &learner, episodes, steps, wall)?;
    println!("run directory: {}", args.run_dir.display());
    Ok(ExitCode::SUCCESS)
}

fn write_summary(
    dir: &Path,
    rows: &[(String, Summary)],
    learner: &vlngpt_learner::server::LearnerOutcome,
    episodes: u64,
    steps: u64,
    wall: f64,
) -> anyhow::Result<()> {
    let table: serde_json::Map<String, serde_json::Value> =
        rows.iter().map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or_default())).collect();
    write_json(
        &dir.join("summary.json"),
        &serde_json::json!({
            "metrics": table,
            "online_steps": learner.steps,
            "weight_version": learner.version,
            "mean_policy_lag": learner.mean_policy_lag,
            "policy_lag_histogram": learner.policy_lags,
            "learner_steps_per_second": learner.steps as f64 / learner.train_seconds.max(1e-9),
            "env_steps_per_second": steps as f64 / learner.train_seconds.max(1e-9),
            "actor_episodes": episodes,
            "actor_env_steps": steps,
            "interrupted": learner.interrupted,
            "wall_seconds": wall,
            "checkpoint": learner.checkpoint,
        }),
    )
}
