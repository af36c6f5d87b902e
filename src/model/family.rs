//! Where a policy family plugs in. [`Policy`](super::Policy) is the one type the engine
//! and the jobs use; it holds what every family shares (normalizers, tokenizer, the
//! description clients get) and a family's network behind [`Network`]. `registry.rs`
//! picks the family's loader from `config.json`'s `type`.
//!
//! A new family touches: [`PolicyKind`](super::PolicyKind) (its name), `load` and
//! `default_tokenizer_max_length` in `registry.rs`, a module of its own beside `pi.rs` /
//! `smolvla.rs` implementing [`Network`], its prompt rule in
//! [`super::processor::build_prompt`], and `make_tiny` if it gets a generator. The engine,
//! the scheduler, the clutch, RTC, the critic and the front ends do not change.

use std::path::Path;

use candle_core::{Device, Tensor};

use super::config::{DecoderDims, LeRobotConfig, Sidecar};
use super::decoder::Decoder;
use super::layers::sincos_time;
use super::prefix::{PrefixContext, PreparedObservation};
use super::processor::PromptTokenizer;
use super::weights::Weights;
use super::{ModelError, PolicyInfo, Result};

/// What differs between families: how an observation becomes a prefix and its K/V cache,
/// and how the expert turns `(x_t, t)` into a velocity over that cache. Everything else
/// (preprocessing rules, normalization, Euler steps, RTC guidance, slicing) is shared and
/// lives in [`super::Policy`], configured by the family's [`PolicyInfo`].
pub trait Network: Send + Sync {
    /// The VLM's dims (the critic reads its per-layer features).
    fn vlm_dims(&self) -> &DecoderDims;

    /// Each observation's prefix embeddings `[P_i, vlm_width]`, valid tokens only.
    fn embed_prefix_batch(&self, obs: &[&PreparedObservation]) -> Result<Vec<Tensor>>;

    /// One context per observation (`obs` not empty), batched as the family can; with
    /// `keep_hidden` each context keeps every VLM layer's output over its prefix.
    fn prefill_batch(
        &self,
        obs: &[&PreparedObservation],
        keep_hidden: bool,
    ) -> Result<Vec<PrefixContext>>;

    /// Every VLM layer's output `[T, vlm_width]` for `tokens` `[T, vlm_width]` run as an
    /// extra block after `ctx`'s prefix (the critic's learnable queries).
    fn vlm_block_hidden(&self, ctx: &PrefixContext, tokens: &Tensor) -> Result<Vec<Tensor>>;

    /// The velocity of every group `(context, x [n_g, H, max_action_dim], t)` (not empty,
    /// shapes checked by the caller), one tensor per group.
    fn velocity_groups(&self, groups: &[(&PrefixContext, &Tensor, f32)]) -> Result<Vec<Tensor>>;
}

/// What a family's loader reads.
pub struct Source<'a> {
    pub dir: &'a Path,
    pub cfg: &'a LeRobotConfig,
    pub sidecar: Option<&'a Sidecar>,
    pub weights: &'a Weights,
    pub tokenizer: Option<&'a PromptTokenizer>,
    pub tokenizer_max_length: usize,
}

/// A loaded network and the description of the policy it is.
pub struct Loaded {
    pub net: Box<dyn Network>,
    pub info: PolicyInfo,
}

/// The short camera names (`observation.images.<name>`) in config order; at least one.
pub fn camera_names(cfg: &LeRobotConfig, dir: &Path) -> Result<Vec<String>> {
    let cameras: Vec<String> = cfg
        .camera_keys()
        .iter()
        .map(|k| {
            k.strip_prefix("observation.images.")
                .unwrap_or(k)
                .to_string()
        })
        .collect();
    if cameras.is_empty() {
        return Err(ModelError::Checkpoint {
            path: dir.join("config.json"),
            msg: "no VISUAL input features (observation.images.*)".into(),
        });
    }
    Ok(cameras)
}

/// `t`'s part `first..first+len` of an optional tensor (along dim 0), `None` when empty.
pub(super) fn part(t: &Option<Tensor>, first: usize, len: usize) -> Result<Option<Tensor>> {
    Ok(match t {
        Some(t) if len > 0 => Some(if len == t.dim(0)? {
            t.clone()
        } else {
            t.narrow(0, first, len)?
        }),
        _ => None,
    })
}

/// The images of every present camera of every observation, in order (what one batched
/// vision-tower pass takes).
pub(super) fn present_images<'a>(obs: &[&'a PreparedObservation]) -> Vec<&'a [f32]> {
    obs.iter()
        .flat_map(|o| o.images.iter().flatten().map(|v| v.as_slice()))
        .collect()
}

/// The token embeddings `[sum T_i, width]` of every observation's prompt, scaled by
/// `scale` (sqrt(width) for every family so far); `None` when no observation has a token.
pub(super) fn prompt_embeddings(
    embed: &Tensor,
    scale: f64,
    obs: &[&PreparedObservation],
) -> Result<Option<Tensor>> {
    let ids: Vec<u32> = obs.iter().flat_map(|o| o.tokens.iter().copied()).collect();
    if ids.is_empty() {
        return Ok(None);
    }
    let ids = Tensor::new(ids.as_slice(), embed.device())?;
    Ok(Some((embed.index_select(&ids, 0)? * scale)?))
}

/// The normalized state padded to `max_state_dim`, `[max_state_dim]`.
pub(super) fn padded_state(
    o: &PreparedObservation,
    max_state_dim: usize,
    dev: &Device,
) -> Result<Tensor> {
    let mut state = o.state_norm.clone();
    state.resize(max_state_dim, 0.0);
    Ok(Tensor::from_vec(state, max_state_dim, dev)?)
}

/// The groups' row counts, their sum, and their rows `x` concatenated along the batch (one
/// group: itself).
pub(super) fn group_rows(
    groups: &[(&PrefixContext, &Tensor, f32)],
) -> Result<(Vec<usize>, usize, Tensor)> {
    let rows: Vec<usize> = groups
        .iter()
        .map(|g| g.1.dim(0))
        .collect::<candle_core::Result<_>>()?;
    let x = if groups.len() == 1 {
        groups[0].1.clone()
    } else {
        Tensor::cat(&groups.iter().map(|g| g.1).collect::<Vec<_>>(), 0)?
    };
    let r = rows.iter().sum();
    Ok((rows, r, x))
}

/// [`Network::vlm_block_hidden`] of a family whose VLM is a [`Decoder`].
pub(super) fn decoder_block_hidden(
    vlm: &Decoder,
    ctx: &PrefixContext,
    tokens: &Tensor,
) -> Result<Vec<Tensor>> {
    let hidden = vlm.block_hidden(&tokens.unsqueeze(0)?, &ctx.cache, ctx.cache.len)?;
    hidden.into_iter().map(|h| Ok(h.squeeze(0)?)).collect()
}

/// Each group's sin-cos time embedding, `[G, dim]`.
pub(super) fn time_embeddings(
    groups: &[(&PrefixContext, &Tensor, f32)],
    dim: usize,
    min_period: f64,
    max_period: f64,
    dev: &Device,
) -> Result<Tensor> {
    let temb = groups
        .iter()
        .map(|g| sincos_time(g.2, dim, min_period, max_period, dev))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::stack(&temb, 0)?)
}

/// The group index of every row, `[R]` u32.
pub(super) fn row_groups(rows: &[usize], dev: &Device) -> Result<Tensor> {
    let of_row: Vec<u32> = rows
        .iter()
        .enumerate()
        .flat_map(|(g, &n)| std::iter::repeat_n(g as u32, n))
        .collect();
    Ok(Tensor::new(of_row.as_slice(), dev)?)
}

/// `v` `[R, ..]` cut back into the groups' rows.
pub(super) fn split_rows(v: Tensor, rows: &[usize]) -> Result<Vec<Tensor>> {
    if rows.len() == 1 {
        return Ok(vec![v]);
    }
    let mut first = 0;
    rows.iter()
        .map(|&n| {
            let part = v.narrow(0, first, n)?;
            first += n;
            Ok(part)
        })
        .collect()
}
