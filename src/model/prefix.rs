//! What a family's network and [`Policy`](super::Policy) hand each other: the
//! preprocessed observation, the prefix context one prefill makes, and the block mask of a
//! token sequence.

use candle_core::{Device, Tensor};

use super::decoder::KvCache;
use super::Result;

/// big_vision's mask value: finite, never -inf.
pub const MASK_VALUE: f32 = -2.381_976_3e38;

/// An observation after preprocessing: what `prefill` consumes.
#[derive(Debug, Clone)]
pub struct PreparedObservation {
    /// Per declared camera (config order): CHW `[3, S, S]` in `[-1, 1]`, or `None` if absent.
    pub images: Vec<Option<Vec<f32>>>,
    /// Normalized state, real dims.
    pub state_norm: Vec<f32>,
    /// Valid prompt token ids (no padding).
    pub tokens: Vec<u32>,
}

/// The immutable result of one prefill: the prefix K/V cache of every VLM layer and what
/// the sampler needs from the observation. Any number of `sample` calls may share one.
pub struct PrefixContext {
    pub(super) cache: KvCache,
    /// Normalized state padded to `max_state_dim`, `[max_state_dim]`.
    pub(super) state: Tensor,
    /// Each VLM layer's output hidden states `[P, width]` (only when asked for).
    pub(super) hidden: Vec<Tensor>,
    /// Per VLM layer, the expert's own projection of that layer's prefix K/V where the
    /// family reads the prefix through one (SmolVLA's cross-attention layers), each
    /// `[kv_heads, P, head_dim]`; empty for PI.
    pub(super) expert_kv: Vec<Option<(Tensor, Tensor)>>,
}

impl PrefixContext {
    /// Number of valid prefix tokens (image tokens of present cameras + real text tokens).
    pub fn prefix_tokens(&self) -> usize {
        self.cache.len
    }

    /// Bytes held by this context (K/V cache and features).
    pub fn byte_size(&self) -> usize {
        let pair = |(k, v): &(Tensor, Tensor)| {
            (k.elem_count() + v.elem_count()) * k.dtype().size_in_bytes()
        };
        self.cache.byte_size()
            + self.expert_kv.iter().flatten().map(pair).sum::<usize>()
            + self
                .hidden
                .iter()
                .map(|h| h.elem_count() * h.dtype().size_in_bytes())
                .sum::<usize>()
            + self.state.elem_count() * 4
    }

    /// The normalized state padded to `max_state_dim`.
    pub fn state(&self) -> &Tensor {
        &self.state
    }

    /// The prefix K/V cache.
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }

    /// Each VLM layer's output hidden states over the prefix (empty unless prefilled with
    /// `keep_hidden`).
    pub fn hidden(&self) -> &[Tensor] {
        &self.hidden
    }
}

/// The mask `[n, n]` of a token sequence with big_vision / LeRobot block flags `ar`: token
/// i may attend j iff `cumsum(ar)[j] <= cumsum(ar)[i]` (0, else [`MASK_VALUE`]).
pub(super) fn block_mask(ar: &[bool], dev: &Device) -> Result<Tensor> {
    let cum: Vec<u32> = ar
        .iter()
        .scan(0u32, |c, &a| {
            *c += a as u32;
            Some(*c)
        })
        .collect();
    let n = ar.len();
    let mut m = vec![0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            if cum[j] > cum[i] {
                m[i * n + j] = MASK_VALUE;
            }
        }
    }
    Ok(Tensor::from_vec(m, (n, n), dev)?)
}
