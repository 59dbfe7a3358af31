//! Transport settings shared by every server and client: TCP_NODELAY on every connection
//! (small request/response messages must not wait for delayed ACKs), HTTP/2 keepalives
//! that detect dead peers on long-lived streams, and flow-control windows large enough
//! for the weight stream's 1 MiB chunks.

use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};
use tokio_stream::wrappers::TcpListenerStream;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::{Endpoint, Server};

/// HTTP/2 stream window.
pub const STREAM_WINDOW: u32 = 8 << 20;
/// HTTP/2 connection window.
pub const CONNECTION_WINDOW: u32 = 32 << 20;
/// Keepalive ping interval.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// A peer that does not answer a keepalive ping within this is dead.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// A server builder with the shared settings.
pub fn server() -> Server {
    Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .initial_stream_window_size(Some(STREAM_WINDOW))
        .initial_connection_window_size(Some(CONNECTION_WINDOW))
}

/// The connections of `listener`, with TCP_NODELAY set.
pub fn incoming(listener: TcpListener) -> impl Stream<Item = std::io::Result<TcpStream>> {
    TcpListenerStream::new(listener).map(|conn| {
        let conn = conn?;
        conn.set_nodelay(true)?;
        Ok(conn)
    })
}

/// A client endpoint for `uri` (`http://host:port`) with the shared settings.
pub fn endpoint(uri: &str, connect_timeout: Duration) -> Result<Endpoint, String> {
    Ok(Endpoint::from_shared(uri.to_string())
        .map_err(|e| format!("endpoint '{uri}': {e}"))?
        .connect_timeout(connect_timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW))
}
