//! The gRPC API end to end: an in-process server on `127.0.0.1:0` serving a `make-tiny`
//! checkpoint, reached with real tonic clients (health, policy service).

use std::net::SocketAddr;
use std::sync::OnceLock;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

use vla_attc::api::server::{GrpcLimits, SERVICE_NAME};
use vla_attc::cli::serve::{self as server, ServerConfig};
use vla_attc::engine::error::EngineError;
use vla_attc::engine::{
    ActRequest, Caller, ClutchMode, ClutchOptions, DemoCalibration, Engine, EngineConfig,
    IterationHook, NoiseSpec, PlainNames, PrefillOutput, PrefillRequest, SampleOutput,
    SampleRequest,
};
use vla_attc::model::{LoadOptions, Pixels, Policy, RawImage, RawObservation};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::serve::{channel, observation, tiny_checkpoint, wait_serving};

const CAMERA_PREFIX: &str = "observation.images.";

/// One server for the whole test binary, on its own runtime thread.
struct Shared {
    addr: SocketAddr,
    dir: std::path::PathBuf,
}

fn shared() -> &'static Shared {
    static SHARED: OnceLock<Shared> = OnceLock::new();
    SHARED.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .expect("runtime");
            rt.block_on(async move {
                let dir = tiny_checkpoint();
                let path = dir.path().to_path_buf();
                let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
                let load_path = path.clone();
                let handle = server::start(listener, ServerConfig::default(), move || {
                    Policy::load(&load_path, &LoadOptions::default())
                })
                .await
                .expect("server start");
                tx.send((handle.local_addr(), path)).expect("send addr");
                let result = handle.wait().await;
                drop(dir);
                panic!("the shared test server stopped: {result:?}");
            });
        });
        let (addr, dir) = rx.recv().expect("server address");
        Shared { addr, dir }
    })
}

async fn client() -> PolicyServiceClient<Channel> {
    let addr = shared().addr;
    wait_serving(addr).await;
    PolicyServiceClient::new(channel(addr).await)
}

async fn info(c: &mut PolicyServiceClient<Channel>) -> pb::ModelInfo {
    c.get_info(pb::GetInfoRequest {})
        .await
        .expect("GetInfo")
        .into_inner()
}

fn sample_req(id: &str, n: u32, seed: Option<u64>) -> pb::SampleRequest {
    pb::SampleRequest {
        context_id: id.into(),
        num_samples: n,
        num_steps: 0,
        seed,
        noise: None,
        rtc: None,
    }
}

fn act_req(obs: pb::Observation, seed: Option<u64>) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(obs),
        clutch: Some(pb::Clutch {
            mode: pb::ClutchMode::Never as i32,
            ..Default::default()
        }),
        seed,
        noise: None,
        sequence: 42,
        keep_context: false,
        rtc: None,
    }
}

async fn prefill(
    c: &mut PolicyServiceClient<Channel>,
    obs: pb::Observation,
) -> pb::PrefillResponse {
    c.prefill(pb::PrefillRequest {
        observation: Some(obs),
    })
    .await
    .expect("Prefill")
    .into_inner()
}

#[tokio::test]
async fn get_info_reports_the_checkpoint() {
    let mut c = client().await;
    let i = info(&mut c).await;
    // The make-tiny checkpoint: exactly what it wrote, and the default limits.
    assert_eq!(i.model_type, "pi0");
    assert_eq!(i.cameras, ["base_0_rgb", "left_wrist_0_rgb"]);
    assert!(i.cameras.iter().all(|c| !c.starts_with(CAMERA_PREFIX)));
    assert_eq!((i.state_dim, i.action_dim, i.max_action_dim), (8, 7, 32));
    assert_eq!((i.horizon, i.default_steps, i.image_size), (50, 10, 224));
    assert!(!i.critic_loaded && !i.calibration_loaded);
    assert_eq!(i.max_message_bytes, 16 << 20);
    assert_eq!(i.context_ttl_ms, 30_000);
    assert_eq!(
        (i.max_candidates, i.max_samples, i.max_steps, i.max_pairs),
        (64, 64, 100, 256)
    );
    assert_eq!((i.max_image_side, i.max_instruction_bytes), (4096, 4096));
    assert_eq!(i.max_decoded_pixels, 1 << 23);
    let clutch = i.default_clutch.expect("default clutch");
    // No calibration and no default threshold: the default clutch is NEVER.
    assert_eq!(clutch.mode, pb::ClutchMode::Never as i32);
    assert_eq!((clutch.num_candidates, clutch.num_steps), (16, 10));
    assert_eq!(clutch.selector, pb::Selector::Medoid as i32);
}

#[tokio::test]
async fn prefill_sample_release() {
    let mut c = client().await;
    let i = info(&mut c).await;
    let p = prefill(&mut c, observation(&i)).await;
    assert_eq!(p.context_id.len(), 32);
    assert!(p.prefix_tokens > 0);
    assert_eq!(p.expires_in_ms, 30_000);
    assert!(p.timing.expect("timing").prefill_us > 0);

    let n = 3;
    let s = c
        .sample(sample_req(&p.context_id, n, Some(7)))
        .await
        .expect("Sample")
        .into_inner();
    assert_eq!(s.chunks.len(), n as usize);
    for chunk in &s.chunks {
        assert_eq!(chunk.horizon, i.horizon);
        assert_eq!(chunk.action_dim, i.action_dim);
        assert_eq!(chunk.values.len(), (i.horizon * i.action_dim) as usize);
        assert!(chunk.values.iter().all(|v| v.is_finite()));
    }
    assert!(s.uncertainty.is_finite() && s.uncertainty >= 0.0);
    assert!(
        s.uncertainty > 0.0,
        "two different noises gave identical chunks"
    );
    let t = s.timing.expect("timing");
    assert!(t.sample_us > 0 && t.total_us >= t.sample_us);

    // Same seed, same chunks; another seed, other chunks.
    let again = c
        .sample(sample_req(&p.context_id, n, Some(7)))
        .await
        .expect("Sample")
        .into_inner();
    assert_eq!(again.chunks, s.chunks);
    assert_eq!(again.uncertainty, s.uncertainty);
    let other = c
        .sample(sample_req(&p.context_id, n, Some(8)))
        .await
        .expect("Sample")
        .into_inner();
    assert_ne!(other.chunks[0].values, s.chunks[0].values);

    // The first chunk of a seeded draw does not depend on how many follow.
    let one = c
        .sample(sample_req(&p.context_id, 1, Some(7)))
        .await
        .expect("Sample")
        .into_inner();
    assert_eq!(one.uncertainty, 0.0);
    assert_eq!(one.chunks.len(), 1);
    for (a, b) in one.chunks[0].values.iter().zip(&s.chunks[0].values) {
        assert!((a - b).abs() <= 1e-5, "batched vs single: {a} vs {b}");
    }

    c.release(pb::ReleaseRequest {
        context_id: p.context_id.clone(),
    })
    .await
    .expect("Release");
    let err = c
        .sample(sample_req(&p.context_id, 1, Some(7)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound, "{err:?}");
    assert!(err.message().contains("context_id"), "{}", err.message());
    let err = c
        .release(pb::ReleaseRequest {
            context_id: p.context_id,
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
}

#[tokio::test]
async fn sample_with_explicit_noise_is_reproducible() {
    let mut c = client().await;
    let i = info(&mut c).await;
    let p = prefill(&mut c, observation(&i)).await;
    let len = (2 * i.horizon * i.max_action_dim) as usize;
    let noise = pb::Noise {
        count: 2,
        horizon: i.horizon,
        dim: i.max_action_dim,
        values: (0..len)
            .map(|k| ((k * 37 % 101) as f32 / 50.0) - 1.0)
            .collect(),
    };
    let req = || pb::SampleRequest {
        context_id: p.context_id.clone(),
        num_samples: 2,
        num_steps: 5,
        seed: Some(1),
        noise: Some(noise.clone()),
        rtc: None,
    };
    let a = c.sample(req()).await.expect("Sample").into_inner();
    let b = c.sample(req()).await.expect("Sample").into_inner();
    assert_eq!(a.chunks, b.chunks);

    let mut bad = req();
    bad.noise.as_mut().expect("noise").count = 1;
    let err = c.sample(bad).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("noise.count:"),
        "{}",
        err.message()
    );
}

#[tokio::test]
async fn act_never_is_one_deterministic_chunk() {
    let mut c = client().await;
    let i = info(&mut c).await;
    let a = c
        .act(act_req(observation(&i), Some(11)))
        .await
        .expect("Act")
        .into_inner();
    assert_eq!(a.sequence, 42);
    let chunk = a.chunk.clone().expect("chunk");
    assert_eq!(chunk.horizon, i.horizon);
    assert_eq!(chunk.action_dim, i.action_dim);
    assert_eq!(chunk.values.len(), (i.horizon * i.action_dim) as usize);
    let d = a.deliberation.expect("deliberation");
    assert!(!d.triggered);
    assert_eq!(d.candidates, 1);
    let t = a.timing.expect("timing");
    assert!(t.prefill_us > 0 && t.sample_us > 0 && t.total_us >= t.prefill_us + t.sample_us);

    let b = c
        .act(act_req(observation(&i), Some(11)))
        .await
        .expect("Act")
        .into_inner();
    assert_eq!(b.chunk, a.chunk);
    let other = c
        .act(act_req(observation(&i), Some(12)))
        .await
        .expect("Act")
        .into_inner();
    assert_ne!(other.chunk, a.chunk);

    // Act NEVER == Prefill + Sample of one chunk with the same seed.
    let p = prefill(&mut c, observation(&i)).await;
    let mut s = sample_req(&p.context_id, 1, Some(11));
    s.num_steps = 0;
    let s = c.sample(s).await.expect("Sample").into_inner();
    assert_eq!(Some(&s.chunks[0]), a.chunk.as_ref());
}

fn clutch_req(
    obs: pb::Observation,
    seed: Option<u64>,
    mode: pb::ClutchMode,
    clutch: pb::Clutch,
) -> pb::ActRequest {
    let mut req = act_req(obs, seed);
    req.clutch = Some(pb::Clutch {
        mode: mode as i32,
        ..clutch
    });
    req
}

#[tokio::test]
async fn act_auto_threshold_decides_deliberation() {
    let mut c = client().await;
    let i = info(&mut c).await;
    assert!(!i.calibration_loaded);
    let n = 5u32;
    // Threshold 0: U > 0, so AUTO deliberates over N candidates and picks the medoid.
    let hot = c
        .act(clutch_req(
            observation(&i),
            Some(21),
            pb::ClutchMode::Auto,
            pb::Clutch {
                threshold: Some(0.0),
                num_candidates: n,
                ..Default::default()
            },
        ))
        .await
        .expect("Act AUTO tau=0")
        .into_inner();
    let d = hot.deliberation.expect("deliberation");
    assert!(d.uncertainty > 0.0, "{d:?}");
    assert!(d.triggered, "{d:?}");
    assert_eq!(d.threshold, 0.0);
    assert_eq!(d.candidates, n);
    assert!(d.winner < n);
    assert_eq!((d.rounds, d.comparisons), (0, 0));
    assert_eq!(d.selector, pb::Selector::Medoid as i32);
    let t = hot.timing.expect("timing");
    assert!(t.prefill_us > 0 && t.sample_us > 0 && t.critic_us == 0);

    // A huge threshold: never triggers, returns chunk 0 with the same U.
    let cold = c
        .act(clutch_req(
            observation(&i),
            Some(21),
            pb::ClutchMode::Auto,
            pb::Clutch {
                threshold: Some(1e30),
                num_candidates: n,
                ..Default::default()
            },
        ))
        .await
        .expect("Act AUTO tau=huge")
        .into_inner();
    let dc = cold.deliberation.expect("deliberation");
    assert!(!dc.triggered, "{dc:?}");
    assert_eq!(dc.uncertainty, d.uncertainty);
    assert_eq!(dc.threshold, 1e30);
    assert_eq!((dc.candidates, dc.winner), (1, 0));

    // AUTO's first chunk is what NEVER gives for the same seed.
    let never = c
        .act(act_req(observation(&i), Some(21)))
        .await
        .expect("Act NEVER")
        .into_inner();
    assert_eq!(never.chunk, cold.chunk);

    // And the winner of the deliberation is candidate `winner` of a plain Sample of N.
    let p = prefill(&mut c, observation(&i)).await;
    let s = c
        .sample(sample_req(&p.context_id, n, Some(21)))
        .await
        .expect("Sample")
        .into_inner();
    assert_eq!(Some(&s.chunks[d.winner as usize]), hot.chunk.as_ref());
    assert_eq!(s.uncertainty, d.uncertainty);
}

#[tokio::test]
async fn act_always_deliberates_over_n_candidates() {
    let mut c = client().await;
    let i = info(&mut c).await;
    for (n, selector) in [(0u32, pb::Selector::Default), (3, pb::Selector::Medoid)] {
        let a = c
            .act(clutch_req(
                observation(&i),
                Some(5),
                pb::ClutchMode::Always,
                pb::Clutch {
                    num_candidates: n,
                    selector: selector as i32,
                    ..Default::default()
                },
            ))
            .await
            .expect("Act ALWAYS")
            .into_inner();
        let d = a.deliberation.expect("deliberation");
        let want = if n == 0 { 16 } else { n };
        assert!(d.triggered);
        assert_eq!(d.candidates, want);
        assert!(d.winner < want);
        assert_eq!(d.threshold, 0.0);
        assert_eq!(d.selector, pb::Selector::Medoid as i32);
        assert_eq!(
            a.chunk.expect("chunk").values.len(),
            (i.horizon * i.action_dim) as usize
        );
    }
    // Explicit noise must cover the N candidates.
    let row = (i.horizon * i.max_action_dim) as usize;
    let noise = |count: u32| pb::Noise {
        count,
        horizon: i.horizon,
        dim: i.max_action_dim,
        values: (0..count as usize * row)
            .map(|k| ((k % 17) as f32 - 8.0) / 8.0)
            .collect(),
    };
    let mut req = clutch_req(
        observation(&i),
        None,
        pb::ClutchMode::Always,
        pb::Clutch {
            num_candidates: 3,
            ..Default::default()
        },
    );
    req.noise = Some(noise(3));
    let d = c
        .act(req.clone())
        .await
        .expect("Act ALWAYS explicit noise")
        .into_inner()
        .deliberation
        .expect("deliberation");
    assert_eq!(d.candidates, 3);
    req.noise = Some(noise(2));
    let err = c.act(req).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
}

#[tokio::test]
async fn act_clutch_preconditions_and_limits() {
    let mut c = client().await;
    let i = info(&mut c).await;
    // A percentile needs a calibration; so does AUTO with no threshold at all.
    for clutch in [
        pb::Clutch {
            percentile: Some(80.0),
            ..Default::default()
        },
        pb::Clutch::default(),
    ] {
        let err = c
            .act(clutch_req(
                observation(&i),
                Some(1),
                pb::ClutchMode::Auto,
                clutch,
            ))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
        assert!(err.message().contains("--calibration"), "{}", err.message());
    }
    let err = c
        .act(clutch_req(
            observation(&i),
            Some(1),
            pb::ClutchMode::Always,
            pb::Clutch {
                selector: pb::Selector::Critic as i32,
                ..Default::default()
            },
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert!(err.message().contains("--critic"), "{}", err.message());
    for n in [1u32, 65] {
        let err = c
            .act(clutch_req(
                observation(&i),
                Some(1),
                pb::ClutchMode::Always,
                pb::Clutch {
                    num_candidates: n,
                    ..Default::default()
                },
            ))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert!(err.message().contains("clutch.num_candidates"));
    }
}

/// Without a critic, Compare is FAILED_PRECONDITION (checked before the context, so even a
/// valid context gets it).
#[tokio::test]
async fn compare_needs_a_critic() {
    let mut c = client().await;
    let i = info(&mut c).await;
    let p = prefill(&mut c, observation(&i)).await;
    let s = c
        .sample(sample_req(&p.context_id, 2, Some(1)))
        .await
        .expect("Sample")
        .into_inner();
    for id in [p.context_id.as_str(), "00000000000000000000000000000000"] {
        let err = c
            .compare(pb::CompareRequest {
                context_id: id.into(),
                pairs: vec![pb::ChunkPair {
                    a: Some(s.chunks[0].clone()),
                    b: Some(s.chunks[1].clone()),
                }],
                symmetric: false,
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
        assert!(err.message().contains("--critic"), "{}", err.message());
    }
}

/// The demo calibration: computed at start, reported by the engine, and used by AUTO's
/// default percentile (and a request percentile).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_calibration_serves_auto_defaults() {
    let dir = shared().dir.clone();
    let config = EngineConfig {
        demo_calibration: Some(DemoCalibration {
            observations: 4,
            seed: 3,
        }),
        ..EngineConfig::default()
    };
    let engine = Engine::start(config, move || Policy::load(&dir, &LoadOptions::default()))
        .await
        .expect("engine");
    assert!(engine.info().calibration_loaded);
    assert_eq!(engine.info().default_clutch.percentile, Some(80.0));
    let cal = engine.calibration().expect("calibration").clone();
    assert_eq!(cal.num_observations, 4);
    let tau = cal.threshold_at(80.0);
    let mut opts = ClutchOptions {
        num_candidates: 3,
        ..ClutchOptions::mode(ClutchMode::Auto)
    };
    let caller = Caller::default();
    let act = |opts: ClutchOptions| {
        let req = ActRequest::new(
            engine_observation(&engine),
            opts,
            NoiseSpec::Seed(9),
            false,
            &engine,
            &PlainNames,
        )
        .expect("valid");
        engine.act(req, &caller)
    };
    let out = act(opts).await.expect("AUTO with the default percentile");
    assert_eq!(out.deliberation.threshold, tau);
    assert_eq!(
        out.deliberation.triggered,
        out.deliberation.uncertainty > tau
    );
    opts.percentile = Some(0.0);
    let out = act(opts).await.expect("AUTO with a request percentile");
    assert_eq!(out.deliberation.threshold, cal.threshold_at(0.0));
}

#[tokio::test]
async fn bad_input_is_invalid_argument_naming_the_field() {
    let mut c = client().await;
    let i = info(&mut c).await;

    let mut obs = observation(&i);
    obs.images[0].camera = "no_such_camera".into();
    let err = c
        .prefill(pb::PrefillRequest {
            observation: Some(obs),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("observation.images[0].camera:"),
        "{}",
        err.message()
    );
    assert!(
        err.message().contains("no_such_camera"),
        "{}",
        err.message()
    );

    let mut obs = observation(&i);
    obs.state.push(1.0);
    let err = c.act(act_req(obs, None)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("observation.state:"),
        "{}",
        err.message()
    );

    let mut obs = observation(&i);
    obs.images.clear();
    let err = c.act(act_req(obs, None)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("observation.images:"),
        "{}",
        err.message()
    );

    let p = prefill(&mut c, observation(&i)).await;
    for (n, steps, field) in [
        (0, 0, "num_samples"),
        (65, 0, "num_samples"),
        (1, 101, "num_steps"),
    ] {
        let mut req = sample_req(&p.context_id, n, None);
        req.num_steps = steps;
        let err = c.sample(req).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(
            err.message().starts_with(&format!("{field}:")),
            "{}",
            err.message()
        );
    }

    // A message over the size limit is refused by the transport, not the model.
    let mut obs = observation(&i);
    obs.images[0].pixels = Some(pb::image::Pixels::Rgb8(vec![0; 17 << 20]));
    let err = c
        .prefill(pb::PrefillRequest {
            observation: Some(obs),
        })
        .await
        .unwrap_err();
    assert_ne!(err.code(), Code::Ok);
    assert_ne!(err.code(), Code::Internal);
}

#[tokio::test]
async fn reflection_lists_the_services() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let addr = shared().addr;
    let mut r = ServerReflectionClient::new(channel(addr).await);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = r
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .expect("reflection")
        .into_inner();
    let resp = stream
        .message()
        .await
        .expect("message")
        .expect("a response");
    let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else {
        panic!("unexpected reflection response {resp:?}");
    };
    let names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.iter().any(|n| n == SERVICE_NAME), "{names:?}");
    assert!(
        names.iter().any(|n| n == "grpc.health.v1.Health"),
        "{names:?}"
    );
}

/// Health is NOT_SERVING (and the API UNAVAILABLE) until the model is loaded and warm.
#[tokio::test]
async fn health_waits_for_the_model() {
    let dir = shared().dir.clone();
    let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let handle = server::start(listener, ServerConfig::default(), move || {
        let _ = release_rx.recv();
        Policy::load(&dir, &LoadOptions::default())
    })
    .await
    .expect("start");
    let addr = handle.local_addr();
    let mut health = HealthClient::new(channel(addr).await);
    for service in ["", SERVICE_NAME] {
        let status = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .expect("health")
            .into_inner()
            .status;
        assert_eq!(
            status,
            ServingStatus::NotServing as i32,
            "service {service:?}"
        );
    }
    let mut c = PolicyServiceClient::new(channel(addr).await);
    let err = c.get_info(pb::GetInfoRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable);

    release_tx.send(()).expect("release the loader");
    wait_serving(addr).await;
    assert!(c.get_info(pb::GetInfoRequest {}).await.is_ok());
    assert!(handle.engine().is_some());

    handle.shutdown().await.expect("clean shutdown");
}

/// An in-process Prefill of the test observation.
async fn engine_prefill(engine: &Engine) -> Result<PrefillOutput, EngineError> {
    let req = PrefillRequest::new(engine_observation(engine), engine.info(), &PlainNames)?;
    engine.prefill(req, &Caller::default()).await
}

/// An in-process Sample of `n` chunks with `steps` Euler steps from `seed`.
async fn engine_sample(
    engine: &Engine,
    ctx: &str,
    n: usize,
    steps: usize,
    seed: u64,
    caller: &Caller,
) -> Result<SampleOutput, EngineError> {
    let req = SampleRequest::new(
        ctx.into(),
        n,
        steps,
        NoiseSpec::Seed(seed),
        engine.info(),
        &PlainNames,
    )?;
    engine.sample(req, caller).await
}

fn engine_observation(engine: &Engine) -> RawObservation {
    let p = &engine.info().policy;
    RawObservation {
        images: vec![RawImage {
            camera: p.cameras[0].clone(),
            pixels: Pixels::Rgb8 {
                height: 8,
                width: 8,
                data: vec![100; 8 * 8 * 3],
            },
        }],
        state: vec![0.0; p.state_dim],
        instruction: "pick up the cube".into(),
        token_ids: vec![],
    }
}

/// A full queue refuses at once; a job whose caller left is skipped, not run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_is_refused_and_abandoned_jobs_are_skipped() {
    let dir = shared().dir.clone();
    let config = EngineConfig {
        queue_capacity: 1,
        ..EngineConfig::default()
    };
    let engine = Engine::start(config, move || Policy::load(&dir, &LoadOptions::default()))
        .await
        .expect("engine");
    let ctx = engine_prefill(&engine).await.expect("prefill").context_id;
    let before = engine.stats().worker;

    // A: a long job that occupies the worker.
    let (e, id) = (engine.clone(), ctx.clone());
    let long =
        tokio::spawn(async move { engine_sample(&e, &id, 8, 20, 1, &Caller::default()).await });
    // Give the worker time to take A off the queue; A itself runs far longer.
    tokio::time::sleep(Duration::from_millis(100)).await;
    while engine.stats().queue_depth > 0 {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(
        !long.is_finished(),
        "job A finished too fast for this test; make it longer"
    );

    // B: queued, polled once (so it is enqueued), then abandoned.
    let anyone = Caller::default();
    {
        let b = engine_sample(&engine, &ctx, 1, 1, 2, &anyone);
        tokio::pin!(b);
        tokio::select! {
            biased;
            r = &mut b => panic!("B finished while A was running: {r:?}"),
            _ = std::future::ready(()) => {}
        }
    }
    assert_eq!(engine.stats().queue_depth, 1);

    // C: the queue (capacity 1) is full.
    let err = engine_sample(&engine, &ctx, 1, 1, 3, &Caller::default())
        .await
        .unwrap_err();
    assert!(matches!(err, EngineError::ResourceExhausted(_)), "{err:?}");

    long.await.expect("join").expect("A");
    // After A, the worker drops B unrun.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while engine.stats().worker.skipped == before.skipped {
        assert!(
            tokio::time::Instant::now() < deadline,
            "B was never skipped"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let after = engine.stats().worker;
    assert_eq!(after.skipped, before.skipped + 1);
    assert_eq!(after.executed, before.executed + 1);
    assert_eq!(after.panicked, 0);
}

/// Contexts expire after the TTL and a context over the memory budget is refused.
#[tokio::test]
async fn contexts_expire_and_respect_the_budget() {
    let dir = shared().dir.clone();
    let config = EngineConfig {
        context_ttl: Duration::from_millis(200),
        ..EngineConfig::default()
    };
    let engine = Engine::start(config, move || Policy::load(&dir, &LoadOptions::default()))
        .await
        .expect("engine");
    let p = engine_prefill(&engine).await.expect("prefill");
    assert_eq!(p.expires_in, Duration::from_millis(200));
    let stats = engine.stats();
    assert_eq!(stats.contexts, 1);
    assert!(stats.context_bytes > 0);
    engine_sample(&engine, &p.context_id, 1, 1, 0, &Caller::default())
        .await
        .expect("sample before the TTL");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let err = engine_sample(&engine, &p.context_id, 1, 1, 0, &Caller::default())
        .await
        .unwrap_err();
    assert!(matches!(err, EngineError::NotFound(_)), "{err:?}");
    assert_eq!(engine.stats().contexts, 0);
    assert_eq!(engine.stats().evictions.expired, 1);

    let dir = shared().dir.clone();
    let config = EngineConfig {
        context_budget_bytes: 1,
        ..EngineConfig::default()
    };
    let engine = Engine::start(config, move || Policy::load(&dir, &LoadOptions::default()))
        .await
        .expect("engine");
    let err = engine_prefill(&engine).await.unwrap_err();
    assert!(matches!(err, EngineError::ResourceExhausted(_)), "{err:?}");
}

/// A server on the shared checkpoint with these gRPC limits and iteration hook.
async fn limited_server(limits: GrpcLimits, hook: Option<IterationHook>) -> server::ServerHandle {
    let dir = shared().dir.clone();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let config = ServerConfig {
        grpc_limits: limits,
        engine: EngineConfig {
            iteration_hook: hook,
            ..EngineConfig::default()
        },
        ..ServerConfig::default()
    };
    let handle = server::start(listener, config, move || {
        Policy::load(&dir, &LoadOptions::default())
    })
    .await
    .expect("start");
    wait_serving(handle.local_addr()).await;
    handle
}

/// Sends the HTTP/2 preface and an empty SETTINGS frame; returns the server's SETTINGS
/// entries `(id, value)`, or `None` when the server closed the connection instead.
async fn h2_settings(stream: &mut tokio::net::TcpStream) -> Option<Vec<(u16, u32)>> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut hello = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
    hello.extend_from_slice(&[0, 0, 0, 4, 0, 0, 0, 0, 0]);
    stream.write_all(&hello).await.ok()?;
    let mut header = [0u8; 9];
    let read = tokio::time::timeout(Duration::from_secs(10), stream.read_exact(&mut header))
        .await
        .expect("the server answers or closes within 10 s");
    read.ok()?;
    assert_eq!(header[3], 4, "the server's first frame is SETTINGS");
    let len = u32::from_be_bytes([0, header[0], header[1], header[2]]) as usize;
    let mut body = vec![0u8; len];
    stream.read_exact(&mut body).await.ok()?;
    Some(
        body.chunks_exact(6)
            .map(|e| {
                (
                    u16::from_be_bytes([e[0], e[1]]),
                    u32::from_be_bytes([e[2], e[3], e[4], e[5]]),
                )
            })
            .collect(),
    )
}

/// HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS (0x3) is advertised, so one connection cannot
/// open thousands of calls; and a connection past `max_connections` is closed at once,
/// its place freed when one closes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_per_connection_and_connections_are_capped() {
    let limits = GrpcLimits {
        max_connections: 2,
        max_concurrent_streams: 3,
        ..GrpcLimits::default()
    };
    let handle = limited_server(limits, None).await;
    let addr = handle.local_addr();
    // A served connection, retried while earlier ones (wait_serving's) still hold places.
    let served = || async move {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        loop {
            let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
            if let Some(settings) = h2_settings(&mut s).await {
                return (s, settings);
            }
            assert!(
                tokio::time::Instant::now() < deadline,
                "no place under the cap was ever freed"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    let (a, settings) = served().await;
    assert!(settings.contains(&(0x3, 3)), "{settings:?}");
    let (b, _) = served().await;
    let mut c = tokio::net::TcpStream::connect(addr).await.expect("connect");
    assert!(
        h2_settings(&mut c).await.is_none(),
        "the third is closed at once"
    );
    // A closed connection's place is taken by the next.
    drop(a);
    let (a, _) = served().await;
    drop((a, b, c));
    handle.shutdown().await.expect("clean shutdown");
}

/// A relay between a client and `server` that can go silent in both directions (a peer
/// that vanished: nothing is answered, nothing is closed). Returns its address, the switch,
/// and a receiver that fires when the server closes its side.
async fn blackhole_relay(
    server: SocketAddr,
) -> (
    SocketAddr,
    std::sync::Arc<std::sync::atomic::AtomicBool>,
    tokio::sync::oneshot::Receiver<()>,
) {
    use std::sync::atomic::{AtomicBool, Ordering};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = listener.local_addr().expect("addr");
    let silent = std::sync::Arc::new(AtomicBool::new(false));
    let (closed_tx, closed) = tokio::sync::oneshot::channel();
    let quiet = std::sync::Arc::clone(&silent);
    tokio::spawn(async move {
        let (client, _) = listener.accept().await.expect("accept");
        let upstream = tokio::net::TcpStream::connect(server)
            .await
            .expect("connect");
        let (mut cr, mut cw) = client.into_split();
        let (mut sr, mut sw) = upstream.into_split();
        let up_quiet = std::sync::Arc::clone(&quiet);
        tokio::spawn(async move {
            let mut buf = vec![0u8; 1 << 16];
            while let Ok(n) = cr.read(&mut buf).await {
                if n == 0 {
                    break;
                }
                if !up_quiet.load(Ordering::SeqCst) && sw.write_all(&buf[..n]).await.is_err() {
                    break;
                }
            }
            // Keep the server side open: a vanished peer sends no FIN.
            std::future::pending::<()>().await;
        });
        let mut buf = vec![0u8; 1 << 16];
        loop {
            match sr.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if !quiet.load(Ordering::SeqCst) && cw.write_all(&buf[..n]).await.is_err() {
                        break;
                    }
                }
            }
        }
        let _ = closed_tx.send(());
        std::future::pending::<()>().await;
    });
    (addr, silent, closed)
}

/// HTTP/2 keepalive: a Control stream whose peer vanished (no answer to PINGs, no FIN) is
/// ended by the server within the keepalive interval + timeout, freeing its session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keepalive_ends_a_dead_peers_control_stream() {
    let limits = GrpcLimits {
        keepalive_interval: Some(Duration::from_millis(500)),
        keepalive_timeout: Duration::from_millis(500),
        ..GrpcLimits::default()
    };
    let handle = limited_server(limits, None).await;
    let (relay, silent, closed) = blackhole_relay(handle.local_addr()).await;
    let mut c = PolicyServiceClient::new(channel(relay).await);
    let info = info(&mut c).await;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(act_req(observation(&info), Some(1)))
        .await
        .expect("send");
    let mut answers = c
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("Control")
        .into_inner();
    answers.message().await.expect("answer").expect("one step");
    // The robot's network goes away: no more bytes either way, no FIN.
    silent.store(true, std::sync::atomic::Ordering::SeqCst);
    tokio::time::timeout(Duration::from_secs(20), closed)
        .await
        .expect("the server closes a dead peer's connection within the keepalive bound")
        .expect("relay");
    drop((tx, answers));
    handle.shutdown().await.expect("clean shutdown");
}

/// A model thread that ends (here: its iterations keep panicking) turns gRPC health
/// NOT_SERVING, and the server stops with an error, so the process exits non-zero and its
/// supervisor restarts it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_model_thread_turns_health_not_serving_and_stops_the_server() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let armed = std::sync::Arc::new(AtomicBool::new(false));
    let fault = std::sync::Arc::clone(&armed);
    let hook = IterationHook(std::sync::Arc::new(move |_| {
        assert!(!fault.load(Ordering::SeqCst), "injected fault");
    }));
    let handle = limited_server(GrpcLimits::default(), Some(hook)).await;
    let addr = handle.local_addr();
    let mut health = HealthClient::new(channel(addr).await);
    let mut watch = health
        .watch(HealthCheckRequest {
            service: SERVICE_NAME.into(),
        })
        .await
        .expect("watch")
        .into_inner();
    let first = watch.message().await.expect("watch").expect("a status");
    assert_eq!(first.status, ServingStatus::Serving as i32);
    armed.store(true, Ordering::SeqCst);
    let mut c = PolicyServiceClient::new(channel(addr).await);
    let info = info(&mut c).await;
    for _ in 0..3 {
        let err = c
            .act(act_req(observation(&info), Some(1)))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::Internal, "{err:?}");
    }
    let next = tokio::time::timeout(Duration::from_secs(30), watch.message())
        .await
        .expect("health changes")
        .expect("watch")
        .expect("a status");
    assert_eq!(next.status, ServingStatus::NotServing as i32);
    let stopped = tokio::time::timeout(Duration::from_secs(60), handle.wait())
        .await
        .expect("the server stops");
    assert!(
        matches!(stopped, Err(server::ServeError::ModelThread(_))),
        "{stopped:?}"
    );
}
