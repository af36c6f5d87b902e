//! The gRPC server's accepted connections: TCP options (no Nagle, keepalive probes) and a
//! cap on open connections, applied to each socket before tonic (and TLS) sees it.
//!
//! Invariants:
//! - At most `max_connections` connections are open at once; one accepted past the cap is
//!   closed at once (the client sees the connection reset and may retry or go elsewhere),
//!   so a connection flood cannot hold memory or file descriptors without bound.
//! - TCP keepalive probes run on every connection, so a peer that vanished (power cut,
//!   cable pulled) is noticed by the kernel even when HTTP/2 is idle; the HTTP/2 PING
//!   keepalive (`GrpcLimits`) notices it sooner.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpIncoming};

/// TCP keepalive: idle time before the first probe, time between probes, probes.
const TCP_KEEPALIVE: (Duration, Duration, u32) =
    (Duration::from_secs(30), Duration::from_secs(10), 3);

/// The accepted connections of `listener`, configured and capped at `max_connections`.
pub(crate) fn incoming(
    listener: TcpListener,
    max_connections: usize,
) -> impl Stream<Item = io::Result<Capped<TcpStream>>> {
    let (idle, interval, retries) = TCP_KEEPALIVE;
    let open = Arc::new(Semaphore::new(max_connections.max(1)));
    TcpIncoming::from(listener)
        // Robots send small messages at control rate: Nagle's delay would be pure latency.
        .with_nodelay(Some(true))
        .with_keepalive(Some(idle))
        .with_keepalive_interval(Some(interval))
        .with_keepalive_retries(Some(retries))
        .filter_map(move |conn| match conn {
            Ok(io) => match Arc::clone(&open).try_acquire_owned() {
                Ok(permit) => Some(Ok(Capped {
                    io,
                    _permit: permit,
                })),
                Err(_) => {
                    tracing::warn!(
                        peer = ?io.peer_addr().ok(),
                        max_connections,
                        "gRPC connection refused: the server has --grpc-max-connections open"
                    );
                    None
                }
            },
            Err(e) => Some(Err(e)),
        })
}

pin_project_lite::pin_project! {
    /// A connection that holds one place under the cap until it is dropped (closed).
    pub(crate) struct Capped<IO> {
        #[pin]
        io: IO,
        _permit: OwnedSemaphorePermit,
    }
}

impl<IO: AsyncRead> AsyncRead for Capped<IO> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        self.project().io.poll_read(cx, buf)
    }
}

impl<IO: AsyncWrite> AsyncWrite for Capped<IO> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        self.project().io.poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        self.project().io.poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        self.project().io.poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        self.project().io.poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl<IO: Connected> Connected for Capped<IO> {
    type ConnectInfo = IO::ConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}
