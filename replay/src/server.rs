//! Running a replay shard: open (and recover) the store, serve `Replay` and
//! `grpc.health.v1` on the given listener, `/metrics` on another, run the periodic sync of
//! the `IntervalMs` policy, and shut down when the token is cancelled (syncing the log).

use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::service::interceptor::InterceptedService;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;
use vlngpt_proto::pb::replay_server::ReplayServer;
use vlngpt_proto::security::SecuritySettings;
use vlngpt_proto::telemetry::Health;
use vlngpt_proto::MAX_MESSAGE_BYTES;

use crate::config::ShardConfig;
use crate::error::{Error, Result};
use crate::metrics::ReplayMetrics;
use crate::service::{ReplayService, Shard};
use crate::store::Store;
use crate::wal::SyncPolicy;

/// Syncs the shard's log on a blocking thread; failures are logged (`when` names the sync).
async fn sync_store(shard: &Arc<Shard>, when: &'static str) {
    let shard = shard.clone();
    let _ = tokio::task::spawn_blocking(move || {
        if let Ok(mut store) = shard.store.lock() {
            if let Err(e) = store.sync() {
                tracing::error!(error = %e, when, "replay sync failed");
            }
        }
    })
    .await;
}

/// How often a shard checks that it can write its log (and, while it cannot, tries again).
pub const LOG_PROBE_INTERVAL: Duration = Duration::from_millis(500);

/// Keeps both health checks truthful: `grpc.health.v1` (the overall status and the
/// `Replay` service) says NOT_SERVING and `/healthz` answers 503 with the reason while the
/// log cannot be written; every [`LOG_PROBE_INTERVAL`] the shard tries to start a fresh
/// segment, and reports SERVING again by itself once writes succeed.
async fn watch_log(shard: Arc<Shard>, reporter: HealthReporter, http: Health, cancel: CancellationToken) {
    let mut writable = true;
    loop {
        tokio::select! {
            _ = tokio::time::sleep(LOG_PROBE_INTERVAL) => {}
            _ = cancel.cancelled() => return,
        }
        let probe = shard.clone();
        let state = tokio::task::spawn_blocking(move || {
            // the probe write runs outside the lock: samples go on meanwhile
            let needed = probe.store.lock().ok()?.log_probe();
            let space = needed.map(|p| p.run());
            let mut store = probe.store.lock().ok()?;
            let ok = store.resume_log(space);
            probe.metrics.log_writable.set(i64::from(ok));
            Some(if ok { None } else { Some(store.log_error().unwrap_or("the log segment is poisoned").to_string()) })
        })
        .await
        .ok()
        .flatten();
        let Some(error) = state else { continue };
        match (writable, error) {
            (true, Some(reason)) => {
                writable = false;
                tracing::error!(%reason, "replay log not writable: health NOT_SERVING, inserts refused");
                reporter.set_not_serving::<ReplayServer<ReplayService>>().await;
                reporter.set_service_status("", ServingStatus::NotServing).await;
                http.set_unhealthy(format!("replay log not writable: {reason}"));
            }
            (false, None) => {
                writable = true;
                tracing::info!("replay log writable again: health SERVING");
                reporter.set_serving::<ReplayServer<ReplayService>>().await;
                reporter.set_service_status("", ServingStatus::Serving).await;
                http.set_healthy();
            }
            (false, Some(reason)) => http.set_unhealthy(format!("replay log not writable: {reason}")),
            (true, None) => {}
        }
    }
}

/// Serves a shard until `cancel` fires; every call must pass `security`'s token check.
pub async fn run(
    config: ShardConfig,
    security: SecuritySettings,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    cancel: CancellationToken,
) -> Result<()> {
    let name = config.name.clone();
    let sync = config.sync;
    let (store, recovery) = tokio::task::spawn_blocking(move || Store::open(config))
        .await
        .map_err(|e| Error::Task { what: "opening the store", reason: e.to_string() })??;
    tracing::info!(
        shard = %name,
        items = recovery.items,
        segments = recovery.segments,
        damaged = recovery.damage.len(),
        missing = recovery.missing.len(),
        strays = recovery.strays.len(),
        quarantined = recovery.quarantined.len(),
        read_seconds = format!("{:.2}", recovery.read_seconds),
        index_seconds = format!("{:.2}", recovery.index_seconds),
        "replay shard opened"
    );
    let metrics = ReplayMetrics::new(&name);
    metrics.recovery_problems.set((recovery.damage.len() + recovery.missing.len() + recovery.strays.len()) as i64);
    metrics.log_writable.set(i64::from(store.log_error().is_none()));
    let security = security.server(&metrics.registry).map_err(|e| Error::Config(e.to_string()))?;
    let shard = Arc::new(Shard::new(store, metrics, cancel.clone()));
    if let SyncPolicy::IntervalMs(ms) = sync {
        let shard = shard.clone();
        let cancel = cancel.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(ms.max(1)));
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = cancel.cancelled() => break,
                }
                sync_store(&shard, "periodic").await;
            }
        });
    }
    let http_health = Health::default();
    vlngpt_proto::telemetry::spawn_metrics_with_health(
        metrics_listener,
        shard.metrics.registry.clone(),
        http_health.clone(),
        cancel.clone(),
    );
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<ReplayServer<ReplayService>>().await;
    tokio::spawn(watch_log(shard.clone(), reporter, http_health, cancel.clone()));
    let service = ReplayServer::new(ReplayService::new(shard.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let addr = listener.local_addr().ok();
    tracing::info!(shard = %name, addr = ?addr, "replay serving");
    let shutdown = cancel.clone();
    let served = vlngpt_proto::transport::server(&security)
        .map_err(Error::Config)?
        .add_service(InterceptedService::new(health, security.auth.clone()))
        .add_service(InterceptedService::new(service, security.auth.clone()))
        .serve_with_incoming_shutdown(
            vlngpt_proto::transport::incoming(listener),
            async move { shutdown.cancelled().await },
        )
        .await;
    sync_store(&shard, "final").await;
    served.map_err(|e| Error::Transport(format!("serving: {e}")))?;
    tracing::info!(shard = %name, "replay shard stopped");
    Ok(())
}
