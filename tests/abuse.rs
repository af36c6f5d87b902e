//! Hostile clients against the real `vla-attc serve` binary (the embedded demo model with
//! its defaults, plus the openpi and metrics ports), with a well-behaved NEVER robot beside
//! every attack: deadline floods of large-but-legal JPEG and PNG images, msgpack
//! amplification and nesting on openpi, stream and connection floods on gRPC, slowloris on
//! both HTTP ports, oversized token lists.
//!
//! After each attack the server is alive and SERVING (gRPC health and openpi `/healthz`) and
//! its peak resident memory stayed within the documented bound, its baseline + 300 MB
//! (`docs/API.md#memory-per-request`). The robot's p99 against its baseline is printed, not
//! asserted (a timing on a shared machine). `cargo test` runs the short version (about
//! 2 s an attack); `scripts/abuse-check.sh` runs it longer against a release build and
//! prints the table for the notes (`VLA_ATTC_ABUSE_SECONDS`, `VLA_ATTC_ABUSE_BIN`,
//! `VLA_ATTC_ABUSE_ONLY`).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::connect_async;
use tokio_tungstenite::tungstenite::Message;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::serve::{observation, ServeProcess};

/// The documented bound on what hostile requests may add to the server's resident memory
/// with the defaults, on the tiny demo model.
const RSS_BOUND_MB: f64 = 300.0;

/// `vla-attc serve` with its three ports (`VLA_ATTC_ABUSE_BIN`, else the test build's).
fn spawn_serve() -> ServeProcess {
    let bin = std::env::var("VLA_ATTC_ABUSE_BIN")
        .unwrap_or_else(|_| env!("CARGO_BIN_EXE_vla-attc").to_owned());
    let any = "127.0.0.1:0";
    ServeProcess::spawn(
        &bin,
        &[
            "--listen",
            any,
            "--openpi-listen",
            any,
            "--metrics-listen",
            any,
        ],
        &["grpc", "openpi", "metrics"],
    )
}

/// A field of `/proc/PID/status` in kB.
fn status_kb(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    status
        .lines()
        .find_map(|l| {
            l.strip_prefix(field)?
                .trim()
                .strip_suffix("kB")?
                .trim()
                .parse()
                .ok()
        })
        .unwrap_or(0)
}

/// Resets the process's peak resident set (VmHWM) to its current size.
fn reset_peak(pid: u32) {
    let _ = std::fs::write(format!("/proc/{pid}/clear_refs"), "5");
}

fn mb(kb: u64) -> f64 {
    kb as f64 / 1024.0
}

async fn channel(addr: SocketAddr) -> Channel {
    Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect")
}

async fn model_info(ch: &Channel) -> pb::ModelInfo {
    PolicyServiceClient::new(ch.clone())
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner()
}

async fn grpc_serving(addr: SocketAddr) -> bool {
    let Ok(ch) = Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
    else {
        return false;
    };
    matches!(
        HealthClient::new(ch).check(HealthCheckRequest { service: String::new() }).await,
        Ok(r) if r.get_ref().status == ServingStatus::Serving as i32
    )
}

/// `GET path` on an HTTP port; the status code, or `None` when nothing answered.
async fn http_status(addr: SocketAddr, path: &str) -> Option<u16> {
    let mut s = TcpStream::connect(addr).await.ok()?;
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.ok()?;
    let mut buf = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), s.read_to_end(&mut buf))
        .await
        .ok()?
        .ok()?;
    let text = String::from_utf8_lossy(&buf);
    text.split_whitespace().nth(1)?.parse().ok()
}

/// A well-behaved robot: NEVER Acts back to back on its own connection, from its own
/// address (127.0.0.2: the server shares admission per caller, and the attackers come
/// from 127.0.0.1).
struct Robot {
    /// Each answered step: (as the robot saw it, the server's own `timing.total_us`).
    latencies: Arc<Mutex<Vec<(Duration, Duration)>>>,
    errors: Arc<Mutex<Vec<String>>>,
    stop: Arc<AtomicBool>,
    task: tokio::task::JoinHandle<()>,
}

impl Robot {
    async fn start(addr: SocketAddr) -> Robot {
        let ch = Channel::from_shared(format!("http://{addr}"))
            .expect("uri")
            .local_address(Some([127, 0, 0, 2].into()))
            .connect()
            .await
            .expect("connect from 127.0.0.2");
        let info = model_info(&ch).await;
        let mut c = PolicyServiceClient::new(ch);
        let latencies = Arc::new(Mutex::new(Vec::new()));
        let errors = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (l, e, s) = (latencies.clone(), errors.clone(), stop.clone());
        let task = tokio::spawn(async move {
            while !s.load(Ordering::SeqCst) {
                let req = pb::ActRequest {
                    observation: Some(observation(&info)),
                    clutch: Some(pb::Clutch {
                        mode: pb::ClutchMode::Never as i32,
                        ..Default::default()
                    }),
                    seed: Some(1),
                    ..Default::default()
                };
                let t = Instant::now();
                match c.act(req).await {
                    Ok(r) => {
                        let server = r.into_inner().timing.map_or(0, |t| t.total_us);
                        l.lock()
                            .unwrap()
                            .push((t.elapsed(), Duration::from_micros(server)));
                    }
                    Err(err) => {
                        e.lock().unwrap().push(format!("{err:?}"));
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                }
            }
        });
        Robot {
            latencies,
            errors,
            stop,
            task,
        }
    }

    /// The p99 of the steps answered since the last call, and how many there were.
    /// The p99 of the robot's latency and of the server's own time for its steps (the
    /// difference is transport and the client), and the count of steps.
    fn take_p99(&self) -> (Duration, Duration, usize) {
        let l = std::mem::take(&mut *self.latencies.lock().unwrap());
        let n = l.len();
        let p99 = |mut v: Vec<Duration>| {
            v.sort();
            if n == 0 {
                Duration::ZERO
            } else {
                v[((n as f64 * 0.99).ceil() as usize).clamp(1, n) - 1]
            }
        };
        (
            p99(l.iter().map(|x| x.0).collect()),
            p99(l.iter().map(|x| x.1).collect()),
            n,
        )
    }

    async fn stop(self) -> Vec<String> {
        self.stop.store(true, Ordering::SeqCst);
        let _ = self.task.await;
        std::mem::take(&mut *self.errors.lock().unwrap())
    }
}

fn seconds() -> f64 {
    std::env::var("VLA_ATTC_ABUSE_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0)
}

/// A single-colour image of `w x h` in `format` (small files that decode large).
fn flat_image(w: u32, h: u32, format: image::ImageFormat) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(w, h, image::Rgb([120, 60, 200]));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format)
        .expect("encode");
    out
}

fn encoded_act(info: &pb::ModelInfo, file: &[u8]) -> pb::ActRequest {
    let mut obs = observation(info);
    obs.images[0].height = 0;
    obs.images[0].width = 0;
    obs.images[0].pixels = Some(pb::image::Pixels::Encoded(file.to_vec()));
    pb::ActRequest {
        observation: Some(obs),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// Rounds of `calls` concurrent Acts carrying `file`, each with a 50 ms deadline, until
/// `until`; returns how the calls ended (by status code). Every one ends DEADLINE_EXCEEDED
/// or RESOURCE_EXHAUSTED (or, rarely, in time), or with the flooding connection closed by
/// the server (transport errors: the attacker's problem, the next round reconnects).
async fn deadline_flood(addr: SocketAddr, file: Vec<u8>, calls: usize, until: Instant) -> String {
    let ch = channel(addr).await;
    let info = model_info(&ch).await;
    let req = encoded_act(&info, &file);
    let mut ended = std::collections::BTreeMap::<String, usize>::new();
    while Instant::now() < until {
        let mut tasks = Vec::new();
        for _ in 0..calls {
            let mut c = PolicyServiceClient::new(ch.clone());
            let mut r = tonic::Request::new(req.clone());
            r.set_timeout(Duration::from_millis(50));
            tasks.push(tokio::spawn(async move { c.act(r).await.map(|_| ()) }));
        }
        for t in tasks {
            let code = match t.await.expect("join") {
                Ok(()) => Code::Ok,
                Err(status) => status.code(),
            };
            assert!(
                matches!(
                    code,
                    Code::Ok
                        | Code::DeadlineExceeded
                        | Code::ResourceExhausted
                        | Code::Cancelled
                        | Code::Unknown
                        | Code::Unavailable
                ),
                "{code:?}"
            );
            *ended.entry(format!("{code:?}")).or_default() += 1;
        }
    }
    ended
        .iter()
        .map(|(code, n)| format!("{code} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// An openpi connection sending `frame` over and over until `until`; every answer is a text
/// error naming `rule`.
async fn openpi_flood(addr: SocketAddr, frame: Vec<u8>, rule: &str, until: Instant) {
    let (mut ws, _) = connect_async(format!("ws://{addr}/"))
        .await
        .expect("websocket connect");
    let first = ws.next().await.expect("metadata").expect("metadata");
    assert!(matches!(first, Message::Binary(_)), "{first:?}");
    while Instant::now() < until {
        ws.send(Message::Binary(frame.clone().into()))
            .await
            .expect("send");
        let answer = tokio::time::timeout(Duration::from_secs(60), ws.next())
            .await
            .expect("an answer in time")
            .expect("open")
            .expect("a frame");
        match answer {
            Message::Text(t) => assert!(t.contains(rule), "{t}"),
            other => panic!("expected a text error naming {rule:?}, got {other:?}"),
        }
    }
}

/// msgpack: a map `{"observation/state": [1, 1, ... n times]}`.
fn int_array_frame(n: usize) -> Vec<u8> {
    let mut f = vec![0x81, 0xb1];
    f.extend_from_slice(b"observation/state");
    f.push(0xdd);
    f.extend_from_slice(&(n as u32).to_be_bytes());
    f.resize(f.len() + n, 0x01);
    f
}

/// msgpack: a map `{"prompt": [[[[...nil...]]]]}` nested `depth` deep.
fn nested_frame(depth: usize) -> Vec<u8> {
    let mut f = vec![0x81, 0xa6];
    f.extend_from_slice(b"prompt");
    f.resize(f.len() + depth, 0x91);
    f.push(0xc0);
    f
}

/// `calls` concurrent Acts on one connection (the client queues past the server's stream
/// limit), 2 s deadline each.
async fn stream_flood(addr: SocketAddr, calls: usize, until: Instant) {
    let ch = channel(addr).await;
    let info = model_info(&ch).await;
    let mut obs = observation(&info);
    obs.instruction = "x".repeat(4000);
    let req = pb::ActRequest {
        observation: Some(obs),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        ..Default::default()
    };
    while Instant::now() < until {
        let tasks: Vec<_> = (0..calls)
            .map(|_| {
                let mut c = PolicyServiceClient::new(ch.clone());
                let mut r = tonic::Request::new(req.clone());
                r.set_timeout(Duration::from_secs(2));
                tokio::spawn(async move { c.act(r).await.map(|_| ()) })
            })
            .collect();
        for t in tasks {
            let _ = t.await;
        }
    }
}

/// `n` TCP connections to `addr` held open (sending nothing) until `until`; returns how many
/// the server had closed by then.
async fn connection_flood(addr: SocketAddr, n: usize, until: Instant) -> usize {
    let mut conns = Vec::new();
    for _ in 0..n {
        if let Ok(s) = TcpStream::connect(addr).await {
            conns.push(s);
        }
    }
    tokio::time::sleep_until(until.into()).await;
    closed_by_server(&mut conns).await
}

/// How many of `conns` the server has closed (a read returns EOF or an error at once).
async fn closed_by_server(conns: &mut [TcpStream]) -> usize {
    let mut closed = 0;
    for s in conns.iter_mut() {
        let mut b = [0u8; 64];
        match tokio::time::timeout(Duration::from_millis(5), s.read(&mut b)).await {
            Ok(Ok(0)) | Ok(Err(_)) => closed += 1,
            _ => {}
        }
    }
    closed
}

/// Slowloris: `n` connections each trickling a request header, a byte every 500 ms, until
/// `until`; returns how many the server had closed by then.
async fn slowloris(addr: SocketAddr, n: usize, until: Instant) -> usize {
    let mut conns = Vec::new();
    for _ in 0..n {
        if let Ok(mut s) = TcpStream::connect(addr).await {
            let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nX-Slow: ").await;
            conns.push(s);
        }
    }
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(500)).await;
        for s in conns.iter_mut() {
            let _ = s.write_all(b"a").await;
        }
    }
    closed_by_server(&mut conns).await
}

/// Acts whose token list is far past the limit, one after another until `until`; each is
/// INVALID_ARGUMENT naming `observation.token_ids`.
async fn token_flood(addr: SocketAddr, ids: usize, until: Instant) {
    let ch = channel(addr).await;
    let info = model_info(&ch).await;
    let mut c = PolicyServiceClient::new(ch);
    let mut obs = observation(&info);
    obs.token_ids = vec![1; ids];
    let req = pb::ActRequest {
        observation: Some(obs),
        ..Default::default()
    };
    while Instant::now() < until {
        let err = c.act(req.clone()).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert!(err.message().contains("observation.token_ids"), "{err:?}");
    }
}

struct Row {
    attack: &'static str,
    p99: Duration,
    server_p99: Duration,
    steps: usize,
    peak_mb: f64,
    note: String,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_server_survives_hostile_clients_within_its_memory_bound() {
    let serve = spawn_serve();
    let pid = serve.child.id();
    let (grpc, openpi, metrics) = (
        serve.addr("grpc"),
        serve.addr("openpi"),
        serve.addr("metrics"),
    );
    let deadline = Instant::now() + Duration::from_secs(300);
    while !grpc_serving(grpc).await {
        assert!(Instant::now() < deadline, "never SERVING");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let secs = Duration::from_secs_f64(seconds());
    let robot = Robot::start(grpc).await;
    // Baseline: the robot alone.
    let _ = robot.take_p99();
    tokio::time::sleep(secs.max(Duration::from_secs(2))).await;
    let (base_p99, base_server, base_steps) = robot.take_p99();
    let base_kb = status_kb(pid, "VmRSS:");
    let jpeg = flat_image(4096, 2047, image::ImageFormat::Jpeg);
    let png = flat_image(4096, 2047, image::ImageFormat::Png);

    let mut rows = Vec::new();
    let attacks: [&'static str; 9] = [
        "gRPC deadline flood, 86 x 4096x2047 JPEG, 50 ms",
        "gRPC deadline flood, 86 x 4096x2047 PNG, 50 ms",
        "openpi msgpack amplification, 16 M ints",
        "openpi msgpack nesting, depth 100000",
        "gRPC stream flood, 2000 calls on one connection",
        "gRPC connection flood, 400 idle connections",
        "openpi slowloris, 200 connections",
        "metrics slowloris, 200 connections",
        "gRPC token_ids flood, 1 M ids",
    ];
    // `VLA_ATTC_ABUSE_ONLY=gRPC` runs the attacks whose name contains that text.
    let only = std::env::var("VLA_ATTC_ABUSE_ONLY").unwrap_or_default();
    for (k, attack) in attacks.into_iter().enumerate() {
        if !attack.contains(only.as_str()) {
            continue;
        }
        reset_peak(pid);
        let _ = robot.take_p99();
        let until = Instant::now() + secs;
        let note = match k {
            0 => deadline_flood(grpc, jpeg.clone(), 86, until).await,
            1 => deadline_flood(grpc, png.clone(), 86, until).await,
            2 => {
                openpi_flood(openpi, int_array_frame(16_000_000), "at most", until).await;
                String::new()
            }
            3 => {
                openpi_flood(openpi, nested_frame(100_000), "deep", until).await;
                String::new()
            }
            4 => {
                stream_flood(grpc, 2000, until).await;
                String::new()
            }
            5 => {
                let closed = connection_flood(grpc, 400, until).await;
                format!("{closed} of 400 closed by the server")
            }
            6 => {
                let closed = slowloris(openpi, 200, until).await;
                format!("{closed} of 200 closed by the server")
            }
            7 => {
                let closed = slowloris(metrics, 200, until).await;
                format!("{closed} of 200 closed by the server")
            }
            _ => {
                token_flood(grpc, 1 << 20, until).await;
                String::new()
            }
        };
        let peak_kb = status_kb(pid, "VmHWM:");
        // What the attack left in flight finishes before the next one starts (the robot's
        // own step counts one).
        drain(metrics).await;
        let (p99, server_p99, steps) = robot.take_p99();
        rows.push(Row {
            attack,
            p99,
            server_p99,
            steps,
            peak_mb: mb(peak_kb),
            note,
        });
        assert!(serve_alive(&serve), "the server died during `{attack}`");
        assert!(
            grpc_serving(grpc).await,
            "gRPC health is not SERVING after `{attack}`"
        );
        assert_eq!(
            http_status(openpi, "/healthz").await,
            Some(200),
            "openpi /healthz after `{attack}`"
        );
        assert!(
            mb(peak_kb) <= mb(base_kb) + RSS_BOUND_MB,
            "`{attack}`: peak RSS {:.0} MB > baseline {:.0} MB + {RSS_BOUND_MB} MB",
            mb(peak_kb),
            mb(base_kb)
        );
    }
    let errors = robot.stop().await;
    println!(
        "\nbaseline: robot p99 {:.1} ms (server's own time p99 {:.1} ms) over {base_steps} NEVER steps, RSS {:.0} MB; {:.1} s per attack",
        ms(base_p99),
        ms(base_server),
        mb(base_kb),
        secs.as_secs_f64()
    );
    println!("| attack | robot p99 (ms) | x baseline | server's p99 (ms) | robot steps | peak RSS (MB) | + baseline (MB) | alive, healthy | note |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.1} | {:.2} | {:.1} | {} | {:.0} | {:+.0} | yes | {} |",
            r.attack,
            ms(r.p99),
            ms(r.p99) / ms(base_p99).max(1e-9),
            ms(r.server_p99),
            r.steps,
            r.peak_mb,
            r.peak_mb - mb(base_kb),
            r.note
        );
    }
    assert!(
        errors.is_empty(),
        "the robot beside the attacks failed: {errors:?}"
    );
}

/// Waits (at most 120 s) until the server holds at most the robot's one request.
async fn drain(metrics: SocketAddr) {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let text = scrape(metrics).await;
        let in_flight = text.lines().find_map(|l| {
            l.strip_prefix("vla_attc_requests_in_flight ")?
                .parse::<f64>()
                .ok()
        });
        if in_flight.is_some_and(|n| n <= 1.0) || Instant::now() > deadline {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn scrape(addr: SocketAddr) -> String {
    let Ok(mut s) = TcpStream::connect(addr).await else {
        return String::new();
    };
    let req = format!("GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    if s.write_all(req.as_bytes()).await.is_err() {
        return String::new();
    }
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(10), s.read_to_end(&mut buf)).await;
    String::from_utf8_lossy(&buf).into_owned()
}

fn serve_alive(serve: &ServeProcess) -> bool {
    std::path::Path::new(&format!("/proc/{}", serve.child.id())).exists()
        && !std::fs::read_to_string(format!("/proc/{}/status", serve.child.id()))
            .unwrap_or_default()
            .contains("State:\tZ")
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}
