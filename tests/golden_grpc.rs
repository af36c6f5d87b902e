//! Parity over gRPC: the LeRobot fixture `tests/fixtures/lerobot/tiny_pi0` served in-process
//! must reproduce lerobot's own actions (`golden_io.safetensors`) from batch row 0's
//! inputs, sent as a client would (uint8 HWC images, raw state, the task string,
//! explicit noise).

use std::path::{Path, PathBuf};
use std::time::Duration;

use safetensors::SafeTensors;
use tokio::net::TcpListener;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

use vla_attc::api::server::SERVICE_NAME;
use vla_attc::cli::serve::{self as server, ServerConfig};
use vla_attc::model::{LoadOptions, Policy};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

const TOL: f32 = 1e-4;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/tiny_pi0")
}

struct Golden {
    bytes: Vec<u8>,
}

impl Golden {
    fn load(dir: &Path) -> Self {
        Golden {
            bytes: std::fs::read(dir.join("golden_io.safetensors")).expect("golden_io.safetensors"),
        }
    }

    /// Tensor `key` as f32 with its shape.
    fn f32(&self, key: &str) -> (Vec<usize>, Vec<f32>) {
        let st = SafeTensors::deserialize(&self.bytes).expect("safetensors");
        let t = st.tensor(key).unwrap_or_else(|e| panic!("{key}: {e}"));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{key}");
        let values = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (t.shape().to_vec(), values)
    }

    /// Row 0 of a `[B, ...]` tensor.
    fn row0(&self, key: &str) -> (Vec<usize>, Vec<f32>) {
        let (shape, values) = self.f32(key);
        let per_row: usize = shape[1..].iter().product();
        (shape[1..].to_vec(), values[..per_row].to_vec())
    }
}

/// NCHW float [3, H, W] in [0, 1] (uint8-exact) -> HWC rgb8 bytes.
fn to_rgb8(shape: &[usize], chw: &[f32]) -> (u32, u32, Vec<u8>) {
    let (c, h, w) = (shape[0], shape[1], shape[2]);
    assert_eq!(c, 3);
    let mut out = vec![0u8; h * w * 3];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..3 {
                let v = chw[ch * h * w + y * w + x];
                out[(y * w + x) * 3 + ch] = (v * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    (h as u32, w as u32, out)
}

fn observation(dir: &Path, golden: &Golden) -> pb::Observation {
    let meta: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("golden_meta.json")).expect("golden_meta.json"),
    )
    .expect("meta json");
    let task = meta["tasks"][0].as_str().expect("tasks[0]").to_owned();
    let present = meta["cameras"]["present"]
        .as_array()
        .expect("cameras.present");
    let images = present
        .iter()
        .map(|key| {
            let key = key.as_str().expect("camera key");
            let (shape, chw) = golden.row0(&format!("in.{key}"));
            let (height, width, rgb8) = to_rgb8(&shape, &chw);
            pb::Image {
                camera: key.trim_start_matches("observation.images.").to_owned(),
                height,
                width,
                pixels: Some(pb::image::Pixels::Rgb8(rgb8)),
            }
        })
        .collect();
    let (_, state) = golden.row0("in.state_raw");
    pb::Observation {
        images,
        state,
        instruction: task,
        token_ids: vec![],
    }
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let (i, err) = got
        .iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .enumerate()
        .fold(
            (0, 0.0f32),
            |acc, (i, e)| if e > acc.1 { (i, e) } else { acc },
        );
    assert!(
        err <= TOL,
        "{what}: max abs error {err} at {i} (got {}, want {})",
        got[i],
        want[i]
    );
}

/// `x * std + mean` per action dim (PI0 MEAN_STD unnormalization).
fn unnormalize(dir: &Path, norm: &[f32], dim: usize) -> Vec<f32> {
    let bytes =
        std::fs::read(dir.join("policy_postprocessor_step_0_unnormalizer_processor.safetensors"))
            .expect("stats");
    let st = SafeTensors::deserialize(&bytes).expect("stats safetensors");
    let vec = |k: &str| -> Vec<f32> {
        st.tensor(k)
            .unwrap_or_else(|e| panic!("{k}: {e}"))
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let (mean, std) = (vec("action.mean"), vec("action.std"));
    norm.iter()
        .enumerate()
        .map(|(i, x)| x * std[i % dim] + mean[i % dim])
        .collect()
}

async fn serving_client(addr: std::net::SocketAddr) -> PolicyServiceClient<Channel> {
    let channel = Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    let mut health = HealthClient::new(channel.clone());
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    loop {
        let status = health
            .check(HealthCheckRequest {
                service: SERVICE_NAME.into(),
            })
            .await
            .expect("health")
            .into_inner()
            .status;
        if status == ServingStatus::Serving as i32 {
            break;
        }
        assert!(tokio::time::Instant::now() < deadline, "never SERVING");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    PolicyServiceClient::new(channel)
}

#[tokio::test]
async fn lerobot_fixture_actions_over_grpc() {
    let dir = fixture();
    let golden = Golden::load(&dir);
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let load_dir = dir.clone();
    let handle = server::start(listener, ServerConfig::default(), move || {
        Policy::load(&load_dir, &LoadOptions::default())
    })
    .await
    .expect("server");
    let mut c = serving_client(handle.local_addr()).await;
    let info = c
        .get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner();
    assert_eq!(info.model_type, "pi0");
    assert_eq!(info.cameras, vec!["base_0_rgb", "left_wrist_0_rgb"]);
    let (h, ad, pd) = (info.horizon, info.action_dim, info.max_action_dim);

    let obs = observation(&dir, &golden);
    let p = c
        .prefill(pb::PrefillRequest {
            observation: Some(obs.clone()),
        })
        .await
        .expect("Prefill")
        .into_inner();

    // Row 0 with its own noise: lerobot's `out.actions`.
    let (_, noise) = golden.row0("in.noise");
    let (_, want) = golden.row0("out.actions");
    let s = c
        .sample(pb::SampleRequest {
            context_id: p.context_id.clone(),
            num_samples: 1,
            num_steps: 0,
            seed: None,
            noise: Some(pb::Noise {
                count: 1,
                horizon: h,
                dim: pd,
                values: noise.clone(),
            }),
            rtc: None,
        })
        .await
        .expect("Sample")
        .into_inner();
    assert_eq!(s.chunks.len(), 1);
    assert_eq!((s.chunks[0].horizon, s.chunks[0].action_dim), (h, ad));
    assert_close("Sample out.actions[0]", &s.chunks[0].values, &want);

    // The same through Act (mode NEVER).
    let a = c
        .act(pb::ActRequest {
            keep_context: false,
            observation: Some(obs),
            clutch: Some(pb::Clutch {
                mode: pb::ClutchMode::Never as i32,
                ..Default::default()
            }),
            seed: None,
            noise: Some(pb::Noise {
                count: 1,
                horizon: h,
                dim: pd,
                values: noise,
            }),
            sequence: 1,
            rtc: None,
        })
        .await
        .expect("Act")
        .into_inner();
    assert_close("Act out.actions[0]", &a.chunk.expect("chunk").values, &want);

    // Shared prefix, four draws in one batch: lerobot's `ttc.actions_norm`, unnormalized.
    let (noise_shape, ttc_noise) = golden.f32("ttc.noise");
    let (_, ttc_norm) = golden.f32("ttc.actions_norm");
    let n = noise_shape[0] as u32;
    let s = c
        .sample(pb::SampleRequest {
            context_id: p.context_id,
            num_samples: n,
            num_steps: 0,
            seed: None,
            noise: Some(pb::Noise {
                count: n,
                horizon: h,
                dim: pd,
                values: ttc_noise,
            }),
            rtc: None,
        })
        .await
        .expect("Sample ttc")
        .into_inner();
    let got: Vec<f32> = s
        .chunks
        .iter()
        .flat_map(|c| c.values.iter().copied())
        .collect();
    assert_close(
        "Sample ttc.actions",
        &got,
        &unnormalize(&dir, &ttc_norm, ad as usize),
    );

    handle.shutdown().await.expect("shutdown");
}
