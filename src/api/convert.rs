//! Domain values -> proto messages (the way back; the way in is [`super::validate`]).
//!
//! Invariant: chunks go out row-major `[horizon, action_dim]` in robot units, one proto
//! `Chunk` per chunk; counts that do not fit a `u32` saturate (they cannot occur within
//! the limits).

use super::pb;
use crate::engine::{
    ActOutput, Chunks, ClutchMode, ClutchSettings, CompareOutput, Deliberation, EngineInfo,
    PrefillOutput, RtcReport, SampleOutput, Selector, Timing,
};

fn u32_of(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

fn u64_of(v: u128) -> u64 {
    u64::try_from(v).unwrap_or(u64::MAX)
}

/// `ModelInfo` for GetInfo.
pub fn model_info(info: &EngineInfo, max_message_bytes: usize) -> pb::ModelInfo {
    let p = &info.policy;
    let l = &info.limits;
    pb::ModelInfo {
        model_type: p.kind.as_str().to_owned(),
        cameras: p.cameras.clone(),
        state_dim: u32_of(p.state_dim),
        action_dim: u32_of(p.action_dim),
        horizon: u32_of(p.horizon),
        max_action_dim: u32_of(p.max_action_dim),
        default_steps: u32_of(p.default_steps),
        image_size: u32_of(p.image_size),
        critic_loaded: info.critic_loaded,
        calibration_loaded: info.calibration_loaded,
        default_clutch: Some(info.default_clutch.into()),
        max_candidates: u32_of(l.max_candidates),
        max_samples: u32_of(l.max_samples),
        max_steps: u32_of(l.max_steps),
        max_image_side: l.max_image_side,
        max_instruction_bytes: u32_of(l.max_instruction_bytes),
        vocab_size: u32_of(p.vocab_size),
        max_message_bytes: max_message_bytes as u64,
        context_ttl_ms: u64_of(info.context_ttl.as_millis()),
        max_pairs: u32_of(l.max_pairs),
        max_decoded_pixels: l.max_decoded_pixels,
    }
}

impl From<ClutchMode> for pb::ClutchMode {
    fn from(m: ClutchMode) -> Self {
        match m {
            ClutchMode::Auto => pb::ClutchMode::Auto,
            ClutchMode::Never => pb::ClutchMode::Never,
            ClutchMode::Always => pb::ClutchMode::Always,
        }
    }
}

impl From<Selector> for pb::Selector {
    fn from(s: Selector) -> Self {
        match s {
            Selector::Default => pb::Selector::Default,
            Selector::Critic => pb::Selector::Critic,
            Selector::Medoid => pb::Selector::Medoid,
        }
    }
}

impl From<ClutchSettings> for pb::Clutch {
    fn from(c: ClutchSettings) -> Self {
        let ClutchSettings {
            mode,
            threshold,
            percentile,
            num_candidates,
            num_steps,
            selector,
            symmetric,
        } = c;
        pb::Clutch {
            mode: pb::ClutchMode::from(mode) as i32,
            threshold,
            percentile,
            num_candidates: u32_of(num_candidates),
            num_steps: u32_of(num_steps),
            selector: pb::Selector::from(selector) as i32,
            symmetric,
        }
    }
}

impl From<Timing> for pb::Timing {
    fn from(t: Timing) -> Self {
        let Timing {
            queue_us,
            prefill_us,
            // Included in prefill_us; exported only as a metrics stage.
            preprocess_us: _,
            sample_us,
            critic_us,
            total_us,
        } = t;
        pb::Timing {
            queue_us,
            prefill_us,
            sample_us,
            critic_us,
            total_us,
        }
    }
}

impl From<Deliberation> for pb::Deliberation {
    fn from(d: Deliberation) -> Self {
        let Deliberation {
            triggered,
            uncertainty,
            threshold,
            candidates,
            rounds,
            comparisons,
            winner,
            selector,
            shed,
        } = d;
        pb::Deliberation {
            shed: shed.map(|s| s.as_str().to_owned()).unwrap_or_default(),
            triggered,
            uncertainty,
            threshold,
            candidates: u32_of(candidates),
            rounds: u32_of(rounds),
            comparisons: u32_of(comparisons),
            winner: u32_of(winner),
            selector: pb::Selector::from(selector) as i32,
        }
    }
}

/// One proto `Chunk` per chunk of `chunks`.
pub fn chunks(chunks: &Chunks) -> Vec<pb::Chunk> {
    (0..chunks.count)
        .map(|i| pb::Chunk {
            horizon: u32_of(chunks.horizon),
            action_dim: u32_of(chunks.action_dim),
            values: chunks.chunk(i).to_vec(),
        })
        .collect()
}

impl From<PrefillOutput> for pb::PrefillResponse {
    fn from(o: PrefillOutput) -> Self {
        let PrefillOutput {
            context_id,
            expires_in,
            prefix_tokens,
            timing,
        } = o;
        pb::PrefillResponse {
            context_id,
            expires_in_ms: u64_of(expires_in.as_millis()),
            prefix_tokens: u32_of(prefix_tokens),
            timing: Some(timing.into()),
        }
    }
}

impl From<SampleOutput> for pb::SampleResponse {
    fn from(o: SampleOutput) -> Self {
        let SampleOutput {
            chunks: real,
            normalized: _,
            uncertainty,
            timing,
            rtc,
        } = o;
        pb::SampleResponse {
            chunks: chunks(&real),
            uncertainty,
            timing: Some(timing.into()),
            rtc: rtc.map(Into::into),
        }
    }
}

impl From<CompareOutput> for pb::CompareResponse {
    fn from(o: CompareOutput) -> Self {
        let CompareOutput { p, timing: _ } = o;
        pb::CompareResponse { p }
    }
}

/// `ActResponse` for one served step.
pub fn act_response(o: ActOutput, sequence: u64, superseded: u64) -> pb::ActResponse {
    let ActOutput {
        chunk,
        deliberation,
        timing,
        context_id,
        rtc,
    } = o;
    pb::ActResponse {
        chunk: chunks(&chunk).into_iter().next(),
        deliberation: Some(deliberation.into()),
        timing: Some(timing.into()),
        sequence,
        superseded,
        context_id: context_id
            .map(|id| id.as_str().to_owned())
            .unwrap_or_default(),
        error: None,
        rtc: rtc.map(Into::into),
    }
}

impl From<RtcReport> for pb::RtcReport {
    fn from(r: RtcReport) -> Self {
        let RtcReport {
            guided,
            inference_delay,
            execution_horizon,
            left_over,
            reason,
        } = r;
        pb::RtcReport {
            guided,
            inference_delay: u32_of(inference_delay),
            execution_horizon: u32_of(execution_horizon),
            left_over: u32_of(left_over),
            reason,
        }
    }
}

/// `ActResponse` for a Control step that failed: its sequence, the error, nothing else.
pub fn act_error(status: &tonic::Status, sequence: u64, superseded: u64) -> pb::ActResponse {
    pb::ActResponse {
        sequence,
        superseded,
        error: Some(pb::StepError {
            code: status.code() as i32,
            message: status.message().to_owned(),
        }),
        ..Default::default()
    }
}
