//! bytes -> one of `SampleRequest`, `CompareRequest`, `PrefillRequest`, `ReleaseRequest`
//! (picked by the first byte, the rest decoded with prost) -> its `validate` function ->
//! for a valid request, `convert` of what the engine would answer.
//!
//! Properties: nothing panics; a rejection is INVALID_ARGUMENT naming a field; what passes
//! has the model's shapes and converts back to proto unchanged.
#![no_main]

use std::sync::OnceLock;
use std::time::Duration;

use libfuzzer_sys::fuzz_target;
use prost::Message;
use vla_attc::api::validate;
use vla_attc::engine::{
    Chunks, CompareOutput, EngineInfo, PrefillOutput, Rtc, SampleOutput, Timing,
};
use vla_attc::proto as pb;
use vla_attc_fuzz::{
    check_chunks_round_trip, check_proto_round_trip, check_rejection, engine_info, noise_chunks,
};

fn info() -> &'static EngineInfo {
    static INFO: OnceLock<EngineInfo> = OnceLock::new();
    INFO.get_or_init(engine_info)
}

fn sample(data: &[u8], info: &EngineInfo) {
    let Ok(req) = pb::SampleRequest::decode(data) else {
        return;
    };
    let v = match validate::sample(req, info) {
        Ok(v) => v,
        Err(e) => return check_rejection(e),
    };
    let n_samples = v.n();
    assert!((1..=info.limits.max_samples).contains(&n_samples));
    assert!((1..=info.limits.max_steps).contains(&v.steps()));
    let id = v.context_id().as_str();
    assert!(!id.is_empty() && id.len() <= 64);
    if let Some(n) = noise_chunks(v.noise(), info) {
        assert_eq!(n.count, n_samples);
        check_chunks_round_trip(&n);
    }
    let p = &info.policy;
    let chunks = Chunks {
        count: n_samples,
        horizon: p.horizon,
        action_dim: p.action_dim,
        values: vec![0.25; n_samples * p.horizon * p.action_dim],
    };
    check_chunks_round_trip(&chunks);
    let resp: pb::SampleResponse = SampleOutput {
        normalized: chunks.clone(),
        chunks,
        uncertainty: 0.0,
        timing: Timing::default(),
        rtc: v.rtc().map(Rtc::report),
    }
    .into();
    assert_eq!(resp.chunks.len(), n_samples);
    assert_eq!(resp.rtc.is_some(), v.rtc().is_some());
    check_proto_round_trip(&resp);
}

fn compare(data: &[u8], info: &EngineInfo) {
    let Ok(req) = pb::CompareRequest::decode(data) else {
        return;
    };
    let sent = req.clone();
    let v = match validate::compare(req, info) {
        Ok(v) => v,
        Err(e) => return check_rejection(e),
    };
    let p = &info.policy;
    let len = p.horizon * p.action_dim;
    let count = v.count();
    let (a, b) = v.chunks();
    assert!((1..=info.limits.max_pairs).contains(&count));
    assert_eq!(count, sent.pairs.len());
    assert_eq!(a.len(), count * len);
    assert_eq!(b.len(), count * len);
    assert!(a.iter().chain(b).all(|x| x.is_finite()));
    // The pairs as chunks convert back to exactly the chunks that were sent.
    for (side, values) in [(0, a), (1, b)] {
        let c = Chunks {
            count,
            horizon: p.horizon,
            action_dim: p.action_dim,
            values: values.to_vec(),
        };
        let back = vla_attc::api::convert::chunks(&c);
        for (k, chunk) in back.iter().enumerate() {
            let pair = &sent.pairs[k];
            let orig = if side == 0 { &pair.a } else { &pair.b };
            assert_eq!(Some(chunk), orig.as_ref());
        }
    }
    let resp: pb::CompareResponse = CompareOutput {
        p: vec![0.5; count],
        timing: Timing::default(),
    }
    .into();
    check_proto_round_trip(&resp);
}

fn prefill(data: &[u8], info: &EngineInfo) {
    let Ok(req) = pb::PrefillRequest::decode(data) else {
        return;
    };
    let v = match validate::prefill(req, info) {
        Ok(v) => v,
        Err(e) => return check_rejection(e),
    };
    let obs = v.observation().raw();
    assert!(!obs.images.is_empty() && obs.images.len() <= info.policy.cameras.len());
    assert_eq!(obs.state.len(), info.policy.state_dim);
    let resp: pb::PrefillResponse = PrefillOutput {
        context_id: "00112233445566778899aabbccddeeff".into(),
        expires_in: Duration::from_secs(30),
        prefix_tokens: obs.images.len() * 256 + obs.token_ids.len(),
        timing: Timing::default(),
    }
    .into();
    check_proto_round_trip(&resp);
}

fn release(data: &[u8]) {
    let Ok(req) = pb::ReleaseRequest::decode(data) else {
        return;
    };
    match validate::release(req) {
        Ok(v) => assert!(!v.as_str().is_empty() && v.as_str().len() <= 64),
        Err(e) => check_rejection(e),
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let info = info();
    match which % 4 {
        0 => sample(rest, info),
        1 => compare(rest, info),
        2 => prefill(rest, info),
        _ => release(rest),
    }
});
