//! [`Policy`]: a loaded checkpoint and the four steps of its request path.
//!
//! Invariant: the prefix holds only valid tokens. LeRobot pads the prompt and masks the
//! padding (and absent cameras) out of every attention with a large finite negative, so
//! those tokens change nothing that is read; we drop them instead of computing them, which
//! gives the same actions with less work. Positions are then simply `0..P` for the prefix
//! and `P..` for the suffix, as LeRobot's `cumsum(pad) - 1`.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::{keys, ArchConfig, LeRobotConfig, Sidecar};
use super::gemma::{Gemma, KvCache};
use super::layers::{sincos_time, Linear};
use super::placement::Placement;
use super::processor::{Normalizers, PromptTokenizer};
use super::siglip::Siglip;
use super::weights::Weights;
use super::{ModelError, PolicyInfo, PolicyKind, RawObservation, Result};

/// big_vision's mask value: finite, never -inf.
pub const MASK_VALUE: f32 = -2.381_976_3e38;

/// Options for [`Policy::load`].
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// A `tokenizer.json` to use instead of the one in the checkpoint directory.
    pub tokenizer: Option<PathBuf>,
    /// Device and precision (default: CPU, f32).
    pub placement: Placement,
}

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
    cache: KvCache,
    /// Normalized state padded to `max_state_dim`, `[max_state_dim]`.
    state: Tensor,
    /// Each VLM layer's output hidden states `[P, width]` (only when asked for).
    hidden: Vec<Tensor>,
}

impl PrefixContext {
    /// Number of valid prefix tokens (image tokens of present cameras + real text tokens).
    pub fn prefix_tokens(&self) -> usize {
        self.cache.len
    }

    /// Bytes held by this context (K/V cache and features).
    pub fn byte_size(&self) -> usize {
        self.cache.byte_size()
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

enum Head {
    Pi0 {
        state_proj: Linear,
        mlp_in: Linear,
        mlp_out: Linear,
        /// The suffix mask: the state token (its own block) cannot see the actions.
        suffix_bias: Tensor,
    },
    Pi05 {
        time_in: Linear,
        time_out: Linear,
    },
}

/// A loaded PI0 / PI0.5 policy.
pub struct Policy {
    info: PolicyInfo,
    arch: ArchConfig,
    siglip: Siglip,
    vlm: Gemma,
    expert: Gemma,
    embed: Tensor,
    embed_scale: f64,
    action_in: Linear,
    action_out: Linear,
    head: Head,
    norms: Normalizers,
    tokenizer: Option<PromptTokenizer>,
    fingerprint: String,
    placement: Placement,
}

fn block_mask(ar: &[bool], dev: &Device) -> Result<Tensor> {
    // big_vision: token i may attend j iff cumsum(ar)[j] <= cumsum(ar)[i].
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

impl Policy {
    /// Loads a LeRobot checkpoint directory.
    pub fn load(dir: &Path, opts: &LoadOptions) -> Result<Self> {
        let cfg = LeRobotConfig::load(dir)?;
        let sidecar = Sidecar::load(dir)?;
        let weights = Weights::load_on(&dir.join("model.safetensors"), &opts.placement)?;
        Self::from_parts(dir, &cfg, sidecar.as_ref(), &weights, opts)
    }

    /// Builds a policy from an already read config and weights (the loader's seam, also
    /// used by tests that rewrite a checkpoint's tensors).
    pub fn from_parts(
        dir: &Path,
        cfg: &LeRobotConfig,
        sidecar: Option<&Sidecar>,
        w: &Weights,
        opts: &LoadOptions,
    ) -> Result<Self> {
        let arch = ArchConfig::infer(cfg, sidecar, w, dir)?;
        let kind = arch.kind;
        let state_dim = cfg.state_dim(dir)?;
        let action_dim = cfg.action_dim(dir)?;
        if state_dim > arch.max_state_dim || action_dim > arch.max_action_dim {
            return Err(ModelError::Checkpoint {
                path: dir.join("config.json"),
                msg: format!(
                    "state dim {state_dim} / action dim {action_dim} exceed max_state_dim {} / max_action_dim {}",
                    arch.max_state_dim, arch.max_action_dim
                ),
            });
        }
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
        let image_size = cfg
            .image_resolution
            .as_ref()
            .and_then(|r| r.first().copied())
            .unwrap_or(arch.vision.image_size);
        if image_size != arch.vision.image_size {
            return Err(ModelError::Checkpoint {
                path: dir.join("config.json"),
                msg: format!(
                    "image_resolution {image_size} does not match the SigLIP position grid ({} px)",
                    arch.vision.image_size
                ),
            });
        }
        let (vw, ew) = (arch.vlm.width, arch.expert.width);
        let siglip = Siglip::load(w, &arch.vision, vw)?;
        let vlm = Gemma::load(w, keys::VLM, &arch.vlm, false)?;
        let expert = Gemma::load(w, keys::EXPERT, &arch.expert, kind == PolicyKind::Pi05)?;
        let embed = w.get(
            &format!("{}.embed_tokens.weight", keys::VLM),
            &[arch.vocab_size, vw],
        )?;
        let (pa, ps) = (arch.max_action_dim, arch.max_state_dim);
        let action_in = Linear::load(w, "action_in_proj", pa, ew, true)?;
        let action_out = Linear::load(w, "action_out_proj", ew, pa, true)?;
        let head = match kind {
            PolicyKind::Pi0 => Head::Pi0 {
                state_proj: Linear::load(w, "state_proj", ps, ew, true)?,
                mlp_in: Linear::load(w, "action_time_mlp_in", 2 * ew, ew, true)?,
                mlp_out: Linear::load(w, "action_time_mlp_out", ew, ew, true)?,
                // ar = [1, 1, 0, ...]: the state token, then the action block.
                suffix_bias: block_mask(
                    &(0..=arch.horizon).map(|i| i < 2).collect::<Vec<_>>(),
                    &w.placement().device,
                )?,
            },
            PolicyKind::Pi05 => Head::Pi05 {
                time_in: Linear::load(w, "time_mlp_in", ew, ew, true)?,
                time_out: Linear::load(w, "time_mlp_out", ew, ew, true)?,
            },
        };
        let norms = Normalizers::load(dir, state_dim, action_dim)?;
        let max_len = cfg.tokenizer_max_length.unwrap_or(match kind {
            PolicyKind::Pi0 => 48,
            PolicyKind::Pi05 => 200,
        });
        let tok_path = opts
            .tokenizer
            .clone()
            .unwrap_or_else(|| dir.join("tokenizer.json"));
        let tokenizer = if tok_path.exists() {
            Some(PromptTokenizer::load(&tok_path, max_len)?)
        } else if opts.tokenizer.is_some() {
            return Err(ModelError::Io {
                path: tok_path,
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "tokenizer not found"),
            });
        } else {
            None
        };
        let info = PolicyInfo {
            kind,
            cameras,
            state_dim,
            action_dim,
            horizon: arch.horizon,
            max_state_dim: ps,
            max_action_dim: pa,
            default_steps: cfg.num_inference_steps,
            image_size,
            vocab_size: arch.vocab_size,
            tokenizer_max_length: max_len,
        };
        Ok(Policy {
            info,
            embed_scale: (vw as f64).sqrt(),
            arch,
            siglip,
            vlm,
            expert,
            embed,
            action_in,
            action_out,
            head,
            norms,
            tokenizer,
            fingerprint: w.fingerprint(),
            placement: w.placement().clone(),
        })
    }

    /// The device and precision this policy computes on.
    pub fn placement(&self) -> &Placement {
        &self.placement
    }

    /// The device the policy runs on.
    pub fn device(&self) -> &Device {
        &self.placement.device
    }

    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// The inferred architecture.
    pub fn arch(&self) -> &ArchConfig {
        &self.arch
    }

    /// A fingerprint of the checkpoint's tensor names and shapes.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// Whether a tokenizer is loaded (otherwise clients must send token ids).
    pub fn has_tokenizer(&self) -> bool {
        self.tokenizer.is_some()
    }

    /// Decodes and resizes images, normalizes the state and tokenizes the prompt
    /// ([`super::preprocess`]).
    pub fn preprocess(&self, obs: &RawObservation) -> Result<PreparedObservation> {
        super::preprocess::prepare(&self.info, &self.norms.state, self.tokenizer.as_ref(), obs)
    }

    /// What preprocessing needs, apart from the weights: it is `Send + Sync`, so the
    /// engine preprocesses off the model thread.
    pub fn preprocessor(&self) -> super::preprocess::Preprocessor {
        super::preprocess::Preprocessor::new(
            self.info.clone(),
            self.norms.state.clone(),
            self.tokenizer.clone(),
        )
    }

    /// The prefix embeddings `[P, width]`: image tokens of each present camera in config
    /// order, then the language embeddings scaled by sqrt(width).
    pub fn embed_prefix(&self, obs: &PreparedObservation) -> Result<Tensor> {
        let present: Vec<&[f32]> = obs.images.iter().flatten().map(|v| v.as_slice()).collect();
        let w = self.arch.vlm.width;
        let img = self.siglip.forward(&present)?;
        let img = img.reshape((present.len() * self.arch.vision.num_patches, w))?;
        if obs.tokens.is_empty() {
            return Ok(img);
        }
        let ids = Tensor::new(obs.tokens.as_slice(), self.device())?;
        let lang = (self.embed.index_select(&ids, 0)? * self.embed_scale)?;
        Ok(Tensor::cat(&[&img.to_dtype(lang.dtype())?, &lang], 0)?)
    }

    /// Runs SigLIP and the VLM once over the prefix.
    pub fn prefill(&self, obs: &PreparedObservation) -> Result<PrefixContext> {
        self.prefill_with(obs, false)
    }

    /// Like [`Policy::prefill`]; with `keep_hidden` the context also keeps each VLM
    /// layer's hidden states (the critic's raw features). The K/V cache is the same.
    pub fn prefill_with(
        &self,
        obs: &PreparedObservation,
        keep_hidden: bool,
    ) -> Result<PrefixContext> {
        let x = self.embed_prefix(obs)?;
        let (cache, hidden) = self.vlm.prefill(&x, keep_hidden)?;
        let mut state = obs.state_norm.clone();
        state.resize(self.info.max_state_dim, 0.0);
        Ok(PrefixContext {
            cache,
            state: Tensor::from_vec(state, self.info.max_state_dim, self.device())?,
            hidden,
        })
    }

    /// Runs `tokens` `[T, vlm_width]` through the VLM as an extra block after the prefix
    /// (they attend to every prefix token and to each other; the prefix and the action
    /// expert never attend to them) and returns each layer's output `[T, vlm_width]`.
    /// This is how the critic's learnable queries read the context.
    pub fn vlm_block_hidden(&self, ctx: &PrefixContext, tokens: &Tensor) -> Result<Vec<Tensor>> {
        let hidden = self
            .vlm
            .block_hidden(&tokens.unsqueeze(0)?, &ctx.cache, ctx.cache.len)?;
        hidden.into_iter().map(|h| Ok(h.squeeze(0)?)).collect()
    }

    /// The velocity `v(x, t)` `[n, H, max_action_dim]` for `x` of the same shape.
    pub fn velocity(&self, ctx: &PrefixContext, x: &Tensor, t: f32) -> Result<Tensor> {
        let (n, h, _) = x.dims3()?;
        let ew = self.arch.expert.width;
        let temb = sincos_time(
            t,
            ew,
            self.arch.min_period,
            self.arch.max_period,
            self.device(),
        )?;
        let actions = self.action_in.forward(x)?;
        let p = ctx.cache.len;
        let out = match &self.head {
            Head::Pi0 {
                state_proj,
                mlp_in,
                mlp_out,
                suffix_bias,
            } => {
                let state = state_proj.forward(&ctx.state.unsqueeze(0)?)?;
                let temb = temb.reshape((1, 1, ew))?.broadcast_as((n, h, ew))?;
                let at = Tensor::cat(&[&actions, &temb], 2)?;
                let at = mlp_out.forward(&candle_nn::ops::silu(&mlp_in.forward(&at)?)?)?;
                let state = state.reshape((1, 1, ew))?.broadcast_as((n, 1, ew))?;
                let suffix = Tensor::cat(&[&state, &at], 1)?;
                let y =
                    self.expert
                        .forward_suffix(&suffix, &ctx.cache, p, Some(suffix_bias), None)?;
                y.narrow(1, 1, h)?
            }
            Head::Pi05 { time_in, time_out } => {
                let cond = candle_nn::ops::silu(&time_in.forward(&temb.unsqueeze(0)?)?)?;
                let cond = candle_nn::ops::silu(&time_out.forward(&cond)?)?.squeeze(0)?;
                let m = self.expert.modulation(&cond)?;
                // ar = [1, 0, 0, ...]: the 50 action tokens attend to each other freely.
                self.expert
                    .forward_suffix(&actions, &ctx.cache, p, None, Some(&m))?
            }
        };
        self.action_out.forward(&out.contiguous()?)
    }

    /// Draws `n` action chunks from one context with the given initial noise
    /// (`[n, horizon, max_action_dim]`, row-major) and `steps` Euler steps.
    /// Returns normalized, padded actions `[n, horizon, max_action_dim]`.
    pub fn sample(
        &self,
        ctx: &PrefixContext,
        noise: &[f32],
        n: usize,
        steps: usize,
    ) -> Result<Vec<f32>> {
        let (h, d) = (self.info.horizon, self.info.max_action_dim);
        if noise.len() != n * h * d || n == 0 {
            return Err(ModelError::invalid(
                "noise",
                format!("expected {n} x {h} x {d} values, got {}", noise.len()),
            ));
        }
        if steps == 0 {
            return Err(ModelError::invalid("num_steps", "must be at least 1"));
        }
        // The noise comes from the host, so every device draws the same samples.
        let mut x = Tensor::from_slice(noise, (n, h, d), self.device())?;
        // LeRobot: dt = -1/steps; t = 1 + k*dt (a Python float, then an f32 tensor).
        let dt = -1.0f64 / steps as f64;
        let dt32 = dt as f32 as f64;
        for k in 0..steps {
            let t = (1.0 + k as f64 * dt) as f32;
            let v = self.velocity(ctx, &x, t)?;
            x = (x + (v * dt32)?)?;
        }
        Ok(x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Slices padded normalized actions `[n, H, max_action_dim]` to the real action dims:
    /// `[n, H, action_dim]`, still normalized (the space DTW and the critic work in).
    pub fn slice_actions(&self, padded: &[f32], n: usize) -> Vec<f32> {
        let h = self.info.horizon;
        let (pd, ad) = (self.info.max_action_dim, self.info.action_dim);
        let mut out = Vec::with_capacity(n * h * ad);
        for row in padded.chunks_exact(pd).take(n * h) {
            out.extend_from_slice(&row[..ad]);
        }
        out
    }

    /// Unnormalizes sliced actions `[n, H, action_dim]` into the robot's units.
    pub fn unnormalize_actions(&self, sliced: &[f32]) -> Vec<f32> {
        self.norms.action.unnormalize(sliced)
    }

    /// Normalizes real-unit actions `[.., action_dim]` (used by Compare and curation).
    pub fn normalize_actions(&self, real: &[f32]) -> Vec<f32> {
        self.norms.action.normalize(real)
    }
}
