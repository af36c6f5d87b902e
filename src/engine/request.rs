//! The engine's request types and their validating constructors: the one owner of every
//! input rule (shapes, limits, finiteness, known cameras, the clutch settings and the
//! threshold order). Every front end (gRPC unary, Control, openpi, the offline jobs) builds
//! its requests through these constructors, so the same bad input gets the same answer
//! everywhere; each front end names the fields in its own terms through [`FieldNames`].
//!
//! Invariant: a value of a type here is within the model's shapes and the server's limits
//! (`docs/API.md#limits`), so nothing past the constructors re-checks user input: a
//! violation further down is a bug (`Internal`), never the client's fault.

use std::io::Cursor;

use super::chunk::{check_chunk, ChunkHorizon, ChunkInput};
use super::error::EngineError;
use super::fields::{invalid, ChunkPart, Field, FieldNames, ImagePart, NoisePart};
use super::rtc::Rtc;
use super::types::{ClutchMode, ContextId, EngineInfo, Pick, Selector};
use crate::domain::{Pixels, RawImage, RawObservation};
use crate::method::calibration::{
    check_request, resolve_threshold, Calibration, ClutchDefaults, ThresholdError, PERCENTILE_RULE,
    THRESHOLD_RULE,
};

/// A validated observation: at least one image, each camera known and at most once, image
/// sides within the limit, raw pixels of the right length, encoded images JPEG or PNG
/// whose header is within the limits, all images together within the decoded-pixels
/// budget, the state of the model's dimension and finite, the instruction within its byte
/// limit, token ids below the vocabulary size.
#[derive(Debug, Clone)]
pub struct Observation {
    raw: RawObservation,
    /// What it holds while in flight ([`Observation::in_flight_bytes`]).
    bytes: usize,
    /// Pixels its images decode to, all together (from the headers).
    pixels: u64,
}

impl Observation {
    pub fn new(
        raw: RawObservation,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let p = &info.policy;
        let limits = &info.limits;
        if raw.images.is_empty() {
            return Err(invalid(
                names,
                Field::Images,
                format!(
                    "at least one image is required (cameras: {})",
                    p.cameras.join(", ")
                ),
            ));
        }
        let mut seen = vec![false; p.cameras.len()];
        let mut pixels = 0u64;
        for (index, image) in raw.images.iter().enumerate() {
            let field = |part| Field::Image { index, part };
            let (w, h) = check_image(image, info, &mut seen, &|part, rule| {
                invalid(names, field(part), rule)
            })?;
            pixels += u64::from(w) * u64::from(h);
            if pixels > limits.max_decoded_pixels {
                let part = match image.pixels {
                    Pixels::Rgb8 { .. } => ImagePart::Rgb8,
                    Pixels::Encoded(_) => ImagePart::Encoded,
                };
                return Err(invalid(
                    names,
                    field(part),
                    format!(
                        "the images up to this one ({w}x{h}) decode to {pixels} pixels, over \
                         the request's budget of {} decoded pixels",
                        limits.max_decoded_pixels
                    ),
                ));
            }
        }
        if raw.state.len() != p.state_dim {
            return Err(invalid(
                names,
                Field::State,
                format!(
                    "must hold state_dim = {} values, got {}",
                    p.state_dim,
                    raw.state.len()
                ),
            ));
        }
        if let Some(i) = raw.state.iter().position(|v| !v.is_finite()) {
            return Err(invalid(names, Field::StateValue(i), "must be finite"));
        }
        let max_bytes = limits.max_instruction_bytes;
        if raw.instruction.len() > max_bytes {
            return Err(invalid(
                names,
                Field::Instruction,
                format!(
                    "must be at most {max_bytes} bytes, got {}",
                    raw.instruction.len()
                ),
            ));
        }
        let max_ids = limits.max_token_ids;
        if raw.token_ids.len() > max_ids {
            return Err(invalid(
                names,
                Field::TokenIds,
                format!(
                    "must hold at most {max_ids} ids, got {}",
                    raw.token_ids.len()
                ),
            ));
        }
        if let Some((i, id)) = raw
            .token_ids
            .iter()
            .enumerate()
            .find(|(_, id)| **id as usize >= p.vocab_size)
        {
            return Err(invalid(
                names,
                Field::TokenId(i),
                format!(
                    "must be below the vocabulary size {}, got {id}",
                    p.vocab_size
                ),
            ));
        }
        let bytes = in_flight_bytes(&raw, p.image_size);
        Ok(Observation { raw, bytes, pixels })
    }

    /// The observation as given.
    pub fn raw(&self) -> &RawObservation {
        &self.raw
    }

    /// The bytes a request with this observation holds while in flight, as admission
    /// counts them: the observation as received, then the model input it becomes (each
    /// image as `3 x S x S` f32 at the model's image size S).
    pub fn in_flight_bytes(&self) -> usize {
        self.bytes
    }

    /// The pixels its images decode to, all together (read from the headers).
    pub fn decoded_pixels(&self) -> u64 {
        self.pixels
    }

    pub(crate) fn into_raw(self) -> RawObservation {
        self.raw
    }
}

/// See [`Observation::in_flight_bytes`].
fn in_flight_bytes(raw: &RawObservation, image_size: usize) -> usize {
    let received: usize = raw
        .images
        .iter()
        .map(|i| match &i.pixels {
            Pixels::Rgb8 { data, .. } | Pixels::Encoded(data) => data.len(),
        })
        .sum::<usize>()
        + 4 * raw.state.len()
        + raw.instruction.len()
        + 4 * raw.token_ids.len();
    received + raw.images.len() * 3 * image_size * image_size * 4
}

/// Checks one image; returns its `(width, height)`.
fn check_image(
    image: &RawImage,
    info: &EngineInfo,
    seen: &mut [bool],
    bad: &dyn Fn(ImagePart, String) -> EngineError,
) -> Result<(u32, u32), EngineError> {
    let cameras = &info.policy.cameras;
    let camera = &image.camera;
    let Some(index) = cameras.iter().position(|c| c == camera) else {
        return Err(bad(
            ImagePart::Camera,
            format!("unknown camera {camera:?}; the model's cameras are {cameras:?}"),
        ));
    };
    if std::mem::replace(&mut seen[index], true) {
        return Err(bad(
            ImagePart::Camera,
            format!("camera {camera:?} is sent more than once"),
        ));
    }
    let max = info.limits.max_image_side;
    match &image.pixels {
        Pixels::Rgb8 {
            height,
            width,
            data,
        } => {
            let (height, width) = (*height, *width);
            if !(1..=max).contains(&height) {
                return Err(bad(
                    ImagePart::Height,
                    format!("must be in 1..={max}, got {height}"),
                ));
            }
            if !(1..=max).contains(&width) {
                return Err(bad(
                    ImagePart::Width,
                    format!("must be in 1..={max}, got {width}"),
                ));
            }
            let want = height as usize * width as usize * 3;
            if data.len() != want {
                return Err(bad(
                    ImagePart::Rgb8,
                    format!(
                        "must hold height*width*3 = {height}*{width}*3 = {want} bytes, got {}",
                        data.len()
                    ),
                ));
            }
            Ok((width, height))
        }
        Pixels::Encoded(data) => {
            let (w, h) = encoded_dimensions(data).map_err(|rule| bad(ImagePart::Encoded, rule))?;
            if !(1..=max).contains(&w) || !(1..=max).contains(&h) {
                return Err(bad(
                    ImagePart::Encoded,
                    format!("image sides must be in 1..={max}, got {w}x{h} (width x height)"),
                ));
            }
            Ok((w, h))
        }
    }
}

/// `(width, height)` from a JPEG or PNG header, without decoding the pixels.
pub fn encoded_dimensions(data: &[u8]) -> Result<(u32, u32), String> {
    let reader = image::ImageReader::new(Cursor::new(data))
        .with_guessed_format()
        .map_err(|e| format!("cannot read the image: {e}"))?;
    match reader.format() {
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
        _ => return Err("must be a JPEG or PNG file".into()),
    }
    reader
        .into_dimensions()
        .map_err(|e| format!("cannot read the image header: {e}"))
}

/// Where the initial noise of a draw comes from, as a request gives it.
#[derive(Debug, Clone, PartialEq)]
pub enum NoiseSpec {
    /// Drawn on the host from this seed.
    Seed(u64),
    /// Given by the caller: `[count, horizon, dim]` row-major.
    Explicit {
        count: usize,
        horizon: usize,
        dim: usize,
        values: Vec<f32>,
    },
}

impl NoiseSpec {
    /// The noise of a request that may or may not carry a seed: without one, a random seed.
    pub fn seed_or_random(seed: Option<u64>) -> Self {
        NoiseSpec::Seed(seed.unwrap_or_else(rand::random))
    }

    /// Explicit noise `[count, horizon, dim]` of a flat buffer whose shape is known.
    pub fn explicit(count: usize, horizon: usize, dim: usize, values: Vec<f32>) -> Self {
        NoiseSpec::Explicit {
            count,
            horizon,
            dim,
            values,
        }
    }
}

/// Validated noise for `count` draws: a seed, or exactly `[count, horizon, max_action_dim]`
/// finite values.
#[derive(Debug, Clone, PartialEq)]
pub enum Noise {
    Seed(u64),
    Explicit(Vec<f32>),
}

impl Noise {
    /// Checks `spec` against `count` draws; `count_rule` says where `count` comes from.
    fn new(
        spec: NoiseSpec,
        count: usize,
        count_rule: &str,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let (got_count, horizon, dim, values) = match spec {
            NoiseSpec::Seed(s) => return Ok(Noise::Seed(s)),
            NoiseSpec::Explicit {
                count,
                horizon,
                dim,
                values,
            } => (count, horizon, dim, values),
        };
        let p = &info.policy;
        let bad = |part, rule: String| invalid(names, Field::Noise(part), rule);
        if got_count != count {
            return Err(bad(
                NoisePart::Count,
                format!("must equal {count_rule} = {count}, got {got_count}"),
            ));
        }
        if horizon != p.horizon {
            return Err(bad(
                NoisePart::Horizon,
                format!(
                    "must equal the model's horizon {}, got {horizon}",
                    p.horizon
                ),
            ));
        }
        if dim != p.max_action_dim {
            return Err(bad(
                NoisePart::Dim,
                format!("must equal max_action_dim {}, got {dim}", p.max_action_dim),
            ));
        }
        let want = count * p.horizon * p.max_action_dim;
        if values.len() != want {
            return Err(bad(
                NoisePart::Values,
                format!(
                    "must hold count*horizon*dim = {count}*{}*{} = {want} values, got {}",
                    p.horizon,
                    p.max_action_dim,
                    values.len()
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(NoisePart::Value(i), "must be finite".into()));
        }
        Ok(Noise::Explicit(values))
    }
}

/// Euler steps: 0 = the model's default, else at most the limit.
fn steps(steps: usize, info: &EngineInfo, names: &dyn FieldNames) -> Result<usize, EngineError> {
    let max = info.limits.max_steps;
    match steps {
        0 => Ok(info.policy.default_steps),
        s if s <= max => Ok(s),
        s => Err(invalid(
            names,
            Field::NumSteps,
            format!("must be in 1..={max} (0 = default), got {s}"),
        )),
    }
}

/// The clutch settings of one Act as a client gives them; `None` and zeros mean the
/// server's default.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClutchOptions {
    /// `None`: the server's default clutch (`GetInfo.default_clutch`).
    pub mode: Option<ClutchMode>,
    pub threshold: Option<f32>,
    pub percentile: Option<f32>,
    pub num_candidates: usize,
    /// Euler steps; 0 = the model's default.
    pub num_steps: usize,
    pub selector: Selector,
    pub symmetric: bool,
}

impl ClutchOptions {
    /// `mode` with the server defaults for everything else.
    pub fn mode(mode: ClutchMode) -> Self {
        ClutchOptions {
            mode: Some(mode),
            ..ClutchOptions::default()
        }
    }
}

/// A validated clutch: the mode resolved against the server's default, AUTO's threshold
/// resolved in the threshold order (`docs/CLUTCH.md#threshold-order`), the candidate count,
/// the Euler steps and the selector resolved against what is loaded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clutch {
    pub mode: ClutchMode,
    /// AUTO's threshold; `None` in NEVER and ALWAYS.
    pub threshold: Option<f32>,
    /// Candidates of a deliberation (also in NEVER, where none is drawn).
    pub candidates: usize,
    pub steps: usize,
    /// `Default` resolved: `Critic` or `Medoid` (`Default` in NEVER).
    pub selector: Selector,
    pub pick: Pick,
}

/// What the request constructors check against: the served policy and limits, the
/// calibration and the server's clutch defaults. `&Engine` gives the served engine's
/// ([`Engine::rules`](super::Engine::rules)); tests and fuzzing build one directly.
#[derive(Debug, Clone, Copy)]
pub struct Rules<'a> {
    pub info: &'a EngineInfo,
    pub calibration: Option<&'a Calibration>,
    pub defaults: ClutchDefaults,
}

impl Clutch {
    pub fn new<'a>(
        options: ClutchOptions,
        rules: impl Into<Rules<'a>>,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let Rules {
            info,
            calibration,
            defaults,
        } = rules.into();
        let ClutchOptions {
            mode,
            threshold,
            percentile,
            num_candidates,
            num_steps,
            selector,
            symmetric,
        } = options;
        check_request(threshold, percentile).map_err(|e| threshold_error(e, names))?;
        let max = info.limits.max_candidates;
        let candidates = match num_candidates {
            0 => info.default_clutch.num_candidates,
            n => n,
        };
        if candidates < 2 || candidates > max {
            return Err(invalid(
                names,
                Field::NumCandidates,
                format!("must be in 2..={max} (0 = default), got {num_candidates}"),
            ));
        }
        let steps = steps(num_steps, info, names)?;
        let mode = mode.unwrap_or(info.default_clutch.mode);
        let (selector, pick) = match (mode, selector, info.critic_loaded) {
            (ClutchMode::Never, _, _) => (Selector::Default, Pick::Medoid),
            (_, Selector::Medoid, _) | (_, Selector::Default, false) => {
                (Selector::Medoid, Pick::Medoid)
            }
            (_, Selector::Critic | Selector::Default, true) => {
                (Selector::Critic, Pick::Critic { symmetric })
            }
            (_, Selector::Critic, false) => {
                return Err(EngineError::FailedPrecondition(format!(
                    "{}: the critic selector needs a critic, and this server has none loaded \
                     (its operator passes `serve --critic DIR`); use the medoid selector",
                    names.name(Field::Selector)
                )))
            }
        };
        let threshold = match mode {
            ClutchMode::Auto => Some(
                resolve_threshold(threshold, percentile, calibration, defaults)
                    .map_err(|e| threshold_error(e, names))?,
            ),
            ClutchMode::Never | ClutchMode::Always => None,
        };
        Ok(Clutch {
            mode,
            threshold,
            candidates,
            steps,
            selector,
            pick,
        })
    }

    /// How many noise rows the step may draw: 1 in NEVER, the candidates otherwise.
    pub fn draws(&self) -> usize {
        match self.mode {
            ClutchMode::Never => 1,
            ClutchMode::Auto | ClutchMode::Always => self.candidates,
        }
    }
}

/// A threshold the clutch cannot use, as the caller hears it, in its front end's names.
fn threshold_error(e: ThresholdError, names: &dyn FieldNames) -> EngineError {
    match e {
        ThresholdError::InvalidThreshold { value } => invalid(
            names,
            Field::Threshold,
            format!("{THRESHOLD_RULE}, got {value}"),
        ),
        ThresholdError::InvalidPercentile { value } => invalid(
            names,
            Field::Percentile,
            format!("{PERCENTILE_RULE}, got {value}"),
        ),
        ThresholdError::PercentileWithoutCalibration { percentile } => {
            EngineError::FailedPrecondition(format!(
                "{} = {percentile} needs a calibration, and this server has none loaded (its \
                 operator passes `serve --calibration FILE`); send a {} instead",
                names.name(Field::Percentile),
                names.name(Field::Threshold)
            ))
        }
        ThresholdError::NoThreshold => EngineError::FailedPrecondition(format!(
            "clutch mode AUTO needs an uncertainty threshold, and this server has no \
             calibration and no default threshold (its operator passes `serve --calibration \
             FILE` or `--default-threshold U`); send a {}, or use mode NEVER or ALWAYS",
            names.name(Field::Threshold)
        )),
        // Checked when the defaults were made (`ClutchDefaults::new`).
        other @ ThresholdError::InvalidServerDefault { .. } => {
            EngineError::FailedPrecondition(other.to_string())
        }
    }
}

/// A validated Act: what one control step runs.
#[derive(Debug, Clone)]
pub struct ActRequest {
    pub(crate) observation: Observation,
    pub(crate) clutch: Clutch,
    pub(crate) noise: Noise,
    pub(crate) keep_context: bool,
    pub(crate) rtc: Option<Rtc>,
}

impl ActRequest {
    /// Validates an observation, its clutch and its noise.
    pub fn new<'a>(
        observation: RawObservation,
        clutch: ClutchOptions,
        noise: NoiseSpec,
        keep_context: bool,
        rules: impl Into<Rules<'a>>,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let rules = rules.into();
        let observation = Observation::new(observation, rules.info, names)?;
        let clutch = Clutch::new(clutch, rules, names)?;
        Self::with(observation, clutch, noise, keep_context, rules.info, names)
    }

    /// From an already validated observation and clutch (a front end that checks its
    /// clutch once per connection).
    pub fn with(
        observation: Observation,
        clutch: Clutch,
        noise: NoiseSpec,
        keep_context: bool,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        // Explicit noise covers every draw of the step: one in NEVER, the candidates
        // otherwise.
        let rule = match clutch.mode {
            ClutchMode::Never => "1 (one sample in mode NEVER)".to_string(),
            _ => format!("{} (the candidates)", names.name(Field::NumCandidates)),
        };
        let noise = Noise::new(noise, clutch.draws(), &rule, info, names)?;
        Ok(ActRequest {
            observation,
            clutch,
            noise,
            keep_context,
            rtc: None,
        })
    }

    /// With real-time chunking: every draw of the step gets the same guidance.
    pub fn with_rtc(mut self, rtc: Option<Rtc>) -> Self {
        self.rtc = rtc;
        self
    }

    pub fn rtc(&self) -> Option<&Rtc> {
        self.rtc.as_ref()
    }

    pub fn clutch(&self) -> &Clutch {
        &self.clutch
    }

    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    pub fn noise(&self) -> &Noise {
        &self.noise
    }

    pub fn keep_context(&self) -> bool {
        self.keep_context
    }
}

/// A validated Prefill.
#[derive(Debug, Clone)]
pub struct PrefillRequest {
    pub(crate) observation: Observation,
}

impl PrefillRequest {
    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    pub fn new(
        observation: RawObservation,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        Ok(PrefillRequest {
            observation: Observation::new(observation, info, names)?,
        })
    }
}

/// A validated Sample.
#[derive(Debug, Clone)]
pub struct SampleRequest {
    pub(crate) context_id: ContextId,
    pub(crate) n: usize,
    pub(crate) steps: usize,
    pub(crate) noise: Noise,
    pub(crate) rtc: Option<Rtc>,
}

impl SampleRequest {
    pub fn context_id(&self) -> &ContextId {
        &self.context_id
    }

    /// Draws.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Euler steps (the model's default resolved).
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn noise(&self) -> &Noise {
        &self.noise
    }

    /// `n` draws with `num_steps` Euler steps (0 = the model's default).
    pub fn new(
        context_id: String,
        n: usize,
        num_steps: usize,
        noise: NoiseSpec,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let context_id = ContextId::new(context_id, names)?;
        let max = info.limits.max_samples;
        if n == 0 || n > max {
            return Err(invalid(
                names,
                Field::NumSamples,
                format!("must be in 1..={max}, got {n}"),
            ));
        }
        let steps = steps(num_steps, info, names)?;
        let noise = Noise::new(noise, n, &names.name(Field::NumSamples), info, names)?;
        Ok(SampleRequest {
            context_id,
            n,
            steps,
            noise,
            rtc: None,
        })
    }

    /// With real-time chunking: every sample gets the same guidance.
    pub fn with_rtc(mut self, rtc: Option<Rtc>) -> Self {
        self.rtc = rtc;
        self
    }

    pub fn rtc(&self) -> Option<&Rtc> {
        self.rtc.as_ref()
    }
}

/// A validated Compare: every chunk has the model's shape and finite values.
#[derive(Debug, Clone)]
pub struct CompareRequest {
    pub(crate) context_id: ContextId,
    pub(crate) count: usize,
    /// `[count, horizon, action_dim]` row-major, robot units.
    pub(crate) a: Vec<f32>,
    pub(crate) b: Vec<f32>,
    pub(crate) symmetric: bool,
}

impl CompareRequest {
    pub fn context_id(&self) -> &ContextId {
        &self.context_id
    }

    /// Pairs.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Chunks `a` and `b`, each `[count, horizon, action_dim]`, robot units.
    pub fn chunks(&self) -> (&[f32], &[f32]) {
        (&self.a, &self.b)
    }

    pub fn new(
        context_id: String,
        pairs: Vec<(Option<ChunkInput>, Option<ChunkInput>)>,
        symmetric: bool,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let context_id = ContextId::new(context_id, names)?;
        if !info.critic_loaded {
            return Err(EngineError::FailedPrecondition(
                "Compare needs a critic, and this server has none loaded (its operator \
                 passes `serve --critic DIR`)"
                    .into(),
            ));
        }
        let max = info.limits.max_pairs;
        let count = pairs.len();
        if count == 0 || count > max {
            return Err(invalid(
                names,
                Field::Pairs,
                format!("must hold 1..={max} pairs, got {count}"),
            ));
        }
        let len = info.policy.horizon * info.policy.action_dim;
        let mut a = Vec::with_capacity(count * len);
        let mut b = Vec::with_capacity(count * len);
        for (index, (ca, cb)) in pairs.into_iter().enumerate() {
            for (chunk, is_b, out) in [(ca, false, &mut a), (cb, true, &mut b)] {
                let field = |part| Field::Pair {
                    index,
                    b: is_b,
                    part,
                };
                let chunk =
                    chunk.ok_or_else(|| invalid(names, field(ChunkPart::Whole), "is required"))?;
                check_chunk(&chunk, ChunkHorizon::Full, info, &|part, rule| {
                    invalid(names, field(part), rule)
                })?;
                out.extend_from_slice(&chunk.values);
            }
        }
        Ok(CompareRequest {
            context_id,
            count,
            a,
            b,
            symmetric,
        })
    }
}

#[cfg(test)]
mod tests {
    // Each rejection is tested once, at the contract, by `tests/validation.rs`'s table (over
    // gRPC, with the proto's field names); here what the constructors resolve, and the two
    // rules that table's server (which has a critic) cannot reach.
    use super::*;
    use crate::engine::fields::PlainNames;

    fn info() -> EngineInfo {
        EngineInfo::example_pi0(1024)
    }

    fn clutch(
        options: ClutchOptions,
        cal: Option<&Calibration>,
        defaults: ClutchDefaults,
    ) -> Result<Clutch, EngineError> {
        let info = info();
        let rules = Rules {
            info: &info,
            calibration: cal,
            defaults,
        };
        Clutch::new(options, rules, &PlainNames)
    }

    #[test]
    fn the_clutch_resolves_zeros_and_its_threshold_against_the_server() {
        let never = ClutchOptions::mode(ClutchMode::Never);
        let none = ClutchDefaults::default();
        let c = clutch(never, None, none).unwrap();
        assert_eq!(
            (c.mode, c.threshold, c.candidates, c.steps, c.draws()),
            (ClutchMode::Never, None, 16, 10, 1)
        );
        // AUTO's threshold: the server's default, the request's own, a percentile of the
        // calibration.
        let auto = ClutchOptions::mode(ClutchMode::Auto);
        let with_default = ClutchDefaults::new(None, Some(2.5)).unwrap();
        assert_eq!(
            clutch(auto, None, with_default).unwrap().threshold,
            Some(2.5)
        );
        let req = ClutchOptions {
            threshold: Some(1.5),
            ..auto
        };
        assert_eq!(clutch(req, None, none).unwrap().threshold, Some(1.5));
        let p = ClutchOptions {
            percentile: Some(50.0),
            ..auto
        };
        let cal = Calibration::from_samples(&[0.0, 100.0], 10, "m").unwrap();
        assert_eq!(
            clutch(p, Some(&cal), none).unwrap().threshold,
            Some(cal.threshold_at(50.0))
        );
        // Without a critic the default selector is MEDOID and the critic one is refused.
        let always = clutch(ClutchOptions::mode(ClutchMode::Always), None, none).unwrap();
        assert_eq!(
            (always.selector, always.pick, always.draws()),
            (Selector::Medoid, Pick::Medoid, 16)
        );
        let critic = ClutchOptions {
            selector: Selector::Critic,
            ..ClutchOptions::mode(ClutchMode::Always)
        };
        assert!(
            matches!(clutch(critic, None, none), Err(EngineError::FailedPrecondition(m)) if m.starts_with("selector:"))
        );
    }

    #[test]
    fn compare_needs_a_critic() {
        let chunk = || ChunkInput {
            horizon: 50,
            action_dim: 7,
            values: vec![0.5; 350],
        };
        let pairs = vec![(Some(chunk()), Some(chunk()))];
        assert!(matches!(
            CompareRequest::new("abc".into(), pairs, false, &info(), &PlainNames),
            Err(EngineError::FailedPrecondition(_))
        ));
    }
}
