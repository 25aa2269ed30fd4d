//! The HTTP listener's accept loop. axum's own `serve` gives hyper no timer,
//! so a client that sends half a request holds its connection for ever, and
//! nothing bounds how many it may hold. Here each request's headers must
//! arrive within a limit, and connections beyond a cap are closed at once
//! (and counted), so the dashboard and `/metrics` cannot be starved by a
//! client on the network; the gRPC port is a listener of its own either way.

use std::future::Future;
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::serve::Listener;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tower::ServiceExt;

use crate::connection_cap::ConnectionCap;

/// What one client may hold of the HTTP listener.
#[derive(Debug, Clone, Copy)]
pub struct HttpLimits {
    /// Time allowed for a request's headers, from its first byte (and for the
    /// next request on a kept-alive connection).
    pub header_timeout: Duration,
    /// Connections open at once; more are closed on arrival.
    pub max_connections: usize,
}

/// How long open connections (a dashboard stream, a slow reader) may take to
/// finish once shutdown begins, before they are dropped.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Serves `app` on `listener` under `limits` until `shutdown` completes.
pub async fn serve<L>(
    mut listener: L,
    app: Router,
    limits: HttpLimits,
    refused: prometheus::IntCounter,
    shutdown: impl Future<Output = ()>,
) -> std::io::Result<()>
where
    L: Listener,
    L::Io: Unpin,
{
    let cap = ConnectionCap::new("HTTP", limits.max_connections, refused);
    let graceful = GracefulShutdown::new();
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout);
    builder.http2().timer(TokioTimer::new());
    tokio::pin!(shutdown);
    loop {
        let (io, _addr) = tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => accepted,
        };
        let Some(permit) = cap.admit() else {
            drop(io);
            continue;
        };
        let service = TowerToHyperService::new(
            app.clone()
                .map_request(|req: hyper::Request<Incoming>| req.map(Body::new)),
        );
        let conn = graceful.watch(
            builder
                .serve_connection_with_upgrades(TokioIo::new(io), service)
                .into_owned(),
        );
        tokio::spawn(async move {
            // A refused or timed-out request ends its connection; nothing to report.
            let _ = conn.await;
            drop(permit);
        });
    }
    drop(listener);
    if tokio::time::timeout(SHUTDOWN_GRACE, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!("HTTP connections still open after the shutdown grace; dropped");
    }
    Ok(())
}
