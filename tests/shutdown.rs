//! SIGTERM on the real `vla-attc serve` binary: the step in flight on a Control stream is
//! answered, new calls are refused (UNAVAILABLE), the stream ends, health goes
//! NOT_SERVING, and the process exits 0 within the grace period.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

/// Kills the child if the test fails half-way.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `serve` on the embedded demo model and returns it with the gRPC address it
/// logged. The rest of its log keeps being drained on a thread.
fn spawn_serve() -> (Server, SocketAddr) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vla-attc"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "off",
            "--shutdown-grace",
            "60",
        ])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn vla-attc serve");
    let stderr = child.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut tx = Some(tx);
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(rest) = line.split("listening on ").nth(1) {
                if !line.contains("metrics") {
                    if let (Some(tx), Ok(addr)) = (tx.take(), rest.trim().parse()) {
                        let _ = tx.send(addr);
                    }
                }
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(120))
        .expect("the server logged `listening on ADDR`");
    (Server(child), addr)
}

async fn serving(health: &mut HealthClient<Channel>) -> bool {
    matches!(
        health.check(HealthCheckRequest { service: String::new() }).await,
        Ok(r) if r.get_ref().status == ServingStatus::Serving as i32
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_the_stream_refuses_new_work_and_exits_zero() {
    let (mut server, addr) = spawn_serve();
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
    tokio::time::sleep(Duration::from_millis(300)).await;

    let pid = server.0.id().to_string();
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
    drop((tx, stream, c, health, channel));

    let deadline = std::time::Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(status) = server.0.try_wait().expect("wait") {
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
