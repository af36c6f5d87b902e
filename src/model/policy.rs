//! [`Policy`]: a loaded checkpoint of any family and the four steps of its request path; the
//! family's network is behind [`Network`] (`family.rs`).
//!
//! Invariant (every family): the prefix holds only valid tokens. LeRobot pads the prompt
//! and masks the padding (and absent cameras) out of every attention with a large finite
//! negative, so those tokens change nothing that is read; we drop them instead of computing
//! them, which gives the same actions with less work. Positions are then simply `0..P` for
//! the prefix and `P..` for the suffix, as LeRobot's `cumsum(pad) - 1` (SmolVLA's
//! cross-attention layers put their queries at `0..H`, as LeRobot does).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::{DecoderDims, LeRobotConfig, Sidecar};
use super::family::{self, Network};
use super::placement::Placement;
use super::prefix::{PrefixContext, PreparedObservation};
use super::processor::{Normalizers, PromptTokenizer};
use super::registry;
use super::rtc::{Guidance, RtcConfig};
use super::weights::Weights;
use super::{ModelError, PolicyInfo, RawObservation, Result};

/// Options for [`Policy::load`].
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// A `tokenizer.json` to use instead of the one in the checkpoint directory.
    pub tokenizer: Option<PathBuf>,
    /// Device and precision (default: CPU, f32).
    pub placement: Placement,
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

/// A loaded policy of any family: the family's network behind [`Network`], and what every
/// family shares (the normalizers, the tokenizer, the description clients get).
pub struct Policy {
    info: PolicyInfo,
    net: Box<dyn Network>,
    norms: Normalizers,
    tokenizer: Option<PromptTokenizer>,
    fingerprint: String,
    placement: Placement,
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
        let kind = cfg.policy_kind(dir)?;
        let max_len = cfg
            .tokenizer_max_length
            .unwrap_or(registry::default_tokenizer_max_length(kind));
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
        let family::Loaded { net, info } = registry::load(
            kind,
            &family::Source {
                dir,
                cfg,
                sidecar,
                weights: w,
                tokenizer: tokenizer.as_ref(),
                tokenizer_max_length: max_len,
            },
        )?;
        let norms = Normalizers::load(dir, info.state_dim, info.action_dim)?;
        Ok(Policy {
            info,
            net,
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

    /// The VLM's dims (the critic reads its per-layer features).
    pub fn vlm_dims(&self) -> &DecoderDims {
        self.net.vlm_dims()
    }

    /// A fingerprint of the checkpoint's tensor names and shapes.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// The state's and the actions' normalization modes (the processor files').
    pub fn normalization(&self) -> (super::processor::NormMode, super::processor::NormMode) {
        (self.norms.state.mode(), self.norms.action.mode())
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

    /// [`Policy::embed_prefix`] of several observations: the vision tower runs once over all
    /// their images, the token embedding once over all their tokens.
    pub fn embed_prefix_batch(&self, obs: &[&PreparedObservation]) -> Result<Vec<Tensor>> {
        self.net.embed_prefix_batch(obs)
    }

    /// Runs the vision tower and the VLM once over the prefix.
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
        self.net.prefill_batch(obs, keep_hidden)
    }

    /// Runs `tokens` `[T, vlm_width]` through the VLM as an extra block after the prefix
    /// (they attend to every prefix token and to each other; the prefix and the action
    /// expert never attend to them) and returns each layer's output `[T, vlm_width]`.
    /// This is how the critic's learnable queries read the context.
    pub fn vlm_block_hidden(&self, ctx: &PrefixContext, tokens: &Tensor) -> Result<Vec<Tensor>> {
        self.net.vlm_block_hidden(ctx, tokens)
    }

    /// The velocity `v(x, t)` `[n, H, max_action_dim]` for `x` of the same shape.
    pub fn velocity(&self, ctx: &PrefixContext, x: &Tensor, t: f32) -> Result<Tensor> {
        let mut all = self.velocity_groups(&[(ctx, x, t)])?;
        Ok(all.pop().expect("one group, one velocity"))
    }

    /// [`Policy::velocity`] of several groups `(context, x [n_g, H, max_action_dim], t)` in
    /// one pass: the suffix tokens of all groups go through the action projections, the
    /// time MLPs and every linear layer of the expert as one matrix; each group attends to
    /// its own prefix K/V at its own positions, with its own time and (PI0) its own state
    /// token. Returns one velocity per group.
    pub fn velocity_groups(
        &self,
        groups: &[(&PrefixContext, &Tensor, f32)],
    ) -> Result<Vec<Tensor>> {
        let Some(&(_, x0, _)) = groups.first() else {
            return Ok(Vec::new());
        };
        let (_, h, d) = x0.dims3()?;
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
        }
        self.net.velocity_groups(groups)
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
