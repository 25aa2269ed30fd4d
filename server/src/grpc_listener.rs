//! The gRPC listener's connections. tonic serves whatever the listener
//! accepts for as long as it stays open, and a client that connects and sends
//! nothing is never told to go: each holds a socket for ever. Here a
//! connection must send its first bytes (the HTTP/2 preface, or a TLS
//! ClientHello) within a limit, and connections beyond a cap are closed on
//! arrival and counted, so the scanner's next connection always finds room.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use futures::Stream;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::Sleep;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::connection_cap::ConnectionCap;

/// What one client may hold of the gRPC listener.
#[derive(Debug, Clone, Copy)]
pub struct GrpcLimits {
    /// Time from accepting a connection to its first byte.
    pub first_byte_timeout: Duration,
    /// Connections open at once; more are closed on arrival.
    pub max_connections: usize,
}

/// The accepted connections of `listener` under `limits`, for
/// `serve_with_incoming`. Accept errors (out of file descriptors, a
/// connection reset before it was taken) are logged and waited out, never
/// passed on: they would end the server.
pub fn incoming(
    listener: TcpListener,
    limits: GrpcLimits,
    refused: prometheus::IntCounter,
) -> impl Stream<Item = io::Result<Guarded>> {
    let cap = ConnectionCap::new("gRPC", limits.max_connections, refused);
    futures::stream::unfold((listener, cap), move |(listener, cap)| async move {
        loop {
            match listener.accept().await {
                Ok((io, _)) => {
                    let Some(permit) = cap.admit() else { continue };
                    let _ = io.set_nodelay(true);
                    let guarded = Guarded {
                        io,
                        deadline: Some(Box::pin(tokio::time::sleep(limits.first_byte_timeout))),
                        _permit: permit,
                    };
                    return Some((Ok(guarded), (listener, cap)));
                }
                Err(e) => {
                    tracing::warn!(error = %e, "gRPC accept failed; retrying");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    })
}

/// An accepted connection: it fails its reads once the first-byte limit has
/// passed with nothing read, and frees its place under the cap when dropped.
#[derive(Debug)]
pub struct Guarded {
    io: TcpStream,
    /// Until the first byte arrives.
    deadline: Option<Pin<Box<Sleep>>>,
    _permit: OwnedSemaphorePermit,
}

impl AsyncRead for Guarded {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Some(deadline) = this.deadline.as_mut()
            && deadline.as_mut().poll(cx).is_ready()
        {
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "no bytes from the client within the gRPC first-byte limit",
            )));
        }
        let before = buf.filled().len();
        let read = Pin::new(&mut this.io).poll_read(cx, buf);
        if matches!(read, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            this.deadline = None;
        }
        read
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl Connected for Guarded {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}
