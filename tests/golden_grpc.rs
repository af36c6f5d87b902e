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

fn fixture_of(kind: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(kind)
}

struct Golden {
    bytes: Vec<u8>,
}

impl Golden {
    fn load(dir: &Path) -> Self {
        Self::load_file(dir, "golden_io.safetensors")
    }

    fn load_file(dir: &Path, name: &str) -> Self {
        Golden {
            bytes: std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}")),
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
        self.row(key, 0)
    }

    /// Row `b` of a `[B, ...]` tensor.
    fn row(&self, key: &str, b: usize) -> (Vec<usize>, Vec<f32>) {
        let (shape, values) = self.f32(key);
        let per_row: usize = shape[1..].iter().product();
        (
            shape[1..].to_vec(),
            values[b * per_row..(b + 1) * per_row].to_vec(),
        )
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
    observation_row(dir, golden, 0)
}

/// Row `b` of the golden batch as a client sends it.
fn observation_row(dir: &Path, golden: &Golden, b: usize) -> pb::Observation {
    let meta: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("golden_meta.json")).expect("golden_meta.json"),
    )
    .expect("meta json");
    let task = meta["tasks"][b].as_str().expect("tasks[b]").to_owned();
    let present = meta["cameras"]["present"]
        .as_array()
        .expect("cameras.present");
    let images = present
        .iter()
        .map(|key| {
            let key = key.as_str().expect("camera key");
            let (shape, chw) = golden.row(&format!("in.{key}"), b);
            let (height, width, rgb8) = to_rgb8(&shape, &chw);
            pb::Image {
                camera: key.trim_start_matches("observation.images.").to_owned(),
                height,
                width,
                pixels: Some(pb::image::Pixels::Rgb8(rgb8)),
            }
        })
        .collect();
    let (_, state) = golden.row("in.state_raw", b);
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

/// LeRobot's action unnormalization per action dim, from the checkpoint's stats file:
/// MEAN_STD `x * std + mean` (PI0), QUANTILES `(x + 1) / 2 * (q99 - q01) + q01` (PI0.5).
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
    if st.names().contains(&"action.q01") {
        let (lo, hi) = (vec("action.q01"), vec("action.q99"));
        return norm
            .iter()
            .enumerate()
            .map(|(i, x)| (x + 1.0) / 2.0 * (hi[i % dim] - lo[i % dim]) + lo[i % dim])
            .collect();
    }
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
    fixture_actions_over_grpc("tiny_pi0", "pi0", &["base_0_rgb", "left_wrist_0_rgb"]).await;
}

// SmolVLA through the same front end and contract: cameras of other sizes than the model's
// (120x160 and 160x120, resized and padded left/top by the server), the state in the prefix.
#[tokio::test]
async fn smolvla_fixture_actions_over_grpc() {
    fixture_actions_over_grpc("tiny_smolvla", "smolvla", &["camera1", "camera2"]).await;
}

async fn fixture_actions_over_grpc(kind: &str, model_type: &str, cameras: &[&str]) {
    let dir = fixture_of(kind);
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
    assert_eq!(info.model_type, model_type);
    assert_eq!(info.cameras, cameras);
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

    // Bad input is named by the request field and the family's own terms (its cameras,
    // its state size).
    let mut bad = obs.clone();
    bad.images[0].camera = "no_such_camera".into();
    let e = c
        .act(pb::ActRequest {
            observation: Some(bad),
            ..Default::default()
        })
        .await
        .expect_err("unknown camera");
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("observation.images[0].camera") && e.message().contains(cameras[0]),
        "{}",
        e.message()
    );
    let mut bad = obs.clone();
    bad.state.push(0.0);
    let e = c
        .act(pb::ActRequest {
            observation: Some(bad),
            ..Default::default()
        })
        .await
        .expect_err("state too long");
    assert!(
        e.message().contains("observation.state")
            && e.message()
                .contains(&format!("state_dim = {} values", obs.state.len())),
        "{}",
        e.message()
    );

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

/// Real-time chunking over gRPC: every case of both fixtures' `rtc_golden` (LeRobot 0.6.1's
/// RTC), both batch rows, through Prefill + Sample with explicit noise and `rtc` (the
/// left-over sent in robot units); the chunks equal LeRobot's, unnormalized, within 1e-4.
#[tokio::test]
async fn rtc_goldens_over_grpc() {
    for kind in ["tiny_pi0", "tiny_pi05", "tiny_smolvla"] {
        let dir = fixture_of(kind);
        let golden = Golden::load(&dir);
        let rtc = Golden::load_file(&dir, "rtc_golden.safetensors");
        let doc: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("rtc_golden.json")).unwrap()).unwrap();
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
            .unwrap()
            .into_inner();
        let (h, ad, pd) = (info.horizon, info.action_dim, info.max_action_dim);
        let rows = golden.f32("in.noise").0[0];
        for b in 0..rows {
            let p = c
                .prefill(pb::PrefillRequest {
                    observation: Some(observation_row(&dir, &golden, b)),
                })
                .await
                .expect("Prefill")
                .into_inner();
            for case in doc["cases"].as_array().unwrap() {
                let i = case["case"].as_u64().unwrap();
                let int = |k: &str| case[k].as_u64().unwrap() as u32;
                let schedule = match case["schedule"].as_str().unwrap() {
                    "LINEAR" => pb::RtcSchedule::Linear,
                    "ZEROS" => pb::RtcSchedule::Zeros,
                    "ONES" => pb::RtcSchedule::Ones,
                    "EXP" => pb::RtcSchedule::Exp,
                    other => panic!("schedule {other}"),
                };
                let (_, noise) = rtc.row(&format!("case{i}.noise"), b);
                let (prev_shape, prev) = rtc.row(&format!("case{i}.prev"), b);
                let (_, want) = rtc.row(&format!("case{i}.actions_norm"), b);
                let s = c
                    .sample(pb::SampleRequest {
                        context_id: p.context_id.clone(),
                        num_samples: 1,
                        num_steps: int("num_steps"),
                        seed: None,
                        noise: Some(pb::Noise {
                            count: 1,
                            horizon: h,
                            dim: pd,
                            values: noise,
                        }),
                        rtc: Some(pb::Rtc {
                            prev_chunk: Some(pb::Chunk {
                                horizon: prev_shape[0] as u32,
                                action_dim: ad,
                                values: unnormalize(&dir, &prev, ad as usize),
                            }),
                            inference_delay: Some(int("inference_delay")),
                            execution_horizon: int("execution_horizon"),
                            schedule: schedule as i32,
                            max_guidance_weight: Some(
                                case["max_guidance_weight"].as_f64().unwrap() as f32,
                            ),
                            executed_steps: 0,
                            control_period_s: 0.0,
                        }),
                    })
                    .await
                    .unwrap_or_else(|e| panic!("{kind} case {i} row {b}: {e}"))
                    .into_inner();
                assert_close(
                    &format!("{kind} RTC case {i} row {b}"),
                    &s.chunks[0].values,
                    &unnormalize(&dir, &want, ad as usize),
                );
                let r = s.rtc.expect("an rtc report");
                assert!(r.guided && r.reason.is_empty());
                assert_eq!(r.inference_delay, int("inference_delay"));
                assert_eq!(r.left_over, prev_shape[0] as u32);
                assert_eq!(
                    r.execution_horizon,
                    int("execution_horizon").min(prev_shape[0] as u32)
                );
            }
        }
        handle.shutdown().await.expect("shutdown");
    }
}
