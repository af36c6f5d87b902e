//! The openpi websocket endpoint (`serve --openpi-listen`), over a real loopback socket
//! with the tiny checkpoint: metadata on connect, LIBERO-shaped msgpack-numpy
//! observations, the same actions as gRPC Act for the same seed, errors as text frames
//! on a connection that stays usable (frames too big or too deep for the observation
//! contract refused before they are built), pings answered while the model works, answers in
//! the order of the frames for a pipelining client, concurrent connections, `GET /healthz`,
//! and the port's HTTP limits (slowloris, idle keep-alive, the connection cap).

use std::net::SocketAddr;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{connect_async, MaybeTlsStream, WebSocketStream};
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vla_attc::cli::serve::{self as server, ServerConfig, ServerHandle};
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Policy, PolicyKind};
use vla_attc::openpi::codec;
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;
use vla_attc::telemetry::http::HttpLimits;

mod common;
use common::http as hostile;
use common::msgpack::nd;
use vla_attc::model::Pixels;

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

struct Server {
    handle: ServerHandle,
    grpc: SocketAddr,
    openpi: SocketAddr,
    _dir: tempfile::TempDir,
}

async fn start() -> Server {
    start_with(ServerConfig {
        openpi_listen: Some("127.0.0.1:0".parse().unwrap()),
        ..ServerConfig::default()
    })
    .await
}

async fn start_with(config: ServerConfig) -> Server {
    let dir = tempfile::tempdir().expect("tempdir");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Tiny,
        seed: 0,
        out: dir.path().to_path_buf(),
    })
    .expect("make-tiny");
    let path = dir.path().to_path_buf();
    start_model(config, path, dir).await
}

/// Serves the checkpoint at `path` (`dir` kept alive with the server).
async fn start_model(
    config: ServerConfig,
    path: std::path::PathBuf,
    dir: tempfile::TempDir,
) -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .expect("server start");
    let grpc = handle.local_addr();
    let openpi = handle.openpi_addr().expect("openpi address");
    let channel = Channel::from_shared(format!("http://{grpc}"))
        .unwrap()
        .connect()
        .await
        .expect("connect");
    let mut health = HealthClient::new(channel);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    loop {
        let status = health
            .check(HealthCheckRequest { service: "".into() })
            .await
            .expect("health")
            .into_inner()
            .status;
        if status == ServingStatus::Serving as i32 {
            break;
        }
        assert!(tokio::time::Instant::now() < deadline, "never SERVING");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    Server {
        handle,
        grpc,
        openpi,
        _dir: dir,
    }
}

const SIDE: usize = 32;
const STATE: [f32; 8] = [0.1, -0.2, 0.3, 0.0, 0.5, -0.6, 0.7, 1.0];

fn pixels(k: usize, cam: usize) -> Vec<u8> {
    (0..SIDE * SIDE * 3)
        .map(|i| ((i * 7 + cam * 31 + k * 13) % 256) as u8)
        .collect()
}

/// A LIBERO observation (openpi's examples/libero keys).
fn libero(k: usize, seed: Option<u64>) -> Vec<u8> {
    let mut entries = vec![
        (
            "observation/image",
            nd("|u1", &[SIDE, SIDE, 3], pixels(k, 0)),
        ),
        (
            "observation/wrist_image",
            nd("|u1", &[SIDE, SIDE, 3], pixels(k, 1)),
        ),
        (
            "observation/state",
            nd(
                "<f4",
                &[8],
                STATE.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
        ),
        ("prompt", Value::from("pick up the red cube")),
    ];
    if let Some(s) = seed {
        entries.push(("seed", Value::from(s)));
    }
    codec::encode(&codec::map(entries))
}

async fn connect(addr: SocketAddr, query: &str) -> (Ws, Value) {
    let (mut ws, _) = connect_async(format!("ws://{addr}/{query}"))
        .await
        .expect("websocket connect");
    let meta = match next(&mut ws).await {
        Message::Binary(b) => codec::decode(&b).expect("metadata msgpack"),
        other => panic!("metadata must be a binary frame, got {other:?}"),
    };
    (ws, meta)
}

async fn next(ws: &mut Ws) -> Message {
    tokio::time::timeout(Duration::from_secs(120), ws.next())
        .await
        .expect("a frame in time")
        .expect("the connection is open")
        .expect("a frame")
}

fn field<'a>(v: &'a Value, key: &str) -> &'a Value {
    let Value::Map(m) = v else {
        panic!("not a map: {v:?}")
    };
    codec::get(m, key).unwrap_or_else(|| panic!("no key {key} in {v:?}"))
}

/// Sends one observation; returns the response map.
async fn infer(ws: &mut Ws, frame: Vec<u8>) -> Value {
    ws.send(Message::Binary(frame.into())).await.expect("send");
    match next(ws).await {
        Message::Binary(b) => codec::decode(&b).expect("response msgpack"),
        Message::Text(t) => panic!("error from the server: {t}"),
        other => panic!("unexpected frame {other:?}"),
    }
}

/// The `[H, D]` actions of a response, flattened.
fn actions(resp: &Value, horizon: usize, dim: usize) -> Vec<f32> {
    let a = codec::ndarray("actions", field(resp, "actions"))
        .expect("actions decode")
        .expect("actions is an ndarray");
    assert_eq!(a.dtype, codec::Dtype::F32);
    assert_eq!(a.shape, vec![horizon, dim]);
    a.to_f32()
}

fn grpc_act(k: usize, seed: u64, clutch: Option<pb::Clutch>, cameras: &[String]) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(pb::Observation {
            images: cameras
                .iter()
                .enumerate()
                .map(|(c, camera)| pb::Image {
                    camera: camera.clone(),
                    height: SIDE as u32,
                    width: SIDE as u32,
                    pixels: Some(pb::image::Pixels::Rgb8(pixels(k, c))),
                })
                .collect(),
            state: STATE.to_vec(),
            instruction: "pick up the red cube".into(),
            token_ids: vec![],
        }),
        clutch,
        seed: Some(seed),
        noise: None,
        sequence: 0,
        keep_context: false,
        rtc: None,
    }
}

async fn grpc(addr: SocketAddr) -> PolicyServiceClient<Channel> {
    PolicyServiceClient::new(
        Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .expect("connect"),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_actions_and_parity_with_grpc_act() {
    let s = start().await;
    let mut g = grpc(s.grpc).await;
    let info = g
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    let (h, d) = (info.horizon as usize, info.action_dim as usize);

    let (mut ws, meta) = connect(s.openpi, "?mode=never&seed=5").await;
    assert_eq!(field(&meta, "model_type").as_str(), Some("pi0"));
    assert_eq!(field(&meta, "action_dim").as_u64(), Some(d as u64));
    assert_eq!(field(&meta, "horizon").as_u64(), Some(h as u64));
    let cams = field(&meta, "cameras").as_array().expect("cameras");
    assert_eq!(cams.len(), info.cameras.len());
    assert_eq!(
        field(field(&meta, "clutch"), "mode").as_str(),
        Some("never")
    );
    let _ = field(&meta, "default_clutch");

    // The connection's seed (query string), then a per-observation seed.
    let r1 = infer(&mut ws, libero(0, None)).await;
    let a1 = actions(&r1, h, d);
    // The engine's own time is inside the endpoint's (which adds decoding the frame).
    let policy_ms = field(field(&r1, "policy_timing"), "infer_ms")
        .as_f64()
        .unwrap();
    let st = field(&r1, "server_timing");
    let server_ms = field(st, "infer_ms").as_f64().unwrap();
    assert!(
        policy_ms > 0.0 && server_ms >= policy_ms,
        "{policy_ms} {server_ms}"
    );
    let Value::Map(st_map) = st else { panic!() };
    assert!(
        codec::get(st_map, "prev_total_ms").is_none(),
        "no prev_total_ms in the first response"
    );
    assert_eq!(
        field(field(&r1, "deliberation"), "triggered").as_bool(),
        Some(false)
    );
    let r2 = infer(&mut ws, libero(0, Some(9))).await;
    assert!(field(field(&r2, "server_timing"), "prev_total_ms")
        .as_f64()
        .is_some());
    let a2 = actions(&r2, h, d);

    let never = pb::Clutch {
        mode: pb::ClutchMode::Never as i32,
        ..Default::default()
    };
    for (seed, got) in [(5, &a1), (9, &a2)] {
        let want = g
            .act(grpc_act(0, seed, Some(never), &info.cameras))
            .await
            .expect("Act")
            .into_inner()
            .chunk
            .expect("chunk")
            .values;
        assert_eq!(&want, got, "seed {seed}: openpi and gRPC Act differ");
    }
    assert_ne!(a1, a2, "different seeds, different actions");

    // Deliberation (ALWAYS, medoid: no critic in this server) matches too.
    let (mut ws, _) = connect(
        s.openpi,
        "?mode=always&num_candidates=4&selector=medoid&seed=3",
    )
    .await;
    let r = infer(&mut ws, libero(1, None)).await;
    let del = field(&r, "deliberation");
    assert_eq!(field(del, "triggered").as_bool(), Some(true));
    assert_eq!(field(del, "candidates").as_u64(), Some(4));
    let always = pb::Clutch {
        mode: pb::ClutchMode::Always as i32,
        num_candidates: 4,
        selector: pb::Selector::Medoid as i32,
        ..Default::default()
    };
    let want = g
        .act(grpc_act(1, 3, Some(always), &info.cameras))
        .await
        .expect("Act")
        .into_inner();
    assert_eq!(want.chunk.expect("chunk").values, actions(&r, h, d));
    assert_eq!(
        field(del, "winner").as_u64(),
        Some(u64::from(want.deliberation.expect("deliberation").winner))
    );
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn errors_are_text_frames_and_the_connection_goes_on() {
    let s = start().await;
    let (mut ws, _) = connect(s.openpi, "?mode=never").await;
    let bad: Vec<Vec<u8>> = vec![
        vec![0x92, 0x01],                                               // not msgpack
        codec::encode(&Value::from(3)),                                 // not a map
        codec::encode(&codec::map(vec![("prompt", Value::from("x"))])), // no image
        codec::encode(&codec::map(vec![
            ("observation/image", nd("|u1", &[2, 2, 3], vec![0; 5])),
            ("observation/state", nd("<f4", &[8], vec![0; 32])),
        ])), // data does not fit the shape
    ];
    for frame in bad {
        ws.send(Message::Binary(frame.into())).await.expect("send");
        match next(&mut ws).await {
            Message::Text(t) => assert!(t.contains("invalid observation"), "{t}"),
            other => panic!("expected a text error, got {other:?}"),
        }
    }
    ws.send(Message::Text("hello".into())).await.expect("send");
    assert!(matches!(next(&mut ws).await, Message::Text(_)));

    // A frame of the largest size (16 MiB) whose state is an array of 16.7 M small ints:
    // refused by its element count before any tree is built.
    let mut huge = vec![0x82];
    huge.extend(codec::encode(&Value::from("observation/image")));
    huge.extend(codec::encode(&nd("|u1", &[SIDE, SIDE, 3], pixels(0, 0))));
    huge.extend(codec::encode(&Value::from("observation/state")));
    let n = (16 << 20) - huge.len() - 5;
    huge.push(0xdd);
    huge.extend(u32::try_from(n).unwrap().to_be_bytes());
    huge.resize(huge.len() + n, 0x01);
    assert_eq!(huge.len(), 16 << 20);
    ws.send(Message::Binary(huge.into())).await.expect("send");
    match next(&mut ws).await {
        Message::Text(t) => assert!(
            t.starts_with("invalid observation: frame: must hold at most ")
                && t.contains(" msgpack elements"),
            "{t}"
        ),
        other => panic!("expected a text error, got {other:?}"),
    }
    // A state nested 64 arrays deep: refused by the depth rule.
    let deep = (0..64).fold(Value::from(0.5), |v, _| Value::Array(vec![v]));
    let frame = codec::encode(&codec::map(vec![
        (
            "observation/image",
            nd("|u1", &[SIDE, SIDE, 3], pixels(0, 0)),
        ),
        ("observation/state", deep),
    ]));
    ws.send(Message::Binary(frame.into())).await.expect("send");
    match next(&mut ws).await {
        Message::Text(t) => assert!(
            t.contains("must nest arrays and maps at most 8 levels"),
            "{t}"
        ),
        other => panic!("expected a text error, got {other:?}"),
    }
    // Still usable.
    let r = infer(&mut ws, libero(0, Some(1))).await;
    let _ = field(&r, "actions");

    // A clutch the server cannot serve (AUTO without a calibration or threshold) is
    // refused at connect with a text frame, before any metadata.
    let (mut auto, _) = connect_async(format!("ws://{}/?mode=auto", s.openpi))
        .await
        .expect("connect");
    match next(&mut auto).await {
        Message::Text(t) => assert!(t.starts_with("failed_precondition error: "), "{t}"),
        other => panic!("expected a text error, got {other:?}"),
    }
    let (mut auto, _) = connect(s.openpi, "?mode=auto&threshold=0.5").await;
    let _ = infer(&mut auto, libero(0, Some(1))).await;

    // A bad query string is refused with a text frame, then a close.
    let (mut q, _) = connect_async(format!("ws://{}/?mode=sometimes", s.openpi))
        .await
        .expect("connect");
    assert!(matches!(next(&mut q).await, Message::Text(_)));
    s.handle.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pings_while_working_two_clients_and_healthz() {
    let s = start().await;
    // Slow steps (16 candidates, 50 Euler steps): a ping sent after the observation is
    // answered before the response.
    let query = "?mode=always&num_candidates=16&num_steps=50&selector=medoid&seed=2";
    let (mut ws, _) = connect(s.openpi, query).await;
    ws.send(Message::Binary(libero(0, None).into()))
        .await
        .expect("send");
    ws.send(Message::Ping(b"are you there".to_vec().into()))
        .await
        .expect("ping");
    // Pipelined behind the slow step: a text frame, four bad observations (they wait), a
    // fifth (one too many ahead). Each answer comes in the order of its frame.
    ws.send(Message::Text("hello".into())).await.expect("send");
    for _ in 0..5 {
        ws.send(Message::Binary(vec![0x92, 0x01].into()))
            .await
            .expect("send");
    }
    match next(&mut ws).await {
        Message::Pong(p) => assert_eq!(&p[..], b"are you there"),
        other => panic!("the pong must come before the response, got {other:?}"),
    }
    let mut answers = Vec::new();
    for _ in 0..7 {
        answers.push(match next(&mut ws).await {
            Message::Binary(_) => "response".to_string(),
            Message::Text(t) => t.to_string(),
            other => panic!("unexpected frame {other:?}"),
        });
    }
    assert_eq!(answers[0], "response", "{answers:#?}");
    assert!(answers[1].contains("got a text frame"), "{answers:#?}");
    for a in &answers[2..6] {
        assert!(a.starts_with("invalid observation: frame"), "{answers:#?}");
    }
    assert!(
        answers[6].starts_with("too many observations ahead"),
        "{answers:#?}"
    );

    // Two clients at once, each with its own seed, get what they get alone.
    let (mut a, _) = connect(s.openpi, "?mode=never&seed=11").await;
    let (mut b, _) = connect(s.openpi, "?mode=never&seed=12").await;
    let alone_a = actions(&infer(&mut a, libero(2, None)).await, 50, 7);
    let alone_b = actions(&infer(&mut b, libero(3, None)).await, 50, 7);
    let (ra, rb) = tokio::join!(
        async {
            let mut out = Vec::new();
            for _ in 0..3 {
                out.push(actions(&infer(&mut a, libero(2, None)).await, 50, 7));
            }
            out
        },
        async {
            let mut out = Vec::new();
            for _ in 0..3 {
                out.push(actions(&infer(&mut b, libero(3, None)).await, 50, 7));
            }
            out
        }
    );
    assert!(ra.iter().all(|x| *x == alone_a));
    assert!(rb.iter().all(|x| *x == alone_b));

    // GET /healthz on the same port.
    let mut tcp = TcpStream::connect(s.openpi).await.expect("tcp");
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .expect("write");
    let mut buf = Vec::new();
    tcp.read_to_end(&mut buf).await.expect("read");
    let text = String::from_utf8_lossy(&buf);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");

    // Shutdown closes open connections with 1001 (going away).
    s.handle.shutdown().await.expect("shutdown");
    match tokio::time::timeout(Duration::from_secs(10), a.next()).await {
        Ok(Some(Ok(Message::Close(Some(f))))) => assert_eq!(u16::from(f.code), 1001),
        Ok(other) => {
            // A close without a frame, or the stream ending, is an ending too.
            assert!(!matches!(other, Some(Ok(Message::Binary(_)))), "{other:?}");
        }
        Err(_) => panic!("the connection stayed open after shutdown"),
    }
}

/// Real-time chunking over openpi: `rtc/...` observation keys. The first step has no
/// previous answer on the connection (unguided, `rtc.guided` false); the second is guided
/// by the connection's last answer minus `rtc/executed_steps` with the given delay, and
/// equals gRPC Act given that left-over explicitly. A plain observation has no `rtc`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rtc_keys_guide_by_the_connections_last_answer() {
    let s = start().await;
    let mut g = grpc(s.grpc).await;
    let info = g
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    let (h, d) = (info.horizon as usize, info.action_dim as usize);
    let (mut ws, _) = connect(s.openpi, "?mode=never&seed=5").await;
    let plain = infer(&mut ws, libero(0, None)).await;
    let Value::Map(m) = &plain else { panic!() };
    assert!(codec::get(m, "rtc").is_none(), "rtc without rtc keys");

    let with_rtc = || {
        let Value::Map(mut m) = codec::decode(&libero(0, None)).unwrap() else {
            panic!()
        };
        m.push((Value::from("rtc/executed_steps"), Value::from(4)));
        m.push((Value::from("rtc/inference_delay"), Value::from(2)));
        codec::encode(&Value::Map(m))
    };
    // Fresh connection: no previous answer yet.
    let (mut ws, _) = connect(s.openpi, "?mode=never&seed=5").await;
    let first = infer(&mut ws, with_rtc()).await;
    let r = field(&first, "rtc");
    assert_eq!(field(r, "guided").as_bool(), Some(false));
    assert!(field(r, "reason")
        .as_str()
        .unwrap()
        .contains("no previous chunk"));
    let prev = actions(&first, h, d);
    assert_eq!(prev, actions(&plain, h, d), "unguided is the plain chunk");

    let second = infer(&mut ws, with_rtc()).await;
    let r = field(&second, "rtc");
    assert_eq!(field(r, "guided").as_bool(), Some(true));
    assert_eq!(field(r, "inference_delay").as_u64(), Some(2));
    assert_eq!(field(r, "left_over").as_u64(), Some(h as u64 - 4));
    let guided = actions(&second, h, d);
    assert_ne!(guided, prev, "the guidance changed nothing");

    let mut req = grpc_act(
        0,
        5,
        Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        &info.cameras,
    );
    req.rtc = Some(pb::Rtc {
        prev_chunk: Some(pb::Chunk {
            horizon: h as u32,
            action_dim: d as u32,
            values: prev,
        }),
        inference_delay: Some(2),
        executed_steps: 4,
        ..Default::default()
    });
    let want = g.act(req).await.expect("Act").into_inner();
    assert_eq!(want.chunk.expect("chunk").values, guided);
    s.handle.shutdown().await.expect("shutdown");
}

/// The openpi port's HTTP limits (1 s header read and idle timeouts, 3 connections): a
/// slowloris is closed within the timeout while a robot's steps go on; an idle keep-alive
/// connection is closed too; past the cap a connection is closed at once (the websocket
/// session counts until it ends); once slots are free again connections are served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_limits_slowloris_idle_keep_alive_and_the_connection_cap() {
    let timeout = Duration::from_secs(1);
    let s = start_with(ServerConfig {
        openpi_listen: Some("127.0.0.1:0".parse().unwrap()),
        openpi_limits: HttpLimits {
            header_read_timeout: timeout,
            idle_timeout: timeout,
            max_connections: 3,
        },
        ..ServerConfig::default()
    })
    .await;
    let (mut ws, _) = connect(s.openpi, "?mode=never&seed=1").await;
    let (closed_after, steps) = tokio::join!(hostile::slowloris(s.openpi, timeout), async {
        let mut n = 0;
        for _ in 0..3 {
            let _ = field(&infer(&mut ws, libero(0, None)).await, "actions");
            n += 1;
        }
        n
    });
    assert_eq!(steps, 3);
    assert!(closed_after >= timeout / 2, "closed after {closed_after:?}");

    let (status, idle) = hostile::get_keep_alive(s.openpi, "/healthz").await;
    assert!(status.starts_with("HTTP/1.1 200"), "{status}");
    assert!(
        hostile::closed_by_server(idle, timeout).await,
        "an idle keep-alive connection stayed open"
    );

    // The websocket and two silent connections fill the cap: the next one is refused.
    let held = hostile::silent(s.openpi, 2).await;
    assert!(
        hostile::refused(s.openpi).await,
        "a 4th connection was let in"
    );
    let _ = field(&infer(&mut ws, libero(0, None)).await, "actions");
    drop(held);
    hostile::eventually_ok(s.openpi, "/healthz").await;
    s.handle.shutdown().await.expect("shutdown");
}

/// A SmolVLA checkpoint behind the `lerobot` preset: LeRobot's own keys
/// (`observation.images.<camera>` at the cameras' own sizes, `observation.state`, `task`)
/// give the same actions as gRPC Act for the same seed, and a missing state is named by its
/// LeRobot key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lerobot_preset_serves_smolvla_like_grpc() {
    let config = ServerConfig {
        openpi_listen: Some("127.0.0.1:0".parse().unwrap()),
        openpi: vla_attc::openpi::OpenpiOptions {
            preset: vla_attc::openpi::Preset::Lerobot,
            ..Default::default()
        },
        ..ServerConfig::default()
    };
    let s = start_model(
        config,
        common::fixture_dir("tiny_smolvla"),
        tempfile::tempdir().unwrap(),
    )
    .await;
    let obs = common::Golden::load("tiny_smolvla").observation(0);
    let mut entries: Vec<(String, Value)> = Vec::new();
    let mut images = Vec::new();
    for img in &obs.images {
        let Pixels::Rgb8 {
            height,
            width,
            data,
        } = &img.pixels
        else {
            unreachable!("golden images are rgb8")
        };
        let (h, w) = (*height as usize, *width as usize);
        entries.push((
            format!("observation.images.{}", img.camera),
            nd("|u1", &[h, w, 3], data.clone()),
        ));
        images.push(pb::Image {
            camera: img.camera.clone(),
            height: *height,
            width: *width,
            pixels: Some(pb::image::Pixels::Rgb8(data.clone())),
        });
    }
    let state = nd(
        "<f4",
        &[obs.state.len()],
        obs.state.iter().flat_map(|v| v.to_le_bytes()).collect(),
    );
    let (mut ws, meta) = connect(s.openpi, "?mode=never&seed=11").await;
    assert_eq!(field(&meta, "model_type").as_str(), Some("smolvla"));
    let frame = |with_state: bool| {
        let mut e: Vec<(&str, Value)> = entries
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect();
        if with_state {
            e.push(("observation.state", state.clone()));
        }
        e.push(("task", Value::from(obs.instruction.as_str())));
        codec::encode(&codec::map(e))
    };
    let resp = infer(&mut ws, frame(true)).await;
    let mut g = grpc(s.grpc).await;
    let a = g
        .act(pb::ActRequest {
            observation: Some(pb::Observation {
                images,
                state: obs.state.clone(),
                instruction: obs.instruction.clone(),
                token_ids: vec![],
            }),
            clutch: Some(pb::Clutch {
                mode: pb::ClutchMode::Never as i32,
                ..Default::default()
            }),
            seed: Some(11),
            noise: None,
            sequence: 0,
            keep_context: false,
            rtc: None,
        })
        .await
        .expect("Act")
        .into_inner();
    let chunk = a.chunk.expect("chunk");
    let (h, d) = (chunk.horizon as usize, chunk.action_dim as usize);
    assert_eq!((h, d), (50, 6));
    assert_eq!(actions(&resp, h, d), chunk.values);

    ws.send(Message::Binary(frame(false).into()))
        .await
        .expect("send");
    match next(&mut ws).await {
        Message::Text(t) => assert!(t.contains("observation.state"), "{t}"),
        other => panic!("expected a text error, got {other:?}"),
    }
    s.handle.shutdown().await.expect("shutdown");
}
