//! Gemma decoder stacks: the VLM (prefill over the prefix) and the action expert (joint
//! attention over the shared prefix cache plus its own suffix tokens).
//!
//! The prefix K/V cache is an explicit immutable value ([`KvCache`]): the expert reads it
//! for all N samples through stride-0 broadcasts, never copying it N times.

use candle_core::{DType, Device, Tensor};

use super::config::GemmaDims;
use super::layers::{
    geglu, rope_tables, softmax, split_heads, AdaRmsNorm, GemmaRmsNorm, Linear, Modulation,
    ROPE_THETA,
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

enum Norm {
    Plain(GemmaRmsNorm),
    Ada(AdaRmsNorm),
}

impl Norm {
    fn load(w: &Weights, key: &str, dim: usize, ada: bool) -> Result<Self> {
        Ok(if ada {
            Norm::Ada(AdaRmsNorm::load(w, key, dim, dim)?)
        } else {
            Norm::Plain(GemmaRmsNorm::load(w, key, dim)?)
        })
    }

    /// Normalizes; returns the gate of an adaptive norm.
    fn forward<'a>(
        &self,
        x: &Tensor,
        m: Option<&'a Modulation>,
    ) -> Result<(Tensor, Option<&'a Tensor>)> {
        match (self, m) {
            (Norm::Plain(n), _) => Ok((n.forward(x)?, None)),
            (Norm::Ada(n), Some(m)) => Ok((n.forward(x, m)?, Some(&m.gate))),
            (Norm::Ada(_), None) => Err(candle_core::Error::Msg(
                "adaptive RMSNorm needs a time condition".into(),
            )
            .into()),
        }
    }

    fn modulation(&self, cond: &Tensor) -> Result<Option<Modulation>> {
        match self {
            Norm::Plain(_) => Ok(None),
            Norm::Ada(n) => Ok(Some(n.modulation(cond)?)),
        }
    }
}

fn gated_residual(x: &Tensor, y: &Tensor, gate: Option<&Tensor>) -> Result<Tensor> {
    Ok(match gate {
        None => (x + y)?,
        Some(g) => (x + y.broadcast_mul(&g.to_dtype(y.dtype())?)?)?,
    })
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

/// The per-step adaptive-norm modulations of every layer (PI0.5's expert).
pub struct StepModulation {
    layers: Vec<(Option<Modulation>, Option<Modulation>)>,
    final_norm: Option<Modulation>,
}

/// One Gemma stack. Its hidden states, matrices and K/V cache are in `dtype` (f32, or bf16
/// under the mixed rule); norms and softmax compute in f32.
pub struct Gemma {
    pub dims: GemmaDims,
    layers: Vec<Layer>,
    final_norm: Norm,
    device: Device,
    dtype: DType,
}

/// Attention of `q` `[B, Hq, T, hd]` (RoPE applied, already scaled) over the optional shared
/// prefix `(k, v)` `[Hkv, P, hd]` followed by the tokens' own keys `ks`, `vs`
/// `[B, Hkv, T, hd]`. `bias` `[T, T]` masks own keys (0 or a large finite negative).
/// Returns `[B, Hq, T, hd]`.
fn attend(
    q: &Tensor,
    ks: &Tensor,
    vs: &Tensor,
    prefix: Option<(&Tensor, &Tensor)>,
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
        let out = match prefix {
            None => softmax(&own_scores(&qj, &ksj, bias, g)?)?
                .to_dtype(vsj.dtype())?
                .matmul(&vsj)?,
            Some((kp, vp)) => {
                let (kp, vp) = (kp.get(j)?, vp.get(j)?);
                match super::kernels::prefix_attention(&qj, &kp, &vp, &ksj, &vsj, bias)? {
                    Some(out) => out,
                    None => {
                        let own = own_scores(&qj, &ksj, bias, g)?;
                        let p = kp.dim(0)?;
                        // Every sample reads the same prefix keys and values: fold the
                        // batch into the rows, one gemm each for the scores and the
                        // shared-V product.
                        let rows = qj.reshape((b * g * t, hd))?;
                        let pre = rows
                            .matmul(&kp.t()?)?
                            .reshape((b, g * t, p))?
                            .to_dtype(DType::F32)?;
                        let (probs_p, probs_s) = super::kernels::joint_softmax(&pre, &own)?;
                        let dt = vsj.dtype();
                        let out_p = probs_p
                            .to_dtype(dt)?
                            .reshape((b * g * t, p))?
                            .matmul(&vp)?
                            .reshape((b, g * t, hd))?;
                        let out_s = probs_s.to_dtype(dt)?.matmul(&vsj)?;
                        (out_p + out_s)?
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

/// The scores of query rows `qj` `[B, g*T, hd]` against their own keys `ksj` `[B, T, hd]`,
/// in f32 (as HF's eager attention), plus the `[T, T]` mask repeated over the `g` heads.
fn own_scores(qj: &Tensor, ksj: &Tensor, bias: Option<&Tensor>, g: usize) -> Result<Tensor> {
    let own = qj.matmul(&ksj.t()?)?.to_dtype(DType::F32)?;
    Ok(match bias {
        Some(bias) => own.broadcast_add(&bias.repeat((g, 1))?)?,
        None => own,
    })
}

impl Gemma {
    /// Loads `depth` layers under `prefix` (`...layers.{i}`) and `prefix.norm`.
    pub fn load(w: &Weights, prefix: &str, dims: &GemmaDims, adaptive: bool) -> Result<Self> {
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
                in_norm: Norm::load(w, &format!("{l}.input_layernorm"), d, adaptive)?,
                qkv: Linear::new(&Tensor::cat(&[&q, &kk, &vv], 0)?, None)?,
                o: Linear::load(
                    w,
                    &format!("{l}.self_attn.o_proj"),
                    dims.heads * hd,
                    d,
                    false,
                )?,
                post_norm: Norm::load(w, &format!("{l}.post_attention_layernorm"), d, adaptive)?,
                gate_up: Linear::new(&Tensor::cat(&[&g, &u], 0)?, None)?,
                down: Linear::load(w, &format!("{l}.mlp.down_proj"), dims.mlp, d, false)?,
            });
        }
        let dtype = layers.first().map(|l| l.qkv.dtype()).unwrap_or(DType::F32);
        Ok(Gemma {
            dims: dims.clone(),
            layers,
            final_norm: Norm::load(w, &format!("{prefix}.norm"), d, adaptive)?,
            device: w.placement().device.clone(),
            dtype,
        })
    }

    fn rope(&self, start: usize, len: usize) -> Result<(Tensor, Tensor)> {
        rope_tables(
            start,
            len,
            self.dims.head_dim,
            ROPE_THETA,
            &self.device,
            self.dtype,
        )
    }

    /// The dtype of the hidden states and the K/V cache.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Computes every layer's adaptive-norm modulation from the time condition `[width]`.
    pub fn modulation(&self, cond: &Tensor) -> Result<StepModulation> {
        let mut layers = Vec::with_capacity(self.layers.len());
        for l in &self.layers {
            layers.push((l.in_norm.modulation(cond)?, l.post_norm.modulation(cond)?));
        }
        Ok(StepModulation {
            layers,
            final_norm: self.final_norm.modulation(cond)?,
        })
    }

    /// q, k, v of `x` `[B, T, width]` with RoPE at `cos`/`sin`; q pre-scaled by hd^-1/2.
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
        // The fused rope has no backward pass; see `GemmaRmsNorm::forward`.
        type Rope = fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>;
        let rope: Rope = if q.track_op() || k.track_op() {
            candle_nn::rotary_emb::rope_slow
        } else {
            candle_nn::rotary_emb::rope
        };
        let q = rope(&q, cos, sin)?;
        let k = rope(&k, cos, sin)?;
        // For the Gemma head dims (16, 64, 256) hd^-1/2 is a power of two, so scaling q
        // instead of the scores (as HF does) is exact; for other dims it differs by rounding
        // only.
        let q = (q * (1.0 / (hd as f64).sqrt()))?;
        Ok((q, k, v))
    }

    fn finish_layer(
        &self,
        l: &Layer,
        x: &Tensor,
        att: &Tensor,
        gates: (Option<&Tensor>, Option<&Modulation>),
    ) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let att = att.transpose(1, 2)?.contiguous()?.reshape((b, t, ()))?;
        let o = l.o.forward(&att)?;
        let x = gated_residual(x, &o, gates.0)?;
        let (y, gate2) = l.post_norm.forward(&x, gates.1)?;
        let m = geglu(&l.gate_up.forward(&y)?)?;
        let m = l.down.forward(&m)?;
        let out = gated_residual(&x, &m, gate2)?;
        debug_assert_eq!(out.dims3()?, (b, t, d));
        Ok(out)
    }

    /// Runs the prefix `x` `[P, width]` (all tokens valid, bidirectional) through the
    /// stack and returns its K/V cache. With `keep_hidden`, also each layer's output
    /// hidden states `[P, width]` (layer 1..=L), for the critic; without it the last
    /// layer's attention output and MLP, which nothing reads, are skipped.
    pub fn prefill(&self, x: &Tensor, keep_hidden: bool) -> Result<(KvCache, Vec<Tensor>)> {
        let p = x.dim(0)?;
        let (cos, sin) = self.rope(0, p)?;
        let mut x = x.unsqueeze(0)?.to_dtype(self.dtype)?;
        let mut cache = Vec::with_capacity(self.layers.len());
        let mut hidden = Vec::new();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let (y, _) = l.in_norm.forward(&x, None)?;
            let (q, k, v) = self.qkv(l, &y, &cos, &sin)?;
            cache.push((k.squeeze(0)?, v.squeeze(0)?));
            if i == last && !keep_hidden {
                break;
            }
            let att = attend(&q, &k, &v, None, None)?;
            x = self.finish_layer(l, &x, &att, (None, None))?;
            if keep_hidden {
                hidden.push(x.squeeze(0)?);
            }
        }
        Ok((
            KvCache {
                layers: cache,
                len: p,
            },
            hidden,
        ))
    }

    /// Runs tokens `x` `[B, T, width]` at positions `start..start+T` through every layer,
    /// attending to the shared prefix `cache` and to each other under `bias` `[T, T]`;
    /// `on_layer` sees each layer's output. Returns the last layer's output (not normed).
    fn run_over_cache(
        &self,
        x: &Tensor,
        cache: &KvCache,
        start: usize,
        bias: Option<&Tensor>,
        m: Option<&StepModulation>,
        mut on_layer: impl FnMut(&Tensor),
    ) -> Result<Tensor> {
        let t = x.dim(1)?;
        let (cos, sin) = self.rope(start, t)?;
        let mut x = x.to_dtype(self.dtype)?;
        for (i, l) in self.layers.iter().enumerate() {
            let (m1, m2) = match m {
                Some(m) => (m.layers[i].0.as_ref(), m.layers[i].1.as_ref()),
                None => (None, None),
            };
            let (y, gate1) = l.in_norm.forward(&x, m1)?;
            let (q, k, v) = self.qkv(l, &y, &cos, &sin)?;
            let (kp, vp) = &cache.layers[i];
            let att = attend(&q, &k, &v, Some((kp, vp)), bias)?;
            x = self.finish_layer(l, &x, &att, (gate1, m2))?;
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
        let x = self.run_over_cache(x, cache, start, bias, m, |_| ())?;
        let (y, _) = self
            .final_norm
            .forward(&x, m.and_then(|m| m.final_norm.as_ref()))?;
        Ok(y)
    }

    /// Runs an extra block of tokens `x` `[B, T, width]` after the prefix (they attend to
    /// the prefix and to each other; nothing attends to them) and returns each layer's
    /// output `[B, T, width]`, layers 1..=L.
    pub fn block_hidden(&self, x: &Tensor, cache: &KvCache, start: usize) -> Result<Vec<Tensor>> {
        let mut out = Vec::with_capacity(self.layers.len());
        self.run_over_cache(x, cache, start, None, None, |h| out.push(h.clone()))?;
        Ok(out)
    }
}
