//! bytes -> `ActRequest` (prost) -> `validate::act` -> for a valid request, the
//! preprocessing that needs no weights (image decode, resize-with-pad, CHW; state
//! normalization and prompt building) -> proto responses via `convert`.
//!
//! Properties: nothing panics; a rejection is INVALID_ARGUMENT naming a field; what
//! validation passes decodes (or is rejected as InvalidInput by the image decoder) into
//! exactly the tensor shapes the model takes; converting back to proto loses nothing.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use prost::Message;
use vla_attc::api::validate::{self, ProtoNames};
use vla_attc::api::convert;
use vla_attc::engine::{
    ActOutput, ActRequest, Chunks, Clutch, ClutchDefaults, ClutchMode, Deliberation, EngineError,
    EngineInfo, Observation, Rtc, Rules, Selector, Timing,
};
use vla_attc::proto as pb;
use vla_attc::model::image::{decode, resize_with_pad, to_chw_signed};
use vla_attc::model::processor::{build_prompt, state_bin, Normalizer};
use vla_attc::model::{ModelError, Pixels, PolicyKind};
use vla_attc_fuzz::{
    check_chunks_round_trip, check_proto_round_trip, check_rejection, engine_info, noise_chunks,
    MAX_MESSAGE_BYTES,
};

fn info() -> &'static EngineInfo {
    static INFO: OnceLock<EngineInfo> = OnceLock::new();
    INFO.get_or_init(engine_info)
}

fuzz_target!(|data: &[u8]| {
    let Ok(req) = pb::ActRequest::decode(data) else {
        return;
    };
    let info = info();
    // The engine's rules as `validate::act` applies them, against a server with a default
    // threshold (so AUTO resolves without a calibration file).
    let defaults = ClutchDefaults::new(None, Some(1.0)).expect("valid defaults");
    let parts = match validate::act_parts(req) {
        Ok(p) => p,
        Err(e) => return check_rejection(e),
    };
    let sequence = parts.sequence;
    let names = ProtoNames::Act;
    let rtc = match parts.rtc.clone().map(|o| Rtc::new(o, info, &names)).transpose() {
        Ok(r) => r,
        Err(e) => return check_rejection(e),
    };
    // A validated rtc's left-over is within the horizon and holds the delay.
    let report = rtc.as_ref().map(Rtc::report);
    if let Some(r) = &report {
        assert!((1..=info.policy.horizon).contains(&r.left_over));
        assert!(r.inference_delay <= r.left_over && r.execution_horizon <= r.left_over);
        assert!(r.execution_horizon >= 1 && r.guided);
    }
    let valid = Observation::new(parts.observation, info, &names)
        .and_then(|obs| {
            let rules = Rules {
                info,
                calibration: None,
                defaults,
            };
            let clutch = Clutch::new(parts.clutch, rules, &names)?;
            ActRequest::with(obs, clutch, parts.noise, parts.keep_context, info, &names)
        });
    let valid = match valid {
        Ok(v) => v,
        Err(e) => return check_rejection(e),
    };
    let obs = valid.observation().raw();
    let c = *valid.clutch();
    let p = &info.policy;

    // The image path of `Policy::preprocess`, camera by camera.
    let mut images: Vec<Option<Vec<f32>>> = vec![None; p.cameras.len()];
    for (i, img) in obs.images.iter().enumerate() {
        let slot = p
            .cameras
            .iter()
            .position(|c| *c == img.camera)
            .expect("validate passed an unknown camera");
        assert!(images[slot].is_none(), "validate passed a camera twice");
        let field = format!("observation.images[{i}]");
        let decoded = match decode(&img.pixels, &field) {
            Ok(d) => d,
            Err(e) => {
                // A file whose header is fine but whose body is not: bad input, not a bug.
                assert!(
                    matches!(e, ModelError::InvalidInput { .. }),
                    "decode failed with {e:?}"
                );
                check_rejection(EngineError::from(e));
                return;
            }
        };
        assert_eq!(decoded.data.len(), decoded.height * decoded.width * 3);
        if let Pixels::Rgb8 { height, width, .. } = &img.pixels {
            assert_eq!(
                (decoded.height, decoded.width),
                (*height as usize, *width as usize)
            );
        }
        let resized = resize_with_pad(&decoded, p.image_size, p.image_size);
        assert_eq!(
            (resized.height, resized.width),
            (p.image_size, p.image_size)
        );
        let chw = to_chw_signed(&resized);
        assert_eq!(chw.len(), 3 * p.image_size * p.image_size);
        assert!(chw.iter().all(|v| (-1.0..=1.0).contains(v)));
        images[slot] = Some(chw);
    }
    assert!(images.iter().any(Option::is_some));

    // State and prompt: validated state is finite; identity normalization keeps it so.
    let state_norm = Normalizer::identity(p.state_dim).normalize(&obs.state);
    assert!(state_norm.iter().all(|v| v.is_finite()));
    assert!(state_norm
        .iter()
        .all(|&v| (-1..=255).contains(&state_bin(v))));
    for kind in [PolicyKind::Pi0, PolicyKind::Pi05] {
        let prompt = build_prompt(kind, &obs.instruction, &state_norm);
        assert!(prompt.len() <= 2 * info.limits.max_instruction_bytes + 4 * 8 * p.state_dim + 64);
    }
    let mut tokens = obs.token_ids.clone();
    assert!(tokens.iter().all(|&t| (t as usize) < p.vocab_size));
    tokens.truncate(p.tokenizer_max_length);

    // The resolved clutch is within the limits and matches the mode.
    assert!((2..=info.limits.max_candidates).contains(&c.candidates));
    assert!((1..=info.limits.max_steps).contains(&c.steps));
    assert_eq!(c.threshold.is_some(), c.mode == ClutchMode::Auto);
    assert!(c.threshold.is_none_or(|t| t.is_finite() && t >= 0.0));

    // A response as the server would build it: the first noise chunk (sliced to the real
    // action dims) as the executed chunk, or zeros with seeded noise.
    let noise = noise_chunks(valid.noise(), info);
    if let Some(n) = &noise {
        check_chunks_round_trip(n);
    }
    let len = p.horizon * p.action_dim;
    let values = match &noise {
        Some(n) => n
            .chunk(0)
            .chunks_exact(n.action_dim)
            .flat_map(|row| row[..p.action_dim].iter().copied())
            .collect(),
        None => vec![0.0; len],
    };
    let chunk = Chunks {
        count: 1,
        horizon: p.horizon,
        action_dim: p.action_dim,
        values,
    };
    check_chunks_round_trip(&chunk);
    let candidates = c.candidates;
    let out = ActOutput {
        chunk,
        deliberation: Deliberation {
            triggered: true,
            uncertainty: 0.5,
            threshold: c.threshold.unwrap_or(0.0),
            candidates,
            rounds: candidates.next_power_of_two().trailing_zeros() as usize,
            comparisons: candidates - 1,
            winner: candidates - 1,
            selector: match c.selector {
                Selector::Default => info.default_clutch.selector,
                s => s,
            },
            shed: None,
        },
        timing: Timing::default(),
        context_id: None,
        rtc: report,
    };
    let resp = convert::act_response(out, sequence, 0);
    assert_eq!(resp.sequence, sequence);
    assert_eq!(resp.chunk.as_ref().map(|c| c.values.len()), Some(len));
    check_proto_round_trip(&resp);
    check_proto_round_trip(&convert::model_info(info, MAX_MESSAGE_BYTES));
});
