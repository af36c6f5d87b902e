//! The names of a request's fields: [`Field`] (the part of a request a rule is about) and
//! [`FieldNames`], how a front end renders one in its error messages. Every request check
//! of the engine names its field through these.

use super::error::EngineError;

/// The part of a request a rule is about. Front ends render it with [`FieldNames`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// The observation's image list as a whole.
    Images,
    /// Part of the `index`-th image of the observation (in the order given).
    Image {
        index: usize,
        part: ImagePart,
    },
    /// The state vector as a whole.
    State,
    /// One state value.
    StateValue(usize),
    Instruction,
    /// The token id list as a whole.
    TokenIds,
    TokenId(usize),
    Threshold,
    Percentile,
    NumCandidates,
    NumSteps,
    Selector,
    Noise(NoisePart),
    NumSamples,
    ContextId,
    /// The pair list of a Compare.
    Pairs,
    /// Part of chunk `a` (`b == false`) or `b` of pair `index`.
    Pair {
        index: usize,
        b: bool,
        part: ChunkPart,
    },
    /// Part of the real-time chunking settings.
    Rtc(RtcPart),
}

/// Which part of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImagePart {
    Camera,
    Height,
    Width,
    /// Raw HWC RGB8 bytes.
    Rgb8,
    /// A JPEG or PNG file.
    Encoded,
    /// Neither raw nor encoded pixels were given.
    Pixels,
}

/// Which part of explicit noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoisePart {
    Count,
    Horizon,
    Dim,
    Values,
    Value(usize),
}

/// Which part of an action chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkPart {
    Whole,
    Horizon,
    ActionDim,
    Values,
}

/// How a front end names [`Field`]s in its error messages.
pub trait FieldNames {
    fn name(&self, field: Field) -> String;
}

/// Plain names without any transport's nesting (`images[1].camera`, `state[3]`,
/// `num_candidates`): what the offline jobs and the engine's own callers use.
#[derive(Debug, Clone, Copy, Default)]
pub struct PlainNames;

impl FieldNames for PlainNames {
    fn name(&self, field: Field) -> String {
        plain_name(field)
    }
}

/// The plain name of a field (see [`PlainNames`]); front ends build theirs on it.
pub fn plain_name(field: Field) -> String {
    match field {
        Field::Images => "images".into(),
        Field::Image { index, part } => format!("images[{index}]{}", image_part(part)),
        Field::State => "state".into(),
        Field::StateValue(i) => format!("state[{i}]"),
        Field::Instruction => "instruction".into(),
        Field::TokenIds => "token_ids".into(),
        Field::TokenId(i) => format!("token_ids[{i}]"),
        Field::Threshold => "threshold".into(),
        Field::Percentile => "percentile".into(),
        Field::NumCandidates => "num_candidates".into(),
        Field::NumSteps => "num_steps".into(),
        Field::Selector => "selector".into(),
        Field::Noise(part) => format!("noise{}", noise_part(part)),
        Field::NumSamples => "num_samples".into(),
        Field::ContextId => "context_id".into(),
        Field::Pairs => "pairs".into(),
        Field::Pair { index, b, part } => format!(
            "pairs[{index}].{}{}",
            if b { "b" } else { "a" },
            chunk_part(part)
        ),
        Field::Rtc(part) => format!("rtc.{}", rtc_part(part)),
    }
}

/// `.camera`, `.height`, ... (empty for none).
pub fn image_part(part: ImagePart) -> &'static str {
    match part {
        ImagePart::Camera => ".camera",
        ImagePart::Height => ".height",
        ImagePart::Width => ".width",
        ImagePart::Rgb8 => ".rgb8",
        ImagePart::Encoded => ".encoded",
        ImagePart::Pixels => ".pixels",
    }
}

/// `.count`, `.values[3]`, ...
pub fn noise_part(part: NoisePart) -> String {
    match part {
        NoisePart::Count => ".count".into(),
        NoisePart::Horizon => ".horizon".into(),
        NoisePart::Dim => ".dim".into(),
        NoisePart::Values => ".values".into(),
        NoisePart::Value(i) => format!(".values[{i}]"),
    }
}

/// `.horizon`, `.action_dim`, `.values` (empty for the whole chunk).
pub fn chunk_part(part: ChunkPart) -> &'static str {
    match part {
        ChunkPart::Whole => "",
        ChunkPart::Horizon => ".horizon",
        ChunkPart::ActionDim => ".action_dim",
        ChunkPart::Values => ".values",
    }
}

pub(crate) fn invalid(
    names: &dyn FieldNames,
    field: Field,
    rule: impl Into<String>,
) -> EngineError {
    EngineError::invalid(names.name(field), rule)
}

/// Which part of an `rtc`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtcPart {
    PrevChunk(ChunkPart),
    InferenceDelay,
    ExecutionHorizon,
    Schedule,
    MaxGuidanceWeight,
    ExecutedSteps,
    ControlPeriod,
}

/// `prev_chunk.values`, `inference_delay`, ... (without the `rtc.` a front end adds).
pub fn rtc_part(part: RtcPart) -> String {
    match part {
        RtcPart::PrevChunk(p) => format!("prev_chunk{}", chunk_part(p)),
        RtcPart::InferenceDelay => "inference_delay".into(),
        RtcPart::ExecutionHorizon => "execution_horizon".into(),
        RtcPart::Schedule => "schedule".into(),
        RtcPart::MaxGuidanceWeight => "max_guidance_weight".into(),
        RtcPart::ExecutedSteps => "executed_steps".into(),
        RtcPart::ControlPeriod => "control_period_s".into(),
    }
}
