//! End to end on the tiny LeRobot fixtures, the three commands a robot team runs and then
//! the server: make-tiny -> calibrate -> curate -> train-critic -> serve (gRPC on a loopback
//! port) -> Act on dataset frames. AUTO deliberates at roughly the requested percentile;
//! deliberating steps run the trained critic's tournament; Compare on a served context
//! prefers the curated good chunks as the trained critic does.

use std::path::PathBuf;
use std::time::Duration;

use tokio::net::TcpListener;
use vla_attc::cli::serve::{self as server, ServerConfig};
use vla_attc::dataset::{Dataset, FeatureMap};
use vla_attc::engine::{CriticSource, EngineConfig};
use vla_attc::jobs::calibrate::{self, CalibrateOptions};
use vla_attc::jobs::curate::{self, CurateOptions};
use vla_attc::jobs::train::{self, PairSet, TrainOptions};
use vla_attc::jobs::Interrupt;
use vla_attc::loadtest::source::to_proto;
use vla_attc::method::calibration::Calibration;
use vla_attc::model::make_tiny::{write_checkpoint, MakeTinyOptions, Preset};
use vla_attc::model::{LoadOptions, Policy, PolicyKind};
use vla_attc::proto as pb;
use vla_attc::proto::policy_service_client::PolicyServiceClient;

mod common;
use common::serve::{channel, wait_serving};

fn dataset() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/tiny_dataset")
}

fn chunk(values: &[f32], h: usize, d: usize) -> pb::Chunk {
    pb::Chunk {
        horizon: h as u32,
        action_dim: d as u32,
        values: values.to_vec(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn make_tiny_calibrate_curate_train_serve_act() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_checkpoint(&MakeTinyOptions {
        kind: PolicyKind::Pi0,
        preset: Preset::Tiny,
        seed: 5,
        out: model.clone(),
    })
    .unwrap();
    let cal_path = dir.path().join("calibration.json");
    calibrate::run(
        &CalibrateOptions {
            model: model.clone(),
            tokenizer: None,
            placement: Default::default(),
            dataset: dataset(),
            renames: vec![],
            out: cal_path.clone(),
            frames: Some(45),
            steps: None,
            seed: 0,
        },
        &Interrupt::default(),
    )
    .await
    .unwrap();
    let pairs = dir.path().join("pairs");
    curate::run(
        &CurateOptions {
            model: model.clone(),
            tokenizer: None,
            placement: Default::default(),
            dataset: dataset(),
            renames: vec![],
            out: pairs.clone(),
            frames: Some(24),
            mixture: curate::DEFAULT_MIXTURE.to_vec(),
            seed: 0,
            shard_frames: 8,
            cross_noises: curate::DEFAULT_CROSS_NOISES,
        },
        &Interrupt::default(),
    )
    .await
    .unwrap();
    let critic = dir.path().join("critic");
    let o = TrainOptions {
        d_model: 32,
        steps: 120,
        batch_size: 16,
        lr: 2e-3,
        min_lr: 1e-4,
        warmup: 20,
        checkpoint_every: 0,
        eval_every: 0,
        holdout: 0.25,
        ..TrainOptions::new(model.clone(), pairs.clone(), critic.clone())
    };
    let trained =
        tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()).unwrap())
            .await
            .unwrap();

    // serve with the trained critic and the calibration.
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let config = ServerConfig {
        engine: EngineConfig {
            calibration: Some(Calibration::load(&cal_path).unwrap()),
            critic: Some(CriticSource::Dir(critic.clone())),
            ..EngineConfig::default()
        },
        shutdown_grace: Duration::from_secs(5),
        ..ServerConfig::default()
    };
    let path = model.clone();
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .unwrap();
    wait_serving(handle.local_addr()).await;
    let mut client = PolicyServiceClient::new(channel(handle.local_addr()).await);
    let info = client
        .get_info(pb::GetInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(info.critic_loaded && info.calibration_loaded);
    let (h, d) = (info.horizon as usize, info.action_dim as usize);

    let ds = Dataset::open_with(dataset(), FeatureMap::default()).unwrap();
    let cameras = ds
        .feature_map()
        .resolve_cameras(&info.cameras, &ds.image_features())
        .unwrap();
    // AUTO at the 80th percentile on 45 other frames, other seeds: about 20% deliberate.
    let mut triggered = 0;
    let frames: Vec<usize> = (0..45).map(|k| 1 + k * 3).collect();
    for (k, &i) in frames.iter().enumerate() {
        let r = client
            .act(pb::ActRequest {
                observation: Some(to_proto(ds.observation(i, &cameras).unwrap())),
                clutch: Some(pb::Clutch {
                    mode: pb::ClutchMode::Auto as i32,
                    percentile: Some(80.0),
                    num_candidates: 4,
                    ..Default::default()
                }),
                seed: Some(1000 + k as u64),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let dl = r.deliberation.unwrap();
        if dl.triggered {
            triggered += 1;
            assert_eq!(
                dl.selector,
                pb::Selector::Critic as i32,
                "the critic's tournament"
            );
            assert_eq!((dl.candidates, dl.comparisons), (4, 3));
        }
    }
    let rate = triggered as f64 / frames.len() as f64;
    eprintln!("AUTO at p80 deliberated {triggered}/45 = {rate:.2}");
    assert!(
        (0.05..=0.4).contains(&rate),
        "AUTO at p80 deliberated {triggered}/45 = {rate:.2}"
    );

    // Compare on a served context judges the curated pairs as the trained critic does:
    // expert and good chunks over bad ones, well above chance.
    let set = PairSet::load(&pairs).unwrap();
    let policy = Policy::load(&model, &LoadOptions::default()).unwrap();
    let norms =
        vla_attc::model::processor::Normalizers::load(&model, policy.info().state_dim, d).unwrap();
    let (mut right, mut total) = (0, 0);
    for frame in set.manifest.frames.iter().take(6) {
        let ctx = client
            .prefill(pb::PrefillRequest {
                observation: Some(to_proto(ds.observation(*frame, &cameras).unwrap())),
            })
            .await
            .unwrap()
            .into_inner();
        let idx: Vec<usize> = (0..set.len()).filter(|&i| set.frame[i] == *frame).collect();
        let req_pairs = idx
            .iter()
            .map(|&i| {
                let (a, b) = set.chunks(i);
                pb::ChunkPair {
                    a: Some(chunk(&norms.action.unnormalize(a), h, d)),
                    b: Some(chunk(&norms.action.unnormalize(b), h, d)),
                }
            })
            .collect();
        let p = client
            .compare(pb::CompareRequest {
                context_id: ctx.context_id,
                pairs: req_pairs,
                symmetric: false,
            })
            .await
            .unwrap()
            .into_inner()
            .p;
        for (k, &i) in idx.iter().enumerate() {
            right += ((p[k] >= 0.5) == (set.label[i] >= 0.5)) as usize;
            total += 1;
        }
    }
    let acc = right as f64 / total as f64;
    eprintln!("served critic agrees with {right}/{total} curated labels");
    assert!(
        acc >= 0.8,
        "served critic agrees with the labels on {acc:.2} (trained: {:?})",
        trained.heldout
    );
    handle.shutdown().await.unwrap();
}

// The critic over SmolVLA's VLM features: curate and train on a SmolVLA checkpoint (the
// LeRobot-made fixture with state 8 / actions 7, three cameras of which the dataset feeds
// two), then serve it and deliberate with the trained critic's tournament.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn smolvla_curate_train_serve_deliberates_with_the_critic() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::fixture_dir("tiny_smolvla_selfattn");
    let renames = vec![
        "observation.images.base_0_rgb=camera1".to_string(),
        "observation.images.left_wrist_0_rgb=camera3".to_string(),
        "none=camera2".to_string(),
    ];
    let pairs = dir.path().join("pairs");
    curate::run(
        &CurateOptions {
            model: model.clone(),
            tokenizer: None,
            placement: Default::default(),
            dataset: dataset(),
            renames: renames.clone(),
            out: pairs.clone(),
            frames: Some(8),
            mixture: curate::DEFAULT_MIXTURE.to_vec(),
            seed: 0,
            shard_frames: 8,
            cross_noises: curate::DEFAULT_CROSS_NOISES,
        },
        &Interrupt::default(),
    )
    .await
    .unwrap();
    let critic = dir.path().join("critic");
    let o = TrainOptions {
        d_model: 32,
        steps: 10,
        batch_size: 8,
        checkpoint_every: 0,
        eval_every: 0,
        holdout: 0.25,
        ..TrainOptions::new(model.clone(), pairs.clone(), critic.clone())
    };
    let trained =
        tokio::task::spawn_blocking(move || train::run(&o, &Interrupt::default()).unwrap())
            .await
            .unwrap();
    assert_eq!(trained.steps, 10);
    assert!(
        trained.loss_last.is_finite() && trained.query_change > 0.0,
        "{trained:?}"
    );

    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let config = ServerConfig {
        engine: EngineConfig {
            critic: Some(CriticSource::Dir(critic.clone())),
            ..EngineConfig::default()
        },
        shutdown_grace: Duration::from_secs(5),
        ..ServerConfig::default()
    };
    let path = model.clone();
    let handle = server::start(listener, config, move || {
        Policy::load(&path, &LoadOptions::default())
    })
    .await
    .unwrap();
    wait_serving(handle.local_addr()).await;
    let mut client = PolicyServiceClient::new(channel(handle.local_addr()).await);
    let info = client
        .get_info(pb::GetInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.model_type, "smolvla");
    assert!(info.critic_loaded);
    let ds = Dataset::open_with(dataset(), FeatureMap::parse(&renames).unwrap()).unwrap();
    let cameras = ds
        .feature_map()
        .resolve_cameras(&info.cameras, &ds.image_features())
        .unwrap();
    let r = client
        .act(pb::ActRequest {
            observation: Some(to_proto(ds.observation(3, &cameras).unwrap())),
            clutch: Some(pb::Clutch {
                mode: pb::ClutchMode::Always as i32,
                num_candidates: 4,
                ..Default::default()
            }),
            seed: Some(9),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let dl = r.deliberation.unwrap();
    assert!(dl.triggered);
    assert_eq!(dl.selector, pb::Selector::Critic as i32);
    assert_eq!((dl.candidates, dl.comparisons), (4, 3));
    assert_eq!(r.chunk.unwrap().action_dim, 7);
    handle.shutdown().await.unwrap();
}
