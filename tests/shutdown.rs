//! SIGTERM on the real `vla-attc serve` binary: the step in flight on a Control stream is
//! answered, new calls are refused (UNAVAILABLE), the stream ends, health goes
//! NOT_SERVING, and the process exits 0 within the grace period. An openpi session drains
//! in the same grace: its step in flight is answered, each observation waiting behind it
//! gets a "server shutting down" error, then the socket closes with 1001.

use std::process::Command;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_tungstenite::tungstenite::Message;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vla_attc::openpi::codec;
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::msgpack::nd;
use common::serve::ServeProcess;

/// Starts `serve` on the embedded demo model (gRPC and openpi, a 60 s grace).
fn spawn_serve() -> ServeProcess {
    ServeProcess::spawn(
        env!("CARGO_BIN_EXE_vla-attc"),
        &[
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "off",
            "--openpi-listen",
            "127.0.0.1:0",
            "--shutdown-grace",
            "60",
        ],
        &["grpc", "openpi"],
    )
}

/// A LIBERO observation for the demo model: a grey 32x32 image, a zero state of `state_dim`.
fn openpi_observation(state_dim: usize) -> Vec<u8> {
    codec::encode(&codec::map(vec![
        (
            "observation/image",
            nd("|u1", &[32, 32, 3], vec![90; 32 * 32 * 3]),
        ),
        (
            "observation/state",
            nd("<f4", &[state_dim], vec![0; 4 * state_dim]),
        ),
        ("prompt", Value::from("stack the blocks")),
    ]))
}

async fn serving(health: &mut HealthClient<Channel>) -> bool {
    matches!(
        health.check(HealthCheckRequest { service: String::new() }).await,
        Ok(r) if r.get_ref().status == ServingStatus::Serving as i32
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_the_stream_refuses_new_work_and_exits_zero() {
    let mut server = spawn_serve();
    let (addr, openpi) = (server.addr("grpc"), server.addr("openpi"));
    let channel = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .expect("connect");
    let mut health = HealthClient::new(channel.clone());
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    while !serving(&mut health).await {
        assert!(tokio::time::Instant::now() < deadline, "never SERVING");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut c = PolicyServiceClient::new(channel.clone());
    let info = c
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    let side = 32u32;
    let observation = pb::Observation {
        images: info
            .cameras
            .iter()
            .map(|camera| pb::Image {
                camera: camera.clone(),
                height: side,
                width: side,
                pixels: Some(pb::image::Pixels::Rgb8(vec![
                    90;
                    (side * side * 3) as usize
                ])),
            })
            .collect(),
        state: vec![0.0; info.state_dim as usize],
        instruction: "stack the blocks".into(),
        token_ids: vec![],
    };
    // A step long enough to be in flight when the signal comes.
    let long = pb::ActRequest {
        observation: Some(observation.clone()),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Always as i32,
            num_candidates: 8,
            num_steps: 30,
            selector: pb::Selector::Medoid as i32,
            ..Default::default()
        }),
        seed: Some(1),
        noise: None,
        sequence: 41,
        keep_context: false,
        rtc: None,
    };
    let (tx, rx) = mpsc::channel(4);
    let mut stream = c
        .control(ReceiverStream::new(rx))
        .await
        .expect("Control")
        .into_inner();
    tx.send(long).await.expect("send");
    // An openpi session with a long step in flight and two observations waiting behind it.
    // Longer than the gRPC step: still in flight when the signal comes.
    let query = "?mode=always&num_candidates=8&num_steps=50&selector=medoid&seed=2";
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{openpi}/{query}"))
        .await
        .expect("websocket connect");
    let meta = tokio::time::timeout(Duration::from_secs(120), ws.next())
        .await
        .expect("the metadata in time");
    assert!(matches!(meta, Some(Ok(Message::Binary(_)))), "{meta:?}");
    for _ in 0..3 {
        let frame = openpi_observation(info.state_dim as usize);
        ws.send(Message::Binary(frame.into())).await.expect("send");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;

    let pid = server.child.id().to_string();
    let killed = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(killed.success());
    tokio::time::sleep(Duration::from_millis(200)).await;

    // New work is refused while the stream drains.
    let never = pb::ActRequest {
        observation: Some(observation),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        sequence: 42,
        ..Default::default()
    };
    let refused = c.act(never).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable, "{refused:?}");
    assert!(!serving(&mut health).await, "health still SERVING");

    // The step in flight arrives; then the stream ends with UNAVAILABLE.
    let answered = tokio::time::timeout(Duration::from_secs(120), stream.message())
        .await
        .expect("the in-flight step in time")
        .expect("a response, not an error")
        .expect("not the end of the stream");
    assert_eq!(answered.sequence, 41);
    assert!(answered.error.is_none(), "{:?}", answered.error);
    assert_eq!(answered.chunk.expect("chunk").horizon, info.horizon);
    let end = stream.message().await.unwrap_err();
    assert_eq!(end.code(), Code::Unavailable, "{end:?}");

    // openpi: the step in flight, an error per waiting observation, then close 1001.
    let mut frames = Vec::new();
    loop {
        let frame = tokio::time::timeout(Duration::from_secs(120), ws.next())
            .await
            .expect("an openpi frame in time");
        match frame {
            Some(Ok(Message::Close(close))) => {
                let code = close.map(|c| u16::from(c.code));
                assert_eq!(code, Some(1001), "{frames:?}");
                break;
            }
            Some(Ok(Message::Binary(_))) => frames.push("response".to_string()),
            Some(Ok(Message::Text(t))) => frames.push(t.to_string()),
            other => panic!("the session ended without a close frame: {other:?} after {frames:?}"),
        }
    }
    assert_eq!(frames.len(), 3, "{frames:?}");
    assert_eq!(frames[0], "response", "{frames:?}");
    for f in &frames[1..] {
        assert!(f.starts_with("server shutting down"), "{frames:?}");
    }
    drop((tx, stream, c, health, channel, ws));

    let deadline = std::time::Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(status) = server.child.try_wait().expect("wait") {
            break status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status.code(), Some(0), "exit status {status:?}");
}
