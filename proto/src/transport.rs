//! Transport settings shared by every server and client: TCP_NODELAY on every connection
//! (small request/response messages must not wait for delayed ACKs), HTTP/2 keepalives
//! that detect dead peers on long-lived streams, and flow-control windows large enough
//! for the weight stream's 1 MiB chunks, a cap on concurrent streams per connection, and
//! the TLS and token settings of [`crate::security`].

use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};
use tokio_stream::wrappers::TcpListenerStream;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::{Endpoint, Server};

use crate::security::{AuthChannel, ClientSecurity, ServerSecurity};

/// HTTP/2 stream window.
pub const STREAM_WINDOW: u32 = 8 << 20;
/// HTTP/2 connection window.
pub const CONNECTION_WINDOW: u32 = 32 << 20;
/// Largest HTTP/2 frame a peer may send us: 1 MiB instead of the 16 KiB default, so a
/// weight chunk travels in one frame rather than 64 (framing was the ceiling of one
/// large stream).
pub const MAX_FRAME: u32 = 1 << 20;
/// Keepalive ping interval.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// A peer that does not answer a keepalive ping within this is dead.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);
/// Most concurrent HTTP/2 streams (calls) one connection may have open.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;

/// A server builder with the shared settings and, when configured, TLS.
pub fn server(security: &ServerSecurity) -> Result<Server, String> {
    let builder = Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .initial_stream_window_size(Some(STREAM_WINDOW))
        .initial_connection_window_size(Some(CONNECTION_WINDOW))
        .max_frame_size(Some(MAX_FRAME))
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION));
    match &security.tls {
        Some(tls) => builder.tls_config(tls.clone()).map_err(|e| format!("TLS settings: {e}")),
        None => Ok(builder),
    }
}

/// The connections of `listener`, with TCP_NODELAY set.
pub fn incoming(listener: TcpListener) -> impl Stream<Item = std::io::Result<TcpStream>> {
    TcpListenerStream::new(listener).map(|conn| {
        let conn = conn?;
        conn.set_nodelay(true)?;
        Ok(conn)
    })
}

/// Environment variable that maps addresses to others for every address a process
/// listens on or dials: `from=to,from=to` with `host:port` on both sides. It lets the
/// processes of a cluster's manifests run on one machine as written (service names and
/// container ports mapped to loopback ports); a real cluster leaves it unset.
pub const ADDRESS_MAP_ENV: &str = "VLNGPT_ADDRESS_MAP";

fn address_map() -> &'static std::collections::HashMap<String, String> {
    static MAP: std::sync::OnceLock<std::collections::HashMap<String, String>> = std::sync::OnceLock::new();
    MAP.get_or_init(|| std::env::var(ADDRESS_MAP_ENV).map(|v| parse_address_map(&v)).unwrap_or_default())
}

/// Parses `from=to,from=to` (entries without `=` are ignored).
pub fn parse_address_map(text: &str) -> std::collections::HashMap<String, String> {
    text.split(',')
        .filter_map(|pair| pair.split_once('='))
        .map(|(from, to)| (from.trim().to_string(), to.trim().to_string()))
        .filter(|(from, to)| !from.is_empty() && !to.is_empty())
        .collect()
}

/// `addr` (`host:port`, optionally with a scheme) after [`ADDRESS_MAP_ENV`].
pub fn mapped_address(addr: &str) -> String {
    let (scheme, rest) = match addr.split_once("://") {
        Some((s, r)) => (Some(s), r),
        None => (None, addr),
    };
    let mapped = address_map().get(rest).map_or(rest, String::as_str);
    match scheme {
        Some(s) => format!("{s}://{mapped}"),
        None => mapped.to_string(),
    }
}

/// The host of `host:port`, with or without a scheme (IPv6 brackets removed).
pub fn host_of(uri: &str) -> String {
    let rest = uri.split_once("://").map_or(uri, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or(rest);
    let host = match authority.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => authority,
    };
    host.trim_start_matches('[').trim_end_matches(']').to_string()
}

/// `uri` with the scheme that `tls` calls for: `host:port`, `http://host:port` and
/// `https://host:port` are all accepted.
pub fn normalize_uri(uri: &str, tls: bool) -> String {
    let rest = uri.strip_prefix("https://").or_else(|| uri.strip_prefix("http://")).unwrap_or(uri);
    format!("{}://{rest}", if tls { "https" } else { "http" })
}

/// A client endpoint for `uri` with the shared settings and, when configured, TLS.
pub fn endpoint(uri: &str, connect_timeout: Duration, security: &ClientSecurity) -> Result<Endpoint, String> {
    let mapped = mapped_address(uri);
    let normalized = normalize_uri(&mapped, security.tls.is_some());
    let endpoint = Endpoint::from_shared(normalized).map_err(|e| format!("endpoint '{uri}': {e}"))?;
    let endpoint = match &security.tls {
        Some(tls) => {
            let mut tls = tls.clone();
            if mapped != uri && !security.fixed_domain {
                // the certificate names the host as written, not where the map sends it
                tls = tls.domain_name(host_of(uri));
            }
            endpoint.tls_config(tls).map_err(|e| format!("endpoint '{uri}': TLS settings: {e}"))?
        }
        None => endpoint,
    };
    Ok(endpoint
        .connect_timeout(connect_timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .max_frame_size(MAX_FRAME))
}

/// A lazily connected channel to `uri` whose calls carry the client's token.
pub fn channel(uri: &str, connect_timeout: Duration, security: &ClientSecurity) -> Result<AuthChannel, String> {
    let channel = endpoint(uri, connect_timeout, security)?.connect_lazy();
    Ok(AuthChannel::new(channel, security.token.clone()))
}

/// A token cancelled on SIGTERM or Ctrl-C (spawned on the current runtime): how every
/// vlngpt process shuts down cleanly.
pub fn cancel_on_shutdown_signal() -> tokio_util::sync::CancellationToken {
    let cancel = tokio_util::sync::CancellationToken::new();
    let c = cancel.clone();
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(mut term) => {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("shutting down");
        c.cancel();
    });
    cancel
}

#[cfg(test)]
mod tests {
    use super::{host_of, normalize_uri, parse_address_map};

    #[test]
    fn schemes_follow_tls() {
        assert_eq!(normalize_uri("replay-0:50051", false), "http://replay-0:50051");
        assert_eq!(normalize_uri("http://a:1", true), "https://a:1");
        assert_eq!(normalize_uri("https://a:1", false), "http://a:1");
    }

    #[test]
    fn hosts_come_without_scheme_or_port() {
        assert_eq!(host_of("https://replay-0.replay:50051"), "replay-0.replay");
        assert_eq!(host_of("learner:50061"), "learner");
        assert_eq!(host_of("[::1]:8080"), "::1");
    }

    #[test]
    fn address_maps_parse_pairs() {
        let m = parse_address_map("replay-0.replay:50051=127.0.0.1:4001, 0.0.0.0:9090=127.0.0.1:4002,junk,=x");
        assert_eq!(m.len(), 2);
        assert_eq!(m["replay-0.replay:50051"], "127.0.0.1:4001");
        assert_eq!(m["0.0.0.0:9090"], "127.0.0.1:4002");
    }
}
