//! Hostile HTTP clients for the limits of the openpi and metrics ports: a slowloris that
//! trickles a request head, silent connections that hold slots, a keep-alive connection
//! left idle.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// How long after `within` a close may still come (scheduling, the byte-per-second pace).
pub const SLACK: Duration = Duration::from_millis(1500);

/// Whether the server closed `tcp` within `wait` (EOF or reset); bytes it sends first are
/// read past.
async fn closed_within(tcp: &mut TcpStream, wait: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + wait;
    let mut buf = [0u8; 1024];
    loop {
        match tokio::time::timeout_at(deadline, tcp.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            Ok(Ok(_)) => {}
        }
    }
}

/// A slowloris: sends `GET /healthz ...` one byte per second. Returns how long the server
/// took to close it; panics when it is still open `within` + [`SLACK`] after connecting.
pub async fn slowloris(addr: SocketAddr, within: Duration) -> Duration {
    let mut tcp = TcpStream::connect(addr).await.expect("connect");
    let start = Instant::now();
    let head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nUser-Agent: slow-slow-slow-slow\r\n\r\n";
    for byte in head {
        if tcp.write_all(&[*byte]).await.is_err()
            || closed_within(&mut tcp, Duration::from_secs(1)).await
        {
            return start.elapsed();
        }
        assert!(
            start.elapsed() <= within + SLACK,
            "a slowloris connection stayed open {:?} (the header read timeout is {within:?})",
            start.elapsed()
        );
    }
    panic!("the whole trickled head was read: no header read timeout");
}

/// `n` connections that send nothing (each holds a slot until the server closes it).
pub async fn silent(addr: SocketAddr, n: usize) -> Vec<TcpStream> {
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        out.push(TcpStream::connect(addr).await.expect("connect"));
    }
    // Let the accept loop take them in before anything else connects.
    tokio::time::sleep(Duration::from_millis(100)).await;
    out
}

/// Whether a new connection is closed by the server at once (within 500 ms, before it
/// sends anything).
pub async fn refused(addr: SocketAddr) -> bool {
    match TcpStream::connect(addr).await {
        Err(_) => true,
        Ok(mut tcp) => closed_within(&mut tcp, Duration::from_millis(500)).await,
    }
}

/// One `GET path` on a keep-alive connection; returns the status line and the connection.
pub async fn get_keep_alive(addr: SocketAddr, path: &str) -> (String, TcpStream) {
    let mut tcp = TcpStream::connect(addr).await.expect("connect");
    tcp.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes())
        .await
        .expect("write");
    let mut buf = vec![0u8; 64 << 10];
    let n = tokio::time::timeout(Duration::from_secs(10), tcp.read(&mut buf))
        .await
        .expect("a response in time")
        .expect("read");
    let text = String::from_utf8_lossy(&buf[..n]).into_owned();
    (text.lines().next().unwrap_or_default().to_owned(), tcp)
}

/// Whether the server closes `tcp` within `within` + [`SLACK`].
pub async fn closed_by_server(mut tcp: TcpStream, within: Duration) -> bool {
    closed_within(&mut tcp, within + SLACK).await
}

/// `GET path` until it answers 200 (a slot freed by a client's close is back once the
/// server has read that close), at most 2 s.
pub async fn eventually_ok(addr: SocketAddr, path: &str) {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        if let Ok(mut tcp) = TcpStream::connect(addr).await {
            let req = format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
            let mut buf = Vec::new();
            if tcp.write_all(req.as_bytes()).await.is_ok()
                && tcp.read_to_end(&mut buf).await.is_ok()
                && buf.starts_with(b"HTTP/1.1 200")
            {
                return;
            }
        }
        assert!(Instant::now() < deadline, "GET {path} never answered 200");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
