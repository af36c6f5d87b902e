//! One owner per rule, seen from every front end: the same bad input gets the same rule on
//! a unary gRPC Act, a Control step, the openpi endpoint and the engine's own request
//! constructor (the offline jobs' path), each front end naming the field its own way; and
//! openpi traffic reaches the engine's metrics (`frontend="openpi"`); and the front ends
//! share the model fairly: an openpi client, a unary gRPC caller (with a lax deadline) and
//! a Control stream in the same mode get the same share.

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::net::TcpListener;
use tokio_tungstenite::connect_async;
use tokio_tungstenite::tungstenite::Message;
use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::engine::{
    ActRequest, ClutchMode, ClutchOptions, EngineConfig, EngineError, NoiseSpec, PlainNames,
    SchedulerConfig,
};
use vla_attc::model::{LoadOptions, Pixels, Policy, RawImage, RawObservation};
use vla_attc::openpi::codec;
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::msgpack::nd;
use common::serve::{channel, tiny_checkpoint, wait_serving};

const SIDE: usize = 8;

/// One bad input, as each front end sends it.
struct Case {
    what: &'static str,
    /// Changes the good observation (all front ends).
    obs: fn(&mut Obs),
    /// Changes the good clutch (gRPC, Control, engine); openpi gets it as a query.
    clutch: fn(&mut ClutchOptions),
    query: &'static str,
    /// The field as gRPC, openpi and the engine's plain names call it.
    fields: [&'static str; 3],
}

/// The observation all front ends start from.
#[derive(Clone)]
struct Obs {
    state: Vec<f32>,
    instruction: String,
    width: usize,
}

fn good() -> Obs {
    Obs {
        state: vec![0.1; 8],
        instruction: "pick up the cube".into(),
        width: SIDE,
    }
}

fn cases() -> Vec<Case> {
    vec![
        Case {
            what: "short state",
            obs: |o| o.state.truncate(7),
            clutch: |_| {},
            query: "",
            fields: ["observation.state", "observation/state", "state"],
        },
        Case {
            what: "NaN in the state",
            obs: |o| o.state[2] = f32::NAN,
            clutch: |_| {},
            query: "",
            fields: ["observation.state[2]", "observation/state[2]", "state[2]"],
        },
        Case {
            what: "long instruction",
            obs: |o| o.instruction = "x".repeat(4097),
            clutch: |_| {},
            query: "",
            fields: ["observation.instruction", "prompt", "instruction"],
        },
        Case {
            what: "image too wide",
            obs: |o| o.width = 5000,
            clutch: |_| {},
            query: "",
            fields: [
                "observation.images[0].width",
                "observation/image",
                "images[0].width",
            ],
        },
        Case {
            what: "one candidate",
            obs: |_| {},
            clutch: |c| {
                c.mode = Some(ClutchMode::Always);
                c.num_candidates = 1;
            },
            query: "?mode=always&num_candidates=1",
            fields: [
                "clutch.num_candidates",
                "query num_candidates",
                "num_candidates",
            ],
        },
        Case {
            what: "too many steps",
            obs: |_| {},
            clutch: |c| {
                c.mode = Some(ClutchMode::Never);
                c.num_steps = 101;
            },
            query: "?mode=never&num_steps=101",
            fields: ["clutch.num_steps", "query num_steps", "num_steps"],
        },
        Case {
            what: "a negative threshold",
            obs: |_| {},
            clutch: |c| {
                c.mode = Some(ClutchMode::Auto);
                c.threshold = Some(-1.0);
            },
            query: "?mode=auto&threshold=-1",
            fields: ["clutch.threshold", "query threshold", "threshold"],
        },
    ]
}

fn raw(o: &Obs) -> RawObservation {
    RawObservation {
        images: vec![RawImage {
            camera: "base_0_rgb".into(),
            pixels: Pixels::Rgb8 {
                height: SIDE as u32,
                width: o.width as u32,
                data: vec![7; SIDE * o.width * 3],
            },
        }],
        state: o.state.clone(),
        instruction: o.instruction.clone(),
        token_ids: vec![],
    }
}

fn grpc_request(o: &Obs, c: &ClutchOptions) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(pb::Observation {
            images: vec![pb::Image {
                camera: "base_0_rgb".into(),
                height: SIDE as u32,
                width: o.width as u32,
                pixels: Some(pb::image::Pixels::Rgb8(vec![7; SIDE * o.width * 3])),
            }],
            state: o.state.clone(),
            instruction: o.instruction.clone(),
            token_ids: vec![],
        }),
        clutch: c.mode.map(|mode| pb::Clutch {
            mode: match mode {
                ClutchMode::Auto => pb::ClutchMode::Auto,
                ClutchMode::Never => pb::ClutchMode::Never,
                ClutchMode::Always => pb::ClutchMode::Always,
            } as i32,
            threshold: c.threshold,
            percentile: c.percentile,
            num_candidates: c.num_candidates as u32,
            num_steps: c.num_steps as u32,
            selector: 0,
            symmetric: false,
        }),
        seed: Some(1),
        noise: None,
        sequence: 7,
        keep_context: false,
        rtc: None,
    }
}

fn openpi_frame(o: &Obs) -> Vec<u8> {
    codec::encode(&codec::map(vec![
        (
            "observation/image",
            nd("|u1", &[SIDE, o.width, 3], vec![7; SIDE * o.width * 3]),
        ),
        (
            "observation/state",
            nd(
                "<f4",
                &[o.state.len()],
                o.state.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
        ),
        ("prompt", Value::from(o.instruction.as_str())),
    ]))
}

/// `field: rule` split at the first `: `.
fn split(message: &str) -> (String, String) {
    let (f, r) = message.split_once(": ").unwrap_or(("", message));
    (f.to_string(), r.to_string())
}

struct Server {
    handle: ServerHandle,
    grpc: SocketAddr,
    openpi: SocketAddr,
    metrics: SocketAddr,
    _dir: tempfile::TempDir,
}

async fn start() -> Server {
    start_with(EngineConfig::default()).await
}

async fn start_with(engine: EngineConfig) -> Server {
    let dir = tiny_checkpoint();
    let path = dir.path().to_path_buf();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let config = ServerConfig {
        openpi_listen: Some("127.0.0.1:0".parse().unwrap()),
        metrics_listen: Some("127.0.0.1:0".parse().unwrap()),
        engine,
        ..ServerConfig::default()
    };
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .expect("server start");
    let (grpc, openpi, metrics) = (
        handle.local_addr(),
        handle.openpi_addr().expect("openpi"),
        handle.metrics_addr().expect("metrics"),
    );
    wait_serving(grpc).await;
    Server {
        handle,
        grpc,
        openpi,
        metrics,
        _dir: dir,
    }
}

/// The openpi answer to `frame` on a connection with `query`: the text frame of an error
/// (at connect, or for the observation), or `None` when it was served.
async fn openpi(addr: SocketAddr, query: &str, frame: Vec<u8>) -> Option<String> {
    let (mut ws, _) = connect_async(format!("ws://{addr}/{query}"))
        .await
        .expect("websocket connect");
    match next(&mut ws).await {
        Message::Text(t) => return Some(t.to_string()),
        Message::Binary(_) => {}
        other => panic!("{other:?}"),
    }
    ws.send(Message::Binary(frame.into())).await.expect("send");
    match next(&mut ws).await {
        Message::Text(t) => Some(t.to_string()),
        Message::Binary(_) => None,
        other => panic!("{other:?}"),
    }
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn next(ws: &mut Ws) -> Message {
    tokio::time::timeout(Duration::from_secs(60), ws.next())
        .await
        .expect("a frame in time")
        .expect("the connection is open")
        .expect("a frame")
}

fn scrape(addr: SocketAddr) -> String {
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).expect("read");
    raw.split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default()
}

fn value(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_bad_input_gets_the_same_rule_on_every_front_end() {
    let s = start().await;
    let engine = s.handle.engine().expect("engine");
    let mut unary = PolicyServiceClient::new(channel(s.grpc).await);
    let mut control = PolicyServiceClient::new(channel(s.grpc).await);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut stream = control
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("Control")
        .into_inner();
    for case in cases() {
        let mut o = good();
        (case.obs)(&mut o);
        let mut c = ClutchOptions::default();
        (case.clutch)(&mut c);

        // Engine: the constructor the jobs use.
        let (plain_field, plain_rule) =
            match ActRequest::new(raw(&o), c, NoiseSpec::Seed(1), false, &engine, &PlainNames) {
                Err(EngineError::InvalidInput { field, rule }) => (field, rule),
                other => panic!("{}: {other:?}", case.what),
            };
        // gRPC unary.
        let status = unary.act(grpc_request(&o, &c)).await.unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{}", case.what);
        let (grpc_field, grpc_rule) = split(status.message());
        // A Control step: in-band, the stream goes on.
        tx.send(grpc_request(&o, &c)).await.expect("send");
        let resp = tokio::time::timeout(Duration::from_secs(60), stream.message())
            .await
            .expect("in time")
            .expect("stream open")
            .expect("a response");
        let err = resp.error.expect("an in-band error");
        assert_eq!(
            err.code,
            tonic::Code::InvalidArgument as i32,
            "{}",
            case.what
        );
        let (control_field, control_rule) = split(&err.message);
        // openpi.
        let text = openpi(s.openpi, case.query, openpi_frame(&o))
            .await
            .unwrap_or_else(|| panic!("{}: openpi served it", case.what));
        let text = text
            .strip_prefix("invalid_input error: ")
            .unwrap_or_else(|| panic!("{}: {text}", case.what));
        let (openpi_field, openpi_rule) = split(text);

        assert_eq!(
            [
                grpc_field.as_str(),
                openpi_field.as_str(),
                plain_field.as_str()
            ],
            case.fields,
            "{}",
            case.what
        );
        assert_eq!(control_field, grpc_field, "{}", case.what);
        for rule in [&grpc_rule, &control_rule, &openpi_rule] {
            assert_eq!(rule, &plain_rule, "{}: one rule, one text", case.what);
        }
    }
    // AUTO asked for on a server without any threshold source: the same refusal.
    let auto = |c: &mut ClutchOptions| c.mode = Some(ClutchMode::Auto);
    let mut c = ClutchOptions::default();
    auto(&mut c);
    let status = unary.act(grpc_request(&good(), &c)).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    let text = openpi(s.openpi, "?mode=auto", openpi_frame(&good()))
        .await
        .expect("refused");
    assert!(text.starts_with("failed_precondition error: "), "{text}");
    assert!(status.message().contains("threshold") && text.contains("threshold"));
    drop(tx);
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_traffic_reaches_the_engine_metrics() {
    let s = start().await;
    let before = scrape(s.metrics);
    let series = "vla_attc_acts_total{mode=\"never\",frontend=\"openpi\"}";
    assert_eq!(value(&before, series), Some(0.0), "{before}");
    // Default settings (no query): the server's default clutch, NEVER without a threshold.
    for _ in 0..2 {
        assert_eq!(openpi(s.openpi, "", openpi_frame(&good())).await, None);
    }
    let after = scrape(s.metrics);
    assert_eq!(value(&after, series), Some(2.0), "{after}");
    let count = "vla_attc_stage_duration_seconds_count{stage=\"prefill\",frontend=\"openpi\"}";
    assert_eq!(value(&after, count), Some(2.0), "{after}");
    let grpc = "vla_attc_acts_total{mode=\"never\",frontend=\"grpc\"}";
    assert_eq!(value(&after, grpc), Some(0.0), "{after}");
    s.handle.shutdown().await.expect("shutdown");
}

/// A closed-loop mixed soak on a server with room for one observation's prefill and one
/// row per iteration (so every iteration picks who goes): a unary gRPC caller with a 60 s
/// deadline, a Control stream and an openpi client, all NEVER, for a few seconds. Each
/// gets within 1.5x the answers of the others (before the due-time rule the caller with a
/// deadline went first every time it was ready).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn front_ends_in_the_same_mode_get_the_same_share() {
    let s = start_with(EngineConfig {
        scheduler: SchedulerConfig {
            max_batch_prefill_tokens: 1,
            max_batch_rows: 1,
            ..SchedulerConfig::default()
        },
        ..EngineConfig::default()
    })
    .await;
    let never = ClutchOptions::mode(ClutchMode::Never);
    let run = Duration::from_secs(6);
    let start = tokio::time::Instant::now();
    let until = start + run;

    let unary = {
        let mut c = PolicyServiceClient::new(channel(s.grpc).await);
        let req = grpc_request(&good(), &never);
        tokio::spawn(async move {
            let mut n = 0u32;
            while tokio::time::Instant::now() < until {
                let mut r = tonic::Request::new(req.clone());
                r.set_timeout(Duration::from_secs(60));
                c.act(r).await.expect("unary Act");
                n += 1;
            }
            n
        })
    };
    let control = {
        let mut c = PolicyServiceClient::new(channel(s.grpc).await);
        let req = grpc_request(&good(), &never);
        tokio::spawn(async move {
            let (tx, rx) = tokio::sync::mpsc::channel(1);
            tx.send(req.clone()).await.expect("send");
            let mut answers = c
                .control(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .expect("Control")
                .into_inner();
            let mut n = 0u32;
            while let Some(a) = answers.message().await.expect("answer") {
                assert!(a.error.is_none(), "{:?}", a.error);
                n += 1;
                if tokio::time::Instant::now() >= until {
                    break;
                }
                tx.send(req.clone()).await.expect("send");
            }
            n
        })
    };
    let openpi = {
        let addr = s.openpi;
        tokio::spawn(async move {
            let (mut ws, _) = connect_async(format!("ws://{addr}/?mode=never"))
                .await
                .expect("websocket connect");
            assert!(matches!(next(&mut ws).await, Message::Binary(_)));
            let mut n = 0u32;
            while tokio::time::Instant::now() < until {
                ws.send(Message::Binary(openpi_frame(&good()).into()))
                    .await
                    .expect("send");
                match next(&mut ws).await {
                    Message::Binary(_) => n += 1,
                    other => panic!("{other:?}"),
                }
            }
            n
        })
    };
    let counts = [
        ("unary gRPC", unary.await.expect("join")),
        ("Control", control.await.expect("join")),
        ("openpi", openpi.await.expect("join")),
    ];
    let min = counts.iter().map(|c| c.1).min().unwrap_or(0);
    let max = counts.iter().map(|c| c.1).max().unwrap_or(0);
    println!("answers in {run:?}: {counts:?}");
    assert!(min > 0, "{counts:?}");
    assert!(
        f64::from(max) <= 1.5 * f64::from(min),
        "shares differ by more than 1.5x: {counts:?}"
    );
    s.handle.shutdown().await.expect("shutdown");
}
