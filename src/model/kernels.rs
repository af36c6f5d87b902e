//! CPU kernels for the two elementwise hot spots of the model, GELU (tanh form) and the
//! last-dim softmax: branch-free loops over contiguous f32 that the compiler vectorizes,
//! split across threads. candle's own ops call libm `tanhf`/`expf` per element, which
//! dominated prefill and sampling time. Other devices and dtypes use candle's ops.
//!
//! Accuracy: `exp` below is a Cephes-style range reduction with a degree-6 polynomial
//! (about 1 ulp on the reduced range); GELU uses the identity
//! `0.5 * (1 + tanh(z)) = 1 / (1 + exp(-2z))`. Both stay within ~1e-7 relative of libm,
//! far inside the 1e-4 parity budget (the golden tests check it end to end).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// e^x for f32, branch-free (x clamped to the finite range).
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.336_54, 88.376_26);
    let n = (x * LOG2E).round();
    let r = x - n * LN2_HI - n * LN2_LO;
    // e^r on [-ln2/2, ln2/2] (Cephes expf coefficients).
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n through the exponent bits; n is in [-126, 127] after the clamp.
    let bits = ((n as i32 + 127) as u32) << 23;
    y * f32::from_bits(bits)
}

const CHUNK: usize = 16 * 1024;

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout) -> Option<&'a [f32]> {
    let (start, end) = l.contiguous_offsets()?;
    match s {
        CpuStorage::F32(v) => Some(&v[start..end]),
        _ => None,
    }
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "vla-gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l)
            .ok_or_else(|| candle_core::Error::Msg("gelu: contiguous f32 only".into()))?;
        let mut out = vec![0f32; x.len()];
        const K: f32 = 0.797_884_6; // sqrt(2/pi)
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(o, x)| {
                for (o, &v) in o.iter_mut().zip(x) {
                    let z = K * (v + 0.044_715 * v * v * v);
                    *o = v / (1.0 + exp(-2.0 * z));
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "vla-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l)
            .ok_or_else(|| candle_core::Error::Msg("softmax: contiguous f32 only".into()))?;
        let dim = *l.dims().last().unwrap_or(&1);
        let mut out = vec![0f32; x.len()];
        let rows_per_task = (CHUNK / dim.max(1)).max(1);
        out.par_chunks_mut(rows_per_task * dim)
            .zip(x.par_chunks(rows_per_task * dim))
            .for_each(|(o, x)| {
                for (o, x) in o.chunks_exact_mut(dim).zip(x.chunks_exact(dim)) {
                    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut sum = 0f32;
                    for (o, &v) in o.iter_mut().zip(x) {
                        let e = exp(v - max);
                        *o = e;
                        sum += e;
                    }
                    let inv = 1.0 / sum;
                    for o in o.iter_mut() {
                        *o *= inv;
                    }
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// The fast kernels have no backward pass: tensors that carry gradients (critic training
/// through the frozen VLM) take candle's differentiable ops instead.
fn fast_path(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == candle_core::DType::F32 && !x.track_op()
}

/// `gelu_pytorch_tanh`.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if fast_path(x) {
        x.contiguous()?.apply_op1_no_bwd(&Gelu)
    } else {
        x.gelu()
    }
}

/// Softmax over the last dimension, in f32.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if fast_path(x) {
        x.contiguous()?.apply_op1_no_bwd(&Softmax)
    } else if x.track_op() {
        candle_nn::ops::softmax(x, candle_core::D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_libm() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let rel = ((exp(x) - x.exp()) / x.exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert_eq!(exp(-1000.0), exp(-87.336_54));
    }

    #[test]
    fn gelu_and_softmax_match_candle() {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::randn(0f32, 3.0, (37, 129), &dev).unwrap();
        let d = (gelu_tanh(&x).unwrap() - x.gelu().unwrap())
            .unwrap()
            .abs()
            .unwrap();
        assert!(d.max_all().unwrap().to_scalar::<f32>().unwrap() < 1e-6);
        let d = (softmax_last_dim(&x).unwrap() - candle_nn::ops::softmax_last_dim(&x).unwrap())
            .unwrap()
            .abs()
            .unwrap();
        assert!(d.max_all().unwrap().to_scalar::<f32>().unwrap() < 1e-6);
    }
}
