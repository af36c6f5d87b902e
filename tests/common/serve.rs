//! Helpers for tests that talk to a real server over gRPC on a loopback port.

use std::net::SocketAddr;
use std::time::Duration;

use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vla_attc::api::server::SERVICE_NAME;
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::PolicyKind;
use vla_attc::proto as pb;

/// A tiny random PI0 checkpoint (seed 0) in a temporary directory.
pub fn tiny_checkpoint() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Tiny,
        seed: 0,
        out: dir.path().to_path_buf(),
    })
    .expect("make-tiny");
    dir
}

/// A plaintext channel to `addr`.
pub async fn channel(addr: SocketAddr) -> Channel {
    Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect")
}

/// Waits until health says SERVING for the server and the policy service (no token:
/// health is open to probes).
pub async fn wait_serving_on(channel: Channel) {
    let mut health = HealthClient::new(channel);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    loop {
        let mut all = true;
        for service in ["", SERVICE_NAME] {
            let status = health
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .expect("health check")
                .into_inner()
                .status;
            all &= status == ServingStatus::Serving as i32;
        }
        if all {
            return;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "server never became SERVING"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// [`wait_serving_on`] a new channel to `addr`.
pub async fn wait_serving(addr: SocketAddr) {
    wait_serving_on(channel(addr).await).await
}

/// An observation with a deterministic 32x32 pattern for every camera (varied by
/// `k`), a fixed state and `instruction`.
pub fn observation_with(info: &pb::ModelInfo, k: usize, instruction: &str) -> pb::Observation {
    let side = 32u32;
    pb::Observation {
        images: info
            .cameras
            .iter()
            .enumerate()
            .map(|(c, camera)| pb::Image {
                camera: camera.clone(),
                height: side,
                width: side,
                pixels: Some(pb::image::Pixels::Rgb8(
                    (0..side * side * 3)
                        .map(|i| ((i as usize * 7 + c * 31 + k * 13) % 256) as u8)
                        .collect(),
                )),
            })
            .collect(),
        state: (0..info.state_dim).map(|i| 0.1 * i as f32 - 0.3).collect(),
        instruction: instruction.into(),
        token_ids: vec![],
    }
}

/// [`observation_with`] pattern 0 and "pick up the red cube".
pub fn observation(info: &pb::ModelInfo) -> pb::Observation {
    observation_with(info, 0, "pick up the red cube")
}

/// `vla-attc serve` as a child process, killed when dropped, with the addresses it logged.
pub struct ServeProcess {
    pub child: std::process::Child,
    addrs: std::collections::HashMap<&'static str, SocketAddr>,
}

impl ServeProcess {
    /// Starts `bin serve ARGS` and waits (at most 120 s) until it has logged `listening on
    /// ADDR` for each of `ports` (`"grpc"`, `"openpi"`, `"metrics"`); the rest of its log
    /// keeps being drained on a thread, so the server never blocks on a full pipe.
    pub fn spawn(bin: &str, args: &[&str], ports: &[&'static str]) -> ServeProcess {
        use std::io::{BufRead, BufReader};
        use std::process::{Command, Stdio};
        let mut child = Command::new(bin)
            .arg("serve")
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn vla-attc serve");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let Some(rest) = line.split("listening on ").nth(1) else {
                    continue;
                };
                let port = if line.contains("openpi") {
                    "openpi"
                } else if line.contains("metrics") {
                    "metrics"
                } else {
                    "grpc"
                };
                if let Some(addr) = rest.split_whitespace().next().and_then(|a| a.parse().ok()) {
                    let _ = tx.send((port, addr));
                }
            }
        });
        let mut addrs = std::collections::HashMap::new();
        while !ports.iter().all(|p| addrs.contains_key(p)) {
            let (port, addr) = rx
                .recv_timeout(Duration::from_secs(120))
                .unwrap_or_else(|_| panic!("serve logged `listening on ADDR` for {ports:?}"));
            addrs.insert(port, addr);
        }
        ServeProcess { child, addrs }
    }

    /// The address `port` listens on.
    pub fn addr(&self, port: &str) -> SocketAddr {
        self.addrs[port]
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
