//! The Relative Action Critic (RAC, `docs/MODEL.md#relative-action-critic`): `p(a_i > a_j | context, state)`.
//!
//! - Inputs: `a_i`, `a_j`, `a_i - a_j` (normalized actions restricted to the real action
//!   dims, zero-padded to `[H, max_action_dim]`) and the normalized padded state, each
//!   through its own Linear-GELU-Linear MLP: the four tokens of `X^0`.
//! - Learnable queries `q_rac [N_q, W_vlm]` run through the VLM's own layers as an extra
//!   block after the prefix ([`Policy::vlm_block_hidden`]): they read the prefix, the
//!   prefix never reads them, so the base policy is unchanged by a loaded critic.
//! - Layer l: self-attention over the 4 tokens; raw cross-attention to VLM layer l's prefix
//!   hidden states; query cross-attention to the queries' hidden states after layer l;
//!   `O = W_fuse([O_sa, O_raw, g_l * O_query])`; `X' = LN(O + X)`; `X = LN(FFN(X') + X')`.
//! - Head: Linear-GELU-Linear on the flattened `X^L` -> one logit.
//!
//! Ablations (the paper's RAC variants, `CriticConfig::ablate`, absent for the full critic):
//! `gate` fixes every `g_l` to 1 (the query branch enters the fusion unmodulated, no
//! learnable gate); `action-diff` drops the `a_i - a_j` token (3 tokens, no `input.diff`);
//! `queries` drops the learnable queries and with them the query cross-attention branch
//! (no pass through the VLM, `W_fuse` reads `[O_sa, O_raw]`). An ablated critic's file
//! holds only the tensors it uses.
//!
//! Invariant: the K/V projections of the context features depend only on the context, so
//! they are computed once per context ([`Critic::context`]) and shared by every pair and
//! round; `Critic::context_builds` counts them.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::layers::{LayerNorm, Linear};
use super::weights::Weights;
use super::{ModelError, Policy, PrefixContext, Result};

const LN_EPS: f32 = 1e-5;

/// The critic's `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CriticConfig {
    /// Always `"rac"`.
    #[serde(rename = "type")]
    pub kind: String,
    pub d_model: usize,
    pub num_heads: usize,
    pub ffn_dim: usize,
    /// L: equals the VLM depth of the base model.
    pub depth: usize,
    pub num_queries: usize,
    pub horizon: usize,
    pub max_action_dim: usize,
    pub max_state_dim: usize,
    pub action_dim: usize,
    pub vlm_width: usize,
    /// What base model it was made or trained for.
    pub base_model: BaseModel,
    /// Components removed (the paper's ablations); empty for the full critic, and then not
    /// written, so a full critic's `config.json` is what it always was.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ablate: Vec<Ablation>,
}

/// A component of the RAC an ablated critic does without.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// No learnable gate `g_l`: the query branch is fused with weight 1.
    Gate,
    /// No `a_i - a_j` input token.
    ActionDiff,
    /// No learnable queries through the VLM, hence no query cross-attention branch.
    Queries,
}

impl Ablation {
    /// Every ablation, in a fixed order.
    pub const ALL: [Ablation; 3] = [Ablation::Gate, Ablation::ActionDiff, Ablation::Queries];

    /// The name in `config.json` and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            Ablation::Gate => "gate",
            Ablation::ActionDiff => "action-diff",
            Ablation::Queries => "queries",
        }
    }

    /// Parses `gate`, `action-diff` or `queries`.
    pub fn parse(s: &str) -> std::result::Result<Ablation, String> {
        Ablation::ALL
            .into_iter()
            .find(|a| a.as_str() == s.trim())
            .ok_or_else(|| format!("`{s}`: expected one of gate, action-diff, queries"))
    }
}

/// The base checkpoint a critic belongs to.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BaseModel {
    pub model_type: String,
    /// A fingerprint of the base model's tensor names and shapes (not its values).
    pub fingerprint: String,
}

impl CriticConfig {
    /// A critic sized for `policy` with the given width (the documented default N_q = 8, `docs/MODEL.md#relative-action-critic`).
    pub fn for_policy(policy: &Policy, d_model: usize) -> Self {
        let info = policy.info();
        let vlm = policy.vlm_dims();
        CriticConfig {
            kind: "rac".into(),
            d_model,
            num_heads: 8,
            ffn_dim: 4 * d_model,
            depth: vlm.depth,
            num_queries: 8,
            horizon: info.horizon,
            max_action_dim: info.max_action_dim,
            max_state_dim: info.max_state_dim,
            action_dim: info.action_dim,
            vlm_width: vlm.width,
            base_model: BaseModel {
                model_type: info.kind.as_str().into(),
                fingerprint: policy.fingerprint().to_string(),
            },
            ablate: Vec::new(),
        }
    }

    /// Whether this critic does without `a`.
    pub fn ablates(&self, a: Ablation) -> bool {
        self.ablate.contains(&a)
    }

    /// Input tokens of `X^0`: a, b, (a - b unless ablated), state.
    fn tokens(&self) -> usize {
        if self.ablates(Ablation::ActionDiff) {
            3
        } else {
            4
        }
    }

    /// Attention branches fused per layer: self, raw, (query unless ablated).
    fn branches(&self) -> usize {
        if self.ablates(Ablation::Queries) {
            2
        } else {
            3
        }
    }

    fn check_against(&self, policy: &Policy, path: &Path) -> Result<()> {
        let info = policy.info();
        let vlm = policy.vlm_dims();
        let mut bad = Vec::new();
        let mut want = |name: &str, got: usize, expected: usize| {
            if got != expected {
                bad.push(format!("{name} is {got}, the base model has {expected}"));
            }
        };
        want("depth", self.depth, vlm.depth);
        want("vlm_width", self.vlm_width, vlm.width);
        want("horizon", self.horizon, info.horizon);
        want("max_action_dim", self.max_action_dim, info.max_action_dim);
        want("max_state_dim", self.max_state_dim, info.max_state_dim);
        want("action_dim", self.action_dim, info.action_dim);
        if self.kind != "rac" {
            bad.push(format!("type is \"{}\", expected \"rac\"", self.kind));
        }
        if self.d_model == 0 || self.num_heads == 0 || self.d_model % self.num_heads != 0 {
            bad.push(format!(
                "d_model {} is not divisible into {} heads",
                self.d_model, self.num_heads
            ));
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(ModelError::Checkpoint {
                path: path.to_path_buf(),
                msg: format!("critic does not fit the base model: {}", bad.join("; ")),
            })
        }
    }
}

struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(w: &Weights, key: &str, input: usize, hidden: usize, out: usize) -> Result<Self> {
        Ok(Mlp {
            fc1: Linear::load(w, &format!("{key}.fc1"), input, hidden, true)?.row_invariant(),
            fc2: Linear::load(w, &format!("{key}.fc2"), hidden, out, true)?.row_invariant(),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu()?)
    }
}

struct Branch {
    q: Linear,
    k: Linear,
    v: Linear,
}

impl Branch {
    fn load(w: &Weights, key: &str, d: usize, kv_in: usize) -> Result<Self> {
        Ok(Branch {
            q: Linear::load(w, &format!("{key}.q"), d, d, true)?.row_invariant(),
            k: Linear::load(w, &format!("{key}.k"), kv_in, d, true)?.row_invariant(),
            v: Linear::load(w, &format!("{key}.v"), kv_in, d, true)?.row_invariant(),
        })
    }
}

struct Layer {
    sa: Branch,
    raw: Branch,
    /// `None` without queries.
    query: Option<Branch>,
    fuse: Linear,
    /// `None` with the gate ablated (weight 1) or without queries.
    gate: Option<Tensor>,
    ln1: LayerNorm,
    ffn: Mlp,
    ln2: LayerNorm,
}

/// A loaded critic.
pub struct Critic {
    cfg: CriticConfig,
    /// `None` with the queries ablated.
    queries: Option<Tensor>,
    /// a, b, (diff), state.
    inputs: Vec<Mlp>,
    layers: Vec<Layer>,
    head: Mlp,
    /// Where the critic's tensors live (the chunks are put there).
    device: Device,
    builds: AtomicU64,
}

/// The per-context part of the critic: K/V of the raw and query features of every layer,
/// `[heads, T, head_dim]`, and the normalized padded state.
pub struct CriticContext {
    raw: Vec<(Tensor, Tensor)>,
    query: Vec<(Tensor, Tensor)>,
    state: Tensor,
}

impl CriticContext {
    pub fn byte_size(&self) -> usize {
        self.raw
            .iter()
            .chain(&self.query)
            .map(|(k, v)| (k.elem_count() + v.elem_count()) * 4)
            .sum()
    }
}

/// One group of pairs for [`Critic::compare_groups`]: `n` pairs of normalized chunks `a`,
/// `b` (`[n, H, action_dim]` each) judged in the context `ctx`.
#[derive(Clone, Copy)]
pub struct CriticGroup<'a> {
    pub ctx: &'a CriticContext,
    pub a: &'a [f32],
    pub b: &'a [f32],
    pub n: usize,
}

/// `[T, d]` -> `[heads, T, hd]`.
fn heads(x: &Tensor, h: usize) -> Result<Tensor> {
    let (t, d) = x.dims2()?;
    Ok(x.reshape((t, h, d / h))?.transpose(0, 1)?.contiguous()?)
}

/// Multi-head attention of `q` `[B, 4, d]` over `k`, `v` (`[B, h, T, hd]` own, or shared
/// `[h, T, hd]`). Returns `[B, 4, d]`.
///
/// Shared K/V (a context's, read by every pair) are not copied per pair: the queries of
/// all B pairs are stacked per head, `[h, B*4, hd]`, and attend in one matmul per head.
/// Materialising `[B, h, T, hd]` copies of a long prefix's K/V (and summing their
/// gradients back in training) made the critic memory-bound: a training step at batch 32
/// took 1.85x as long (tiny PI0).
fn attention(q: &Tensor, k: &Tensor, v: &Tensor, h: usize) -> Result<Tensor> {
    let (b, t, d) = q.dims3()?;
    let hd = d / h;
    let scale = 1.0 / (hd as f64).sqrt();
    if k.rank() == 3 {
        // [B, t, h, hd] -> [h, B*t, hd]
        let q = (q
            .reshape((b, t, h, hd))?
            .permute((2, 0, 1, 3))?
            .contiguous()?
            .reshape((h, b * t, hd))?
            * scale)?;
        let att = super::layers::softmax(&q.matmul(&k.t()?)?)?.matmul(v)?;
        return Ok(att
            .reshape((h, b, t, hd))?
            .permute((1, 2, 0, 3))?
            .contiguous()?
            .reshape((b, t, d))?);
    }
    let q = (q.reshape((b, t, h, hd))?.transpose(1, 2)?.contiguous()? * scale)?;
    let s = k.dim(2)?;
    let q = q.reshape((b * h, t, hd))?;
    let k = k.reshape((b * h, s, hd))?;
    let v = v.reshape((b * h, s, hd))?;
    let att = super::layers::softmax(&q.matmul(&k.t()?)?)?.matmul(&v)?;
    Ok(att
        .reshape((b, h, t, hd))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, t, d))?)
}

impl Critic {
    /// Loads a critic directory (`config.json` + `model.safetensors`) made for `policy`.
    pub fn load(dir: &Path, policy: &Policy) -> Result<Self> {
        let cfg: CriticConfig = super::config::read_json(&dir.join("config.json"))?;
        let path = dir.join("model.safetensors");
        cfg.check_against(policy, &dir.join("config.json"))?;
        // The critic is small: f32 on the policy's device whatever the policy's precision.
        let placement = crate::model::Placement {
            device: policy.placement().device.clone(),
            precision: crate::model::Precision::F32,
        };
        let w = Weights::load_on(&path, &placement)?;
        Self::from_weights(cfg, &w)
    }

    /// Builds from a config and tensors (keys as written by [`Critic::write_random`]).
    pub fn from_weights(cfg: CriticConfig, w: &Weights) -> Result<Self> {
        let d = cfg.d_model;
        let chunk = cfg.horizon * cfg.max_action_dim;
        let input = |name: &str, n: usize| Mlp::load(w, &format!("input.{name}"), n, d, d);
        let mut inputs = vec![input("a", chunk)?, input("b", chunk)?];
        if !cfg.ablates(Ablation::ActionDiff) {
            inputs.push(input("diff", chunk)?);
        }
        inputs.push(input("state", cfg.max_state_dim)?);
        let queries = !cfg.ablates(Ablation::Queries);
        let gated = queries && !cfg.ablates(Ablation::Gate);
        let mut layers = Vec::with_capacity(cfg.depth);
        for l in 0..cfg.depth {
            let p = format!("layers.{l}");
            layers.push(Layer {
                sa: Branch::load(w, &format!("{p}.self_attn"), d, d)?,
                raw: Branch::load(w, &format!("{p}.raw_attn"), d, cfg.vlm_width)?,
                query: queries
                    .then(|| Branch::load(w, &format!("{p}.query_attn"), d, cfg.vlm_width))
                    .transpose()?,
                fuse: Linear::load(w, &format!("{p}.fuse"), cfg.branches() * d, d, true)?
                    .row_invariant(),
                gate: gated
                    .then(|| w.get(&format!("{p}.gate"), &[1]))
                    .transpose()?,
                ln1: LayerNorm::load(w, &format!("{p}.ln1"), d, LN_EPS)?,
                ffn: Mlp::load(w, &format!("{p}.ffn"), d, cfg.ffn_dim, d)?,
                ln2: LayerNorm::load(w, &format!("{p}.ln2"), d, LN_EPS)?,
            });
        }
        Ok(Critic {
            queries: queries
                .then(|| w.get("queries", &[cfg.num_queries, cfg.vlm_width]))
                .transpose()?,
            head: Mlp::load(w, "head", cfg.tokens() * d, d, 1)?,
            device: w.get("head.fc2.bias", &[1])?.device().clone(),
            inputs,
            layers,
            cfg,
            builds: AtomicU64::new(0),
        })
    }

    pub fn config(&self) -> &CriticConfig {
        &self.cfg
    }

    /// How many times per-context K/V projections were computed (once per context).
    pub fn context_builds(&self) -> u64 {
        self.builds.load(Ordering::Relaxed)
    }

    /// Runs the queries through the VLM and projects the raw and query features of every
    /// layer. `ctx` must come from `Policy::prefill_with(obs, true)`.
    pub fn context(&self, policy: &Policy, ctx: &PrefixContext) -> Result<CriticContext> {
        let hidden = ctx.hidden();
        if hidden.len() != self.cfg.depth {
            return Err(ModelError::invalid(
                "context",
                "the critic needs a context prefilled with its hidden states (prefill_with(.., true))",
            ));
        }
        let queries = match &self.queries {
            Some(q) => policy.vlm_block_hidden(ctx, q)?,
            None => Vec::new(),
        };
        let h = self.cfg.num_heads;
        let mut raw = Vec::with_capacity(self.cfg.depth);
        let mut query = Vec::with_capacity(self.cfg.depth);
        for (l, layer) in self.layers.iter().enumerate() {
            raw.push((
                heads(&layer.raw.k.forward(&hidden[l])?, h)?,
                heads(&layer.raw.v.forward(&hidden[l])?, h)?,
            ));
            if let Some(branch) = &layer.query {
                query.push((
                    heads(&branch.k.forward(&queries[l])?, h)?,
                    heads(&branch.v.forward(&queries[l])?, h)?,
                ));
            }
        }
        self.builds.fetch_add(1, Ordering::Relaxed);
        Ok(CriticContext {
            raw,
            query,
            state: ctx.state().clone(),
        })
    }

    /// Zero-pads `[n, H, action_dim]` normalized actions to `[n, H*max_action_dim]`.
    fn pad(&self, x: &[f32], n: usize) -> Result<Tensor> {
        let (h, ad, pd) = (
            self.cfg.horizon,
            self.cfg.action_dim,
            self.cfg.max_action_dim,
        );
        if x.len() != n * h * ad {
            return Err(ModelError::invalid(
                "chunks",
                format!("expected {n} x {h} x {ad} values, got {}", x.len()),
            ));
        }
        let mut out = vec![0f32; n * h * pd];
        for (dst, src) in out.chunks_exact_mut(pd).zip(x.chunks_exact(ad)) {
            dst[..ad].copy_from_slice(src);
        }
        Ok(Tensor::from_vec(out, (n, h * pd), &self.device)?)
    }

    /// Raw logits for pairs: `a` and `b` are `[n, H, action_dim]` normalized actions.
    pub fn logits(&self, cctx: &CriticContext, a: &[f32], b: &[f32], n: usize) -> Result<Tensor> {
        let a = self.pad(a, n)?;
        let b = self.pad(b, n)?;
        self.logits_padded(cctx, &a, &b)
    }

    /// Logits for padded `[n, H*max_action_dim]` pairs (the training entry point).
    pub fn logits_padded(&self, cctx: &CriticContext, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        self.logits_groups_padded(&[(cctx, a, b)])
    }

    /// Logits for padded pairs of several contexts in one pass: group `g` is `(context, a,
    /// b)` with `a`, `b` `[n_g, H*max_action_dim]`. The input MLPs, every linear layer, the
    /// self-attention over each pair's tokens, the norms, the FFN and the head run over
    /// the pairs of all groups at once; only the two cross-attentions read each group's own
    /// context. Returns all logits `[sum n_g]`, group after group.
    pub fn logits_groups_padded(
        &self,
        groups: &[(&CriticContext, &Tensor, &Tensor)],
    ) -> Result<Tensor> {
        let Some(&(ctx0, a0, b0)) = groups.first() else {
            return Ok(Tensor::zeros(0, candle_core::DType::F32, &self.device)?);
        };
        let rows: Vec<usize> = groups
            .iter()
            .map(|g| g.1.dim(0))
            .collect::<candle_core::Result<_>>()?;
        let n: usize = rows.iter().sum();
        let d = self.cfg.d_model;
        let h = self.cfg.num_heads;
        let single = groups.len() == 1;
        let (a, b) = if single {
            (a0.clone(), b0.clone())
        } else {
            let a: Vec<&Tensor> = groups.iter().map(|g| g.1).collect();
            let b: Vec<&Tensor> = groups.iter().map(|g| g.2).collect();
            (Tensor::cat(&a, 0)?, Tensor::cat(&b, 0)?)
        };
        let tokens = self.cfg.tokens();
        let state = &self.inputs[tokens - 1];
        let s = if single {
            state
                .forward(&ctx0.state.unsqueeze(0)?)?
                .broadcast_as((n, d))?
        } else {
            let states: Vec<&Tensor> = groups.iter().map(|g| &g.0.state).collect();
            let s = state.forward(&Tensor::stack(&states, 0)?)?;
            let of_row: Vec<u32> = rows
                .iter()
                .enumerate()
                .flat_map(|(g, &m)| std::iter::repeat_n(g as u32, m))
                .collect();
            s.index_select(&Tensor::new(of_row.as_slice(), s.device())?, 0)?
        };
        let mut x0 = vec![self.inputs[0].forward(&a)?, self.inputs[1].forward(&b)?];
        if tokens == 4 {
            x0.push(self.inputs[2].forward(&(&a - &b)?)?);
        }
        x0.push(s);
        let mut x = Tensor::stack(&x0, 1)?;
        // Cross-attention of each group's query rows over its own context's K/V.
        let cross =
            |q: &Tensor, kv: &dyn Fn(&CriticContext) -> &(Tensor, Tensor)| -> Result<Tensor> {
                if single {
                    let (k, v) = kv(ctx0);
                    return attention(q, k, v, h);
                }
                let mut parts = Vec::with_capacity(groups.len());
                let mut first = 0;
                for (g, &m) in groups.iter().zip(&rows) {
                    let (k, v) = kv(g.0);
                    parts.push(attention(&q.narrow(0, first, m)?, k, v, h)?);
                    first += m;
                }
                Ok(Tensor::cat(&parts, 0)?)
            };
        for (l, layer) in self.layers.iter().enumerate() {
            let sa = attention(
                &layer.sa.q.forward(&x)?,
                &heads_b(&layer.sa.k.forward(&x)?, h)?,
                &heads_b(&layer.sa.v.forward(&x)?, h)?,
                h,
            )?;
            let raw = cross(&layer.raw.q.forward(&x)?, &|c| &c.raw[l])?;
            let o = match &layer.query {
                Some(branch) => {
                    let query = cross(&branch.q.forward(&x)?, &|c| &c.query[l])?;
                    let query = match &layer.gate {
                        Some(g) => query.broadcast_mul(g)?,
                        None => query,
                    };
                    layer.fuse.forward(&Tensor::cat(&[&sa, &raw, &query], 2)?)?
                }
                None => layer.fuse.forward(&Tensor::cat(&[&sa, &raw], 2)?)?,
            };
            let x1 = layer.ln1.forward(&(o + &x)?)?;
            x = layer.ln2.forward(&(layer.ffn.forward(&x1)? + &x1)?)?;
        }
        Ok(self
            .head
            .forward(&x.reshape((n, tokens * d))?)?
            .squeeze(1)?)
    }

    /// [`Critic::compare`] for pairs of several contexts in one pass
    /// ([`Critic::logits_groups_padded`]; with `symmetric` both orders of every pair are in
    /// that one pass). Returns each group's probabilities, equal to a separate `compare` of
    /// that group up to the linear layers' summation order (within 1e-5).
    pub fn compare_groups(
        &self,
        groups: &[CriticGroup<'_>],
        symmetric: bool,
    ) -> Result<Vec<Vec<f32>>> {
        if groups.is_empty() {
            return Ok(Vec::new());
        }
        let mut padded = Vec::with_capacity(groups.len());
        for g in groups {
            let a = self.pad(g.a, g.n)?;
            let b = self.pad(g.b, g.n)?;
            padded.push(if symmetric {
                (Tensor::cat(&[&a, &b], 0)?, Tensor::cat(&[&b, &a], 0)?)
            } else {
                (a, b)
            });
        }
        let inputs: Vec<(&CriticContext, &Tensor, &Tensor)> = groups
            .iter()
            .zip(&padded)
            .map(|(g, (a, b))| (g.ctx, a, b))
            .collect();
        let logits = self.logits_groups_padded(&inputs)?.to_vec1::<f32>()?;
        let mut out = Vec::with_capacity(groups.len());
        let mut first = 0;
        for g in groups {
            let n = g.n;
            if symmetric {
                let (ab, ba) = logits[first..first + 2 * n].split_at(n);
                out.push(
                    ab.iter()
                        .zip(ba)
                        .map(|(&x, &y)| symmetric_p(x, y))
                        .collect(),
                );
                first += 2 * n;
            } else {
                out.push(
                    logits[first..first + n]
                        .iter()
                        .map(|&l| sigmoid(l))
                        .collect(),
                );
                first += n;
            }
        }
        Ok(out)
    }

    /// `p(a_k > b_k)` for each pair. With `symmetric`, `p = sigmoid((l(a,b) - l(b,a))/2)`,
    /// so `p(a,b) = 1 - p(b,a)` exactly.
    pub fn compare(
        &self,
        cctx: &CriticContext,
        a: &[f32],
        b: &[f32],
        n: usize,
        symmetric: bool,
    ) -> Result<Vec<f32>> {
        let ab = self.logits(cctx, a, b, n)?.to_vec1::<f32>()?;
        if !symmetric {
            return Ok(ab.iter().map(|&l| sigmoid(l)).collect());
        }
        let ba = self.logits(cctx, b, a, n)?.to_vec1::<f32>()?;
        Ok(ab
            .iter()
            .zip(&ba)
            .map(|(&x, &y)| symmetric_p(x, y))
            .collect())
    }

    /// Writes a randomly initialised critic for `policy` (gates start at 0 as the paper
    /// says; the queries are N(0, 1/W)). A seed always gives the same bytes.
    pub fn write_random(
        policy: &Policy,
        d_model: usize,
        seed: u64,
        out: &Path,
    ) -> Result<CriticConfig> {
        Self::write_random_ablated(policy, d_model, seed, &[], out)
    }

    /// [`Critic::write_random`] without the components in `ablate` (their tensors are not
    /// written; `config.json` lists them). With no ablation the bytes are those of
    /// `write_random`.
    pub fn write_random_ablated(
        policy: &Policy,
        d_model: usize,
        seed: u64,
        ablate: &[Ablation],
        out: &Path,
    ) -> Result<CriticConfig> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut cfg = CriticConfig::for_policy(policy, d_model);
        cfg.ablate = ablate.to_vec();
        cfg.ablate.sort();
        cfg.ablate.dedup();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut map = std::collections::HashMap::new();
        let mut put = |key: String, shape: Vec<usize>, std: f32, offset: f32| -> Result<()> {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|_| {
                    let z: f32 = StandardNormal.sample(&mut rng);
                    offset + std * z
                })
                .collect();
            map.insert(key, Tensor::from_vec(v, shape, &Device::Cpu)?);
            Ok(())
        };
        let linear = |put: &mut dyn FnMut(String, Vec<usize>, f32, f32) -> Result<()>,
                      key: &str,
                      input: usize,
                      out: usize|
         -> Result<()> {
            put(
                format!("{key}.weight"),
                vec![out, input],
                1.0 / (input as f32).sqrt(),
                0.0,
            )?;
            put(format!("{key}.bias"), vec![out], 0.02, 0.0)
        };
        let d = cfg.d_model;
        let chunk = cfg.horizon * cfg.max_action_dim;
        for (name, n) in [
            ("a", chunk),
            ("b", chunk),
            ("diff", chunk),
            ("state", cfg.max_state_dim),
        ] {
            if name == "diff" && cfg.ablates(Ablation::ActionDiff) {
                continue;
            }
            linear(&mut put, &format!("input.{name}.fc1"), n, d)?;
            linear(&mut put, &format!("input.{name}.fc2"), d, d)?;
        }
        for l in 0..cfg.depth {
            let p = format!("layers.{l}");
            for (br, kv_in) in [
                ("self_attn", d),
                ("raw_attn", cfg.vlm_width),
                ("query_attn", cfg.vlm_width),
            ] {
                if br == "query_attn" && cfg.ablates(Ablation::Queries) {
                    continue;
                }
                linear(&mut put, &format!("{p}.{br}.q"), d, d)?;
                linear(&mut put, &format!("{p}.{br}.k"), kv_in, d)?;
                linear(&mut put, &format!("{p}.{br}.v"), kv_in, d)?;
            }
            linear(&mut put, &format!("{p}.fuse"), cfg.branches() * d, d)?;
            if !cfg.ablates(Ablation::Queries) && !cfg.ablates(Ablation::Gate) {
                put(format!("{p}.gate"), vec![1], 0.0, 0.0)?;
            }
            for ln in ["ln1", "ln2"] {
                put(format!("{p}.{ln}.weight"), vec![d], 0.0, 1.0)?;
                put(format!("{p}.{ln}.bias"), vec![d], 0.0, 0.0)?;
            }
            linear(&mut put, &format!("{p}.ffn.fc1"), d, cfg.ffn_dim)?;
            linear(&mut put, &format!("{p}.ffn.fc2"), cfg.ffn_dim, d)?;
        }
        linear(&mut put, "head.fc1", cfg.tokens() * d, d)?;
        linear(&mut put, "head.fc2", d, 1)?;
        if !cfg.ablates(Ablation::Queries) {
            put(
                "queries".into(),
                vec![cfg.num_queries, cfg.vlm_width],
                1.0 / (cfg.vlm_width as f32).sqrt(),
                0.0,
            )?;
        }
        std::fs::create_dir_all(out).map_err(|source| ModelError::Io {
            path: out.to_path_buf(),
            source,
        })?;
        let path: PathBuf = out.join("model.safetensors");
        candle_core::safetensors::save(&map, &path).map_err(|e| ModelError::Checkpoint {
            path: path.clone(),
            msg: format!("cannot write: {e}"),
        })?;
        let cfg_path = out.join("config.json");
        let text = serde_json::to_string_pretty(&cfg).map_err(|e| ModelError::Checkpoint {
            path: cfg_path.clone(),
            msg: e.to_string(),
        })?;
        std::fs::write(&cfg_path, text).map_err(|source| ModelError::Io {
            path: cfg_path,
            source,
        })?;
        Ok(cfg)
    }
}

/// `[B, T, d]` -> `[B, h, T, hd]`.
fn heads_b(x: &Tensor, h: usize) -> Result<Tensor> {
    let (b, t, d) = x.dims3()?;
    Ok(x.reshape((b, t, h, d / h))?.transpose(1, 2)?.contiguous()?)
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `sigmoid((x - y) / 2)`, computed so that swapping `x` and `y` gives exactly `1 - p`:
/// both orders evaluate the same `e = exp(-|x - y| / 2)` and return `1/(1+e)` or
/// `e/(1+e)`, whose sum rounds to 1 (checked in the tests).
pub fn symmetric_p(x: f32, y: f32) -> f32 {
    let z = (x - y) / 2.0;
    let e = (-z.abs()).exp();
    if z >= 0.0 {
        1.0 / (1.0 + e)
    } else {
        1.0 - 1.0 / (1.0 + e)
    }
}
