//! Shared pieces of the fuzz targets: the `EngineInfo` of a realistic PI0 checkpoint
//! (what `validate` checks requests against) and the checks that run after validation.

use std::time::Duration;

use vla_attc::api::convert;
use vla_attc::engine::{
    Chunks, ClutchMode, ClutchSettings, EngineError, EngineInfo, Limits, Noise, Selector,
};
use vla_attc::proto as pb;
use vla_attc::model::{PolicyInfo, PolicyKind};

/// The message size limit the server applies by default (16 MiB).
pub const MAX_MESSAGE_BYTES: usize = 16 << 20;

/// A PI0 LIBERO-like checkpoint: two cameras, 8-dim state, 7-dim actions, horizon 50,
/// 224x224 images, the PaliGemma vocabulary; default limits (`docs/API.md#limits`).
pub fn engine_info() -> EngineInfo {
    EngineInfo {
        policy: PolicyInfo {
            kind: PolicyKind::Pi0,
            cameras: vec!["base_0_rgb".into(), "left_wrist_0_rgb".into()],
            state_dim: 8,
            action_dim: 7,
            horizon: 50,
            max_state_dim: 32,
            max_action_dim: 32,
            default_steps: 10,
            image_size: 224,
            image_pad: vla_attc::model::image::Pad::Centre,
            vocab_size: 257_152,
            tokenizer_max_length: 48,
            prefix: vla_attc::model::PrefixLayout {
                per_camera: 256,
                per_empty_camera: 0,
                empty_cameras: 0,
                trailing: 0,
            },
        },
        critic_loaded: true,
        calibration_loaded: true,
        default_clutch: ClutchSettings {
            mode: ClutchMode::Auto,
            threshold: None,
            percentile: Some(80.0),
            num_candidates: 16,
            num_steps: 10,
            selector: Selector::Critic,
            symmetric: false,
        },
        limits: Limits::default(),
        context_ttl: Duration::from_secs(30),
    }
}

/// A validation failure must be `InvalidInput` with a field name, and must map to
/// INVALID_ARGUMENT (`docs/API.md#status-codes`: bad input never reaches INTERNAL).
pub fn check_rejection(e: EngineError) {
    match &e {
        EngineError::InvalidInput { field, rule } => {
            assert!(!field.is_empty(), "a rejection names no field: {rule}");
            assert!(!rule.is_empty(), "a rejection of {field} states no rule");
        }
        other => panic!("validation answered {other:?}, not InvalidInput"),
    }
    let status = tonic::Status::from(e);
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
}

/// Chunks -> proto chunks: one `Chunk` per chunk, shape fields set, values in order.
pub fn check_chunks_round_trip(c: &Chunks) {
    let out = convert::chunks(c);
    assert_eq!(out.len(), c.count);
    let mut back = Vec::with_capacity(c.values.len());
    for chunk in &out {
        assert_eq!(chunk.horizon as usize, c.horizon);
        assert_eq!(chunk.action_dim as usize, c.action_dim);
        back.extend_from_slice(&chunk.values);
    }
    assert!(back == c.values, "convert::chunks changed the values");
}

/// Explicit noise, when a request sends it, as `[count, horizon, max_action_dim]` chunks.
pub fn noise_chunks(noise: &Noise, info: &EngineInfo) -> Option<Chunks> {
    let Noise::Explicit(values) = noise else {
        return None;
    };
    let (h, d) = (info.policy.horizon, info.policy.max_action_dim);
    assert_eq!(
        values.len() % (h * d),
        0,
        "validated noise is not whole chunks"
    );
    Some(Chunks {
        count: values.len() / (h * d),
        horizon: h,
        action_dim: d,
        values: values.clone(),
    })
}

/// Encodes `msg` and decodes it again: prost must give back the same message.
pub fn check_proto_round_trip<M: prost::Message + Default + PartialEq + std::fmt::Debug>(msg: &M) {
    let bytes = msg.encode_to_vec();
    assert!(
        bytes.len() <= MAX_MESSAGE_BYTES * 2,
        "response unexpectedly large"
    );
    let back = M::decode(bytes.as_slice()).expect("a message prost encoded must decode");
    assert!(&back == msg, "proto round trip changed the message");
}

/// Proto messages the targets decode, re-exported for the seed generator.
pub use pb::{ActRequest, CompareRequest, PrefillRequest, ReleaseRequest, SampleRequest};
