//! The HTTP side every vlngpt process serves next to its gRPC port: `/metrics`
//! (Prometheus text format) and `/healthz` (200 while the process runs, for HTTP probes).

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

/// Serves `/metrics` and `/healthz` on `listener` until `cancel` fires.
pub async fn serve_metrics(
    listener: TcpListener,
    registry: Registry,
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
        .route("/healthz", get(|| async { (StatusCode::OK, "ok").into_response() }));
    axum::serve(listener, app).with_graceful_shutdown(async move { cancel.cancelled().await }).await
}

/// Serves `/metrics` and `/healthz` on `listener` in a task (if given), logging failures.
pub fn spawn_metrics(listener: Option<TcpListener>, registry: Registry, cancel: CancellationToken) {
    if let Some(listener) = listener {
        tokio::spawn(async move {
            if let Err(e) = serve_metrics(listener, registry, cancel).await {
                tracing::error!(error = %e, "metrics endpoint failed");
            }
        });
    }
}
