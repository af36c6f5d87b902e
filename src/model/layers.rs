//! Shared building blocks: linear layers with pre-transposed weights, RMSNorm (Gemma's
//! `x * rsqrt(mean(x^2) + eps) * (1 + w)` and Llama's `* w`, computed in f32 whatever the hidden dtype),
//! adaptive RMSNorm, LayerNorm, RoPE tables and the sin-cos time embedding (computed in f64
//! like LeRobot). A linear layer multiplies in its weight's dtype and casts its input to
//! it, which is how the mixed bf16 rule of [`super::placement`] flows through the model.

use candle_core::{DType, Device, Tensor};

use super::weights::Weights;
use super::Result;

/// `y = x W^T + b`, with `W^T` stored contiguous `[in, out]` so every call is one gemm over
/// all rows (`x` is flattened to 2-D first).
#[derive(Clone)]
pub struct Linear {
    wt: Tensor,
    b: Option<Tensor>,
    out: usize,
    /// Stays on candle's matmul in an OpenBLAS build ([`Linear::row_invariant`]).
    #[cfg_attr(not(feature = "openblas"), allow(dead_code))]
    row_invariant: bool,
}

impl Linear {
    /// From a `[out, in]` weight and an optional `[out]` bias.
    pub fn new(weight: &Tensor, b: Option<Tensor>) -> Result<Self> {
        let (out, _) = weight.dims2()?;
        Ok(Linear {
            wt: weight.t()?.contiguous()?,
            b,
            out,
            row_invariant: false,
        })
    }

    pub fn load(w: &Weights, key: &str, input: usize, out: usize, bias: bool) -> Result<Self> {
        let weight = w.get(&format!("{key}.weight"), &[out, input])?;
        let b = if bias {
            Some(w.get(&format!("{key}.bias"), &[out])?)
        } else {
            None
        };
        Ok(Linear {
            wt: weight.t()?.contiguous()?,
            b,
            out,
            row_invariant: false,
        })
    }

    /// Keeps this layer on candle's matmul in a `--features openblas` build: there each
    /// output row comes out the same bits whatever its position in the batch, where
    /// OpenBLAS's kernels round rows by their position (1 ulp apart). The critic relies on
    /// it: its symmetric mode gives p(a, b) + p(b, a) = 1 exactly across two batches.
    pub fn row_invariant(mut self) -> Self {
        self.row_invariant = true;
        self
    }

    /// The dtype it multiplies in.
    pub fn dtype(&self) -> DType {
        self.wt.dtype()
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let input = dims[dims.len() - 1];
        let rows = x.elem_count() / input;
        let x2 = x.reshape((rows, input))?.to_dtype(self.wt.dtype())?;
        let mut y = self.matmul(&x2)?;
        if let Some(b) = &self.b {
            y = y.broadcast_add(b)?;
        }
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("rank >= 1") = self.out;
        Ok(y.reshape(shape)?)
    }

    /// `x [m, k] @ W^T`: OpenBLAS for f32 on the CPU in a `--features openblas` build
    /// ([`super::blas`]), else candle's matmul (always for tensors that carry gradients:
    /// the BLAS op has no backward, and the critic's training runs through this layer).
    fn matmul(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        #[cfg(feature = "openblas")]
        if !self.row_invariant
            && x.device().is_cpu()
            && x.dtype() == DType::F32
            && self.wt.dtype() == DType::F32
            && !x.track_op()
            && !self.wt.track_op()
        {
            return x
                .contiguous()?
                .apply_op2_no_bwd(&self.wt, &super::blas::Matmul);
        }
        x.matmul(&self.wt)
    }
}

/// RMSNorm `x * rsqrt(mean(x^2) + eps) * scale`: Gemma's with the `(1 + w)` offset folded
/// into the stored scale, Llama's (SmolVLM) with `w` itself.
#[derive(Clone)]
pub struct RmsNorm {
    scale: Tensor,
    eps: f32,
}

pub const GEMMA_EPS: f32 = 1e-6;

impl RmsNorm {
    /// Gemma's: scale `1 + w`, eps 1e-6.
    pub fn load_gemma(w: &Weights, key: &str, dim: usize) -> Result<Self> {
        let weight = w.get(&format!("{key}.weight"), &[dim])?;
        Ok(RmsNorm {
            scale: (weight + 1.0)?,
            eps: GEMMA_EPS,
        })
    }

    /// Llama's: scale `w`.
    pub fn load_plain(w: &Weights, key: &str, dim: usize, eps: f32) -> Result<Self> {
        Ok(RmsNorm {
            scale: w.get(&format!("{key}.weight"), &[dim])?,
            eps,
        })
    }

    /// Normalizes in f32 and returns `x`'s dtype.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let xf = x.to_dtype(DType::F32)?;
        // candle's fused kernel has no backward pass: tensors that carry gradients (the
        // critic's queries in training) take the composed ops.
        let y = if xf.track_op() || self.scale.track_op() {
            candle_nn::ops::rms_norm_slow(&xf, &self.scale, self.eps)?
        } else {
            candle_nn::ops::rms_norm(&xf, &self.scale, self.eps)?
        };
        Ok(y.to_dtype(x.dtype())?)
    }
}

/// PI0.5's adaptive RMSNorm: `dense(cond)` gives scale, shift and gate;
/// `y = rmsnorm(x) * (1 + scale) + shift`, and the gate multiplies the residual branch.
#[derive(Clone)]
pub struct AdaRmsNorm {
    dense: Linear,
    ones: Tensor,
    dim: usize,
}

/// The per-step modulation of one adaptive norm, computed once per step for all samples.
pub struct Modulation {
    /// `1 + scale`, `[dim]`.
    pub one_plus_scale: Tensor,
    pub shift: Tensor,
    pub gate: Tensor,
}

impl AdaRmsNorm {
    pub fn load(w: &Weights, key: &str, dim: usize, cond_dim: usize) -> Result<Self> {
        Ok(AdaRmsNorm {
            dense: Linear::load(w, &format!("{key}.dense"), cond_dim, 3 * dim, true)?,
            ones: Tensor::ones(dim, DType::F32, &w.placement().device)?,
            dim,
        })
    }

    /// `cond` is `[cond_dim]`.
    pub fn modulation(&self, cond: &Tensor) -> Result<Modulation> {
        let mut all = self.modulation_groups(&cond.unsqueeze(0)?)?;
        Ok(all.pop().expect("one condition"))
    }

    /// One modulation per row of `cond` `[G, cond_dim]`, from one matmul over all rows.
    pub fn modulation_groups(&self, cond: &Tensor) -> Result<Vec<Modulation>> {
        let all = self.dense.forward(cond)?;
        (0..all.dim(0)?)
            .map(|g| {
                let m = all.get(g)?;
                Ok(Modulation {
                    one_plus_scale: (m.narrow(0, 0, self.dim)? + 1.0)?,
                    shift: m.narrow(0, self.dim, self.dim)?,
                    gate: m.narrow(0, 2 * self.dim, self.dim)?,
                })
            })
            .collect()
    }

    /// Normalizes and modulates in f32 and returns `x`'s dtype.
    pub fn forward(&self, x: &Tensor, m: &Modulation) -> Result<Tensor> {
        let normed = candle_nn::ops::rms_norm(&x.to_dtype(DType::F32)?, &self.ones, GEMMA_EPS)?;
        Ok(normed
            .broadcast_mul(&m.one_plus_scale)?
            .broadcast_add(&m.shift)?
            .to_dtype(x.dtype())?)
    }
}

/// LayerNorm with weight and bias (SigLIP).
#[derive(Clone)]
pub struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn load(w: &Weights, key: &str, dim: usize, eps: f32) -> Result<Self> {
        Ok(LayerNorm {
            w: w.get(&format!("{key}.weight"), &[dim])?,
            b: w.get(&format!("{key}.bias"), &[dim])?,
            eps,
        })
    }

    /// Normalizes in f32 and returns `x`'s dtype (SmolVLA's vision tower runs in bf16 under
    /// the mixed rule; its norms stay f32).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let xf = x.to_dtype(DType::F32)?;
        let y = if xf.track_op() || self.w.track_op() || self.b.track_op() {
            candle_nn::ops::layer_norm_slow(&xf, &self.w, &self.b, self.eps)?
        } else {
            candle_nn::ops::layer_norm(&xf, &self.w, &self.b, self.eps)?
        };
        Ok(y.to_dtype(x.dtype())?)
    }
}

pub const ROPE_THETA: f32 = 10_000.0;

/// How a family computes its RoPE angles, to the last bit: HF Gemma's `pos * (1 / theta^e)`
/// or LeRobot's SmolVLA `apply_rope`, `pos / theta^e` (both in f32, `e = 2i / head_dim`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RopeRule {
    TimesInverse,
    DivideByTimescale,
}

/// RoPE cos/sin tables `[len, head_dim/2]` for positions `start..start+len` under `rule`,
/// computed in f32 (`e = 2i / head_dim`), then cast to `dtype` (HF casts them to the hidden
/// states' dtype) on `dev`.
pub fn rope_tables_with(
    rule: RopeRule,
    start: usize,
    len: usize,
    head_dim: usize,
    theta: f32,
    dev: &Device,
    dtype: DType,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    // HF Gemma: inv_freq = 1 / theta^(2i/d), angle = pos * inv_freq. LeRobot's SmolVLA:
    // timescale = theta^((2/d) * i), angle = pos / timescale.
    let per_dim: Vec<f32> = (0..half)
        .map(|i| match rule {
            RopeRule::TimesInverse => 1.0 / theta.powf((2 * i) as f32 / head_dim as f32),
            RopeRule::DivideByTimescale => theta.powf((2.0 / head_dim as f32) * i as f32),
        })
        .collect();
    let mut cos = Vec::with_capacity(len * half);
    let mut sin = Vec::with_capacity(len * half);
    for p in start..start + len {
        for &f in &per_dim {
            let a = match rule {
                RopeRule::TimesInverse => p as f32 * f,
                RopeRule::DivideByTimescale => p as f32 / f,
            };
            cos.push(a.cos());
            sin.push(a.sin());
        }
    }
    Ok((
        Tensor::from_vec(cos, (len, half), dev)?.to_dtype(dtype)?,
        Tensor::from_vec(sin, (len, half), dev)?.to_dtype(dtype)?,
    ))
}

/// torch.linspace(0, 1, n) in f64, reproducing its two-sided evaluation.
fn linspace01(n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![0.0];
    }
    let step = 1.0 / (n - 1) as f64;
    let halfway = n / 2;
    (0..n)
        .map(|i| {
            if i < halfway {
                i as f64 * step
            } else {
                1.0 - (n - 1 - i) as f64 * step
            }
        })
        .collect()
}

/// The sin-cos embedding of a flow time `t` (already rounded to f32, as LeRobot's time
/// tensor is) with `dim` features, computed in f64 and returned as f32 `[dim]` on `dev`.
pub fn sincos_time(
    t: f32,
    dim: usize,
    min_period: f64,
    max_period: f64,
    dev: &Device,
) -> Result<Tensor> {
    let frac = linspace01(dim / 2);
    let ratio = max_period / min_period;
    let mut v = vec![0f32; dim];
    for (i, f) in frac.iter().enumerate() {
        let period = min_period * ratio.powf(*f);
        let scaling = 1.0 / period * 2.0 * std::f64::consts::PI;
        let x = t as f64 * scaling;
        v[i] = x.sin() as f32;
        v[dim / 2 + i] = x.cos() as f32;
    }
    Ok(Tensor::from_vec(v, dim, dev)?)
}

/// Splits `[rows, heads*hd]` into `[batch, heads, seq, hd]` (contiguous).
pub fn split_heads(
    x: &Tensor,
    batch: usize,
    seq: usize,
    heads: usize,
    hd: usize,
) -> Result<Tensor> {
    Ok(x.reshape((batch, seq, heads, hd))?
        .transpose(1, 2)?
        .contiguous()?)
}

/// Merges `[batch, heads, seq, hd]` back into `[batch*seq, heads*hd]`.
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, s, hd) = x.dims4()?;
    Ok(x.transpose(1, 2)?.contiguous()?.reshape((b * s, h * hd))?)
}

/// Softmax over the last dim, computed in f32; returns `x`'s dtype.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    let p = super::kernels::softmax_last_dim(&x.to_dtype(DType::F32)?)?;
    Ok(p.to_dtype(x.dtype())?)
}

/// `gelu_tanh(x[.., :m]) * x[.., m:]` for `x` `[.., 2m]` (Gemma's GeGLU on stacked
/// gate/up projections).
pub fn geglu(x: &Tensor) -> Result<Tensor> {
    Ok(super::kernels::geglu(x)?)
}

/// `silu(x[.., :m]) * x[.., m:]` for `x` `[.., 2m]` (Llama's SwiGLU on stacked gate/up
/// projections).
pub fn swiglu(x: &Tensor) -> Result<Tensor> {
    let m = x.dim(candle_core::D::Minus1)? / 2;
    let gate = x.narrow(candle_core::D::Minus1, 0, m)?;
    let up = x.narrow(candle_core::D::Minus1, m, m)?;
    Ok((candle_nn::ops::silu(&gate)? * up)?)
}

/// `gelu_pytorch_tanh`.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    Ok(super::kernels::gelu_tanh(x)?)
}
