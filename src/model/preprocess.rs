//! Preprocessing an observation: decode, resize-with-pad to the model's image size, CHW in
//! `[-1, 1]`, normalize the state, build the prompt and tokenize it; the result is what
//! `Policy::prefill` consumes. [`Preprocessor`] holds what that needs apart from the
//! weights and is `Send + Sync`, so the engine runs it off the model thread.

use super::image;
use super::processor::{build_prompt, Normalizer, PromptTokenizer};
use super::{ModelError, Pixels, PolicyInfo, PreparedObservation, RawObservation, Result};

/// Preprocessing for one policy, shareable across threads.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    info: PolicyInfo,
    state: Normalizer,
    tokenizer: Option<PromptTokenizer>,
}

impl Preprocessor {
    pub(crate) fn new(
        info: PolicyInfo,
        state: Normalizer,
        tokenizer: Option<PromptTokenizer>,
    ) -> Self {
        Preprocessor {
            info,
            state,
            tokenizer,
        }
    }

    /// The observation as `prefill` takes it.
    pub fn preprocess(&self, obs: &RawObservation) -> Result<PreparedObservation> {
        prepare(&self.info, &self.state, self.tokenizer.as_ref(), obs)
    }
}

/// Prefix tokens a prepared observation holds (the image tokens of the present cameras, the
/// prompt's tokens and what the family adds around them): the valid length of its prefix.
pub fn prefix_tokens(info: &PolicyInfo, obs: &PreparedObservation) -> usize {
    let l = &info.prefix;
    let present = obs.images.iter().flatten().count();
    let empty = (obs.images.len() - present).min(l.empty_cameras);
    present * l.per_camera + empty * l.per_empty_camera + obs.tokens.len() + l.trailing
}

/// Decodes and resizes images, normalizes the state and tokenizes the prompt.
pub(crate) fn prepare(
    info: &PolicyInfo,
    state: &Normalizer,
    tokenizer: Option<&PromptTokenizer>,
    obs: &RawObservation,
) -> Result<PreparedObservation> {
    if obs.state.len() != info.state_dim {
        return Err(ModelError::invalid(
            "observation.state",
            format!(
                "expected {} values, got {}",
                info.state_dim,
                obs.state.len()
            ),
        ));
    }
    if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
        return Err(ModelError::invalid(
            format!("observation.state[{i}]"),
            "must be finite",
        ));
    }
    let mut images: Vec<Option<Vec<f32>>> = vec![None; info.cameras.len()];
    for (i, img) in obs.images.iter().enumerate() {
        let field = format!("observation.images[{i}]");
        let slot = info
            .cameras
            .iter()
            .position(|c| *c == img.camera)
            .ok_or_else(|| {
                ModelError::invalid(
                    format!("{field}.camera"),
                    format!(
                        "unknown camera `{}`; the model's cameras are {:?}",
                        img.camera, info.cameras
                    ),
                )
            })?;
        if images[slot].is_some() {
            return Err(ModelError::invalid(
                format!("{field}.camera"),
                format!("camera `{}` appears more than once", img.camera),
            ));
        }
        let pixels_field = match img.pixels {
            Pixels::Rgb8 { .. } => format!("{field}.rgb8"),
            Pixels::Encoded(_) => format!("{field}.encoded"),
        };
        let decoded = image::decode(&img.pixels, &pixels_field)?;
        let resized =
            image::resize_with_pad_at(&decoded, info.image_size, info.image_size, info.image_pad);
        drop(decoded);
        images[slot] = Some(image::to_chw_signed(&resized));
    }
    if images.iter().all(Option::is_none) {
        return Err(ModelError::invalid(
            "observation.images",
            "at least one camera image is required",
        ));
    }
    let state_norm = state.normalize(&obs.state);
    if let Some(i) = state_norm.iter().position(|v| !v.is_finite()) {
        return Err(ModelError::invalid(
            format!("observation.state[{i}]"),
            "normalizes to a non-finite value (out of range for the checkpoint's stats)",
        ));
    }
    let tokens = if !obs.token_ids.is_empty() {
        if let Some(i) = obs
            .token_ids
            .iter()
            .position(|&t| t as usize >= info.vocab_size)
        {
            return Err(ModelError::invalid(
                format!("observation.token_ids[{i}]"),
                format!("must be below the vocabulary size {}", info.vocab_size),
            ));
        }
        let n = obs.token_ids.len().min(info.tokenizer_max_length);
        obs.token_ids[..n].to_vec()
    } else {
        let tok = tokenizer.ok_or_else(|| {
                ModelError::invalid(
                    "observation.instruction",
                    "this server has no tokenizer (start it with --tokenizer FILE); send token_ids instead",
                )
            })?;
        let prompt = build_prompt(info.kind, &obs.instruction, &state_norm);
        let ids = tok.encode(&prompt)?;
        if let Some(i) = ids.iter().position(|&t| t as usize >= info.vocab_size) {
            return Err(ModelError::invalid(
                    "observation.instruction",
                    format!(
                        "token {i} of the prompt has id {} >= the model's vocabulary {} (is --tokenizer the checkpoint's tokenizer?)",
                        ids[i], info.vocab_size
                    ),
                ));
        }
        ids
    };
    Ok(PreparedObservation {
        images,
        state_norm,
        tokens,
    })
}
