//! The load tester against a real in-process server on a loopback port: its counts add up
//! and agree with the server's own Prometheus counters, its achieved rate is the honest
//! one when the server is slower than the robots, it is bounded in steps, and a server that
//! goes away shows up as broken streams, errors and reconnects (to its replacement).

use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::TcpListener;
use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::engine::{CriticSource, DemoCalibration, EngineConfig};
use vla_attc::loadtest::connect::{ClientTls, Target};
use vla_attc::loadtest::report::{Report, RunReport};
use vla_attc::loadtest::{self, Plan, SourceSpec};
use vla_attc::model::{LoadOptions, Policy};
use vla_attc::proto as pb;

mod common;
use common::serve::{tiny_checkpoint, wait_serving};

/// A server with a random critic, and a start-up calibration of `calibration` observations
/// (0: none, which starts faster; AUTO then needs a threshold).
fn config(calibration: usize) -> ServerConfig {
    ServerConfig {
        engine: EngineConfig {
            demo_calibration: (calibration > 0).then_some(DemoCalibration {
                observations: calibration,
                seed: 0,
            }),
            critic: Some(CriticSource::Random {
                d_model: 32,
                seed: 0,
            }),
            ..EngineConfig::default()
        },
        metrics_listen: Some("127.0.0.1:0".parse().unwrap()),
        shutdown_grace: Duration::from_secs(5),
        ..ServerConfig::default()
    }
}

async fn start_on(
    listener: TcpListener,
    dir: &tempfile::TempDir,
    calibration: usize,
) -> ServerHandle {
    let path = dir.path().to_path_buf();
    let handle = server::start(listener, config(calibration), move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .expect("server start");
    wait_serving(handle.local_addr()).await;
    handle
}

fn target(addr: SocketAddr) -> Target {
    Target::new(
        &addr.to_string(),
        &ClientTls::default(),
        None,
        Duration::from_secs(2),
    )
    .unwrap()
}

fn synthetic() -> SourceSpec {
    SourceSpec::Synthetic {
        instruction: "pick up the red cube".into(),
    }
}

/// A counter or gauge of a Prometheus text scrape, summed over the label sets that
/// contain `labels`.
async fn scrape_value(metrics: SocketAddr, name: &str, labels: &str) -> f64 {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(metrics).await.unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut body = String::new();
    s.read_to_string(&mut body).await.unwrap();
    body.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (key, value) = l.rsplit_once(' ')?;
            let (n, rest) = key.split_once('{').unwrap_or((key, ""));
            (n == name && rest.contains(labels)).then(|| value.parse::<f64>().unwrap())
        })
        .sum()
}

fn assert_counts_add_up(run: &RunReport) {
    assert_eq!(
        run.sent,
        run.answered + run.superseded + run.errors,
        "sent = answered + superseded + errors: {run:#?}"
    );
    for r in &run.per_robot {
        assert_eq!(r.sent, r.answered + r.superseded + r.errors, "{r:#?}");
    }
    assert_eq!(run.per_robot.len(), run.robots);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn counts_add_up_agree_with_the_server_and_the_rate_is_honest() {
    let dir = tiny_checkpoint();
    let server = start_on(TcpListener::bind("127.0.0.1:0").await.unwrap(), &dir, 16).await;
    let metrics = server.metrics_addr().unwrap();
    let acts_before = scrape_value(metrics, "vla_attc_acts_total", "mode=\"auto\"").await;
    // Three robots at 25 Hz each: far more than one CPU worker answers with the tiny model
    // in a test build, so the server supersedes and the achieved rate falls short.
    let plan = Plan {
        robots: vec![3],
        modes: vec![pb::ClutchMode::Auto],
        hz: Some(25.0),
        duration: Duration::from_secs(3),
        live_every: None,
        ..Plan::default()
    };
    let report: Report = loadtest::run(target(server.local_addr()), synthetic(), &plan, None)
        .await
        .unwrap();
    let run = &report.runs[0];
    assert_eq!(report.model_type, "pi0");
    assert_eq!(run.mode, "auto");
    assert_counts_add_up(run);
    assert_eq!(run.errors, 0, "{run:#?}");
    assert!(run.answered > 0 && run.superseded > 0, "{run:#?}");
    assert_eq!(run.latency.count, run.answered);
    assert!(run.latency.p50_ms > 0.0 && run.latency.p50_ms <= run.latency.max_ms);

    // The server counted the same: every answered step is one AUTO act, every superseded
    // observation one superseded_total.
    let acts = scrape_value(metrics, "vla_attc_acts_total", "mode=\"auto\"").await - acts_before;
    let superseded = scrape_value(metrics, "vla_attc_superseded_total", "").await;
    let deliberations =
        scrape_value(metrics, "vla_attc_deliberations_total", "mode=\"auto\"").await;
    assert_eq!(acts, run.answered as f64, "{run:#?}");
    assert_eq!(superseded, run.superseded as f64, "{run:#?}");
    let rate = deliberations / acts;
    assert!(
        (run.deliberation_rate - rate).abs() < 1e-9,
        "{} vs {rate}",
        run.deliberation_rate
    );

    // Honest rates: what was answered over the time it took, not the target.
    assert!((run.achieved_hz - run.answered as f64 / run.elapsed_s).abs() < 1e-9);
    assert!(run.elapsed_s >= 3.0, "{run:#?}");
    for r in &run.per_robot {
        assert!(
            (r.achieved_hz - r.answered as f64 / r.elapsed_s).abs() < 1e-9,
            "{r:#?}"
        );
    }
    assert!(
        run.achieved_hz < 0.5 * 3.0 * 25.0,
        "the test build cannot answer 75 Hz: {run:#?}"
    );
    // Open loop: the robots kept sending on schedule while the server lagged.
    assert!(
        run.sent as f64 >= 0.5 * 3.0 * 25.0 * 3.0,
        "open loop sends at the target rate: {run:#?}"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_is_bounded_in_steps_and_supersedes_nothing() {
    let dir = tiny_checkpoint();
    let server = start_on(TcpListener::bind("127.0.0.1:0").await.unwrap(), &dir, 0).await;
    let plan = Plan {
        robots: vec![1, 2],
        modes: vec![pb::ClutchMode::Never, pb::ClutchMode::Always],
        hz: None,
        duration: Duration::from_secs(60),
        max_steps: Some(3),
        live_every: None,
        ..Plan::default()
    };
    let report = loadtest::run(target(server.local_addr()), synthetic(), &plan, None)
        .await
        .unwrap();
    let shape: Vec<(usize, &str)> = report
        .runs
        .iter()
        .map(|r| (r.robots, r.mode.as_str()))
        .collect();
    assert_eq!(
        shape,
        [(1, "never"), (1, "always"), (2, "never"), (2, "always")]
    );
    for run in &report.runs {
        assert_counts_add_up(run);
        assert_eq!(run.superseded, 0, "{run:#?}");
        assert_eq!(run.errors, 0, "{run:#?}");
        assert_eq!(run.answered, 3 * run.robots as u64, "{run:#?}");
        assert!(run.elapsed_s < 60.0, "bounded by steps, not by time");
        let want = if run.mode == "always" { 1.0 } else { 0.0 };
        assert_eq!(run.deliberation_rate, want, "{run:#?}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_shows_up_as_errors_and_reconnects() {
    let dir = tiny_checkpoint();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let first = start_on(listener, &dir, 0).await;
    let plan = Plan {
        robots: vec![2],
        modes: vec![pb::ClutchMode::Never],
        hz: Some(10.0),
        duration: Duration::from_secs(10),
        live_every: None,
        ..Plan::default()
    };
    let test =
        tokio::spawn(async move { loadtest::run(target(addr), synthetic(), &plan, None).await });
    // The robots run against the first server, which then goes away; for a while nothing
    // listens; then a new server takes the same port.
    tokio::time::sleep(Duration::from_secs(2)).await;
    first.shutdown().await.unwrap();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let second = start_on(TcpListener::bind(addr).await.unwrap(), &dir, 0).await;
    let report = test.await.unwrap().unwrap();
    let run = &report.runs[0];
    assert_counts_add_up(run);
    let broken: u64 = run.stream_errors_by_code.values().sum();
    assert!(
        run.stream_errors_by_code
            .get("UNAVAILABLE")
            .copied()
            .unwrap_or(0)
            >= 2,
        "both streams ended UNAVAILABLE and connecting failed meanwhile: {run:#?}"
    );
    assert!(broken >= 2, "{run:#?}");
    assert!(
        run.errors_by_code.keys().all(|c| c == "UNAVAILABLE"),
        "unserved observations carry the code their stream ended with: {run:#?}"
    );
    for r in &run.per_robot {
        assert!(r.reconnects >= 1, "every robot reconnected: {r:#?}");
    }
    // The robots were served by the second server after reconnecting: its own counter.
    let acts = scrape_value(
        second.metrics_addr().unwrap(),
        "vla_attc_acts_total",
        "mode=\"never\"",
    )
    .await;
    assert!(
        acts >= 2.0,
        "the robots were served after reconnecting: {acts}"
    );
    if let Some((first_err, last_err)) = run.error_window_s {
        assert!(first_err >= 1.5 && last_err <= 11.0, "{run:#?}");
    }
    second.shutdown().await.unwrap();
}
