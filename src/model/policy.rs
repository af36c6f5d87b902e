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
use super::gemma::{Gemma, KvCache, StepModulation, SuffixGroup};
use super::layers::{sincos_time, Linear};
use super::placement::Placement;
use super::processor::{Normalizers, PromptTokenizer};
use super::rtc::{Guidance, RtcConfig};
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

/// A group of sampling rows that share one context, time and step count: the unit of
/// [`Policy::euler_step`]. Make one with [`Policy::step_group`].
pub struct StepGroup<'a> {
    /// The prefix the rows read.
    pub ctx: &'a PrefixContext,
    /// The rows' current `x_t`, `[n, horizon, max_action_dim]` f32 on the policy's device.
    pub x: Tensor,
    /// Euler steps taken so far (`0..=steps`).
    pub k: usize,
    /// The group's number of Euler steps.
    pub steps: usize,
    /// Optional real-time-chunking guidance.
    pub guidance: Option<&'a Guidance>,
}

impl StepGroup<'_> {
    /// The flow time of the next step, LeRobot's Python float `1 + k * (-1/steps)`.
    pub fn time(&self) -> f64 {
        1.0 + self.k as f64 * (-1.0 / self.steps as f64)
    }

    /// [`StepGroup::time`] as the f32 the model sees.
    pub fn t(&self) -> f32 {
        self.time() as f32
    }

    /// Whether all `steps` were taken.
    pub fn is_done(&self) -> bool {
        self.k >= self.steps
    }

    /// The number of rows.
    pub fn rows(&self) -> usize {
        self.x.dims().first().copied().unwrap_or(0)
    }

    /// The rows' current values, `[n, horizon, max_action_dim]` row-major: the normalized,
    /// padded actions once [`StepGroup::is_done`].
    pub fn actions(&self) -> Result<Vec<f32>> {
        Ok(self
            .x
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    }

    /// [`StepGroup::actions`], consuming the group.
    pub fn into_actions(self) -> Result<Vec<f32>> {
        self.actions()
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
        let mut all = self.embed_prefix_batch(&[obs])?;
        Ok(all.pop().expect("one observation, one prefix"))
    }

    /// [`Policy::embed_prefix`] of several observations: SigLIP runs once over all their
    /// images, the token embedding once over all their tokens.
    pub fn embed_prefix_batch(&self, obs: &[&PreparedObservation]) -> Result<Vec<Tensor>> {
        let present: Vec<&[f32]> = obs
            .iter()
            .flat_map(|o| o.images.iter().flatten().map(|v| v.as_slice()))
            .collect();
        let w = self.arch.vlm.width;
        let np = self.arch.vision.num_patches;
        let img = if present.is_empty() {
            None
        } else {
            let img = self.siglip.forward(&present)?;
            Some(img.reshape((present.len() * np, w))?)
        };
        let ids: Vec<u32> = obs.iter().flat_map(|o| o.tokens.iter().copied()).collect();
        let lang = if ids.is_empty() {
            None
        } else {
            let ids = Tensor::new(ids.as_slice(), self.device())?;
            Some((self.embed.index_select(&ids, 0)? * self.embed_scale)?)
        };
        let (mut first_img, mut first_tok) = (0, 0);
        let mut out = Vec::with_capacity(obs.len());
        for o in obs {
            let cams = o.images.iter().flatten().count();
            let part = |t: &Option<Tensor>, first: usize, len: usize| -> Result<Option<Tensor>> {
                Ok(match t {
                    Some(t) if len > 0 => Some(if len == t.dim(0)? {
                        t.clone()
                    } else {
                        t.narrow(0, first, len)?
                    }),
                    _ => None,
                })
            };
            let img_o = part(&img, first_img * np, cams * np)?;
            let lang_o = part(&lang, first_tok, o.tokens.len())?;
            first_img += cams;
            first_tok += o.tokens.len();
            out.push(match (img_o, lang_o) {
                (Some(img), Some(lang)) => Tensor::cat(&[&img.to_dtype(lang.dtype())?, &lang], 0)?,
                (Some(img), None) => img,
                (None, Some(lang)) => lang,
                (None, None) => {
                    return Err(ModelError::invalid(
                        "observation",
                        "nothing to prefill: no image and no token",
                    ))
                }
            });
        }
        Ok(out)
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
        let mut all = self.prefill_batch(&[obs], keep_hidden)?;
        Ok(all.pop().expect("one observation, one context"))
    }

    /// [`Policy::prefill_with`] of several observations (of any valid lengths) in one pass:
    /// SigLIP over all their images as one batch, the VLM's norms and linear layers over
    /// the concatenation of all their valid tokens as one matrix, attention and RoPE per
    /// observation (no padding is computed). Each context equals its observation prefilled
    /// alone up to the linear layers' summation order (within 1e-5 on K/V and actions; see
    /// `tests/batched.rs`) and owns its tensors.
    pub fn prefill_batch(
        &self,
        obs: &[&PreparedObservation],
        keep_hidden: bool,
    ) -> Result<Vec<PrefixContext>> {
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        let xs = self.embed_prefix_batch(obs)?;
        let refs: Vec<&Tensor> = xs.iter().collect();
        let done = self.vlm.prefill_batch(&refs, keep_hidden)?;
        obs.iter()
            .zip(done)
            .map(|(o, (cache, hidden))| {
                let mut state = o.state_norm.clone();
                state.resize(self.info.max_state_dim, 0.0);
                Ok(PrefixContext {
                    cache,
                    state: Tensor::from_vec(state, self.info.max_state_dim, self.device())?,
                    hidden,
                })
            })
            .collect()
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
        let mut all = self.velocity_groups(&[(ctx, x, t)])?;
        Ok(all.pop().expect("one group, one velocity"))
    }

    /// [`Policy::velocity`] of several groups `(context, x [n_g, H, max_action_dim], t)` in
    /// one pass: the suffix tokens of all groups go through the action projections, the
    /// time MLPs and every linear layer of the expert as one matrix; each group attends to
    /// its own prefix K/V at its own positions, with its own time (PI0: the time embedding
    /// concatenated to its rows; PI0.5: its adaRMS modulation) and, for PI0, its own state
    /// token. Returns one velocity per group.
    pub fn velocity_groups(
        &self,
        groups: &[(&PrefixContext, &Tensor, f32)],
    ) -> Result<Vec<Tensor>> {
        let Some(&(_, x0, _)) = groups.first() else {
            return Ok(Vec::new());
        };
        let (_, h, d) = x0.dims3()?;
        let mut rows = Vec::with_capacity(groups.len());
        for (_, x, _) in groups {
            let (n, hx, dx) = x.dims3()?;
            if (hx, dx) != (h, d) || n == 0 {
                return Err(ModelError::invalid(
                    "x",
                    format!(
                        "every group needs [n >= 1, {h}, {d}] rows, got {:?}",
                        x.dims()
                    ),
                ));
            }
            rows.push(n);
        }
        let r: usize = rows.iter().sum();
        let x = if groups.len() == 1 {
            x0.clone()
        } else {
            Tensor::cat(&groups.iter().map(|g| g.1).collect::<Vec<_>>(), 0)?
        };
        let ew = self.arch.expert.width;
        let temb = groups
            .iter()
            .map(|g| {
                sincos_time(
                    g.2,
                    ew,
                    self.arch.min_period,
                    self.arch.max_period,
                    self.device(),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let temb = Tensor::stack(&temb, 0)?; // [G, ew]
        let actions = self.action_in.forward(&x)?;
        let suffix_groups: Vec<SuffixGroup<'_>> = groups
            .iter()
            .zip(&rows)
            .map(|((ctx, _, _), &n)| SuffixGroup {
                cache: &ctx.cache,
                start: ctx.cache.len,
                rows: n,
            })
            .collect();
        let out = match &self.head {
            Head::Pi0 {
                state_proj,
                mlp_in,
                mlp_out,
                suffix_bias,
            } => {
                // Each row's group, to give it its group's time embedding and state token.
                let of_row: Vec<u32> = rows
                    .iter()
                    .enumerate()
                    .flat_map(|(g, &n)| std::iter::repeat_n(g as u32, n))
                    .collect();
                let of_row = Tensor::new(of_row.as_slice(), self.device())?;
                let temb = temb
                    .index_select(&of_row, 0)?
                    .unsqueeze(1)?
                    .broadcast_as((r, h, ew))?;
                let at = Tensor::cat(&[&actions, &temb], 2)?;
                let at = mlp_out.forward(&candle_nn::ops::silu(&mlp_in.forward(&at)?)?)?;
                let states: Vec<&Tensor> = groups.iter().map(|g| &g.0.state).collect();
                let state = state_proj.forward(&Tensor::stack(&states, 0)?)?; // [G, ew]
                let state = state.index_select(&of_row, 0)?.unsqueeze(1)?;
                let suffix = Tensor::cat(&[&state, &at], 1)?;
                let y = self.expert.forward_suffix_groups(
                    &suffix,
                    &suffix_groups,
                    Some(suffix_bias),
                    None,
                )?;
                y.narrow(1, 1, h)?
            }
            Head::Pi05 { time_in, time_out } => {
                let cond = candle_nn::ops::silu(&time_in.forward(&temb)?)?;
                let cond = candle_nn::ops::silu(&time_out.forward(&cond)?)?;
                let mods = self.expert.modulation_groups(&cond)?;
                let mods: Vec<&StepModulation> = mods.iter().collect();
                // ar = [1, 0, 0, ...]: the 50 action tokens attend to each other freely.
                self.expert
                    .forward_suffix_groups(&actions, &suffix_groups, None, Some(&mods))?
            }
        };
        let v = self.action_out.forward(&out.contiguous()?)?;
        if groups.len() == 1 {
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

    /// A group of `n` sampling rows on `ctx` at the start of its integration (step 0 of
    /// `steps`), from the initial noise `[n, horizon, max_action_dim]` (row-major), with
    /// optional RTC guidance. Advance it with [`Policy::euler_step`].
    pub fn step_group<'a>(
        &self,
        ctx: &'a PrefixContext,
        noise: &[f32],
        n: usize,
        steps: usize,
        guidance: Option<&'a Guidance>,
    ) -> Result<StepGroup<'a>> {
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
        Ok(StepGroup {
            ctx,
            x: Tensor::from_slice(noise, (n, h, d), self.device())?,
            k: 0,
            steps,
            guidance,
        })
    }

    /// One Euler step for every group, in one pass through the expert
    /// ([`Policy::velocity_groups`]): group `g` at step `k` of `steps` is evaluated at LeRobot's
    /// `t = 1 + k*dt` (`dt = -1/steps`, a Python float, then an f32 tensor), its velocity is
    /// guided if it has RTC guidance, and `x <- x + dt*v` (dt rounded to f32, as LeRobot's
    /// f32 tensor times a Python float); then `k` is incremented. Groups may be at different
    /// steps and have different step counts and contexts.
    ///
    /// A group stepped together with others equals it stepped alone up to the linear layers'
    /// summation order (gemm's blocking follows the total row count) and, on the CPU, the
    /// attention's row blocking: within 1e-5 (`tests/batched.rs`); every other operation is
    /// per row or per group with the same shapes as alone.
    pub fn euler_step(&self, groups: &mut [StepGroup<'_>]) -> Result<()> {
        if groups.is_empty() {
            return Ok(());
        }
        if let Some(g) = groups.iter().find(|g| g.is_done()) {
            return Err(ModelError::invalid(
                "step",
                format!("a group already took all its {} steps", g.steps),
            ));
        }
        let inputs: Vec<(&PrefixContext, &Tensor, f32)> =
            groups.iter().map(|g| (g.ctx, &g.x, g.t())).collect();
        let vs = self.velocity_groups(&inputs)?;
        for (g, v) in groups.iter_mut().zip(vs) {
            let v = match g.guidance {
                Some(guidance) => guidance.guide(&g.x, &v, g.time())?,
                None => v,
            };
            let dt32 = (-1.0f64 / g.steps as f64) as f32 as f64;
            g.x = (&g.x + (v * dt32)?)?;
            g.k += 1;
        }
        Ok(())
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
        self.sample_guided(ctx, noise, n, steps, None)
    }

    /// [`Policy::sample`] with optional RTC guidance: a loop of [`Policy::euler_step`] on one
    /// group (the code the scheduler runs for many).
    pub fn sample_guided(
        &self,
        ctx: &PrefixContext,
        noise: &[f32],
        n: usize,
        steps: usize,
        guidance: Option<&Guidance>,
    ) -> Result<Vec<f32>> {
        let mut group = [self.step_group(ctx, noise, n, steps, guidance)?];
        while !group[0].is_done() {
            self.euler_step(&mut group)?;
        }
        let [group] = group;
        group.into_actions()
    }

    /// RTC guidance for this policy from a normalized left-over `prev` `[len, dim]` (`dim`
    /// the real or the padded action dim); see [`Guidance::new`] for what it assumes.
    pub fn guidance(&self, prev: &[f32], len: usize, config: &RtcConfig) -> Result<Guidance> {
        let dim = prev.len().checked_div(len).unwrap_or(0);
        Guidance::new(
            prev,
            len,
            dim,
            self.info.horizon,
            self.info.max_action_dim,
            config,
            self.device(),
        )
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
