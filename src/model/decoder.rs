//! Decoder stacks (PaliGemma's Gemma, SmolVLM's Llama; [`Flavor`] says which): the VLM
//! (prefill over the prefix) and PI's action expert (joint attention over the shared prefix
//! cache plus its own suffix tokens). SmolVLA's expert, which interleaves cross-attention
//! layers, is built in `smolvla.rs` from the pieces exported here ([`attend`],
//! [`apply_rope`], [`Flavor::rope_for_groups`]).
//!
//! The prefix K/V cache is an explicit immutable value ([`KvCache`]): the expert reads it
//! for all N samples through stride-0 broadcasts, never copying it N times.
//!
//! Both passes also run batched over several independent sequences: [`Decoder::prefill_batch`]
//! (several prefixes, their valid tokens concatenated into one matrix for every linear
//! layer, attention per prefix) and [`Decoder::forward_suffix_groups`] (suffix rows of several
//! groups, each group reading its own prefix cache at its own positions and, for PI0.5, with
//! its own adaptive-norm modulation). Everything but the linear layers is computed per row
//! or per group with the same shapes as alone, so a group's result differs from its result
//! alone only by the linear layers' summation order (gemm picks its blocking by the row
//! count); see the equivalence tests in `tests/batched.rs`.

use candle_core::{DType, Device, Tensor};

use super::config::DecoderDims;
use super::layers::{
    geglu, rope_tables_with, softmax, split_heads, swiglu, AdaRmsNorm, Linear, Modulation, RmsNorm,
    RopeRule, ROPE_THETA,
};
use super::weights::Weights;
use super::Result;

/// Per-layer prefix keys (after RoPE) and values, each `[kv_heads, P, head_dim]`.
#[derive(Clone)]
pub struct KvCache {
    pub layers: Vec<(Tensor, Tensor)>,
    pub len: usize,
}

impl KvCache {
    pub fn byte_size(&self) -> usize {
        self.layers
            .iter()
            .map(|(k, v)| (k.elem_count() + v.elem_count()) * k.dtype().size_in_bytes())
            .sum()
    }
}

/// The numerics that differ between the decoder families the policies use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Flavor {
    /// PaliGemma's Gemma (PI0 / PI0.5): RMSNorm with `(1 + w)` and eps 1e-6, GeGLU
    /// (gelu_tanh), HF's RoPE tables.
    Gemma,
    /// SmolVLM's Llama as LeRobot's SmolVLA runs it: RMSNorm with `w` and `rms_eps`, SwiGLU
    /// (silu), LeRobot's own `apply_rope` (base 10000 whatever the text config says).
    Llama { rms_eps: f32 },
}

impl Flavor {
    /// The RMSNorm `key` of width `dim`.
    pub fn norm(&self, w: &Weights, key: &str, dim: usize) -> Result<RmsNorm> {
        match self {
            Flavor::Gemma => RmsNorm::load_gemma(w, key, dim),
            Flavor::Llama { rms_eps } => RmsNorm::load_plain(w, key, dim, *rms_eps),
        }
    }

    /// The gated MLP activation of stacked gate/up projections `[.., 2m]`.
    pub fn gated(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Flavor::Gemma => geglu(x),
            Flavor::Llama { .. } => swiglu(x),
        }
    }

    /// RoPE cos/sin tables `[len, hd/2]` for positions `start..start+len`.
    pub fn rope_tables(
        &self,
        start: usize,
        len: usize,
        hd: usize,
        dev: &Device,
        dtype: DType,
    ) -> Result<(Tensor, Tensor)> {
        let rule = match self {
            Flavor::Gemma => RopeRule::TimesInverse,
            Flavor::Llama { .. } => RopeRule::DivideByTimescale,
        };
        rope_tables_with(rule, start, len, hd, ROPE_THETA, dev, dtype)
    }

    /// Tables for `t` tokens of several groups of batch rows, `(start, rows)` each at its own
    /// positions `start..start+t`: `[t, hd/2]` when all start alike, else `[B, t, hd/2]`.
    pub fn rope_for_groups(
        &self,
        groups: &[(usize, usize)],
        t: usize,
        hd: usize,
        dev: &Device,
        dtype: DType,
    ) -> Result<(Tensor, Tensor)> {
        if groups.iter().all(|g| g.0 == groups[0].0) {
            return self.rope_tables(groups[0].0, t, hd, dev, dtype);
        }
        let (mut cs, mut ss) = (Vec::new(), Vec::new());
        for &(start, rows) in groups {
            let (c, s) = self.rope_tables(start, t, hd, dev, dtype)?;
            cs.push(c.unsqueeze(0)?.broadcast_as((rows, c.dim(0)?, c.dim(1)?))?);
            ss.push(s.unsqueeze(0)?.broadcast_as((rows, s.dim(0)?, s.dim(1)?))?);
        }
        Ok((
            Tensor::cat(&cs, 0)?.contiguous()?,
            Tensor::cat(&ss, 0)?.contiguous()?,
        ))
    }
}

enum Norm {
    Plain(RmsNorm),
    Ada(AdaRmsNorm),
}

impl Norm {
    fn load(w: &Weights, key: &str, dim: usize, ada: bool, flavor: Flavor) -> Result<Self> {
        Ok(if ada {
            Norm::Ada(AdaRmsNorm::load(w, key, dim, dim)?)
        } else {
            Norm::Plain(flavor.norm(w, key, dim)?)
        })
    }

    /// Normalizes rows `x` `[B, ..]` whose consecutive groups of `rows` batch rows each use
    /// their own modulation (`mods[g]`, ignored by a plain norm); returns each group's gate
    /// of an adaptive norm (empty for a plain one).
    fn forward_rows<'a>(
        &self,
        x: &Tensor,
        mods: &[Option<&'a Modulation>],
        rows: &[usize],
    ) -> Result<(Tensor, Vec<&'a Tensor>)> {
        match self {
            Norm::Plain(n) => Ok((n.forward(x)?, Vec::new())),
            Norm::Ada(n) => {
                let need =
                    || candle_core::Error::Msg("adaptive RMSNorm needs a time condition".into());
                let mods: Vec<&Modulation> = mods
                    .iter()
                    .map(|m| m.ok_or_else(need))
                    .collect::<candle_core::Result<_>>()?;
                if mods.len() != rows.len() {
                    return Err(need().into());
                }
                let y = per_rows(x, rows, |xg, gi| n.forward(xg, mods[gi]))?;
                Ok((y, mods.iter().map(|m| &m.gate).collect()))
            }
        }
    }
}

/// `x + y`, or with gates `x + y * gate` per group of `rows` batch rows.
fn gated_residual(x: &Tensor, y: &Tensor, gates: &[&Tensor], rows: &[usize]) -> Result<Tensor> {
    if gates.is_empty() {
        return Ok((x + y)?);
    }
    let dt = y.dtype();
    per_rows(x, rows, |xg, gi| {
        let yg = if rows.len() == 1 {
            y.clone()
        } else {
            y.narrow(0, row_start(rows, gi), rows[gi])?
        };
        Ok((xg + yg.broadcast_mul(&gates[gi].to_dtype(dt)?)?)?)
    })
}

/// The first batch row of group `gi`.
fn row_start(rows: &[usize], gi: usize) -> usize {
    rows[..gi].iter().sum()
}

/// `f` applied to each group's batch rows of `x` (consecutive, `rows[g]` each), the results
/// concatenated along the batch; one group is `f(x)` itself (no copy).
fn per_rows(
    x: &Tensor,
    rows: &[usize],
    mut f: impl FnMut(&Tensor, usize) -> Result<Tensor>,
) -> Result<Tensor> {
    if rows.len() == 1 {
        return f(x, 0);
    }
    let mut parts = Vec::with_capacity(rows.len());
    let mut first = 0;
    for (gi, &n) in rows.iter().enumerate() {
        parts.push(f(&x.narrow(0, first, n)?, gi)?);
        first += n;
    }
    Ok(Tensor::cat(&parts, 0)?)
}

/// Rotary embedding of `x` `[B, H, T, hd]` with tables `[T, hd/2]` (shared by the batch) or
/// `[B, T, hd/2]` (per batch row). candle's fused rope has no backward pass: tensors that
/// carry gradients take composed ops (see `RmsNorm::forward`).
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> candle_core::Result<Tensor> {
    if !x.track_op() {
        return candle_nn::rotary_emb::rope(x, cos, sin);
    }
    if cos.rank() == 2 {
        return candle_nn::rotary_emb::rope_slow(x, cos, sin);
    }
    // Per-row tables: x * cos + rotate_half(x) * sin with the tables broadcast over heads.
    let half = x.dim(candle_core::D::Minus1)? / 2;
    let cos = Tensor::cat(&[cos, cos], candle_core::D::Minus1)?.unsqueeze(1)?;
    let sin = Tensor::cat(&[sin, sin], candle_core::D::Minus1)?.unsqueeze(1)?;
    let x1 = x.narrow(candle_core::D::Minus1, 0, half)?;
    let x2 = x.narrow(candle_core::D::Minus1, half, half)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], candle_core::D::Minus1)?;
    x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?
}

struct Layer {
    in_norm: Norm,
    /// q, k and v projections stacked into one `[width, (heads + 2*kv_heads) * hd]` matmul.
    qkv: Linear,
    o: Linear,
    post_norm: Norm,
    /// gate and up projections stacked: one matmul, then a fused GeGLU.
    gate_up: Linear,
    down: Linear,
}

/// The per-step adaptive-norm modulations of every layer (PI0.5's expert), for one time.
pub struct StepModulation {
    layers: Vec<(Option<Modulation>, Option<Modulation>)>,
    final_norm: Option<Modulation>,
}

/// One group of suffix rows for [`Decoder::forward_suffix_groups`]: `rows` consecutive batch
/// rows that attend to `cache` and sit at positions `start..start+T`.
#[derive(Clone, Copy)]
pub struct SuffixGroup<'a> {
    pub cache: &'a KvCache,
    pub start: usize,
    pub rows: usize,
}

/// One decoder stack. Its hidden states, matrices and K/V cache are in `dtype` (f32, or
/// bf16 under the mixed rule); norms and softmax compute in f32.
pub struct Decoder {
    pub dims: DecoderDims,
    flavor: Flavor,
    layers: Vec<Layer>,
    final_norm: Norm,
    device: Device,
    dtype: DType,
}

/// The prefix one group of suffix rows attends to: keys and values `[Hkv, P, hd]` and how
/// many consecutive batch rows (samples) read it.
#[derive(Clone, Copy)]
pub struct GroupPrefix<'a> {
    pub k: &'a Tensor,
    pub v: &'a Tensor,
    pub rows: usize,
}

/// Attention of `q` `[B, Hq, T, hd]` (RoPE applied, already scaled) over the tokens' own keys
/// `ks`, `vs` `[B, Hkv, T, hd]`, preceded, when `prefixes` is not empty, by the prefix of each
/// sample's group: the groups cover the `B` samples in order, `rows` each. `bias` `[T, T]`
/// masks own keys (0 or a large finite negative). Returns `[B, Hq, T, hd]`.
pub fn attend(
    q: &Tensor,
    ks: &Tensor,
    vs: &Tensor,
    prefixes: &[GroupPrefix<'_>],
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, hq, t, hd) = q.dims4()?;
    let hkv = ks.dim(1)?;
    let g = hq / hkv;
    let mut outs = Vec::with_capacity(hkv);
    for j in 0..hkv {
        // Query heads j*g .. j*g+g share KV head j (HF `repeat_kv` order).
        let qj = q.narrow(1, j * g, g)?.reshape((b, g * t, hd))?;
        let ksj = ks.narrow(1, j, 1)?.squeeze(1)?;
        let vsj = vs.narrow(1, j, 1)?.squeeze(1)?;
        let out = if prefixes.is_empty() {
            softmax(&own_scores(&qj, &ksj, bias, g)?)?
                .to_dtype(vsj.dtype())?
                .matmul(&vsj)?
        } else {
            let heads: Vec<(Tensor, Tensor, usize)> = prefixes
                .iter()
                .map(|p| Ok((p.k.get(j)?, p.v.get(j)?, p.rows)))
                .collect::<Result<_>>()?;
            let blocks: Vec<super::kernels::PrefixBlock<'_>> = heads
                .iter()
                .map(|(k, v, rows)| super::kernels::PrefixBlock {
                    k,
                    v,
                    samples: *rows,
                })
                .collect();
            match super::kernels::prefix_attention_groups(&qj, &blocks, &ksj, &vsj, bias)? {
                Some(out) => out,
                None => {
                    // Composed ops, one group at a time (each against its own prefix).
                    let mut parts = Vec::with_capacity(heads.len());
                    let mut first = 0;
                    for (kp, vp, rows) in &heads {
                        let (qg, ksg, vsg) = if heads.len() == 1 {
                            (qj.clone(), ksj.clone(), vsj.clone())
                        } else {
                            (
                                qj.narrow(0, first, *rows)?,
                                ksj.narrow(0, first, *rows)?,
                                vsj.narrow(0, first, *rows)?,
                            )
                        };
                        first += rows;
                        parts.push(attend_prefix_composed(&qg, kp, vp, &ksg, &vsg, bias, g)?);
                    }
                    if parts.len() == 1 {
                        parts.pop().expect("one group")
                    } else {
                        Tensor::cat(&parts, 0)?
                    }
                }
            }
        };
        outs.push(out.reshape((b, g, t, hd))?);
    }
    Ok(if hkv == 1 {
        outs.pop().expect("one head group")
    } else {
        Tensor::cat(&outs, 1)?
    })
}

/// One KV head's attention of query rows `qj` `[B, g*T, hd]` over a shared prefix `kp`, `vp`
/// `[P, hd]` and their own keys, composed from candle's ops (devices and dtypes the fused
/// kernel does not take, tensors that carry gradients).
fn attend_prefix_composed(
    qj: &Tensor,
    kp: &Tensor,
    vp: &Tensor,
    ksj: &Tensor,
    vsj: &Tensor,
    bias: Option<&Tensor>,
    g: usize,
) -> Result<Tensor> {
    let (b, gt, hd) = qj.dims3()?;
    let own = own_scores(qj, ksj, bias, g)?;
    let p = kp.dim(0)?;
    // Every sample reads the same prefix keys and values: fold the batch into the rows, one
    // gemm each for the scores and the shared-V product.
    let rows = qj.reshape((b * gt, hd))?;
    let pre = rows
        .matmul(&kp.t()?)?
        .reshape((b, gt, p))?
        .to_dtype(DType::F32)?;
    let (probs_p, probs_s) = super::kernels::joint_softmax(&pre, &own)?;
    let dt = vsj.dtype();
    let out_p = probs_p
        .to_dtype(dt)?
        .reshape((b * gt, p))?
        .matmul(vp)?
        .reshape((b, gt, hd))?;
    let out_s = probs_s.to_dtype(dt)?.matmul(vsj)?;
    Ok((out_p + out_s)?)
}

/// The scores of query rows `qj` `[B, g*T, hd]` against their own keys `ksj` `[B, T, hd]`,
/// in f32 (as HF's eager attention), plus the `[T, T]` mask repeated over the `g` heads.
fn own_scores(qj: &Tensor, ksj: &Tensor, bias: Option<&Tensor>, g: usize) -> Result<Tensor> {
    let own = qj.matmul(&ksj.t()?)?.to_dtype(DType::F32)?;
    Ok(match bias {
        Some(bias) => own.broadcast_add(&bias.repeat((g, 1))?)?,
        None => own,
    })
}

impl Decoder {
    /// Loads `depth` layers under `prefix` (`...layers.{i}`) and `prefix.norm`.
    pub fn load(
        w: &Weights,
        prefix: &str,
        dims: &DecoderDims,
        adaptive: bool,
        flavor: Flavor,
    ) -> Result<Self> {
        let (d, hd) = (dims.width, dims.head_dim);
        let mut layers = Vec::with_capacity(dims.depth);
        for i in 0..dims.depth {
            let l = format!("{prefix}.layers.{i}");
            let get = |name: &str, rows: usize, cols: usize| {
                w.get(&format!("{l}.{name}.weight"), &[rows, cols])
            };
            let (q, kk, vv) = (
                get("self_attn.q_proj", dims.heads * hd, d)?,
                get("self_attn.k_proj", dims.kv_heads * hd, d)?,
                get("self_attn.v_proj", dims.kv_heads * hd, d)?,
            );
            let (g, u) = (
                get("mlp.gate_proj", dims.mlp, d)?,
                get("mlp.up_proj", dims.mlp, d)?,
            );
            layers.push(Layer {
                in_norm: Norm::load(w, &format!("{l}.input_layernorm"), d, adaptive, flavor)?,
                qkv: Linear::new(&Tensor::cat(&[&q, &kk, &vv], 0)?, None)?,
                o: Linear::load(
                    w,
                    &format!("{l}.self_attn.o_proj"),
                    dims.heads * hd,
                    d,
                    false,
                )?,
                post_norm: Norm::load(
                    w,
                    &format!("{l}.post_attention_layernorm"),
                    d,
                    adaptive,
                    flavor,
                )?,
                gate_up: Linear::new(&Tensor::cat(&[&g, &u], 0)?, None)?,
                down: Linear::load(w, &format!("{l}.mlp.down_proj"), dims.mlp, d, false)?,
            });
        }
        let dtype = layers.first().map(|l| l.qkv.dtype()).unwrap_or(DType::F32);
        Ok(Decoder {
            dims: dims.clone(),
            flavor,
            layers,
            final_norm: Norm::load(w, &format!("{prefix}.norm"), d, adaptive, flavor)?,
            device: w.placement().device.clone(),
            dtype,
        })
    }

    fn rope(&self, start: usize, len: usize) -> Result<(Tensor, Tensor)> {
        self.flavor
            .rope_tables(start, len, self.dims.head_dim, &self.device, self.dtype)
    }

    /// The dtype of the hidden states and the K/V cache.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Computes every layer's adaptive-norm modulation from the time condition `[width]`.
    pub fn modulation(&self, cond: &Tensor) -> Result<StepModulation> {
        let mut all = self.modulation_groups(&cond.unsqueeze(0)?)?;
        Ok(all.pop().expect("one condition, one modulation"))
    }

    /// Every layer's adaptive-norm modulations for `G` time conditions `[G, width]` at once
    /// (one matmul per norm over all conditions), one [`StepModulation`] per condition.
    pub fn modulation_groups(&self, cond: &Tensor) -> Result<Vec<StepModulation>> {
        let g = cond.dim(0)?;
        let per_norm = |n: &Norm| -> Result<Vec<Option<Modulation>>> {
            Ok(match n {
                Norm::Plain(_) => (0..g).map(|_| None).collect(),
                Norm::Ada(n) => n.modulation_groups(cond)?.into_iter().map(Some).collect(),
            })
        };
        let mut out: Vec<StepModulation> = (0..g)
            .map(|_| StepModulation {
                layers: Vec::with_capacity(self.layers.len()),
                final_norm: None,
            })
            .collect();
        for l in &self.layers {
            let ins = per_norm(&l.in_norm)?;
            let posts = per_norm(&l.post_norm)?;
            for (m, (a, b)) in out.iter_mut().zip(ins.into_iter().zip(posts)) {
                m.layers.push((a, b));
            }
        }
        for (m, f) in out.iter_mut().zip(per_norm(&self.final_norm)?) {
            m.final_norm = f;
        }
        Ok(out)
    }

    /// q, k, v of `x` `[B, T, width]` with RoPE at `cos`/`sin` (`[T, hd/2]`, or `[B, T, hd/2]`
    /// per batch row); q pre-scaled by hd^-1/2.
    fn qkv(
        &self,
        l: &Layer,
        y: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, t, _) = y.dims3()?;
        let (h, kv, hd) = (self.dims.heads, self.dims.kv_heads, self.dims.head_dim);
        let qkv = l.qkv.forward(y)?;
        let q = split_heads(&qkv.narrow(2, 0, h * hd)?, b, t, h, hd)?;
        let k = split_heads(&qkv.narrow(2, h * hd, kv * hd)?, b, t, kv, hd)?;
        let v = split_heads(&qkv.narrow(2, (h + kv) * hd, kv * hd)?, b, t, kv, hd)?;
        let q = apply_rope(&q, cos, sin)?;
        let k = apply_rope(&k, cos, sin)?;
        // For the Gemma and SmolVLM head dims (16, 64, 256) hd^-1/2 is a power of two, so scaling q
        // instead of the scores (as HF does) is exact; for other dims it differs by rounding
        // only.
        let q = (q * (1.0 / (hd as f64).sqrt()))?;
        Ok((q, k, v))
    }

    /// The rest of a layer after attention; `gates` are the adaptive norms' gates per group
    /// of `rows` batch rows (`gates.1` the post-attention norm's modulations).
    fn finish_layer(
        &self,
        l: &Layer,
        x: &Tensor,
        att: &Tensor,
        gates: (&[&Tensor], &[Option<&Modulation>]),
        rows: &[usize],
    ) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let att = att.transpose(1, 2)?.contiguous()?.reshape((b, t, ()))?;
        let o = l.o.forward(&att)?;
        let x = gated_residual(x, &o, gates.0, rows)?;
        let (y, gate2) = l.post_norm.forward_rows(&x, gates.1, rows)?;
        let m = self.flavor.gated(&l.gate_up.forward(&y)?)?;
        let m = l.down.forward(&m)?;
        let out = gated_residual(&x, &m, &gate2, rows)?;
        debug_assert_eq!(out.dims3()?, (b, t, d));
        Ok(out)
    }

    /// Runs the prefix `x` `[P, width]` (all tokens valid, bidirectional) through the
    /// stack and returns its K/V cache. With `keep_hidden`, also each layer's output
    /// hidden states `[P, width]` (layer 1..=L), for the critic; without it the last
    /// layer's attention output and MLP, which nothing reads, are skipped.
    pub fn prefill(&self, x: &Tensor, keep_hidden: bool) -> Result<(KvCache, Vec<Tensor>)> {
        let mut out = self.prefill_batch(&[x], &[], keep_hidden)?;
        Ok(out.pop().expect("one prefix, one cache"))
    }

    /// [`Decoder::prefill`] of several independent prefixes `xs[i]` `[P_i, width]` in one pass:
    /// their tokens are concatenated into one `[sum P_i, width]` matrix for the norms and
    /// every linear layer (QKV, out, MLP), while RoPE (positions `0..P_i` each) and attention
    /// are per prefix, with the same shapes as alone. Each result owns its tensors (nothing
    /// is shared between prefixes, so each context can be dropped on its own).
    ///
    /// `biases` is empty (every prefix bidirectional) or one `[P_i, P_i]` mask per prefix
    /// (0 or a large finite negative; SmolVLA's state token is a block of its own).
    pub fn prefill_batch(
        &self,
        xs: &[&Tensor],
        biases: &[Tensor],
        keep_hidden: bool,
    ) -> Result<Vec<(KvCache, Vec<Tensor>)>> {
        let n = xs.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        if !biases.is_empty() && biases.len() != n {
            return Err(candle_core::Error::Msg(format!(
                "{} prefix masks for {n} prefixes",
                biases.len()
            ))
            .into());
        }
        let bias = |i: usize| biases.get(i);
        let lens: Vec<usize> = xs
            .iter()
            .map(|x| x.dim(0))
            .collect::<candle_core::Result<_>>()?;
        let offs: Vec<usize> = lens
            .iter()
            .scan(0, |o, &p| {
                let first = *o;
                *o += p;
                Some(first)
            })
            .collect();
        let (cos, sin, x) = if n == 1 {
            let (cos, sin) = self.rope(0, lens[0])?;
            (cos, sin, xs[0].clone())
        } else {
            // The tables for 0..P_i are the first P_i rows of the longest one.
            let (cos, sin) = self.rope(0, lens.iter().copied().max().unwrap_or(0))?;
            let cut = |t: &Tensor| -> Result<Tensor> {
                let parts: Vec<Tensor> = lens
                    .iter()
                    .map(|&p| t.narrow(0, 0, p))
                    .collect::<candle_core::Result<_>>()?;
                Ok(Tensor::cat(&parts, 0)?)
            };
            (cut(&cos)?, cut(&sin)?, Tensor::cat(xs, 0)?)
        };
        let mut x = x.unsqueeze(0)?.to_dtype(self.dtype)?;
        // Prefix i's part of `[1, heads, sum P, hd]` (`dim` 2) or `[sum P, width]` (`dim` 0),
        // copied out of the shared tensor when there are several prefixes: into storage of
        // its own size (`force_contiguous`; candle's `copy` would clone the whole shared
        // storage and keep an offset into it, so every context would hold all of them).
        let own = |t: &Tensor, dim: usize, i: usize| -> Result<Tensor> {
            Ok(if n == 1 {
                t.clone()
            } else {
                t.narrow(dim, offs[i], lens[i])?.force_contiguous()?
            })
        };
        let mut caches: Vec<Vec<(Tensor, Tensor)>> = (0..n)
            .map(|_| Vec::with_capacity(self.layers.len()))
            .collect();
        let mut hidden: Vec<Vec<Tensor>> = (0..n).map(|_| Vec::new()).collect();
        let last = self.layers.len() - 1;
        for (li, l) in self.layers.iter().enumerate() {
            let (y, _) = l.in_norm.forward_rows(&x, &[None], &[1])?;
            let (q, k, v) = self.qkv(l, &y, &cos, &sin)?;
            for (i, cache) in caches.iter_mut().enumerate() {
                cache.push((own(&k, 2, i)?.squeeze(0)?, own(&v, 2, i)?.squeeze(0)?));
            }
            if li == last && !keep_hidden {
                break;
            }
            let att = if n == 1 {
                attend(&q, &k, &v, &[], bias(0))?
            } else {
                let parts: Vec<Tensor> = (0..n)
                    .map(|i| {
                        let part = |t: &Tensor| t.narrow(2, offs[i], lens[i]);
                        attend(&part(&q)?, &part(&k)?, &part(&v)?, &[], bias(i))
                    })
                    .collect::<Result<_>>()?;
                Tensor::cat(&parts, 2)?
            };
            x = self.finish_layer(l, &x, &att, (&[], &[None]), &[1])?;
            if keep_hidden {
                let flat = x.squeeze(0)?;
                for (i, h) in hidden.iter_mut().enumerate() {
                    h.push(own(&flat, 0, i)?);
                }
            }
        }
        Ok(caches
            .into_iter()
            .zip(hidden)
            .zip(lens)
            .map(|((layers, hidden), len)| (KvCache { layers, len }, hidden))
            .collect())
    }

    /// Runs tokens `x` `[B, T, width]` through every layer, each group of batch rows at its
    /// own positions `start..start+T`, attending to its own prefix cache and to each other
    /// under `bias` `[T, T]`; `mods` (one per group) modulate adaptive norms; `on_layer` sees
    /// each layer's output. Returns the last layer's output (not normed).
    fn run_over_caches(
        &self,
        x: &Tensor,
        groups: &[SuffixGroup<'_>],
        bias: Option<&Tensor>,
        mods: Option<&[&StepModulation]>,
        mut on_layer: impl FnMut(&Tensor),
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let rows: Vec<usize> = groups.iter().map(|g| g.rows).collect();
        if groups.is_empty() || rows.iter().sum::<usize>() != b || rows.contains(&0) {
            return Err(candle_core::Error::Msg(format!(
                "suffix groups of {rows:?} rows do not cover the batch of {b}"
            ))
            .into());
        }
        if mods.is_some_and(|m| m.len() != groups.len()) {
            return Err(candle_core::Error::Msg(
                "one modulation per suffix group is needed".into(),
            )
            .into());
        }
        let starts: Vec<(usize, usize)> = groups.iter().map(|g| (g.start, g.rows)).collect();
        let (cos, sin) = self.flavor.rope_for_groups(
            &starts,
            t,
            self.dims.head_dim,
            &self.device,
            self.dtype,
        )?;
        let mut x = x.to_dtype(self.dtype)?;
        let pick = |i: usize, second: bool| -> Vec<Option<&Modulation>> {
            match mods {
                Some(ms) => ms
                    .iter()
                    .map(|m| {
                        let (a, b) = &m.layers[i];
                        if second {
                            b.as_ref()
                        } else {
                            a.as_ref()
                        }
                    })
                    .collect(),
                None => vec![None; groups.len()],
            }
        };
        for (i, l) in self.layers.iter().enumerate() {
            let (m1, m2) = (pick(i, false), pick(i, true));
            let (y, gate1) = l.in_norm.forward_rows(&x, &m1, &rows)?;
            let (q, k, v) = self.qkv(l, &y, &cos, &sin)?;
            let prefixes: Vec<GroupPrefix<'_>> = groups
                .iter()
                .map(|g| {
                    let (k, v) = &g.cache.layers[i];
                    GroupPrefix { k, v, rows: g.rows }
                })
                .collect();
            let att = attend(&q, &k, &v, &prefixes, bias)?;
            x = self.finish_layer(l, &x, &att, (&gate1, &m2), &rows)?;
            on_layer(&x);
        }
        Ok(x)
    }

    /// Runs suffix tokens `x` `[B, T, width]` at positions `start..start+T` through the
    /// stack, attending to the shared prefix `cache` and to each other under `bias`
    /// `[T, T]`. Returns the final-normed hidden states `[B, T, width]`.
    pub fn forward_suffix(
        &self,
        x: &Tensor,
        cache: &KvCache,
        start: usize,
        bias: Option<&Tensor>,
        m: Option<&StepModulation>,
    ) -> Result<Tensor> {
        let group = SuffixGroup {
            cache,
            start,
            rows: x.dim(0)?,
        };
        let mods = m.map(|m| [m]);
        self.forward_suffix_groups(x, &[group], bias, mods.as_ref().map(|m| &m[..]))
    }

    /// [`Decoder::forward_suffix`] for several groups of batch rows in one pass: the rows of
    /// all groups go through the norms and every linear layer as one matrix; each group
    /// attends to its own prefix cache at its own positions, with its own modulation
    /// (`mods[g]`, PI0.5) when given. `groups` cover `x`'s batch in order. Returns the
    /// final-normed hidden states `[B, T, width]`.
    pub fn forward_suffix_groups(
        &self,
        x: &Tensor,
        groups: &[SuffixGroup<'_>],
        bias: Option<&Tensor>,
        mods: Option<&[&StepModulation]>,
    ) -> Result<Tensor> {
        let x = self.run_over_caches(x, groups, bias, mods, |_| ())?;
        let rows: Vec<usize> = groups.iter().map(|g| g.rows).collect();
        let fin: Vec<Option<&Modulation>> = match mods {
            Some(ms) => ms.iter().map(|m| m.final_norm.as_ref()).collect(),
            None => vec![None; groups.len()],
        };
        let (y, _) = self.final_norm.forward_rows(&x, &fin, &rows)?;
        Ok(y)
    }

    /// Runs an extra block of tokens `x` `[B, T, width]` after the prefix (they attend to
    /// the prefix and to each other; nothing attends to them) and returns each layer's
    /// output `[B, T, width]`, layers 1..=L.
    pub fn block_hidden(&self, x: &Tensor, cache: &KvCache, start: usize) -> Result<Vec<Tensor>> {
        let mut out = Vec::with_capacity(self.layers.len());
        let group = SuffixGroup {
            cache,
            start,
            rows: x.dim(0)?,
        };
        self.run_over_caches(x, &[group], None, None, |h| out.push(h.clone()))?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{CpuStorage, Storage, Tensor};

    use crate::model::{LoadOptions, Policy, PreparedObservation};

    /// The elements of the storage behind a CPU f32 tensor (not only its view).
    fn storage_len(t: &Tensor) -> usize {
        let (s, _) = t.storage_and_layout();
        match &*s {
            Storage::Cpu(CpuStorage::F32(v)) => v.len(),
            _ => panic!("CPU f32 expected"),
        }
    }

    // Each context of a batched prefill owns storage of its own size: nothing of the batch's
    // shared tensors is kept alive by a context (which would multiply the memory of every
    // context by the batch size, unseen by `byte_size`).
    #[test]
    fn batched_contexts_own_compact_storage() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/lerobot/tiny_pi0");
        let p = Policy::load(&dir, &LoadOptions::default()).unwrap();
        let info = p.info();
        let side = info.image_size;
        let obs = |k: usize, tokens: usize| PreparedObservation {
            images: (0..info.cameras.len())
                .map(|c| Some(vec![0.1 * (k + c) as f32; 3 * side * side]))
                .collect(),
            state_norm: vec![0.0; info.state_dim],
            tokens: (0..tokens as u32).map(|i| 2 + i).collect(),
        };
        let (a, b) = (obs(0, 5), obs(1, 9));
        let ctxs = p.prefill_batch(&[&a, &b], true).unwrap();
        for ctx in &ctxs {
            for (k, v) in &ctx.cache().layers {
                assert_eq!(storage_len(k), k.elem_count());
                assert_eq!(storage_len(v), v.elem_count());
            }
            for h in ctx.hidden() {
                assert_eq!(storage_len(h), h.elem_count());
            }
        }
    }
}
