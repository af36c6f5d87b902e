//! Prometheus metrics end to end: a real server with its metrics listener on
//! `127.0.0.1:0`, gRPC traffic from real tonic clients, then a scrape over real HTTP.
//!
//! `a_scrape_of_the_serve_binary_matches_the_metric_table` does the same against the
//! `vla-attc serve` binary with its embedded demo model and, with `$VLA_ATTC_SCRAPE_OUT`
//! set (`.ci/run` sets it), writes the scrape there for `promtool check metrics`.

use std::io::{BufRead, Read, Write};
use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::Channel;
use tonic::Code;

use vla_attc::cli::serve::{self as server, ServerConfig};
use vla_attc::model::{LoadOptions, Policy};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::http as hostile;
use common::serve::{channel, tiny_checkpoint, wait_serving};
use vla_attc::telemetry::http::{HttpLimits, MetricsListenerOptions};

fn observation(info: &pb::ModelInfo) -> pb::Observation {
    common::serve::observation_with(info, 0, INSTRUCTION)
}

/// Sent as the instruction; must never show up in a scrape.
const INSTRUCTION: &str = "metrics-test: pick up the secret-marker cube";

fn act_req(obs: pb::Observation, mode: pb::ClutchMode, clutch: pb::Clutch) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(obs),
        clutch: Some(pb::Clutch {
            mode: mode as i32,
            ..clutch
        }),
        seed: Some(3),
        noise: None,
        sequence: 7,
        keep_context: false,
        rtc: None,
    }
}

/// GetInfo, Act NEVER, Act ALWAYS (MEDOID), Prefill + Sample, and a Sample with
/// `num_samples = 0` (INVALID_ARGUMENT). Returns the context id it made.
async fn traffic(c: &mut PolicyServiceClient<Channel>) -> String {
    let info = c
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    c.act(act_req(
        observation(&info),
        pb::ClutchMode::Never,
        pb::Clutch::default(),
    ))
    .await
    .expect("Act NEVER");
    let a = c
        .act(act_req(
            observation(&info),
            pb::ClutchMode::Always,
            pb::Clutch {
                num_candidates: 3,
                selector: pb::Selector::Medoid as i32,
                ..Default::default()
            },
        ))
        .await
        .expect("Act ALWAYS")
        .into_inner();
    assert!(a.deliberation.expect("deliberation").triggered);
    let p = c
        .prefill(pb::PrefillRequest {
            observation: Some(observation(&info)),
        })
        .await
        .expect("Prefill")
        .into_inner();
    let sample = |n| pb::SampleRequest {
        context_id: p.context_id.clone(),
        num_samples: n,
        num_steps: 0,
        seed: Some(1),
        noise: None,
        rtc: None,
    };
    c.sample(sample(2)).await.expect("Sample");
    let err = c.sample(sample(0)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    p.context_id
}

/// `GET /metrics` over a plain HTTP/1.1 connection: (status line, content type, body).
async fn scrape(addr: SocketAddr) -> (String, String, String) {
    tokio::task::spawn_blocking(move || scrape_blocking(addr))
        .await
        .expect("scrape task")
}

fn scrape_blocking(addr: SocketAddr) -> (String, String, String) {
    let mut s = std::net::TcpStream::connect(addr).expect("connect to the metrics listener");
    s.set_read_timeout(Some(Duration::from_secs(30)))
        .expect("timeout");
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("send");
    let mut raw = String::new();
    s.read_to_string(&mut raw).expect("read the scrape");
    let (head, body) = raw.split_once("\r\n\r\n").expect("an HTTP response");
    let status = head.lines().next().unwrap_or_default().to_owned();
    let content_type = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-type")
                .then(|| v.trim().to_owned())
        })
        .unwrap_or_default();
    (status, content_type, body.to_owned())
}

/// The value of one exact series (`name{labels}`) of a scrape.
fn value(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

/// `(name, type)` of every row of docs/METRICS.md's metric table.
fn documented_metrics() -> Vec<(String, String)> {
    let doc = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/METRICS.md"),
    )
    .expect("docs/METRICS.md");
    let table = doc
        .split("## Metric table")
        .nth(1)
        .expect("a `## Metric table` section")
        .split("\n## ")
        .next()
        .unwrap_or_default();
    let rows: Vec<(String, String)> = table
        .lines()
        .filter_map(|l| {
            let cells: Vec<&str> = l
                .trim()
                .trim_matches('|')
                .split('|')
                .map(str::trim)
                .collect();
            let name = cells.first()?.strip_prefix('`')?.strip_suffix('`')?;
            (cells.len() == 5 && name.starts_with("vla_attc_"))
                .then(|| (name.to_owned(), cells[1].to_owned()))
        })
        .collect();
    assert!(
        rows.len() >= 16,
        "too few rows in the metric table: {rows:?}"
    );
    rows
}

/// The scrape lists exactly the documented families, each with HELP and its type.
fn assert_scrape_matches_the_metric_table(text: &str) {
    let documented = documented_metrics();
    for (name, kind) in &documented {
        let help = format!("# HELP {name} ");
        let found = text.lines().find(|l| l.starts_with(&help));
        assert!(
            found.is_some_and(|l| l.len() > help.len() + 10),
            "no HELP for {name} in\n{text}"
        );
        let ty = format!("# TYPE {name} {kind}");
        assert!(text.lines().any(|l| l == ty), "no `{ty}` line in\n{text}");
    }
    for line in text.lines().filter(|l| l.starts_with("# TYPE vla_attc_")) {
        let name = line.split_whitespace().nth(2).unwrap_or_default();
        assert!(
            documented.iter().any(|(n, _)| n == name),
            "the server exports `{name}`, which docs/METRICS.md does not list"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scrape_after_traffic_lists_every_documented_metric() {
    let dir = tiny_checkpoint();
    let path = dir.path().to_path_buf();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    // Short limits, to see them act: 1 s timeouts, 3 connections.
    let timeout = Duration::from_secs(1);
    let config = ServerConfig {
        metrics_listen: Some("127.0.0.1:0".parse().unwrap()),
        metrics: MetricsListenerOptions {
            limits: HttpLimits {
                header_read_timeout: timeout,
                idle_timeout: timeout,
                max_connections: 3,
            },
        },
        ..ServerConfig::default()
    };
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .expect("server start");
    let metrics_addr = handle.metrics_addr().expect("a metrics listener");
    assert_ne!(metrics_addr.port(), 0);

    // Before the model is loaded, a scrape already lists every name.
    let (status, _, early) = scrape(metrics_addr).await;
    assert!(status.contains("200"), "{status}");
    assert_scrape_matches_the_metric_table(&early);

    // A slowloris on the metrics port is closed within the header read timeout, while
    // scrapes are served meanwhile.
    let (closed_after, (mut c, context_id)) =
        tokio::join!(hostile::slowloris(metrics_addr, timeout), async {
            let (status, _, _) = scrape(metrics_addr).await;
            assert!(status.contains("200"), "{status}");
            wait_serving(handle.local_addr()).await;
            let mut c = PolicyServiceClient::new(channel(handle.local_addr()).await);
            let context_id = traffic(&mut c).await;
            (c, context_id)
        });
    assert!(closed_after >= timeout / 2, "closed after {closed_after:?}");
    // Past the cap a connection is closed at once; freed slots serve again.
    let held = hostile::silent(metrics_addr, 3).await;
    assert!(
        hostile::refused(metrics_addr).await,
        "a 4th connection was let in"
    );
    drop(held);
    hostile::eventually_ok(metrics_addr, "/metrics").await;

    let (status, content_type, text) = scrape(metrics_addr).await;
    assert!(status.contains("200"), "{status}");
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "{content_type}"
    );
    assert_scrape_matches_the_metric_table(&text);

    let req = |rpc: &str, code: &str| {
        value(
            &text,
            &format!("vla_attc_requests_total{{rpc=\"{rpc}\",code=\"{code}\"}}"),
        )
    };
    assert!(req("Act", "OK").is_some_and(|v| v >= 2.0), "{text}");
    assert_eq!(req("GetInfo", "OK"), Some(1.0), "{text}");
    assert_eq!(req("Prefill", "OK"), Some(1.0), "{text}");
    assert_eq!(req("Sample", "OK"), Some(1.0), "{text}");
    assert_eq!(req("Sample", "INVALID_ARGUMENT"), Some(1.0), "{text}");
    // Health checks are not PolicyService RPCs.
    assert!(
        !text.contains("Health") && !text.contains("Check"),
        "{text}"
    );
    assert_eq!(
        value(
            &text,
            "vla_attc_request_duration_seconds_count{rpc=\"Act\"}"
        ),
        Some(2.0)
    );

    assert!(value(
        &text,
        "vla_attc_acts_total{mode=\"never\",frontend=\"grpc\"}"
    )
    .is_some_and(|v| v >= 1.0));
    assert_eq!(
        value(
            &text,
            "vla_attc_acts_total{mode=\"always\",frontend=\"grpc\"}"
        ),
        Some(1.0)
    );
    assert_eq!(
        value(
            &text,
            "vla_attc_deliberations_total{mode=\"always\",frontend=\"grpc\"}"
        ),
        Some(1.0)
    );
    assert_eq!(
        value(
            &text,
            "vla_attc_deliberations_total{mode=\"auto\",frontend=\"grpc\"}"
        ),
        Some(0.0)
    );
    // Only ALWAYS drew two samples.
    assert_eq!(
        value(&text, "vla_attc_uncertainty_count{frontend=\"grpc\"}"),
        Some(1.0)
    );
    assert_eq!(value(&text, "vla_attc_contexts"), Some(1.0));
    assert!(value(&text, "vla_attc_context_bytes").is_some_and(|v| v > 0.0));
    // No critic: no comparisons; MEDOID picked the winner.
    assert_eq!(value(&text, "vla_attc_critic_comparisons_total"), Some(0.0));

    for (stage, want) in [
        ("queue", 4.0),
        ("preprocess", 3.0),
        ("prefill", 3.0),
        ("sample", 3.0),
        ("critic", 0.0),
    ] {
        let series =
            format!("vla_attc_stage_duration_seconds_count{{stage=\"{stage}\",frontend=\"grpc\"}}");
        assert_eq!(value(&text, &series), Some(want), "{series}\n{text}");
    }
    for le in ["0.0005", "5"] {
        let series = format!("vla_attc_request_duration_seconds_bucket{{rpc=\"Act\",le=\"{le}\"}}");
        assert!(value(&text, &series).is_some(), "{series}\n{text}");
    }
    assert!(
        text.contains("vla_attc_uncertainty_bucket{frontend=\"grpc\",le=\"0.01\"}"),
        "{text}"
    );
    assert!(text.contains(&format!(
        "vla_attc_build_info{{version=\"{}\",model_type=\"pi0\"}} 1",
        env!("CARGO_PKG_VERSION")
    )));

    // No payloads, tokens or ids.
    assert!(!text.contains("secret-marker"), "{text}");
    assert!(!text.contains(&context_id), "{text}");

    // Release counts as an eviction by reason.
    c.release(pb::ReleaseRequest { context_id })
        .await
        .expect("Release");
    let (_, _, text) = scrape(metrics_addr).await;
    assert_eq!(
        value(
            &text,
            "vla_attc_context_evictions_total{reason=\"released\"}"
        ),
        Some(1.0)
    );
    assert_eq!(value(&text, "vla_attc_contexts"), Some(0.0));

    // A Control session: the sessions gauge while it is open, the interval between its
    // responses, and a superseded observation of a burst.
    let info = c
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    let control_never = "vla_attc_acts_total{mode=\"never\",frontend=\"control\"}";
    let never_before = value(&text, control_never).unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut stream = c
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("Control")
        .into_inner();
    for k in 1..=3u64 {
        let mut req = act_req(
            observation(&info),
            pb::ClutchMode::Never,
            pb::Clutch::default(),
        );
        req.sequence = k;
        tx.send(req).await.expect("send");
        let r = stream.message().await.expect("stream").expect("response");
        assert_eq!(r.sequence, k);
    }
    let (_, _, text) = scrape(metrics_addr).await;
    assert_eq!(value(&text, "vla_attc_sessions"), Some(1.0), "{text}");
    assert_eq!(
        value(&text, "vla_attc_control_interval_seconds_count"),
        Some(2.0)
    );
    assert_eq!(value(&text, control_never), Some(never_before + 3.0));
    // A burst: the slow first step lets the next ones pile up; all but the newest of
    // those waiting are superseded.
    let slow = act_req(
        observation(&info),
        pb::ClutchMode::Always,
        pb::Clutch {
            num_candidates: 8,
            num_steps: 20,
            selector: pb::Selector::Medoid as i32,
            ..Default::default()
        },
    );
    tx.send(slow).await.expect("send");
    for k in 10..14u64 {
        let mut req = act_req(
            observation(&info),
            pb::ClutchMode::Never,
            pb::Clutch::default(),
        );
        req.sequence = k;
        tx.send(req).await.expect("send");
    }
    drop(tx);
    let mut last = None;
    while let Some(r) = stream.message().await.expect("stream") {
        last = Some(r);
    }
    let last = last.expect("responses");
    assert_eq!(last.sequence, 13);
    let (_, _, text) = scrape(metrics_addr).await;
    assert_eq!(value(&text, "vla_attc_sessions"), Some(0.0), "{text}");
    assert_eq!(
        value(&text, "vla_attc_superseded_total"),
        Some(last.superseded as f64)
    );
    assert!(last.superseded >= 1, "{last:?}");

    handle.shutdown().await.expect("shutdown");
    assert!(
        std::net::TcpStream::connect_timeout(&metrics_addr, Duration::from_secs(1)).is_err(),
        "the metrics listener outlived the server"
    );
    drop(dir);
}

/// Kills the child process when the test ends, however it ends.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The real binary: `vla-attc serve` (embedded demo model) on port 0 with metrics on port
/// 0, traffic, one scrape, which must match the metric table. With `$VLA_ATTC_SCRAPE_OUT`
/// set the scrape is also written there (`.ci/run` sets it for `promtool check metrics`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scrape_of_the_serve_binary_matches_the_metric_table() {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_vla-attc"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "127.0.0.1:0",
        ])
        .env("RUST_LOG", "info")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start vla-attc serve");
    let stderr = child.stderr.take().expect("piped stderr");
    let child = Child(child);
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    // Reads the log to its end (so the server never blocks on a full pipe).
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            eprintln!("serve: {line}");
            let _ = tx.send(line);
        }
    });
    let addr_after = |line: &str, marker: &str| -> Option<SocketAddr> {
        let rest = &line[line.find(marker)? + marker.len()..];
        rest.split_whitespace().next()?.parse().ok()
    };
    let (mut grpc, mut metrics) = (None, None);
    while grpc.is_none() || metrics.is_none() {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .expect("serve logged both addresses");
        if let Some(a) = addr_after(&line, "metrics listening on ") {
            metrics = Some(a);
        } else if let Some(a) = addr_after(&line, "listening on ") {
            grpc = Some(a);
        }
    }
    let (grpc, metrics) = (grpc.unwrap(), metrics.unwrap());
    wait_serving(grpc).await;
    let mut c = PolicyServiceClient::new(channel(grpc).await);
    traffic(&mut c).await;
    let info = c
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    // AUTO with the demo calibration and the demo critic.
    c.act(act_req(
        observation(&info),
        pb::ClutchMode::Auto,
        pb::Clutch {
            num_candidates: 4,
            ..Default::default()
        },
    ))
    .await
    .expect("Act AUTO");
    let (status, _, text) = scrape(metrics).await;
    assert!(status.contains("200"), "{status}");
    assert_scrape_matches_the_metric_table(&text);
    assert!(!text.contains("secret-marker"));
    if let Some(path) = std::env::var_os("VLA_ATTC_SCRAPE_OUT") {
        std::fs::write(&path, &text).expect("write the scrape");
    }
    drop(child);
}
