//! The learner process: fine-tunes online from replay and broadcasts weights.
//!
//! `run` builds the trainer (resuming from the run directory's latest checkpoint when
//! there is one, else from `--init`), publishes version 1, serves `Learner` and
//! `grpc.health.v1`, seeds replay with the best expert trajectories, and then trains on a
//! dedicated thread fed through a crossbeam channel by an async prefetch task that samples
//! all shards. Every `publish_every` steps a new version goes out; checkpoints and
//! evaluations are periodic; metrics go to `metrics.jsonl` / `eval.jsonl` in the run
//! directory and to `/metrics`. Cancelling the token stops training at the next step and
//! leaves a resumable checkpoint. The run directory keeps the newest
//! `keep_checkpoints` checkpoints and the best one by periodic validation SR (an
//! evaluation at a checkpoint's step, `checkpoints/best`); a resumed run first drops the
//! log lines written after its checkpoint, so each step is logged once.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, RecvTimeoutError, TrySendError};
use serde_json::json;
use tch::Device;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::service::interceptor::InterceptedService;
use vlngpt_common::dataset::NavData;
use vlngpt_common::metrics::Summary;
use vlngpt_common::progress::progress_bar;
use vlngpt_policy::trajectory::TrajectoryRecord;
use vlngpt_proto::pb::learner_server::LearnerServer;
use vlngpt_proto::security::SecuritySettings;
use vlngpt_proto::{pb, MAX_MESSAGE_BYTES};
use vlngpt_replay::client::{InsertWriter, ShardSet};

use crate::error::{Error, Result};
use crate::metrics::LearnerMetrics;
use crate::online::{seed_records, OnlineConfig, OnlineTrainer};
use crate::service::{LearnerService, LearnerShared};

/// Consecutive unusable sampled batches after which the learner gives up.
pub const MAX_UNUSABLE_BATCHES: u32 = 100;

/// Settings of a learner process.
#[derive(Debug, Clone)]
pub struct LearnerConfig {
    /// Fine-tuning settings.
    pub online: OnlineConfig,
    /// Replay shard endpoints (`http://host:port`).
    pub replay: Vec<String>,
    /// Run directory (checkpoints, metrics).
    pub run_dir: PathBuf,
    /// Checkpoint to start from when the run directory has none.
    pub init: Option<PathBuf>,
    /// Sampler.
    pub sampler: pb::Sampler,
    /// How long one sample may wait on the shards.
    pub sample_wait: Duration,
    /// Deadline of every other call.
    pub rpc_timeout: Duration,
    /// Show a progress bar.
    pub progress: bool,
    /// Device.
    pub device: Device,
    /// TLS and token, for the weight service and for the replay clients.
    pub security: SecuritySettings,
    /// After the last step, keep serving the final weights until cancelled (a cluster's
    /// learner stays up, so actors keep their policy and a restart does not loop).
    pub linger: bool,
}

/// What the learner needs of the data.
#[derive(Debug)]
pub struct LearnerInputs {
    /// Scenes, splits and features.
    pub data: NavData,
    /// Instruction embeddings by instr_id.
    pub texts: HashMap<String, Vec<f32>>,
    /// Identity of the encoder that made them.
    pub encoder_identity: String,
}

/// How a learner run ended.
#[derive(Debug, Clone)]
pub struct LearnerOutcome {
    /// Steps taken in total.
    pub steps: u64,
    /// Last published version.
    pub version: u64,
    /// The final checkpoint.
    pub checkpoint: PathBuf,
    /// Evaluation at the end, per split.
    pub summaries: Vec<(String, Summary)>,
    /// Whether the run was stopped before its last step.
    pub interrupted: bool,
    /// Mean policy lag of the trajectories trained on.
    pub mean_policy_lag: f64,
    /// How many trained-on trajectories had each lag (versions → count).
    pub policy_lags: std::collections::BTreeMap<u64, u64>,
    /// Seconds spent in the training loop.
    pub train_seconds: f64,
}

pub use crate::checkpoint::latest_checkpoint;

/// How long seeding replay may take: training then starts without what is left.
const SEEDING_DEADLINE: Duration = Duration::from_secs(120);

/// Written in the run directory when seeding starts and when it finished: a learner that
/// finds the first resends as retries, one that finds the second seeds nothing.
const SEEDING_STARTED: &str = "seeding.started";
const SEEDING_DONE: &str = "seeding.done";

/// Seeds replay with `records` (demonstrations: a fixed actor id and sequences), each
/// pinned to its first-choice shard, so seeding again after a restart meets the earlier
/// copies' watermarks instead of storing them on another shard. Best effort within
/// [`SEEDING_DEADLINE`]: a shard that is down costs its share, never the start.
async fn seed_replay(
    run_dir: &Path,
    replay: &[String],
    rpc_timeout: Duration,
    security: &vlngpt_proto::security::ClientSecurity,
    records: &[TrajectoryRecord],
    cancel: &CancellationToken,
) -> Result<()> {
    if run_dir.join(SEEDING_DONE).exists() {
        tracing::info!("replay was seeded by an earlier start of this run");
        return Ok(());
    }
    let retry = run_dir.join(SEEDING_STARTED).exists();
    let marker = run_dir.join(SEEDING_STARTED);
    std::fs::write(&marker, b"").map_err(|source| Error::Io { path: marker.clone(), source })?;
    let token = cancel.child_token();
    let writer = InsertWriter::start(replay, 256, rpc_timeout, security, token.clone())?;
    let deadline = tokio::time::Instant::now() + SEEDING_DEADLINE;
    let mut queued = 0;
    for r in records {
        match tokio::time::timeout_at(deadline, writer.send_pinned(r, retry)).await {
            Ok(sent) => {
                sent?;
                queued += 1;
            }
            Err(_) => break,
        }
    }
    let all = writer.drain(deadline.saturating_duration_since(tokio::time::Instant::now())).await;
    // what a shard that is down still holds is given up, not waited for
    token.cancel();
    writer.close().await;
    if all && queued == records.len() {
        let done = run_dir.join(SEEDING_DONE);
        std::fs::write(&done, b"").map_err(|source| Error::Io { path: done.clone(), source })?;
        tracing::info!(trajectories = records.len(), "replay seeded with expert trajectories");
    } else {
        tracing::warn!(
            queued,
            of = records.len(),
            acknowledged_all = all,
            "seeding replay ran out of time: training starts without the rest"
        );
    }
    Ok(())
}

/// Appends a record to a JSONL file of `run_dir`, mirrored into its TensorBoard events
/// under `section` ([`crate::tensorboard::mirror`]).
fn append_jsonl(run_dir: &Path, file: &str, section: &str, value: &serde_json::Value) -> Result<()> {
    crate::tensorboard::mirror(run_dir, section, value);
    let path = &run_dir.join(file);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::Io { path: path.to_path_buf(), source: e })?;
    writeln!(f, "{value}").map_err(|e| Error::Io { path: path.to_path_buf(), source: e })
}

/// Publishes the next version, recording it in the run directory first.
fn publish(trainer: &mut OnlineTrainer, shared: &LearnerShared, run_dir: &Path) -> Result<()> {
    let snapshot = trainer.next_snapshot()?;
    crate::checkpoint::record_published(run_dir, snapshot.version)?;
    shared.publish(snapshot);
    Ok(())
}

/// A periodic evaluation: the same first episodes of each split every time, a line of
/// `eval.jsonl` each (the points of the online curves).
fn evaluate_periodic(trainer: &OnlineTrainer, run_dir: &Path) -> Result<Vec<(String, Summary)>> {
    let n = trainer.config().periodic_limit();
    let mut out = Vec::new();
    for split in trainer.eval_splits() {
        if let Some((summary, _)) = trainer.evaluate(&split, Some(n))? {
            log_evaluation(trainer, run_dir, &split, &summary, true)?;
            out.push((split, summary));
        }
    }
    Ok(out)
}

fn log_evaluation(
    trainer: &OnlineTrainer,
    run_dir: &Path,
    split: &str,
    summary: &Summary,
    periodic: bool,
) -> Result<()> {
    let section = format!("{}/{split}", if periodic { "eval_periodic" } else { "eval" });
    append_jsonl(
        run_dir,
        "eval.jsonl",
        &section,
        &json!({
            "step": trainer.step(), "version": trainer.version(), "split": split, "summary": summary,
            "episodes": summary.episodes, "periodic": periodic,
        }),
    )
}

/// Evaluations per split: the whole set and the periodic subset.
type Evaluations = (Vec<(String, Summary)>, Vec<(String, Summary)>);

/// The final evaluation (`eval_episodes` per split): predictions and per-episode metrics
/// written beside the checkpoint's run directory, a line of `eval.jsonl` for the whole
/// set and one for the periodic subset (its first episodes, so the curves end here).
/// Returns the summaries of both.
fn evaluate(trainer: &OnlineTrainer, run_dir: &Path) -> Result<Evaluations> {
    let mut out = Vec::new();
    let mut subsets = Vec::new();
    let n = trainer.config().periodic_limit();
    for split in trainer.eval_splits() {
        if let Some((summary, result)) = trainer.evaluate(&split, trainer.config().eval_episodes)? {
            let subset = Summary::from_episodes(result.metrics.iter().take(n));
            if summary.episodes >= subset.episodes && subset.episodes > 0 {
                log_evaluation(trainer, run_dir, &split, &subset, true)?;
                subsets.push((split.clone(), subset));
            }
            log_evaluation(trainer, run_dir, &split, &summary, false)?;
            let preds = run_dir.join(format!("{split}_preds.json"));
            vlngpt_common::predictions::write_predictions(&preds, &result.predictions)?;
            vlngpt_common::metrics::MetricsFile::new(&split, trainer.split_identity(&split), &result.metrics)
                .write(&run_dir.join(format!("{split}_preds.metrics.json")))?;
            out.push((split, summary));
        }
    }
    Ok((out, subsets))
}

/// Records a periodic-subset evaluation of the checkpoint `dir` of `step` (the measure
/// every point of the curves shares) as the run's best when it beats the recorded one.
fn note_evaluation(run_dir: &Path, dir: &Path, step: u64, summaries: &[(String, Summary)]) -> Result<()> {
    if let Some(best) = crate::checkpoint::record_evaluation(run_dir, dir, step as i64, summaries)? {
        tracing::info!(step, checkpoint = %best.checkpoint, split = %best.split, sr = best.sr, "best checkpoint so far");
    }
    Ok(())
}

/// Runs the learner until its iterations are done or `cancel` fires.
pub async fn run(
    config: LearnerConfig,
    inputs: LearnerInputs,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    cancel: CancellationToken,
) -> Result<LearnerOutcome> {
    std::fs::create_dir_all(&config.run_dir).map_err(|e| Error::Io { path: config.run_dir.clone(), source: e })?;
    let mut resumed = None;
    let start_from = match latest_checkpoint(&config.run_dir) {
        Some(resume) if resume.join(crate::online::ONLINE_STATE).is_file() => {
            tracing::info!(checkpoint = %resume.display(), "resuming online fine-tuning");
            resumed = Some(resume.clone());
            resume
        }
        // a run directory that names a checkpoint it cannot resume from is never silently
        // restarted from --init: that would send the step and the weight version backwards
        Some(resume) => {
            return Err(Error::Checkpoint {
                path: resume.clone(),
                message: format!(
                    "{}/checkpoints/{} names this checkpoint, which {}; refusing to start over from --init \
                     (move the run directory away to start afresh)",
                    config.run_dir.display(),
                    crate::checkpoint::LATEST,
                    if resume.is_dir() { "has no online.json" } else { "does not exist" }
                ),
            })
        }
        None => config.init.clone().ok_or_else(|| {
            Error::Config(
                "no checkpoint to start from: pass --init (a pre-training checkpoint) or resume a run directory".into(),
            )
        })?,
    };
    let LearnerInputs { data, texts, encoder_identity } = inputs;
    let online = config.online.clone();
    let device = config.device;
    let (mut trainer, data) = tokio::task::spawn_blocking(move || {
        OnlineTrainer::from_checkpoint(&start_from, &data, texts, &encoder_identity, online, device).map(|t| (t, data))
    })
    .await
    .map_err(|e| Error::Task { what: "trainer setup", reason: e.to_string() })??;
    // the lines a run stopped after its last checkpoint logged past it go, and so do the
    // evaluations this run makes again: of the initial weights at step 0, the final one at
    // the last step
    let (start, iterations) = (trainer.step(), trainer.config().iterations);
    let evaluates_again = (start == 0 && trainer.config().eval_every > 0 && iterations > 0) || start >= iterations;
    crate::jsonl::drop_steps_after(&config.run_dir.join("metrics.jsonl"), start as i64)?;
    crate::jsonl::drop_steps_after(&config.run_dir.join("eval.jsonl"), start as i64 - i64::from(evaluates_again))?;

    let metrics = LearnerMetrics::new();
    let server_security = config.security.server(&metrics.registry).map_err(|e| Error::Config(e.to_string()))?;
    let client_security = config.security.client().map_err(|e| Error::Config(e.to_string()))?;
    let serve_cancel = cancel.child_token();
    let shared = LearnerShared::new(metrics.clone(), serve_cancel.clone());
    // a resumed learner reports the step it resumed at before its first new step
    shared.step.store(trainer.step(), Ordering::Relaxed);
    trainer.raise_version_floor(crate::checkpoint::published_version(&config.run_dir)?);
    publish(&mut trainer, &shared, &config.run_dir)?;
    vlngpt_proto::telemetry::spawn_metrics(metrics_listener, metrics.registry.clone(), serve_cancel.clone());
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<LearnerServer<LearnerService>>().await;
    let service = LearnerServer::new(LearnerService::new(shared.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let c = serve_cancel.clone();
    let server = tokio::spawn(
        vlngpt_proto::transport::server(&server_security)
            .map_err(Error::Config)?
            .add_service(InterceptedService::new(health, server_security.auth.clone()))
            .add_service(InterceptedService::new(service, server_security.auth.clone()))
            .serve_with_incoming_shutdown(
                vlngpt_proto::transport::incoming(listener),
                async move { c.cancelled().await },
            ),
    );

    // seed replay with demonstrations (idempotent: fixed actor id and sequences)
    if trainer.step() == 0 && config.online.seed_trajectories > 0 {
        // the trainer's demonstrations are `seed_records` of every train episode, in order
        let records = match trainer.demonstrations() {
            [] => seed_records(&data, config.online.seed_trajectories, trainer.sim(), trainer.eval_return())?,
            all => all.iter().take(config.online.seed_trajectories).cloned().collect(),
        };
        seed_replay(&config.run_dir, &config.replay, config.rpc_timeout, &client_security, &records, &cancel).await?;
    }

    let shards = ShardSet::new(&config.replay, config.rpc_timeout, &client_security)?;
    let (batch_tx, batch_rx) = bounded::<Vec<(TrajectoryRecord, u64)>>(2);
    let stop = Arc::new(AtomicBool::new(false));
    let prefetch = {
        let shared = shared.clone();
        let cancel = cancel.clone();
        let stop = stop.clone();
        let (batch_size, sampler, lag, wait) =
            (config.online.replay_per_step(), config.sampler, config.online.max_policy_lag, config.sample_wait);
        let metrics = metrics.clone();
        tokio::spawn(async move {
            while !cancel.is_cancelled() && !stop.load(Ordering::Relaxed) {
                let (batch, errors) = shards.sample(batch_size, sampler, shared.version(), lag, wait).await;
                metrics.replay_size.set(shards.known_size() as i64);
                metrics.replay_shard_errors.inc_by(errors.len() as u64);
                let skipped =
                    errors.iter().filter_map(vlngpt_replay::Error::endpoint).collect::<std::collections::BTreeSet<_>>();
                if skipped.len() as i64 != metrics.replay_shards_skipped.get() {
                    tracing::warn!(skipped = ?skipped, "replay shards skipped by sampling (failed or timed out)");
                }
                metrics.replay_shards_skipped.set(skipped.len() as i64);
                for e in &errors {
                    tracing::debug!(error = %e, "sample failed on a shard");
                }
                if batch.is_empty() {
                    metrics.sample_failures.inc();
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
                let mut item: Vec<(TrajectoryRecord, u64)> = batch.into_iter().map(|s| (s.record, s.lag)).collect();
                loop {
                    match batch_tx.try_send(item) {
                        Ok(()) => break,
                        Err(TrySendError::Full(back)) => {
                            item = back;
                            if cancel.is_cancelled() || stop.load(Ordering::Relaxed) {
                                return;
                            }
                            tokio::time::sleep(Duration::from_millis(5)).await;
                        }
                        Err(TrySendError::Disconnected(_)) => return,
                    }
                }
            }
        })
    };

    let run_dir = config.run_dir.clone();
    let progress = config.progress;
    let train_cancel = cancel.clone();
    let train_shared = shared.clone();
    let outcome = tokio::task::spawn_blocking(move || -> Result<LearnerOutcome> {
        let total = trainer.config().iterations;
        let mut last_saved: Option<(u64, PathBuf)> = resumed.map(|dir| (trainer.step(), dir));
        let bar = progress_bar(total, "fine-tuning", " {msg}", progress);
        bar.set_position(trainer.step());
        let mut lag_sum = 0f64;
        let mut unusable = 0u32;
        let mut lag_histogram = std::collections::BTreeMap::new();
        let mut lag_count = 0u64;
        let started = Instant::now();
        let mut recent = Instant::now();
        let mut interrupted = false;
        // the starting point of the online curves: the initial weights, evaluated as every
        // periodic evaluation is (goal-blind greedy rollouts on the same episodes)
        if trainer.step() == 0 && trainer.config().eval_every > 0 && total > 0 {
            for (split, s) in evaluate_periodic(&trainer, &run_dir)? {
                tracing::info!(step = 0, %split, sr = s.sr, spl = s.spl, "evaluation of the initial weights");
            }
        }
        while trainer.step() < total {
            if train_cancel.is_cancelled() {
                interrupted = true;
                break;
            }
            let batch = match batch_rx.recv_timeout(Duration::from_millis(200)) {
                Ok(b) => b,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => {
                    interrupted = true;
                    break;
                }
            };
            let (records, lags): (Vec<TrajectoryRecord>, Vec<u64>) = batch.into_iter().unzip();
            // lag is a property of policy data; seeded demonstrations have none
            let lags: Vec<u64> = records.iter().zip(&lags).filter(|(r, _)| !r.offline).map(|(_, &l)| l).collect();
            for &l in &lags {
                train_shared.metrics.policy_lag.observe(l as f64);
                *lag_histogram.entry(l).or_insert(0u64) += 1;
            }
            lag_sum += lags.iter().sum::<u64>() as f64;
            lag_count += lags.len() as u64;
            let Some(report) = trainer.train_step(&records)? else {
                unusable += 1;
                tracing::warn!(
                    trajectories = records.len(),
                    consecutive = unusable,
                    "no sampled trajectory matches this learner's data (scans, instructions or candidates); batch skipped"
                );
                if unusable >= MAX_UNUSABLE_BATCHES {
                    return Err(Error::Config(format!(
                        "{unusable} sampled batches in a row held no trajectory of this learner's data: replay is fed by actors on other data or features"
                    )));
                }
                continue;
            };
            unusable = 0;
            let m = &train_shared.metrics;
            m.steps.inc();
            m.loss.set(report.loss);
            m.entropy.set(report.entropy);
            m.temperature.set(report.temperature);
            let per_s = 1.0 / recent.elapsed().as_secs_f64().max(1e-9);
            recent = Instant::now();
            m.steps_per_second.set(per_s);
            train_shared.step.store(trainer.step(), Ordering::Relaxed);
            let mean_lag = lags.iter().sum::<u64>() as f64 / lags.len().max(1) as f64;
            append_jsonl(
                &run_dir,
                "metrics.jsonl",
                "online",
                &json!({
                    "step": report.step, "loss": report.loss, "nll": report.nll, "teacher_nll": report.teacher_nll,
                    "entropy": report.entropy,
                    "target_entropy": report.target_entropy, "temperature": report.temperature, "lr": report.lr,
                    "version": trainer.version(), "policy_lag_mean": mean_lag, "skipped": report.skipped,
                    "trajectories": report.trajectories, "demonstrations": report.demonstrations,
                    "steps_per_second": per_s, "replay_size": m.replay_size.get(), "actors": m.actors.get(),
                    "wall_seconds": started.elapsed().as_secs_f64(),
                }),
            )?;
            bar.set_position(trainer.step());
            bar.set_message(format!(
                "loss {:.3} H {:.2} λ {:.3} v{} lag {:.1}",
                report.loss,
                report.entropy,
                report.temperature,
                trainer.version(),
                mean_lag
            ));
            let step = trainer.step();
            if step % trainer.config().publish_every.max(1) == 0 {
                publish(&mut trainer, &train_shared, &run_dir)?;
            }
            if trainer.config().checkpoint_every > 0 && step % trainer.config().checkpoint_every == 0 {
                last_saved = Some((step, trainer.save(&run_dir)?));
            }
            if trainer.config().eval_every > 0 && step % trainer.config().eval_every == 0 && step < total {
                let summaries = evaluate_periodic(&trainer, &run_dir)?;
                for (split, s) in &summaries {
                    tracing::info!(step, %split, sr = s.sr, spl = s.spl, "evaluation");
                }
                if let Some((_, dir)) = last_saved.as_ref().filter(|(saved, _)| *saved == step) {
                    note_evaluation(&run_dir, dir, step, &summaries)?;
                }
            }
        }
        bar.finish_and_clear();
        // a step already saved (a periodic save at the last step, or a finished run
        // resumed) is not saved again: a second copy would push an older one out
        let checkpoint = match last_saved {
            Some((step, dir)) if step == trainer.step() => dir,
            _ => trainer.save(&run_dir)?,
        };
        let summaries = if interrupted {
            Vec::new()
        } else {
            let (summaries, subsets) = evaluate(&trainer, &run_dir)?;
            note_evaluation(&run_dir, &checkpoint, trainer.step(), &subsets)?;
            summaries
        };
        Ok(LearnerOutcome {
            steps: trainer.step(),
            version: trainer.version(),
            checkpoint,
            summaries,
            interrupted,
            mean_policy_lag: lag_sum / lag_count.max(1) as f64,
            policy_lags: lag_histogram,
            train_seconds: started.elapsed().as_secs_f64(),
        })
    })
    .await
    .map_err(|e| Error::Task { what: "the training thread", reason: e.to_string() });
    stop.store(true, Ordering::Relaxed);
    let _ = prefetch.await;
    if config.linger && matches!(&outcome, Ok(Ok(o)) if !o.interrupted) {
        tracing::info!("training finished; serving the final weights until stopped");
        cancel.cancelled().await;
    }
    serve_cancel.cancel();
    let _ = server.await;
    let outcome = outcome??;
    if let Err(e) = crate::curves::plot_online_curves(&config.run_dir) {
        tracing::warn!(error = %e, "could not draw the online learning curves");
    }
    Ok(outcome)
}
