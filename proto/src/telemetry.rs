//! The HTTP side every vlngpt process serves next to its gRPC port: `/metrics`
//! (Prometheus text format), `/healthz` (200 while the process is healthy, 503 with the
//! reason while it is not: readiness) and `/livez` (200 while the process runs: liveness,
//! so a shard whose disk is full is taken out of rotation, not restarted in a loop).

use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;
use prometheus::{Encoder, Registry, TextEncoder};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

/// Renders a registry in the Prometheus text format.
pub fn render(registry: &Registry) -> String {
    let mut buffer = Vec::new();
    if let Err(e) = TextEncoder::new().encode(&registry.gather(), &mut buffer) {
        tracing::error!(error = %e, "encoding metrics failed");
    }
    String::from_utf8(buffer).unwrap_or_default()
}

/// Whether a process can do its work, as `/healthz` reports it: healthy unless told why not.
#[derive(Debug, Clone, Default)]
pub struct Health(std::sync::Arc<std::sync::RwLock<Option<String>>>);

impl Health {
    /// Marks the process unable to work, with the reason `/healthz` shows.
    pub fn set_unhealthy(&self, reason: impl Into<String>) {
        if let Ok(mut r) = self.0.write() {
            *r = Some(reason.into());
        }
    }

    /// Marks the process healthy again.
    pub fn set_healthy(&self) {
        if let Ok(mut r) = self.0.write() {
            *r = None;
        }
    }

    /// Why the process is unhealthy (`None`: healthy).
    pub fn reason(&self) -> Option<String> {
        self.0.read().ok().and_then(|r| r.clone())
    }
}

/// Serves `/metrics` and `/healthz` on `listener` until `cancel` fires.
pub async fn serve_metrics(
    listener: TcpListener,
    registry: Registry,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    serve_metrics_with_health(listener, registry, Health::default(), cancel).await
}

/// [`serve_metrics`] whose `/healthz` answers 503 with the reason while `health` says so.
pub async fn serve_metrics_with_health(
    listener: TcpListener,
    registry: Registry,
    health: Health,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let app = Router::new()
        .route(
            "/metrics",
            get(move || {
                let body = render(&registry);
                async move { ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], body) }
            }),
        )
        .route("/livez", get(|| async { (StatusCode::OK, "ok").into_response() }))
        .route(
            "/healthz",
            get(move || {
                let state = health.reason();
                async move {
                    match state {
                        None => (StatusCode::OK, "ok".to_string()).into_response(),
                        Some(reason) => {
                            (StatusCode::SERVICE_UNAVAILABLE, format!("unhealthy: {reason}")).into_response()
                        }
                    }
                }
            }),
        );
    axum::serve(listener, app).with_graceful_shutdown(async move { cancel.cancelled().await }).await
}

/// Serves `/metrics` and `/healthz` on `listener` in a task (if given), logging failures.
pub fn spawn_metrics(listener: Option<TcpListener>, registry: Registry, cancel: CancellationToken) {
    spawn_metrics_with_health(listener, registry, Health::default(), cancel)
}

/// [`spawn_metrics`] with a `/healthz` that follows `health`.
pub fn spawn_metrics_with_health(
    listener: Option<TcpListener>,
    registry: Registry,
    health: Health,
    cancel: CancellationToken,
) {
    if let Some(listener) = listener {
        tokio::spawn(async move {
            if let Err(e) = serve_metrics_with_health(listener, registry, health, cancel).await {
                tracing::error!(error = %e, "metrics endpoint failed");
            }
        });
    }
}
