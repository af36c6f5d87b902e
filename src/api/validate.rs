//! Proto requests -> the engine's validated requests.
//!
//! Invariants: every request message is destructured field by field, so a field added to
//! the proto is a compile error here until it is handled. Only what is particular to the
//! proto is checked here (enum values, the pixels `oneof`, required sub-messages); every
//! other rule belongs to the engine's request constructors ([`crate::engine::request`]),
//! which this module calls with [`ProtoNames`], so errors name fields by their path in the
//! request (e.g. `observation.images[1].camera`).

use super::pb;
use crate::domain::{Pixels, RawImage, RawObservation};
use crate::engine::fields::{chunk_part, image_part, noise_part, plain_name, Field, ImagePart};
use crate::engine::{
    ActRequest, ChunkInput, ClutchMode, ClutchOptions, CompareRequest, ContextId, Engine,
    EngineError, EngineInfo, FieldNames, NoiseSpec, PrefillRequest, Rtc, RtcOptions, RtcReport,
    RtcSchedule, RtcStream, SampleRequest, Selector, StreamRtc,
};

/// Field names as paths in the proto request.
#[derive(Debug, Clone, Copy)]
pub enum ProtoNames {
    /// An `ActRequest` (its clutch fields are under `clutch.`).
    Act,
    /// Any other request.
    Other,
}

impl FieldNames for ProtoNames {
    fn name(&self, field: Field) -> String {
        match field {
            Field::Images => "observation.images".into(),
            Field::Image { index, part } => {
                format!("observation.images[{index}]{}", image_part(part))
            }
            Field::State
            | Field::StateValue(_)
            | Field::Instruction
            | Field::TokenIds
            | Field::TokenId(_) => {
                format!("observation.{}", plain_name(field))
            }
            Field::Threshold
            | Field::Percentile
            | Field::NumCandidates
            | Field::Selector
            | Field::NumSteps
                if matches!(self, ProtoNames::Act) =>
            {
                format!("clutch.{}", plain_name(field))
            }
            Field::Noise(part) => format!("noise{}", noise_part(part)),
            Field::Pair { index, b, part } => format!(
                "pairs[{index}].{}{}",
                if b { "b" } else { "a" },
                chunk_part(part)
            ),
            other => plain_name(other),
        }
    }
}

fn invalid(field: impl Into<String>, rule: impl Into<String>) -> EngineError {
    EngineError::invalid(field, rule)
}

/// Decodes a `PrefillRequest`.
pub fn prefill(req: pb::PrefillRequest, info: &EngineInfo) -> Result<PrefillRequest, EngineError> {
    let pb::PrefillRequest { observation } = req;
    let names = ProtoNames::Other;
    PrefillRequest::new(observation_of(observation)?, info, &names)
}

/// Decodes a `SampleRequest`.
pub fn sample(req: pb::SampleRequest, info: &EngineInfo) -> Result<SampleRequest, EngineError> {
    let pb::SampleRequest {
        context_id,
        num_samples,
        num_steps,
        seed,
        noise,
        rtc,
    } = req;
    let names = ProtoNames::Other;
    let rtc = match rtc {
        None => None,
        Some(r) => Some(Rtc::new(rtc_of(r)?, info, &names)?),
    };
    Ok(SampleRequest::new(
        context_id,
        num_samples as usize,
        num_steps as usize,
        noise_of(noise, seed),
        info,
        &names,
    )?
    .with_rtc(rtc))
}

/// An `ActRequest`'s parts in the engine's terms, before the engine's rules.
#[derive(Debug, Clone)]
pub struct ActParts {
    pub observation: RawObservation,
    pub clutch: ClutchOptions,
    pub noise: NoiseSpec,
    pub keep_context: bool,
    pub sequence: u64,
    pub rtc: Option<RtcOptions>,
}

/// The proto-only part of decoding an `ActRequest` (enum values, the pixels `oneof`, a
/// required observation); [`act`] then applies the engine's rules.
pub fn act_parts(req: pb::ActRequest) -> Result<ActParts, EngineError> {
    let pb::ActRequest {
        observation,
        clutch,
        seed,
        noise,
        sequence,
        keep_context,
        rtc,
    } = req;
    let observation = observation_of(observation)?;
    let rtc = rtc.map(rtc_of).transpose()?;
    // No clutch message: the server's default clutch.
    let clutch = match clutch {
        None => ClutchOptions::default(),
        Some(pb::Clutch {
            mode,
            threshold,
            percentile,
            num_candidates,
            num_steps,
            selector,
            symmetric,
        }) => ClutchOptions {
            mode: Some(clutch_mode_of("clutch.mode", mode)?),
            threshold,
            percentile,
            num_candidates: num_candidates as usize,
            num_steps: num_steps as usize,
            selector: selector_of("clutch.selector", selector)?,
            symmetric,
        },
    };
    Ok(ActParts {
        observation,
        clutch,
        noise: noise_of(noise, seed),
        keep_context,
        sequence,
        rtc,
    })
}

/// A decoded `ActRequest` with the fields the front end keeps for its answer.
#[derive(Debug, Clone)]
pub struct DecodedAct {
    pub request: ActRequest,
    pub sequence: u64,
    /// Set when the request asked for RTC and it runs unguided (a stream's first step).
    pub unguided: Option<RtcReport>,
}

/// Decodes an `ActRequest`; on a Control stream (`stream`) an `rtc` may leave its
/// `prev_chunk` and `inference_delay` to the stream's memory.
pub fn act(
    req: pb::ActRequest,
    engine: &Engine,
    stream: Option<&RtcStream>,
) -> Result<DecodedAct, EngineError> {
    let p = act_parts(req)?;
    let names = ProtoNames::Act;
    let (rtc, unguided) = match (p.rtc, stream) {
        (None, _) => (None, None),
        (Some(o), None) => (Some(Rtc::new(o, engine.info(), &names)?), None),
        (Some(o), Some(s)) => match s.resolve(o, engine.info(), &names)? {
            StreamRtc::Guided(r) => (Some(r), None),
            StreamRtc::Unguided(report) => (None, Some(report)),
        },
    };
    let request = ActRequest::new(
        p.observation,
        p.clutch,
        p.noise,
        p.keep_context,
        engine,
        &names,
    )?
    .with_rtc(rtc);
    Ok(DecodedAct {
        request,
        sequence: p.sequence,
        unguided,
    })
}

/// An `Rtc` in the engine's terms: the proto enum checked, an empty `prev_chunk` (absent,
/// or no steps and no values) left to the stream.
fn rtc_of(r: pb::Rtc) -> Result<RtcOptions, EngineError> {
    let pb::Rtc {
        prev_chunk,
        inference_delay,
        execution_horizon,
        schedule,
        max_guidance_weight,
        executed_steps,
        control_period_s,
    } = r;
    let schedule = match pb::RtcSchedule::try_from(schedule) {
        Ok(pb::RtcSchedule::Linear) => RtcSchedule::Linear,
        Ok(pb::RtcSchedule::Zeros) => RtcSchedule::Zeros,
        Ok(pb::RtcSchedule::Ones) => RtcSchedule::Ones,
        Ok(pb::RtcSchedule::Exp) => RtcSchedule::Exp,
        Err(_) => {
            return Err(invalid(
                "rtc.schedule",
                format!("must be an RtcSchedule value (0..=3), got {schedule}"),
            ))
        }
    };
    let prev_chunk = prev_chunk
        .filter(|c| !(c.horizon == 0 && c.values.is_empty()))
        .map(chunk_of);
    Ok(RtcOptions {
        prev_chunk,
        inference_delay: inference_delay.map(|d| d as usize),
        execution_horizon: execution_horizon as usize,
        schedule,
        max_guidance_weight,
        executed_steps: executed_steps as usize,
        control_period_s,
    })
}

/// Decodes a `CompareRequest`.
pub fn compare(req: pb::CompareRequest, info: &EngineInfo) -> Result<CompareRequest, EngineError> {
    let pb::CompareRequest {
        context_id,
        pairs,
        symmetric,
    } = req;
    let pairs = pairs
        .into_iter()
        .map(|pb::ChunkPair { a, b }| (a.map(chunk_of), b.map(chunk_of)))
        .collect();
    CompareRequest::new(context_id, pairs, symmetric, info, &ProtoNames::Other)
}

/// Decodes a `ReleaseRequest`.
pub fn release(req: pb::ReleaseRequest) -> Result<ContextId, EngineError> {
    let pb::ReleaseRequest { context_id } = req;
    ContextId::new(context_id, &ProtoNames::Other)
}

fn chunk_of(c: pb::Chunk) -> ChunkInput {
    let pb::Chunk {
        horizon,
        action_dim,
        values,
    } = c;
    ChunkInput {
        horizon: horizon as usize,
        action_dim: action_dim as usize,
        values,
    }
}

/// A proto `ClutchMode` value.
pub fn clutch_mode_of(field: &str, value: i32) -> Result<ClutchMode, EngineError> {
    match pb::ClutchMode::try_from(value) {
        Ok(pb::ClutchMode::Auto) => Ok(ClutchMode::Auto),
        Ok(pb::ClutchMode::Never) => Ok(ClutchMode::Never),
        Ok(pb::ClutchMode::Always) => Ok(ClutchMode::Always),
        Err(_) => Err(invalid(
            field,
            format!("must be a ClutchMode value (0..=2), got {value}"),
        )),
    }
}

/// A proto `Selector` value.
pub fn selector_of(field: &str, value: i32) -> Result<Selector, EngineError> {
    match pb::Selector::try_from(value) {
        Ok(pb::Selector::Default) => Ok(Selector::Default),
        Ok(pb::Selector::Critic) => Ok(Selector::Critic),
        Ok(pb::Selector::Medoid) => Ok(Selector::Medoid),
        Err(_) => Err(invalid(
            field,
            format!("must be a Selector value (0..=2), got {value}"),
        )),
    }
}

fn noise_of(noise: Option<pb::Noise>, seed: Option<u64>) -> NoiseSpec {
    match noise {
        None => NoiseSpec::seed_or_random(seed),
        Some(pb::Noise {
            count,
            horizon,
            dim,
            values,
        }) => NoiseSpec::explicit(count as usize, horizon as usize, dim as usize, values),
    }
}

fn observation_of(obs: Option<pb::Observation>) -> Result<RawObservation, EngineError> {
    let pb::Observation {
        images,
        state,
        instruction,
        token_ids,
    } = obs.ok_or_else(|| invalid("observation", "is required"))?;
    let images = images
        .into_iter()
        .enumerate()
        .map(|(index, image)| image_of(index, image))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(RawObservation {
        images,
        state,
        instruction,
        token_ids,
    })
}

fn image_of(index: usize, image: pb::Image) -> Result<RawImage, EngineError> {
    let pb::Image {
        camera,
        height,
        width,
        pixels,
    } = image;
    let field = |part| ProtoNames::Other.name(Field::Image { index, part });
    let pixels = match pixels {
        None => {
            return Err(invalid(
                field(ImagePart::Pixels),
                "one of rgb8 or encoded is required",
            ))
        }
        Some(pb::image::Pixels::Rgb8(data)) => Pixels::Rgb8 {
            height,
            width,
            data,
        },
        Some(pb::image::Pixels::Encoded(data)) => {
            // height and width are optional for an encoded image, but must not lie; the
            // header's own sides are the engine's to check.
            if let Ok((w, h)) = crate::engine::request::encoded_dimensions(&data) {
                if height != 0 && height != h {
                    return Err(invalid(
                        field(ImagePart::Height),
                        format!("must be 0 or the encoded image's height {h}, got {height}"),
                    ));
                }
                if width != 0 && width != w {
                    return Err(invalid(
                        field(ImagePart::Width),
                        format!("must be 0 or the encoded image's width {w}, got {width}"),
                    ));
                }
            }
            Pixels::Encoded(data)
        }
    };
    Ok(RawImage { camera, pixels })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::fields::ChunkPart;

    #[test]
    fn proto_names_are_request_paths() {
        let act = ProtoNames::Act;
        let other = ProtoNames::Other;
        let img = |part| Field::Image { index: 1, part };
        assert_eq!(
            other.name(img(ImagePart::Camera)),
            "observation.images[1].camera"
        );
        assert_eq!(other.name(Field::StateValue(3)), "observation.state[3]");
        assert_eq!(other.name(Field::TokenId(2)), "observation.token_ids[2]");
        assert_eq!(act.name(Field::NumCandidates), "clutch.num_candidates");
        assert_eq!(act.name(Field::NumSteps), "clutch.num_steps");
        assert_eq!(other.name(Field::NumSteps), "num_steps");
        assert_eq!(
            other.name(Field::Noise(crate::engine::fields::NoisePart::Value(17))),
            "noise.values[17]"
        );
        let pair = Field::Pair {
            index: 0,
            b: true,
            part: ChunkPart::Horizon,
        };
        assert_eq!(other.name(pair), "pairs[0].b.horizon");
    }

    #[test]
    fn proto_only_rules() {
        assert_eq!(clutch_mode_of("clutch.mode", 1).unwrap(), ClutchMode::Never);
        let e = clutch_mode_of("clutch.mode", 5).unwrap_err();
        assert_eq!(
            e.to_string(),
            "clutch.mode: must be a ClutchMode value (0..=2), got 5"
        );
        assert!(selector_of("clutch.selector", 3).is_err());
        let e = image_of(
            2,
            pb::Image {
                camera: "base_0_rgb".into(),
                height: 4,
                width: 4,
                pixels: None,
            },
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "observation.images[2].pixels: one of rgb8 or encoded is required"
        );
        assert!(observation_of(None).is_err());
    }
}
